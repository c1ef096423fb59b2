"""Object and receptacle catalogue: typed specs, validation, the bundled file, procedural objects.

Sizes follow MuJoCo's half-size convention, in metres, for an object resting upright:
  box       [hx, hy, hz]      half extents
  sphere    [r]
  capsule   [r, half_length]  lying on the table, axis along the object's x
  cylinder  [r, half_height]  upright; collides as the inscribed octagonal prism (a union of four
                              boxes), drawn as a cylinder
  disk      [r, half_height]  a flat cylinder (same realisation), e.g. a roll of tape

Every object must fit the gripper: its narrowest horizontal width at most ``MAX_GRASP_WIDTH``.
``load_catalogue(path)`` reads JSON or YAML; any missing or ill-typed field raises ``ValueError``
naming the entry, the field, what was expected and what was found.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

import numpy as np

SHAPES = ("box", "sphere", "capsule", "cylinder", "disk")
PART_SHAPES = ("box", "sphere", "capsule", "cylinder", "ellipsoid")
SIZE_LEN = {"box": 3, "sphere": 1, "capsule": 2, "cylinder": 2, "disk": 2, "ellipsoid": 3}
RECEPTACLE_KINDS = ("box", "bowl")
SPLITS = ("policy_train", "world_train", "heldout_ood", "instruction_following")
MAX_GRASP_WIDTH = 0.07  # m; the fingers open to 0.08, leave room to approach
MIN_GRASP_WIDTH = 0.015
MAX_FOOTPRINT = 0.20  # m; longest horizontal extent that still fits the receptacles
OCTAGON_FLAT = math.cos(math.pi / 8)  # apothem / radius of the inscribed octagon

_BUNDLED = pathlib.Path(__file__).parent / "assets" / "objects.json"


@dataclasses.dataclass(frozen=True)
class VisualPart:
    """A visual-only geom attached to an object (never collides). ``rgba=None``: the object's colour."""

    shape: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] | None = None


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One graspable object. ``size`` in MuJoCo half-sizes (see module doc)."""

    name: str
    shape: str
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    mass: float
    splits: tuple[str, ...]
    display_name: str
    friction: float = 1.0
    parts: tuple[VisualPart, ...] = ()

    @property
    def half_extents(self) -> tuple[float, float, float]:
        """Half extents of the object's local bounding box (upright rest pose)."""
        s = self.size
        if self.shape == "box":
            return (s[0], s[1], s[2])
        if self.shape == "sphere":
            return (s[0], s[0], s[0])
        if self.shape == "capsule":
            return (s[0] + s[1], s[0], s[0])
        return (s[0], s[0], s[1])  # cylinder, disk

    @property
    def grasp_half_widths(self) -> tuple[float, float]:
        """Half widths of what the fingers close on, across the object's local x and y (for a
        cylinder the octagon's vertex radius: the widest it can be at any yaw)."""
        hx, hy, _ = self.half_extents
        return (hx, hy)

    def geometry_key(self) -> tuple:
        """Everything but colour and names: objects with equal keys can share one model slot."""
        parts = tuple((p.shape, p.size, p.pos, p.euler, p.rgba) for p in self.parts)
        return (self.shape, self.size, self.mass, self.friction, parts)


@dataclasses.dataclass(frozen=True)
class ReceptacleSpec:
    """An open container on the table. ``size``: box [inner half x, inner half y, wall height];
    bowl [inner radius at the bottom, inner radius at the rim, height]."""

    name: str
    kind: str
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    display_name: str
    wall: float = 0.01  # wall thickness (m)
    segments: int = 8  # bowl only: wall segments around the rim

    @property
    def footprint(self) -> tuple[float, float]:
        """Half sizes of the rectangle (in the receptacle frame) covering it, for layout."""
        if self.kind == "box":
            return (self.size[0] + self.wall, self.size[1] + self.wall)
        return (self.size[1] + self.wall, self.size[1] + self.wall)

    @property
    def inner_half(self) -> tuple[float, float]:
        """Half extents of the region counted as inside: the box's inner rectangle, or for a bowl
        (r, r) with r half-way between the bottom and rim radii."""
        if self.kind == "box":
            return (self.size[0], self.size[1])
        r = 0.5 * (self.size[0] + self.size[1])
        return (r, r)


