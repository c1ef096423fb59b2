"""Scripted data policies on privileged state: the pick-and-place expert, "play", "primitives",
"expert_branches".

Every policy has the signature ``policy(env, state, rng, noise) -> action f32[7]``: pure and
jittable, single instance (vmap outside), ``env`` static (close over it). The expert keeps no
memory: its phase is inferred from the state each step (holding? object inside the receptacle?
gripper commanded closed?), so it retries after a missed grasp or a dropped object.

Expert waypoints: above the grasp point -> descend (a funnel: lower as xy/yaw align) -> close ->
lift until the object clears the rim -> carry above the receptacle -> lower -> open -> retreat up.
``ExpertNoise`` adds per-step Gaussian action noise, per-episode waypoint offsets (drawn from
``state.rng``, so they stay fixed over the episode) and random one-step pauses.

``evaluate_expert(task, episodes, seed, preset, noise)`` runs a vmapped, ``lax.scan``ned batch and
returns overall and per-object success with Wilson intervals.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from dreamsteer_jax.sim import kinematics as kin
from dreamsteer_jax.sim.env import Env, EnvState, make_env
from dreamsteer_jax.steer.primitives import NUM_PRIMITIVES, primitive_chunks

DOWN = jnp.diag(jnp.array([1.0, -1.0, -1.0]))  # ee rotation pointing down at yaw 0 (home)


@dataclasses.dataclass(frozen=True)
class ExpertNoise:
    """Noise of the scripted policies. Zero everywhere = the deterministic expert."""

    action_std: float = 0.0  # m per step on translation; rotation gets 2x in rad
    waypoint_std: float = 0.0  # m, per-episode offsets of grasp / carry / release points
    pause_prob: float = 0.0  # chance per step of a zero-motion step (gripper held)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"ExpertNoise.{f.name}: expected a finite float >= 0, got {v!r}")
        if self.pause_prob > 1:
            raise ValueError(f"ExpertNoise.pause_prob: expected a probability in [0, 1], got {self.pause_prob}")

    def scaled(self, scale: float) -> "ExpertNoise":
        return ExpertNoise(self.action_std * scale, self.waypoint_std * scale, min(1.0, self.pause_prob * scale))


NOISE_PRESETS = {"none": ExpertNoise(), "noisy": ExpertNoise(action_std=0.008, waypoint_std=0.004, pause_prob=0.05)}

# Expert constants (m, rad).
MAX_STEP = 0.04  # translation per step (below the env's 0.05 bound)
MAX_TURN = 0.2
PRE_GRASP = 0.1  # height above the grasp point where the descent funnel opens
CARRY_CLEARANCE = 0.05  # object bottom above the rim while carrying
RELEASE_HEIGHT = 0.012  # object bottom above the table when opening
AT_GRASP = 0.006  # xy
AT_GRASP_Z = 0.004
FUNNEL_SLACK = 0.003
NEAR = 0.03  # ee within this of the grasp point: closing on the object, not on air
YAW_OK = 0.08
RETREAT_Z = 0.3
NOISE_FADE = 0.15  # m; action noise fades (quadratically) within this distance of the grasp point


def _wrap(a, period):
    """Wrap an angle into [-period / 2, period / 2)."""
    return (a + period / 2) % period - period / 2


def _down_rot(yaw):
    return kin.rot_z(yaw) @ DOWN


def _turn_towards(rot, yaw):
    """Rotation-vector action that turns ``rot`` towards pointing down at ``yaw``."""
    drot = kin.mat_to_rotvec(_down_rot(yaw) @ rot.T)
    return drot * jnp.minimum(1.0, MAX_TURN / jnp.maximum(jnp.linalg.norm(drot), 1e-9))


def _move(ee, target):
    return jnp.clip(target - ee, -MAX_STEP, MAX_STEP)


def _offsets(state: EnvState, noise: ExpertNoise):
    """Per-episode waypoint offsets: grasp xyz, carry height, release xy."""
    z = jax.random.truncated_normal(jax.random.fold_in(state.rng, 7), -2.0, 2.0, (6,)) * noise.waypoint_std
    # Grasp offsets stay within what the open fingers tolerate, whatever the noise scale.
    grasp = jnp.array([jnp.clip(z[0], -0.006, 0.006), jnp.clip(z[1], -0.006, 0.006), jnp.clip(z[2], -0.003, 0.01)])
    return grasp, jnp.abs(z[3]) * 3.0, z[4:6] * 2.0


def expert_action(env: Env, state: EnvState, rng: jax.Array, noise: ExpertNoise = ExpertNoise()) -> Float[Array, "7"]:
    """One action of the scripted pick-and-place expert (see module doc)."""
    p = env.privileged(state)
    info = env.info
    k, r = state.target_slot, state.receptacle
    ee, rot = p.ee_pos, p.ee_rot
    yaw_now = kin.yaw_of(rot)
    g_off, carry_off, rel_off = _offsets(state, noise)

    # Grasp yaw: close the fingers (hand y) across the object's narrower horizontal axis.
    gx, gy = jnp.asarray(info.slot_grasp_half)[k]
    obj_rot = p.obj_rot[k]
    axis = jnp.where(gx <= gy, obj_rot[:, 0], obj_rot[:, 1])
    period = jnp.where(jnp.abs(gx - gy) < 0.003, math.pi / 2, math.pi)  # square-ish: 4-fold symmetric
    grasp_yaw = _wrap(jnp.arctan2(axis[1], axis[0]) + math.pi / 2, period)
    yaw_err = jnp.abs(_wrap(grasp_yaw - yaw_now, 2 * math.pi))
    obj_width = 2.0 * jnp.minimum(gx, gy)

    grasp = p.grasp_point + g_off
    closed_cmd = p.gripper_cmd > 0.5
    near = jnp.linalg.norm(ee - grasp) < NEAR
    holding = p.grasped | (closed_cmd & near & (p.gripper_width > obj_width - 0.012))

    # --- holding: lift, carry, lower, open
    rec_pos, rec_yaw = p.rec_pos[r], p.rec_yaw[r]
    rim = jnp.asarray(info.rec_height)[r]
    carry_bottom = rim + CARRY_CLEARANCE + carry_off
    dxy = rec_pos[:2] + rel_off - p.target_pos[:2]
    far = jnp.linalg.norm(dxy) > 0.012
    low = p.target_bottom < carry_bottom - 0.01
    lift_dz = carry_bottom - p.target_bottom
    hold_delta = jnp.where(low & (jnp.linalg.norm(dxy) > 0.03), jnp.array([0.0, 0.0, 1.0]) * lift_dz,
                           jnp.where(far, jnp.concatenate([dxy, lift_dz[None]]),
                                     jnp.concatenate([dxy, (RELEASE_HEIGHT - p.target_bottom)[None]])))
    release = ~far & (p.target_bottom < RELEASE_HEIGHT + 0.012)
    # An elongated object goes into the box along the box's long axis (hand x along box x).
    box_yaw = yaw_now + _wrap(rec_yaw - yaw_now, math.pi)
    hold_yaw = jnp.where(jnp.asarray(info.rec_kind)[r] == 0, box_yaw, yaw_now)
    a_hold = (_move(ee, ee + hold_delta), _turn_towards(rot, hold_yaw), jnp.where(release, 0.0, 1.0))

    # --- released inside the receptacle: open and go up
    a_retreat = (_move(ee, jnp.array([ee[0], ee[1], RETREAT_Z])), _turn_towards(rot, yaw_now), 0.0)

    # --- closed on nothing (missed / dropped): open and back off upwards; else wait for the fingers
    missed = (p.gripper_width < obj_width - 0.012) | ~near
    a_wait = (jnp.where(missed, jnp.array([0.0, 0.0, 0.03]), jnp.zeros(3)), jnp.zeros(3), jnp.where(missed, 0.0, 1.0))

    # --- open: approach through a funnel above the grasp point, close when there
    xy_err = jnp.linalg.norm(grasp[:2] - ee[:2])
    # Tracking leaves ~1-2 mm of xy error, so the funnel's bottom tolerates FUNNEL_SLACK of it.
    funnel_z = grasp[2] + jnp.clip(5.0 * jnp.maximum(xy_err - FUNNEL_SLACK, 0.0) + 0.3 * yaw_err, 0.0, PRE_GRASP)
    up_first = (ee[2] < grasp[2] + 0.04) & (xy_err > 0.03)
    approach = jnp.where(up_first, jnp.array([ee[0], ee[1], grasp[2] + PRE_GRASP]),
                         jnp.array([grasp[0], grasp[1], funnel_z]))
    at_grasp = (xy_err < AT_GRASP) & (jnp.abs(ee[2] - grasp[2]) < AT_GRASP_Z) & (yaw_err < YAW_OK)
    a_open = (_move(ee, approach), _turn_towards(rot, grasp_yaw), jnp.where(at_grasp, 1.0, 0.0))

    phase = jnp.where(holding, 0, jnp.where(p.inside, 1, jnp.where(closed_cmd, 2, 3)))
    dp, drot, grip = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs)[phase], a_hold, a_retreat, a_wait, a_open)
    # Action noise is for free-space motion: it fades out close to the grasp and while closing.
    near_scale = jnp.clip(jnp.linalg.norm(ee - grasp) / NOISE_FADE, 0.0, 1.0) ** 2
    scale = jnp.stack([jnp.asarray(0.5), jnp.asarray(1.0), jnp.asarray(0.0), near_scale])[phase]
    return _noisy(jnp.concatenate([dp, drot, jnp.asarray(grip)[None]]), rng, noise, scale)


def _noisy(action, rng, noise: ExpertNoise, scale=1.0):
    k_a, k_p = jax.random.split(rng)
    eps = jax.random.normal(k_a, (6,)) * jnp.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0]) * noise.action_std * scale
    pause = jax.random.bernoulli(k_p, noise.pause_prob)
    motion = jnp.where(pause, 0.0, action[:6] + eps)
    return jnp.concatenate([motion, action[6:]]).astype(jnp.float32)


# ----------------------------------------------------------------------------- world-model data policies

PLAY_SEGMENT = 12  # control steps per play segment
PRIMITIVE_HORIZON = 10
PRIMITIVE_DISPLACEMENT = 0.08  # m over a translation primitive (steer.pipeline's default)


def play_action(env: Env, state: EnvState, rng: jax.Array, noise: ExpertNoise = ExpertNoise()) -> Float[Array, "7"]:
    """Random smooth motions near the objects: each segment picks an anchor near a random active
    object (or a receptacle), a random yaw / small tilt and a random gripper command, and moves
    towards it with a proportional controller."""
    p = env.privileged(state)
    seg = jax.random.fold_in(jax.random.fold_in(state.rng, 11), state.step // PLAY_SEGMENT)
    k_obj, k_rec, k_off, k_z, k_yaw, k_tilt, k_grip = jax.random.split(seg, 7)
    slot = jax.random.categorical(k_obj, jnp.where(p.active, 0.0, -jnp.inf))
    use_rec = jax.random.bernoulli(k_rec, 0.25)
    base = jnp.where(use_rec, p.rec_pos[state.receptacle], p.obj_pos[slot])
    anchor = base + jnp.concatenate([jax.random.uniform(k_off, (2,), minval=-0.06, maxval=0.06),
                                     jnp.zeros(1)])
    anchor = anchor.at[2].set(jax.random.uniform(k_z, (), minval=0.015, maxval=0.22))
    yaw = jax.random.uniform(k_yaw, (), minval=-0.8, maxval=0.8)
    tilt = jax.random.uniform(k_tilt, (2,), minval=-0.15, maxval=0.15)
    target_rot = kin.rotvec_to_mat(jnp.concatenate([tilt, jnp.zeros(1)])) @ _down_rot(yaw)
    drot = kin.mat_to_rotvec(target_rot @ p.ee_rot.T) * 0.3
    dp = jnp.clip(0.4 * (anchor - p.ee_pos), -0.03, 0.03)
    grip = jax.random.bernoulli(k_grip, 0.5).astype(jnp.float32)
    return _noisy(jnp.concatenate([dp, jnp.clip(drot, -0.1, 0.1), grip[None]]), rng, noise)


def primitives_action(env: Env, state: EnvState, rng: jax.Array,
                      noise: ExpertNoise = ExpertNoise()) -> Float[Array, "7"]:
    """Chunks of the 8 steering primitives (steer.primitives): each ``PRIMITIVE_HORIZON``-step chunk
    is one random primitive; translations keep the gripper command of the chunk's start."""
    chunk = state.step // PRIMITIVE_HORIZON
    k = jax.random.fold_in(jax.random.fold_in(state.rng, 13), chunk)
    prim = jax.random.randint(k, (), 0, NUM_PRIMITIVES)
    # The gripper held during a translation is the command in force when the chunk began; it
    # cannot change inside a translation chunk, so the current command is that one.
    chunks = primitive_chunks(PRIMITIVE_HORIZON, PRIMITIVE_DISPLACEMENT, jnp.round(state.joint_target[7]))
    return _noisy(chunks[prim, state.step % PRIMITIVE_HORIZON], rng, noise)


