"""The batched MJX pick-and-place environment: pure, single-instance ``reset`` / ``step``.

``env = make_env("heldout_ood", "sim")`` holds the static parts (MjModel, mjx.Model, scene
indices, renderer tables); its methods are pure functions of an ``EnvState`` and jit as is:

    state = jax.jit(env.reset)(rng)                         # one environment
    states = jax.jit(jax.vmap(env.reset))(rngs)              # a batch: vmap outside
    states = jax.jit(jax.vmap(env.step))(states, actions)    # actions f32[B, 7]

Actions (see docs/contracts.md) are ``(dx, dy, dz, droll, dpitch, dyaw, gripper)`` for the ``ee``
site, world frame, per control step (0.1 s). ``step`` clips translation per axis to
``max_translation``, the rotation vector's norm to ``max_rotation`` and gripper to [0, 1],
replaces non-finite entries by 0 (call ``check_action`` outside jit to reject them loudly),
clamps the target to the workspace, solves damped least-squares IK from the measured joints
and hands the joint targets to ``step_joint_targets``, which ramps the position actuators'
targets over the first ``ramp_fraction`` of the physics substeps (``lax.fori_loop``).

Physics (assets/panda.xml, scene.py): timestep 5 ms, 20 substeps per control step, implicitfast,
Newton solver (6 iterations), pyramidal cones, condim 3, explicit contact pairs only, MJX broad
phase capped at 16 pairs per collision-function group and 32 contacts. Arm: position actuators
kp 4500/4500/3500/3500/2000/2000/2000, damping kv near critical, gravity compensation, armature 0.1;
a step of 0.04 m is tracked to 95-99% within the control step. Gripper: two slide fingers, one
position actuator each (same command), kp 300, force <= 15 N, stiff pad contacts (solref 0.01),
friction 1.6. Objects not in the episode are parked far away, gravity cancelled, alpha 0.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int
from mujoco import mjx

from dreamsteer_jax.checks import check_array
from dreamsteer_jax.sim import kinematics as kin
from dreamsteer_jax.sim import render as rnd
from dreamsteer_jax.sim import tasks as tk
from dreamsteer_jax.sim.catalogue import Catalogue
from dreamsteer_jax.sim.scene import FINGER_OPEN, SceneInfo, build_scene
from dreamsteer_jax.types import ACTION_DIM, JOINT_DIM, VIEWS, Observation

HAND_CLEARANCE = 0.04  # m; grasp this far below an object's top at most, so the hand stays above it
MIN_GRASP_HEIGHT = 0.013  # m; pad centre height that keeps the pads just off the table
NEAR_GRASP = 0.03  # m; ee this close to the grasp point counts as "at the object"


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Environment settings. Positions in metres (world = robot base frame), times in seconds."""

    render: rnd.RenderConfig = rnd.PRESETS["sim"]
    control_dt: float = 0.1
    physics_dt: float = 0.005
    episode_length: int = 120  # control steps
    max_translation: float = 0.05  # per axis per control step
    max_rotation: float = 0.25  # rotation-vector norm per control step
    ik_iters: int = 8
    ik_damping: float = 0.03
    ramp_fraction: float = 0.6  # actuator targets reach the new joint targets after this fraction
    workspace_low: tuple[float, float, float] = (0.28, -0.45, 0.008)
    workspace_high: tuple[float, float, float] = (0.8, 0.45, 0.55)
    init_joint_noise: float = 0.05  # rad, uniform around home
    object_low: tuple[float, float] = (0.32, -0.3)  # (x, y) region objects are placed in
    object_high: tuple[float, float] = (0.68, 0.3)
    receptacle_x: tuple[float, float] = (0.42, 0.62)
    receptacle_abs_y: tuple[float, float] = (0.2, 0.3)  # one receptacle each side of y = 0
    box_yaw: float = 0.4  # rad, box receptacle yaw drawn in [-box_yaw, box_yaw]
    layout_gap: float = 0.01  # clearance between bounding circles
    layout_tries: int = 96

    def __post_init__(self):
        if not isinstance(self.render, rnd.RenderConfig):
            raise TypeError(f"EnvConfig.render: expected RenderConfig, got {type(self.render).__name__}")
        bad = [v for v in self.render.views if v not in VIEWS]
        if bad:
            raise ValueError(f"EnvConfig.render.views: expected names from {VIEWS}, got {self.render.views}")
        ratio = self.control_dt / self.physics_dt
        if self.physics_dt <= 0 or abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"EnvConfig: control_dt ({self.control_dt}) must be a positive multiple of "
                             f"physics_dt ({self.physics_dt})")
        for name in ("episode_length", "ik_iters", "layout_tries"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"EnvConfig.{name}: expected an int >= 1, got {getattr(self, name)}")
        if not 0 < self.ramp_fraction <= 1:
            raise ValueError(f"EnvConfig.ramp_fraction: expected a value in (0, 1], got {self.ramp_fraction}")

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.physics_dt))


