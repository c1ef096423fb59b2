"""Every public entry point rejects bad input loudly: wrong shapes, dtypes, NaN/inf, out-of-range
values, unknown names, mismatched checkpoint/config pairs, empty or corrupt files. Each case asserts
the error type and a message naming the field, what was expected and what arrived.

Shape and dtype errors of jittable functions are raised at trace time: several cases run under
``jax.jit`` / ``jax.eval_shape`` to show nothing is compiled or computed first. Tiny preset,
random weights; models are built once per module.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamsteer_jax import bundle as bundle_lib
from dreamsteer_jax.cli import main as cli_main
from dreamsteer_jax.configs import Config, get_config
from dreamsteer_jax.data import shards
from dreamsteer_jax.data.loader import WindowLoader
from dreamsteer_jax.eval.closed_loop import run_episodes
from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.models import tokenizers as tk
from dreamsteer_jax.models import value as value_lib
from dreamsteer_jax.models import vision as vision_lib
from dreamsteer_jax.models import world_model as wm_lib
from dreamsteer_jax.sim import catalogue as cat_lib
from dreamsteer_jax.sim import env as env_lib
from dreamsteer_jax.sim import render as rnd
from dreamsteer_jax.steer import selectors
from dreamsteer_jax.steer.pipeline import SteerConfig, SteerSystem, make_steer, method
from dreamsteer_jax.train import checkpoint as ckpt
from dreamsteer_jax.train.trainer import TrainConfig, fit
from dreamsteer_jax.types import Observation

CFG = get_config("tiny")
S = CFG.env.render.height  # 32
TOK = text_lib.Tokenizer.from_config(CFG.policy.text)
TOKENS = jnp.asarray(TOK.encode("put the apple in the bowl")[0])


@pytest.fixture(scope="module")
def tiny():
    """(cfg, system, params) with random weights."""
    return bundle_lib.random_bundle("tiny")


@pytest.fixture(scope="module")
def env():
    return env_lib.make_env("policy_train", CFG.env)


@pytest.fixture(scope="module")
def abstract_state(env):
    """The env state's shapes (traced, never computed)."""
    return jax.eval_shape(env.reset, jax.random.key(0))


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny_bundle")
    bundle_lib.save_random_bundle(path, "tiny", seed=0)
    return path


def obs(**override) -> Observation:
    fields = dict(
        images=jnp.zeros((3, S, S, 3), jnp.uint8), view_mask=jnp.array([True, False, True]),
        joint_pos=jnp.zeros((7,), jnp.float32), ee_pos=jnp.array([0.5, 0.0, 0.3], jnp.float32),
        ee_quat=jnp.array([0.0, 1.0, 0.0, 0.0], jnp.float32), gripper_width=jnp.array([0.08], jnp.float32),
    )
    fields.update(override)
    return Observation(**fields)


def copy_tree(src, dst):
    shutil.copytree(src, dst)
    return dst


# ----------------------------------------------------------------------------- environment


def test_env_reset_rejects_a_batch_of_keys(env):
    with pytest.raises(ValueError, match=r"rng: expected one PRNG key \(shape \(\) or \(2,\); vmap for batches\), got \(3,\)"):
        jax.jit(env.reset)(jax.random.split(jax.random.key(0), 3))


def test_env_reset_rejects_a_float_key(env):
    with pytest.raises(TypeError, match=r"rng: expected a PRNG key .*got dtype float32"):
        jax.jit(env.reset)(jnp.zeros((2,), jnp.float32))


@pytest.mark.parametrize("action, err, message", [
    (jnp.zeros((6,)), ValueError, r"action: expected shape \(7,\) = \(dx, dy, dz, droll, dpitch, dyaw, gripper\).*got \(6,\)"),
    (jnp.zeros((4, 7)), ValueError, r"action: expected shape \(7,\).*\(vmap for batches\), got \(4, 7\)"),
    (jnp.zeros((7,), jnp.int32), TypeError, r"action: expected a float dtype, got int32"),
], ids=["short", "unvmapped-batch", "int"])
def test_env_step_rejects_bad_actions_at_trace_time(env, abstract_state, action, err, message):
    with pytest.raises(err, match=message):
        jax.eval_shape(env.step, abstract_state, action)


def test_env_step_joint_targets_rejects_a_7_vector(env, abstract_state):
    with pytest.raises(ValueError, match=r"joint targets: expected shape \(8,\) = 7 arm joint targets .*got \(7,\)"):
        jax.eval_shape(env.step_joint_targets, abstract_state, jnp.zeros((7,)))


@pytest.mark.parametrize("action, message", [
    (np.array([0, 0, 0, np.nan, 0, 0, 0], np.float32), r"action: expected finite values, got nan at index \(3,\)"),
    (np.array([[0] * 7, [0, 0, 0, 0, 0, 0, -np.inf]]), r"action: expected finite values, got -inf at index \(1, 6\)"),
], ids=["nan", "inf-in-batch"])
def test_check_action_rejects_nonfinite(action, message):
    with pytest.raises(ValueError, match=message):
        env_lib.check_action(action)


def test_env_rollout_rejects_wrong_action_width(env, abstract_state):
    with pytest.raises(ValueError, match=r"actions: expected shape \(T, 7\), got \(5, 6\)"):
        env_lib.rollout(env, abstract_state, jnp.zeros((5, 6)))