BRANCH_PRIMITIVE_PROB = 0.5  # chunks of an expert_branches episode (after the first) that are a primitive


def expert_branches_action(env: Env, state: EnvState, rng: jax.Array,
                           noise: ExpertNoise = ExpertNoise()) -> Float[Array, "7"]:
    """The (noisy) expert with each ``PRIMITIVE_HORIZON``-step chunk after the first replaced, with
    probability ``BRANCH_PRIMITIVE_PROB``, by a random steering primitive (as ``primitives_action``).

    Steering scores primitives from the states a policy visits (above the object, at the grasp,
    holding it), which ``primitives`` episodes from a reset seldom reach; here the expert brings the
    arm there and the primitive's true outcome is recorded (moving up with open fingers lifts
    nothing; closing at the grasp point grasps). The expert infers its phase from the state, so it
    carries on from wherever a primitive left the arm."""
    chunk = state.step // PRIMITIVE_HORIZON
    branch = (chunk > 0) & jax.random.bernoulli(jax.random.fold_in(jax.random.fold_in(state.rng, 17), chunk),
                                                BRANCH_PRIMITIVE_PROB)
    return jnp.where(branch, primitives_action(env, state, rng, noise), expert_action(env, state, rng, noise))


POLICIES: dict[str, Callable] = {"expert": expert_action, "noisy_expert": expert_action,
                                 "play": play_action, "primitives": primitives_action,
                                 "expert_branches": expert_branches_action}


