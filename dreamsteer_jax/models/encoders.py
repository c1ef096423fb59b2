"""Small building blocks shared by the policy, the value model and the text encoder.

All single instance (no batch axis; vmap outside):

* ``ConvEncoder``: one uint8 image [h, w, 3] -> feature vector [D]; a strided CNN whose stages
  are optionally FiLM-modulated by a conditioning vector (the instruction embedding), followed by
  a spatial-softmax keypoint readout (expected (x, y) per channel: where things are) concatenated
  with a global average pool (what is there).
* ``Attention`` (= ``models.attention.MultiHeadAttention``, the package's one attention
  implementation): multi-head attention whose keys/values can be computed once (``kv``) and
  reused, e.g. the policy's observation context across flow steps and samples.
* ``TransformerBlock``: pre-LN self-attention (+ optional cross-attention to precomputed K/V)
  and an MLP.
* ``LayerStack``: N identical layers with parameters stacked on a leading axis, applied with
  ``lax.scan`` (one traced layer, whatever the depth).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, UInt8

from dreamsteer_jax.models.attention import MultiHeadAttention

# The one attention implementation (models.attention.attend); the name is kept for the policy and
# text encoder, whose parameter trees (self_attn/cross_attn: q, k, v, o with biases) it preserves.
Attention = MultiHeadAttention


def check_image(image, size: int, name: str) -> None:
    """Raises unless ``image`` is uint8 of shape (size, size, 3) (static, trace-time check)."""
    shape = getattr(image, "shape", None)
    if shape != (size, size, 3):
        raise ValueError(f"{name}: expected shape ({size}, {size}, 3), got {shape}")
    if image.dtype != jnp.uint8:
        raise TypeError(f"{name}: expected dtype uint8, got {image.dtype}")


class MLP(nnx.Module):
    """Linear -> GELU -> Linear."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, *, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(d_in, d_hidden, rngs=rngs)
        self.fc2 = nnx.Linear(d_hidden, d_out, rngs=rngs)

    def __call__(self, x: Float[Array, "... d_in"]) -> Float[Array, "... d_out"]:
        return self.fc2(jax.nn.gelu(self.fc1(x)))


class TransformerBlock(nnx.Module):
    """Pre-LN block: self-attention, optional cross-attention to precomputed K/V, MLP."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: int, cross: bool = False, *, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(dim, rngs=rngs)
        self.self_attn = Attention(dim, num_heads, rngs=rngs)
        self.cross = cross
        if cross:
            self.norm_x = nnx.LayerNorm(dim, rngs=rngs)
            self.cross_attn = Attention(dim, num_heads, rngs=rngs)
        self.norm2 = nnx.LayerNorm(dim, rngs=rngs)
        self.mlp = MLP(dim, mlp_ratio * dim, dim, rngs=rngs)

    def __call__(
        self,
        x: Float[Array, "T D"],
        mask: Bool[Array, "T"],
        ctx_kv: tuple[Array, Array] | None = None,
        ctx_mask: Bool[Array, "S"] | None = None,
    ) -> Float[Array, "T D"]:
        x = x + self.self_attn(self.norm1(x), mask)
        if self.cross:
            x = x + self.cross_attn.attend(self.norm_x(x), *ctx_kv, ctx_mask)
        return x + self.mlp(self.norm2(x))


class LayerStack(nnx.Module):
    """``num`` layers built by ``make_layer(rngs)``, parameters stacked on axis 0.

    ``apply(fn, x, xs)`` runs ``x = fn(layer_i, x, xs[i])`` for i = 0..num-1 with ``lax.scan``;
    ``map(fn)`` returns ``stack_i fn(layer_i)`` (e.g. per-layer K/V of a fixed context).
    """

    def __init__(self, make_layer: Callable[[nnx.Rngs], nnx.Module], num: int, *, rngs: nnx.Rngs):
        if num < 0:
            raise ValueError(f"LayerStack.num: expected >= 0, got {num}")
        self.num = num

        @nnx.split_rngs(splits=max(num, 1))
        @nnx.vmap(in_axes=(0,), out_axes=0)
        def create(r: nnx.Rngs) -> nnx.Module:
            return make_layer(r)

        self.layers = create(rngs) if num else None

    def apply(self, fn: Callable[[nnx.Module, Any, Any], Any], x: Any, xs: Any = None) -> Any:
        if not self.num:
            return x
        graphdef, state = nnx.split(self.layers)

        def body(carry, inputs):
            layer_state, x_i = inputs
            return fn(nnx.merge(graphdef, layer_state), carry, x_i), None

        return jax.lax.scan(body, x, (state, xs))[0]

    def map(self, fn: Callable[[nnx.Module], Any]) -> Any:
        if not self.num:
            return None
        graphdef, state = nnx.split(self.layers)
        return jax.vmap(lambda s: fn(nnx.merge(graphdef, s)))(state)


def spatial_softmax(features: Float[Array, "h w C"]) -> Float[Array, "C 2"]:
    """Expected (x, y) in [-1, 1] of each channel's softmax over the feature map."""
    h, w, c = features.shape
    weights = jax.nn.softmax(features.reshape(h * w, c), axis=0).reshape(h, w, c)
    ys = jnp.linspace(-1.0, 1.0, h, dtype=features.dtype)
    xs = jnp.linspace(-1.0, 1.0, w, dtype=features.dtype)
    ex = jnp.einsum("hwc,w->c", weights, xs)
    ey = jnp.einsum("hwc,h->c", weights, ys)
    return jnp.stack([ex, ey], axis=-1)