def test_env_unknown_names_and_bad_config():
    with pytest.raises(KeyError, match=r"unknown task 'pick_anything'; valid tasks: policy_train"):
        env_lib.make_env("pick_anything", "tiny")
    with pytest.raises(KeyError, match=r"unknown env preset 'huge'; valid presets: \['paper', 'sim', 'tiny'\]"):
        env_lib.make_env("policy_train", "huge")
    with pytest.raises(ValueError, match=r"EnvConfig.ramp_fraction: expected a value in \(0, 1\], got 1.5"):
        env_lib.EnvConfig(ramp_fraction=1.5)


# ----------------------------------------------------------------------------- renderer


def test_render_rejects_wrong_shapes_and_dtypes(env):
    static = env.render_static
    g, nc = static.ngeom, static.ncam
    good = dict(geom_xpos=jnp.zeros((g, 3)), geom_xmat=jnp.zeros((g, 3, 3)), geom_rgba=jnp.ones((g, 4)),
                cam_xpos=jnp.zeros((nc, 3)), cam_xmat=jnp.zeros((nc, 3, 3)))
    with pytest.raises(ValueError, match=rf"geom_xpos: expected shape \({g}, 3\), got \({g - 1}, 3\)"):
        jax.eval_shape(rnd.render, static, **{**good, "geom_xpos": jnp.zeros((g - 1, 3))})
    with pytest.raises(TypeError, match=r"geom_rgba: expected a float array, got dtype uint8"):
        jax.eval_shape(rnd.render, static, **{**good, "geom_rgba": jnp.ones((g, 4), jnp.uint8)})
    with pytest.raises(KeyError, match=r"view 'top' is not rendered; RenderConfig.views = \('left', 'wrist'\)"):
        static.view_index("top")


def test_render_config_rejects_out_of_range_sizes():
    with pytest.raises(ValueError, match=r"RenderConfig.height: expected a positive int, got 0"):
        dataclasses.replace(CFG.env.render, height=0)


# ----------------------------------------------------------------------------- text and control tokenizers


@pytest.mark.parametrize("text, err, message", [
    (3, TypeError, r"instruction: expected str, got int \(3\)"),
    ("  ?! ", ValueError, r"instruction '  \?! ': expected at least 1 word, got 0"),
    ("pick " * 20, ValueError, r"expected at most max_len=16 words, got 20"),
], ids=["not-str", "empty", "too-long"])
def test_text_tokenizer_rejects(text, err, message):
    with pytest.raises(err, match=message):
        TOK.encode(text)


@pytest.mark.parametrize("tokens, err, message", [
    (jnp.zeros((8,), jnp.int32), ValueError, r"instruction_tokens: expected shape \(16,\), got \(8,\)"),
    (jnp.zeros((16,), jnp.float32), TypeError, r"instruction_tokens: expected an integer dtype, got float32"),
    (jnp.full((16,), 999, jnp.int32), ValueError, r"instruction_tokens: expected ids in \[0, 320\), got 999 at index 0"),
], ids=["shape", "dtype", "out-of-vocab"])
def test_instruction_tokens_rejected(tokens, err, message):
    with pytest.raises(err, match=message):
        text_lib.check_tokens(tokens, CFG.policy.text)


CTL = {"actions": np.zeros((3, 7), np.float32), "ee_pos": np.zeros((3, 3), np.float32),
       "ee_quat": np.zeros((3, 4), np.float32), "gripper_width": np.zeros((3, 1), np.float32)}


def test_control_tokenizer_rejects_missing_wrong_and_unknown():
    emb = tk.get_embodiment("franka")
    with pytest.raises(KeyError, match=r"controls\['ee_quat'\]: missing for embodiment 'franka' \(needs \["):
        tk.check_controls(emb, {k: v for k, v in CTL.items() if k != "ee_quat"})
    with pytest.raises(ValueError, match=r"controls\['ee_quat'\]: expected shape \[T, 4\] for 'franka', got \(3, 3\)"):
        tk.check_controls(emb, {**CTL, "ee_quat": np.zeros((3, 3), np.float32)})
    with pytest.raises(TypeError, match=r"controls: expected a dict of arrays, got list"):
        tk.check_controls(emb, list(CTL.values()))
    with pytest.raises(KeyError, match=r"embodiment: unknown 'ur5'; registered: \['franka'\]"):
        tk.get_embodiment("ur5")
    tok = tk.ControlTokenizer("franka", 8, 16, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match=r"controls\['ee_pos'\]: expected 3 time steps, got 4"):
        jax.eval_shape(tok, {**CTL, "ee_pos": np.zeros((4, 3), np.float32)})


# ----------------------------------------------------------------------------- vision tokenizer


def test_vision_encode_decode_reject(tiny):
    _, system, params = tiny
    enc = jax.jit(system.vision.encode)
    with pytest.raises(TypeError, match=r"images: expected dtype uint8, got float32"):
        enc(params.vision, jnp.zeros((3, S, S, 3), jnp.float32))
    with pytest.raises(ValueError, match=r"images: expected shape \(3, 32, 32, 3\), got \(2, 32, 32, 3\)"):
        enc(params.vision, jnp.zeros((2, S, S, 3), jnp.uint8))
    with pytest.raises(ValueError, match=r"z: expected shape \(3, 16, 32\) \(V, P, Dx\), got \(3, 16, 64\)"):
        jax.jit(system.vision.decode)(params.vision, jnp.zeros((3, 16, 64)))
    with pytest.raises(ValueError, match=r"VisionConfig.image_size: 30 not divisible by patch=8"):
        dataclasses.replace(CFG.vision, image_size=30)


