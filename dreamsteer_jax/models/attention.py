"""Attention for the spatio-temporal world model: RoPE, mask rules, the four attention kinds,
and the ring KV buffer for banded causal temporal attention.

Every function is single instance (no batch axis; ``jax.vmap`` outside). Shapes (jaxtyping):
  T  time steps of a chunk of new frames;  S  ring-buffer slots (= the temporal window T_c)
  N  tokens per frame (visual: V*P; control: A);  H heads;  Dh head width;  D model width

Mask rules (declared once, used by training and cached inference alike):
  spatial   a query sees every token of its own frame whose view is present
  temporal  BANDED causal: a query at time t sees keys at times t-T_c+1 .. t (``banded_causal``);
            per visual token across time, or jointly over (time, token) for control tokens
  cross     visual queries at time t see the control tokens of time t only (time-aligned)

RoPE is relative, so cached keys keep the absolute time index they were rotated with.
All attention in the package goes through ``attend`` (``jax.nn.dot_product_attention``: cuDNN's
fused kernel on GPU where it applies, XLA elsewhere), except the one-query ring attention of
incremental decoding when asked for ``ring="reduce"`` (``attend_one_query``); ``MultiHeadAttention``
is the plain masked variant the policy and the text encoder use (``models.encoders`` re-exports it).
"""

from __future__ import annotations

import chex
import flax.struct
import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

# ------------------------------------------------------------------------------------ RoPE


def rope(x: Float[Array, "L H Dh"], pos: Float[Array, "L n"], base: float = 10_000.0) -> Float[Array, "L H Dh"]:
    """Rotary embedding over ``n`` position axes: Dh is split into n equal parts, part ``a``
    rotated by ``pos[:, a]`` (1-D time: n = 1; 2-D (row, col) patches: n = 2)."""
    dh = x.shape[-1]
    n_axes = pos.shape[-1]
    if dh % (2 * n_axes):
        raise ValueError(f"rope: head width {dh} must be divisible by 2 * {n_axes} position axes")
    d_axis = dh // n_axes
    inv_freq = base ** (-jnp.arange(0, d_axis, 2, dtype=jnp.float32) / d_axis)  # [d_axis/2]
    angles = (pos.astype(jnp.float32)[:, :, None] * inv_freq).reshape(pos.shape[0], dh // 2)
    cos, sin = jnp.cos(angles)[:, None, :], jnp.sin(angles)[:, None, :]
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x1 * sin + x2 * cos], axis=-1)
    return out.astype(x.dtype)


def grid_positions(num_views: int, grid: int) -> Float[Array, "N 2"]:
    """(row, col) of each visual token, tokens ordered (view, row, col); views share the grid
    (they are told apart by a learned view embedding, not by position)."""
    r, c = jnp.meshgrid(jnp.arange(grid), jnp.arange(grid), indexing="ij")
    rc = jnp.stack([r.ravel(), c.ravel()], axis=-1).astype(jnp.float32)
    return jnp.tile(rc, (num_views, 1))


# ------------------------------------------------------------------------------- mask rules


def banded_causal(q_pos: Int[Array, "Tq"], k_pos: Int[Array, "Tk"], window: int) -> Bool[Array, "Tq Tk"]:
    """Query at time t sees keys at t-window+1 .. t; negative key positions mark empty slots."""
    q, k = q_pos[:, None], k_pos[None, :]
    return (k <= q) & (k > q - window) & (k >= 0)


CUDNN_MIN_LEN = 64  # shorter query or key sequences use XLA (cuDNN gains nothing there)


def use_cudnn(impl: str | None, q: jax.Array, k: jax.Array) -> bool:
    """Whether ``attend`` takes cuDNN's fused kernel: asked for, an NVIDIA GPU backend, bf16/fp16,
    head width a multiple of 8 up to 128, and query and key sequences of >= ``CUDNN_MIN_LEN``.
    Decided at trace time from static shapes and dtypes, so one config runs on CPU and GPU."""
    if impl != "cudnn":
        return False
    if jax.default_backend() != "gpu" or q.dtype not in (jnp.bfloat16, jnp.float16) or k.dtype != q.dtype:
        return False
    dh, tq, tk = q.shape[-1], q.shape[-3], k.shape[-3]
    return dh % 8 == 0 and dh <= 128 and tq >= CUDNN_MIN_LEN and tk >= CUDNN_MIN_LEN


