"""Named pick-and-place tasks, instruction text, and the JAX task predicates.

A task lists every object it can use and one or more *scenes* (which objects may be the target,
which distractors are placed, which receptacles may be asked for). ``env.reset`` samples a scene,
a target, distractors, poses and colours from its rng; the model (one per task) holds a slot per
distinct object geometry, so a compiled step serves every episode of the task.

Registry (``task_names()``):
  policy_train                      one cube (4 colours x 2 sizes), both receptacles
  world_train, world_train/<seed>   1-4 procedural objects (random shapes, sizes, colours)
  world_named, world_named/<seed>   1-4 other instances of the held-out and instruction-following
                                    objects (scaled 10-25 %, colours jittered): broad data for the
                                    world model and critic only, never for the policy
  heldout_ood, heldout_ood/<obj>    phone, mustard, whiteboard eraser, blue tape (+ user objects)
  instruction_following[/<target>]  the paper's 4 scenes, a target and 3 distractors
  object/<name>                     any catalogue object alone (e.g. one a user added)

Predicates (pure JAX, single instance): ``contact_with_target``, ``inside_receptacle``, ``success``,
``progress``; ``vertical_half_extent`` for an object's lowest point.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from dreamsteer_jax.models.text import format_instruction
from dreamsteer_jax.sim.catalogue import (Catalogue, ObjectSpec, ReceptacleSpec, load_catalogue, named_variants,
                                          procedural_objects)

RECEPTACLES = ("brown_box", "black_bowl")

# The paper's instruction-following scenes: target -> (distractors, receptacle).
IF_SCENES = {
    "sponge": (("banana", "police_car", "pencil_case"), "black_bowl"),
    "banana": (("sponge", "police_car", "pencil_case"), "black_bowl"),
    "pencil_case": (("brush", "can", "apple"), "brown_box"),
    "apple": (("brush", "can", "pencil_case"), "brown_box"),
}


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """One way to populate the table. Names refer to the task's objects / receptacles."""

    targets: tuple[str, ...]
    distractors: tuple[str, ...] = ()
    num_distractors: tuple[int, int] = (0, 0)  # inclusive range of distractors placed
    receptacles: tuple[str, ...] = RECEPTACLES  # the instruction names one of these


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str
    objects: tuple[ObjectSpec, ...]
    receptacles: tuple[ReceptacleSpec, ...]
    scenes: tuple[SceneSpec, ...]
    catalogue_ids: tuple[int, ...]  # per object; -1 for procedural objects
    random_colours: bool = False
    colour_jitter: float = 0.0  # per-episode uniform +- offset of each RGB channel of the objects' colours

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    @property
    def receptacle_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.receptacles)

    @property
    def slots(self) -> tuple[tuple[ObjectSpec, ...], tuple[int, ...]]:
        """(one representative object per distinct geometry, slot index of every object)."""
        keys: list[tuple] = []
        reps: list[ObjectSpec] = []
        slot_of = []
        for o in self.objects:
            k = o.geometry_key()
            if k not in keys:
                keys.append(k)
                reps.append(o)
            slot_of.append(keys.index(k))
        return tuple(reps), tuple(slot_of)

    def instruction(self, obj: int, receptacle: int) -> str:
        return format_instruction(self.objects[obj].display_name, self.receptacles[receptacle].display_name)

    def validate(self) -> None:
        """Names exist; in every scene no two placeable objects need the same slot."""
        names, recs = self.object_names, self.receptacle_names
        _, slot_of = self.slots
        for i, sc in enumerate(self.scenes):
            for n in sc.targets + sc.distractors:
                if n not in names:
                    raise KeyError(f"task {self.name!r} scene {i}: unknown object {n!r}; valid: {list(names)}")
            for n in sc.receptacles:
                if n not in recs:
                    raise KeyError(f"task {self.name!r} scene {i}: unknown receptacle {n!r}; valid: {list(recs)}")
            if not sc.targets:
                raise ValueError(f"task {self.name!r} scene {i}: field 'targets' expected >= 1 name, got ()")
            lo, hi = sc.num_distractors
            if not 0 <= lo <= hi <= len(sc.distractors):
                raise ValueError(f"task {self.name!r} scene {i}: field 'num_distractors' expected "
                                 f"0 <= lo <= hi <= {len(sc.distractors)}, got {sc.num_distractors}")
            # Procedural scenes list the target among the candidates; the env skips its slot.
            d_slots = [slot_of[names.index(n)] for n in sc.distractors if n not in sc.targets]
            t_slots = {slot_of[names.index(n)] for n in sc.targets}
            if len(set(d_slots)) != len(d_slots) or (set(d_slots) & t_slots):
                raise ValueError(f"task {self.name!r} scene {i}: distractors {sc.distractors} share a model "
                                 f"slot (same geometry) with each other or with a target {sc.targets}")


# ----------------------------------------------------------------------------- registry


