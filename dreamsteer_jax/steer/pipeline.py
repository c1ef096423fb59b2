"""The DreamSteer step as ONE compiled function: propose -> encode -> rollout -> decode -> score -> select.

``make_steer(system, cfg)`` returns a pure ``steer(params, obs, tokens, rng, num_samples,
env_state=None) -> StepOut`` for one environment; ``jax.jit`` it as is, or ``jax.vmap`` it over
environments (``in_axes=(None, 0, 0, 0, None, 0)``) inside a closed-loop ``lax.scan``. Each stage is
chosen by the static config:

  proposals   policy samples (K slots, ``num_samples`` of them live) and/or the 8 primitives
  scorer      ``world_model``: encode the observation, imagine every candidate with the latent world
              model (KV cache, context prefilled once, vmapped over candidates), decode the scored
              view, sum pairwise progress over the horizon (method.md step 4);
              ``true_value``: the same score on frames of the TRUE simulator rolled out from a copy of
              the current state (oracle_world); ``true_progress``: the true rollout's privileged
              progress gain (oracle_all); ``none``: no scores (policy / random baselines)
  selector    steer.selectors by name

The oracles need the env state; deployment code passes ``env_state=None`` and a learned scorer.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import flax.struct
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, UInt8

from dreamsteer_jax.models import world_model as wm_lib
from dreamsteer_jax.steer.candidates import build_candidates, gripper_command_of
from dreamsteer_jax.steer.selectors import get_selector
from dreamsteer_jax.types import Candidates, Observation, StepOut

SCORERS = ("world_model", "true_value", "true_progress", "none")


@dataclasses.dataclass(frozen=True)
class SteerConfig:
    """Static settings of one steering step (method.md: K=5, H=10, 8 primitives, every 5 steps)."""

    max_samples: int = 5  # compiled policy slots; the live count is a runtime argument
    horizon: int = 10
    primitive_displacement: float = 0.08  # metres over the H steps of a translation primitive
    use_policy: bool = True
    use_primitives: bool = True
    scorer: str = "world_model"
    selector: str = "argmax"
    score_view: int = 0  # the left external view, as the paper
    return_imagined: bool = False
    open_width: float = 0.08  # fully open finger gap (m), for the primitives' held gripper command

    def __post_init__(self):
        if self.max_samples < 1:
            raise ValueError(f"SteerConfig.max_samples: expected >= 1, got {self.max_samples}")
        if self.horizon < 1:
            raise ValueError(f"SteerConfig.horizon: expected >= 1, got {self.horizon}")
        if self.scorer not in SCORERS:
            raise ValueError(f"SteerConfig.scorer: expected one of {SCORERS}, got {self.scorer!r}")
        get_selector(self.selector)
        if not (self.use_policy or self.use_primitives):
            raise ValueError("SteerConfig: at least one of use_policy / use_primitives must be True")
        if self.scorer == "none" and self.selector in ("argmax", "oracle_world", "oracle_all"):
            raise ValueError(f"SteerConfig: selector {self.selector!r} needs scores, but scorer='none'")

    @property
    def num_candidates(self) -> int:
        return self.max_samples + 8


# The CLI's method names (results.md) -> the stages they use.
METHODS: dict[str, dict[str, Any]] = {
    "policy": dict(use_policy=True, use_primitives=False, scorer="none", selector="policy"),
    "policy+steer": dict(use_policy=True, use_primitives=False, scorer="world_model", selector="argmax"),
    "random": dict(use_policy=True, use_primitives=True, scorer="none", selector="random"),
    "primitives+steer": dict(use_policy=False, use_primitives=True, scorer="world_model", selector="argmax"),
    "full": dict(use_policy=True, use_primitives=True, scorer="world_model", selector="argmax"),
    "oracle_world": dict(use_policy=True, use_primitives=True, scorer="true_value", selector="oracle_world"),
    "oracle_all": dict(use_policy=True, use_primitives=True, scorer="true_progress", selector="oracle_all"),
}


def method_config(method: str, **overrides) -> SteerConfig:
    if method not in METHODS:
        raise KeyError(f"method '{method}' unknown; valid: {sorted(METHODS)}")
    return SteerConfig(**{**METHODS[method], **overrides})


@flax.struct.dataclass
class SteerParams:
    """All learned weights the step reads (each a model's params pytree)."""

    policy: Any
    vision: Any
    world_model: Any
    value: Any


@dataclasses.dataclass(frozen=True)
class SteerSystem:
    """The static parts: model wrappers (graph definitions, configs) and, for oracles, the env.

    policy: ``sample(params, obs, tokens, rng, K) -> [K, H+1, 8]`` (models.policy.Policy)
    vision: ``encode(params, images[V,h,w,3]) -> z[V,P,Dx]``, ``decode(params, z) -> [V,h,w,3]`` in [0,1]
    value:  ``trajectory_score(params, frames[H+1,h,w,3] uint8, tokens) -> scalar``
    env:    ``step(state, action) -> state``, ``observe(state) -> Observation``,
            ``privileged(state).progress`` (sim.env.Env; only for the oracle scorers)
    """

    policy: Any
    vision: Any
    value: Any
    env: Any = None


def _to_uint8(x: Float[Array, "..."]) -> UInt8[Array, "..."]:
    return jnp.clip(jnp.round(x * 255.0), 0, 255).astype(jnp.uint8)


def imagine(system: SteerSystem, params: SteerParams, obs: Observation, actions: Float[Array, "C H 7"],
            score_view: int) -> UInt8[Array, "C H h w 3"]:
    """Decoded imagined frames of the scored view for every candidate (one shared context frame)."""
    z0 = system.vision.encode(params.vision, obs.images)  # [V, P, Dx]
    context_controls = {
        "actions": jnp.zeros((0, actions.shape[-1]), actions.dtype),
        "ee_pos": obs.ee_pos[None],
        "ee_quat": obs.ee_quat[None],
        "gripper_width": obs.gripper_width[None],
    }
    z_hat = wm_lib.rollout_candidates(params.world_model, z0[None], context_controls, actions, obs.view_mask)
    # The decoder contract is per frame [V, P, Dx]; only the scored view is kept.
    decoded = jax.vmap(jax.vmap(lambda z: system.vision.decode(params.vision, z)[score_view]))(z_hat)
    return _to_uint8(decoded)


def true_rollouts(env, env_state, actions: Float[Array, "C H 7"], score_view: int):
    """Rolls every candidate out in the true simulator from copies of ``env_state``.

    Returns frames of the scored view [C, H, h, w, 3] (uint8) and privileged progress [C, H]."""

    def one(chunk):
        def body(state, a):
            state = env.step(state, a)
            return state, (env.observe(state).images[score_view], env.privileged(state).progress)

        _, (frames, progress) = jax.lax.scan(body, env_state, chunk)
        return frames, progress

    return jax.vmap(one)(actions)


def score_candidates(system: SteerSystem, cfg: SteerConfig, params: SteerParams, obs: Observation,
                     tokens: Int[Array, "L"], cands: Candidates, env_state=None):
    """Scores [C] (and the scored frames [C, H, h, w, 3] or None) by the configured scorer."""
    c = cands.actions.shape[0]
    if cfg.scorer == "none":
        return jnp.zeros((c,), jnp.float32), None
    if cfg.scorer == "world_model":
        frames = imagine(system, params, obs, cands.actions, cfg.score_view)
    else:
        if env_state is None or system.env is None:
            raise ValueError(f"scorer {cfg.scorer!r} is an oracle: it needs system.env and env_state")
        frames, progress = true_rollouts(system.env, env_state, cands.actions, cfg.score_view)
        if cfg.scorer == "true_progress":
            return progress[:, -1] - system.env.privileged(env_state).progress, frames
    current = jnp.broadcast_to(obs.images[cfg.score_view], (c, 1, *frames.shape[2:]))
    clips = jnp.concatenate([current, frames], axis=1)  # [C, H+1, h, w, 3]; o_hat[t] = o_t
    scores = jax.vmap(system.value.trajectory_score, in_axes=(None, 0, None))(params.value, clips, tokens)
    return scores, frames


def make_steer(system: SteerSystem, cfg: SteerConfig):
    """The single-environment steering step; see the module docstring."""
    select = get_selector(cfg.selector)

    @chex.assert_max_traces(n=4)
    def steer(params: SteerParams, obs: Observation, tokens: Int[Array, "L"], rng: jax.Array,
              num_samples: Int[Array, ""], env_state=None) -> StepOut:
        rng_policy, rng_select = jax.random.split(rng)
        chunks = system.policy.sample(params.policy, obs, tokens, rng_policy, cfg.max_samples)
        chex.assert_shape(chunks, (cfg.max_samples, cfg.horizon + 1, 8))
        cands = build_candidates(
            chunks, num_samples, cfg.use_policy, cfg.use_primitives, cfg.primitive_displacement,
            gripper_command_of(obs.gripper_width, cfg.open_width),
        )
        scores, frames = score_candidates(system, cfg, params, obs, tokens, cands, env_state)
        chosen = select(scores, cands.valid, rng_select)
        return StepOut(
            chosen=chosen,
            chosen_actions=cands.actions[chosen],
            candidates=cands,
            scores=jnp.where(cands.valid, scores, -jnp.inf),
            imagined=frames if cfg.return_imagined else None,
        )

    return steer
