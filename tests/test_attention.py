"""RoPE, mask rules, the attention modules (world model and the shared multi-head attention of the
policy/text encoder), the KV ring and in-place ring decoding (single layer, tiny sizes)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st

from dreamsteer_jax.models.attention import (
    CrossAttention,
    KVRing,
    MultiHeadAttention,
    SpatialAttention,
    TemporalAttention,
    attend,
    attend_keys,
    attend_one_query,
    attend_present_first,
    banded_causal,
    grid_positions,
    rope,
    use_cudnn,
)

D, HEADS, WINDOW = 32, 2, 4
FAST = settings(max_examples=15, deadline=None)


@given(shift=st.integers(-50, 50), seed=st.integers(0, 1000))
@FAST
def test_rope_is_relative_and_norm_preserving(shift, seed):
    k1, k2 = jax.random.split(jax.random.key(seed))
    q, k = jax.random.normal(k1, (5, 2, 8)), jax.random.normal(k2, (5, 2, 8))
    pos = jnp.arange(5.0)[:, None] * jnp.array([[1.0, 2.0]])  # 2 position axes
    logits = lambda p: jnp.einsum("ihd,jhd->hij", rope(q, p), rope(k, p))  # noqa: E731
    np.testing.assert_allclose(logits(pos), logits(pos + shift), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(jnp.linalg.norm(rope(q, pos), axis=-1), jnp.linalg.norm(q, axis=-1), rtol=1e-5)


def test_rope_rejects_bad_head_width():
    with pytest.raises(ValueError, match="divisible"):
        rope(jnp.zeros((3, 1, 6)), jnp.zeros((3, 2)))


@given(window=st.integers(1, 6), tq=st.integers(1, 8))
@FAST
def test_banded_causal_rule(window, tq):
    q = jnp.arange(tq)
    k = jnp.concatenate([jnp.array([-1]), jnp.arange(tq)])
    m = np.asarray(banded_causal(q, k, window))
    for i in range(tq):
        for j, kp in enumerate(np.asarray(k)):
            assert m[i, j] == (0 <= kp <= i and kp > i - window)


def test_grid_positions_layout():
    pos = grid_positions(2, 3)
    chex.assert_shape(pos, (18, 2))
    np.testing.assert_array_equal(pos[:9], pos[9:])
    np.testing.assert_array_equal(pos[4], [1.0, 1.0])


@pytest.fixture(scope="module")
def mods():
    rngs = nnx.Rngs(0)
    return dict(
        spatial=SpatialAttention(D, HEADS, 10_000.0, rngs=rngs),
        temporal=TemporalAttention(D, HEADS, WINDOW, 10_000.0, joint=False, rngs=rngs),
        joint=TemporalAttention(D, HEADS, WINDOW, 10_000.0, joint=True, rngs=rngs),
        cross=CrossAttention(D, HEADS, rngs=rngs),
    )


def test_shapes(mods):
    x = jax.random.normal(jax.random.key(1), (6, 8, D))
    c = jax.random.normal(jax.random.key(2), (6, 3, D))
    chex.assert_shape(mods["spatial"](x, grid_positions(2, 2), jnp.ones(8, bool)), (6, 8, D))
    chex.assert_shape(mods["temporal"](x, jnp.arange(6)), (6, 8, D))
    chex.assert_shape(mods["joint"](c, jnp.arange(6)), (6, 3, D))
    chex.assert_shape(mods["cross"](x, c), (6, 8, D))


def test_spatial_ignores_masked_keys(mods):
    x = jax.random.normal(jax.random.key(1), (2, 8, D))
    mask = jnp.array([True] * 4 + [False] * 4)
    y1 = mods["spatial"](x, grid_positions(2, 2), mask)
    y2 = mods["spatial"](x.at[:, 4:].set(99.0), grid_positions(2, 2), mask)
    np.testing.assert_allclose(y1[:, :4], y2[:, :4], atol=1e-5)


@pytest.mark.parametrize("kind", ["temporal", "joint"])
@given(t=st.integers(0, 7), seed=st.integers(0, 100))
@FAST
def test_temporal_causal_and_banded(mods, kind, t, seed):
    n = 8 if kind == "temporal" else 3
    x = jax.random.normal(jax.random.key(seed), (8, n, D))
    f = jax.jit(lambda x: mods[kind](x, jnp.arange(8)))
    y = f(x)
    # future frames cannot change the past ...
    y_future = f(x.at[t + 1 :].add(5.0))
    np.testing.assert_allclose(y[: t + 1], y_future[: t + 1], atol=1e-5)
    # ... and frames at or before t - WINDOW are outside t's band
    y_old = f(x.at[: max(t - WINDOW + 1, 0)].add(5.0))
    np.testing.assert_allclose(y[t], y_old[t], atol=1e-5)


def test_per_patch_temporal_keeps_tokens_apart(mods):
    x = jax.random.normal(jax.random.key(3), (5, 8, D))
    f = lambda x: mods["temporal"](x, jnp.arange(5))  # noqa: E731
    y1, y2 = f(x), f(x.at[:, 3].add(5.0))
    np.testing.assert_allclose(np.delete(y1, 3, axis=1), np.delete(y2, 3, axis=1), atol=1e-5)


def test_cross_attention_is_time_aligned(mods):
    x = jax.random.normal(jax.random.key(4), (4, 8, D))
    c = jax.random.normal(jax.random.key(5), (4, 3, D))
    y1, y2 = mods["cross"](x, c), mods["cross"](x, c.at[2].add(3.0))
    np.testing.assert_allclose(np.delete(y1, 2, axis=0), np.delete(y2, 2, axis=0), atol=1e-6)
    assert not np.allclose(y1[2], y2[2])


def test_ring_append_keeps_last_slots():
    ring = KVRing.empty(layers=1, slots=3, tokens=2, heads=1, head_dim=4)
    kv = lambda t0, n: jnp.broadcast_to(jnp.arange(t0, t0 + n, dtype=jnp.float32)[None, :, None, None, None], (1, n, 2, 1, 4))  # noqa: E731
    ring = ring.append(kv(0, 2), kv(0, 2), jnp.arange(2))
    np.testing.assert_array_equal(ring.pos, [0, 1, -1])
    ring = ring.append(kv(2, 5), kv(2, 5), jnp.arange(2, 7))  # longer than the ring: last 3 survive
    np.testing.assert_array_equal(ring.pos, [6, 4, 5])
    np.testing.assert_array_equal(ring.k[0, :, 0, 0, 0], [6.0, 4.0, 5.0])


@pytest.mark.parametrize("kind", ["temporal", "joint"])
def test_ring_stepping_equals_full_sequence(mods, kind):
    """Frame-by-frame attention over the ring (T_c slots) == banded attention over all frames."""
    mod, n, total = mods[kind], (8 if kind == "temporal" else 3), 10
    x = jax.random.normal(jax.random.key(6), (total, n, D))
    full = mod(x, jnp.arange(total))
    ring = KVRing.empty(1, WINDOW, n, HEADS, D // HEADS)

    @jax.jit
    def one(ring, xt, t):
        pos = t[None]
        q, k, v = mod.project(xt[None], pos)
        ks, vs, ps = ring.with_new(ring.k[0], ring.v[0], k, v, pos)
        return mod.attend(q, pos, ks, vs, ps)[0], ring.append(k[None], v[None], pos)

    outs = []
    for t in range(total):
        y, ring = one(ring, x[t], jnp.int32(t))
        outs.append(y)
    np.testing.assert_allclose(jnp.stack(outs), full, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("ring", ["sdpa", "reduce"])
def test_attend_ring_equals_full_sequence(mods, ring):
    """One frame at a time against a token-major ring (written first, then read in place) ==
    banded attention over all frames; the ring here is smaller than the sequence, so it wraps.
    Both ring paths (``ring``: ``attend`` or ``attend_one_query``), same parameters."""
    mod, n, total = nnx.clone(mods["temporal"]), 8, 9
    mod.ring = ring
    x = jax.random.normal(jax.random.key(7), (total, n, D))
    full = mod(x, jnp.arange(total))
    ring_k = jnp.zeros((n, WINDOW, HEADS, D // HEADS))
    ring_v, pos = jnp.zeros_like(ring_k), jnp.full((WINDOW,), -1, jnp.int32)

    @jax.jit
    def one(ring_k, ring_v, pos, xt, t):
        q, k, v = mod.project(xt[None], t[None])
        slot = t % WINDOW
        pos = pos.at[slot].set(t)
        ring_k = jax.lax.dynamic_update_slice_in_dim(ring_k, jnp.swapaxes(k, 0, 1), slot, axis=1)
        ring_v = jax.lax.dynamic_update_slice_in_dim(ring_v, jnp.swapaxes(v, 0, 1), slot, axis=1)
        return mod.attend_ring(q[0], t, ring_k, ring_v, pos), ring_k, ring_v, pos

    outs = []
    for t in range(total):
        y, ring_k, ring_v, pos = one(ring_k, ring_v, pos, x[t], jnp.int32(t))
        outs.append(y)
    np.testing.assert_allclose(jnp.stack(outs), full, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="joint=False"):
        mods["joint"].attend_ring(jnp.zeros((3, HEADS, D // HEADS)), jnp.int32(0), ring_k[:3], ring_v[:3], pos)


@given(seed=st.integers(0, 1000), bits=st.integers(1, 2**7 - 1), dtype=st.sampled_from(["float32", "bfloat16"]))
@settings(max_examples=12, deadline=None)
def test_attend_one_query_equals_attend(seed, bits, dtype):
    """The ring's "reduce" path: one query per sequence in the ring's [N, S, H, Dh] layout ==
    ``attend`` with a query length of 1; masked slots (filled with large junk) are ignored. bf16:
    ``attend`` rounds its probabilities to bf16 and this keeps them in fp32, so a looser bound."""
    dt = jnp.dtype(dtype)
    key_mask = jnp.asarray([(bits >> i) & 1 == 1 for i in range(7)])
    kq, kk, kv = jax.random.split(jax.random.key(seed), 3)
    q = jax.random.normal(kq, (5, HEADS, 16)).astype(dt)
    k = jnp.where(key_mask[None, :, None, None], jax.random.normal(kk, (5, 7, HEADS, 16)), 40.0).astype(dt)
    v = jnp.where(key_mask[None, :, None, None], jax.random.normal(kv, (5, 7, HEADS, 16)), -9.0).astype(dt)
    out = jax.jit(attend_one_query)(q, k, v, key_mask)
    chex.assert_shape(out, q.shape)
    assert out.dtype == dt
    ref = attend(q[:, None], k, v, key_mask[None, None, None])[:, 0]
    tol = {"float32": 1e-5, "bfloat16": 2e-2}[dtype]
    np.testing.assert_allclose(out.astype(jnp.float32), ref.astype(jnp.float32), rtol=tol, atol=tol)
    # the fp32 result of bf16 inputs: within bf16 rounding of the output
    if dtype == "bfloat16":
        f32 = attend_one_query(*(a.astype(jnp.float32) for a in (q, k, v)), key_mask)
        np.testing.assert_allclose(out.astype(jnp.float32), f32, rtol=1e-2, atol=1e-2)


def test_ring_attention_name_is_checked():
    with pytest.raises(ValueError, match=r"ring: expected one of \('sdpa', 'reduce'\), got 'bogus'"):
        TemporalAttention(D, HEADS, WINDOW, 10_000.0, joint=False, ring="bogus", rngs=nnx.Rngs(0))


def test_attend_impls_and_fallback():
    """impl="cudnn" falls back to XLA off-GPU / in fp32 (same numbers); bad names raise."""
    q, k, v = (jax.random.normal(jax.random.key(i), (2, 5, HEADS, 8)) for i in range(3))
    mask = jnp.arange(5)[None, None, None, :] < 3
    ref = attend(q, k, v, mask)
    assert not use_cudnn("cudnn", q, k)  # fp32 (and CPU in the tests)
    np.testing.assert_allclose(attend(q, k, v, mask, "cudnn"), ref, rtol=1e-6)
    np.testing.assert_allclose(attend(q, k, v, mask, "xla"), ref, rtol=1e-6)
    # masked keys are ignored
    np.testing.assert_allclose(attend(q, k.at[:, 3:].set(50.0), v.at[:, 3:].set(-7.0), mask), ref, rtol=1e-5)
    with pytest.raises(ValueError, match="impl"):
        attend(q, k, v, mask, "flash")


@given(seed=st.integers(0, 1000), bits=st.integers(1, 2**6 - 1))
@settings(max_examples=6, deadline=None)
def test_present_first_equals_key_mask(seed, bits):
    """The cuDNN-path formulation of a key mask (keys permuted present-first + sequence lengths),
    evaluated with XLA here, equals the boolean-mask form, also under vmap (the steering batch)."""
    key_mask = jnp.asarray([(bits >> i) & 1 == 1 for i in range(6)])
    q, k, v = (jax.random.normal(jax.random.key(seed + i), (3, 2, 6, HEADS, 8)) for i in range(3))
    masked = jax.vmap(lambda q, k, v: attend_keys(q, k, v, key_mask))(q, k, v)
    ordered = jax.vmap(lambda q, k, v: attend_present_first(q, k, v, key_mask, "xla"))(q, k, v)
    np.testing.assert_allclose(ordered, masked, rtol=1e-5, atol=1e-5)


def test_multi_head_attention_masks_and_reuses_kv():
    """The policy/text-encoder attention: biased q/k/v/o and no q/k norm (their checkpoints'
    parameter tree), masked keys ignored, kv() computed once and reused by attend()."""
    mha = MultiHeadAttention(D, HEADS, rngs=nnx.Rngs(0))
    names = set(nnx.to_pure_dict(nnx.state(mha)))
    assert names == {"q", "k", "v", "o"} and "bias" in nnx.to_pure_dict(nnx.state(mha))["q"]
    x = jax.random.normal(jax.random.key(8), (6, D))
    ctx = jax.random.normal(jax.random.key(9), (4, D))
    mask = jnp.array([True, True, False, True])
    y = mha.attend(x, *mha.kv(ctx), mask)
    y2 = mha.attend(x, *mha.kv(ctx.at[2].set(30.0)), mask)
    np.testing.assert_allclose(y, y2, atol=1e-5)
    # the same numbers as a hand-written softmax attention
    q = (x @ mha.q.kernel[...] + mha.q.bias[...]).reshape(6, HEADS, -1)
    k, v = mha.kv(ctx)
    logits = jnp.einsum("thd,shd->hts", q, k) / np.sqrt(D // HEADS)
    w = jax.nn.softmax(jnp.where(mask[None, None], logits, -1e30), axis=-1)
    ref = mha.o(jnp.einsum("hts,shd->thd", w, v).reshape(6, D))
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-5)
    chex.assert_shape(mha(x, jnp.ones(6, bool)), (6, D))


@pytest.mark.parametrize("kind", ["world_model", "policy"])
def test_fused_qkv_equals_three_projections(kind):
    """One [D, 3D] Q/K/V matmul (the decode fast path) == the three projections."""
    from dreamsteer_jax.models.attention import Heads

    heads = Heads(D, HEADS, rngs=nnx.Rngs(3)) if kind == "world_model" else MultiHeadAttention(D, HEADS, rngs=nnx.Rngs(3))
    x = jax.random.normal(jax.random.key(10), (5, D))
    for a, b in zip(heads.qkv(x, heads.fused_qkv()), heads.qkv(x)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="cross-attention"):
        Heads(D, HEADS, kv_dim=8, rngs=nnx.Rngs(0)).fused_qkv()
