"""Pure-JAX analytic ray-cast renderer for MJX scenes: RGB (+ depth) per named camera.

One image per view in ``RenderConfig.views`` from the kinematic state alone (``geom_xpos``,
``geom_xmat``, ``cam_xpos``, ``cam_xmat``), so it jits and vmaps together with ``mjx.forward`` /
``mjx.step``. Single instance: vmap over environments outside; views are vmapped inside.

Method, per view: one ray per pixel centre (MuJoCo camera convention: the camera looks along -z
of ``cam_xmat``, +y is image up, ``fovy`` is the vertical field of view in degrees), intersected
in closed form with every visible geom in the geom's own frame (dense pixels x geoms arrays,
geoms grouped statically by kind so each kind's code runs only on its own geoms); the nearest
hit gives depth, colour and the true surface normal. Shading: ambient + Lambert from a key light
(with an optional hard shadow ray) and a fill light, both directional; a mild checker on planes.

Supported geom types: plane (finite, or infinite along a zero half-size as MuJoCo draws it),
sphere, capsule, ellipsoid, cylinder, box; meshes are drawn as their bounding box (with a
warning). Visible geoms: ``geom_group`` in ``RenderConfig.geom_groups`` and model alpha > 0;
a geom whose *runtime* alpha (``geom_rgba`` argument) is 0 is skipped too, so tasks can hide
objects. Colours are opaque (alpha only switches a geom on or off); textures are ignored.

Shapes (jaxtyping): G = ``mj_model.ngeom``, NC = ``mj_model.ncam``, V = ``len(cfg.views)``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt8

from dreamsteer_jax.types import VIEWS

# Geom kinds: each has one intersection routine (sphere is an ellipsoid, a mesh is its box).
_KINDS = ("plane", "ellipsoid", "capsule", "cylinder", "box")
_KIND_OF_TYPE = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "ellipsoid",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
    int(mujoco.mjtGeom.mjGEOM_MESH): "box",
}
_DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)  # MuJoCo's internal default: a material wins over it
_T_MIN = 1e-4  # metres; hits closer than this along a ray are ignored
_SHADOW_BIAS = 1e-3  # metres; shadow rays start this far off the surface (no self-shadow acne)
_TINY = 1e-12


# ----------------------------------------------------------------------------- configuration


def _unit3(name: str, v) -> tuple[float, float, float]:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.linalg.norm(arr) < 1e-9:
        raise ValueError(f"RenderConfig.{name}: expected a finite non-zero 3-vector, got {v!r}")
    return tuple(float(x) for x in arr / np.linalg.norm(arr))


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """What to render and how to shade it. Light directions point from the scene towards the
    light, in the world frame (normalised on construction)."""

    height: int = 64
    width: int = 64
    views: tuple[str, ...] = VIEWS
    depth: bool = False
    geom_groups: tuple[int, ...] = (0, 1, 2)
    ambient: float = 0.35
    light_dir: tuple[float, float, float] = (0.35, -0.25, 1.0)
    light_intensity: float = 0.6
    fill_dir: tuple[float, float, float] = (-0.6, 0.5, 0.45)
    fill_intensity: float = 0.2
    shadows: bool = True
    shadow_strength: float = 0.6  # fraction of the key light a shadow removes
    checker_size: float = 0.1  # metres per plane checker square; 0 disables the checker
    checker_contrast: float = 0.12  # relative brightness difference of the squares
    background: tuple[float, float, float] = (0.62, 0.7, 0.8)

    def __post_init__(self):
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"RenderConfig.{name}: expected a positive int, got {v!r}")
        if (
            not isinstance(self.views, tuple)
            or not self.views
            or not all(isinstance(v, str) for v in self.views)
            or len(set(self.views)) != len(self.views)
        ):
            raise ValueError(
                f"RenderConfig.views: expected a non-empty tuple of distinct camera names, "
                f"got {self.views!r}"
            )
        if not isinstance(self.geom_groups, tuple) or not all(
            isinstance(g, int) and 0 <= g <= 5 for g in self.geom_groups
        ):
            raise ValueError(
                f"RenderConfig.geom_groups: expected a tuple of ints in 0..5, got {self.geom_groups!r}"
            )
        for name in ("ambient", "light_intensity", "fill_intensity", "checker_size"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"RenderConfig.{name}: expected a finite float >= 0, got {v!r}")
        for name in ("shadow_strength", "checker_contrast"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ValueError(f"RenderConfig.{name}: expected a float in [0, 1], got {v!r}")
        bg = np.asarray(self.background, dtype=np.float64)
        if bg.shape != (3,) or not np.all((bg >= 0) & (bg <= 1)):
            raise ValueError(
                f"RenderConfig.background: expected 3 floats in [0, 1], got {self.background!r}"
            )
        object.__setattr__(self, "light_dir", _unit3("light_dir", self.light_dir))
        object.__setattr__(self, "fill_dir", _unit3("fill_dir", self.fill_dir))
        object.__setattr__(self, "background", tuple(float(x) for x in bg))


PRESETS: dict[str, RenderConfig] = {
    "tiny": RenderConfig(height=32, width=32, views=("left", "wrist")),
    "sim": RenderConfig(height=64, width=64, views=VIEWS),
    "paper": RenderConfig(height=224, width=224, views=("left", "right")),
}


# ----------------------------------------------------------------------------- static tables


@dataclasses.dataclass(frozen=True)
class RenderStatic:
    """Everything about a model the renderer needs that does not change at run time.

    Hashable by value (tuples only), registered as a pytree without leaves: pass it straight to
    ``jax.jit`` / ``jax.vmap`` (``in_axes=None`` not needed) or close over it.
    Visible geoms are stored grouped by kind; ``kind_slices[k] = (kind, start, end)`` indexes
    ``geom_ids`` / ``geom_size`` / ``geom_center``.
    """

    cfg: RenderConfig
    ngeom: int
    ncam: int
    geom_ids: tuple[int, ...]  # MuJoCo ids of the visible geoms, grouped by kind
    kind_slices: tuple[tuple[str, int, int], ...]
    geom_size: tuple[tuple[float, float, float], ...]  # per visible geom, kind-specific
    geom_center: tuple[tuple[float, float, float], ...]  # local offset (mesh bounding boxes)
    geom_rgba: tuple[tuple[float, float, float, float], ...]  # [G] model colours (material-aware)
    cam_ids: tuple[int, ...]  # per view
    fovy: tuple[float, ...]  # per view, degrees
    camera_names: tuple[str, ...]  # all cameras of the model, for error messages

    @property
    def views(self) -> tuple[str, ...]:
        return self.cfg.views

    @property
    def image_shape(self) -> tuple[int, int]:
        return self.cfg.height, self.cfg.width

    def view_index(self, view: str) -> int:
        if view not in self.cfg.views:
            raise KeyError(f"view {view!r} is not rendered; RenderConfig.views = {self.cfg.views}")
        return self.cfg.views.index(view)

    def focal(self) -> np.ndarray:
        """Focal length in pixels per view, float32[V]."""
        half = np.deg2rad(np.asarray(self.fovy, dtype=np.float64)) / 2
        return (self.cfg.height / 2 / np.tan(half)).astype(np.float32)


jax.tree_util.register_static(RenderStatic)


def _effective_rgba(mj_model: mujoco.MjModel) -> np.ndarray:
    """Model colour per geom as MuJoCo draws it: geom rgba unless it is the default and the geom
    has a material, then the material's rgba. float32[G, 4]."""
    rgba = np.array(mj_model.geom_rgba, dtype=np.float32).reshape(-1, 4)
    matid = np.asarray(mj_model.geom_matid)
    is_default = np.all(np.isclose(rgba, _DEFAULT_GEOM_RGBA), axis=1)
    use_mat = (matid >= 0) & is_default
    if np.any(use_mat):
        rgba[use_mat] = np.asarray(mj_model.mat_rgba, dtype=np.float32)[matid[use_mat]]
    return rgba


