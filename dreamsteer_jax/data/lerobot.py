"""LeRobot-style trajectory folders -> our sharded training format (``data.shards``).

Source layout (LeRobot dataset format v2.0 / v2.1)::

    ROOT/meta/info.json        codebase_version, fps, chunks_size, data_path, video_path, features
    ROOT/meta/episodes.jsonl   one {"episode_index", "tasks": [...], "length"} per line
    ROOT/meta/tasks.jsonl      one {"task_index", "task"} per line
    ROOT/data/chunk-000/episode_000000.parquet   one row per frame (needs ``pyarrow``)
    ROOT/videos/chunk-000/<image key>/episode_000000.mp4   for ``"dtype": "video"`` features

Also read: the same layout with ``.npz`` episode tables (``data_path`` ending in ``.npz``: one
array per column, images as uint8 [L, h, w, 3]), which needs no extra package; and any other
source (RLDS, HDF5, your own logs) through ``convert_episodes``, which takes an iterable of
``SourceEpisode`` (per-step arrays in our field names; anything may be missing). v3.0 datasets
(many episodes per file) are refused with a message.

``FieldMap`` says where our fields come from (source key + slice). What the source lacks is
filled with these documented defaults (each default used is listed in the manifest's
``config.defaults``):

| field | from the source | default when absent |
| --- | --- | --- |
| images[view] | ``views[view]`` image key, centre-cropped to a square and resized | zeros, view_mask False |
| joint_pos | ``joint_pos`` (7) | zeros |
| ee_pos, ee_quat | ``ee_pos`` (3), ``ee_quat`` (4, ``quat_order``) | Panda FK of joint_pos (``fk=True``), else zeros / (1, 0, 0, 0) |
| gripper_width | ``gripper``: closure in [0, 1] (``gripper_kind="closure"``) -> ``open_width * (1 - c)``, or a width in m | ``open_width`` (open) |
| gripper command | ``gripper_command`` in [0, 1] | the closure at t+1 (last step: at t) |
| actions | ``actions``: Cartesian deltas already in our convention (7) | (ee_pos[t+1] - ee_pos[t], rotvec(q[t+1] q[t]^-1), command[t]), clipped to the contract's bounds; last step zeros |
| joint_targets | ``joint_targets`` (7 or 8) | [joint_pos[t+1], command[t]] (last step: joint_pos[t]) |
| progress | ``progress`` | t / (L - 1) (demonstrations progress steadily) |
| success | ``success`` (per step) | True at the last step of a successful episode |
| episode_success | episodes.jsonl ``success`` | ``assume_success`` (True: demonstrations) |
| instruction | the episode's task text | "" |
| object_id | ``object_ids(episode_index, meta)`` | -1 (not in our catalogue) |
| kind | ``kind`` | "noisy_expert" (the behaviour-cloning data ``dreamsteer train policy`` selects) |

Frames are subsampled to the contract's 10 Hz control rate (``target_hz``; stride =
round(fps / target_hz)); source-given ``actions`` are only accepted at stride 1 (deltas at
another rate would be wrong). Everything derived (actions, targets) is computed after
subsampling, so it describes one 10 Hz control step.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dreamsteer_jax.data.shards import ShardWriter
from dreamsteer_jax.manifests import read_json
from dreamsteer_jax.types import VIEWS

Source = tuple[str, int, int] | tuple[str] | str
"""A source column: ``"key"`` (all of it) or ``("key", start, stop)`` (a slice of its last axis)."""

OPEN_WIDTH = 0.08  # the Panda's fully open finger gap (m), as the simulator
MAX_TRANS, MAX_ROT = 0.05, 0.25  # action bounds per control step (docs/contracts.md)
SUPPORTED_VERSIONS = ("v2.0", "v2.1")
SOURCE_FIELDS = ("joint_pos", "gripper", "gripper_command", "ee_pos", "ee_quat", "actions", "joint_targets",
                 "progress", "success")


@dataclasses.dataclass(frozen=True)
class FieldMap:
    """Where each of our fields comes from in the source (see the module table). Defaults fit a
    Franka dataset whose ``observation.state`` is 7 joint positions then the gripper closure."""

    views: Mapping[str, str] = dataclasses.field(default_factory=dict)  # our view -> image key
    joint_pos: Source | None = ("observation.state", 0, 7)
    gripper: Source | None = ("observation.state", 7, 8)
    gripper_kind: Literal["closure", "width"] = "closure"
    gripper_command: Source | None = None
    ee_pos: Source | None = None
    ee_quat: Source | None = None
    quat_order: Literal["wxyz", "xyzw"] = "wxyz"
    actions: Source | None = None
    joint_targets: Source | None = None
    progress: Source | None = None
    success: Source | None = None

    def __post_init__(self):
        bad = sorted(set(self.views) - set(VIEWS))
        if bad:
            raise KeyError(f"FieldMap.views: unknown view(s) {bad}; our views are {list(VIEWS)}")
        if self.gripper_kind not in ("closure", "width"):
            raise ValueError(f"FieldMap.gripper_kind: expected 'closure' or 'width', got {self.gripper_kind!r}")
        if self.quat_order not in ("wxyz", "xyzw"):
            raise ValueError(f"FieldMap.quat_order: expected 'wxyz' or 'xyzw', got {self.quat_order!r}")

    def sources(self) -> dict[str, Source]:
        out = {f: getattr(self, f) for f in SOURCE_FIELDS}
        return {k: v for k, v in out.items() if v is not None}


def parse_source(spec: str) -> Source:
    """``"key"`` or ``"key:start:stop"`` (the CLI's spelling) -> a ``Source``."""
    parts = spec.rsplit(":", 2)
    if len(parts) == 3 and all(p.lstrip("-").isdigit() for p in parts[1:]):
        return (parts[0], int(parts[1]), int(parts[2]))
    return spec


@dataclasses.dataclass
class SourceEpisode:
    """One episode in our field names, before defaults (the input of ``convert_episodes``).

    ``images``: {view: uint8 [L, h, w, 3]} (any size; made square and resized); ``fields``:
    {joint_pos [L, 7], gripper [L, 1] (as ``gripper_kind``), gripper_command [L, 1],
    ee_pos [L, 3], ee_quat [L, 4] (w, x, y, z), actions [L, 7], joint_targets [L, 7 | 8],
    progress [L], success [L]}, each optional; ``fps`` the frame rate.
    """

    images: dict[str, np.ndarray]
    fields: dict[str, np.ndarray]
    instruction: str = ""
    fps: float = 10.0
    success: bool | None = None
    object_id: int = -1
    object: str = ""
    meta: dict = dataclasses.field(default_factory=dict)

    def check(self) -> None:
        """Raises for unknown view or field names (typos would otherwise fall back to defaults)."""
        where = f"episode {self.meta.get('episode_index', '?')}"
        bad = sorted(set(self.images) - set(VIEWS))
        if bad:
            raise KeyError(f"{where}: unknown view(s) {bad}; our views are {list(VIEWS)}")
        bad = sorted(set(self.fields) - set(SOURCE_FIELDS))
        if bad:
            raise KeyError(f"{where}: unknown field(s) {bad}; known: {list(SOURCE_FIELDS)}")
        if not self.images and not self.fields:
            raise ValueError(f"{where}: no images and no fields")

    @property
    def length(self) -> int:
        lengths = {len(v) for v in (*self.images.values(), *self.fields.values())}
        if len(lengths) != 1:
            raise ValueError(
                f"episode {self.meta.get('episode_index', '?')}: fields have different lengths "
                f"{ {k: len(v) for k, v in {**self.images, **self.fields}.items()} }"
            )
        return lengths.pop()


# --------------------------------------------------------------------------------- rotations


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(n, w)
    scale = np.where(n < 1e-9, 2.0 / np.maximum(w, 1e-9), angle / np.maximum(n, 1e-12))
    return v * scale[..., None]


def rotation_deltas(quat: np.ndarray) -> np.ndarray:
    """[L, 4] (w, x, y, z) -> [L-1, 3] world-frame rotation vectors of q[t+1] q[t]^-1 (the
    action convention: the env applies ``rotvec_to_quat(a) * q``)."""
    conj = quat[:-1] * np.array([1.0, -1.0, -1.0, -1.0])
    return _quat_to_rotvec(_quat_mul(quat[1:], conj))


def panda_fk(joint_pos: np.ndarray, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(ee_pos [L, 3], ee_quat [L, 4] w-first) of the simulator's Panda for joints [L, 7]; runs a
    jitted FK on fixed-size chunks (one compilation whatever the episode lengths)."""
    import jax
    import jax.numpy as jnp

    from dreamsteer_jax.sim import kinematics as kin

    fn = _FK_CACHE.get(chunk)
    if fn is None:
        fn = jax.jit(jax.vmap(lambda q: (lambda p, r: (p, kin.mat_to_quat(r)))(*kin.fk(q))))
        _FK_CACHE[chunk] = fn
    q = np.asarray(joint_pos, np.float32)
    pos, quat = [], []
    for s in range(0, len(q), chunk):
        part = q[s : s + chunk]
        pad = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), axis=0)]) if len(part) < chunk else part
        p, r = jax.device_get(fn(jnp.asarray(pad)))
        pos.append(p[: len(part)])
        quat.append(r[: len(part)])
    return np.concatenate(pos), np.concatenate(quat)


_FK_CACHE: dict[int, Any] = {}


# ---------------------------------------------------------------------------- the conversion


def _square_resize(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 [L, h, w, 3] -> [L, size, size, 3]: centre crop to a square, then PIL bilinear."""
    from PIL import Image

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"images: expected [L, h, w, 3], got {frames.shape}")
    if frames.dtype != np.uint8:
        raise TypeError(f"images: expected uint8, got {frames.dtype}")
    _, h, w, _ = frames.shape
    s = min(h, w)
    top, left = (h - s) // 2, (w - s) // 2
    frames = frames[:, top : top + s, left : left + s]
    if s == size:
        return np.ascontiguousarray(frames)
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in frames])