def attend(
    q: Float[Array, "B Tq H Dh"],
    k: Float[Array, "B Tk H Dh"],
    v: Float[Array, "B Tk H Dh"],
    mask: Bool[Array, "#B #H #Tq Tk"] | None = None,
    impl: str | None = None,
) -> Float[Array, "B Tq H Dh"]:
    """Scaled dot-product attention; ``mask`` True = may attend. Every query must see >= 1 key.

    The one attention kernel of the package (world model, policy, text encoder). ``impl``:
    None or "xla" = XLA (softmax in float32); "cudnn" = cuDNN's fused flash attention where
    ``use_cudnn`` allows it and no mask is given, XLA otherwise. (cuDNN takes a boolean mask as
    an additive bias, whose ``jax.vmap`` rule fails for broadcast masks; key masks go through
    ``attend_keys`` instead.)"""
    if impl not in (None, "xla", "cudnn"):
        raise ValueError(f"attend impl: expected None, 'xla' or 'cudnn', got {impl!r}")
    if mask is None and use_cudnn(impl, q, k):
        return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
    return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")


def attend_present_first(q, k, v, key_mask: Bool[Array, "Tk"], implementation: str = "cudnn"):
    """Key-masked attention as the fused kernels like it: keys/values permuted present-first
    (stable), then cut by ``key_value_seq_lengths`` (cuDNN's padding mode, which skips the absent
    keys and, unlike a boolean mask, batches under ``jax.vmap``). Attention is invariant to the
    order of its keys, so this equals the masked form; the queries keep their order."""
    order = jnp.argsort(~key_mask, stable=True)
    count = jnp.maximum(jnp.sum(key_mask, dtype=jnp.int32), 1)
    lengths = jnp.full((q.shape[0],), count, jnp.int32)
    return jax.nn.dot_product_attention(q, k[:, order], v[:, order], key_value_seq_lengths=lengths,
                                        implementation=implementation)


def attend_keys(
    q: Float[Array, "B Tq H Dh"],
    k: Float[Array, "B Tk H Dh"],
    v: Float[Array, "B Tk H Dh"],
    key_mask: Bool[Array, "Tk"],
    impl: str | None = None,
) -> Float[Array, "B Tq H Dh"]:
    """``attend`` with a per-key mask shared by every query (e.g. absent views' tokens); on the
    cuDNN path through ``attend_present_first``."""
    if use_cudnn(impl, q, k):
        return attend_present_first(q, k, v, key_mask, "cudnn")
    return attend(q, k, v, key_mask[None, None, None, :], "xla")


RING_ATTENTION = ("sdpa", "reduce")  # TemporalAttention.attend_ring paths (WorldModelConfig.ring_attention)
MASKED_LOGIT = -0.7 * float(jnp.finfo(jnp.float32).max)  # finite, as jax.nn.dot_product_attention's


def attend_one_query(
    q: Float[Array, "N H Dh"],
    k: Float[Array, "N S H Dh"],
    v: Float[Array, "N S H Dh"],
    key_mask: Bool[Array, "S"],
) -> Float[Array, "N H Dh"]:
    """One query per sequence (N sequences, e.g. one per token position) against S keys each,
    in the KV ring's own token-major layout; ``key_mask`` True = may attend, shared by all N
    sequences, >= 1 True. Equals ``attend(q[:, None], k, v, key_mask[None, None, None])[:, 0]``
    up to rounding.

    Written as elementwise products and reductions instead of ``attend``'s einsums: with a query
    length of 1 there is nothing for a matmul to reuse, and the einsum form ('BTNH,BSNH->BNTS')
    makes XLA move K and V into a head-major layout (transposing copies) and read them more
    than once. Here logits [N, S, H] = sum over Dh of q * k and out = sum over S of p * v, each a
    single read of K (resp. V) in place. Products are accumulated, and the softmax over S taken,
    in float32 (as ``attend``'s); the result has q's dtype. Where ``attend`` rounds the
    probabilities to the values' dtype before the second product, this keeps them in float32."""
    chex.assert_rank([q, k, v, key_mask], [3, 4, 4, 1])
    chex.assert_equal_shape([k, v])
    f32 = jnp.float32
    scale = 1.0 / float(q.shape[-1]) ** 0.5
    logits = jnp.sum(q[:, None].astype(f32) * k.astype(f32), axis=-1) * scale  # [N, S, H]
    logits = jnp.where(key_mask[None, :, None], logits, MASKED_LOGIT)
    p = jax.nn.softmax(logits, axis=1)  # over S
    return jnp.sum(p[..., None] * v.astype(f32), axis=1).astype(q.dtype)  # [N, H, Dh]


