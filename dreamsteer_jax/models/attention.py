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
All attention goes through ``jax.nn.dot_product_attention`` (cuDNN on GPU where it applies,
XLA elsewhere).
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


def attend(
    q: Float[Array, "B Tq H Dh"],
    k: Float[Array, "B Tk H Dh"],
    v: Float[Array, "B Tk H Dh"],
    mask: Bool[Array, "#B 1 Tq Tk"] | None = None,
    impl: str | None = None,
) -> Float[Array, "B Tq H Dh"]:
    """Scaled dot-product attention; ``mask`` True = may attend. Every query must see >= 1 key.

    ``impl``: ``jax.nn.dot_product_attention``'s implementation (None = XLA, which jax 0.11
    picks by default; "cudnn" = fused kernel on NVIDIA GPUs, bf16/fp16 only)."""
    return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=impl)


# ---------------------------------------------------------------------------------- modules


class Heads(nnx.Module):
    """Q/K/V/O projections with per-head RMS norm on queries and keys (stable logits)."""

    def __init__(self, dim: int, num_heads: int, *, kv_dim: int | None = None, rngs: nnx.Rngs):
        if dim % num_heads:
            raise ValueError(f"dim: expected a multiple of num_heads={num_heads}, got {dim}")
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        kv_dim = dim if kv_dim is None else kv_dim
        self.q = nnx.Linear(dim, dim, use_bias=False, rngs=rngs)
        self.k = nnx.Linear(kv_dim, dim, use_bias=False, rngs=rngs)
        self.v = nnx.Linear(kv_dim, dim, use_bias=False, rngs=rngs)
        self.o = nnx.Linear(dim, dim, rngs=rngs)
        self.q_norm = nnx.RMSNorm(self.head_dim, rngs=rngs)
        self.k_norm = nnx.RMSNorm(self.head_dim, rngs=rngs)

    def _split(self, x):
        return x.reshape(*x.shape[:-1], self.num_heads, self.head_dim)

    def queries(self, x: Float[Array, "... D"]) -> Float[Array, "... H Dh"]:
        return self.q_norm(self._split(self.q(x)))

    def keys_values(self, x: Float[Array, "... Dkv"]) -> tuple[Float[Array, "... H Dh"], Float[Array, "... H Dh"]]:
        return self.k_norm(self._split(self.k(x))), self._split(self.v(x))

    def out(self, o: Float[Array, "... H Dh"]) -> Float[Array, "... D"]:
        return self.o(o.reshape(*o.shape[:-2], -1))


class SpatialAttention(nnx.Module):
    """Self-attention over all visual tokens of one frame (all views), 2-D RoPE over (row, col);
    tokens of absent views are excluded from the keys."""

    def __init__(self, dim: int, num_heads: int, rope_base: float, *, impl: str | None = None, rngs: nnx.Rngs):
        self.heads = Heads(dim, num_heads, rngs=rngs)
        self.rope_base, self.impl = rope_base, impl

    def __call__(
        self, x: Float[Array, "T N D"], pos: Float[Array, "N 2"], key_mask: Bool[Array, "N"]
    ) -> Float[Array, "T N D"]:
        rot = jax.vmap(lambda a: rope(a, pos, self.rope_base))
        q = rot(self.heads.queries(x))
        k, v = self.heads.keys_values(x)
        o = attend(q, rot(k), v, key_mask[None, None, None, :], self.impl)
        return self.heads.out(o)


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
        self, dim: int, num_heads: int, window: int, rope_base: float, joint: bool, *, impl: str | None = None, rngs: nnx.Rngs
    ):
        self.heads = Heads(dim, num_heads, rngs=rngs)
        self.window, self.rope_base, self.joint, self.impl = window, rope_base, joint, impl

    def project(self, x: Float[Array, "T N D"], t_pos: Int[Array, "T"]):
        """Rotated queries, keys and values of a chunk, each [T, N, H, Dh]."""
        rot = jax.vmap(lambda a: rope(a, t_pos[:, None], self.rope_base), in_axes=1, out_axes=1)
        k, v = self.heads.keys_values(x)
        return rot(self.heads.queries(x)), rot(k), v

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

    def __call__(self, x: Float[Array, "T N D"], t_pos: Int[Array, "T"]) -> Float[Array, "T N D"]:
        q, k, v = self.project(x, t_pos)
        return self.attend(q, t_pos, k, v, t_pos)


class CrossAttention(nnx.Module):
    """Time-aligned cross-attention: visual queries of frame t -> control tokens of frame t."""

    def __init__(self, dim: int, num_heads: int, *, impl: str | None = None, rngs: nnx.Rngs):
        self.heads = Heads(dim, num_heads, rngs=rngs)
        self.impl = impl

    def __call__(self, x: Float[Array, "T N D"], c: Float[Array, "T A D"]) -> Float[Array, "T N D"]:
        k, v = self.heads.keys_values(c)
        return self.heads.out(attend(self.heads.queries(x), k, v, None, self.impl))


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