def _kind_size(kind: str, gtype: int, size: np.ndarray, aabb: np.ndarray) -> tuple[tuple, tuple]:
    """(size, center) as the kind's intersection routine reads them."""
    if gtype == int(mujoco.mjtGeom.mjGEOM_MESH):
        return tuple(aabb[3:]), tuple(aabb[:3])
    if gtype == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        return (size[0],) * 3, (0.0,) * 3
    return tuple(size), (0.0,) * 3


def build_render_static(mj_model: mujoco.MjModel, cfg: RenderConfig) -> RenderStatic:
    """Static tables for ``render``: visible geoms grouped by kind, cameras of ``cfg.views``.

    Raises KeyError naming a missing camera and the available ones, ValueError for a camera
    this renderer cannot draw (orthographic, or intrinsics given by sensorsize).
    """
    if not isinstance(cfg, RenderConfig):
        raise TypeError(f"cfg: expected RenderConfig, got {type(cfg).__name__}")
    names = tuple(mj_model.camera(i).name for i in range(mj_model.ncam))
    cam_ids = []
    for view in cfg.views:
        if view not in names:
            raise KeyError(
                f"camera {view!r} (from RenderConfig.views) not found in the model; "
                f"available cameras: {names}"
            )
        cid = names.index(view)
        if int(mj_model.cam_projection[cid]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
            raise ValueError(f"camera {view!r}: only perspective cameras are supported")
        if np.any(np.asarray(mj_model.cam_sensorsize[cid]) > 0):
            raise ValueError(
                f"camera {view!r}: sensorsize/intrinsic cameras are not supported, use fovy"
            )
        cam_ids.append(cid)

    gtype = np.asarray(mj_model.geom_type)
    rgba = _effective_rgba(mj_model)
    visible = np.isin(np.asarray(mj_model.geom_group), cfg.geom_groups) & (rgba[:, 3] > 0)
    ids, sizes, centers, slices = [], [], [], []
    for kind in _KINDS:
        start = len(ids)
        for g in np.flatnonzero(visible):
            t = int(gtype[g])
            if _KIND_OF_TYPE.get(t) != kind:
                continue
            s, c = _kind_size(kind, t, mj_model.geom_size[g], mj_model.geom_aabb[g])
            ids.append(int(g))
            sizes.append(tuple(float(x) for x in s))
            centers.append(tuple(float(x) for x in c))
        if len(ids) > start:
            slices.append((kind, start, len(ids)))
    skipped = sorted({int(gtype[g]) for g in np.flatnonzero(visible)} - set(_KIND_OF_TYPE))
    if skipped:
        warnings.warn(f"render: geom types {skipped} are not supported and will not be drawn")
    if np.any(gtype[visible] == int(mujoco.mjtGeom.mjGEOM_MESH)):
        warnings.warn("render: mesh geoms are drawn as their bounding boxes")
    if not ids:
        raise ValueError(
            f"no visible geoms: none has geom_group in {cfg.geom_groups} and rgba alpha > 0"
        )
    return RenderStatic(
        cfg=cfg,
        ngeom=int(mj_model.ngeom),
        ncam=int(mj_model.ncam),
        geom_ids=tuple(ids),
        kind_slices=tuple(slices),
        geom_size=tuple(sizes),
        geom_center=tuple(centers),
        geom_rgba=tuple(tuple(float(x) for x in row) for row in rgba),
        cam_ids=tuple(cam_ids),
        fovy=tuple(float(mj_model.cam_fovy[c]) for c in cam_ids),
        camera_names=names,
    )


# ----------------------------------------------------------------------------- intersections
# Layout: component first, geoms next, rays last (long, contiguous: vectorises well on CPU).
# Each routine: o [3, n, R|1] ray origins and d [3, n, R|1] unit directions in the geom frames,
# size [3, n, 1] -> t [n, R], the nearest hit distance > _T_MIN, +inf on a miss.


def _nearest_root(a, b, c):
    """Smallest root > _T_MIN of a t^2 + 2 b t + c = 0 (a >= 0), else +inf."""
    disc = b * b - a * c
    ok = (disc >= 0) & (a > _TINY)
    s = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / jnp.where(ok, a, 1.0)
    t0, t1 = (-b - s) * inv_a, (-b + s) * inv_a
    t = jnp.where(t0 > _T_MIN, t0, t1)
    return jnp.where(ok & (t > _T_MIN), t, jnp.inf)


def _safe(x):
    """x with |x| >= _TINY (a +0 direction then puts box slabs and plane hits at infinity)."""
    return jnp.where(jnp.abs(x) > _TINY, x, _TINY)


def _hit_plane(o, d, size):
    t = -o[2] / _safe(d[2])
    # A zero half-size means infinite along that axis, as MuJoCo draws planes.
    inside = [(jnp.abs(o[k] + t * d[k]) <= size[k]) | (size[k] <= 0) for k in (0, 1)]
    return jnp.where(inside[0] & inside[1] & (t > _T_MIN), t, jnp.inf)


def _hit_ellipsoid(o, d, size):
    os, ds = o / size, d / size
    return _nearest_root(jnp.sum(ds * ds, 0), jnp.sum(os * ds, 0), jnp.sum(os * os, 0) - 1.0)


def _hit_tube(o, d, radius, half_len):
    """Side of a z-aligned cylinder of finite length (no caps)."""
    a = d[0] ** 2 + d[1] ** 2
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] ** 2 + o[1] ** 2 - radius**2
    t = _nearest_root(a, b, c)
    z = o[2] + jnp.where(jnp.isfinite(t), t, 0.0) * d[2]
    return jnp.where(jnp.abs(z) <= half_len, t, jnp.inf)


