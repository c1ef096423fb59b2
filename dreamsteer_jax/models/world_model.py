"""The action-conditioned spatio-temporal latent world model (method.md, "The world model").

Indexing. Frame t has latents z[t] (V views x P patches x Dx) and controls c[t] = (action a[t]
executed from t to t+1, state s[t] observed at t). The model predicts z_hat[t+1] =
f(z[<=t], c[<=t]) as a residual on z[t]; ``forward`` returns it for every t (teacher forcing).

Architecture. Visual latents and control tokens (``ControlTokenizer``: one MLP per action/state
component) are linearly projected to width D; learned view and control-token embeddings
(optionally per-patch ones too, ``patch_embed``); RoPE (2-D over patch (row, col) in spatial
attention, 1-D over absolute time in temporal attention).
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

Inference. ``rollout`` / ``rollout_candidates`` use the batched fast path ``_imagine`` (the
control stream for the whole horizon first, then visual-only steps over token-major per-layer KV
rings written in place); ``prefill`` / ``step`` keep a ``WMCache`` for frame-by-frame use;
``rollout_recompute`` reruns ``forward`` every step (the reference). All three agree (tests).
Precision follows the parameters: ``cast_params(params, jnp.bfloat16)`` runs bf16 matmuls with
fp32 accumulation and fp32 norms/softmax. ``rollout_flops`` / ``train_flops`` count the work.

Rollout controls (``rollout``/``rollout_recompute``): a dict of data fields (docs/contracts.md)
with ``actions`` [Tctx + H - 1, 7] (the Tctx - 1 past actions, then the H-step candidate chunk)
and the state fields (``ee_pos``, ``ee_quat``, ``gripper_width``) for the Tctx context frames
only. Output z_hat[H] are the frames Tctx .. Tctx + H - 1, i.e. after each of the H actions.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models.attention import (
    RING_ATTENTION,
    CrossAttention,
    KVRing,
    SpatialAttention,
    TemporalAttention,
    grid_positions,
)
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
    attention_impl: str | None = None  # None: XLA; "cudnn": fused kernel where it applies (attention.use_cudnn)
    # A learned absolute embedding per (view, patch) added to the visual tokens. RoPE gives the
    # spatial attention relative offsets only, and the cross-attention to the control tokens
    # none: without it a patch knows where it is in the image only from its content (a linear
    # probe of the sim tokenizer's latents finds the patch row/col to about one patch). Zero-
    # initialised, so switching it on for a warm start begins from the same predictions.
    patch_embed: bool = False
    # TemporalAttention.attend_ring, the one-frame temporal attention of the cached rollouts over
    # the KV ring: "sdpa" = attention.attend (einsums, query length 1); "reduce" =
    # attention.attend_one_query (elementwise products and reductions in the ring's layout)
    ring_attention: str = "sdpa"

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
        if self.ring_attention not in RING_ATTENTION:
            raise ValueError(f"WorldModelConfig.ring_attention: expected one of {RING_ATTENTION}, got {self.ring_attention!r}")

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
    # the paper's sizes (method.md); cuDNN attention where it applies (bf16 on an NVIDIA GPU)
    "paper": WorldModelConfig(
        num_views=3, grid=16, latent_dim=1024, d_model=1536, layers=8, heads=24, context=16, control_dim=16,
        control_hidden=256, attention_impl="cudnn",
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
        self.n_temporal, self.temporal = norm(), TemporalAttention(d, h, cfg.context, b, joint=False, impl=impl,
                                                                  ring=cfg.ring_attention, rngs=rngs)
        self.n_ctl, self.ctl_temporal = norm(), TemporalAttention(d, h, cfg.context, b, joint=True, impl=impl, rngs=rngs)
        self.n_ctl_mlp, self.ctl_mlp = norm(), FeedForward(d, cfg.mlp_ratio, rngs=rngs)
        self.n_cross_q, self.n_cross_kv, self.cross = norm(), norm(), CrossAttention(d, h, impl=impl, rngs=rngs)
        self.n_mlp, self.mlp = norm(), FeedForward(d, cfg.mlp_ratio, rngs=rngs)

    # The control stream never reads the visual stream (the visual tokens only query it through
    # the cross-attention), so it can run apart: for a whole horizon at once before imagining.

    def control(self, c, t_pos, mem=None):
        """(ii): c [T, A, D] at times ``t_pos`` -> (new c, this chunk's temporal (k, v));
        ``mem`` = None or (k, v, pos) of cached earlier frames."""
        qc, kc, vc = self.ctl_temporal.project(self.n_ctl(c), t_pos)
        kv = (kc, vc, t_pos) if mem is None else _with_memory(mem, kc, vc, t_pos)
        c = c + self.ctl_temporal.attend(qc, t_pos, *kv)
        c = c + self.ctl_mlp(self.n_ctl_mlp(c))
        return c, (kc, vc)

    def cross_kv(self, c):
        """Cross-attention keys/values of the control tokens c [T, A, D] (each [T, A, H, Dh])."""
        return self.cross.kv(self.n_cross_kv(c))

    def visual(self, x, t_pos, pos2d, key_mask, cross_kv, mem=None):
        """(i) and (iii) and the MLP: x [T, N, D] -> (new x, this chunk's temporal (k, v))."""
        x = x + self.spatial(self.n_spatial(x), pos2d, key_mask)
        q, k, v = self.temporal.project(self.n_temporal(x), t_pos)
        kv = (k, v, t_pos) if mem is None else _with_memory(mem, k, v, t_pos)
        x = x + self.temporal.attend(q, t_pos, *kv)
        x = x + self.cross.attend_kv(self.n_cross_q(x), *cross_kv)
        x = x + self.mlp(self.n_mlp(x))
        return x, (k, v)

    def fused_qkv(self):
        """(spatial, temporal) one-matmul Q/K/V kernels for ``visual_decode``."""
        return self.spatial.heads.fused_qkv(), self.temporal.heads.fused_qkv()

    def visual_decode(self, x, t, pos2d, key_mask, cross_kv, ring_k, ring_v, ring_pos, slot, fused=None,
                      width: int | None = None):
        """``visual`` for ONE frame x [N, D] at time ``t`` against a token-major ring
        (ring_k/ring_v [N, S, H, Dh], ring_pos [S] already listing ``t`` at ``slot``): this
        frame's keys/values are written into the ring in place, then attended with it.
        ``fused``: optional ``fused_qkv()``. ``width``: static; attend only the ring's first
        ``width`` slots (the caller guarantees the others are empty). Returns (new x, ring_k, ring_v)."""
        fs, ft = (None, None) if fused is None else fused
        x = x + self.spatial(self.n_spatial(x)[None], pos2d, key_mask, fs)[0]
        q, k, v = self.temporal.project(self.n_temporal(x)[None], t[None], ft)  # [1, N, H, Dh]
        write = lambda ring, new: jax.lax.dynamic_update_slice_in_dim(  # noqa: E731
            ring, jnp.swapaxes(new, 0, 1).astype(ring.dtype), slot, axis=1)
        ring_k, ring_v = write(ring_k, k), write(ring_v, v)
        w = slice(None, width)
        x = x + self.temporal.attend_ring(q[0], t, ring_k[:, w], ring_v[:, w], ring_pos[w])
        ck, cv = cross_kv
        x = x + self.cross.attend_kv(self.n_cross_q(x)[None], ck[None], cv[None])[0]
        x = x + self.mlp(self.n_mlp(x))
        return x, ring_k, ring_v

    def __call__(self, x, c, t_pos, pos2d, key_mask, mem):
        """x [T, N, D], c [T, A, D] of a chunk of new frames at times ``t_pos`` [T];
        ``mem`` = None or (vis_k, vis_v, ctl_k, ctl_v, ring_pos) of this layer's cached frames.
        Returns the new (x, c) and this chunk's temporal (vis_k, vis_v, ctl_k, ctl_v)."""
        mem_x = mem_c = None
        if mem is not None:
            mk, mv, mkc, mvc, ring_pos = mem
            mem_x, mem_c = (mk, mv, ring_pos), (mkc, mvc, ring_pos)
        c, (kc, vc) = self.control(c, t_pos, mem_c)
        x, (k, v) = self.visual(x, t_pos, pos2d, key_mask, self.cross_kv(c), mem_x)
        return x, c, (k, v, kc, vc)


def _with_memory(mem, k, v, t_pos):
    """Cached keys/values/positions followed by a chunk's own."""
    mk, mv, pos = mem
    cat = lambda a, b: jnp.concatenate([a, b.astype(a.dtype)], axis=0)  # noqa: E731
    return cat(mk, k), cat(mv, v), jnp.concatenate([pos, t_pos])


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
        if cfg.patch_embed:
            self.patch_embed = nnx.Param(jnp.zeros((cfg.num_views, cfg.num_patches, d)))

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

    @property
    def compute_dtype(self):
        """Activations follow the parameters: cast the params (``cast_params``) to run in bf16."""
        return self.vis_in.kernel.dtype

    def _embed(self, z, view_mask):
        """z [T, V, P, Dx] -> visual tokens x [T, N, D] (absent views zeroed)."""
        cfg, dt = self.cfg, self.compute_dtype
        vmask = view_mask.astype(dt)[None, :, None, None]
        x = self.vis_in(z.astype(dt) * vmask) + self.view_embed[...].astype(dt)[None, :, None, :]
        if cfg.patch_embed:
            x = x + self.patch_embed[...].astype(dt)[None]
        return x.reshape(z.shape[0], cfg.num_tokens, cfg.d_model)

    def _embed_controls(self, controls):
        """controls (fields [T, .]) -> control tokens c [T, A, D]."""
        c = self.ctl_in(self.tokenizer(controls).astype(self.compute_dtype)) + self.ctl_embed[...][None]
        chex.assert_shape(c, (None, self.tokenizer.num_tokens, self.cfg.d_model))
        return c

    def _readout(self, x, z, view_mask):
        """Residual prediction z + delta(x) in z's dtype; absent views zeroed."""
        delta = self.out_proj(self.out_norm(x)).reshape(z.shape)
        return (z + delta.astype(z.dtype)) * view_mask.astype(z.dtype)[None, :, None, None]

    def _core(self, z, controls, view_mask, t_pos, cache: WMCache | None):
        """Runs a chunk of T new frames (at times t_pos) through all layers."""
        cfg = self.cfg
        x = self._embed(z, view_mask)
        c = self._embed_controls(controls)
        chex.assert_shape(c, (z.shape[0], self.tokenizer.num_tokens, cfg.d_model))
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
        z_next = self._readout(x, z, view_mask)
        if cache is None:
            return z_next, None
        vk, vv, ck, cv = kv
        new = WMCache(
            vis=cache.vis.append(vk, vv, t_pos), ctl=cache.ctl.append(ck, cv, t_pos), t=cache.t + t_pos.shape[0],
            view_mask=cache.view_mask,
        )
        return z_next, new

    # ------------------------------------------------------- batched imagination (fast path)

    def _imagine(self, z_ctx: Float[Array, "Tctx V P Dx"], ctl: Controls, view_mask: Bool[Array, "V"],
                 unroll: int = 1, ring_segments: int = 1):
        """Imagines C candidates from one shared context: ``ctl`` holds each candidate's full
        controls (fields [C, Tctx - 1 + H, .], states already imagined). Returns [C, H, V, P, Dx].
        ``unroll``: ``lax.scan``'s unroll of the H steps (>= H: all of them, no loop left in the
        program; the same result, a longer compile). ``ring_segments``: the H steps run as that
        many consecutive scans (at most H; an int >= 1, checked by ``rollout_candidates``); the steps
        of one scan attend only the ring slots filled by its last step, so the early steps do not
        read empty slots (until the ring wraps). The same result up to summation order; each
        segment compiles its own step body.

        1. Control stream, all candidates and all frames in one pass (it never reads the visual
           stream): per layer, the cross-attention keys/values of every frame.
        2. Visual prefill of the Tctx - 1 context frames, ONCE (they are the same for every
           candidate), into per-layer token-major rings of S = min(T_c, Tctx - 1 + H) slots.
        3. ``lax.scan`` over the H steps; each step runs only the visual stream of one frame per
           candidate (``jax.vmap`` over candidates, so every projection is one matmul over
           C * V * P tokens; Q/K/V as one [D, 3D] matmul), its layers unrolled so that each
           layer's ring is its own buffer, updated in place at a slot index shared by all
           candidates.
        The layers' parameters are sliced out of the stacked tree once per call (not per step),
        so no step copies weights; stage 1 and 2 run once, so unrolling them costs only compile.
        """
        cfg, dt = self.cfg, self.compute_dtype
        emb = self.embodiment
        tctx = z_ctx.shape[0]
        n_cand, total = np.shape(ctl[emb.action_field])[:2]
        h = total - tctx + 1
        slots = min(cfg.context, total)
        graphdef, stacked = nnx.split(self.blocks)
        layer_states = [jax.tree.map(lambda a, i=i: a[i], stacked) for i in range(cfg.layers)]
        # one [D, 3D] Q/K/V matmul per self-attention in the steps, its kernel built once per call
        fused = [nnx.merge(graphdef, st).fused_qkv() for st in layer_states]
        pos2d = grid_positions(cfg.num_views, cfg.grid)
        key_mask = jnp.repeat(view_mask, cfg.num_patches)

        # 1. the control stream -> cross K/V [C, L, T, A, heads, Dh]
        def control_stream(ctl_one):
            t_pos = jnp.arange(total, dtype=jnp.int32)
            c, kvs = self._embed_controls(ctl_one), []
            for st in layer_states:
                blk = nnx.merge(graphdef, st)
                c, _ = blk.control(c, t_pos)
                kvs.append(blk.cross_kv(c))
            return tuple(jnp.stack(x) for x in zip(*kvs))

        cross_k, cross_v = jax.vmap(control_stream)(ctl)

        # 2. the shared visual prefill of the context frames 0 .. Tctx - 2
        ring_shape = (cfg.num_tokens, slots, cfg.heads, cfg.head_dim)
        rings = [(jnp.zeros(ring_shape, dt), jnp.zeros(ring_shape, dt)) for _ in range(cfg.layers)]
        ring_pos = jnp.full((slots,), -1, jnp.int32)
        tp = tctx - 1
        if tp > 0:
            keep = min(tp, slots)  # static: the last `keep` context frames fit the ring
            times = np.arange(tp - keep, tp)
            slot_idx = times % slots
            x = self._embed(z_ctx[:tp], view_mask)
            t_pos = jnp.arange(tp, dtype=jnp.int32)
            for i, st in enumerate(layer_states):
                # context frames' controls are the same for every candidate: take candidate 0's
                x, (k, v) = nnx.merge(graphdef, st).visual(x, t_pos, pos2d, key_mask,
                                                           (cross_k[0, i, :tp], cross_v[0, i, :tp]))
                put = lambda ring, new: ring.at[:, slot_idx].set(jnp.swapaxes(new[-keep:], 0, 1).astype(dt))  # noqa: E731
                rings[i] = (put(rings[i][0], k), put(rings[i][1], v))
            ring_pos = ring_pos.at[slot_idx].set(jnp.asarray(times, jnp.int32))
        rings = jax.tree.map(lambda r: jnp.broadcast_to(r, (n_cand, *r.shape)), rings)

        # 3. the H imagined steps
        def frame(z, rings, ck, cv, t, slot, ring_pos, width):  # one candidate, one frame
            x = self._embed(z[None], view_mask)[0]
            new = []
            for i, st in enumerate(layer_states):
                x, rk, rv = nnx.merge(graphdef, st).visual_decode(
                    x, t, pos2d, key_mask, (ck[i], cv[i]), *rings[i], ring_pos, slot, fused[i], width)
                new.append((rk, rv))
            return self._readout(x[None], z[None], view_mask)[0], new

        def body(width, carry, xs):
            z, rings, ring_pos = carry
            j, ck, cv = xs
            t = (tctx - 1 + j).astype(jnp.int32)
            slot = t % slots
            ring_pos = jax.lax.dynamic_update_index_in_dim(ring_pos, t, slot, 0)
            one = functools.partial(frame, width=width)
            z, rings = jax.vmap(one, in_axes=(0, 0, 0, 0, None, None, None))(z, rings, ck, cv, t, slot, ring_pos)
            return (z, rings, ring_pos), z

        step_kv = lambda a: jnp.moveaxis(a[:, :, tctx - 1 :], 2, 0)  # noqa: E731  [H, C, L, A, heads, Dh]
        xs = (jnp.arange(h, dtype=jnp.int32), step_kv(cross_k), step_kv(cross_v))
        carry = (jnp.broadcast_to(z_ctx[-1], (n_cand, *z_ctx.shape[1:])), rings, ring_pos)
        preds = []
        for seg in np.array_split(np.arange(h), min(ring_segments, h)):  # static, a few segments
            a, b = int(seg[0]), int(seg[-1]) + 1
            # before the ring wraps, steps 0 .. b-1 and the context fill exactly slots 0 .. tp + b - 1
            width = min(slots, tp + b)
            carry, p = jax.lax.scan(functools.partial(body, width), carry, jax.tree.map(lambda x: x[a:b], xs),
                                    unroll=unroll)
            preds.append(p)
        return jnp.swapaxes(jnp.concatenate(preds), 0, 1)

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

    def empty_cache(self, view_mask: Bool[Array, "V"], dtype=None) -> WMCache:
        cfg = self.cfg
        dtype = self.compute_dtype if dtype is None else dtype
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
        cache = self.empty_cache(view_mask)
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
        out = self._imagine(z_context, {k: v[None] for k, v in full.items()}, view_mask)[0]
        chex.assert_shape(out, (h, *z_context.shape[1:]))
        return out

    def rollout_candidates(
        self,
        z_context: Float[Array, "Tctx V P Dx"],
        context_controls: Controls,
        chunks: Float[Array, "C H 7"],
        view_mask: Bool[Array, "V"],
        unroll: int = 1,
        ring_segments: int = 1,
    ) -> Float[Array, "C H V P Dx"]:
        """``rollout`` for C candidate chunks sharing one context, as one batched computation
        (see ``_imagine``): the context frames are prefilled once, each step is one pass over
        all candidates' frames. ``context_controls``: ``actions`` [Tctx - 1, 7] (past) and
        state fields [Tctx]. ``unroll``, ``ring_segments``: of the H-step loop (``_imagine``)."""
        emb = self.embodiment
        self.check_latents(z_context, "z_context")
        self.check_view_mask(view_mask)
        tctx = z_context.shape[0]
        if tctx < 1:
            raise ValueError("z_context: expected at least one context frame, got 0")
        if chunks.ndim != 3 or chunks.shape[2] != emb.action_dim or chunks.shape[1] < 1:
            raise ValueError(f"chunks: expected shape [C, H >= 1, {emb.action_dim}], got {chunks.shape}")
        if not isinstance(ring_segments, int) or ring_segments < 1:
            raise ValueError(f"ring_segments: expected an int >= 1, got {ring_segments!r}")
        lengths = {f: tctx for f in emb.state_fields} | {emb.action_field: tctx - 1}
        check_controls(emb, context_controls, lengths)

        def full(chunk):
            ctl = dict(context_controls)
            ctl[emb.action_field] = jnp.concatenate([context_controls[emb.action_field], chunk.astype(
                context_controls[emb.action_field].dtype)], axis=0)
            return imagined_controls(emb, ctl, tctx)

        out = self._imagine(z_context, jax.vmap(full)(chunks), view_mask, unroll, ring_segments)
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


def cast_params(params: ModelParams, dtype) -> ModelParams:
    """The same model with floating parameters in ``dtype``; activations follow (bf16 inference:
    bf16 matmul inputs, float32 accumulation inside the matmuls, float32 norms and softmax)."""
    cast = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
    return ModelParams(graphdef=params.graphdef, state=jax.tree.map(cast, params.state))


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


def rollout_candidates(params: ModelParams, z_context, context_controls: Controls, chunks, view_mask,
                       unroll: int = 1, ring_segments: int = 1):
    return params.merge().rollout_candidates(z_context, context_controls, chunks, view_mask, unroll, ring_segments)


# ------------------------------------------------------------------ analytic cost model


def frame_flops(cfg: WorldModelConfig, t: int) -> dict[str, int]:
    """Multiply-add FLOPs (2 per MAC) of one frame at absolute time ``t`` through the model: the
    visual stream (V*P tokens) and the control stream (A tokens) separately, counting only the
    keys a query may see (spatial: the frame; temporal: min(t + 1, T_c) frames; cross: A)."""
    d, n, r = cfg.d_model, cfg.num_tokens, cfg.mlp_ratio
    emb = get_embodiment(cfg.embodiment)
    a = emb.num_tokens
    tk = min(t + 1, cfg.context)
    vis_layer = (8 * n * d * d + 4 * n * n * d  # spatial: q, k, v, o; QK^T and PV
                 + 8 * n * d * d + 4 * n * tk * d  # temporal per token
                 + 4 * n * d * d + 4 * n * a * d  # cross: q, o; attention over A tokens
                 + 4 * r * n * d * d)  # MLP
    ctl_layer = (8 * a * d * d + 4 * a * (a * tk) * d  # joint temporal over (time, token)
                 + 4 * r * a * d * d  # control MLP
                 + 4 * a * d * d)  # cross-attention keys/values
    tok = sum(2 * c.width * cfg.control_hidden + 2 * cfg.control_hidden * c.num_tokens * cfg.control_dim
              for c in emb.components)
    return {
        "visual": cfg.layers * vis_layer + 2 * 2 * n * cfg.latent_dim * d,  # + vis_in, out_proj
        "control": cfg.layers * ctl_layer + 2 * a * cfg.control_dim * d + tok,
    }


def rollout_flops(cfg: WorldModelConfig, candidates: int, tctx: int, horizon: int, mode: str = "cached") -> int:
    """FLOPs of imagining ``candidates`` chunks of ``horizon`` steps from ``tctx`` context frames.

    ``cached``: the necessary work (``rollout_candidates``): the Tctx - 1 context frames once,
    then one frame per candidate and step, plus the control stream of every candidate's frames.
    ``sequential``: the same, with the context prefilled per candidate. ``recompute``: every step
    reruns the whole Tctx + H - 1 frame buffer of every candidate (``rollout_recompute``)."""
    total = tctx - 1 + horizon
    f = [frame_flops(cfg, t) for t in range(total)]
    ctl = sum(x["control"] for x in f)
    ctx_vis = sum(x["visual"] for x in f[: tctx - 1])
    step_vis = sum(x["visual"] for x in f[tctx - 1 :])
    if mode == "cached":
        return ctx_vis + candidates * (step_vis + ctl)
    if mode == "sequential":
        return candidates * (ctx_vis + step_vis + ctl)
    if mode == "recompute":
        return candidates * horizon * sum(x["visual"] + x["control"] for x in f)
    raise ValueError(f"rollout_flops mode: expected 'cached', 'sequential' or 'recompute', got {mode!r}")


def train_flops(cfg: WorldModelConfig, batch: int, window: int) -> int:
    """FLOPs of one teacher-forcing training step on ``batch`` windows of ``window`` frames:
    forward + backward = 3 x forward (weight and input gradients)."""
    return 3 * batch * sum(sum(frame_flops(cfg, t).values()) for t in range(window))