# ----------------------------------------------------------------------------- world model

WCFG = CFG.world_model
Z1 = jnp.zeros((1, 3, WCFG.num_patches, WCFG.latent_dim))
CTX = {"actions": jnp.zeros((0, 7)), "ee_pos": jnp.zeros((1, 3)), "ee_quat": jnp.array([[1.0, 0, 0, 0]]),
       "gripper_width": jnp.zeros((1, 1))}
VMASK = jnp.array([True, False, True])


def test_world_model_rollout_candidates_rejects(tiny):
    _, _, params = tiny
    wm = params.world_model
    with pytest.raises(ValueError, match=r"chunks: expected shape \[C, H( >= 1)?, 7\], got \(2, 10, 6\)"):
        jax.jit(wm_lib.rollout_candidates)(wm, Z1, CTX, jnp.zeros((2, 10, 6)), VMASK)
    with pytest.raises(ValueError, match=r"z_context: expected shape \[T, V=3, P=16, Dx=32\], got \(1, 3, 16, 16\)"):
        jax.jit(wm_lib.rollout_candidates)(wm, jnp.zeros((1, 3, 16, 16)), CTX, jnp.zeros((2, 10, 7)), VMASK)
    with pytest.raises(ValueError, match=r"view_mask: expected bool\[3\], got int32\(3,\)"):
        jax.jit(wm_lib.rollout_candidates)(wm, Z1, CTX, jnp.zeros((2, 10, 7)), jnp.ones((3,), jnp.int32))


def test_world_model_rollout_and_step_reject(tiny):
    _, _, params = tiny
    wm = params.world_model
    ctl = {"actions": jnp.zeros((4, 7)), "ee_pos": jnp.zeros((1, 3)), "ee_quat": jnp.array([[1.0, 0, 0, 0]]),
           "gripper_width": jnp.zeros((1, 1))}
    with pytest.raises(ValueError, match=r"controls\['actions'\]: horizon=10 with 1 context frames needs 10 actions .*got 4"):
        wm_lib.rollout(wm, Z1, ctl, VMASK, horizon=10)
    cache = wm_lib.prefill(wm, Z1[:0], {k: v[:0] for k, v in CTX.items()}, VMASK)
    with pytest.raises(ValueError, match=r"z_t: expected shape \[V=3, P=16, Dx=32\], got \(16, 32\)"):
        wm_lib.step(wm, cache, Z1[0, 0], {k: v[0] if len(v) else jnp.zeros((7,)) for k, v in CTX.items()})


def test_world_model_config_rejects():
    with pytest.raises(ValueError, match=r"WorldModelConfig.d_model: expected a multiple of 4 \* heads \(16\) .*got 60"):
        dataclasses.replace(WCFG, d_model=60)
    with pytest.raises(ValueError, match=r"WorldModelConfig \(num_views, grid, latent_dim\) = \(3, 4, 32\) but the tokenizer gives \(3, 8, 64\)"):
        WCFG.matches(get_config("sim").vision)


# ----------------------------------------------------------------------------- policy


@pytest.mark.parametrize("override, err, message", [
    (dict(images=jnp.zeros((3, S, S, 3), jnp.float32)), TypeError, r"obs.images: expected dtype uint8, got float32"),
    (dict(images=jnp.zeros((3, 64, 64, 3), jnp.uint8)), ValueError, r"obs.images: expected shape \(3, 32, 32, 3\), got \(3, 64, 64, 3\)"),
    (dict(view_mask=jnp.ones((3,), jnp.int32)), TypeError, r"obs.view_mask: expected dtype bool, got int32"),
    (dict(joint_pos=jnp.zeros((8,))), ValueError, r"obs.joint_pos: expected shape \(7,\), got \(8,\)"),
    (dict(ee_quat=jnp.zeros((4,), jnp.int32)), TypeError, r"obs.ee_quat: expected a float dtype, got int32"),
], ids=["images-dtype", "images-size", "mask-dtype", "joint-shape", "quat-dtype"])
def test_policy_sample_rejects_bad_observations_under_jit(tiny, override, err, message):
    _, system, params = tiny
    with pytest.raises(err, match=message):
        jax.jit(system.policy.sample, static_argnames="K")(params.policy, obs(**override), TOKENS, jax.random.key(0), K=2)


def test_policy_sample_rejects_nan_proprio_and_bad_k(tiny):
    _, system, params = tiny
    with pytest.raises(ValueError, match=r"obs.joint_pos: expected finite values, got nan at index \(2,\)"):
        system.policy.sample(params.policy, obs(joint_pos=jnp.array([0, 0, jnp.nan, 0, 0, 0, 0.0])), TOKENS,
                             jax.random.key(0), 2)
    with pytest.raises(ValueError, match=r"K: expected >= 1, got 0"):
        system.policy.sample(params.policy, obs(), TOKENS, jax.random.key(0), 0)
    with pytest.raises(TypeError, match=r"K: expected a Python int \(static\), got float \(2.0\)"):
        system.policy.sample(params.policy, obs(), TOKENS, jax.random.key(0), 2.0)
    with pytest.raises(TypeError, match=r"obs: expected types.Observation, got dict"):
        system.policy.sample(params.policy, dict(obs().items()), TOKENS, jax.random.key(0), 2)