@dataclasses.dataclass(frozen=True)
class ProceduralSpec:
    """A distribution of procedural objects (the ``world_train`` split). Ranges are [lo, hi] in metres
    (full widths / heights, not half sizes) and kg."""

    num_slots: int
    shapes: tuple[str, ...]
    width: tuple[float, float]
    length: tuple[float, float]
    height: tuple[float, float]
    mass: tuple[float, float]
    min_active: int
    max_active: int
    exclusion: float = 0.006  # m; any size this close to an excluded object's is resampled


@dataclasses.dataclass(frozen=True)
class Catalogue:
    objects: tuple[ObjectSpec, ...]
    receptacles: tuple[ReceptacleSpec, ...]
    procedural: ProceduralSpec

    def object(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"unknown object {name!r}; valid objects: {sorted(o.name for o in self.objects)}")

    def receptacle(self, name: str) -> ReceptacleSpec:
        for r in self.receptacles:
            if r.name == name:
                return r
        raise KeyError(
            f"unknown receptacle {name!r}; valid receptacles: {sorted(r.name for r in self.receptacles)}"
        )

    def index(self, name: str) -> int:
        """Catalogue index of an object (the ``object_id`` stored with trajectories)."""
        return [o.name for o in self.objects].index(self.object(name).name)

    def split(self, split: str) -> tuple[ObjectSpec, ...]:
        if split not in SPLITS:
            raise KeyError(f"unknown split {split!r}; valid splits: {list(SPLITS)}")
        return tuple(o for o in self.objects if split in o.splits)


# ----------------------------------------------------------------------------- validation