def _hit_capsule(o, d, size):
    r, hl = size[0], size[1]
    t = _hit_tube(o, d, r, hl)
    od, oo = jnp.sum(o * d, 0), jnp.sum(o * o, 0)
    for sign in (-1.0, 1.0):  # end spheres at z = sign * hl: shift o by -sign * hl along z
        b = od - sign * hl * d[2]
        c = oo - 2.0 * sign * hl * o[2] + hl * hl - r * r
        t = jnp.minimum(t, _nearest_root(1.0, b, c))  # |d| = 1: rotations keep lengths
    return t


def _hit_cylinder(o, d, size):
    r, hl = size[0], size[1]
    t = _hit_tube(o, d, r, hl)
    inv_dz = 1.0 / _safe(d[2])
    for sign in (-1.0, 1.0):
        tc = (sign * hl - o[2]) * inv_dz
        rho2 = (o[0] + tc * d[0]) ** 2 + (o[1] + tc * d[1]) ** 2
        t = jnp.minimum(t, jnp.where((rho2 <= r * r) & (tc > _T_MIN), tc, jnp.inf))
    return t


def _hit_box(o, d, size):
    inv = 1.0 / _safe(d)
    t1, t2 = (-size - o) * inv, (size - o) * inv
    t_near = jnp.max(jnp.minimum(t1, t2), 0)
    t_far = jnp.min(jnp.maximum(t1, t2), 0)
    t = jnp.where(t_near > _T_MIN, t_near, t_far)
    return jnp.where((t_far >= t_near) & (t > _T_MIN), t, jnp.inf)