def _recs(cat: Catalogue) -> tuple[ReceptacleSpec, ...]:
    return tuple(cat.receptacle(n) for n in RECEPTACLES)


def _task(name: str, cat: Catalogue, objects, scenes, random_colours=False, colour_jitter=0.0) -> TaskSpec:
    ids = tuple(cat.index(o.name) if o.name in {c.name for c in cat.objects} else -1 for o in objects)
    t = TaskSpec(name=name, objects=tuple(objects), receptacles=_recs(cat), scenes=tuple(scenes),
                 catalogue_ids=ids, random_colours=random_colours, colour_jitter=colour_jitter)
    t.validate()
    return t


def _split_task(name: str, cat: Catalogue, split: str) -> TaskSpec:
    objs = cat.split(split)
    if not objs:
        raise KeyError(f"task {name!r}: the catalogue has no objects in split {split!r}")
    return _task(name, cat, objs, [SceneSpec(targets=tuple(o.name for o in objs))])


def _world_train(name: str, cat: Catalogue, seed: int) -> TaskSpec:
    objs = procedural_objects(cat, seed)
    p = cat.procedural
    names = tuple(o.name for o in objs)
    # Every object may be the target or a distractor; the env never places the target's slot twice.
    scene = SceneSpec(targets=names, distractors=names, num_distractors=(p.min_active - 1, p.max_active - 1))
    return _task(name, cat, objs, [scene], random_colours=True)


NAMED_COLOUR_JITTER = 0.08  # a banana stays yellow, but not always the same yellow
NAMED_MAX_OBJECTS = 4  # objects on the table in a world_named scene, as in the paper's scenes


def _world_named(name: str, cat: Catalogue, seed: int) -> TaskSpec:
    objs = named_variants(cat, seed)
    names = tuple(o.name for o in objs)
    scene = SceneSpec(targets=names, distractors=names, num_distractors=(0, min(NAMED_MAX_OBJECTS, len(names)) - 1))
    return _task(name, cat, objs, [scene], colour_jitter=NAMED_COLOUR_JITTER)


# task families whose objects are generated from a seed: "<family>" is "<family>/0"
_SEEDED = {"world_train": _world_train, "world_named": _world_named}


def _if_task(name: str, cat: Catalogue, targets: tuple[str, ...]) -> TaskSpec:
    used: list[str] = []
    for t in targets:
        for n in (t,) + IF_SCENES[t][0]:
            if n not in used:
                used.append(n)
    scenes = [SceneSpec(targets=(t,), distractors=IF_SCENES[t][0], num_distractors=(3, 3),
                        receptacles=(IF_SCENES[t][1],)) for t in targets]
    return _task(name, cat, [cat.object(n) for n in used], scenes)


def task_names(catalogue: Catalogue | None = None) -> list[str]:
    cat = catalogue or load_catalogue()
    names = ["policy_train", "world_train", "world_named", "heldout_ood", "instruction_following"]
    names += [f"heldout_ood/{o.name}" for o in cat.split("heldout_ood")]
    names += [f"instruction_following/{t}" for t in IF_SCENES]
    names += [f"object/{o.name}" for o in cat.objects]
    return names


def get_task(name: str, catalogue: Catalogue | None = None) -> TaskSpec:
    """Build a registered task. Unknown names raise KeyError listing the valid ones."""
    if not isinstance(name, str):
        raise TypeError(f"task name: expected str, got {type(name).__name__}")
    cat = catalogue or load_catalogue()
    family, _, arg = name.partition("/")
    valid = "valid tasks: " + ", ".join(task_names(cat)) + "".join(f", {f}/<int seed>" for f in _SEEDED)
    if family == "policy_train" and not arg:
        return _split_task(name, cat, "policy_train")
    if family in _SEEDED:
        if arg and not arg.isdigit():
            raise KeyError(f"unknown task {name!r}: {family}/<seed> needs an integer seed; {valid}")
        return _SEEDED[family](name, cat, int(arg or 0))
    if family == "heldout_ood":
        if not arg:
            return _split_task(name, cat, "heldout_ood")
        held = [o.name for o in cat.split("heldout_ood")]
        if arg not in held:
            raise KeyError(f"unknown task {name!r}: held-out objects are {held}; {valid}")
        return _task(name, cat, [cat.object(arg)], [SceneSpec(targets=(arg,))])
    if family == "instruction_following":
        if not arg:
            return _if_task(name, cat, tuple(IF_SCENES))
        if arg not in IF_SCENES:
            raise KeyError(f"unknown task {name!r}: instruction-following targets are {list(IF_SCENES)}; {valid}")
        return _if_task(name, cat, (arg,))
    if family == "object" and arg:
        obj = cat.object(arg)
        return _task(name, cat, [obj], [SceneSpec(targets=(obj.name,))])
    raise KeyError(f"unknown task {name!r}; {valid}")


# ----------------------------------------------------------------------------- predicates