PRESETS: dict[str, EnvConfig] = {
    "tiny": EnvConfig(render=rnd.PRESETS["tiny"], episode_length=80),
    "sim": EnvConfig(render=rnd.PRESETS["sim"], episode_length=120),
    "paper": EnvConfig(render=rnd.PRESETS["paper"], episode_length=120),
}


@chex.dataclass(frozen=True)
class EnvState:
    """One environment's state (S object slots, G geoms). Batch by vmapping env methods.

    ``rng`` is the episode's key (constant over the episode; policies derive per-step keys with
    ``jax.random.fold_in(rng, step)``). ``contact`` and ``success`` latch over the episode.
    """

    data: mjx.Data
    rng: jax.Array
    step: Int[Array, ""]
    target_object: Int[Array, ""]  # index into task.objects
    target_slot: Int[Array, ""]
    receptacle: Int[Array, ""]  # index into task.receptacles
    slot_object: Int[Array, "S"]  # object index placed in each slot, -1 parked
    geom_rgba: Float[Array, "G 4"]  # this episode's colours (parked slots have alpha 0)
    joint_target: Float[Array, "8"]  # arm joint targets + gripper command last reached for
    contact: Bool[Array, ""]  # a finger pad touched the target at some substep
    success: Bool[Array, ""]  # the success predicate held at some control step


@chex.dataclass(frozen=True)
class Privileged:
    """Ground-truth quantities (single instance) for experts, labels and metrics."""

    obj_pos: Float[Array, "S 3"]
    obj_rot: Float[Array, "S 3 3"]
    obj_vel: Float[Array, "S 3"]
    active: Bool[Array, "S"]
    rec_pos: Float[Array, "R 3"]
    rec_yaw: Float[Array, "R"]
    ee_pos: Float[Array, "3"]
    ee_rot: Float[Array, "3 3"]
    gripper_width: Float[Array, ""]
    gripper_cmd: Float[Array, ""]
    target_pos: Float[Array, "3"]
    target_bottom: Float[Array, ""]  # lowest point of the target (m above the table)
    grasp_point: Float[Array, "3"]  # where the ee goes to grasp the target
    touching: Bool[Array, "2"]  # each finger pad touches the target now
    grasped: Bool[Array, ""]  # both pads touch it
    inside: Bool[Array, ""]
    success_now: Bool[Array, ""]
    progress: Float[Array, ""]
    contact: Bool[Array, ""]  # latched (EnvState.contact)
    success: Bool[Array, ""]  # latched (EnvState.success)