# ----------------------------------------------------------------------------- value critic


def test_value_critic_rejects(tiny):
    _, system, params = tiny
    score = jax.jit(system.value.trajectory_score)
    with pytest.raises(ValueError, match=r"frames: expected shape \(H\+1 >= 2, 32, 32, 3\), got \(1, 32, 32, 3\)"):
        score(params.value, jnp.zeros((1, S, S, 3), jnp.uint8), TOKENS)
    with pytest.raises(TypeError, match=r"frames: expected dtype uint8, got float32"):
        score(params.value, jnp.zeros((4, S, S, 3), jnp.float32), TOKENS)
    with pytest.raises(ValueError, match=r"image_prev: expected shape \(32, 32, 3\), got \(64, 64, 3\)"):
        jax.jit(system.value.progress)(params.value, jnp.zeros((64, 64, 3), jnp.uint8), jnp.zeros((S, S, 3), jnp.uint8),
                                       TOKENS)
    with pytest.raises(ValueError, match=r"ValueConfig.label_scale: expected > 0, got 0"):
        dataclasses.replace(CFG.value, label_scale=0.0)


# ----------------------------------------------------------------------------- steering


def test_steer_rejects_at_trace_time(tiny):
    _, system, params = tiny
    _, meth = method("full")
    steer = jax.jit(make_steer(system, SteerConfig(max_samples=2)))
    with pytest.raises(TypeError, match=r"obs.images: expected dtype uint8, got float32"):
        steer(params, obs(images=jnp.zeros((3, S, S, 3))), TOKENS, jax.random.key(0), jnp.int32(2), meth)
    with pytest.raises(ValueError, match=r"instruction_tokens: expected shape \(16,\), got \(1, 16\)"):
        steer(params, obs(), TOKENS[None], jax.random.key(0), jnp.int32(2), meth)
    oracle = jax.jit(make_steer(system, SteerConfig(max_samples=2, scorer="oracle")))
    with pytest.raises(ValueError, match=r"scorer 'oracle' rolls candidates out in the true simulator: it needs system.env"):
        oracle(params, obs(), TOKENS, jax.random.key(0), jnp.int32(2), meth)


def test_steer_names_and_config():
    with pytest.raises(KeyError, match=r"method 'best' unknown; valid: \['full', "):
        method("best")
    with pytest.raises(KeyError, match=r"selector 'greedy' unknown; valid: \['argmax', 'policy', 'random'\]"):
        selectors.selector_index("greedy")
    with pytest.raises(ValueError, match=r"SteerConfig.scorer: expected one of \('world_model', 'oracle', 'none'\), got 'magic'"):
        SteerConfig(scorer="magic")
    with pytest.raises(ValueError, match=r"SteerConfig.max_samples: expected >= 1, got 0"):
        SteerConfig(max_samples=0)
    with pytest.raises(ValueError, match=r"SteerConfig.score_chunk: expected >= 0 \(0 = all candidates at once\), got -1"):
        SteerConfig(score_chunk=-1)


def test_run_episodes_rejects_counts(tiny, env):
    _, system, params = tiny
    _, meth = method("policy")
    sc = SteerConfig(max_samples=2, scorer="none")
    with pytest.raises(ValueError, match=r"num_samples: expected in \[1, 2\], got 3"):
        run_episodes(env, system, params, sc, 5, TOK, meth, 2, num_samples=3)
    with pytest.raises(ValueError, match=r"num_episodes: expected an int >= 1, got 0"):
        run_episodes(env, system, params, sc, 5, TOK, meth, 0)
    with pytest.raises(ValueError, match=r"execute_steps: expected in \[1, 10\], got 11"):
        run_episodes(env, system, params, sc, 11, TOK, meth, 2)
    with pytest.raises(ValueError, match=r"env_chunk: expected an int in \[1, inf\], got 0"):
        run_episodes(env, system, params, sc, 5, TOK, meth, 2, env_chunk=0)


# ----------------------------------------------------------------------------- configs and presets


def test_config_presets_and_pairs():
    with pytest.raises(KeyError, match=r"preset 'huge' unknown; valid: \['tiny', 'sim', 'paper'\]"):
        get_config("huge")
    with pytest.raises(ValueError, match=r"Config 'tiny': vision expects 3 views of 64px, the env renders 3 views of 32px"):
        dataclasses.replace(CFG, vision=get_config("sim").vision)
    with pytest.raises(ValueError, match=r"Config.execute_steps: expected in \[1, 10\], got 11"):
        dataclasses.replace(CFG, execute_steps=11)
    assert isinstance(CFG, Config)


@pytest.mark.parametrize("kwargs, err, message", [
    (dict(lr=float("nan")), ValueError, r"TrainConfig.lr: expected a finite number, got nan"),
    (dict(steps=1.5), TypeError, r"TrainConfig.steps: expected an int, got float 1.5"),
    (dict(batch_size=0), ValueError, r"TrainConfig.batch_size: expected >= 1, got 0"),
    (dict(nonfinite="ignore"), ValueError, r"TrainConfig.nonfinite: expected one of \('off', 'skip', 'raise'\), got 'ignore'"),
], ids=["lr-nan", "steps-float", "batch-0", "nonfinite-name"])
def test_train_config_rejects(kwargs, err, message):
    with pytest.raises(err, match=message):
        TrainConfig(**kwargs)