_HIT = {
    "plane": _hit_plane,
    "ellipsoid": _hit_ellipsoid,
    "capsule": _hit_capsule,
    "cylinder": _hit_cylinder,
    "box": _hit_box,
}


def _local_normal(kind: str, p, size):
    """Outward normal (unnormalised) at local surface point p [..., 3]; size [..., 3]."""
    if kind == "plane":
        return jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), p.shape)
    if kind == "ellipsoid":
        return p / (size * size)
    if kind == "capsule":
        return p.at[..., 2].add(-jnp.clip(p[..., 2], -size[..., 1], size[..., 1]))
    if kind == "cylinder":
        rho = jnp.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
        on_cap = (jnp.abs(p[..., 2]) - size[..., 1]) > (rho - size[..., 0])
        side = p.at[..., 2].set(0.0)
        cap = jnp.zeros_like(p).at[..., 2].set(jnp.sign(p[..., 2]))
        return jnp.where(on_cap[..., None], cap, side)
    if kind == "box":
        face = jax.nn.one_hot(jnp.argmax(jnp.abs(p) - size, -1), 3, dtype=p.dtype)
        return face * jnp.sign(p)
    raise AssertionError(kind)


# ----------------------------------------------------------------------------- tracing


class _Geoms(NamedTuple):
    """Visible geoms (grouped by kind) at one state; N = len(static.geom_ids)."""

    pos: Float[Array, "N 3"]
    mat: Float[Array, "N 3 3"]  # local -> world
    center: Float[Array, "N 3"]
    size: Float[Array, "N 3"]
    rgb: Float[Array, "N 3"]
    on: Bool[Array, "N"]  # runtime alpha > 0


