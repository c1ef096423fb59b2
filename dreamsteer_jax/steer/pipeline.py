"""The DreamSteer step as ONE compiled function: propose -> encode -> rollout -> decode -> score -> select.

``make_steer(system, cfg)`` returns a pure ``steer(params, obs, tokens, rng, num_samples, method,
env_state=None) -> StepOut`` for one environment; ``jax.jit`` it as is, or ``jax.vmap`` it over
environments inside a closed-loop ``lax.scan`` (eval.closed_loop). Stages:

  proposals  K policy samples (``max_samples`` static slots, ``num_samples`` live) and/or the 8
             primitives: chosen by the traced ``Method`` flags
  scorer     static (it decides what is computed):
             ``world_model``: encode the observation, imagine every candidate with the latent world
             model (KV cache; the context is prefilled once and only the per-candidate steps are
             vmapped), decode the scored view, sum pairwise progress over the horizon (method.md 4);
             ``oracle``: roll every candidate out in the TRUE simulator from copies of the current
             state; score the real frames with the learned value (oracle_world) or take the true
             privileged progress gain (oracle_all), by the traced ``Method.oracle_progress``;
             ``none``: no scores (baselines that never look at scores)
  selector   argmax / random / policy, by the traced ``Method.selector``

Methods that differ only in traced flags share one compile (the CLI's seven methods need three).
The oracle scorer needs the env state; deployment code passes ``env_state=None``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import flax.struct
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, UInt8

from dreamsteer_jax.checks import max_traces
from dreamsteer_jax.models import world_model as wm_lib
from dreamsteer_jax.sim.scene import FINGER_OPEN
from dreamsteer_jax.steer.candidates import build_candidates, gripper_command_of
from dreamsteer_jax.steer.selectors import select_by_index, selector_index
from dreamsteer_jax.types import Candidates, Observation, StepOut

SCORERS = ("world_model", "oracle", "none")
WORLD_MODEL_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class SteerConfig:
    """Static settings of one steering step (method.md: K=5, H=10, 8 primitives)."""

    max_samples: int = 5  # compiled policy slots; the live count is a runtime argument
    horizon: int = 10
    primitive_displacement: float = 0.08  # metres over the H steps of a translation primitive
    scorer: str = "world_model"
    score_view: int = 0  # the left external view, as the paper
    return_imagined: bool = False
    open_width: float = 2 * FINGER_OPEN  # fully open finger gap (m), for the primitives' held gripper command
    # The critic compares consecutive frames. With the paper's o_hat[t] = o_t, the first pair is
    # (real frame, decoded frame) and the decoder's blur enters every candidate's score; passing
    # o_t through the same encode -> decode puts all H+1 scored frames in one domain.
    reconstruct_current: bool = True
    # Candidates decoded and scored together. Decoder and value activations grow with
    # environments x chunk x (H+1) frames: a closed-loop batch of 512 sim-preset environments with
    # all 13 candidates at once needs 97 GiB for one decoder convolution (measured on an H100), so
    # the default takes one candidate at a time (lax.map); 0 scores all at once (vmap), the lowest
    # latency for a single environment.
    score_chunk: int = 1
    # Precision of the world-model rollout: "bfloat16" casts its parameters and the context
    # latents inside the step (bf16 matmuls with float32 accumulation, bf16 KV rings: the rollout
    # holds most of a step's memory, results/step_memory.md); the imagined latents return as float32.
    world_model_dtype: str = "float32"
    # ``lax.scan`` unroll of the rollout's H steps (models.world_model.WorldModel._imagine); H
    # leaves no loop in the program (benchmarks/NOTES.md: whether that is faster on a GPU)
    rollout_unroll: int = 1

    def __post_init__(self):
        if self.max_samples < 1:
            raise ValueError(f"SteerConfig.max_samples: expected >= 1, got {self.max_samples}")
        if self.horizon < 1:
            raise ValueError(f"SteerConfig.horizon: expected >= 1, got {self.horizon}")
        if self.scorer not in SCORERS:
            raise ValueError(f"SteerConfig.scorer: expected one of {SCORERS}, got {self.scorer!r}")
        if self.world_model_dtype not in WORLD_MODEL_DTYPES:
            raise ValueError(f"SteerConfig.world_model_dtype: expected one of {WORLD_MODEL_DTYPES}, "
                             f"got {self.world_model_dtype!r}")
        if self.rollout_unroll < 1:
            raise ValueError(f"SteerConfig.rollout_unroll: expected >= 1, got {self.rollout_unroll}")
        if self.score_chunk < 0:
            raise ValueError(f"SteerConfig.score_chunk: expected >= 0 (0 = all candidates at once), got {self.score_chunk}")

    @property
    def num_candidates(self) -> int:
        return self.max_samples + 8


@flax.struct.dataclass
class Method:
    """Traced choices of a steering method (scalars; batch them to compare methods in one call)."""

    use_policy: Bool[Array, ""]
    use_primitives: Bool[Array, ""]
    selector: Int[Array, ""]  # index into steer.selectors.SELECTOR_NAMES
    oracle_progress: Bool[Array, ""]  # oracle scorer: privileged progress (True) or learned value


# The CLI's method names (results.md) -> (static scorer, traced flags).
METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "policy": ("none", dict(use_policy=True, use_primitives=False, selector="policy")),
    "random": ("none", dict(use_policy=True, use_primitives=True, selector="random")),
    "policy+steer": ("world_model", dict(use_policy=True, use_primitives=False, selector="argmax")),
    "primitives+steer": ("world_model", dict(use_policy=False, use_primitives=True, selector="argmax")),
    "full": ("world_model", dict(use_policy=True, use_primitives=True, selector="argmax")),
    "oracle_world": ("oracle", dict(use_policy=True, use_primitives=True, selector="argmax")),
    "oracle_all": ("oracle", dict(use_policy=True, use_primitives=True, selector="argmax", oracle_progress=True)),
}


def method(name: str) -> tuple[str, Method]:
    """(scorer the method needs compiled, its traced flags)."""
    if name not in METHODS:
        raise KeyError(f"method '{name}' unknown; valid: {sorted(METHODS)}")
    scorer, flags = METHODS[name]
    return scorer, Method(
        use_policy=jnp.asarray(flags["use_policy"]), use_primitives=jnp.asarray(flags["use_primitives"]),
        selector=jnp.asarray(selector_index(flags["selector"]), jnp.int32),
        oracle_progress=jnp.asarray(flags.get("oracle_progress", False)),
    )


def method_config(name: str, base: SteerConfig | None = None, **overrides) -> tuple[SteerConfig, Method]:
    """``base`` (a run's ``Config.steer``; default ``SteerConfig()``) with the scorer that serves
    ``name`` and ``overrides``, and the method's flags."""
    scorer, flags = method(name)
    return dataclasses.replace(base or SteerConfig(), **{"scorer": scorer, **overrides}), flags


def stack_methods(methods: list[Method]) -> Method:
    return jax.tree.map(lambda *x: jnp.stack(x), *methods)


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


def to_uint8(x: Float[Array, "..."]) -> UInt8[Array, "..."]:
    return jnp.clip(jnp.round(x * 255.0), 0, 255).astype(jnp.uint8)


def imagine_latents(system: SteerSystem, params: SteerParams, obs: Observation, z0: Float[Array, "V P Dx"],
                    actions: Float[Array, "C H 7"], dtype: str = "float32", unroll: int = 1
                    ) -> Float[Array, "C H V P Dx"]:
    """World-model rollouts of every candidate from one shared context frame: the observation,
    whose encoding ``z0`` the caller computes (and may reuse). ``dtype``: the rollout's precision
    (``SteerConfig.world_model_dtype``), ``unroll`` its step loop's (``SteerConfig.rollout_unroll``);
    the result is float32 either way."""
    wm_params = params.world_model
    if dtype != "float32":
        wm_params, z0 = wm_lib.cast_params(wm_params, jnp.dtype(dtype)), z0.astype(dtype)
    context_controls = {
        "actions": jnp.zeros((0, actions.shape[-1]), actions.dtype),
        "ee_pos": obs.ee_pos[None],
        "ee_quat": obs.ee_quat[None],
        "gripper_width": obs.gripper_width[None],
    }
    out = wm_lib.rollout_candidates(wm_params, z0[None], context_controls, actions, obs.view_mask, unroll)
    return out.astype(jnp.float32)


def decode_frame_view(system: SteerSystem, params: SteerParams, zt: Float[Array, "V P Dx"], view: int
                       ) -> UInt8[Array, "h w 3"]:
    """One frame's ``view``. The decoder works frame by frame (``[N, P, Dx] -> [N, h, w, 3]`` for
    any N), so only that view's latents are decoded: decoding all V and slicing afterwards costs V
    times the memory (XLA does not push the slice through the convolutions)."""
    return to_uint8(system.vision.decode(params.vision, zt[view:view + 1])[0])


def decode_view(system: SteerSystem, params: SteerParams, z: Float[Array, "C H V P Dx"], view: int
                ) -> UInt8[Array, "C H h w 3"]:
    """Decoded frames of one view of every candidate's rollout."""
    return jax.vmap(jax.vmap(lambda zt: decode_frame_view(system, params, zt, view)))(z)


def score_frames(system: SteerSystem, params: SteerParams, current: UInt8[Array, "h w 3"],
                 frames: UInt8[Array, "H h w 3"], tokens: Int[Array, "L"]) -> Float[Array, ""]:
    """The value model's trajectory score of one candidate: its H frames after the current frame
    (clip o_hat[0] = o_t, o_hat[1..H]), summed pairwise progress."""
    clip = jnp.concatenate([current[None], frames], axis=0)  # [H+1, h, w, 3]
    return system.value.trajectory_score(params.value, clip, tokens)


def true_rollouts(env, env_state, actions: Float[Array, "C H 7"]):
    """Rolls every candidate out in the true simulator from copies of ``env_state``.

    Returns the observed images after each step [C, H, V, h, w, 3] (uint8) and privileged progress
    [C, H]."""

    def one(chunk):
        def body(state, a):
            state = env.step(state, a)
            return state, (env.observe(state).images, env.privileged(state).progress)

        _, (frames, progress) = jax.lax.scan(body, env_state, chunk)
        return frames, progress

    return jax.vmap(one)(actions)


def score_candidates(system: SteerSystem, cfg: SteerConfig, params: SteerParams, obs: Observation,
                     tokens: Int[Array, "L"], cands: Candidates, meth: Method, env_state=None):
    """Scores [C] (and the scored frames [C, H, h, w, 3] or None) by the configured scorer."""
    c = cands.actions.shape[0]
    if cfg.scorer == "none":
        return jnp.zeros((c,), jnp.float32), None
    view = cfg.score_view
    current = obs.images[view]
    if cfg.scorer == "world_model":
        z0 = system.vision.encode(params.vision, obs.images)  # [V, P, Dx]
        per_candidate = imagine_latents(system, params, obs, z0, cands.actions,
                                        cfg.world_model_dtype, cfg.rollout_unroll)  # [C, H, V, P, Dx]
        if cfg.reconstruct_current:
            current = decode_frame_view(system, params, z0, view)
        frames_of = jax.vmap(lambda zt: decode_frame_view(system, params, zt, view))  # [H, ...] -> [H, h, w, 3]
    else:
        if env_state is None or system.env is None:
            raise ValueError("scorer 'oracle' rolls candidates out in the true simulator: it needs system.env "
                             "and env_state")
        frames, progress = true_rollouts(system.env, env_state, cands.actions)
        per_candidate = frames[:, :, view]  # [C, H, h, w, 3]
        frames_of = lambda f: f  # noqa: E731

    def decode_and_score(x):
        """One candidate's scored frames [H, h, w, 3] and its trajectory score."""
        cand_frames = frames_of(x)
        return score_frames(system, params, current, cand_frames, tokens), cand_frames

    chunk = c if cfg.score_chunk == 0 else cfg.score_chunk  # see SteerConfig.score_chunk
    scores, frames = jax.lax.map(decode_and_score, per_candidate, batch_size=chunk if chunk > 1 else None)
    if cfg.scorer == "oracle":
        gain = progress[:, -1] - system.env.privileged(env_state).progress
        scores = jnp.where(meth.oracle_progress, gain, scores)
    return scores, frames


def make_steer(system: SteerSystem, cfg: SteerConfig):
    """The single-environment steering step; see the module docstring."""

    @max_traces(n=4)  # per instance: the scripts build one steer per config / table
    def steer(params: SteerParams, obs: Observation, tokens: Int[Array, "L"], rng: jax.Array,
              num_samples: Int[Array, ""], meth: Method, env_state=None) -> StepOut:
        rng_policy, rng_select = jax.random.split(rng)
        chunks = system.policy.sample(params.policy, obs, tokens, rng_policy, cfg.max_samples)
        chex.assert_shape(chunks, (cfg.max_samples, cfg.horizon + 1, 8))
        cands = build_candidates(
            chunks, num_samples, meth.use_policy, meth.use_primitives, cfg.primitive_displacement,
            gripper_command_of(obs.gripper_width, cfg.open_width),
        )
        scores, frames = score_candidates(system, cfg, params, obs, tokens, cands, meth, env_state)
        chosen = select_by_index(meth.selector, scores, cands.valid, rng_select)
        return StepOut(
            chosen=chosen,
            chosen_actions=cands.actions[chosen],
            candidates=cands,
            scores=jnp.where(cands.valid, scores, -jnp.inf),
            imagined=frames if cfg.return_imagined else None,
        )

    return steer