# ----------------------------------------------------------------------------- objects files

BRICK = {"name": "brick", "shape": "box", "size": [0.02, 0.02, 0.02], "rgba": [1, 0, 0, 1], "mass": 0.1,
         "splits": ["policy_train"]}


@pytest.mark.parametrize("name, content, err, message", [
    ("missing.json", None, FileNotFoundError, r"objects file not found: .*missing.json"),
    ("empty.yaml", "", ValueError, r"objects file .*empty.yaml: expected a mapping with an 'objects' list, got an empty file"),
    ("bad.json", '{"objects": [', ValueError, r"objects file .*bad.json: not valid JSON \(Expecting"),
    ("bad.yaml", "objects: [a, b\n  - c: :", ValueError, r"objects file .*bad.yaml: not valid YAML"),
    ("list.json", json.dumps([BRICK]), ValueError, r"list.json: expected a mapping with an 'objects' list, got list"),
    ("nomass.json", json.dumps({"objects": [{k: v for k, v in BRICK.items() if k != "mass"}]}), ValueError,
     r"objects\[\d+\] 'brick': missing required field 'mass'"),
    ("negmass.json", json.dumps({"objects": [{**BRICK, "mass": -1}]}), ValueError,
     r"'brick': field 'mass' expected a positive number, got -1 \(int\)"),
    ("rgba.json", json.dumps({"objects": [{**BRICK, "rgba": [1, 0, 0, 2]}]}), ValueError,
     r"'brick': field 'rgba' expected a list of 4 numbers in \[0.0, 1.0\], got \[1, 0, 0, 2\]"),
    ("wide.json", json.dumps({"objects": [{**BRICK, "size": [0.2, 0.2, 0.02]}]}), ValueError,
     r"'brick': field 'size' gives a narrowest graspable width of 0.4000 m; expected between"),
    ("split.json", json.dumps({"objects": [{**BRICK, "splits": ["test"]}]}), ValueError,
     r"'brick': field 'splits' expected a list of split names from \['policy_train', "),
    ("shape.json", json.dumps({"objects": [{**BRICK, "shape": "torus"}]}), ValueError,
     r"'brick': field 'shape' expected one of \[.*'box'.*\], got 'torus'"),
], ids=["missing", "empty", "bad-json", "bad-yaml", "not-a-mapping", "missing-field", "negative-mass", "rgba-range",
        "too-wide", "unknown-split", "unknown-shape"])
def test_objects_file_rejected(tmp_path, name, content, err, message):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    with pytest.raises(err, match=message):
        cat_lib.load_catalogue(path)


# ----------------------------------------------------------------------------- checkpoints and bundles