def episode_arrays(
    ep: SourceEpisode,
    image_size: int,
    *,
    target_hz: float | None = 10.0,
    gripper_kind: Literal["closure", "width"] = "closure",
    open_width: float = OPEN_WIDTH,
    fk: bool = True,
    clip_actions: bool = True,
    assume_success: bool = True,
    defaults: set | None = None,
) -> dict[str, np.ndarray]:
    """One ``SourceEpisode`` -> per-step arrays of our format ([L', ...], after subsampling),
    with the documented defaults for what is missing. ``defaults`` collects the names of the
    fields that were defaulted."""
    used = defaults if defaults is not None else set()
    ep.check()
    length = ep.length
    stride = 1
    if target_hz is not None and ep.fps > target_hz:
        stride = max(1, round(ep.fps / target_hz))
        if abs(ep.fps / stride - target_hz) > 0.1 * target_hz:
            warnings.warn(f"source fps {ep.fps} is not a multiple of {target_hz} Hz: using stride {stride} "
                          f"({ep.fps / stride:.2f} Hz)", stacklevel=2)
    elif target_hz is not None and ep.fps < target_hz:
        warnings.warn(f"source fps {ep.fps} is below {target_hz} Hz: frames kept as they are", stacklevel=2)
    if stride != 1 and "actions" in ep.fields:
        raise ValueError(
            f"episode {ep.meta.get('episode_index', '?')}: source actions are per source frame ({ep.fps} Hz) but "
            f"frames are subsampled by {stride} to {target_hz} Hz; drop FieldMap.actions (they are then derived "
            "from the end-effector poses) or pass target_hz=None"
        )
    idx = np.arange(0, length, stride)
    n = len(idx)
    f = {k: np.asarray(v)[idx] for k, v in ep.fields.items()}

    def field(name, width):
        if name not in f:
            return None
        a = np.asarray(f[name], np.float64).reshape(n, -1)
        if a.shape[1] != width:
            raise ValueError(f"episode {ep.meta.get('episode_index', '?')}: field '{name}': expected width {width}, got {a.shape[1]}")
        return a

    out: dict[str, np.ndarray] = {}
    images = np.zeros((n, len(VIEWS), image_size, image_size, 3), np.uint8)
    mask = np.zeros((n, len(VIEWS)), bool)
    for v, name in enumerate(VIEWS):
        if name in ep.images:
            images[:, v] = _square_resize(np.asarray(ep.images[name])[idx], image_size)
            mask[:, v] = True
        else:
            used.add(f"images.{name}")
    out["images"], out["view_mask"] = images, mask

    q = field("joint_pos", 7)
    if q is None:
        used.add("joint_pos")
        q = np.zeros((n, 7))
    g = field("gripper", 1)
    if g is None:
        used.add("gripper_width")
        closure, width = np.zeros((n, 1)), np.full((n, 1), open_width)
    elif gripper_kind == "closure":
        closure = np.clip(g, 0.0, 1.0)
        width = open_width * (1.0 - closure)
    else:
        width = g
        closure = np.clip(1.0 - g / open_width, 0.0, 1.0)
    pos, quat = field("ee_pos", 3), field("ee_quat", 4)
    if (pos is None or quat is None) and fk and "joint_pos" in f:
        fk_pos, fk_quat = panda_fk(q)
        pos = fk_pos.astype(np.float64) if pos is None else pos
        quat = fk_quat.astype(np.float64) if quat is None else quat
        used.add("ee_pose (panda fk)")
    if pos is None:
        used.add("ee_pos")
        pos = np.zeros((n, 3))
    if quat is None:
        used.add("ee_quat")
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    quat = quat / np.maximum(np.linalg.norm(quat, axis=-1, keepdims=True), 1e-12)

    cmd = field("gripper_command", 1)
    if cmd is None:
        used.add("gripper_command")
        cmd = np.concatenate([closure[1:], closure[-1:]], axis=0)
    cmd = np.clip(cmd, 0.0, 1.0)

    act = field("actions", 7)
    if act is None:
        used.add("actions (from ee poses)")
        act = np.zeros((n, 7))
        if n > 1:
            act[:-1, :3] = pos[1:] - pos[:-1]
            act[:-1, 3:6] = rotation_deltas(quat)
            act[:-1, 6] = cmd[:-1, 0]
    act = act.copy()
    act[-1] = 0.0  # the contract: the last step of an episode executes nothing
    if clip_actions:
        act[:, :3] = np.clip(act[:, :3], -MAX_TRANS, MAX_TRANS)
        act[:, 3:6] = np.clip(act[:, 3:6], -MAX_ROT, MAX_ROT)
        act[:, 6] = np.clip(act[:, 6], 0.0, 1.0)

    if "joint_targets" in f:
        jt = np.asarray(f["joint_targets"], np.float64).reshape(n, -1)
        if jt.shape[1] == 7:
            jt = np.concatenate([jt, cmd], axis=1)
        elif jt.shape[1] != 8:
            raise ValueError(f"episode {ep.meta.get('episode_index', '?')}: field 'joint_targets': expected width 7 or 8, got {jt.shape[1]}")
    else:
        used.add("joint_targets")
        jt = np.concatenate([np.concatenate([q[1:], q[-1:]], axis=0), cmd], axis=1)

    prog = f.get("progress")
    if prog is None:
        used.add("progress")
        prog = np.arange(n) / max(n - 1, 1)
    ep_success = ep.success if ep.success is not None else assume_success
    if ep.success is None:
        used.add("episode_success")
    succ = f.get("success")
    if succ is None:
        used.add("success")
        succ = np.zeros(n, bool)
        succ[-1] = bool(ep_success)

    out.update(
        joint_pos=q.astype(np.float32), ee_pos=pos.astype(np.float32), ee_quat=quat.astype(np.float32),
        gripper_width=width.astype(np.float32), actions=act.astype(np.float32), joint_targets=jt.astype(np.float32),
        progress=np.clip(np.asarray(prog, np.float32).reshape(n), 0.0, 1.0), success=np.asarray(succ, bool).reshape(n),
        valid=np.ones(n, bool),
    )
    for k, a in out.items():
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise ValueError(f"episode {ep.meta.get('episode_index', '?')}: field '{k}' has non-finite values")
    out["episode_success"] = np.asarray(bool(ep_success))
    return out