def check_action(action) -> np.ndarray:
    """Validate an action (or a batch ``[..., 7]``) OUTSIDE jit; returns it as float32 numpy.

    Raises TypeError for a non-float dtype or a traced value, ValueError for a wrong shape or a
    non-finite entry (naming its index).
    """
    if isinstance(action, jax.core.Tracer):
        raise TypeError("check_action runs outside jit (got a tracer); inside jit, step() sanitises actions")
    arr = np.asarray(action)
    if not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(f"action: expected a float dtype, got {arr.dtype}")
    if arr.ndim < 1 or arr.shape[-1] != ACTION_DIM:
        raise ValueError(f"action: expected shape (7,) or (..., 7) = (dx, dy, dz, droll, dpitch, dyaw, "
                         f"gripper), got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"action: expected finite values, got {arr[idx]} at index {idx}")
    return arr.astype(np.float32)


def rectangles_clear(c1, h1, a1, c2, h2, a2, gap) -> Bool[Array, ""]:
    """Whether two oriented rectangles (centre [2], half sizes [2], yaw) are at least ``gap``
    apart along one of their four axes (separating axis test)."""
    axes = jnp.array([[jnp.cos(a1), jnp.sin(a1)], [-jnp.sin(a1), jnp.cos(a1)],
                      [jnp.cos(a2), jnp.sin(a2)], [-jnp.sin(a2), jnp.cos(a2)]])
    ax1, ax2 = axes[:2], axes[2:]
    r1 = jnp.abs(axes @ ax1.T) @ h1
    r2 = jnp.abs(axes @ ax2.T) @ h2
    return jnp.any(jnp.abs(axes @ (c2 - c1)) >= r1 + r2 + gap)


def _yaw_quat(yaw: Array) -> Array:
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


class Env:
    """Static parts of one task's environment and its pure methods (see module doc)."""

    def __init__(self, task: tk.TaskSpec, cfg: EnvConfig):
        self.task, self.cfg = task, cfg
        slots, slot_of = task.slots
        self.slots = slots
        mj_model, info = build_scene(slots, task.receptacles)
        mj_model.opt.timestep = cfg.physics_dt
        self.mj_model: mujoco.MjModel = mj_model
        self.info: SceneInfo = info
        self.mjx_model = mjx.put_model(mj_model)
        self.render_static = rnd.build_render_static(mj_model, cfg.render)
        self.num_slots, self.num_receptacles = len(slots), len(task.receptacles)
        self.ngeom = mj_model.ngeom
        self._slot_of = np.asarray(slot_of, np.int32)
        self._obj_rgba = np.asarray([o.rgba for o in task.objects], np.float32)
        self._catalogue_ids = np.asarray(task.catalogue_ids, np.int32)
        self._scenes = self._scene_tables(task)
        body_slot = np.full(mj_model.nbody, -1, np.int32)
        body_slot[info.obj_body] = np.arange(self.num_slots)
        self._geom_slot = body_slot[mj_model.geom_bodyid]  # slot owning each geom, -1 if none
        g = float(np.linalg.norm(mj_model.opt.gravity))
        self._park_force = np.asarray(mj_model.body_subtreemass[info.obj_body] * g, np.float32)

    # ------------------------------------------------------------------ static helpers

    @staticmethod
    def _scene_tables(task: tk.TaskSpec) -> dict[str, np.ndarray]:
        names, recs = task.object_names, task.receptacle_names
        n_t = max(len(s.targets) for s in task.scenes)
        n_d = max(max(len(s.distractors) for s in task.scenes), 1)
        pad = lambda xs, n: [names.index(x) for x in xs] + [-1] * (n - len(xs))  # noqa: E731
        return dict(
            targets=np.array([pad(s.targets, n_t) for s in task.scenes], np.int32),
            num_targets=np.array([len(s.targets) for s in task.scenes], np.int32),
            distractors=np.array([pad(s.distractors, n_d) for s in task.scenes], np.int32),
            nd_lo=np.array([s.num_distractors[0] for s in task.scenes], np.int32),
            nd_hi=np.array([s.num_distractors[1] for s in task.scenes], np.int32),
            rec_mask=np.array([[r in s.receptacles for r in recs] for s in task.scenes], bool),
        )

    @property
    def object_names(self) -> tuple[str, ...]:
        return self.task.object_names

    def catalogue_id(self, state: EnvState) -> Array:
        """Catalogue index of the target object (-1 for procedural ones); vmappable."""
        return jnp.asarray(self._catalogue_ids)[state.target_object]

    def instruction(self, state: EnvState) -> str | list[str]:
        """Instruction text of a state (or a list for a batch). Host-side, outside jit."""
        obj = np.asarray(state.target_object)
        rec = np.asarray(state.receptacle)
        if obj.ndim == 0:
            return self.task.instruction(int(obj), int(rec))
        return [self.task.instruction(int(o), int(r)) for o, r in zip(obj.ravel(), rec.ravel())]

    # ------------------------------------------------------------------ reset

    def _sample_episode(self, rng):
        """Scene, target, receptacle and the object placed in each slot."""
        sc = {k: jnp.asarray(v) for k, v in self._scenes.items()}
        slot_of = jnp.asarray(self._slot_of)
        k_scene, k_tgt, k_rec, k_n, k_perm = jax.random.split(rng, 5)
        s = jax.random.randint(k_scene, (), 0, sc["targets"].shape[0])
        target = sc["targets"][s, jax.random.randint(k_tgt, (), 0, sc["num_targets"][s])]
        tslot = slot_of[target]
        rec = jax.random.categorical(k_rec, jnp.where(sc["rec_mask"][s], 0.0, -jnp.inf))
        cand = sc["distractors"][s]
        cand_slot = slot_of[jnp.maximum(cand, 0)]
        valid = (cand >= 0) & (cand_slot != tslot)
        n = jax.random.randint(k_n, (), sc["nd_lo"][s], sc["nd_hi"][s] + 1)
        noise = jnp.where(valid, jax.random.uniform(k_perm, cand.shape), 2.0)
        chosen = valid & (jnp.argsort(jnp.argsort(noise)) < n)
        slot_object = jnp.full((self.num_slots,), -1, jnp.int32)
        slot_object = slot_object.at[jnp.where(chosen, cand_slot, self.num_slots)].set(cand, mode="drop")
        slot_object = slot_object.at[tslot].set(target)
        return target.astype(jnp.int32), tslot.astype(jnp.int32), rec.astype(jnp.int32), slot_object

    def _layout(self, rng, active):
        """Receptacle (x, y, yaw) and object (x, y, yaw) poses: each active slot in turn takes the
        first of ``layout_tries`` random poses whose footprint (an oriented rectangle) clears the
        receptacles and the objects already placed; ``ok`` is False if a slot found none."""
        cfg = self.cfg
        k_side, k_rx, k_ry, k_yaw, k_obj = jax.random.split(rng, 5)
        nr = self.num_receptacles
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0) * jnp.where(jnp.arange(nr) % 2 == 0, 1.0, -1.0)
        rx = jax.random.uniform(k_rx, (nr,), minval=cfg.receptacle_x[0], maxval=cfg.receptacle_x[1])
        ry = side * jax.random.uniform(k_ry, (nr,), minval=cfg.receptacle_abs_y[0], maxval=cfg.receptacle_abs_y[1])
        yaw_range = jnp.where(jnp.asarray(self.info.rec_kind) == 0, cfg.box_yaw, math.pi)
        rec_yaw = jax.random.uniform(k_yaw, (nr,), minval=-1.0, maxval=1.0) * yaw_range
        rec_xy = jnp.stack([rx, ry], -1)
        rec_half = jnp.asarray(self.info.rec_footprint)
        half = jnp.asarray(self.info.slot_half_extents[:, :2])
        lo, hi = jnp.asarray(cfg.object_low), jnp.asarray(cfg.object_high)

        order = jnp.asarray(np.argsort(-np.prod(self.info.slot_half_extents[:, :2], axis=1)))  # big first

        def place(j, carry):
            xy, yaw, placed, ok = carry
            k = order[j]
            kp, ky = jax.random.split(jax.random.fold_in(k_obj, k))
            cand = jax.random.uniform(kp, (cfg.layout_tries, 2), minval=lo, maxval=hi)
            cyaw = jax.random.uniform(ky, (cfg.layout_tries,), minval=-math.pi, maxval=math.pi)
            clear = lambda c, a, xy2, h2, a2: rectangles_clear(c, half[k], a, xy2, h2, a2, cfg.layout_gap)  # noqa: E731
            vs_obj = jax.vmap(lambda c, a: jnp.all(~placed | jax.vmap(clear, (None, None, 0, 0, 0))(c, a, xy, half, yaw)))
            vs_rec = jax.vmap(lambda c, a: jnp.all(jax.vmap(clear, (None, None, 0, 0, 0))(c, a, rec_xy, rec_half, rec_yaw)))
            good = vs_obj(cand, cyaw) & vs_rec(cand, cyaw)
            i = jnp.argmax(good)
            on = active[k]
            return (xy.at[k].set(jnp.where(on, cand[i], xy[k])), yaw.at[k].set(jnp.where(on, cyaw[i], 0.0)),
                    placed.at[k].set(on), ok & (good[i] | ~on))

        init = (jnp.asarray(self.info.park_pos[:, :2]), jnp.zeros((self.num_slots,)), jnp.zeros((self.num_slots,), bool),
                jnp.ones((), bool))
        obj_xy, obj_yaw, _, ok = jax.lax.fori_loop(0, self.num_slots, place, init)
        return rec_xy, rec_yaw, obj_xy, obj_yaw, ok

    def reset(self, rng: jax.Array) -> EnvState:
        """A new episode from ``rng`` (deterministic in it): scene, target, receptacle, distractors,
        poses, colours and a perturbed home configuration with the gripper open."""
        if not hasattr(rng, "shape") or rng.shape not in ((), (2,)):
            raise ValueError(f"rng: expected one PRNG key (shape () or (2,); vmap for batches), "
                             f"got {getattr(rng, 'shape', type(rng).__name__)}")
        if not jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) and rng.dtype != jnp.uint32:
            raise TypeError(f"rng: expected a PRNG key (jax.random.key or a uint32[2] raw key), got dtype {rng.dtype}")
        info, m = self.info, self.mj_model
        k_ep, k_layout, k_q, k_col, k_state = jax.random.split(rng, 5)
        target, tslot, rec, slot_object = self._sample_episode(k_ep)
        active = slot_object >= 0
        rec_xy, rec_yaw, obj_xy, yaw, _ = self._layout(k_layout, active)
        half = jnp.asarray(info.slot_half_extents)
        park = jnp.asarray(info.park_pos)
        obj_pos = jnp.where(active[:, None], jnp.concatenate([obj_xy, half[:, 2:3]], -1), park)
        obj_quat = jnp.where(active[:, None], _yaw_quat(yaw), jnp.array([1.0, 0.0, 0.0, 0.0]))
        q_arm = jnp.clip(kin.Q_HOME + jax.random.uniform(k_q, (7,), minval=-1.0, maxval=1.0) * self.cfg.init_joint_noise,
                         kin.Q_LOW, kin.Q_HIGH)
        qpos = jnp.asarray(m.qpos0, jnp.float32)
        qpos = qpos.at[info.arm_qpos].set(q_arm).at[info.finger_qpos].set(FINGER_OPEN)
        obj_idx = jnp.asarray(info.obj_qpos)[:, None] + jnp.arange(7)
        qpos = qpos.at[obj_idx].set(jnp.concatenate([obj_pos, obj_quat], -1))

        xfrc = jnp.zeros((m.nbody, 6), jnp.float32)
        xfrc = xfrc.at[info.obj_body, 2].set(jnp.where(active, 0.0, jnp.asarray(self._park_force)))
        ctrl = jnp.concatenate([q_arm, jnp.full((2,), FINGER_OPEN)])
        data = mjx.make_data(self.mjx_model).replace(
            qpos=qpos, ctrl=ctrl, xfrc_applied=xfrc,
            mocap_pos=jnp.concatenate([rec_xy, jnp.zeros((self.num_receptacles, 1))], -1),
            mocap_quat=_yaw_quat(rec_yaw))
        data = self._positions(data)

        colour = jnp.asarray(self._obj_rgba)[jnp.maximum(slot_object, 0)]
        if self.task.random_colours:
            rgb = jax.random.uniform(k_col, (self.num_slots, 3), minval=0.05, maxval=0.95)
            colour = jnp.concatenate([rgb, jnp.ones((self.num_slots, 1))], -1)
        elif self.task.colour_jitter > 0:  # around the catalogue colour (same key: never both)
            j = self.task.colour_jitter
            rgb = colour[:, :3] + jax.random.uniform(k_col, (self.num_slots, 3), minval=-j, maxval=j)
            colour = colour.at[:, :3].set(jnp.clip(rgb, 0.0, 1.0))
        colour = colour.at[:, 3].set(1.0)
        cg = jnp.asarray(info.colour_geoms)
        rgba = jnp.asarray(self.render_static.geom_rgba, jnp.float32)
        rgba = rgba.at[jnp.where(cg >= 0, cg, self.ngeom)].set(
            jnp.broadcast_to(colour[:, None, :], cg.shape + (4,)), mode="drop")
        # Every geom of a parked slot gets alpha 0: the renderer skips it.
        gslot = jnp.asarray(self._geom_slot)
        hidden = (gslot >= 0) & ~active[jnp.maximum(gslot, 0)]
        rgba = rgba.at[:, 3].set(jnp.where(hidden, 0.0, rgba[:, 3]))

        return EnvState(
            data=data, rng=k_state, step=jnp.zeros((), jnp.int32), target_object=target, target_slot=tslot,
            receptacle=rec, slot_object=slot_object, geom_rgba=rgba,
            joint_target=jnp.concatenate([q_arm, jnp.zeros((1,))]).astype(jnp.float32),
            contact=jnp.zeros((), bool), success=jnp.zeros((), bool))

    def _positions(self, data: mjx.Data) -> mjx.Data:
        """Body, geom and camera poses and contacts from ``qpos`` / mocap poses: everything
        ``observe`` and ``privileged`` read. ``mjx.step`` recomputes all of ``mjx.forward`` from
        qpos/qvel, so a state that has not been stepped needs no more (bit-identical trajectories;
        tests/test_env.py checks it against a full forward). Skipping the dynamics and constraint
        solver halves the CPU compile time of reset's own program."""
        m = self.mjx_model
        return mjx.collision(m, mjx.camlight(m, mjx.kinematics(m, data)))

    def recompute_positions(self, state: EnvState) -> EnvState:
        """``state`` with poses and contacts recomputed from its qpos: for states edited by hand
        (objects placed, fingers set) before ``observe`` / ``privileged``."""
        return state.replace(data=self._positions(state.data))

    # ------------------------------------------------------------------ step

    def _pads_touch(self, data: mjx.Data, slot: Array) -> Bool[Array, "2"]:
        """Whether each finger pad touches a collision geom of ``slot`` (tasks.contact_with_target)."""
        con = data._impl.contact
        return tk.contact_with_target(con.geom1, con.geom2, con.dist, jnp.asarray(self.info.pad_geoms),
                                      jnp.asarray(self.info.obj_geoms)[slot])

    def step_joint_targets(self, state: EnvState, target: Float[Array, "8"]) -> EnvState:
        """Advance one control step towards joint targets (7 arm joints, rad; gripper in [0, 1]).

        Targets are clipped to the joint limits and [0, 1]; a non-finite entry keeps the previous
        target."""
        check_array(target, "joint targets", shape=(JOINT_DIM,), dtype="float",
                    hint=" = 7 arm joint targets (rad) + gripper (vmap for batches)")
        target = target.astype(jnp.float32)
        target = jnp.where(jnp.isfinite(target), target, state.joint_target)  # non-finite: hold the last target
        q_t = jnp.clip(target[:7], kin.Q_LOW, kin.Q_HIGH)
        grip = jnp.clip(target[7], 0.0, 1.0)
        finger = FINGER_OPEN * (1.0 - grip)
        prev = state.data.ctrl[:7]
        n_ramp = max(1, int(round(self.cfg.ramp_fraction * self.cfg.substeps)))

        def substep(i, carry):
            data, touched = carry
            alpha = jnp.minimum(1.0, (i + 1) / n_ramp)
            ctrl = jnp.concatenate([prev + alpha * (q_t - prev), jnp.stack([finger, finger])])
            data = mjx.step(self.mjx_model, data.replace(ctrl=ctrl))
            return data, touched | jnp.any(self._pads_touch(data, state.target_slot))

        data, touched = jax.lax.fori_loop(0, self.cfg.substeps, substep, (state.data, jnp.zeros((), bool)))
        new = state.replace(data=data, step=state.step + 1, joint_target=jnp.concatenate([q_t, grip[None]]),
                            contact=state.contact | touched)
        return new.replace(success=state.success | self._quantities(new)["success_now"])

    def executed_action(self, action: Float[Array, "7"]) -> Float[Array, "7"]:
        """The action as ``step`` executes it: non-finite entries zeroed, translation clipped per axis
        to ``max_translation``, rotation-vector norm capped at ``max_rotation``, gripper in [0, 1]."""
        check_array(action, "action", shape=(ACTION_DIM,), dtype="float",
                    hint=" = (dx, dy, dz, droll, dpitch, dyaw, gripper) (vmap for batches)")
        cfg = self.cfg
        a = jnp.nan_to_num(action.astype(jnp.float32), nan=0.0, posinf=0.0, neginf=0.0)
        dp = jnp.clip(a[:3], -cfg.max_translation, cfg.max_translation)
        drot = a[3:6] * jnp.minimum(1.0, cfg.max_rotation / jnp.maximum(jnp.linalg.norm(a[3:6]), 1e-9))
        return jnp.concatenate([dp, drot, jnp.clip(a[6:7], 0.0, 1.0)])

    def cartesian_target(self, state: EnvState, action: Float[Array, "7"]) -> Float[Array, "8"]:
        """Joint targets (IK) that realise a Cartesian delta action from the measured joints."""
        cfg = self.cfg
        a = self.executed_action(action)
        dp, drot = a[:3], a[3:6]
        q = state.data.qpos[self.info.arm_qpos]
        pos, rot = kin.fk(q)
        target_pos = jnp.clip(pos + dp, jnp.asarray(cfg.workspace_low), jnp.asarray(cfg.workspace_high))
        target_rot = kin.rotvec_to_mat(drot) @ rot
        q_new = kin.ik(q, target_pos, target_rot, iters=cfg.ik_iters, damping=cfg.ik_damping)
        return jnp.concatenate([q_new, a[6:7]])

    def step(self, state: EnvState, action: Float[Array, "7"]) -> EnvState:
        """Advance one control step with a Cartesian delta action (see module doc)."""
        return self.step_joint_targets(state, self.cartesian_target(state, action))

    # ------------------------------------------------------------------ observations

    def observe(self, state: EnvState) -> Observation:
        """Rendered views (all of ``types.VIEWS``; views not in the config are zeros, masked) + proprio."""
        d = state.data
        rgb, _ = rnd.render(self.render_static, d.geom_xpos, d.geom_xmat, state.geom_rgba, d.cam_xpos, d.cam_xmat)
        views = self.cfg.render.views
        h, w = self.cfg.render.height, self.cfg.render.width
        idx = np.array([VIEWS.index(v) for v in views])
        images = jnp.zeros((len(VIEWS), h, w, 3), jnp.uint8).at[idx].set(rgb)
        q = d.qpos[self.info.arm_qpos]
        pos, rot = kin.fk(q)
        return Observation(
            images=images, view_mask=jnp.asarray([v in views for v in VIEWS]), joint_pos=q, ee_pos=pos,
            ee_quat=kin.mat_to_quat(rot), gripper_width=jnp.sum(d.qpos[self.info.finger_qpos])[None])

    def _quantities(self, state: EnvState) -> dict:
        info, d = self.info, state.data
        obj_idx = jnp.asarray(info.obj_qpos)[:, None] + jnp.arange(7)
        obj_q = d.qpos[obj_idx]
        obj_pos = obj_q[:, :3]
        obj_rot = jax.vmap(kin.quat_to_mat)(obj_q[:, 3:])
        obj_vel = d.qvel[jnp.asarray(info.obj_dof)[:, None] + jnp.arange(3)]
        k, r = state.target_slot, state.receptacle
        tpos, trot = obj_pos[k], obj_rot[k]
        half_z = tk.vertical_half_extent(jnp.asarray(info.slot_shape)[k], jnp.asarray(info.slot_size)[k], trot)
        bottom = tpos[2] - half_z
        grasp_z = jnp.maximum(jnp.maximum(tpos[2], tpos[2] + half_z - HAND_CLEARANCE), MIN_GRASP_HEIGHT)
        grasp_point = jnp.array([tpos[0], tpos[1], grasp_z])
        q = d.qpos[info.arm_qpos]
        ee_pos, ee_rot = kin.fk(q)
        width = jnp.sum(d.qpos[info.finger_qpos])
        rec_pos = d.mocap_pos
        rec_yaw = 2.0 * jnp.arctan2(d.mocap_quat[:, 3], d.mocap_quat[:, 0])
        height = jnp.asarray(info.rec_height)[r]
        inside = tk.inside_receptacle(tpos, rec_pos[r], rec_yaw[r], jnp.asarray(info.rec_kind)[r],
                                      jnp.asarray(info.rec_inner_half)[r], height, bottom)
        touching = self._pads_touch(d, k)
        grasped = jnp.all(touching)
        success_now = tk.success(inside, jnp.any(touching), jnp.linalg.norm(obj_vel[k]))
        ee_dist = jnp.linalg.norm(ee_pos - grasp_point)
        obj_width = 2.0 * jnp.min(jnp.asarray(info.slot_grasp_half)[k])
        closure = jnp.clip((2 * FINGER_OPEN - width) / jnp.maximum(2 * FINGER_OPEN - obj_width, 1e-3), 0.0, 1.0)
        clear = height + tk.LIFT_CLEARANCE
        prog = tk.progress(ee_dist=ee_dist, closure=jnp.where(ee_dist < NEAR_GRASP, closure, 0.0), grasped=grasped,
                           lift=bottom / clear, xy_dist=jnp.linalg.norm(tpos[:2] - rec_pos[r, :2]), inside=inside,
                           lower=1.0 - bottom / clear, is_success=success_now | state.success)
        return dict(obj_pos=obj_pos, obj_rot=obj_rot, obj_vel=obj_vel, rec_pos=rec_pos, rec_yaw=rec_yaw,
                    ee_pos=ee_pos, ee_rot=ee_rot, gripper_width=width, target_pos=tpos, target_bottom=bottom,
                    grasp_point=grasp_point, touching=touching, grasped=grasped, inside=inside,
                    success_now=success_now, progress=prog)

    def privileged(self, state: EnvState) -> Privileged:
        """Ground truth: object/receptacle poses, ee, grasp status, progress, success, contact."""
        return Privileged(active=state.slot_object >= 0, gripper_cmd=state.joint_target[7],
                          contact=state.contact, success=state.success, **self._quantities(state))

    def done(self, state: EnvState) -> Bool[Array, ""]:
        """Episode over: success reached or the step limit hit."""
        return state.success | (state.step >= self.cfg.episode_length)


def rollout(env: Env, state: EnvState, actions: Float[Array, "T 7"]) -> tuple[EnvState, Privileged]:
    """Execute ``actions`` with ``lax.scan``; returns the final state and per-step privileged info
    (after each step, stacked on a leading T axis). Single instance: vmap for batches."""
    if actions.ndim != 2 or actions.shape[-1] != ACTION_DIM:
        raise ValueError(f"actions: expected shape (T, 7), got {actions.shape}")

    def body(s, a):
        s = env.step(s, a)
        return s, env.privileged(s)

    return jax.lax.scan(body, state, actions)


def make_env(task_name: str, cfg: EnvConfig | str = "sim", catalogue: Catalogue | None = None) -> Env:
    """Build the environment of a registered task (``tasks.task_names()``) with a config or preset name."""
    if isinstance(cfg, str):
        if cfg not in PRESETS:
            raise KeyError(f"unknown env preset {cfg!r}; valid presets: {sorted(PRESETS)}")
        cfg = PRESETS[cfg]
    if not isinstance(cfg, EnvConfig):
        raise TypeError(f"cfg: expected EnvConfig or a preset name, got {type(cfg).__name__}")
    return Env(tk.get_task(task_name, catalogue), cfg)
