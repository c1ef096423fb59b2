"""On-disk trajectory datasets: sharded ``.npy`` folders plus a ``manifest.json``.

Layout of a dataset folder::

    DIR/manifest.json
    DIR/shard_00000/<field>.npy     one array per field, leading axes [N_shard, T, ...]
    DIR/shard_00000/meta.json       per-episode metadata (instruction, task, kind, ...)

Per-step fields follow docs/contracts.md (images uint8 [N,T,V,h,w,3], view_mask, proprio,
actions, joint_targets, progress, success, valid). Per-episode numeric fields (``object_id``,
``episode_success``) have leading axis [N]. Arrays are saved as plain ``.npy`` so the loader can
memory-map them instead of reading whole shards into RAM.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from dreamsteer_jax.manifests import read_json, read_versioned_json, write_json_atomic

FORMAT_VERSION = 1

# field -> (trailing shape description, dtype); the trailing shape is checked against the data.
STEP_FIELDS: dict[str, str] = {
    "images": "uint8",
    "view_mask": "bool",
    "joint_pos": "float32",
    "ee_pos": "float32",
    "ee_quat": "float32",
    "gripper_width": "float32",
    "actions": "float32",
    "joint_targets": "float32",
    "progress": "float32",
    "success": "bool",
    "valid": "bool",
}
# Written when the source knows them (simulated data); a loader that asks for one gets a clear error
# on datasets without it. ``target_pos``: the named object's grasp point [3] (m, base frame), a
# privileged training-only label (the policy's auxiliary localisation loss), never a model input.
OPTIONAL_STEP_FIELDS: dict[str, str] = {"target_pos": "float32"}
EPISODE_FIELDS: dict[str, str] = {"object_id": "int32", "episode_success": "bool"}
EPISODE_META: tuple[str, ...] = ("instruction", "task", "kind", "object")


@dataclass(frozen=True)
class ShardInfo:
    name: str
    episodes: int


def _check_fields(arrays: Mapping[str, np.ndarray]) -> tuple[int, int]:
    """Validates a batch of episodes; returns (N, T)."""
    missing = [k for k in (*STEP_FIELDS, *EPISODE_FIELDS) if k not in arrays]
    if missing:
        raise KeyError(f"episode arrays: missing fields {missing}; got {sorted(arrays)}")
    n, t = arrays["valid"].shape[:2]
    for k, dtype in (*STEP_FIELDS.items(), *((k, d) for k, d in OPTIONAL_STEP_FIELDS.items() if k in arrays)):
        a = arrays[k]
        if a.shape[:2] != (n, t):
            raise ValueError(f"episode field '{k}': expected leading shape {(n, t)}, got {a.shape}")
        if a.dtype != np.dtype(dtype):
            raise TypeError(f"episode field '{k}': expected dtype {dtype}, got {a.dtype}")
    for k, dtype in EPISODE_FIELDS.items():
        a = arrays[k]
        if a.shape[:1] != (n,):
            raise ValueError(f"episode field '{k}': expected leading shape ({n},), got {a.shape}")
        if a.dtype != np.dtype(dtype):
            raise TypeError(f"episode field '{k}': expected dtype {dtype}, got {a.dtype}")
    return n, t


class ShardWriter:
    """Appends batches of episodes to a dataset folder, one shard per ``add`` call.

    The manifest is rewritten atomically after every shard, so a crashed generation run leaves a
    readable dataset of the shards completed so far.
    """

    def __init__(self, out_dir: str | os.PathLike, config: Mapping[str, Any] | None = None):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.shards: list[ShardInfo] = []
        self.config = dict(config or {})
        self.fields: dict[str, dict] = {}

    def add(self, arrays: Mapping[str, np.ndarray], meta: Sequence[Mapping[str, Any]]) -> Path:
        n, _ = _check_fields(arrays)
        if len(meta) != n:
            raise ValueError(f"episode meta: expected {n} entries, got {len(meta)}")
        for i, m in enumerate(meta):
            absent = [k for k in EPISODE_META if k not in m]
            if absent:
                raise KeyError(f"episode meta[{i}]: missing keys {absent}")
        name = f"shard_{len(self.shards):05d}"
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=self.out))
        for k in (*STEP_FIELDS, *EPISODE_FIELDS, *(k for k in OPTIONAL_STEP_FIELDS if k in arrays)):
            np.save(tmp / f"{k}.npy", np.ascontiguousarray(arrays[k]))
            self.fields[k] = {"shape": list(arrays[k].shape[1:]), "dtype": str(arrays[k].dtype)}
        (tmp / "meta.json").write_text(json.dumps(list(map(dict, meta))))
        final = self.out / name
        os.replace(tmp, final)
        self.shards.append(ShardInfo(name, n))
        self._write_manifest()
        return final

    def _write_manifest(self) -> None:
        manifest = {
            "format_version": FORMAT_VERSION,
            "episodes": sum(s.episodes for s in self.shards),
            "shards": [{"name": s.name, "episodes": s.episodes} for s in self.shards],
            "fields": self.fields,
            "config": self.config,
        }
        write_json_atomic(self.out / "manifest.json", manifest)


def read_manifest(path: str | os.PathLike) -> dict:
    return read_versioned_json(path, "manifest.json", FORMAT_VERSION, "dataset",
                               " (is this a `dreamsteer generate --out` folder?)")


def load_shard(path: str | os.PathLike, name: str, mmap: bool = True) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Loads one shard's arrays (memory-mapped by default) and its per-episode metadata."""
    d = Path(path) / name
    arrays = {}
    for k in (*STEP_FIELDS, *EPISODE_FIELDS, *OPTIONAL_STEP_FIELDS):
        f = d / f"{k}.npy"
        if k in OPTIONAL_STEP_FIELDS and not f.exists():
            continue
        if not f.exists():
            raise FileNotFoundError(f"dataset shard '{d}': missing field file {f.name}")
        try:
            arrays[k] = np.load(f, mmap_mode="r" if mmap else None)
        except (ValueError, OSError, EOFError) as e:
            raise ValueError(f"dataset shard '{d}': field file {f.name} is corrupt or truncated ({e})") from e
    meta = read_json(d, "meta.json", "dataset shard")
    n = arrays["valid"].shape[0]
    if not isinstance(meta, list) or len(meta) != n:
        got = len(meta) if isinstance(meta, list) else type(meta).__name__
        raise ValueError(f"dataset shard '{d}': meta.json expected a list of {n} episode entries, got {got}")
    return arrays, meta
