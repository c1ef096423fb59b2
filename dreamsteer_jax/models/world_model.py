"""The action-conditioned spatio-temporal latent world model (method.md, "The world model").

Indexing. Frame t has latents z[t] (V views x P patches x Dx) and controls c[t] = (action a[t]
executed from t to t+1, state s[t] observed at t). The model predicts z_hat[t+1] =
f(z[<=t], c[<=t]) as a residual on z[t]; ``forward`` returns it for every t (teacher forcing).

Architecture. Visual latents and control tokens (``ControlTokenizer``: one MLP per action/state
component) are linearly projected to width D; learned view and control-token embeddings; RoPE
(2-D over patch (row, col) in spatial attention, 1-D over absolute time in temporal attention).
N pre-norm layers, each: (i) spatial self-attention over all visual tokens of a frame (absent
views excluded from keys) then banded causal temporal self-attention per patch; (ii) banded
causal temporal self-attention jointly over all control tokens, and an MLP on them; (iii)
time-aligned cross-attention from visual tokens to the control tokens of the same frame; an
MLP. Temporal attention is banded: a query at t sees times t-T_c+1..t (T_c = ``context``), so
cost per frame is constant and a KV ring of T_c slots makes incremental inference exact.
Layers are stacked and applied with ``lax.scan``.

View masks. ``view_mask[V]`` (True = present): absent views' latents are zeroed on input,
never used as keys (so they cannot change present views' predictions) and zeroed on output;
the losses drop them too.

Imagined state. For steps whose true state is unknown (every step after the last context
frame), state tokens get the embodiment's dead-reckoned state (``tokenizers.imagine_states``:
for the Franka, ee position + cumulative dp, orientation composed with each rotation vector,
gripper width held). The open-loop training loss uses the same rule.

Rollout controls (``rollout``/``rollout_recompute``): a dict of data fields (docs/contracts.md)
with ``actions`` [Tctx + H - 1, 7] (the Tctx - 1 past actions, then the H-step candidate chunk)
and the state fields (``ee_pos``, ``ee_quat``, ``gripper_width``) for the Tctx context frames
only. Output z_hat[H] are the frames Tctx .. Tctx + H - 1, i.e. after each of the H actions.
"""

from __future__ import annotations

import dataclasses