def _check(name: str, x, shape: tuple[int, ...]):
    if not hasattr(x, "shape") or tuple(x.shape) != shape:
        got = tuple(x.shape) if hasattr(x, "shape") else type(x).__name__
        raise ValueError(f"{name}: expected shape {shape}, got {got}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise TypeError(f"{name}: expected a float array, got dtype {x.dtype}")


def _gather_geoms(static: RenderStatic, geom_xpos, geom_xmat, geom_rgba) -> _Geoms:
    g = static.ngeom
    _check("geom_xpos", geom_xpos, (g, 3))
    _check("geom_xmat", geom_xmat, (g, 3, 3))
    _check("geom_rgba", geom_rgba, (g, 4))
    ids = np.asarray(static.geom_ids)
    rgba = jnp.asarray(geom_rgba, jnp.float32)[ids]
    return _Geoms(
        pos=jnp.asarray(geom_xpos, jnp.float32)[ids],
        mat=jnp.asarray(geom_xmat, jnp.float32)[ids],
        center=jnp.asarray(static.geom_center, jnp.float32),
        size=jnp.asarray(static.geom_size, jnp.float32),
        rgb=jnp.clip(rgba[:, :3], 0.0, 1.0),
        on=rgba[:, 3] > 0,
    )


def _rotate_in(geoms: _Geoms, v):
    """World vectors [R,3] in every geom's frame, [3, N, R]."""
    return jnp.einsum("rj,nji->inr", v, geoms.mat)


def _to_local(geoms: _Geoms, points):
    """World points [R,3] in every geom's frame, [3, N, R]."""
    offset = jnp.einsum("nji,nj->in", geoms.mat, geoms.pos) + geoms.center.T
    return _rotate_in(geoms, points) - offset[:, :, None]


def _kind_hits(static: RenderStatic, geoms: _Geoms, o_loc, d_loc):
    """Per kind: (first geom index, t [n_kind, R]) for rays in the geom frames (broadcast)."""
    size = geoms.size.T[:, :, None]
    for kind, s, e in static.kind_slices:
        t = _HIT[kind](o_loc[:, s:e], d_loc[:, s:e], size[:, s:e])
        yield s, jnp.where(geoms.on[s:e, None], t, jnp.inf)


def _nearest_hit(static: RenderStatic, geoms: _Geoms, o_loc, d_loc):
    """(t [R], geom index [R]) of the nearest hit; t = +inf on a miss."""
    best_t = best_i = None
    for s, t in _kind_hits(static, geoms, o_loc, d_loc):
        t_k, i_k = jnp.min(t, 0), jnp.argmin(t, 0) + s
        if best_t is None:
            best_t, best_i = t_k, i_k
        else:
            closer = t_k < best_t
            best_t, best_i = jnp.where(closer, t_k, best_t), jnp.where(closer, i_k, best_i)
    return best_t, best_i


def _pixel_dirs(static: RenderStatic, cam_mat, focal):
    """Unit world directions through the pixel centres of one view, [h*w, 3] (row-major)."""
    h, w = static.image_shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x = (cols.ravel() + 0.5 - w / 2).astype(np.float32)
    y = (h / 2 - rows.ravel() - 0.5).astype(np.float32)
    d_cam = jnp.stack([x / focal, y / focal, -jnp.ones_like(x)], -1)
    d_cam = d_cam / jnp.linalg.norm(d_cam, axis=-1, keepdims=True)
    return d_cam @ cam_mat.T


def _primary(static: RenderStatic, geoms: _Geoms, cam_pos, cam_mat, focal):
    """Nearest hit of every pixel ray of one view: (dirs [R,3], t [R], index into geoms [R])."""
    dirs = _pixel_dirs(static, cam_mat, focal)
    t, idx = _nearest_hit(static, geoms, _to_local(geoms, cam_pos[None]), _rotate_in(geoms, dirs))
    return dirs, t, idx


def _surface(static: RenderStatic, geoms: _Geoms, idx, point):
    """World normals [R,3] (unit) and local points [R,3] at world hit points of geoms idx [R]."""
    mat = geoms.mat[idx]
    p_loc = jnp.einsum("rji,rj->ri", mat, point - geoms.pos[idx]) - geoms.center[idx]
    size = geoms.size[idx]
    n_loc = jnp.zeros_like(p_loc)
    for kind, s, e in static.kind_slices:
        mine = ((idx >= s) & (idx < e))[:, None]
        n_loc = jnp.where(mine, _local_normal(kind, p_loc, size), n_loc)
    n = jnp.einsum("rij,rj->ri", mat, n_loc)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _TINY), p_loc


