"""Numerical health: world-model rollouts stay finite over random in-bounds action chunks
(hypothesis), and the trainer's NaN/inf guards and loss-spike / gradient-norm metrics."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models import world_model as wm_lib
from dreamsteer_jax.sim.env import PRESETS as ENV_PRESETS
from dreamsteer_jax.train import trainer
from dreamsteer_jax.train.trainer import NonFiniteError, TrainConfig, fit

# ----------------------------------------------------------------------------- world model

WCFG = wm_lib.PRESETS["tiny"]
H, C = 10, 3
ENV = ENV_PRESETS["tiny"]
MAX_T, MAX_R = ENV.max_translation, ENV.max_rotation


@pytest.fixture(scope="module")
def wm_rollout():
    """The tiny world model with random weights (output head made non-zero, so predictions move)
    and one jitted candidate rollout from a fixed context frame."""
    model = wm_lib.WorldModel(WCFG, rngs=nnx.Rngs(0))
    model.out_proj.kernel[...] = 0.3 * jax.random.normal(jax.random.key(1), model.out_proj.kernel.shape)
    params = ModelParams.of(model)
    z0 = jax.random.normal(jax.random.key(2), (1, WCFG.num_views, WCFG.num_patches, WCFG.latent_dim))
    view_mask = jnp.array([True, False, True])
    ctx = {"actions": jnp.zeros((0, 7)), "ee_pos": jnp.array([[0.5, 0.0, 0.3]]),
           "ee_quat": jnp.array([[0.0, 1.0, 0.0, 0.0]]), "gripper_width": jnp.array([[0.08]])}
    run = jax.jit(lambda chunks: wm_lib.rollout_candidates(params, z0, ctx, chunks, view_mask))
    return run


def in_bounds(raw: np.ndarray) -> np.ndarray:
    """Maps raw draws in [-1, 1] to actions within the env bounds: translation per axis
    <= max_translation, rotation-vector norm <= max_rotation, gripper in [0, 1]."""
    raw = np.asarray(raw, np.float32)
    dp = raw[..., :3] * MAX_T
    rot = raw[..., 3:6] * MAX_R
    norm = np.linalg.norm(rot, axis=-1, keepdims=True)
    rot = rot * np.minimum(1.0, MAX_R / np.maximum(norm, 1e-9))
    grip = (raw[..., 6:7] + 1.0) / 2.0
    return np.concatenate([dp, rot, grip], -1).astype(np.float32)


unit = st.floats(-1.0, 1.0, allow_nan=False, width=32)
corner = st.sampled_from([-1.0, 0.0, 1.0])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=hnp.arrays(np.float32, (C, H, 7), elements=st.one_of(unit, corner)))
def test_world_model_rollouts_stay_finite_within_action_bounds(wm_rollout, raw):
    chunks = in_bounds(raw)
    assert np.abs(chunks[..., :3]).max() <= MAX_T + 1e-7
    assert np.linalg.norm(chunks[..., 3:6], axis=-1).max() <= MAX_R + 1e-6
    out = np.asarray(wm_rollout(jnp.asarray(chunks)))
    assert out.shape == (C, H, WCFG.num_views, WCFG.num_patches, WCFG.latent_dim)
    assert np.isfinite(out).all()
    assert not out[:, :, 1].any()  # the masked view stays zero


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_world_model_rollout_finite_at_the_bounds_for_the_whole_horizon(wm_rollout, sign):
    # The most extreme chunk: every step at the translation/rotation bound, in one direction.
    chunks = in_bounds(np.full((C, H, 7), sign, np.float32))
    out = np.asarray(wm_rollout(jnp.asarray(chunks)))
    assert np.isfinite(out).all()


# ----------------------------------------------------------------------------- trainer guards


class Lin(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.l = nnx.Linear(3, 1, rngs=rngs)

    def __call__(self, x):
        return self.l(x)[..., 0]


W = np.array([1.0, -2.0, 0.5], np.float32)


def batch_with(bad_steps=(), spike_steps=(), spike=30.0):
    def get_batch(step):
        rs = np.random.default_rng(step)
        x = rs.normal(size=(8, 3)).astype(np.float32)
        if step in bad_steps:
            x[0, 0] = np.nan
        scale = np.float32(spike if step in spike_steps else 1.0)
        return {"x": x, "y": x @ W, "scale": np.full((8,), scale, np.float32)}

    return get_batch


def mse(model, batch, rng):
    err = model(batch["x"]) - batch["y"]
    return jnp.mean(err**2 * batch["scale"]), {"abs_err": jnp.mean(jnp.abs(err))}


CFG = TrainConfig(steps=12, batch_size=8, lr=1e-2, warmup_steps=0, log_every=4, ckpt_every=4)


def params_of(model):
    return jax.tree.map(np.asarray, nnx.to_pure_dict(nnx.state(model, nnx.Param)))


def run(cfg, get_batch, out=None):
    return fit(Lin(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", get_batch, cfg, out, progress=False)


def test_health_metrics_are_logged():
    _, hist = run(CFG, batch_with())
    for key in ("grad_norm", "grad_norm_max", "loss_spike", "loss_spike_max", "nonfinite_steps", "nonfinite_total"):
        assert key in hist[-1], key
    assert hist[0]["nonfinite_steps"] == 0 and hist[-1]["nonfinite_total"] == 0
    assert all(r["grad_norm_max"] >= r["grad_norm"] for r in hist)


def test_loss_spike_is_flagged_in_its_window():
    _, hist = run(CFG, batch_with(spike_steps=(5,)))  # step index 5 -> logged step 6, window 5..8
    by_step = {r["step"]: r for r in hist}
    assert by_step[8]["loss_spike_max"] > 5.0
    assert by_step[4]["loss_spike_max"] < 3.0 and by_step[12]["loss_spike_max"] < 3.0


def test_nonfinite_off_applies_the_update_and_counts_it():
    model, hist = run(CFG, batch_with(bad_steps=(6,)))
    # the NaN reaches the parameters, so every later update is non-finite too
    assert [r["nonfinite_steps"] for r in hist] == [0, 2, 4]
    assert hist[-1]["nonfinite_total"] == 6
    assert not all(np.isfinite(x).all() for x in jax.tree.leaves(params_of(model)))  # NaN got in


def test_nonfinite_skip_drops_the_update_and_counts_it(tmp_path):
    cfg = TrainConfig(**{**CFG.__dict__, "nonfinite": "skip"})
    model, hist = run(cfg, batch_with(bad_steps=(2, 6)), str(tmp_path))
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(params_of(model)))
    assert [r["nonfinite_steps"] for r in hist] == [1, 1, 0]
    assert hist[-1]["nonfinite_total"] == 2
    assert all(np.isfinite(r["loss"]) for r in hist)
    # A resumed run continues the count from metrics.jsonl.
    cfg2 = TrainConfig(**{**cfg.__dict__, "steps": 16})
    _, hist2 = run(cfg2, batch_with(bad_steps=(2, 6, 13)), str(tmp_path))
    assert hist2[0]["step"] == 16 and hist2[-1]["nonfinite_total"] == 3


def test_nonfinite_skip_keeps_the_previous_state_exactly():
    cfg = TrainConfig(**{**CFG.__dict__, "nonfinite": "skip"})
    model = Lin(nnx.Rngs(0))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    tx = trainer.make_optimizer(cfg)
    step = jax.jit(trainer._make_update(graphdef, mse, tx, cfg, 0))
    update = lambda state, health, batch, rng: step(state, health, batch, rng, cfg.steps)  # noqa: E731
    state = trainer.TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rest=rest)
    health = trainer.init_health(1)
    state, health, m = update(state, health, batch_with()(0), jax.random.key(0))
    assert m["nonfinite"] == 0
    new, health, m = update(state, health, batch_with(bad_steps=(1,))(1), jax.random.key(1))
    assert m["nonfinite"] == 1 and health["nonfinite_steps"] == 1 and int(new.step) == 2
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)),
                        (new.params, new.opt_state), (state.params, state.opt_state))
    assert all(jax.tree.leaves(same))


def test_nonfinite_raise_names_the_metric_and_keeps_the_last_checkpoint(tmp_path):
    cfg = TrainConfig(**{**CFG.__dict__, "nonfinite": "raise"})
    with pytest.raises(NonFiniteError, match=r"non-finite training metric at step 7 \(objective 'mse'\): loss=nan"):
        run(cfg, batch_with(bad_steps=(6,)), str(tmp_path))
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["4"]
    with open(tmp_path / "metrics.jsonl") as f:
        assert [json.loads(ln)["step"] for ln in f] == [4]


def test_nonfinite_policy_is_validated():
    with pytest.raises(ValueError, match=r"TrainConfig\.nonfinite: expected one of \('off', 'skip', 'raise'\), got 'ignore'"):
        TrainConfig(nonfinite="ignore")