def _pad(a: np.ndarray, t: int) -> np.ndarray:
    """Edge-pads the time axis to ``t`` (as the loader pads windows: the robot stays put)."""
    if len(a) == t:
        return a
    return np.concatenate([a, np.repeat(a[-1:], t - len(a), axis=0)], axis=0)


def convert_episodes(
    episodes: Iterable[SourceEpisode],
    out: str | os.PathLike,
    image_size: int = 32,
    *,
    shard_episodes: int = 64,
    kind: str = "noisy_expert",
    task: str = "imported",
    config: Mapping[str, Any] | None = None,
    progress: bool = False,
    **episode_kw,
) -> dict:
    """Writes ``episodes`` as a dataset folder ``out`` (``data.shards`` format, readable by
    ``data.loader.WindowLoader``); returns the manifest. ``episode_kw`` go to ``episode_arrays``
    (target_hz, gripper_kind, open_width, fk, clip_actions, assume_success)."""
    if shard_episodes < 1:
        raise ValueError(f"convert_episodes: shard_episodes must be >= 1, got {shard_episodes}")
    if (Path(out) / "manifest.json").exists():
        raise FileExistsError(f"convert_episodes: {str(out)!r} already holds a dataset (manifest.json); "
                              "choose a new folder or delete it first")
    defaults: set[str] = set()
    hz = episode_kw.get("target_hz", 10.0)
    writer = ShardWriter(out, config={"source": "import", **dict(config or {}), "image_size": image_size,
                                      "control_dt": 1.0 / hz if hz else None, "kind": kind})
    pending: list[tuple[dict, dict]] = []
    count = 0

    def flush():
        if not pending:
            return
        t = max(len(a["valid"]) for a, _ in pending)
        arrays = {}
        for k in pending[0][0]:
            if k == "episode_success":
                continue
            padded = [_pad(a[k], t) for a, _ in pending]
            if k == "valid":
                padded = [np.arange(t) < len(a["valid"]) for a, _ in pending]
            arrays[k] = np.stack(padded)
        arrays["episode_success"] = np.stack([a["episode_success"] for a, _ in pending]).astype(bool)
        arrays["object_id"] = np.asarray([m.pop("_object_id") for _, m in pending], np.int32)
        writer.config["defaults"] = sorted(defaults)
        writer.add(arrays, [m for _, m in pending])
        pending.clear()

    it = episodes
    if progress:
        from tqdm import tqdm

        it = tqdm(episodes, desc="import")
    for ep in it:
        arrays = episode_arrays(ep, image_size, defaults=defaults, **episode_kw)
        meta = {"instruction": ep.instruction, "task": task, "kind": kind, "object": ep.object,
                "_object_id": int(ep.object_id), **ep.meta}
        pending.append((arrays, meta))
        count += 1
        if len(pending) == shard_episodes:
            flush()
    flush()
    if count == 0:
        raise ValueError(f"convert_episodes: no episodes to write to {str(out)!r}")
    from dreamsteer_jax.data.shards import read_manifest

    return read_manifest(out)


