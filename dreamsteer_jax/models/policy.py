"""The base policy: a ``Policy`` protocol and a pi0-style flow-matching action-chunk policy.

``Policy`` protocol
-------------------
Anything with ``horizon`` and ``sample(params, obs, instruction_tokens, rng, K)`` returning
joint chunks ``float32[K, H+1, 8]`` (7 arm joint targets in rad + gripper command in [0, 1];
row 0 = the current joint configuration) can be steered. ``sample`` is pure and jittable with
``K`` static; the observation is encoded ONCE and shared by the K samples; the K samples are
independent draws that differ from each other and are reproducible for a given ``rng``.

Wrapping an external policy (no network code lives here):
* A JAX pi0 checkpoint (openpi's Flax NNX ``Pi0`` model): write a small class whose ``params``
  are the checkpoint's ``nnx.State`` and whose ``sample`` (a) maps our ``Observation`` to
  openpi's observation (left/right/wrist images resized to 224 and scaled to [-1, 1], the
  8-dim DROID state = joint positions + gripper, tokenized prompt from the instruction text),
  (b) calls the model's prefix pass once (the image/text KV cache) and runs its Euler sampler
  under ``jax.vmap`` over ``jax.random.split(rng, K)`` with that cache closed over, and (c)
  un-normalizes with the checkpoint's norm stats and maps the DROID joint-velocity/position
  chunk to absolute joint targets, prepending ``obs.joint_pos`` as row 0.
* A policy behind openpi's websocket policy server cannot run inside jit: call it K times on
  the host (each request with its own seed, or one request if the server returns a batch),
  stack the returned chunks into [K, H+1, 8] and feed them to the jitted remainder of the
  steering step as an input array; the protocol is then filled on the host, outside jit.

Flow-matching policy (``FlowPolicyModel``, wrapped by ``FlowPolicy``)
--------------------------------------------------------------------
Context (computed once per observation): each present view -> a shared ``ConvEncoder``
(FiLM-conditioned on the instruction embedding) + a learned view embedding; the proprio vector
(joint_pos 7, ee_pos 3, ee_quat 4, gripper_width 1 = 15, standardised with stored statistics)
-> MLP; the instruction embedding -> linear. These V + 2 tokens (missing views masked out via
``view_mask``) are projected once into per-layer cross-attention keys/values. With
``view_tokens="grid"`` the encoder's last feature grid (g x g cells per view, linear + learned 2-D
position + view embedding) is added as V * g * g more tokens: a single pooled token per view
has to squeeze the object's position into a few keypoints, and the pooled policies reach mostly
for the average position (below); grid cells let the action expert attend to where things are.

Auxiliary localisation (training only, ``target_loss_weight > 0``): an MLP head reads the V
(instruction-conditioned) view features and regresses the named object's grasp point
(``(p - TARGET_CENTER) / TARGET_SCALE``, from the privileged ``target_pos`` data field), meant to
teach the encoder where the named object is, as pi0's pretrained vision-language backbone brings
that knowledge. Sampling never uses the head. Why: behaviour cloning alone learns a policy that
reaches mostly for the average object position (``experiments/policy_fit.py``'s
``target_response_slope``: 0.26 at 128 demos, 0.35 at 512, against the demos' 1.02), since N
demos hold only N object placements (``experiments/encoder_localization.py``); the head on the
demo frames alone does not fix it (slope 0.43 at 128 demos). ``localization_loss`` gives the head
label-only scenes (``data.scenes``: reset + render, far cheaper than demonstrations;
``TrainSchedule.policy_scenes``), co-trained with the demonstrations: with 8,192 of them and
512 demos the slope is 0.92 and closed-loop success in distribution 1 % -> 58 % (200 episodes;
``results/policy_quality.md``, ``results/cpu/README.md``). On in the ``sim`` preset, off in ``tiny``.

Action expert: the H+1 chunk tokens (linear of the noisy normalised chunk, mixed with a
sinusoidal flow-time embedding by an MLP as in pi0, plus learned positions) go through
``num_layers`` blocks of bidirectional self-attention, cross-attention to the context and an
MLP, scanned over layers; a linear head gives the velocity field [H+1, 8].

Action representation: the model works on ``z = (d - mean) / std`` with
``d[j, :7] = chunk[j, :7] - joint_pos`` (deltas from the current configuration) and
``d[j, 7] = chunk[j, 7]`` (the gripper command, absolute); ``mean``/``std`` are per (row, dim)
statistics stored in the module as ``Stat`` variables (saved with the parameters, not trained;
rows whose std is 0, such as row 0's joint deltas, use std 1). Samples are mapped back to
absolute targets; row 0's joints are set to ``obs.joint_pos`` exactly; the gripper is clipped
to [0, 1].

Flow convention (rectified flow; pi0 uses the mirror image t -> 1 - t): ``x_t = (1 - t) eps +
t z`` with eps ~ N(0, I), target velocity ``z - eps``; training times ``t = 1 - u``,
``u ~ Beta(1.5, 1)`` (more weight on the noisy end, like pi0), clipped to [0, 0.999];
sampling integrates dx/dt = v from t = 0 (noise) to 1 with ``flow_steps`` Euler steps in a
``lax.scan``. The loss skips row 0's joints (overwritten at sampling).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol, runtime_checkable

import chex
import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray, UInt8

from dreamsteer_jax.checks import check_array
from dreamsteer_jax.models import FunctionalModel
from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.models.encoders import (
    MLP,
    ConvEncoder,
    LayerStack,
    TransformerBlock,
    sinusoidal_embedding,
)
from dreamsteer_jax.types import JOINT_DIM, Observation

PROPRIO_DIM = 15  # joint_pos 7 + ee_pos 3 + ee_quat 4 + gripper_width 1
TARGET_CENTER = (0.5, 0.0, 0.05)  # m: the middle of the object workspace; grasp points are regressed
TARGET_SCALE = 0.2  # as (p - TARGET_CENTER) / TARGET_SCALE, about unit scale
def target_label(target_pos: Float[Array, "3"]) -> Float[Array, "3"]:
    """A grasp point (m, world) as the localisation heads regress it: about unit scale."""
    return (target_pos.astype(jnp.float32) - jnp.asarray(TARGET_CENTER)) / TARGET_SCALE


_PROPRIO_FIELDS = (("joint_pos", 7), ("ee_pos", 3), ("ee_quat", 4), ("gripper_width", 1))
_STD_FLOOR = 1e-6


@runtime_checkable
class Policy(Protocol):
    """A stochastic action-chunk policy the steering loop can sample from."""

    horizon: int

    def sample(
        self,
        params,
        obs: Observation,
        instruction_tokens: Int[Array, "L"],
        rng: PRNGKeyArray,
        K: int,
    ) -> Float[Array, "K H+1 8"]:
        """K joint chunks for one observation (row 0 = current configuration)."""
        ...


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Sizes of the flow-matching policy. ``width`` is the token width D of the action expert."""

    image_size: int = 32
    num_views: int = 3  # always len(types.VIEWS): absent views are zeros with view_mask False
    horizon: int = 10
    width: int = 64
    enc_channels: tuple[int, ...] = (16, 32, 32)
    enc_strides: tuple[int, ...] = (2, 2, 1)
    num_layers: int = 2
    num_heads: int = 4
    mlp_ratio: int = 2
    flow_steps: int = 10
    time_beta: tuple[float, float] = (1.5, 1.0)
    film: bool = True  # instruction-conditioned vision features
    text: text_lib.TextConfig = text_lib.PRESETS["tiny"]
    target_loss_weight: float = 0.0  # auxiliary grasp-point regression from the views (0 = no head)
    # "pooled": one context token per view (the encoder's keypoint + average readout); "grid": also
    # the last encoder stage's feature grid as g*g tokens per view (2-D position embeddings), so
    # the action expert can attend to where things are
    view_tokens: str = "pooled"

    def __post_init__(self):
        for name in ("image_size", "num_views", "horizon", "width", "num_heads", "mlp_ratio", "flow_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"PolicyConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.num_layers < 1:
            raise ValueError(f"PolicyConfig.num_layers: expected >= 1, got {self.num_layers}")
        if self.width % self.num_heads or self.width % 2:
            raise ValueError(
                f"PolicyConfig.width: expected an even multiple of num_heads={self.num_heads}, got {self.width}"
            )
        if len(self.enc_channels) != len(self.enc_strides):
            raise ValueError(
                "PolicyConfig.enc_channels/enc_strides: expected equal lengths, got "
                f"{len(self.enc_channels)} and {len(self.enc_strides)}"
            )
        if min(self.time_beta) <= 0:
            raise ValueError(f"PolicyConfig.time_beta: expected positive (a, b), got {self.time_beta}")
        if self.view_tokens not in ("pooled", "grid"):
            raise ValueError(f"PolicyConfig.view_tokens: expected 'pooled' or 'grid', got {self.view_tokens!r}")
        if not (math.isfinite(self.target_loss_weight) and self.target_loss_weight >= 0):
            raise ValueError(f"PolicyConfig.target_loss_weight: expected a finite value >= 0, got {self.target_loss_weight}")

    @property
    def chunk_shape(self) -> tuple[int, int]:
        return (self.horizon + 1, JOINT_DIM)

    @property
    def grid_size(self) -> int:
        """g: the side of the encoder's last feature grid ("SAME" padding: ceil-divided per stage)."""
        g = self.image_size
        for s in self.enc_strides:
            g = -(-g // s)
        return g


PRESETS: dict[str, PolicyConfig] = {
    "tiny": PolicyConfig(),
    "sim": PolicyConfig(
        image_size=64,
        num_views=3,
        width=256,
        enc_channels=(32, 64, 128, 128),
        enc_strides=(2, 2, 2, 1),
        num_layers=4,
        num_heads=8,
        text=text_lib.PRESETS["sim"],
        target_loss_weight=1.0,  # with TrainSchedule.policy_scenes: what lets it localise (module docstring)
    ),
    "paper": PolicyConfig(
        image_size=224,
        num_views=3,
        width=1024,
        enc_channels=(64, 128, 256, 512, 512),
        enc_strides=(2, 2, 2, 2, 1),
        num_layers=8,
        num_heads=16,
        mlp_ratio=4,
        text=text_lib.PRESETS["paper"],
    ),
}


class Stat(nnx.Variable):
    """Data statistics stored with the parameters (checkpointed, never trained)."""


def check_observation(obs: Observation, cfg: PolicyConfig) -> None:
    """Raises a ValueError/TypeError naming the first field of ``obs`` that breaks the contract
    (single instance, ``cfg.num_views`` views of ``cfg.image_size``). Static: runs at trace time."""
    if not isinstance(obs, Observation):
        raise TypeError(f"obs: expected types.Observation, got {type(obs).__name__}")
    v, s = cfg.num_views, cfg.image_size
    images = obs.images
    if getattr(images, "shape", None) != (v, s, s, 3):
        raise ValueError(f"obs.images: expected shape ({v}, {s}, {s}, 3), got {getattr(images, 'shape', None)}")
    if images.dtype != jnp.uint8:
        raise TypeError(f"obs.images: expected dtype uint8, got {images.dtype}")
    if getattr(obs.view_mask, "shape", None) != (v,):
        raise ValueError(f"obs.view_mask: expected shape ({v},), got {getattr(obs.view_mask, 'shape', None)}")
    if obs.view_mask.dtype != jnp.bool_:
        raise TypeError(f"obs.view_mask: expected dtype bool, got {obs.view_mask.dtype}")
    for name, width in _PROPRIO_FIELDS:
        x = getattr(obs, name)
        if getattr(x, "shape", None) != (width,):
            raise ValueError(f"obs.{name}: expected shape ({width},), got {getattr(x, 'shape', None)}")
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise TypeError(f"obs.{name}: expected a float dtype, got {x.dtype}")
        check_array(x, f"obs.{name}", finite=True)  # concrete inputs only (no-op under jit)


def proprio_vector(obs: Observation) -> Float[Array, "15"]:
    """Concatenates the proprio fields of one observation (float32[15])."""
    return jnp.concatenate([getattr(obs, name).astype(jnp.float32) for name, _ in _PROPRIO_FIELDS])


def chunk_to_relative(chunk: Float[Array, "H+1 8"], joint_pos: Float[Array, "7"]) -> Float[Array, "H+1 8"]:
    """Absolute joint chunk -> (joint deltas from ``joint_pos``, absolute gripper)."""
    return chunk.at[:, :7].add(-joint_pos[None, :])


def relative_to_chunk(rel: Float[Array, "H+1 8"], joint_pos: Float[Array, "7"]) -> Float[Array, "H+1 8"]:
    """Inverse of ``chunk_to_relative``; row 0's joints become ``joint_pos`` exactly and the
    gripper is clipped to [0, 1]."""
    joints = (rel[:, :7] + joint_pos[None, :]).at[0].set(joint_pos)
    return jnp.concatenate([joints, jnp.clip(rel[:, 7:], 0.0, 1.0)], axis=-1)


@chex.dataclass(frozen=True)
class PolicyContext:
    """The encoded observation: per-layer cross-attention K/V of the context tokens."""

    keys: Float[Array, "N S heads Dh"]
    values: Float[Array, "N S heads Dh"]
    mask: Bool[Array, "S"]


class FlowPolicyModel(nnx.Module):
    """Flow-matching action-chunk policy (single instance; see the module docstring)."""

    def __init__(self, cfg: PolicyConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d, t = cfg.width, cfg.text.out_dim
        self.text = text_lib.TextEncoder(cfg.text, rngs=rngs)
        self.vision = ConvEncoder(
            cfg.image_size, cfg.enc_channels, cfg.enc_strides, d, cond_dim=t if cfg.film else 0, rngs=rngs
        )
        self.view_embed = nnx.Param(0.02 * jax.random.normal(rngs.params(), (cfg.num_views, d)))
        if cfg.view_tokens == "grid":
            self.grid_proj = nnx.Linear(cfg.enc_channels[-1], d, rngs=rngs)
            self.grid_pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (cfg.grid_size**2, d)))
        self.proprio_mlp = MLP(PROPRIO_DIM, d, d, rngs=rngs)
        self.text_proj = nnx.Linear(t, d, rngs=rngs)
        self.ctx_norm = nnx.LayerNorm(d, rngs=rngs)
        self.action_in = nnx.Linear(JOINT_DIM, d, rngs=rngs)
        self.action_time_mlp = MLP(2 * d, d, d, rngs=rngs)
        self.chunk_pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (cfg.horizon + 1, d)))
        self.expert = LayerStack(
            lambda r: TransformerBlock(d, cfg.num_heads, cfg.mlp_ratio, cross=True, rngs=r),
            cfg.num_layers,
            rngs=rngs,
        )
        self.out_norm = nnx.LayerNorm(d, rngs=rngs)
        self.out = nnx.Linear(d, JOINT_DIM, rngs=rngs)
        self.target_head = MLP(cfg.num_views * d, d, 3, rngs=rngs) if cfg.target_loss_weight > 0 else None
        self.action_mean = Stat(jnp.zeros(cfg.chunk_shape))
        self.action_std = Stat(jnp.ones(cfg.chunk_shape))
        self.proprio_mean = Stat(jnp.zeros((PROPRIO_DIM,)))
        self.proprio_std = Stat(jnp.ones((PROPRIO_DIM,)))

    # ----- statistics -------------------------------------------------------------------------
    def set_stats(self, action_mean, action_std, proprio_mean, proprio_std) -> None:
        """Stores normalisation statistics (host side, before training); std floors at 1e-6 -> 1."""
        h1 = self.cfg.chunk_shape
        for name, x, shape in (
            ("action_mean", action_mean, h1),
            ("action_std", action_std, h1),
            ("proprio_mean", proprio_mean, (PROPRIO_DIM,)),
            ("proprio_std", proprio_std, (PROPRIO_DIM,)),
        ):
            if jnp.shape(x) != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {jnp.shape(x)}")
        fix = lambda s: jnp.where(jnp.asarray(s) > _STD_FLOOR, s, 1.0).astype(jnp.float32)
        self.action_mean[...] = jnp.asarray(action_mean, jnp.float32)
        self.action_std[...] = fix(action_std)
        self.proprio_mean[...] = jnp.asarray(proprio_mean, jnp.float32)
        self.proprio_std[...] = fix(proprio_std)

    def normalize_chunk(self, chunk: Float[Array, "H+1 8"], joint_pos: Float[Array, "7"]) -> Float[Array, "H+1 8"]:
        return (chunk_to_relative(chunk, joint_pos) - self.action_mean[...]) / self.action_std[...]

    def unnormalize_chunk(self, z: Float[Array, "H+1 8"], joint_pos: Float[Array, "7"]) -> Float[Array, "H+1 8"]:
        return relative_to_chunk(z * self.action_std[...] + self.action_mean[...], joint_pos)

    # ----- the two halves ---------------------------------------------------------------------
    def encode(self, obs: Observation, tokens: Int[Array, "L"]) -> PolicyContext:
        """Observation + instruction -> per-layer K/V of the context tokens: V views + proprio +
        instruction (S = V + 2), with ``view_tokens="grid"`` preceded by V * g * g grid cells."""
        return self._encode(obs, tokens)[0]

    def _encode(self, obs: Observation, tokens: Int[Array, "L"]) -> tuple[PolicyContext, Float[Array, "V D"]]:
        """``encode`` and the view features it started from (the auxiliary head reads them)."""
        check_observation(obs, self.cfg)
        e, features, grids = self._view_features(obs.images, tokens)
        proprio = (proprio_vector(obs) - self.proprio_mean[...]) / self.proprio_std[...]
        views = features + self.view_embed[...]
        ctx = jnp.concatenate([views, self.proprio_mlp(proprio)[None], self.text_proj(e)[None]])
        mask = jnp.concatenate([obs.view_mask, jnp.ones((2,), bool)])
        if self.cfg.view_tokens == "grid":
            v, g = self.cfg.num_views, self.cfg.grid_size
            chex.assert_shape(grids, (v, g, g, self.cfg.enc_channels[-1]))
            cells = self.grid_proj(grids.reshape(v, g * g, -1)) + self.grid_pos[...][None] + self.view_embed[...][:, None]
            ctx = jnp.concatenate([cells.reshape(v * g * g, -1), ctx])
            mask = jnp.concatenate([jnp.repeat(obs.view_mask, g * g), mask])
        ctx = self.ctx_norm(ctx)
        keys, values = self.expert.map(lambda block: block.cross_attn.kv(ctx))
        return PolicyContext(keys=keys, values=values, mask=mask), features

    def _view_features(
        self, images: UInt8[Array, "V h w 3"], tokens: Int[Array, "L"]
    ) -> tuple[Float[Array, "Dt"], Float[Array, "V D"], Float[Array, "V g g C"]]:
        """The instruction embedding and each view's (instruction-conditioned) encoder output."""
        text_lib.check_tokens(tokens, self.cfg.text)
        e = self.text(tokens)
        cond = e if self.cfg.film else None
        features, grids = jax.vmap(lambda img: self.vision.features(img, cond))(images)
        return e, features, grids

    def _target_mse(
        self, features: Float[Array, "V D"], view_mask: Bool[Array, "V"], target_pos: Float[Array, "3"]
    ) -> Float[Array, ""]:
        """MSE of the auxiliary head's normalised grasp-point regression from the present views."""
        chex.assert_shape(target_pos, (3,))
        present = view_mask.astype(features.dtype)[:, None]
        predicted = self.target_head((features * present).reshape(-1))
        return jnp.mean(jnp.square(predicted - target_label(target_pos)))

    def localization_loss(
        self, images: UInt8[Array, "V h w 3"], view_mask: Bool[Array, "V"], tokens: Int[Array, "L"],
        target_pos: Float[Array, "3"],
    ) -> Float[Array, ""]:
        """The auxiliary head's loss on a label-only scene (no proprio, no chunk: ``data.scenes``);
        needs ``cfg.target_loss_weight > 0`` (the head exists only then)."""
        if self.target_head is None:
            raise ValueError("localization_loss: the policy has no target head; set policy.target_loss_weight > 0")
        chex.assert_shape(view_mask, (self.cfg.num_views,))
        return self._target_mse(self._view_features(images, tokens)[1], view_mask, target_pos)

    def velocity(self, ctx: PolicyContext, x: Float[Array, "H+1 8"], t: Float[Array, ""]) -> Float[Array, "H+1 8"]:
        """The predicted flow velocity at noisy normalised chunk ``x`` and time ``t``."""
        d = self.cfg.width
        a = self.action_in(x)
        temb = jnp.broadcast_to(sinusoidal_embedding(t, d), a.shape)
        h = self.action_time_mlp(jnp.concatenate([a, temb], axis=-1)) + self.chunk_pos[...]
        full = jnp.ones((h.shape[0],), bool)
        h = self.expert.apply(
            lambda block, h, kv: block(h, full, kv, ctx.mask), h, (ctx.keys, ctx.values)
        )
        return self.out(self.out_norm(h))

    # ----- sampling and loss ------------------------------------------------------------------
    def integrate(self, ctx: PolicyContext, rng: PRNGKeyArray) -> Float[Array, "H+1 8"]:
        """Euler integration from Gaussian noise (t = 0) to a normalised chunk (t = 1)."""
        n = self.cfg.flow_steps
        dt = 1.0 / n

        def step(x, i):
            return x + dt * self.velocity(ctx, x, i * dt), None

        x0 = jax.random.normal(rng, self.cfg.chunk_shape)
        return jax.lax.scan(step, x0, jnp.arange(n, dtype=jnp.float32))[0]

    def sample(self, obs: Observation, tokens: Int[Array, "L"], rng: PRNGKeyArray, K: int) -> Float[Array, "K H+1 8"]:
        """K absolute joint chunks; the context is encoded once and shared (closed over)."""
        check_num_samples(K)
        ctx = self.encode(obs, tokens)
        z = jax.vmap(lambda key: self.integrate(ctx, key))(jax.random.split(rng, K))
        chunks = jax.vmap(lambda zk: self.unnormalize_chunk(zk, obs.joint_pos.astype(jnp.float32)))(z)
        chex.assert_shape(chunks, (K, *self.cfg.chunk_shape))
        return chunks

    def flow_loss(
        self, obs: Observation, tokens: Int[Array, "L"], chunk: Float[Array, "H+1 8"], rng: PRNGKeyArray
    ) -> Float[Array, ""]:
        """Flow-matching MSE for one example (row 0's joints excluded)."""
        return self.bc_losses(obs, tokens, chunk, rng)["flow"]

    def bc_losses(
        self, obs: Observation, tokens: Int[Array, "L"], chunk: Float[Array, "H+1 8"], rng: PRNGKeyArray,
        target_pos: Float[Array, "3"] | None = None,
    ) -> dict[str, Float[Array, ""]]:
        """One example's training losses from one encoding: ``flow`` (as ``flow_loss``) and, with
        the auxiliary head and a ``target_pos`` label, ``target``: the MSE of the normalised
        grasp-point regression (the caller weights it by ``cfg.target_loss_weight``)."""
        chex.assert_shape(chunk, self.cfg.chunk_shape)
        ctx, features = self._encode(obs, tokens)
        z = self.normalize_chunk(chunk, obs.joint_pos.astype(jnp.float32))
        k_t, k_eps = jax.random.split(rng)
        t = jnp.minimum(1.0 - jax.random.beta(k_t, *self.cfg.time_beta), 0.999)
        eps = jax.random.normal(k_eps, z.shape)
        x_t = (1.0 - t) * eps + t * z
        err = jnp.square(self.velocity(ctx, x_t, t) - (z - eps))
        weight = jnp.ones(z.shape).at[0, :7].set(0.0)
        losses = {"flow": (err * weight).sum() / weight.sum()}
        if self.target_head is not None and target_pos is not None:
            losses["target"] = self._target_mse(features, obs.view_mask, target_pos)
        return losses