import chex
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models.attention import CrossAttention, KVRing, SpatialAttention, TemporalAttention, grid_positions
from dreamsteer_jax.models.tokenizers import (
    Controls,
    ControlTokenizer,
    Embodiment,
    check_controls,
    get_embodiment,
    imagine_states,
)
from dreamsteer_jax.models.vision import VisionConfig


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    num_views: int = 2  # V
    grid: int = 4  # patches per side: P = grid**2
    latent_dim: int = 32  # Dx (visual latent width, the tokenizer's)
    d_model: int = 64  # D
    layers: int = 2
    heads: int = 4
    context: int = 8  # T_c: temporal attention window and KV ring size
    mlp_ratio: int = 4
    control_dim: int = 16  # Dc: action/state token width
    control_hidden: int = 64
    embodiment: str = "franka"
    rope_base: float = 10_000.0
    attention_impl: str | None = None  # None: XLA; "cudnn": fused kernel (NVIDIA GPU, bf16 only)

    def __post_init__(self):
        for f in ("num_views", "grid", "latent_dim", "d_model", "layers", "heads", "context", "control_dim"):
            if getattr(self, f) < 1:
                raise ValueError(f"WorldModelConfig.{f}: expected >= 1, got {getattr(self, f)}")
        if self.d_model % self.heads or (self.d_model // self.heads) % 4:
            raise ValueError(
                f"WorldModelConfig.d_model: expected a multiple of 4 * heads ({4 * self.heads}) "
                f"for 2-D RoPE, got {self.d_model}"
            )
        get_embodiment(self.embodiment)
        if self.attention_impl not in (None, "xla", "cudnn"):
            raise ValueError(f"WorldModelConfig.attention_impl: expected None, 'xla' or 'cudnn', got {self.attention_impl!r}")

    @property
    def num_patches(self) -> int:
        return self.grid**2

    @property
    def num_tokens(self) -> int:
        return self.num_views * self.num_patches

    @property
    def head_dim(self) -> int:
        return self.d_model // self.heads

    def matches(self, vision: VisionConfig) -> None:
        """Raises ValueError unless this model reads ``vision``'s latents."""
        want = (vision.num_views, vision.grid, vision.latent_dim)
        got = (self.num_views, self.grid, self.latent_dim)
        if want != got:
            raise ValueError(f"WorldModelConfig (num_views, grid, latent_dim) = {got} but the tokenizer gives {want}")


PRESETS: dict[str, WorldModelConfig] = {
    "tiny": WorldModelConfig(num_views=3, grid=4, latent_dim=32, d_model=64, layers=2, heads=4, context=8),
    "sim": WorldModelConfig(
        num_views=3, grid=8, latent_dim=64, d_model=256, layers=4, heads=8, context=16, control_hidden=128
    ),
    "paper": WorldModelConfig(
        num_views=3, grid=16, latent_dim=1024, d_model=1536, layers=8, heads=24, context=16, control_dim=16,
        control_hidden=256,
    ),
}


@flax.struct.dataclass
class WMCache:
    """Incremental-inference state: per-layer temporal keys/values of the last T_c frames.

    vis: KVRing [L, T_c, V*P, heads, Dh];  ctl: KVRing [L, T_c, A, heads, Dh]
    t: int32[] absolute time of the next frame;  view_mask: bool[V]
    """

    vis: KVRing
    ctl: KVRing
    t: Int[Array, ""]
    view_mask: Bool[Array, "V"]


class FeedForward(nnx.Module):
    def __init__(self, dim: int, ratio: int, *, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(dim, ratio * dim, rngs=rngs)
        self.fc2 = nnx.Linear(ratio * dim, dim, rngs=rngs)

    def __call__(self, x):
        return self.fc2(jax.nn.gelu(self.fc1(x)))


class Block(nnx.Module):
    """One pre-norm layer: spatial + temporal (visual), temporal + MLP (control), cross, MLP."""

    def __init__(self, cfg: WorldModelConfig, *, rngs: nnx.Rngs):
        d, h, b, impl = cfg.d_model, cfg.heads, cfg.rope_base, cfg.attention_impl
        norm = lambda: nnx.LayerNorm(d, rngs=rngs)  # noqa: E731
        self.n_spatial, self.spatial = norm(), SpatialAttention(d, h, b, impl=impl, rngs=rngs)
        self.n_temporal, self.temporal = norm(), TemporalAttention(d, h, cfg.context, b, joint=False, impl=impl, rngs=rngs)
        self.n_ctl, self.ctl_temporal = norm(), TemporalAttention(d, h, cfg.context, b, joint=True, impl=impl, rngs=rngs)
        self.n_ctl_mlp, self.ctl_mlp = norm(), FeedForward(d, cfg.mlp_ratio, rngs=rngs)
        self.n_cross_q, self.n_cross_kv, self.cross = norm(), norm(), CrossAttention(d, h, impl=impl, rngs=rngs)
        self.n_mlp, self.mlp = norm(), FeedForward(d, cfg.mlp_ratio, rngs=rngs)

    def __call__(self, x, c, t_pos, pos2d, key_mask, mem):
        """x [T, N, D], c [T, A, D] of a chunk of new frames at times ``t_pos`` [T];
        ``mem`` = None or (vis_k, vis_v, ctl_k, ctl_v, ring_pos) of this layer's cached frames.
        Returns the new (x, c) and this chunk's temporal (vis_k, vis_v, ctl_k, ctl_v)."""
        x = x + self.spatial(self.n_spatial(x), pos2d, key_mask)
        q, k, v = self.temporal.project(self.n_temporal(x), t_pos)
        qc, kc, vc = self.ctl_temporal.project(self.n_ctl(c), t_pos)
        if mem is None:
            kv_x, kv_c = (k, v, t_pos), (kc, vc, t_pos)
        else:
            mk, mv, mkc, mvc, ring_pos = mem
            cat = lambda a, b: jnp.concatenate([a, b.astype(a.dtype)], axis=0)  # noqa: E731
            all_pos = jnp.concatenate([ring_pos, t_pos])
            kv_x, kv_c = (cat(mk, k), cat(mv, v), all_pos), (cat(mkc, kc), cat(mvc, vc), all_pos)
        x = x + self.temporal.attend(q, t_pos, *kv_x)
        c = c + self.ctl_temporal.attend(qc, t_pos, *kv_c)
        c = c + self.ctl_mlp(self.n_ctl_mlp(c))
        x = x + self.cross(self.n_cross_q(x), self.n_cross_kv(c))
        x = x + self.mlp(self.n_mlp(x))
        return x, c, (k, v, kc, vc)


def _time_len(controls: Controls, field: str) -> int:
    return int(np.shape(controls[field])[0])


class WorldModel(nnx.Module):
    """F(z[<=t], c[<=t]) -> z_hat[t+1]. Methods are single instance; see the module docstring."""

    def __init__(self, cfg: WorldModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d = cfg.d_model
        self.tokenizer = ControlTokenizer(cfg.embodiment, cfg.control_dim, cfg.control_hidden, rngs=rngs)
        self.vis_in = nnx.Linear(cfg.latent_dim, d, rngs=rngs)
        self.ctl_in = nnx.Linear(cfg.control_dim, d, rngs=rngs)
        init = nnx.initializers.normal(0.02)
        self.view_embed = nnx.Param(init(rngs.params(), (cfg.num_views, d)))
        self.ctl_embed = nnx.Param(init(rngs.params(), (self.tokenizer.num_tokens, d)))

        @nnx.split_rngs(splits=cfg.layers)
        @nnx.vmap(in_axes=(0,), out_axes=0)
        def make_blocks(r: nnx.Rngs):
            return Block(cfg, rngs=r)

        self.blocks = make_blocks(rngs)
        self.out_norm = nnx.LayerNorm(d, rngs=rngs)
        # zero-initialised residual head: an untrained model predicts "nothing moves"
        self.out_proj = nnx.Linear(d, cfg.latent_dim, kernel_init=nnx.initializers.zeros, rngs=rngs)

    # ------------------------------------------------------------------ validation

    @property
    def embodiment(self) -> Embodiment:
        return get_embodiment(self.cfg.embodiment)

    def check_latents(self, z, name: str = "z", time_axis: bool = True) -> None:
        cfg = self.cfg
        want = (cfg.num_views, cfg.num_patches, cfg.latent_dim)
        shape = tuple(getattr(z, "shape", ()))
        if (shape[1:] if time_axis else shape) != want or (time_axis and len(shape) != 4):
            lead = "[T, " if time_axis else "["
            raise ValueError(
                f"{name}: expected shape {lead}V={want[0]}, P={want[1]}, Dx={want[2]}], got {shape}"
            )

    def check_view_mask(self, view_mask) -> None:
        shape = getattr(view_mask, "shape", None)
        if shape != (self.cfg.num_views,) or view_mask.dtype != jnp.bool_:
            raise ValueError(
                f"view_mask: expected bool[{self.cfg.num_views}], got {getattr(view_mask, 'dtype', None)}{shape}"
            )

    # ---------------------------------------------------------------- the core pass

    def _core(self, z, controls, view_mask, t_pos, cache: WMCache | None):
        """Runs a chunk of T new frames (at times t_pos) through all layers."""
        cfg = self.cfg
        t = z.shape[0]
        vmask = view_mask.astype(z.dtype)[None, :, None, None]
        x = self.vis_in(z * vmask) + self.view_embed[...][None, :, None, :]
        x = x.reshape(t, cfg.num_tokens, cfg.d_model)
        c = self.ctl_in(self.tokenizer(controls)) + self.ctl_embed[...][None]
        chex.assert_shape(c, (t, self.tokenizer.num_tokens, cfg.d_model))
        pos2d = grid_positions(cfg.num_views, cfg.grid)
        key_mask = jnp.repeat(view_mask, cfg.num_patches)

        graphdef, stacked = nnx.split(self.blocks)

        def layer(carry, xs):
            x, c = carry
            layer_state, mem = xs
            x, c, kv = nnx.merge(graphdef, layer_state)(x, c, t_pos, pos2d, key_mask, mem)
            return (x, c), (kv if cache is not None else None)

        mem = None if cache is None else (cache.vis.k, cache.vis.v, cache.ctl.k, cache.ctl.v)
        if cache is not None:
            ring_pos = jnp.broadcast_to(cache.vis.pos, (cfg.layers, cache.vis.slots))
            mem = (*mem, ring_pos)
        (x, _), kv = jax.lax.scan(layer, (x, c), (stacked, mem))
        delta = self.out_proj(self.out_norm(x)).reshape(z.shape)
        z_next = (z + delta.astype(z.dtype)) * vmask
        if cache is None:
            return z_next, None
        vk, vv, ck, cv = kv
        new = WMCache(
            vis=cache.vis.append(vk, vv, t_pos), ctl=cache.ctl.append(ck, cv, t_pos), t=cache.t + t, view_mask=cache.view_mask
        )
        return z_next, new

    # ----------------------------------------------------------------- public API

    def forward(
        self, z: Float[Array, "T V P Dx"], controls: Controls, view_mask: Bool[Array, "V"]
    ) -> Float[Array, "T V P Dx"]:
        """Teacher forcing: out[t] predicts z[t+1] from z[<=t], controls[<=t]."""
        self.check_latents(z)
        self.check_view_mask(view_mask)
        t = z.shape[0]
        check_controls(self.embodiment, controls, {f: t for f in self.embodiment.fields})
        out, _ = self._core(z, controls, view_mask, jnp.arange(t, dtype=jnp.int32), None)
        chex.assert_shape(out, z.shape)
        return out

    __call__ = forward

    def empty_cache(self, view_mask: Bool[Array, "V"], dtype=jnp.float32) -> WMCache:
        cfg = self.cfg
        ring = lambda n: KVRing.empty(cfg.layers, cfg.context, n, cfg.heads, cfg.head_dim, dtype)  # noqa: E731
        return WMCache(
            vis=ring(cfg.num_tokens), ctl=ring(self.tokenizer.num_tokens), t=jnp.zeros((), jnp.int32), view_mask=view_mask
        )

    def prefill(self, z_ctx: Float[Array, "Tp V P Dx"], controls_ctx: Controls, view_mask: Bool[Array, "V"]) -> WMCache:
        """Cache of Tp >= 0 frames whose controls (actions included) are all known."""
        self.check_latents(z_ctx, "z_ctx")
        self.check_view_mask(view_mask)
        tp = z_ctx.shape[0]
        check_controls(self.embodiment, controls_ctx, {f: tp for f in self.embodiment.fields})
        cache = self.empty_cache(view_mask, z_ctx.dtype)
        if tp == 0:
            return cache
        return self._core(z_ctx, controls_ctx, view_mask, jnp.arange(tp, dtype=jnp.int32), cache)[1]

    def step(self, cache: WMCache, z_t: Float[Array, "V P Dx"], control_t: Controls) -> tuple[Float[Array, "V P Dx"], WMCache]:
        """Appends frame ``cache.t`` (latents + its controls, fields without a time axis) and
        predicts the next frame. Computes only this frame."""
        self.check_latents(z_t, "z_t", time_axis=False)
        ctl = {k: jnp.asarray(v)[None] for k, v in control_t.items()}
        check_controls(self.embodiment, ctl, {f: 1 for f in self.embodiment.fields})
        z_next, cache = self._core(z_t[None], ctl, cache.view_mask, cache.t[None], cache)
        return z_next[0], cache

    def rollout(
        self, z_context: Float[Array, "Tctx V P Dx"], controls: Controls, view_mask: Bool[Array, "V"], horizon: int | None = None
    ) -> Float[Array, "H V P Dx"]:
        """Autoregressive H-step imagination with the KV cache (``lax.scan`` over steps)."""
        tctx, h, full = self._rollout_controls(z_context, controls, view_mask, horizon)
        cache = self.prefill(z_context[: tctx - 1], _slice(full, 0, tctx - 1), view_mask)
        out = self._steps(cache, z_context[tctx - 1], _slice(full, tctx - 1, tctx - 1 + h))
        chex.assert_shape(out, (h, *z_context.shape[1:]))
        return out

    def rollout_candidates(
        self,
        z_context: Float[Array, "Tctx V P Dx"],
        context_controls: Controls,
        chunks: Float[Array, "C H 7"],
        view_mask: Bool[Array, "V"],
    ) -> Float[Array, "C H V P Dx"]:
        """``rollout`` for C candidate chunks sharing one context: the Tctx - 1 frames whose
        actions are known are prefilled once; only the per-candidate steps are vmapped.
        ``context_controls``: ``actions`` [Tctx - 1, 7] (past) and state fields [Tctx]."""
        emb = self.embodiment
        self.check_latents(z_context, "z_context")
        tctx = z_context.shape[0]
        if tctx < 1:
            raise ValueError("z_context: expected at least one context frame, got 0")
        if chunks.ndim != 3 or chunks.shape[2] != emb.action_dim:
            raise ValueError(f"chunks: expected shape [C, H, {emb.action_dim}], got {chunks.shape}")
        lengths = {f: tctx for f in emb.state_fields} | {emb.action_field: tctx - 1}
        check_controls(emb, context_controls, lengths)
        past = {f: v[: tctx - 1] for f, v in context_controls.items()}
        cache = self.prefill(z_context[: tctx - 1], past, view_mask)

        def one(chunk):
            ctl = dict(context_controls)
            ctl[emb.action_field] = jnp.concatenate([context_controls[emb.action_field], chunk], axis=0)
            full = imagined_controls(emb, ctl, tctx)
            return self._steps(cache, z_context[tctx - 1], _slice(full, tctx - 1, ctl[emb.action_field].shape[0]))

        out = jax.vmap(one)(chunks)
        chex.assert_shape(out, (chunks.shape[0], chunks.shape[1], *z_context.shape[1:]))
        return out

    def rollout_recompute(
        self, z_context: Float[Array, "Tctx V P Dx"], controls: Controls, view_mask: Bool[Array, "V"], horizon: int | None = None
    ) -> Float[Array, "H V P Dx"]:
        """Same result as ``rollout`` without a cache: every step reruns ``forward`` over the whole
        (fixed-size, causally masked) history buffer. The reference and benchmark baseline."""
        tctx, h, full = self._rollout_controls(z_context, controls, view_mask, horizon)
        buf = jnp.concatenate([z_context, jnp.zeros((h - 1, *z_context.shape[1:]), z_context.dtype)], axis=0)

        def body(buf, j):
            pred = jax.lax.dynamic_index_in_dim(self.forward(buf, full, view_mask), tctx - 1 + j, keepdims=False)
            buf = jax.lax.dynamic_update_index_in_dim(buf, pred, jnp.minimum(tctx + j, buf.shape[0] - 1), 0)
            return buf, pred

        # the last write is clamped onto the final slot; nothing reads it afterwards
        _, preds = jax.lax.scan(body, buf, jnp.arange(h))
        return preds

    # ----------------------------------------------------------------- helpers

    def _rollout_controls(self, z_context, controls, view_mask, horizon):
        emb = self.embodiment
        self.check_latents(z_context, "z_context")
        self.check_view_mask(view_mask)
        tctx = z_context.shape[0]
        if tctx < 1:
            raise ValueError("z_context: expected at least one context frame, got 0")
        check_controls(emb, controls)
        n_act = _time_len(controls, emb.action_field)
        h = n_act - tctx + 1
        if horizon is not None and h != horizon:
            raise ValueError(
                f"controls[{emb.action_field!r}]: horizon={horizon} with {tctx} context frames needs "
                f"{tctx + horizon - 1} actions (Tctx - 1 past + H), got {n_act}"
            )
        if h < 1:
            raise ValueError(f"controls[{emb.action_field!r}]: need >= {tctx} actions for {tctx} context frames, got {n_act}")
        check_controls(emb, controls, {f: tctx for f in emb.state_fields})
        return tctx, h, imagined_controls(emb, controls, tctx)

    def _steps(self, cache: WMCache, z_last, ctl_tail: Controls):
        """Steps the cache through the H controls of ``ctl_tail``, feeding back predictions."""

        def body(carry, ctl):
            cache, z = carry
            z_next, cache = self.step(cache, z, ctl)
            return (cache, z_next), z_next

        _, preds = jax.lax.scan(body, (cache, z_last), ctl_tail)
        return preds


def _slice(controls: Controls, start: int, stop: int) -> dict:
    return {k: v[start:stop] for k, v in controls.items()}


def imagined_controls(emb: Embodiment, controls: Controls, t_known: int) -> dict:
    """Controls whose state fields are extended from ``t_known`` known steps to the length of the
    action field by dead reckoning from the last known state (the imagined-state rule)."""
    acts = controls[emb.action_field]
    n = acts.shape[0]
    out = {emb.action_field: acts}
    if n <= t_known:
        out.update({f: controls[f][:n] for f in emb.state_fields})
        return out
    last = {f: controls[f][t_known - 1] for f in emb.state_fields}
    future = imagine_states(emb, last, acts[t_known - 1 : n - 1])
    for f in emb.state_fields:
        out[f] = jnp.concatenate([controls[f][:t_known], future[f].astype(controls[f].dtype)], axis=0)
    return out


# ---------------------------------------------------------------- functional API


def init_world_model(cfg: WorldModelConfig, rng: jax.Array) -> ModelParams:
    return ModelParams.of(WorldModel(cfg, rngs=nnx.Rngs(rng)))


def param_count(cfg: WorldModelConfig) -> int:
    """Trainable parameters of a ``cfg`` world model (computed abstractly, nothing allocated)."""
    model = nnx.eval_shape(lambda: WorldModel(cfg, rngs=nnx.Rngs(0)))
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


def forward(params: ModelParams, z, controls: Controls, view_mask) -> Float[Array, "T V P Dx"]:
    """Teacher-forced next-step predictions; see ``WorldModel.forward``."""
    return params.merge().forward(z, controls, view_mask)


def prefill(params: ModelParams, z_ctx, controls_ctx: Controls, view_mask) -> WMCache:
    return params.merge().prefill(z_ctx, controls_ctx, view_mask)


def step(params: ModelParams, cache: WMCache, z_t, control_t: Controls):
    return params.merge().step(cache, z_t, control_t)


def rollout(params: ModelParams, z_context, controls: Controls, view_mask, horizon: int | None = None):
    """H-step cached rollout; vmappable over candidates with ``in_axes=(None, None, 0, None)``."""
    return params.merge().rollout(z_context, controls, view_mask, horizon)


def rollout_recompute(params: ModelParams, z_context, controls: Controls, view_mask, horizon: int | None = None):
    return params.merge().rollout_recompute(z_context, controls, view_mask, horizon)


def rollout_candidates(params: ModelParams, z_context, context_controls: Controls, chunks, view_mask):
    return params.merge().rollout_candidates(z_context, context_controls, chunks, view_mask)