# ------------------------------------------------------------------------- LeRobot reading


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: line {i + 1} is not valid JSON ({e})") from e
    return rows


@dataclasses.dataclass
class LeRobotDataset:
    """A LeRobot v2.x dataset folder (metadata read eagerly, episodes on demand)."""

    root: Path
    info: dict
    episodes: list[dict]
    tasks: dict[int, str]

    @classmethod
    def open(cls, root: str | os.PathLike) -> LeRobotDataset:
        root = Path(root)
        info = read_json(root, "meta/info.json", "LeRobot dataset", " (is this a LeRobot dataset folder?)")
        version = str(info.get("codebase_version", ""))
        if version.startswith("v3"):
            raise ValueError(
                f"LeRobot dataset '{root}': codebase_version {version} (several episodes per file) is not supported; "
                f"supported: {list(SUPPORTED_VERSIONS)}. Convert it to v2.1 with LeRobot's conversion script, "
                "or feed its episodes to data.lerobot.convert_episodes."
            )
        if version not in SUPPORTED_VERSIONS:
            raise ValueError(f"LeRobot dataset '{root}': codebase_version {version!r} unknown; supported: {list(SUPPORTED_VERSIONS)}")
        for key in ("fps", "features", "data_path"):
            if key not in info:
                raise KeyError(f"LeRobot dataset '{root}': meta/info.json has no {key!r}")
        episodes = _read_jsonl(root / "meta" / "episodes.jsonl")
        if not episodes:
            n = int(info.get("total_episodes", 0))
            episodes = [{"episode_index": i} for i in range(n)]
        tasks = {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(root / "meta" / "tasks.jsonl")}
        return cls(root, info, episodes, tasks)

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def image_keys(self) -> list[str]:
        return [k for k, v in self.info["features"].items() if v.get("dtype") in ("image", "video")]

    def _path(self, template: str, index: int, **kw) -> Path:
        chunk = index // int(self.info.get("chunks_size", 1000))
        return self.root / template.format(episode_chunk=chunk, episode_index=index, **kw)

    def read_table(self, index: int, columns: Iterable[str]) -> dict[str, Any]:
        """Columns of episode ``index``'s table: numeric columns as arrays [L, ...]; image
        columns as lists of encoded images (parquet) or uint8 arrays (npz)."""
        path = self._path(self.info["data_path"], index)
        if not path.exists():
            raise FileNotFoundError(f"LeRobot dataset '{self.root}': episode {index}: no data file {path}")
        columns = list(dict.fromkeys(columns))
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                absent = [c for c in columns if c not in z.files]
                if absent:
                    raise KeyError(f"{path}: missing columns {absent}; has {sorted(z.files)}")
                return {c: z[c] for c in columns}
        if path.suffix != ".parquet":
            raise ValueError(f"{path}: unknown episode table format {path.suffix!r} (expected .parquet or .npz)")
        try:
            import pyarrow.parquet as pq
        except ImportError as err:
            raise ImportError(
                f"LeRobot dataset '{self.root}': reading {path.name} needs pyarrow, which is not installed "
                "(pip install 'dreamsteer_jax[adapters]' or pip install pyarrow)"
            ) from err
        schema = pq.read_schema(path)
        absent = [c for c in columns if c not in schema.names]
        if absent:
            raise KeyError(f"{path}: missing columns {absent}; has {sorted(schema.names)}")
        table = pq.read_table(path, columns=columns)
        return {c: _arrow_to_numpy(table.column(c)) for c in columns}

    def decode_images(self, index: int, key: str, column: Any) -> np.ndarray:
        """uint8 [L, h, w, 3] frames of image feature ``key`` for episode ``index``."""
        feat = self.info["features"][key]
        if feat.get("dtype") == "video":
            return self._read_video(index, key)
        if isinstance(column, np.ndarray) and column.dtype == np.uint8:
            frames = column
            names = feat.get("names") or []
            if frames.ndim == 4 and list(names[:1]) == ["channel"]:
                frames = frames.transpose(0, 2, 3, 1)
            return frames
        from PIL import Image

        frames = []
        for i, cell in enumerate(column):
            data = cell.get("bytes") if isinstance(cell, Mapping) else cell
            if data is None and isinstance(cell, Mapping) and cell.get("path"):
                data = (self.root / cell["path"]).read_bytes()
            if data is None:
                raise ValueError(f"LeRobot dataset '{self.root}': episode {index}: {key}[{i}] has neither bytes nor path")
            frames.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        return np.stack(frames)

    def _read_video(self, index: int, key: str) -> np.ndarray:
        template = self.info.get("video_path")
        if not template:
            raise KeyError(f"LeRobot dataset '{self.root}': feature {key!r} is a video but info.json has no video_path")
        path = self._path(template, index, video_key=key)
        if not path.exists():
            raise FileNotFoundError(f"LeRobot dataset '{self.root}': episode {index}: no video {path}")
        try:
            import imageio.v3 as iio

            return np.asarray(iio.imread(path))  # [L, h, w, 3]
        except Exception as err:  # noqa: BLE001  (plugin errors vary by backend)
            raise RuntimeError(
                f"LeRobot dataset '{self.root}': decoding {path.name} failed ({err}); video features need an imageio "
                "video plugin: pip install 'dreamsteer_jax[video]' (imageio-ffmpeg) or av"
            ) from err

    def episode(self, entry: Mapping[str, Any], field_map: FieldMap) -> SourceEpisode:
        """One episode (an episodes.jsonl entry) as a ``SourceEpisode``."""
        index = int(entry["episode_index"])
        sources = field_map.sources()
        for view, key in field_map.views.items():
            if key not in self.info["features"]:
                raise KeyError(f"LeRobot dataset '{self.root}': FieldMap.views[{view!r}] = {key!r} is not a feature; "
                               f"image features: {self.image_keys}")
        cols = [s if isinstance(s, str) else s[0] for s in sources.values()]
        img_cols = [k for k in field_map.views.values() if self.info["features"][k].get("dtype") != "video"]
        extra = ["task_index"] if "task_index" in self.info["features"] else []
        table = self.read_table(index, [*cols, *img_cols, *extra])
        fields = {}
        for name, src in sources.items():
            key, sl = (src, None) if isinstance(src, str) else (src[0], slice(src[1], src[2]))
            a = np.asarray(table[key])
            a = a.reshape(len(a), -1)
            if sl is not None:
                if not 0 <= sl.start < sl.stop <= a.shape[1]:
                    raise ValueError(f"LeRobot dataset '{self.root}': FieldMap.{name} = {key}[{sl.start}:{sl.stop}] but "
                                     f"{key} has width {a.shape[1]}")
                a = a[:, sl]
            fields[name] = a[:, 0] if name in ("progress", "success") else a
        images = {v: self.decode_images(index, k, table.get(k)) for v, k in field_map.views.items()}
        if field_map.ee_quat is not None and field_map.quat_order == "xyzw":
            fields["ee_quat"] = fields["ee_quat"][:, [3, 0, 1, 2]]
        tasks = entry.get("tasks") or []
        if not tasks and "task_index" in table:
            tasks = [self.tasks.get(int(np.asarray(table["task_index"]).reshape(-1)[0]), "")]
        success = entry.get("success")
        return SourceEpisode(images=images, fields=fields, instruction=str(tasks[0]) if tasks else "", fps=self.fps,
                             success=None if success is None else bool(success),
                             meta={"source": "lerobot", "episode_index": index})