def policy_noise(kind: str, scale: float = 1.0) -> ExpertNoise:
    """The noise a data policy kind runs with: none for ``expert``, the noisy preset otherwise."""
    if kind not in POLICIES:
        raise KeyError(f"unknown data policy {kind!r}; valid: {sorted(POLICIES)}")
    return NOISE_PRESETS["none"] if kind == "expert" else NOISE_PRESETS["noisy"].scaled(scale)


# ----------------------------------------------------------------------------- evaluation


@functools.lru_cache(maxsize=16)
def _episodes_fn(env: Env, policy: Callable, noise: ExpertNoise, steps: int):
    def one(rng):
        state = env.reset(rng)

        def body(s, t):
            a = policy(env, s, jax.random.fold_in(rng, t), noise)
            s = env.step(s, a)
            return s, (env.privileged(s), env.executed_action(a))

        final, (info, actions) = jax.lax.scan(body, state, jnp.arange(steps))
        return final, info, actions

    return jax.jit(jax.vmap(one))


def run_episodes(env: Env, policy: Callable, rngs: jax.Array, noise: ExpertNoise, steps: int | None = None):
    """Batched episodes (vmap over ``rngs``, ``lax.scan`` over steps) of a data policy.

    Returns (final states, per-step privileged info and executed actions [B, T, 7], both with
    leading axes [B, T]). The compiled function is cached per (env, policy, noise, steps).
    """
    return _episodes_fn(env, policy, noise, int(steps or env.cfg.episode_length))(rngs)


