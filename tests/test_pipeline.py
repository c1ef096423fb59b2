"""The one-jit steering step on the tiny preset with random weights."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamsteer_jax.models import policy as policy_lib, text as text_lib, value as value_lib, vision as vision_lib
from dreamsteer_jax.models import world_model as wm_lib
from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE
from dreamsteer_jax.steer.pipeline import METHODS, SteerParams, SteerSystem, make_steer, method, method_config
from dreamsteer_jax.types import Observation


@pytest.fixture(scope="module")
def system_and_params():
    key = jax.random.key(0)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    policy = policy_lib.FlowPolicy(policy_lib.PRESETS["tiny"])
    vision = vision_lib.ConvTokenizer(vision_lib.PRESETS["tiny"])
    critic = value_lib.ValueCritic(value_lib.PRESETS["tiny"])
    params = SteerParams(
        policy=policy.init(k1), vision=vision.init(k2),
        world_model=wm_lib.init_world_model(wm_lib.PRESETS["tiny"], k3), value=critic.init(k4),
    )
    return SteerSystem(policy=policy, vision=vision, value=critic), params


def _obs(seed=0):
    rng = np.random.default_rng(seed)
    return Observation(
        images=jnp.asarray(rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)),
        view_mask=jnp.asarray([True, False, True]),
        joint_pos=jnp.asarray([0.0, -0.78, 0.0, -2.35, 0.0, 1.57, 0.78], jnp.float32),
        ee_pos=jnp.asarray([0.4, 0.0, 0.3], jnp.float32),
        ee_quat=jnp.asarray([0.0, 1.0, 0.0, 0.0], jnp.float32),
        gripper_width=jnp.asarray([0.08], jnp.float32),
    )


def _tokens():
    tok = text_lib.Tokenizer.from_config(text_lib.PRESETS["tiny"])
    return jnp.asarray(tok.encode("Pick up the red cube and place it into the brown box.")[0])


@pytest.fixture(scope="module")
def full_step(system_and_params):
    system, _ = system_and_params
    cfg, _ = method_config("full", return_imagined=True)
    return cfg, jax.jit(make_steer(system, cfg))


def test_full_step_shapes_and_masking(system_and_params, full_step):
    _, params = system_and_params
    cfg, steer = full_step
    out = steer(params, _obs(), _tokens(), jax.random.key(1), jnp.int32(3), method("full")[1])
    c = cfg.num_candidates
    chex.assert_shape(out.candidates.actions, (c, cfg.horizon, 7))
    chex.assert_shape(out.scores, (c,))
    chex.assert_shape(out.imagined, (c, cfg.horizon, 32, 32, 3))
    assert out.imagined.dtype == jnp.uint8
    valid = np.asarray(out.candidates.valid)
    np.testing.assert_array_equal(valid, [True] * 3 + [False] * 2 + [True] * 8)
    assert np.all(np.isneginf(np.asarray(out.scores)[~valid]))
    assert valid[int(out.chosen)]
    assert int(out.chosen) == int(np.argmax(np.asarray(out.scores)))
    np.testing.assert_array_equal(out.chosen_actions, out.candidates.actions[out.chosen])
    assert (np.asarray(out.candidates.source)[5:] >= SOURCE_PRIMITIVE).all()


def test_traces_once_per_shape(system_and_params, full_step):
    _, params = system_and_params
    _, steer = full_step
    for k, name in ((1, "full"), (5, "policy"), (2, "random"), (3, "primitives+steer")):
        # the live K and the method flags are traced: no recompiles
        steer(params, _obs(k), _tokens(), jax.random.key(k), jnp.int32(k), method(name)[1])
    assert steer._cache_size() == 1


def test_trace_guard_counts_per_function_object():
    """checks.max_traces (steer's recompile guard) raises past n traces of ONE function object;
    another object from the same factory (another config's steer) has its own budget."""
    from dreamsteer_jax.checks import max_traces

    def factory():
        @max_traces(n=2)
        def f(x):
            return x * 2

        return f

    f, g = factory(), factory()
    f(jnp.ones(1))  # eager: not a trace
    jax.jit(f)(jnp.ones(1))
    jax.jit(f)(jnp.ones(2))
    jax.jit(g)(jnp.ones(3))  # a third shape, but g's first trace
    with pytest.raises(AssertionError, match="traced 3 times, expected at most 2"):
        jax.jit(f)(jnp.ones(3))


def test_vmap_over_envs_matches_single(system_and_params, full_step):
    _, params = system_and_params
    _, steer = full_step
    obs = jax.tree.map(lambda *x: jnp.stack(x), _obs(0), _obs(1))
    rngs = jax.random.split(jax.random.key(3), 2)
    tokens = jnp.stack([_tokens(), _tokens()])
    meth = method("full")[1]
    batched = jax.jit(jax.vmap(steer, in_axes=(None, 0, 0, 0, None, None)))
    out = batched(params, obs, tokens, rngs, jnp.int32(5), meth)
    for i in range(2):
        single = steer(params, jax.tree.map(lambda x: x[i], obs), tokens[i], rngs[i], jnp.int32(5), meth)
        np.testing.assert_allclose(out.scores[i], single.scores, rtol=1e-4, atol=1e-4)
        assert int(out.chosen[i]) == int(single.chosen)


def test_score_chunk_does_not_change_scores(system_and_params, full_step):
    """Scoring one candidate at a time (the default, lax.map) equals scoring all at once (vmap).
    (Chunks of k > 1 are jax.lax.map's own batch_size path; not compiled here to save CPU time.)"""
    _, params = system_and_params
    cfg, steer = full_step
    assert cfg.score_chunk == 1
    args = (params, _obs(), _tokens(), jax.random.key(4), jnp.int32(5), method("full")[1])
    ref = steer(*args)
    for chunk in (0,):
        other = jax.jit(make_steer(system_and_params[0], dataclasses.replace(cfg, score_chunk=chunk)))(*args)
        np.testing.assert_allclose(other.scores, ref.scores, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(other.imagined, ref.imagined)
        assert int(other.chosen) == int(ref.chosen)


def test_more_compiled_slots_give_the_same_live_candidates(system_and_params, full_step):
    """The K sweep runs a K in the smallest compiled slot count >= K (steering_tables.slots_for):
    K = 3 live samples in 8 slots must be the same 3 samples, primitives and scores as in 5 slots.
    Equal up to float rounding only: a batched policy sample of another K rounds differently (on the
    sim bundle ~5e-7 in the actions and up to ~4e-4 in the scores, which decoding to uint8 amplifies)."""
    system, params = system_and_params
    cfg, steer = full_step
    wide_cfg = dataclasses.replace(cfg, max_samples=8)
    wide = jax.jit(make_steer(system, wide_cfg))
    args = (_obs(2), _tokens(), jax.random.key(6), jnp.int32(3), method("full")[1])
    ref, out = steer(params, *args), wide(params, *args)
    live = np.r_[0:3, cfg.max_samples:cfg.num_candidates]  # 3 samples, then the 8 primitives
    live_wide = np.r_[0:3, wide_cfg.max_samples:wide_cfg.num_candidates]
    np.testing.assert_array_equal(np.asarray(out.candidates.valid), [True] * 3 + [False] * 5 + [True] * 8)
    np.testing.assert_allclose(out.candidates.actions[live_wide], ref.candidates.actions[live], atol=1e-5)
    np.testing.assert_allclose(out.scores[live_wide], ref.scores[live], atol=1e-3)
    np.testing.assert_array_equal(out.candidates.source[live_wide], ref.candidates.source[live])
    assert live_wide.tolist().index(int(out.chosen)) == live.tolist().index(int(ref.chosen))


def test_bf16_rollout_matches_float32_within_bf16_tolerance(system_and_params):
    """SteerConfig.world_model_dtype="bfloat16" rolls out in bf16 (parameters and context cast
    inside the step) and returns float32 latents close to the float32 rollout."""
    from dreamsteer_jax.steer.pipeline import imagine_latents

    system, params = system_and_params
    obs = _obs()
    z0 = system.vision.encode(params.vision, obs.images)
    actions = 0.01 * jax.random.normal(jax.random.key(5), (3, 4, 7))
    run = jax.jit(lambda d: imagine_latents(system, params, obs, z0, actions, d), static_argnums=0)
    ref, low = run("float32"), run("bfloat16")
    assert low.dtype == jnp.float32 and low.shape == ref.shape
    scale = float(jnp.std(ref))
    assert float(jnp.max(jnp.abs(low - ref))) < 0.1 * scale  # bf16 keeps ~3 significant digits
    assert float(jnp.max(jnp.abs(low - ref))) > 0.0  # it did run in a lower precision


@pytest.mark.parametrize("name", ["policy", "random", "primitives+steer"])
def test_method_flags(system_and_params, full_step, name):
    _, params = system_and_params
    _, steer = full_step
    out = steer(params, _obs(), _tokens(), jax.random.key(2), jnp.int32(5), method(name)[1])
    flags = METHODS[name][1]
    valid = np.asarray(out.candidates.valid)
    np.testing.assert_array_equal(valid[:5], flags["use_policy"])
    np.testing.assert_array_equal(valid[5:], flags["use_primitives"])
    if name == "policy":
        assert int(out.chosen) == 0
    else:
        assert valid[int(out.chosen)]


def test_scorer_none_compiles_without_world_model(system_and_params, full_step):
    """Methods that ignore the scores (policy, random) make the same choice from the same rng
    without the world model (steering_tables runs them that way, paired with the scored rows)."""
    system, params = system_and_params
    cfg, meth = method_config("random")
    assert cfg.scorer == "none"
    none_step = jax.jit(make_steer(system, dataclasses.replace(cfg, return_imagined=True)))
    for name in ("random", "policy"):
        args = (params, _obs(), _tokens(), jax.random.key(2), jnp.int32(5), method(name)[1])
        out, scored = none_step(*args), full_step[1](*args)
        assert np.asarray(out.candidates.valid)[int(out.chosen)]
        assert int(out.chosen) == int(scored.chosen)
        np.testing.assert_array_equal(out.chosen_actions, scored.chosen_actions)


def test_config_errors():
    with pytest.raises(KeyError, match="method 'best' unknown"):
        method_config("best")
    with pytest.raises(ValueError, match="scorer: expected one of"):
        method_config("full", scorer="imagine")
    with pytest.raises(ValueError, match="max_samples: expected >= 1, got 0"):
        method_config("full", max_samples=0)
    with pytest.raises(ValueError, match="world_model_dtype: expected one of .*got 'float16'"):
        method_config("full", world_model_dtype="float16")


def test_value_training_imagines_a_window_as_the_steering_step_does(system_and_params, full_step):
    """train.value_train.world_model_imagine: the clip of a window whose first frame is the
    observation and whose actions are a candidate's chunk is that candidate's imagined frames,
    after the observation through the tokenizer (what the critic scores at deployment)."""
    from dreamsteer_jax.train.value_train import world_model_imagine

    system, params = system_and_params
    cfg, steer = full_step
    obs = _obs(3)
    out = steer(params, obs, _tokens(), jax.random.key(2), jnp.int32(3), method("full")[1])
    h, c = cfg.horizon, 1
    window = {k: np.repeat(np.asarray(getattr(obs, k))[None, None], h + 2, axis=1)
              for k in ("images", "view_mask", "joint_pos", "ee_pos", "ee_quat", "gripper_width")}
    window["actions"] = np.zeros((1, h + 2, 7), np.float32)
    window["actions"][0, :h] = np.asarray(out.candidates.actions[c])
    imagine = world_model_imagine(system.vision, params.vision, params.world_model, cfg)
    clip = imagine(window)
    assert clip.shape == (1, h + 1, 32, 32, 3) and clip.dtype == np.uint8
    current = system.vision.decode(params.vision, system.vision.encode(params.vision, obs.images))[cfg.score_view]
    np.testing.assert_array_equal(clip[0, 0], np.asarray(jnp.clip(jnp.round(current * 255), 0, 255).astype(jnp.uint8)))
    diff = np.abs(clip[0, 1:].astype(int) - np.asarray(out.imagined[c]).astype(int))
    assert diff.max() <= 1 and diff.mean() < 0.01  # one rollout vs 13 batched: last-bit rounding at most
    with pytest.raises(ValueError, match="T >= horizon \\+ 1 = 11"):
        imagine({k: v[:, :5] for k, v in window.items()})