class ConvEncoder(nnx.Module):
    """uint8[h, w, 3] (+ conditioning [Dc]) -> float32[out_dim].

    Stage i: 3x3 conv with stride ``strides[i]`` -> LayerNorm over channels -> FiLM
    (``x * (1 + gamma(c)) + beta(c)``, initialised to identity) -> GELU. Readout: spatial-softmax
    keypoints and average pool of the last stage, a linear layer and LayerNorm.
    """

    def __init__(
        self,
        image_size: int,
        channels: tuple[int, ...],
        strides: tuple[int, ...],
        out_dim: int,
        cond_dim: int = 0,
        *,
        rngs: nnx.Rngs,
    ):
        if len(channels) != len(strides) or not channels:
            raise ValueError(
                f"ConvEncoder.channels/strides: expected equal non-zero lengths, got "
                f"{len(channels)} and {len(strides)}"
            )
        self.image_size = image_size
        self.cond_dim = cond_dim
        ins = (3,) + tuple(channels[:-1])
        self.convs = nnx.List(
            [nnx.Conv(i, o, (3, 3), strides=s, padding="SAME", rngs=rngs) for i, o, s in zip(ins, channels, strides)]
        )
        self.norms = nnx.List([nnx.LayerNorm(c, rngs=rngs) for c in channels])
        self.films = nnx.List(
            [
                nnx.Linear(cond_dim, 2 * c, kernel_init=nnx.initializers.zeros, rngs=rngs)
                for c in (channels if cond_dim else ())
            ]
        )
        c_last = channels[-1]
        self.readout = nnx.Linear(3 * c_last, out_dim, rngs=rngs)
        self.out_norm = nnx.LayerNorm(out_dim, rngs=rngs)
        self.out_dim = out_dim

    def __call__(
        self, image: UInt8[Array, "h w 3"], cond: Float[Array, "Dc"] | None = None
    ) -> Float[Array, "D"]:
        return self.features(image, cond)[0]

    def features(
        self, image: UInt8[Array, "h w 3"], cond: Float[Array, "Dc"] | None = None
    ) -> tuple[Float[Array, "D"], Float[Array, "g g C"]]:
        """The pooled output of ``__call__`` and the last stage's feature grid it was read from
        (g = the image size after the strides, C = ``channels[-1]``), from one pass."""
        check_image(image, self.image_size, "image")
        if (cond is None) != (self.cond_dim == 0):
            raise ValueError(
                f"ConvEncoder cond: expected {'a [%d] vector' % self.cond_dim if self.cond_dim else 'None'}, "
                f"got {None if cond is None else cond.shape}"
            )
        x = image.astype(jnp.float32) / 255.0 - 0.5
        # Heterogeneous stage shapes cannot share a scan; the handful of stages unrolls statically.
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms)):
            x = norm(conv(x))
            if self.cond_dim:
                gamma, beta = jnp.split(self.films[i](cond), 2)
                x = x * (1.0 + gamma) + beta
            x = jax.nn.gelu(x)
        keypoints = spatial_softmax(x).reshape(-1)
        pooled = x.mean(axis=(0, 1))
        out = self.out_norm(self.readout(jnp.concatenate([keypoints, pooled])))
        chex.assert_shape(out, (self.out_dim,))
        return out, x


def sinusoidal_embedding(
    t: Float[Array, ""], dim: int, min_period: float = 4e-3, max_period: float = 4.0
) -> Float[Array, "dim"]:
    """Sin/cos features of a scalar ``t`` (flow time in [0, 1]); periods log-spaced in
    [min_period, max_period], ``dim`` even."""
    if dim % 2:
        raise ValueError(f"sinusoidal_embedding dim: expected even, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    angles = 2.0 * jnp.pi * t / period
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)])


def vmap_module(module: nnx.Module, fn: Callable[..., Any], *batched: Any) -> Any:
    """``jax.vmap`` of ``fn(module, *args)`` over the leading axis of every ``batched`` pytree,
    with the module's state broadcast (split once, merged inside)."""
    graphdef, state = nnx.split(module)
    return jax.vmap(lambda *args: fn(nnx.merge(graphdef, state), *args))(*batched)