def _in_shadow(static: RenderStatic, geoms: _Geoms, points, light_dir):
    """bool [R]: the ray from each point towards the (directional) light hits a geom."""
    o_loc, d_loc = _to_local(geoms, points), _rotate_in(geoms, light_dir[None])
    hits = [jnp.any(jnp.isfinite(t), 0) for _, t in _kind_hits(static, geoms, o_loc, d_loc)]
    return functools.reduce(jnp.logical_or, hits)


def _plane_mask(static: RenderStatic, idx):
    is_plane = np.zeros(len(static.geom_ids), bool)
    for kind, s, e in static.kind_slices:
        is_plane[s:e] = kind == "plane"
    return jnp.asarray(is_plane)[idx]


def _shade_view(static: RenderStatic, geoms: _Geoms, cam_pos, cam_mat, focal):
    """One view: (rgb float32 [R,3] in [0,1], depth float32 [R], 0 where nothing is hit)."""
    cfg = static.cfg
    dirs, t, idx = _primary(static, geoms, cam_pos, cam_mat, focal)
    hit = jnp.isfinite(t)
    t_safe = jnp.where(hit, t, 0.0)
    point = cam_pos + t_safe[:, None] * dirs
    normal, p_loc = _surface(static, geoms, idx, point)
    normal = jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)  # face the eye
    key_dir = jnp.asarray(cfg.light_dir, jnp.float32)
    key = jnp.maximum(normal @ key_dir, 0.0)
    if cfg.shadows:
        shadow = _in_shadow(static, geoms, point + _SHADOW_BIAS * normal, key_dir)
        key = key * jnp.where(shadow, 1.0 - cfg.shadow_strength, 1.0)
    fill = jnp.maximum(normal @ jnp.asarray(cfg.fill_dir, jnp.float32), 0.0)
    light = cfg.ambient + cfg.light_intensity * key + cfg.fill_intensity * fill
    albedo = geoms.rgb[idx]
    if cfg.checker_size > 0 and cfg.checker_contrast > 0:
        cells = jnp.floor(p_loc[:, :2] / cfg.checker_size).astype(jnp.int32)
        odd = (jnp.sum(cells, -1) % 2).astype(jnp.float32)
        # Fade the squares out where a pixel covers more than ~1/4 of one (no far-field moire).
        footprint = t_safe / (focal * jnp.maximum(-jnp.sum(normal * dirs, -1), 0.05))
        fade = jnp.clip(2.0 - 4.0 * footprint / cfg.checker_size, 0.0, 1.0)
        tint = 1.0 + cfg.checker_contrast * fade * (odd - 0.5)
        albedo = albedo * jnp.where(_plane_mask(static, idx), tint, 1.0)[:, None]
    rgb = jnp.where(hit[:, None], albedo * light[:, None], jnp.asarray(cfg.background, jnp.float32))
    return jnp.clip(rgb, 0.0, 1.0), t_safe


def _cameras(static: RenderStatic, cam_xpos, cam_xmat):
    _check("cam_xpos", cam_xpos, (static.ncam, 3))
    _check("cam_xmat", cam_xmat, (static.ncam, 3, 3))
    ids = np.asarray(static.cam_ids)
    return (
        jnp.asarray(cam_xpos, jnp.float32)[ids],
        jnp.asarray(cam_xmat, jnp.float32)[ids],
        jnp.asarray(static.focal()),
    )


# ----------------------------------------------------------------------------- public API