# ---------------------------------------------------------------------------------- modules


class Heads(nnx.Module):
    """Q/K/V/O projections of multi-head attention.

    ``qk_norm``: per-head RMS norm on queries and keys (stable logits; the world model).
    ``qkv_bias``: biases on the Q/K/V projections (the policy and text encoder). The output
    projection always has a bias. Parameter names: ``q``, ``k``, ``v``, ``o`` (+ ``q_norm``,
    ``k_norm``)."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        kv_dim: int | None = None,
        qk_norm: bool = True,
        qkv_bias: bool = False,
        rngs: nnx.Rngs,
    ):
        if dim % num_heads:
            raise ValueError(f"dim: expected a multiple of num_heads={num_heads}, got {dim}")
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        kv_dim = dim if kv_dim is None else kv_dim
        self.q = nnx.Linear(dim, dim, use_bias=qkv_bias, rngs=rngs)
        self.k = nnx.Linear(kv_dim, dim, use_bias=qkv_bias, rngs=rngs)
        self.v = nnx.Linear(kv_dim, dim, use_bias=qkv_bias, rngs=rngs)
        self.o = nnx.Linear(dim, dim, rngs=rngs)
        self.qk_norm = qk_norm
        if qk_norm:
            self.q_norm = nnx.RMSNorm(self.head_dim, rngs=rngs)
            self.k_norm = nnx.RMSNorm(self.head_dim, rngs=rngs)

    def _split(self, x):
        return x.reshape(*x.shape[:-1], self.num_heads, self.head_dim)

    def queries(self, x: Float[Array, "... D"]) -> Float[Array, "... H Dh"]:
        q = self._split(self.q(x))
        return self.q_norm(q) if self.qk_norm else q

    def keys_values(self, x: Float[Array, "... Dkv"]) -> tuple[Float[Array, "... H Dh"], Float[Array, "... H Dh"]]:
        k = self._split(self.k(x))
        return (self.k_norm(k) if self.qk_norm else k), self._split(self.v(x))

    def out(self, o: Float[Array, "... H Dh"]) -> Float[Array, "... D"]:
        return self.o(o.reshape(*o.shape[:-2], -1))

    def fused_qkv(self) -> tuple[Float[Array, "D 3D"], Float[Array, "3D"] | None]:
        """The Q/K/V kernels side by side (and biases), for ``qkv``: one [D, 3D] matmul instead of
        three [D, D] ones (a wider matmul fills the GPU better). Self-attention only."""
        if self.q.in_features != self.k.in_features:
            raise ValueError("fused_qkv: queries and keys read different widths (cross-attention)")
        w = jnp.concatenate([self.q.kernel[...], self.k.kernel[...], self.v.kernel[...]], axis=1)
        b = None
        if self.q.bias is not None:
            b = jnp.concatenate([self.q.bias[...], self.k.bias[...], self.v.bias[...]])
        return w, b

    def qkv(self, x: Float[Array, "... D"], fused: tuple | None = None):
        """(queries, keys, values), each [..., H, Dh]; with ``fused`` (``fused_qkv()``, computed
        once outside a loop) as one matmul, else three."""
        if fused is None:
            return (self.queries(x), *self.keys_values(x))
        w, b = fused
        y = x @ w.astype(x.dtype)
        if b is not None:
            y = y + b.astype(y.dtype)
        q, k, v = (self._split(a) for a in jnp.split(y, 3, axis=-1))
        if self.qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        return q, k, v


class MultiHeadAttention(Heads):
    """Plain multi-head attention over token sequences (no RoPE), with a key mask; the keys and
    values of a context can be projected once (``kv``) and reused (``attend``), e.g. the
    policy's observation context across flow steps and samples. Biased Q/K/V, no q/k norm by
    default (the parameter layout of the policy and text encoder checkpoints)."""

    def __init__(self, dim: int, num_heads: int, *, qk_norm: bool = False, qkv_bias: bool = True,
                 impl: str | None = None, rngs: nnx.Rngs):
        super().__init__(dim, num_heads, qk_norm=qk_norm, qkv_bias=qkv_bias, rngs=rngs)
        self.impl = impl

    def kv(self, ctx: Float[Array, "S D"]) -> tuple[Float[Array, "S H Dh"], Float[Array, "S H Dh"]]:
        return self.keys_values(ctx)

    def attend(
        self, x: Float[Array, "T D"], k: Float[Array, "S H Dh"], v: Float[Array, "S H Dh"], key_mask: Bool[Array, "S"]
    ) -> Float[Array, "T D"]:
        q = self.queries(x)
        return self.out(attend(q[None], k[None], v[None], key_mask[None, None, None, :], self.impl)[0])

    def __call__(self, x: Float[Array, "T D"], key_mask: Bool[Array, "T"]) -> Float[Array, "T D"]:
        return self.attend(x, *self.kv(x), key_mask)


class SpatialAttention(nnx.Module):
    """Self-attention over all visual tokens of one frame (all views), 2-D RoPE over (row, col);
    tokens of absent views are excluded from the keys."""

    def __init__(self, dim: int, num_heads: int, rope_base: float, *, impl: str | None = None, rngs: nnx.Rngs):
        self.heads = Heads(dim, num_heads, rngs=rngs)
        self.rope_base, self.impl = rope_base, impl

    def __call__(
        self, x: Float[Array, "T N D"], pos: Float[Array, "N 2"], key_mask: Bool[Array, "N"], fused: tuple | None = None
    ) -> Float[Array, "T N D"]:
        """``fused``: optional ``heads.fused_qkv()`` (one Q/K/V matmul)."""
        rot = jax.vmap(lambda a: rope(a, pos, self.rope_base))
        q, k, v = self.heads.qkv(x, fused)
        return self.heads.out(attend_keys(rot(q), rot(k), v, key_mask, self.impl))


class TemporalAttention(nnx.Module):
    """Banded causal self-attention across time with 1-D RoPE on the absolute time index.

    ``joint=False``: each token position attends along its own time axis (visual tokens,
    "per patch"). ``joint=True``: every (time, token) query attends over all tokens of the
    visible times (control tokens of all components).

    ``project`` gives this chunk's rotated (q, k, v); ``attend`` takes keys/values of any
    time positions (earlier cached ones concatenated with the chunk's own), so teacher forcing,
    prefill and one-frame steps share one code path.
    """

    def __init__(
        self, dim: int, num_heads: int, window: int, rope_base: float, joint: bool, *, impl: str | None = None,
        ring: str = "sdpa", rngs: nnx.Rngs
    ):
        if ring not in RING_ATTENTION:
            raise ValueError(f"TemporalAttention ring: expected one of {RING_ATTENTION}, got {ring!r}")
        self.heads = Heads(dim, num_heads, rngs=rngs)
        self.window, self.rope_base, self.joint, self.impl, self.ring = window, rope_base, joint, impl, ring

    def project(self, x: Float[Array, "T N D"], t_pos: Int[Array, "T"], fused: tuple | None = None):
        """Rotated queries, keys and values of a chunk, each [T, N, H, Dh]; ``fused``: optional
        ``heads.fused_qkv()``."""
        rot = jax.vmap(lambda a: rope(a, t_pos[:, None], self.rope_base), in_axes=1, out_axes=1)
        q, k, v = self.heads.qkv(x, fused)
        return rot(q), rot(k), v

    def attend(
        self,
        q: Float[Array, "Tq N H Dh"],
        q_pos: Int[Array, "Tq"],
        k: Float[Array, "Tk N H Dh"],
        v: Float[Array, "Tk N H Dh"],
        k_pos: Int[Array, "Tk"],
    ) -> Float[Array, "Tq N D"]:
        mask = banded_causal(q_pos, k_pos, self.window)  # [Tq, Tk]
        tq, n = q.shape[:2]
        if self.joint:  # one sequence of (time, token) pairs
            flat = lambda a: a.reshape(1, -1, *a.shape[2:])  # noqa: E731
            m = jnp.repeat(jnp.repeat(mask, n, axis=0), n, axis=1)
            o = attend(flat(q), flat(k), flat(v), m[None, None], self.impl).reshape(q.shape)
        else:  # one sequence per token position
            tr = lambda a: jnp.swapaxes(a, 0, 1)  # noqa: E731  [N, T, H, Dh]
            o = tr(attend(tr(q), tr(k), tr(v), mask[None, None], self.impl))
        return self.heads.out(o)

    def attend_ring(
        self,
        q: Float[Array, "N H Dh"],
        q_pos: Int[Array, ""],
        ring_k: Float[Array, "N S H Dh"],
        ring_v: Float[Array, "N S H Dh"],
        ring_pos: Int[Array, "S"],
    ) -> Float[Array, "N D"]:
        """One frame's per-token queries against a token-major ring of keys/values that already
        holds the frame itself (incremental decoding; ``joint=False`` only). The ring is read in
        place: no concatenation. ``ring`` (constructor): "sdpa" = ``attend`` with a query length
        of 1; "reduce" = ``attend_one_query`` (no transposes, one read of K and of V)."""
        if self.joint:
            raise ValueError("attend_ring: per-token temporal attention only (joint=False)")
        mask = banded_causal(q_pos[None], ring_pos, self.window)  # [1, S]
        if self.ring == "reduce":
            return self.heads.out(attend_one_query(q, ring_k, ring_v, mask[0]))
        o = attend(q[:, None], ring_k, ring_v, mask[None, None], self.impl)  # [N, 1, H, Dh]
        return self.heads.out(o[:, 0])

    def __call__(self, x: Float[Array, "T N D"], t_pos: Int[Array, "T"]) -> Float[Array, "T N D"]:
        q, k, v = self.project(x, t_pos)
        return self.attend(q, t_pos, k, v, t_pos)


class CrossAttention(nnx.Module):
    """Time-aligned cross-attention: visual queries of frame t -> control tokens of frame t."""

    def __init__(self, dim: int, num_heads: int, *, impl: str | None = None, rngs: nnx.Rngs):
        self.heads = Heads(dim, num_heads, rngs=rngs)
        self.impl = impl

    def kv(self, c: Float[Array, "T A D"]) -> tuple[Float[Array, "T A H Dh"], Float[Array, "T A H Dh"]]:
        return self.heads.keys_values(c)

    def attend_kv(
        self, x: Float[Array, "T N D"], k: Float[Array, "T A H Dh"], v: Float[Array, "T A H Dh"]
    ) -> Float[Array, "T N D"]:
        """With keys/values projected beforehand (``kv``), e.g. for a whole horizon at once."""
        return self.heads.out(attend(self.heads.queries(x), k, v, None, self.impl))

    def __call__(self, x: Float[Array, "T N D"], c: Float[Array, "T A D"]) -> Float[Array, "T N D"]:
        return self.attend_kv(x, *self.kv(c))


# ------------------------------------------------------------------------------- KV buffer


@flax.struct.dataclass
class KVRing:
    """Keys/values of the last S frames for every layer, in a ring: time t lives in slot t % S.

    k, v: [L, S, N, H, Dh];  pos: int32[S] absolute time of each slot, -1 when empty.
    """

    k: Float[Array, "L S N H Dh"]
    v: Float[Array, "L S N H Dh"]
    pos: Int[Array, "S"]

    @classmethod
    def empty(cls, layers: int, slots: int, tokens: int, heads: int, head_dim: int, dtype=jnp.float32) -> KVRing:
        shape = (layers, slots, tokens, heads, head_dim)
        return cls(k=jnp.zeros(shape, dtype), v=jnp.zeros(shape, dtype), pos=jnp.full((slots,), -1, jnp.int32))

    @property
    def slots(self) -> int:
        return self.pos.shape[0]

    def with_new(self, layer_k, layer_v, k_new, v_new, pos_new):
        """Cached keys of one layer followed by a chunk's own: ([S+T, ...], [S+T, ...], [S+T])."""
        return (
            jnp.concatenate([layer_k, k_new.astype(layer_k.dtype)], axis=0),
            jnp.concatenate([layer_v, v_new.astype(layer_v.dtype)], axis=0),
            jnp.concatenate([self.pos, pos_new]),
        )

    def append(self, k_new: Float[Array, "L T N H Dh"], v_new: Float[Array, "L T N H Dh"], pos_new: Int[Array, "T"]) -> KVRing:
        """Writes a chunk of T frames (only its last S fit) into their slots."""
        chex.assert_equal_shape_suffix([k_new, self.k], 3)
        keep = min(pos_new.shape[0], self.slots)  # static
        k_new, v_new, pos_new = k_new[:, -keep:], v_new[:, -keep:], pos_new[-keep:]
        slot = pos_new % self.slots
        return KVRing(
            k=self.k.at[:, slot].set(k_new.astype(self.k.dtype)),
            v=self.v.at[:, slot].set(v_new.astype(self.v.dtype)),
            pos=self.pos.at[slot].set(pos_new),
        )