class Small(nnx.Module):
    def __init__(self, width: int, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(3, width, rngs=rngs)


@pytest.fixture(scope="module")
def saved_small(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "small"
    ckpt.save_model(Small(8, nnx.Rngs(0)), str(path))
    return path


def test_load_model_missing_and_empty(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"load_model: no checkpoint directory at .*nowhere"):
        ckpt.load_model(Small(8, nnx.Rngs(0)), str(tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"load_model: checkpoint directory .*empty' is empty"):
        ckpt.load_model(Small(8, nnx.Rngs(0)), str(tmp_path / "empty"))


def test_load_model_mismatched_module(saved_small):
    with pytest.raises(ckpt.CheckpointMismatchError,
                       match=r"does not match the template module: leaf 'l1.bias': expected shape \(16,\), got \(8,\)"):
        ckpt.load_model(Small(16, nnx.Rngs(0)), str(saved_small))


@pytest.mark.parametrize("corrupt", ["truncate-metadata", "empty-metadata", "delete-manifest"])
def test_load_model_corrupt_files(saved_small, tmp_path, corrupt):
    path = copy_tree(saved_small, tmp_path / "c")
    if corrupt == "truncate-metadata":
        with open(path / "_METADATA", "r+") as f:
            f.truncate(20)
    elif corrupt == "empty-metadata":
        (path / "_METADATA").write_text("")
    else:
        os.remove(path / "manifest.ocdbt")
    with pytest.raises(ckpt.CorruptCheckpointError, match=r"load_model: checkpoint at .* is corrupt or unreadable"):
        ckpt.load_model(Small(8, nnx.Rngs(0)), str(path))


def test_bundle_of_another_preset_is_refused_naming_the_field(bundle_dir):
    with pytest.raises(ValueError, match=r"does not match preset 'sim': config.vision.blocks: bundle has 1, preset has 2"):
        bundle_lib.load_bundle(bundle_dir, "sim")


def test_bundle_lends_the_components_whose_config_still_matches(bundle_dir, tmp_path):
    path = copy_tree(bundle_dir, tmp_path / "b")
    manifest = json.loads((path / "bundle.json").read_text())
    manifest["config"]["policy"]["width"] += 2  # the policy was trained with another policy config
    (path / "bundle.json").write_text(json.dumps(manifest))
    cfg = get_config("tiny")
    with pytest.raises(ValueError, match=r"config.policy.width: bundle has 66, preset has 64"):
        bundle_lib.read_manifest(path, cfg)
    assert bundle_lib.read_manifest(path, cfg, ("tokenizer", "world_model", "value"))["preset"] == "tiny"
    bundle_lib.load_component(path, cfg, "value")  # still loads
    with pytest.raises(ValueError, match=r"config.policy.width"):
        bundle_lib.load_component(path, cfg, "policy")


def test_bundle_written_before_a_config_field_existed_matches_its_default(bundle_dir, tmp_path):
    path = copy_tree(bundle_dir, tmp_path / "old")
    manifest = json.loads((path / "bundle.json").read_text())
    del manifest["config"]["policy"]["target_loss_weight"]  # as in bundles older than that field
    (path / "bundle.json").write_text(json.dumps(manifest))
    cfg = get_config("tiny")
    bundle_lib.load_bundle(path, "tiny")
    changed = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, target_loss_weight=1.0))
    with pytest.raises(ValueError, match=r"config.policy.target_loss_weight: the bundle predates this field, "
                                         r"the preset sets 1.0"):
        bundle_lib.read_manifest(path, changed)


def test_bundle_trained_with_overrides_reapplies_them_when_loaded(tmp_path):
    path = tmp_path / "overridden"
    bundle_lib.save_random_bundle(path, "tiny", overrides=("policy.target_loss_weight=0.5",))
    cfg, system, _ = bundle_lib.load_bundle(path, "tiny")  # no override given: the bundle's own
    assert cfg.policy.target_loss_weight == 0.5 and cfg.overrides == ("policy.target_loss_weight=0.5",)
    bundle_lib.load_bundle(path, "tiny", overrides=("steer.max_samples=3",))  # steering settings on top
    with pytest.raises(ValueError, match=r"config.policy.target_loss_weight: bundle has 0.5, preset has 0.0"):
        bundle_lib.load_bundle(path, "tiny", overrides=("policy.target_loss_weight=0.0",))


@pytest.mark.parametrize("item,err,match", [
    ("policy.nope=1", KeyError, r"override 'policy.nope': PolicyConfig has no field 'nope'; valid: \[.*'width'"),
    ("policy.width=abc", ValueError, r"override 'policy.width': expected a int like 64, got 'abc'"),
    ("train.policy.steps=1.5", ValueError, r"override 'train.policy.steps': expected a int like 30, got '1.5'"),
    ("policy=1", ValueError, r"override 'policy': policy is a PolicyConfig; set one of its fields"),
    ("policy.width.x=1", KeyError, r"PolicyConfig.width is a int, not a config with fields"),
    ("width", ValueError, r"override 'width': expected 'dotted.path=value'"),
    ("policy.target_loss_weight=-1", ValueError, r"PolicyConfig.target_loss_weight: expected a finite value >= 0"),
])
def test_config_override_errors_name_the_field(item, err, match):
    with pytest.raises(err, match=match):
        get_config("tiny", [item])


def test_config_overrides_parse_to_the_field_types():
    cfg = get_config("tiny", ["policy.target_loss_weight=1", "train.policy.steps=7", "policy.film=false",
                              'env.render.views=["left", "right", "wrist"]', "steer.max_samples=3"])
    assert cfg.policy.target_loss_weight == 1.0 and isinstance(cfg.policy.target_loss_weight, float)
    assert cfg.train.policy.steps == 7 and cfg.policy.film is False and cfg.steer.max_samples == 3
    assert cfg.env.render.views == ("left", "right", "wrist") and get_config("tiny").overrides == ()


def test_bundle_manifest_corrupt_or_wrong_version(bundle_dir, tmp_path):
    path = copy_tree(bundle_dir, tmp_path / "b")
    (path / "bundle.json").write_text('{"format_version": 1, "preset": "ti')
    with pytest.raises(ValueError, match=r"checkpoint bundle .*: bundle.json is not valid JSON"):
        bundle_lib.load_bundle(path, "tiny")
    (path / "bundle.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(ValueError, match=r"checkpoint bundle .*: format_version expected 1, got 99"):
        bundle_lib.load_bundle(path, "tiny")


def test_bundle_component_missing_or_corrupt(bundle_dir, tmp_path):
    path = copy_tree(bundle_dir, tmp_path / "b")
    shutil.rmtree(path / "value")
    with pytest.raises(FileNotFoundError, match=r"load_model: no checkpoint directory at .*value"):
        bundle_lib.load_bundle(path, "tiny")
    path = copy_tree(bundle_dir, tmp_path / "c")
    (path / "policy" / "_METADATA").write_text("{")
    with pytest.raises(ckpt.CorruptCheckpointError, match=r"checkpoint at .*policy' is corrupt or unreadable"):
        bundle_lib.load_bundle(path, "tiny")


def test_train_state_checkpoint_of_another_model_is_refused(tmp_path):
    def batch(step):
        return {"x": np.ones((2, 3), np.float32)}

    def loss(model, b, rng):
        return jnp.mean(model.l1(b["x"]) ** 2), {}

    cfg = TrainConfig(steps=2, batch_size=2, warmup_steps=0, log_every=1, ckpt_every=1)
    fit(Small(8, nnx.Rngs(0)), {"l": loss}, lambda s: "l", batch, cfg, str(tmp_path), progress=False)
    with pytest.raises(ckpt.CheckpointMismatchError,
                       match=r"checkpoint step 2 .* does not match the model/config being trained: leaf 'params.l1.bias': expected shape \(4,\), got \(8,\)"):
        fit(Small(4, nnx.Rngs(0)), {"l": loss}, lambda s: "l", batch, cfg, str(tmp_path), progress=False)


# ----------------------------------------------------------------------------- trainer inputs


def test_fit_rejects_bad_batches_and_arguments():
    def loss(model, b, rng):
        return jnp.mean(model.l1(b["x"]) ** 2), {}

    cfg = TrainConfig(steps=2, batch_size=2, warmup_steps=0)
    nan_batch = lambda s: {"x": np.array([[0, np.nan, 0], [0, 0, 0]], np.float32)}  # noqa: E731
    with pytest.raises(ValueError, match=r"get_batch\(0\)\['x'\]: expected finite values, got nan at index \(0, 1\)"):
        fit(Small(4, nnx.Rngs(0)), {"l": loss}, lambda s: "l", nan_batch, cfg, None, progress=False)
    with pytest.raises(TypeError, match=r"get_batch\(0\): expected a dict of arrays, got list"):
        fit(Small(4, nnx.Rngs(0)), {"l": loss}, lambda s: "l", lambda s: [np.zeros(3)], cfg, None, progress=False)
    with pytest.raises(TypeError, match=r"cfg: expected TrainConfig, got dict"):
        fit(Small(4, nnx.Rngs(0)), {"l": loss}, lambda s: "l", nan_batch, {"steps": 2}, None, progress=False)
    with pytest.raises(KeyError, match=r"schedule\(0\) returned 'm'; expected one of \['l'\]"):
        fit(Small(4, nnx.Rngs(0)), {"l": loss}, lambda s: "m", lambda s: {"x": np.ones((2, 3), np.float32)}, cfg,
            None, progress=False)


# ----------------------------------------------------------------------------- datasets


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    import test_resume

    path = tmp_path_factory.mktemp("data")
    test_resume.write_dataset(str(path))
    return path


def test_dataset_missing_unknown_and_wrong_dtype(tmp_path, dataset):
    with pytest.raises(FileNotFoundError, match=r"dataset '.*': no manifest.json \(is this a `dreamsteer generate --out` folder\?\)"):
        WindowLoader(tmp_path, window=2, batch_size=2)
    with pytest.raises(KeyError, match=r"WindowLoader: unknown fields \['rgb'\]; valid: \["):
        WindowLoader(dataset, window=2, batch_size=2, fields=("rgb",))
    with pytest.raises(ValueError, match=r"WindowLoader: window must be >= 1, got 0"):
        WindowLoader(dataset, window=0, batch_size=2)
    arrays, meta = shards.load_shard(dataset, "shard_00000", mmap=False)
    with pytest.raises(TypeError, match=r"episode field 'actions': expected dtype float32, got float64"):
        shards.ShardWriter(tmp_path / "w").add({**arrays, "actions": arrays["actions"].astype(np.float64)}, meta)


def test_dataset_corrupt_files(tmp_path, dataset):
    path = copy_tree(dataset, tmp_path / "d")
    f = path / "shard_00000" / "actions.npy"
    with open(f, "r+b") as fh:
        fh.truncate(os.path.getsize(f) // 2)
    with pytest.raises(ValueError, match=r"dataset shard '.*shard_00000': field file actions.npy is corrupt or truncated"):
        WindowLoader(path, window=2, batch_size=2)
    path = copy_tree(dataset, tmp_path / "e")
    (path / "shard_00001" / "meta.json").write_text("[{")
    with pytest.raises(ValueError, match=r"dataset shard '.*shard_00001': meta.json is not valid JSON"):
        WindowLoader(path, window=2, batch_size=2)
    (path / "manifest.json").write_text("")
    with pytest.raises(ValueError, match=r"dataset '.*': manifest.json is not valid JSON"):
        WindowLoader(path, window=2, batch_size=2)


# ----------------------------------------------------------------------------- command line


@pytest.mark.parametrize("argv, needle", [
    (["train", "critic"], "critic"),
    (["eval", "--method", "best"], "best"),
    (["eval", "--trials", "many"], "many"),
    (["generate", "--kind", "random_walk"], "random_walk"),
    (["demo", "--preset", "huge"], "huge"),
], ids=["train-unknown-model", "eval-unknown-method", "eval-trials-not-int", "generate-unknown-kind", "demo-unknown-preset"])
def test_cli_rejects_bad_choices_before_any_work(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        cli_main(argv)
    assert e.value.code == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize("argv, err, message", [
    (["train", "policy"], ValueError, r"train: no --data folders given"),
    (["train", "policy", "--data", "/nonexistent/ds"], FileNotFoundError, r"dataset '/nonexistent/ds': no manifest.json"),
    (["train", "policy", "--data", "/nonexistent/ds", "--steps", "0"], ValueError, r"TrainConfig.steps: expected >= 1, got 0"),
    (["train", "world-model", "--data", "/nonexistent/ds", "--out", "/nonexistent/run"], FileNotFoundError,
     r"frozen tokenizer: no checkpoint at '/nonexistent/run/tokenizer'; train it first"),
    (["eval", "--preset", "tiny"], FileNotFoundError, r"checkpoint bundle '.*checkpoints/tiny': no bundle.json"),
    (["eval", "--trials", "0"], ValueError, r"eval --trials: expected >= 1, got 0"),
    (["eval", "--num-samples", "0"], ValueError, r"eval --num-samples: expected >= 1, got 0"),
    (["generate", "--episodes", "0"], ValueError, r"generate: episodes and batch must be >= 1, got 0 and 64"),
    (["generate", "--split", "nope", "--episodes", "1"], KeyError, r"unknown task 'nope'; valid tasks: policy_train"),
    (["generate", "--objects", "/nonexistent/objects.yaml"], FileNotFoundError, r"objects file not found: /nonexistent/objects.yaml"),
], ids=["train-no-data", "train-missing-data", "train-steps-0", "train-wm-no-tokenizer", "eval-no-bundle",
        "eval-trials-0", "eval-samples-0", "generate-episodes-0", "generate-unknown-split", "generate-missing-objects"])
def test_cli_train_and_eval_errors(argv, err, message):
    with pytest.raises(err, match=message):
        cli_main(argv)


def test_cli_eval_with_a_bundle_of_another_preset_or_an_unknown_task(bundle_dir):
    with pytest.raises(ValueError, match=r"does not match preset 'sim': config.vision.blocks: bundle has 1, preset has 2"):
        cli_main(["eval", "--preset", "sim", "--checkpoints", str(bundle_dir)])
    with pytest.raises(KeyError, match=r"unknown task 'nope'; valid tasks: policy_train"):
        cli_main(["eval", "--preset", "tiny", "--checkpoints", str(bundle_dir), "--task", "nope"])


def test_cli_eval_overrides_reach_the_steering_step_and_model_fields_are_refused(bundle_dir, monkeypatch):
    from dreamsteer_jax.eval import closed_loop

    class Captured(Exception):
        pass

    def capture(env, system, params, steer_cfg, execute_steps, *args, **kwargs):
        raise Captured(steer_cfg, execute_steps)

    monkeypatch.setattr(closed_loop, "run_episodes", capture)
    with pytest.raises(Captured) as e:
        cli_main(["eval", "--preset", "tiny", "--checkpoints", str(bundle_dir), "--method", "primitives+steer",
                  "--override", "steer.primitive_displacement=0.05", "execute_steps=3"])
    steer_cfg, execute_steps = e.value.args
    assert steer_cfg.primitive_displacement == 0.05 and execute_steps == 3 and steer_cfg.scorer == "world_model"
    with pytest.raises(ValueError, match=r"config.vision.blocks: bundle has 1, preset has 2"):
        cli_main(["eval", "--preset", "tiny", "--checkpoints", str(bundle_dir), "--override", "vision.blocks=2"])


def test_label_only_scenes_need_a_simulated_task_and_the_localisation_head(tmp_path):
    import json

    from dreamsteer_jax.data.shards import FORMAT_VERSION
    from dreamsteer_jax.train import entry

    imported = tmp_path / "imported"
    imported.mkdir()
    (imported / "manifest.json").write_text(json.dumps({"format_version": FORMAT_VERSION, "config": {"source": "import"}}))
    cfg = get_config("tiny", ["policy.target_loss_weight=1.0", "train.policy_scenes=4"])
    with pytest.raises(ValueError, match=r"train.policy_scenes=4: .* records task None .*set train.policy_scenes=0"):
        entry._policy_scenes(cfg, [str(imported)], seed=0, progress=False)
    with pytest.raises(ValueError, match=r"train.policy_scenes=4 trains the policy's localisation head; "
                                         r"set policy.target_loss_weight > 0"):
        entry._policy_scenes(get_config("tiny", ["train.policy_scenes=4"]), [str(imported)], seed=0, progress=False)
    assert entry._policy_scenes(get_config("tiny"), [str(imported)], seed=0, progress=False) is None
    with pytest.raises(ValueError, match=r"TrainSchedule.policy_scenes: expected >= 0, got -1"):
        get_config("tiny", ["train.policy_scenes=-1"])


def test_warm_start_adds_new_parameters_and_refuses_reshaped_ones(tmp_path):
    path = tmp_path / "base"
    bundle_lib.save_random_bundle(path, "tiny", seed=0)
    base_cfg = get_config("tiny")
    base = bundle_lib.load_component(path, base_cfg, "world_model")
    same = bundle_lib.warm_start_component(path, "tiny", base_cfg, "world_model")
    np.testing.assert_array_equal(same.vis_in.kernel[...], base.vis_in.kernel[...])
    grown = bundle_lib.warm_start_component(path, "tiny", get_config("tiny", ["world_model.patch_embed=true"]),
                                            "world_model")
    np.testing.assert_array_equal(grown.vis_in.kernel[...], base.vis_in.kernel[...])
    np.testing.assert_array_equal(grown.blocks.mlp.fc1.kernel[...], base.blocks.mlp.fc1.kernel[...])
    assert not np.any(grown.patch_embed[...])
    with pytest.raises(ValueError, match=r"world_model parameter .*: expected shape"):
        bundle_lib.warm_start_component(path, "tiny", get_config("tiny", ["world_model.control_hidden=32"]),
                                        "world_model")


def test_warm_start_of_a_model_with_layer_lists(tmp_path):
    """The value model keeps its conv stack in a list (integer path entries); warm-starting it
    under a training-only config change (the bundle predates the field) keeps every weight."""
    path = tmp_path / "base"
    bundle_lib.save_random_bundle(path, "tiny", seed=0)
    base = bundle_lib.load_component(path, get_config("tiny"), "value")
    warm = bundle_lib.warm_start_component(path, "tiny", get_config("tiny", ["value.decoding_pair_fraction=0.2"]),
                                           "value")
    for a, b in zip(jax.tree.leaves(nnx.state(base, nnx.Param)), jax.tree.leaves(nnx.state(warm, nnx.Param))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
