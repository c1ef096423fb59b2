"""Streams batches of fixed-length windows from one or more dataset folders.

``WindowLoader(paths, window=T, batch_size=B, seed=s).batch(step)`` returns the dict described in
docs/contracts.md ("Trajectory data"). A batch is a pure function of ``(seed, step)``, so a training
run resumed at step k sees exactly the batches an uninterrupted run would have seen.

Windows that run past an episode's end are edge-padded (the last real step repeated) with
``valid=False`` on the padded steps: a robot that stopped stays where it is.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from dreamsteer_jax.data.shards import EPISODE_FIELDS, OPTIONAL_STEP_FIELDS, STEP_FIELDS, load_shard, read_manifest

EpisodeFilter = Callable[[Mapping[str, Any]], bool]


class WindowLoader:
    """Deterministic random windows over the episodes of one or more datasets.

    Args:
      paths: dataset folder(s) written by ``dreamsteer generate``.
      window: T, steps per window (>= 1).
      batch_size: B, windows per batch.
      seed: data-order seed; batch(step) depends only on (seed, step).
      episode_filter: keeps an episode when it returns True for its metadata dict
        (keys: instruction, task, kind, object, ...). ``None`` keeps everything.
      fields: per-step fields to return (default: all of ``STEP_FIELDS``); may name
        ``OPTIONAL_STEP_FIELDS`` too, which every dataset given must then hold.
    """

    def __init__(
        self,
        paths: str | os.PathLike | Sequence[str | os.PathLike],
        window: int,
        batch_size: int,
        seed: int = 0,
        episode_filter: EpisodeFilter | None = None,
        fields: Sequence[str] | None = None,
    ):
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        if window < 1:
            raise ValueError(f"WindowLoader: window must be >= 1, got {window}")
        if batch_size < 1:
            raise ValueError(f"WindowLoader: batch_size must be >= 1, got {batch_size}")
        valid_fields = (*STEP_FIELDS, *OPTIONAL_STEP_FIELDS)
        unknown = sorted(set(fields or ()) - set(valid_fields))
        if unknown:
            raise KeyError(f"WindowLoader: unknown fields {unknown}; valid: {sorted(valid_fields)}")
        self.window, self.batch_size, self.seed = window, batch_size, seed
        self.fields = tuple(fields or STEP_FIELDS)
        self._shards: list[dict[str, np.ndarray]] = []
        self._index: list[tuple[int, int, int]] = []  # (shard, episode, length)
        self.meta: list[dict] = []
        self.manifests = []
        for p in paths:
            manifest = read_manifest(p)
            self.manifests.append(manifest)
            for s in manifest["shards"]:
                arrays, meta = load_shard(p, s["name"])
                absent = [k for k in self.fields if k not in arrays]
                if absent:
                    raise KeyError(f"WindowLoader: dataset '{p}' (shard {s['name']}) has no field(s) {absent} "
                                   f"(optional fields only simulated data records: regenerate it with `dreamsteer generate`)")
                shard_id = len(self._shards)
                self._shards.append(arrays)
                lengths = np.asarray(arrays["valid"]).sum(axis=1)
                for e, m in enumerate(meta):
                    if lengths[e] == 0 or (episode_filter is not None and not episode_filter(m)):
                        continue
                    self._index.append((shard_id, e, int(lengths[e])))
                    self.meta.append(m)
        if not self._index:
            raise ValueError(f"WindowLoader: no episodes left in {list(map(str, paths))} after filtering")

    @property
    def num_episodes(self) -> int:
        return len(self._index)

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Episode i (after filtering), unpadded: per-step fields [L, ...] plus per-episode fields."""
        shard, e, length = self._index[i]
        arrays = self._shards[shard]
        out = {k: np.asarray(arrays[k][e, :length]) for k in self.fields}
        out.update({k: np.asarray(arrays[k][e]) for k in EPISODE_FIELDS})
        out["instruction"] = self.meta[i]["instruction"]
        out["distractor_instructions"] = tuple(self.meta[i].get("distractor_instructions", ()))
        return out

    def batch(self, step: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, step])
        picks = rng.integers(0, len(self._index), size=self.batch_size)
        out: dict[str, list] = {k: [] for k in (*self.fields, *EPISODE_FIELDS, "instruction")}
        texts: list[tuple[str, ...]] = []  # per window: its episode's distractor_instructions (may be empty)
        for i in picks:
            shard, e, length = self._index[i]
            start = int(rng.integers(0, max(length - self.window, 0) + 1))
            steps = np.arange(start, start + self.window)
            t = np.minimum(steps, length - 1)
            arrays = self._shards[shard]
            for k in self.fields:
                out[k].append(np.asarray(arrays[k][e, t]))
            for k in EPISODE_FIELDS:
                out[k].append(np.asarray(arrays[k][e]))
            out["instruction"].append(self.meta[i]["instruction"])
            texts.append(tuple(self.meta[i].get("distractor_instructions", ())))
            if "valid" in self.fields:
                out["valid"][-1] = out["valid"][-1] & (steps < length)
        batch = {k: np.stack(v) for k, v in out.items() if k != "instruction"}
        batch["instruction"] = np.asarray(out["instruction"], dtype=object)
        batch["distractor_instructions"] = np.empty(self.batch_size, dtype=object)
        batch["distractor_instructions"][:] = texts  # element-wise: a tuple per window, never a 2-D array
        return batch