def evaluate_expert(task: str = "policy_train", episodes: int = 64, seed: int = 0, preset: str = "tiny",
                    noise: ExpertNoise | float = 0.0, objects: str | None = None, batch: int | None = None) -> dict:
    """Success of the scripted expert: ``{"overall": rate_row, "per_object": {name: rate_row}}``.

    ``noise``: an ``ExpertNoise`` or a scale of the "noisy" preset (0 = deterministic expert).
    ``objects``: an extra objects file for the catalogue. ``batch``: episodes per compiled batch.
    """
    from dreamsteer_jax.eval.metrics import rate_row
    from dreamsteer_jax.sim.catalogue import load_catalogue

    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes: expected an int >= 1, got {episodes!r}")
    if not isinstance(noise, ExpertNoise):
        noise = NOISE_PRESETS["noisy"].scaled(float(noise))
    env = make_env(task, preset, load_catalogue(objects) if objects else None)
    batch = min(batch or episodes, episodes)
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    succ, objs = [], []
    for start in range(0, episodes, batch):
        chunk = keys[start:start + batch]
        if chunk.shape[0] < batch:  # keep one compiled shape: pad, then drop the padding
            chunk = jnp.concatenate([chunk, keys[: batch - chunk.shape[0]]])
        final, _, _ = run_episodes(env, expert_action, chunk, noise)
        n = min(batch, episodes - start)
        succ += [bool(x) for x in jax.device_get(final.success)[:n]]
        objs += [int(x) for x in jax.device_get(final.target_object)[:n]]
    per_object = {}
    for i, name in enumerate(env.object_names):
        trials = [s for s, o in zip(succ, objs) if o == i]
        if trials:
            per_object[name] = rate_row(sum(trials), len(trials))
    return {"overall": rate_row(sum(succ), len(succ)), "per_object": per_object}