class _Fields:
    """Typed access to one entry's fields, raising errors that name the entry and the field."""

    def __init__(self, entry: Any, where: str):
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected a mapping of fields, got {type(entry).__name__} {entry!r}")
        self.entry, self.where = entry, where

    def _fail(self, field: str, expected: str, value: Any) -> ValueError:
        return ValueError(
            f"{self.where}: field {field!r} expected {expected}, got {value!r} ({type(value).__name__})"
        )

    def get(self, field: str, default: Any = dataclasses.MISSING) -> Any:
        if field not in self.entry:
            if default is dataclasses.MISSING:
                raise ValueError(f"{self.where}: missing required field {field!r}")
            return default
        return self.entry[field]

    def string(self, field: str, default: Any = dataclasses.MISSING, choices: tuple[str, ...] = ()) -> str:
        v = self.get(field, default)
        if not isinstance(v, str) or not v:
            raise self._fail(field, "a non-empty string", v)
        if choices and v not in choices:
            raise self._fail(field, f"one of {list(choices)}", v)
        return v

    def number(self, field: str, default: Any = dataclasses.MISSING, positive: bool = True) -> float:
        v = self.get(field, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self._fail(field, "a finite number", v)
        if positive and v <= 0:
            raise self._fail(field, "a positive number", v)
        return float(v)

    def integer(self, field: str, default: Any = dataclasses.MISSING, minimum: int = 0) -> int:
        v = self.get(field, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise self._fail(field, f"an integer >= {minimum}", v)
        return v

    def vector(self, field: str, length: int | None, default: Any = dataclasses.MISSING,
               positive: bool = False, lo: float | None = None, hi: float | None = None) -> tuple[float, ...]:
        v = self.get(field, default)
        want = f"a list of {length} numbers" if length else "a list of numbers"
        if positive:
            want += " > 0"
        if lo is not None:
            want += f" in [{lo}, {hi}]"
        ok = isinstance(v, (list, tuple)) and (length is None or len(v) == length) and all(
            not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x) for x in v)
        ok = ok and (not positive or all(x > 0 for x in v))
        ok = ok and (lo is None or all(lo <= x <= hi for x in v))
        if not ok:
            raise self._fail(field, want, v)
        return tuple(float(x) for x in v)


def _parse_part(raw: Any, where: str) -> VisualPart:
    f = _Fields(raw, where)
    shape = f.string("shape", choices=PART_SHAPES)
    rgba = f.get("rgba", None)
    return VisualPart(
        shape=shape,
        size=f.vector("size", SIZE_LEN[shape], positive=True),
        pos=f.vector("pos", 3, default=[0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        euler=f.vector("euler", 3, default=[0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        rgba=None if rgba is None else f.vector("rgba", 4, lo=0.0, hi=1.0),  # type: ignore[arg-type]
    )


def check_graspable(spec: ObjectSpec, where: str) -> None:
    """Raise ValueError unless the gripper can close on the object and it fits the receptacles."""
    gx, gy = spec.grasp_half_widths
    narrow = 2 * min(gx, gy)
    if not MIN_GRASP_WIDTH <= narrow <= MAX_GRASP_WIDTH:
        raise ValueError(
            f"{where}: field 'size' gives a narrowest graspable width of {narrow:.4f} m; expected "
            f"between {MIN_GRASP_WIDTH} and {MAX_GRASP_WIDTH} m (the gripper opens to 0.08 m)")
    hx, hy, _ = spec.half_extents
    if 2 * max(hx, hy) > MAX_FOOTPRINT:
        raise ValueError(
            f"{where}: field 'size' gives a longest horizontal extent of {2 * max(hx, hy):.3f} m; "
            f"expected at most {MAX_FOOTPRINT} m (it must fit the receptacles)")


def parse_object(raw: Any, where: str) -> ObjectSpec:
    f = _Fields(raw, where)
    name = f.string("name")
    where = f"{where} {name!r}"
    f.where = where
    shape = f.string("shape", choices=SHAPES)
    splits = f.get("splits")
    if not isinstance(splits, (list, tuple)) or not all(isinstance(s, str) and s in SPLITS for s in splits):
        raise f._fail("splits", f"a list of split names from {list(SPLITS)}", splits)
    parts_raw = f.get("parts", [])
    if not isinstance(parts_raw, (list, tuple)):
        raise f._fail("parts", "a list of visual parts", parts_raw)
    spec = ObjectSpec(
        name=name,
        shape=shape,
        size=f.vector("size", SIZE_LEN[shape], positive=True),
        rgba=f.vector("rgba", 4, lo=0.0, hi=1.0),  # type: ignore[arg-type]
        mass=f.number("mass"),
        splits=tuple(splits),
        display_name=f.string("display_name", default=name.replace("_", " ")),
        friction=f.number("friction", default=1.0),
        parts=tuple(_parse_part(p, f"{where} parts[{i}]") for i, p in enumerate(parts_raw)),
    )
    check_graspable(spec, where)
    return spec


def parse_receptacle(raw: Any, where: str) -> ReceptacleSpec:
    f = _Fields(raw, where)
    name = f.string("name")
    f.where = where = f"{where} {name!r}"
    kind = f.string("kind", choices=RECEPTACLE_KINDS)
    size = f.vector("size", 3, positive=True)
    spec = ReceptacleSpec(
        name=name, kind=kind, size=size,  # type: ignore[arg-type]
        rgba=f.vector("rgba", 4, lo=0.0, hi=1.0),  # type: ignore[arg-type]
        display_name=f.string("display_name", default=name.replace("_", " ")),
        wall=f.number("wall", default=0.01),
        segments=f.integer("segments", default=8, minimum=5),
    )
    if kind == "bowl" and size[1] < size[0]:
        raise f._fail("size", "[bottom radius, rim radius >= bottom radius, height]", list(size))
    return spec


def parse_procedural(raw: Any, where: str = "procedural") -> ProceduralSpec:
    f = _Fields(raw, where)
    shapes = f.get("shapes")
    if not isinstance(shapes, (list, tuple)) or not shapes or not all(s in SHAPES for s in shapes):
        raise f._fail("shapes", f"a non-empty list from {list(SHAPES)}", shapes)
    ranges = {k: f.vector(k, 2, positive=True) for k in ("width", "length", "height", "mass")}
    for k, (lo, hi) in ranges.items():
        if lo > hi:
            raise f._fail(k, "[lo, hi] with lo <= hi", list(ranges[k]))
    if not (MIN_GRASP_WIDTH <= ranges["width"][0] and ranges["width"][1] <= MAX_GRASP_WIDTH):
        raise f._fail("width", f"a range inside [{MIN_GRASP_WIDTH}, {MAX_GRASP_WIDTH}]", list(ranges["width"]))
    spec = ProceduralSpec(
        num_slots=f.integer("num_slots", minimum=1),
        shapes=tuple(shapes),
        min_active=f.integer("min_active", minimum=1),
        max_active=f.integer("max_active", minimum=1),
        exclusion=f.number("exclusion", default=0.006),
        **ranges,  # type: ignore[arg-type]
    )
    if not spec.min_active <= spec.max_active <= spec.num_slots:
        raise ValueError(f"{where}: expected min_active <= max_active <= num_slots, got "
                         f"{spec.min_active}, {spec.max_active}, {spec.num_slots}")
    return spec


def _read(path: pathlib.Path) -> Any:
    text = path.read_text()
    if not text.strip():
        raise ValueError(f"objects file {path}: expected a mapping with an 'objects' list, got an empty file")
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml  # a pinned dependency; imported lazily as most users never need it

        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"objects file {path}: not valid YAML ({e})") from e
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"objects file {path}: not valid JSON ({e}); YAML files need a .yaml/.yml suffix") from e


def load_catalogue(path: str | pathlib.Path | None = None, extend: bool = True) -> Catalogue:
    """Load the bundled catalogue, or a user's JSON/YAML file.

    A user file needs only an ``objects`` list (and optionally ``receptacles`` / ``procedural``).
    With ``extend=True`` its entries are added to the bundled ones (same name: the user's wins).
    """
    bundled = _read(_BUNDLED)
    if path is None:
        raw = bundled
    else:
        p = pathlib.Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"objects file not found: {p}")
        user = _read(p)
        if not isinstance(user, dict) or "objects" not in user:
            raise ValueError(f"{p}: expected a mapping with an 'objects' list, got {type(user).__name__}")
        raw = dict(bundled) if extend else {"procedural": bundled["procedural"], "receptacles": []}
        for key in ("objects", "receptacles"):
            mine = user.get(key, [])
            if not isinstance(mine, list):
                raise ValueError(f"{p}: field {key!r} expected a list, got {type(mine).__name__}")
            names = {e.get("name") for e in mine if isinstance(e, dict)}
            raw[key] = [e for e in raw.get(key, []) if e.get("name") not in names] + mine
        raw["procedural"] = user.get("procedural", raw["procedural"])
    objects = tuple(parse_object(o, f"objects[{i}]") for i, o in enumerate(raw["objects"]))
    receptacles = tuple(parse_receptacle(r, f"receptacles[{i}]") for i, r in enumerate(raw["receptacles"]))
    for kind, items in (("object", objects), ("receptacle", receptacles)):
        names = [x.name for x in items]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate {kind} names: {dup}")
    return Catalogue(objects=objects, receptacles=receptacles, procedural=parse_procedural(raw["procedural"]))


# ----------------------------------------------------------------------------- procedural objects


def _sample_size(shape: str, spec: ProceduralSpec, rng: np.random.Generator) -> tuple[float, ...]:
    w = rng.uniform(*spec.width)
    length = rng.uniform(max(w, spec.length[0]), max(w, spec.length[1]))
    h = rng.uniform(*spec.height)
    if shape == "box":
        return (length / 2, w / 2, h / 2)
    if shape == "sphere":
        return (w / 2,)
    if shape == "capsule":
        return (w / 2, max(length - w, 0.01) / 2)
    if shape == "disk":
        return (w / 2, min(h, 0.3 * w) / 2)
    return (w / 2, h / 2)  # cylinder


_PROCEDURAL_NAMES = {"box": "block", "sphere": "ball", "capsule": "bar", "cylinder": "cylinder", "disk": "disk"}


def procedural_objects(cat: Catalogue, seed: int) -> tuple[ObjectSpec, ...]:
    """``num_slots`` objects drawn from the catalogue's procedural distribution (deterministic in
    ``seed``). None has the shape and (within ``exclusion``) the size of an object in another split."""
    spec = cat.procedural
    rng = np.random.default_rng(seed)
    excluded = [(o.shape, np.array(o.size)) for o in cat.objects if "world_train" not in o.splits]
    order = [str(s) for s in rng.permutation(spec.shapes)]  # every shape once before any repeats
    out: list[ObjectSpec] = []
    while len(out) < spec.num_slots:
        shape = order[len(out) % len(order)]
        size = _sample_size(shape, spec, rng)
        if any(s == shape and np.all(np.abs(sz - np.array(size)) < spec.exclusion) for s, sz in excluded):
            continue
        obj = ObjectSpec(
            name=f"procedural_{seed}_{len(out)}", shape=shape, size=tuple(round(x, 4) for x in size),
            rgba=(0.5, 0.5, 0.5, 1.0), mass=float(round(rng.uniform(*spec.mass), 3)),
            splits=("world_train",), display_name=_PROCEDURAL_NAMES[shape], friction=1.0)
        if _graspable(obj):
            out.append(obj)
    return tuple(out)


def _graspable(obj: ObjectSpec) -> bool:
    """Whether ``check_graspable`` accepts ``obj`` (for redrawing generated objects)."""
    try:
        check_graspable(obj, obj.name)
    except ValueError:
        return False
    return True


# Catalogue splits whose object CATEGORIES the broad (world-model and critic) data may show: other
# instances of them, never the evaluated ones (see ``named_variants``).
NAMED_VARIANT_SPLITS = ("heldout_ood", "instruction_following")
VARIANT_SCALE = (0.1, 0.25)  # |scale - 1| of a variant: at least 10 % smaller or larger


def named_variants(cat: Catalogue, seed: int, splits: tuple[str, ...] = NAMED_VARIANT_SPLITS
                   ) -> tuple[ObjectSpec, ...]:
    """One other instance of every catalogue object in ``splits``, deterministic in ``seed``: the
    same category (display name, shape, visual parts, colour) uniformly scaled by ``1 +- s`` with s
    in ``VARIANT_SCALE`` (mass by the cube), redrawn until graspable. The sim stand-in for the broad
    knowledge a VLAC-like critic and a pretrained world model bring: they may have seen *a* banana,
    the policy has seen none, and nobody trains on the banana that is evaluated.

    Raises ValueError when ``splits`` selects no object or names an unknown split."""
    bad = [s for s in splits if s not in SPLITS]
    if bad:
        raise ValueError(f"named_variants: field 'splits' expected names from {list(SPLITS)}, got {bad}")
    originals = [o for o in cat.objects if set(o.splits) & set(splits)]
    if not originals:
        raise ValueError(f"named_variants: the catalogue has no object in splits {list(splits)}")
    rng = np.random.default_rng(seed)
    out = []
    for o in originals:
        for _ in range(100):
            s = float(1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(*VARIANT_SCALE))
            obj = _scaled(o, s, f"variant_{seed}_{o.name}")
            if _graspable(obj):
                out.append(obj)
                break
        else:
            raise ValueError(f"named_variants: no graspable scaled variant of {o.name!r} in 100 draws")
    return tuple(out)


def _scaled(o: ObjectSpec, s: float, name: str) -> ObjectSpec:
    """``o`` uniformly scaled by ``s`` about its centre (sizes, part sizes and offsets; mass by s**3)."""
    def sc(xs):
        return tuple(round(float(x) * s, 4) for x in xs)

    parts = tuple(dataclasses.replace(p, size=sc(p.size), pos=sc(p.pos)) for p in o.parts)
    return dataclasses.replace(o, name=name, size=sc(o.size), mass=round(o.mass * s ** 3, 4),
                               splits=("world_train",), parts=parts)