def render(
    static: RenderStatic,
    geom_xpos: Float[Array, "G 3"],
    geom_xmat: Float[Array, "G 3 3"],
    geom_rgba: Float[Array, "G 4"],
    cam_xpos: Float[Array, "NC 3"],
    cam_xmat: Float[Array, "NC 3 3"],
) -> tuple[UInt8[Array, "V h w 3"], Float[Array, "V h w"] | None]:
    """Images of ``static.views`` for one state: ``(rgb uint8[V,h,w,3], depth)``.

    ``depth`` is float32[V,h,w], metres along each pixel's ray, 0 where nothing is hit; it is
    None unless ``RenderConfig.depth``. Bad shapes raise ValueError (at trace time).
    """
    geoms = _gather_geoms(static, geom_xpos, geom_xmat, geom_rgba)
    cam_pos, cam_mat, focal = _cameras(static, cam_xpos, cam_xmat)
    rgb, depth = jax.vmap(lambda p, m, f: _shade_view(static, geoms, p, m, f))(
        cam_pos, cam_mat, focal
    )
    v, (h, w) = len(static.views), static.image_shape
    rgb = jnp.round(rgb * 255.0).astype(jnp.uint8).reshape(v, h, w, 3)
    chex.assert_shape(rgb, (v, h, w, 3))
    return rgb, (depth.reshape(v, h, w) if static.cfg.depth else None)


def segmentation(
    static: RenderStatic,
    geom_xpos: Float[Array, "G 3"],
    geom_xmat: Float[Array, "G 3 3"],
    geom_rgba: Float[Array, "G 4"],
    cam_xpos: Float[Array, "NC 3"],
    cam_xmat: Float[Array, "NC 3 3"],
) -> Int[Array, "V h w"]:
    """MuJoCo geom id seen at each pixel of each view, -1 where nothing is hit (int32[V,h,w])."""
    geoms = _gather_geoms(static, geom_xpos, geom_xmat, geom_rgba)
    cam_pos, cam_mat, focal = _cameras(static, cam_xpos, cam_xmat)
    _, t, idx = jax.vmap(lambda p, m, f: _primary(static, geoms, p, m, f))(cam_pos, cam_mat, focal)
    ids = jnp.where(jnp.isfinite(t), jnp.asarray(static.geom_ids, jnp.int32)[idx], -1)
    return ids.reshape(len(static.views), *static.image_shape)


def _data_arrays(static: RenderStatic, data, geom_rgba):
    """Renderer inputs from an ``mjx.Data`` (or a ``mujoco.MjData``, whose matrices are flat)."""
    rgba = jnp.asarray(static.geom_rgba, jnp.float32) if geom_rgba is None else geom_rgba
    return (
        jnp.reshape(jnp.asarray(data.geom_xpos), (static.ngeom, 3)),
        jnp.reshape(jnp.asarray(data.geom_xmat), (static.ngeom, 3, 3)),
        rgba,
        jnp.reshape(jnp.asarray(data.cam_xpos), (static.ncam, 3)),
        jnp.reshape(jnp.asarray(data.cam_xmat), (static.ncam, 3, 3)),
    )


def render_data(static: RenderStatic, data, geom_rgba: Float[Array, "G 4"] | None = None):
    """``render`` with the poses read from ``data`` (after ``mjx.forward``/``mjx.step``, which
    fill ``cam_xpos``/``cam_xmat`` for moving cameras too); colours default to the model's."""
    return render(static, *_data_arrays(static, data, geom_rgba))


def segmentation_data(static: RenderStatic, data, geom_rgba: Float[Array, "G 4"] | None = None):
    """``segmentation`` with the poses read from ``data``."""
    return segmentation(static, *_data_arrays(static, data, geom_rgba))


def project(
    static: RenderStatic,
    cam_xpos: Float[Array, "NC 3"],
    cam_xmat: Float[Array, "NC 3 3"],
    view: str,
    points: Float[Array, "N 3"],
) -> tuple[Float[Array, "N 2"], Bool[Array, "N"]]:
    """Pixel coordinates ``(row, col)`` of world points in ``view`` and whether each is in front
    of the camera. Integer coordinates are pixel centres: ``round(pixels)`` indexes the image
    (points outside ``[0, h) x [0, w)`` fall off it). Behind-camera points get finite garbage.
    """
    v = static.view_index(view)
    cam_pos, cam_mat, focal = _cameras(static, cam_xpos, cam_xmat)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {tuple(points.shape)}")
    p_cam = (jnp.asarray(points, jnp.float32) - cam_pos[v]) @ cam_mat[v]
    ahead = -p_cam[:, 2]
    in_front = ahead > _T_MIN
    scale = focal[v] / jnp.where(in_front, ahead, 1.0)
    h, w = static.image_shape
    row = h / 2 - 0.5 - p_cam[:, 1] * scale
    col = w / 2 - 0.5 + p_cam[:, 0] * scale
    return jnp.stack([row, col], -1), in_front
