"""World model: shapes, causality, cache == recompute, view masks, candidate vmap, tracing,
input validation, and the sim/paper presets by abstract evaluation."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st

from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models import world_model as wm

CFG = wm.PRESETS["tiny"]
V, P, DX = CFG.num_views, CFG.num_patches, CFG.latent_dim
STATE_FIELDS = ("ee_pos", "ee_quat", "gripper_width")
FAST = settings(max_examples=8, deadline=None)


def latents(t: int, seed: int = 0) -> jax.Array:
    return jax.random.normal(jax.random.key(seed), (t, V, P, DX))


def controls(t_act: int, t_state: int | None = None, seed: int = 0) -> dict:
    rs = np.random.default_rng(seed)
    t_state = t_act if t_state is None else t_state
    q = rs.normal(size=(t_state, 4))
    return {
        "actions": jnp.asarray(np.concatenate([rs.normal(0, 0.02, (t_act, 6)), rs.uniform(size=(t_act, 1))], 1), jnp.float32),
        "ee_pos": jnp.asarray(rs.normal(0.4, 0.1, (t_state, 3)), jnp.float32),
        "ee_quat": jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), jnp.float32),
        "gripper_width": jnp.asarray(rs.uniform(0, 0.08, (t_state, 1)), jnp.float32),
    }


ALL = jnp.ones(V, bool)


@pytest.fixture(scope="module")
def params() -> ModelParams:
    model = wm.WorldModel(CFG, rngs=nnx.Rngs(0))
    # the residual head starts at zero (predict "no change"); randomise it so outputs depend on inputs
    model.out_proj.kernel[...] = 0.2 * jax.random.normal(jax.random.key(1), model.out_proj.kernel.shape)
    return ModelParams.of(model)


@pytest.fixture(scope="module")
def fns():
    return dict(
        forward=jax.jit(wm.forward),
        rollout=jax.jit(wm.rollout),
        recompute=jax.jit(wm.rollout_recompute),
        candidates=jax.jit(wm.rollout_candidates),
        vrollout=jax.jit(jax.vmap(wm.rollout, in_axes=(None, None, 0, None))),
        prefill=jax.jit(wm.prefill),
        step=jax.jit(wm.step),
    )


def test_shapes(params, fns):
    z, ctl = latents(6), controls(6)
    chex.assert_shape(fns["forward"](params, z, ctl, ALL), (6, V, P, DX))
    chex.assert_shape(fns["rollout"](params, z[:3], controls(3 - 1 + 5, 3), ALL), (5, V, P, DX))
    cache = fns["prefill"](params, z[:3], controls(3), ALL)
    chex.assert_shape(cache.vis.k, (CFG.layers, CFG.context, V * P, CFG.heads, CFG.head_dim))
    chex.assert_shape(cache.ctl.k, (CFG.layers, CFG.context, 4, CFG.heads, CFG.head_dim))
    assert int(cache.t) == 3
    one = {k: v[0] for k, v in controls(1).items()}
    z_next, cache2 = fns["step"](params, cache, z[3], one)
    chex.assert_shape(z_next, (V, P, DX))
    assert int(cache2.t) == 4 and 3 in np.asarray(cache2.vis.pos)


def test_untrained_model_predicts_no_change(fns):
    fresh = wm.init_world_model(CFG, jax.random.key(3))  # zero-initialised residual head
    z = latents(6)
    np.testing.assert_allclose(fns["forward"](fresh, z, controls(6), ALL), z, atol=1e-6)


@given(t=st.integers(0, 4), seed=st.integers(0, 50))
@FAST
def test_causality(params, fns, t, seed):
    z, ctl = latents(6), controls(6)
    out = fns["forward"](params, z, ctl, ALL)
    z2 = z.at[t + 1 :].add(jax.random.normal(jax.random.key(seed), z[t + 1 :].shape))
    ctl2 = {k: v.at[t + 1 :].add(0.3) for k, v in ctl.items()}
    out2 = fns["forward"](params, z2, ctl2, ALL)
    np.testing.assert_allclose(out[: t + 1], out2[: t + 1], atol=1e-5)
    assert not np.allclose(out[t + 1 :], out2[t + 1 :], atol=1e-3)


# (4, 9): 4 + 9 - 1 = 12 frames > T_c = 8, the ring wraps while stepping; (10, 2): 9 context frames
# > 8 slots, it wraps during the prefill already
@pytest.mark.parametrize("tctx,h", [(1, 4), (4, 9), (10, 2)])
@given(seed=st.integers(0, 10_000))
@settings(max_examples=4, deadline=None)
def test_cached_rollout_equals_recompute(params, fns, tctx, h, seed):
    z, ctl = latents(tctx, seed=seed), controls(tctx - 1 + h, tctx, seed=seed)
    cached = fns["rollout"](params, z, ctl, ALL)
    recomputed = fns["recompute"](params, z, ctl, ALL)
    chex.assert_shape(cached, (h, V, P, DX))
    np.testing.assert_allclose(cached, recomputed, rtol=1e-4, atol=1e-4)
    assert float(jnp.std(cached[-1] - cached[0])) > 1e-3  # the rollout really evolves


def test_one_step_rollout_is_the_last_teacher_forced_prediction(params, fns):
    z, ctl = latents(5), controls(5)
    np.testing.assert_allclose(
        fns["rollout"](params, z, ctl, ALL)[0], fns["forward"](params, z, ctl, ALL)[-1], rtol=1e-5, atol=1e-5
    )


@given(absent=st.integers(0, V - 1), seed=st.integers(0, 10_000))
@settings(max_examples=4, deadline=None)
def test_masked_views_do_not_change_present_views(params, fns, absent, seed):
    mask = ALL.at[absent].set(False)
    keep = [v for v in range(V) if v != absent]
    z, ctl = latents(5, seed), controls(5, seed=seed)
    noise = jax.random.normal(jax.random.key(seed + 1), z[:, absent].shape)
    out = fns["forward"](params, z, ctl, mask)
    out2 = fns["forward"](params, z.at[:, absent].set(noise), ctl, mask)
    np.testing.assert_allclose(out[:, keep], out2[:, keep], atol=1e-5)
    np.testing.assert_array_equal(out[:, absent], 0.0)
    rc = controls(2 + 4, 3, seed=seed)
    r1 = fns["rollout"](params, z[:3], rc, mask)
    r2 = fns["rollout"](params, z[:3].at[:, absent].set(noise[:3]), rc, mask)
    np.testing.assert_allclose(r1[:, keep], r2[:, keep], atol=1e-5)
    # the view does matter when present
    assert not np.allclose(out[:, keep], fns["forward"](params, z, ctl, ALL)[:, keep], atol=1e-4)


@given(seed=st.integers(0, 10_000))
@settings(max_examples=3, deadline=None)
def test_vmap_over_candidates_equals_loop(params, fns, seed):
    tctx, h, c = 3, 5, 3
    z = latents(tctx, seed)
    base = controls(tctx - 1 + h, tctx, seed=seed)
    chunks = jnp.stack([base["actions"][tctx - 1 :] * s for s in (1.0, -1.0, 2.0)])
    per = [dict(base, actions=jnp.concatenate([base["actions"][: tctx - 1], ch])) for ch in chunks]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *per)
    batched = fns["vrollout"](params, z, stacked, ALL)
    loop = jnp.stack([fns["rollout"](params, z, p, ALL) for p in per])
    # float32: batched and per-candidate matmuls reduce in different orders; over 5 imagined
    # steps that reaches ~1e-5 absolute on entries of order 1 (1.1e-5 seen in a suite run)
    np.testing.assert_allclose(batched, loop, rtol=1e-5, atol=5e-5)
    ctx = dict(base, actions=base["actions"][: tctx - 1])
    shared = fns["candidates"](params, z, ctx, chunks, ALL)
    chex.assert_shape(shared, (c, h, V, P, DX))
    np.testing.assert_allclose(shared, loop, rtol=1e-4, atol=1e-4)
    assert not np.allclose(loop[0], loop[1], atol=1e-3)
    # SteerConfig.rollout_unroll: unrolling the step loop (partly or wholly) computes the same
    for unroll in (2, h):
        unrolled = jax.jit(functools.partial(wm.rollout_candidates, unroll=unroll))(params, z, ctx, chunks, ALL)
        np.testing.assert_allclose(unrolled, shared, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("tctx,h,segments", [(1, 5, 2), (3, 8, 3)])  # the second wraps the 8-slot ring
def test_ring_segments_read_only_filled_slots_and_compute_the_same(params, tctx, h, segments):
    # steer_latency --ring-segments: scans that attend only the filled ring slots equal one scan
    z = latents(tctx, 7)
    base = controls(tctx - 1 + h, tctx, seed=7)
    chunks = jnp.stack([base["actions"][tctx - 1 :] * s for s in (1.0, -0.5)])
    ctx = dict(base, actions=base["actions"][: tctx - 1])
    whole = jax.jit(wm.rollout_candidates).lower(params, z, ctx, chunks, ALL)
    lowered = jax.jit(functools.partial(wm.rollout_candidates, ring_segments=segments)).lower(params, z, ctx, chunks, ALL)
    np.testing.assert_allclose(lowered.compile()(params, z, ctx, chunks, ALL),
                               whole.compile()(params, z, ctx, chunks, ALL), rtol=1e-5, atol=1e-5)
    loops = lambda low: low.as_text().count("stablehlo.while")  # noqa: E731
    assert loops(lowered) == loops(whole) + segments - 1  # the step scan became one scan per segment
    with pytest.raises(ValueError, match=r"ring_segments: expected an int >= 1, got 0"):
        wm.rollout_candidates(params, z, ctx, chunks, ALL, ring_segments=0)


def test_ring_attention_reduce_computes_the_same(params):
    # WorldModelConfig.ring_attention / steer_latency --ring-attention: the same parameters through
    # attention.attend_one_query instead of attention.attend give the same rollouts
    tctx, h = 3, 8  # 2 context frames + 8 steps: the 8-slot ring wraps
    z = latents(tctx, 11)
    base = controls(tctx - 1 + h, tctx, seed=11)
    chunks = jnp.stack([base["actions"][tctx - 1 :] * s for s in (1.0, -0.5, 2.0)])
    ctx = dict(base, actions=base["actions"][: tctx - 1])
    cfg = dataclasses.replace(CFG, ring_attention="reduce")
    graphdef, _ = nnx.split(wm.WorldModel(cfg, rngs=nnx.Rngs(0)))
    reduce = ModelParams(graphdef=graphdef, state=params.state)
    assert reduce.merge().blocks.temporal.ring == "reduce" and params.merge().blocks.temporal.ring == "sdpa"
    ref = jax.jit(wm.rollout_candidates)(params, z, ctx, chunks, ALL)
    out = jax.jit(wm.rollout_candidates)(reduce, z, ctx, chunks, ALL)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    segmented = jax.jit(functools.partial(wm.rollout_candidates, ring_segments=3))(reduce, z, ctx, chunks, ALL)
    np.testing.assert_allclose(segmented, ref, rtol=1e-5, atol=1e-5)
    assert not np.allclose(ref[0], ref[1], atol=1e-3)
    # the single-candidate cached rollout uses the ring's path too
    np.testing.assert_allclose(jax.jit(wm.rollout)(reduce, z, base, ALL), jax.jit(wm.rollout)(params, z, base, ALL),
                               rtol=1e-5, atol=1e-5)


def test_rollout_traces_once(params):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def imagine(p, z, ctl):
        return wm.rollout(p, z, ctl, ALL, 3)

    for seed in range(3):
        imagine(params, latents(2, seed), controls(4, 2, seed)).block_until_ready()


def test_bad_inputs_raise_clear_errors(params):
    z, ctl = latents(4), controls(4)
    with pytest.raises(ValueError, match=r"z: expected shape \[T, V=3, P=16, Dx=32\]"):
        wm.forward(params, jnp.zeros((4, V, P, 16)), ctl, ALL)
    with pytest.raises(KeyError, match="gripper_width"):
        wm.forward(params, z, {k: v for k, v in ctl.items() if k != "gripper_width"}, ALL)
    with pytest.raises(ValueError, match="view_mask: expected bool\\[3\\]"):
        wm.forward(params, z, ctl, jnp.ones(2, bool))
    with pytest.raises(ValueError, match="horizon=5 .* needs 7 actions"):
        wm.rollout(params, z[:3], controls(4, 3), ALL, horizon=5)
    with pytest.raises(ValueError, match="ee_pos.*expected 3 time steps"):
        wm.rollout(params, z[:3], controls(6), ALL)
    with pytest.raises(ValueError, match="chunks"):
        wm.rollout_candidates(params, z[:3], controls(2, 3), jnp.zeros((2, 5, 6)), ALL)
    with pytest.raises(KeyError, match="embodiment"):
        wm.WorldModelConfig(embodiment="spot")
    with pytest.raises(ValueError, match="d_model"):
        wm.WorldModelConfig(d_model=36, heads=4)
    with pytest.raises(ValueError, match=r"WorldModelConfig.ring_attention: expected one of \('sdpa', 'reduce'\), got 'bogus'"):
        wm.WorldModelConfig(ring_attention="bogus")


def test_config_matches_tokenizer():
    from dreamsteer_jax.models.vision import PRESETS as VISION

    for name in ("tiny", "sim", "paper"):
        wm.PRESETS[name].matches(VISION[name])
    with pytest.raises(ValueError, match="tokenizer gives"):
        wm.PRESETS["tiny"].matches(VISION["sim"])


@pytest.mark.parametrize("name", ["sim", "paper"])
def test_large_presets_by_shape(name):
    cfg = wm.PRESETS[name]
    v, p, dx = cfg.num_views, cfg.num_patches, cfg.latent_dim
    tctx, h = 2, 10
    z = jax.ShapeDtypeStruct((tctx, v, p, dx), jnp.float32)
    ctl = {k: jax.ShapeDtypeStruct(x.shape, x.dtype) for k, x in controls(tctx - 1 + h, tctx).items()}
    vm = jax.ShapeDtypeStruct((v,), jnp.bool_)

    def run(z, ctl, vm):
        model = wm.WorldModel(cfg, rngs=nnx.Rngs(0))
        full = {k: jnp.concatenate([x, x[-1:].repeat(h - 1, 0)]) if k != "actions" else x for k, x in ctl.items()}
        return model.forward(jnp.concatenate([z] * h)[: tctx - 1 + h], full, vm), model.rollout(z, ctl, vm, h)

    tf, ro = jax.eval_shape(run, z, ctl, vm)
    assert tf.shape == (tctx - 1 + h, v, p, dx) and ro.shape == (h, v, p, dx)
    n = wm.param_count(cfg)
    assert {"sim": 5e6 < n < 2e7, "paper": 4e8 < n < 9e8}[name], n


def test_param_count_matches_instance(params):
    assert wm.param_count(CFG) == params.num_params()


def test_bf16_params_run_in_bf16_and_track_fp32(params):
    """``cast_params``: activations follow the parameters (the speed benchmarks' bf16 inference)."""
    bf = wm.cast_params(params, jnp.bfloat16)
    assert {x.dtype for x in jax.tree.leaves(bf.state) if jnp.issubdtype(x.dtype, jnp.floating)} == {jnp.dtype(jnp.bfloat16)}
    tctx, h = 2, 4
    z, base = latents(tctx, 5), controls(tctx - 1 + h, tctx, seed=5)
    chunks = jnp.stack([base["actions"][tctx - 1 :] * s for s in (1.0, -1.0)])
    ctx = dict(base, actions=base["actions"][: tctx - 1])
    ref = jax.jit(wm.rollout_candidates)(params, z, ctx, chunks, ALL)
    out = jax.jit(wm.rollout_candidates)(bf, z.astype(jnp.bfloat16), ctx, chunks, ALL)
    assert out.dtype == jnp.bfloat16
    err = float(jnp.max(jnp.abs(out.astype(jnp.float32) - ref)))
    assert err < 0.05 * float(jnp.max(jnp.abs(ref))), err


def test_patch_embed_starts_at_zero_and_keeps_cache_equal_to_recompute(params, fns):
    cfg = dataclasses.replace(CFG, patch_embed=True)
    model = wm.WorldModel(cfg, rngs=nnx.Rngs(0))
    model.out_proj.kernel[...] = params.merge().out_proj.kernel[...]
    assert model.patch_embed.shape == (V, P, CFG.d_model) and not jnp.any(model.patch_embed[...])
    with_embed = ModelParams.of(model)
    z, ctl = latents(3, seed=4), controls(3 - 1 + 5, 3, seed=4)
    np.testing.assert_allclose(fns["rollout"](with_embed, z, ctl, ALL), fns["rollout"](params, z, ctl, ALL), atol=1e-6)
    model.patch_embed[...] = 0.5 * jax.random.normal(jax.random.key(3), model.patch_embed.shape)
    moved = ModelParams.of(model)
    cached = fns["rollout"](moved, z, ctl, ALL)
    np.testing.assert_allclose(cached, fns["recompute"](moved, z, ctl, ALL), rtol=1e-4, atol=1e-4)
    assert not np.allclose(cached, fns["rollout"](params, z, ctl, ALL), atol=1e-3)