def _arrow_to_numpy(col) -> Any:
    """A pyarrow ChunkedArray -> numpy: list columns of equal lengths become [L, n] arrays,
    structs (encoded images) a list of dicts."""
    import pyarrow as pa

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    t = arr.type
    if pa.types.is_struct(t) or pa.types.is_binary(t) or pa.types.is_large_binary(t):
        return arr.to_pylist()
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        values = _arrow_to_numpy(arr.flatten())
        n = len(arr)
        if n == 0:
            return np.zeros((0, 0), np.float32)
        if isinstance(values, np.ndarray) and values.shape[0] % n == 0:
            lengths = np.asarray(arr.value_lengths()) if not pa.types.is_fixed_size_list(t) else None
            if lengths is None or (lengths == lengths[0]).all():
                return values.reshape(n, values.shape[0] // n, *values.shape[1:])
        raise ValueError(f"column of type {t}: rows have different lengths")
    return arr.to_numpy(zero_copy_only=False)


def convert_lerobot(
    root: str | os.PathLike,
    out: str | os.PathLike,
    field_map: FieldMap | None = None,
    image_size: int = 32,
    *,
    episodes: Iterable[int] | None = None,
    object_ids: Callable[[int, Mapping[str, Any]], int] | None = None,
    kind: str = "noisy_expert",
    shard_episodes: int = 64,
    target_hz: float | None = 10.0,
    fk: bool = True,
    clip_actions: bool = True,
    assume_success: bool = True,
    open_width: float = OPEN_WIDTH,
    progress: bool = False,
) -> dict:
    """Converts a LeRobot v2.x dataset folder to our format (module docstring); returns the
    manifest. ``episodes`` selects episode indices (default: all)."""
    ds = LeRobotDataset.open(root)
    fm = field_map or FieldMap()
    wanted = None if episodes is None else {int(e) for e in episodes}
    entries = [e for e in ds.episodes if wanted is None or int(e["episode_index"]) in wanted]
    if wanted is not None:
        missing = wanted - {int(e["episode_index"]) for e in entries}
        if missing:
            raise KeyError(f"LeRobot dataset '{ds.root}': no episodes {sorted(missing)}")

    def gen() -> Iterator[SourceEpisode]:
        for entry in entries:
            ep = ds.episode(entry, fm)
            if object_ids is not None:
                ep.object_id = int(object_ids(int(entry["episode_index"]), entry))
            yield ep

    config = {"source": "lerobot", "root": str(Path(root).resolve()), "codebase_version": ds.info["codebase_version"],
              "robot_type": ds.info.get("robot_type"), "source_fps": ds.fps,
              "stride": max(1, round(ds.fps / target_hz)) if target_hz and ds.fps > target_hz else 1,
              "field_map": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(fm).items()}}
    return convert_episodes(gen(), out, image_size, shard_episodes=shard_episodes, kind=kind,
                            task=Path(root).name, config=config, progress=progress, target_hz=target_hz,
                            gripper_kind=fm.gripper_kind, open_width=open_width, fk=fk, clip_actions=clip_actions,
                            assume_success=assume_success)


__all__ = [
    "FieldMap",
    "LeRobotDataset",
    "SourceEpisode",
    "convert_episodes",
    "convert_lerobot",
    "episode_arrays",
    "panda_fk",
    "parse_source",
    "rotation_deltas",
]