INSIDE_MARGIN = 0.005  # m, object centre must be this far inside the inner footprint
REST_SPEED = 0.05  # m/s, "resting"
LIFT_CLEARANCE = 0.03  # m above the receptacle rim counts as fully lifted
REACH_SCALE = 0.4  # m, ee distance at which reach progress is 0
TRANSPORT_SCALE = 0.5  # m, horizontal distance at which transport progress is 0


def vertical_half_extent(shape: Array, size: Float[Array, "3"], rot: Float[Array, "3 3"]) -> Float[Array, ""]:
    """Half of an object's world-vertical extent, exactly for each collision shape.

    ``shape`` indexes ``catalogue.SHAPES`` (box, sphere, capsule along local x, cylinder, disk);
    ``size`` is the MuJoCo half-size (zero padded); ``rot`` the object's rotation matrix.
    """
    up = rot[2]  # world z in the object frame
    box = jnp.abs(up) @ size
    sphere = size[0]
    capsule = size[0] + jnp.abs(up[0]) * size[1]
    cylinder = jnp.abs(up[2]) * size[1] + size[0] * jnp.sqrt(jnp.maximum(1.0 - up[2] ** 2, 0.0))
    return jnp.select([shape == 0, shape == 1, shape == 2], [box, sphere, capsule], cylinder)


def inside_receptacle(obj_pos: Float[Array, "3"], rec_pos: Float[Array, "3"], rec_yaw: Float[Array, ""],
                      kind: Array, inner_half: Float[Array, "2"], height: Float[Array, ""],
                      obj_bottom: Float[Array, ""]) -> Bool[Array, ""]:
    """Object centre inside the footprint (box: the inner rectangle; bowl: the circle half-way up
    its slope, ``inner_half[0]``) and its lowest point below the rim."""
    d = obj_pos[:2] - rec_pos[:2]
    c, s = jnp.cos(rec_yaw), jnp.sin(rec_yaw)
    local = jnp.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    in_box = jnp.all(jnp.abs(local) < inner_half - INSIDE_MARGIN)
    in_bowl = jnp.linalg.norm(d) < inner_half[0] - INSIDE_MARGIN
    return jnp.where(kind == 0, in_box, in_bowl) & (obj_bottom < height)


def contact_with_target(geom1: Array, geom2: Array, dist: Float[Array, "N"], pads: Array, target_geoms: Array
                        ) -> Bool[Array, "2"]:
    """Whether each finger pad has a touching contact (``dist <= 0``) with one of the target's
    collision geoms. ``geom1/geom2/dist`` are MJX's contact arrays [N]; ``target_geoms`` [K] is
    -1 padded (never matches). The env latches the OR of both pads over an episode: the paper's
    instruction-following metric ("contacts or tries to grasp the named object")."""
    on1 = jnp.any(geom1[:, None] == target_geoms[None], -1)
    on2 = jnp.any(geom2[:, None] == target_geoms[None], -1)
    hit = ((geom1[:, None] == pads[None]) & on2[:, None]) | ((geom2[:, None] == pads[None]) & on1[:, None])
    return jnp.any(hit & (dist[:, None] <= 0.0), axis=0)


def success(inside: Bool[Array, ""], touching: Bool[Array, ""], obj_speed: Float[Array, ""]) -> Bool[Array, ""]:
    """Target resting inside the receptacle and not held (no finger pad touches it)."""
    return inside & ~touching & (obj_speed < REST_SPEED)


def progress(ee_dist: Float[Array, ""], closure: Float[Array, ""], grasped: Bool[Array, ""],
             lift: Float[Array, ""], xy_dist: Float[Array, ""], inside: Bool[Array, ""],
             lower: Float[Array, ""], is_success: Bool[Array, ""]) -> Float[Array, ""]:
    """Task progress in [0, 1] by phase; each input is a privileged scalar:

    ee_dist  distance from the ee to the object's grasp point (m)   -> reach   [0, 0.2]
    closure  gripper closure on the object in [0, 1] near the object -> grasp   [0.2, 0.4]
    lift     object lift as a fraction of the height needed to clear the rim -> lift [0.4, 0.6]
    xy_dist  object to receptacle, horizontal (m); weighted by lift  -> transport [0.6, 0.8]
    lower    fraction of the way down inside the receptacle          -> place   [0.8, 0.95]
    released inside but still settling: 0.95; success: 1.
    """
    reach = 1.0 - jnp.clip(ee_dist / REACH_SCALE, 0.0, 1.0)
    p_free = 0.2 * reach + 0.2 * jnp.clip(closure, 0.0, 1.0)
    lift = jnp.clip(lift, 0.0, 1.0)
    p_hold = 0.4 + 0.2 * lift + 0.2 * lift * (1.0 - jnp.clip(xy_dist / TRANSPORT_SCALE, 0.0, 1.0))
    p_place = 0.8 + 0.15 * jnp.clip(lower, 0.0, 1.0)
    p = jnp.where(grasped, jnp.where(inside, p_place, p_hold), jnp.where(inside, 0.95, p_free))
    return jnp.where(is_success, 1.0, p)