def check_num_samples(K) -> None:
    if isinstance(K, bool) or not isinstance(K, int):
        raise TypeError(f"K: expected a Python int (static), got {type(K).__name__} ({K!r})")
    if K < 1:
        raise ValueError(f"K: expected >= 1, got {K}")


class FlowPolicy(FunctionalModel):
    """``Policy`` over a ``FlowPolicyModel``: holds the graphdef, takes the state as ``params``.

    ``policy = FlowPolicy(cfg); params = policy.init(rng)`` or, after training,
    ``policy, params = FlowPolicy.from_model(model)``. ``sample`` is pure; jit it with
    ``jax.jit(policy.sample, static_argnames="K")``.
    """

    module_cls = FlowPolicyModel

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    def sample(
        self, params: nnx.State, obs: Observation, instruction_tokens: Int[Array, "L"], rng: PRNGKeyArray, K: int
    ) -> Float[Array, "K H+1 8"]:
        return self.model(params).sample(obs, instruction_tokens, rng, K)


__all__ = [
    "PRESETS",
    "PROPRIO_DIM",
    "TARGET_CENTER",
    "TARGET_SCALE",
    "FlowPolicy",
    "FlowPolicyModel",
    "Policy",
    "PolicyConfig",
    "PolicyContext",
    "Stat",
    "check_num_samples",
    "check_observation",
    "chunk_to_relative",
    "proprio_vector",
    "relative_to_chunk",
]
