"""Label-only scenes: freshly reset, rendered scenes with the named object's grasp point.

A behaviour-cloning set of N demonstrations holds only N object placements, and the policy's
image encoder, trained from scratch, learns where the named object is from those few
(``experiments/encoder_localization.py``: the held-out localisation error halves from 1,280 to
6,144 scenes). A reset + render costs a small fraction of a demonstration (no expert, no
physics steps: about 70 scenes/s on 2 CPU cores, 64 per compiled batch), so the policy can be
co-trained on thousands of such scenes through its localisation head
(``TrainSchedule.policy_scenes``), the way pi0's vision-language backbone arrives knowing what
and where things are.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import numpy as np
from tqdm.auto import tqdm

from dreamsteer_jax.sim.env import Env

SCENE_FIELDS = ("images", "view_mask", "target_pos", "instruction")


def render_scenes(env: Env, count: int, seed: int = 0, batch: int = 64, progress: bool = True) -> dict[str, np.ndarray]:
    """``count`` reset scenes of ``env``'s task, rendered in compiled batches of ``batch``.

    Returns ``images uint8[N, V, h, w, 3]``, ``view_mask bool[N, V]``, ``target_pos f32[N, 3]``
    (the named object's grasp point, as demonstrations record it) and ``instruction object[N]``.
    Deterministic in ``seed``; the scene keys are ``split(fold_in(key(seed), 1), count)``, never the
    keys ``generate_dataset`` gives episodes of the same seed (``split(key(seed), episodes)``).
    """
    if count < 1 or batch < 1:
        raise ValueError(f"render_scenes: count and batch must be >= 1, got {count} and {batch}")

    def scene(rng):
        state = env.reset(rng)
        obs = env.observe(state)
        return dict(images=obs.images, view_mask=obs.view_mask, target_pos=env.privileged(state).grasp_point,
                    target_object=state.target_object, receptacle=state.receptacle)

    render = jax.jit(jax.vmap(scene))
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), 1), count)
    batch = min(batch, count)
    parts = []
    for start in tqdm(range(0, count, batch), desc=f"render scenes/{env.task.name}", disable=not progress):
        idx = np.arange(start, start + batch) % count  # one compiled shape: the last batch wraps
        parts.append({k: np.asarray(v)[: min(batch, count - start)] for k, v in jax.device_get(render(keys[idx])).items()})
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["instruction"] = np.asarray(
        [env.task.instruction(int(o), int(r)) for o, r in zip(out.pop("target_object"), out.pop("receptacle"))],
        dtype=object,
    )
    out["target_pos"] = out["target_pos"].astype(np.float32)
    return out


class SceneBatches:
    """``batches(step)``: ``batch_size`` scenes drawn (without replacement within a batch) from
    ``scenes`` (``render_scenes``' dict), deterministic in (seed, step), so a resumed run sees the
    same batches."""

    def __init__(self, scenes: Mapping[str, np.ndarray], batch_size: int, seed: int = 0):
        missing = [k for k in SCENE_FIELDS if k not in scenes]
        if missing:
            raise KeyError(f"scenes: missing fields {missing}; got {sorted(scenes)}")
        self.count = len(scenes["instruction"])
        if not 1 <= batch_size <= self.count:
            raise ValueError(f"SceneBatches.batch_size: expected in [1, {self.count}] (the scenes held), got {batch_size}")
        self.scenes, self.batch_size, self.seed = scenes, batch_size, seed

    def __call__(self, step: int) -> dict[str, np.ndarray]:
        idx = np.random.default_rng([self.seed, step]).choice(self.count, self.batch_size, replace=False)
        return {k: self.scenes[k][idx] for k in SCENE_FIELDS}


__all__ = ["SCENE_FIELDS", "SceneBatches", "render_scenes"]
