"""Builds one MjModel for a task: the Panda (assets/panda.xml), cameras, object slots, receptacles.

MJX needs one fixed model per compiled batch, so a task's model holds every object *slot* it can
use (one slot per distinct object geometry) and every receptacle. Per episode, ``env.reset`` puts
the active slots on the table and parks the others out of sight (floating, gravity cancelled by
``xfrc_applied``); receptacles are mocap bodies, so their poses live in ``mjx.Data``.

Contacts are explicit ``<pair>``s only (all geoms have contype = conaffinity = 0):
  finger pads x object geoms, finger pads x table, object geoms x table,
  object geoms x receptacle walls, object geoms x other objects' geoms.
Collision-only helper geoms (the octagonal prisms of cylinders) are in group 3; visual-only geoms
have no pairs. The renderer draws groups 0-2.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from dreamsteer_jax.sim.catalogue import SHAPES, ObjectSpec, ReceptacleSpec, VisualPart

ASSETS = pathlib.Path(__file__).parent / "assets"
PANDA_XML = ASSETS / "panda.xml"
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_left", "finger_right")
PAD_GEOMS = ("pad_left", "pad_right")
SHAPE_CODES = SHAPES  # slot_shape indexes this tuple
HOME_QPOS = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
FINGER_OPEN = 0.04  # m per finger
PARK_ORIGIN = np.array([3.0, 0.0, 1.0])  # parked slots float here (behind the external cameras)
PARK_SPACING = 0.4

# External cameras: (position, look-at point, vertical field of view in degrees).
CAMERAS = {
    # Close enough that objects span ~8-15 px at 64x64 (a camera 1.2 m+ away left them 3-4 px);
    # the hand stays in view up to carrying height.
    "left": ((1.0, 0.52, 0.68), (0.45, 0.0, 0.07), 52.0),
    "right": ((1.0, -0.52, 0.68), (0.45, 0.0, 0.07), 52.0),
}

# Contact parameters per pair kind: sliding friction and the MuJoCo pair attributes used.
PAIR_FRICTION = {"pad_object": 1.6, "pad_table": 0.3, "object_wall": 0.6, "object_object": 0.8}
# Pad-object contacts are stiffer than MuJoCo's default: light fingers squeezing a light object
# with ~10 N otherwise sink several millimetres into it (and spheres squirt out).
GRASP_SOLREF = (0.01, 1.0)  # time constant = 2 x timestep, the stable minimum
GRASP_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
# Free-joint damping (N s/m and N m s/rad alike): negligible for translation, but it stops balls
# and lying capsules from rolling across the table for ever (no rolling friction in condim 3).
OBJECT_DAMPING = 5e-4
MAX_CONTACT_POINTS = 32  # per condim group; caps the constraint solver's size (MJX option)
MAX_GEOM_PAIRS = 16  # per collision-function group, closest pairs first (MJX broad phase)


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Static indices into the model (numpy; the env turns them into constants).

    S slots, R receptacles, K = max geoms per slot (padded with -1).
    """

    arm_qpos: np.ndarray  # int[7]
    arm_dof: np.ndarray  # int[7]
    finger_qpos: np.ndarray  # int[2]
    finger_dof: np.ndarray  # int[2]
    obj_qpos: np.ndarray  # int[S]   start of each slot's free joint (pos 3 + quat 4)
    obj_dof: np.ndarray  # int[S]    start of each slot's 6 dofs
    obj_body: np.ndarray  # int[S]
    obj_geoms: np.ndarray  # int[S, K]  collision geoms of each slot, -1 padded
    colour_geoms: np.ndarray  # int[S, K]  geoms painted with the slot's per-episode colour, -1 padded
    pad_geoms: np.ndarray  # int[2]
    table_geom: int
    rec_mocap: np.ndarray  # int[R]
    ee_site: int
    slot_shape: np.ndarray  # int[S]  index into SHAPE_CODES
    slot_size: np.ndarray  # f32[S, 3]  MuJoCo half-sizes, zero padded
    slot_half_extents: np.ndarray  # f32[S, 3]
    slot_grasp_half: np.ndarray  # f32[S, 2]  half widths across local x / y
    slot_mass: np.ndarray  # f32[S]
    park_pos: np.ndarray  # f32[S, 3]
    rec_kind: np.ndarray  # int[R]  0 box, 1 bowl
    rec_inner_half: np.ndarray  # f32[R, 2]
    rec_height: np.ndarray  # f32[R]
    rec_footprint: np.ndarray  # f32[R, 2]  half sizes of the rectangle covering each receptacle
    num_pairs: int


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _quat_zy(yaw: float, pitch: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of RotZ(yaw) @ RotY(pitch)."""
    qz = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    qy = np.array([math.cos(pitch / 2), 0, math.sin(pitch / 2), 0])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, qz, qy)
    return out


def _look_at_xyaxes(pos, target) -> str:
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    return _fmt(np.concatenate([right, up]))


def _geom(parent: ET.Element, **attrs) -> ET.Element:
    return ET.SubElement(parent, "geom", {k: (v if isinstance(v, str) else _fmt(v)) for k, v in attrs.items()})


def _add_part(body: ET.Element, part: VisualPart, rgba, name: str) -> None:
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.asarray(part.euler, float), "xyz")
    _geom(body, name=name, type=part.shape, size=part.size, pos=part.pos, quat=quat,
          rgba=part.rgba if part.rgba is not None else rgba, group="1", density="0")


def _add_object(world: ET.Element, k: int, spec: ObjectSpec, park: np.ndarray) -> None:
    body = ET.SubElement(world, "body", name=f"obj{k}", pos=_fmt(park))
    ET.SubElement(body, "joint", name=f"obj{k}_joint", type="free", damping=_fmt(OBJECT_DAMPING))
    rgba = spec.rgba
    if spec.shape in ("box", "sphere"):
        _geom(body, name=f"obj{k}_col0", type=spec.shape, size=spec.size, rgba=rgba, group="0", mass=spec.mass)
    elif spec.shape == "capsule":  # lying along local x
        _geom(body, name=f"obj{k}_col0", type="capsule", size=spec.size, quat=_quat_zy(0.0, math.pi / 2),
              rgba=rgba, group="0", mass=spec.mass)
    else:  # cylinder / disk: drawn as a cylinder; collides as the inscribed octagonal prism, the
        # union of four boxes whose corners are the octagon's vertices (MJX has no cylinder-box)
        r, hh = spec.size
        half = (r * math.cos(math.pi / 8), r * math.sin(math.pi / 8), hh)
        for j in range(4):
            _geom(body, name=f"obj{k}_col{j}", type="box", size=half, quat=_quat_zy(j * math.pi / 4, 0.0),
                  rgba=rgba, group="3", mass=spec.mass / 4)
        _geom(body, name=f"obj{k}_vis", type="cylinder", size=spec.size, rgba=rgba, group="0", density="0")
    for j, part in enumerate(spec.parts):
        _add_part(body, part, rgba, f"obj{k}_part{j}")


def _add_receptacle(world: ET.Element, k: int, spec: ReceptacleSpec, pos) -> None:
    body = ET.SubElement(world, "body", name=f"rec{k}", mocap="true", pos=_fmt(pos))
    t, rgba = spec.wall, spec.rgba
    if spec.kind == "box":
        ix, iy, h = spec.size
        walls = [((t / 2, iy + t, h / 2), (sx * (ix + t / 2), 0.0, h / 2)) for sx in (-1, 1)]
        walls += [((ix, t / 2, h / 2), (0.0, sy * (iy + t / 2), h / 2)) for sy in (-1, 1)]
        for j, (size, p) in enumerate(walls):
            _geom(body, name=f"rec{k}_wall{j}", type="box", size=size, pos=p, rgba=rgba, group="0")
        _geom(body, name=f"rec{k}_floor", type="box", size=(ix + t, iy + t, 0.0015), pos=(0, 0, 0.0015),
              rgba=rgba, group="1")
    else:
        rb, rr, h = spec.size
        n = spec.segments
        tilt = math.atan2(rr - rb, h)
        slant = math.hypot(h, rr - rb)
        r_mid = (rb + rr) / 2 + (t / 2) * math.cos(tilt)
        half_w = (rb + rr) / 2 * math.tan(math.pi / n) + t / 2
        for j in range(n):
            yaw = 2 * math.pi * j / n
            p = (r_mid * math.cos(yaw), r_mid * math.sin(yaw), h / 2 - (t / 2) * math.sin(tilt))
            _geom(body, name=f"rec{k}_wall{j}", type="box", size=(t / 2, half_w, slant / 2), pos=p,
                  quat=_quat_zy(yaw, tilt), rgba=rgba, group="0")
        _geom(body, name=f"rec{k}_floor", type="cylinder", size=(rb + t, 0.0015), pos=(0, 0, 0.0015),
              rgba=rgba, group="1")


def scene_xml(slots: tuple[ObjectSpec, ...], receptacles: tuple[ReceptacleSpec, ...]) -> str:
    """The MJCF text of a scene with the given object slots and receptacles."""
    root = ET.parse(PANDA_XML).getroot()
    world = root.find("worldbody")
    assert world is not None
    for name, (pos, target, fovy) in CAMERAS.items():
        ET.SubElement(world, "camera", name=name, pos=_fmt(pos), xyaxes=_look_at_xyaxes(pos, target),
                      fovy=_fmt(fovy))
    for k, rec in enumerate(receptacles):
        _add_receptacle(world, k, rec, (0.5, 0.3 * (1 - 2 * k), 0.0))
    for k, obj in enumerate(slots):
        _add_object(world, k, obj, PARK_ORIGIN + np.array([PARK_SPACING * k, 0.0, 0.0]))

    custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "numeric", name="max_contact_points", data=str(MAX_CONTACT_POINTS))
    ET.SubElement(custom, "numeric", name="max_geom_pairs", data=str(MAX_GEOM_PAIRS))

    contact = ET.SubElement(root, "contact")

    def pair(g1: str, g2: str, kind: str, friction: float) -> None:
        attrs = dict(name=f"{kind}:{g1}:{g2}", geom1=g1, geom2=g2, condim="3",
                     friction=_fmt((friction, friction, 0.005, 0.0001, 0.0001)))
        if kind == "pad_object":
            attrs.update(solref=_fmt(GRASP_SOLREF), solimp=_fmt(GRASP_SOLIMP))
        ET.SubElement(contact, "pair", attrs)

    obj_cols = [[g.get("name") for g in world.iter("geom") if (g.get("name") or "").startswith(f"obj{k}_col")]
                for k in range(len(slots))]
    walls = [g.get("name") for g in world.iter("geom") if "_wall" in (g.get("name") or "")]
    for pad in PAD_GEOMS:
        pair(pad, "table", "pad_table", PAIR_FRICTION["pad_table"])
    for k, cols in enumerate(obj_cols):
        for g in cols:
            for pad in PAD_GEOMS:
                pair(pad, g, "pad_object", PAIR_FRICTION["pad_object"])
            pair(g, "table", "object_table", slots[k].friction)
            for w in walls:
                pair(g, w, "object_wall", PAIR_FRICTION["object_wall"])
            for k2 in range(k + 1, len(slots)):
                for g2 in obj_cols[k2]:
                    pair(g, g2, "object_object", PAIR_FRICTION["object_object"])
    return ET.tostring(root, encoding="unicode")


def _geom_ids(m: mujoco.MjModel, prefix: str, kmax: int) -> np.ndarray:
    ids = [i for i in range(m.ngeom) if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith(prefix)]
    return np.array(ids + [-1] * (kmax - len(ids)), dtype=np.int32)


def build_scene(slots: tuple[ObjectSpec, ...], receptacles: tuple[ReceptacleSpec, ...]
                ) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compile the scene and collect the static indices the env needs."""
    if not slots:
        raise ValueError("a scene needs at least one object slot, got 0")
    m = mujoco.MjModel.from_xml_string(scene_xml(slots, receptacles))
    name = lambda obj, n: mujoco.mj_name2id(m, obj, n)  # noqa: E731
    jnt = lambda n: m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, n)]  # noqa: E731
    dof = lambda n: m.jnt_dofadr[name(mujoco.mjtObj.mjOBJ_JOINT, n)]  # noqa: E731
    kmax = 4 + max(len(s.parts) for s in slots)
    colour = []
    for k, spec in enumerate(slots):
        main = f"obj{k}_col0" if spec.shape in ("box", "sphere", "capsule") else f"obj{k}_vis"
        ids = [name(mujoco.mjtObj.mjOBJ_GEOM, main)]
        ids += [name(mujoco.mjtObj.mjOBJ_GEOM, f"obj{k}_part{j}") for j, p in enumerate(spec.parts) if p.rgba is None]
        colour.append(ids + [-1] * (kmax - len(ids)))
    info = SceneInfo(
        arm_qpos=np.array([jnt(j) for j in ARM_JOINTS], np.int32),
        arm_dof=np.array([dof(j) for j in ARM_JOINTS], np.int32),
        finger_qpos=np.array([jnt(j) for j in FINGER_JOINTS], np.int32),
        finger_dof=np.array([dof(j) for j in FINGER_JOINTS], np.int32),
        obj_qpos=np.array([jnt(f"obj{k}_joint") for k in range(len(slots))], np.int32),
        obj_dof=np.array([dof(f"obj{k}_joint") for k in range(len(slots))], np.int32),
        obj_body=np.array([name(mujoco.mjtObj.mjOBJ_BODY, f"obj{k}") for k in range(len(slots))], np.int32),
        obj_geoms=np.stack([_geom_ids(m, f"obj{k}_col", kmax) for k in range(len(slots))]),
        colour_geoms=np.array(colour, np.int32),
        pad_geoms=np.array([name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in PAD_GEOMS], np.int32),
        table_geom=int(name(mujoco.mjtObj.mjOBJ_GEOM, "table")),
        rec_mocap=np.array([m.body_mocapid[name(mujoco.mjtObj.mjOBJ_BODY, f"rec{k}")]
                            for k in range(len(receptacles))], np.int32),
        ee_site=int(name(mujoco.mjtObj.mjOBJ_SITE, "ee")),
        slot_shape=np.array([SHAPE_CODES.index(s.shape) for s in slots], np.int32),
        slot_size=np.array([tuple(s.size) + (0.0,) * (3 - len(s.size)) for s in slots], np.float32),
        slot_half_extents=np.array([s.half_extents for s in slots], np.float32),
        slot_grasp_half=np.array([s.grasp_half_widths for s in slots], np.float32),
        slot_mass=np.array([s.mass for s in slots], np.float32),
        park_pos=np.array([PARK_ORIGIN + [PARK_SPACING * k, 0, 0] for k in range(len(slots))], np.float32),
        rec_kind=np.array([0 if r.kind == "box" else 1 for r in receptacles], np.int32),
        rec_inner_half=np.array([r.inner_half for r in receptacles], np.float32),
        rec_height=np.array([r.size[2] for r in receptacles], np.float32),
        rec_footprint=np.array([r.footprint for r in receptacles], np.float32),
        num_pairs=int(m.npair),
    )
    return m, info
