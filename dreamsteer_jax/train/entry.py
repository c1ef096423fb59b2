"""``dreamsteer train {tokenizer,world-model,policy,value}``: one component from dataset folders.

Every component trains through ``trainer.fit`` (AdamW, clipping, warmup-cosine, orbax resume,
JSONL metrics, progress bar) and leaves its parameters in ``out/<component>``, the layout a
checkpoint bundle uses (see dreamsteer_jax.bundle), so ``out`` becomes a bundle once all four are
trained into it. ``dreamsteer train`` keeps ``out/bundle.json`` current after every component
(``update_bundle_manifest``: the preset and every override the components were trained with);
scripts that train all four write it once at the end (``finalize_bundle``).

Data selection follows the paper's split of responsibilities:
  tokenizer    every frame of every dataset given
  world-model  every dataset given (broad: expert + noisy_expert + play + primitives)
  policy       ``noisy_expert`` episodes only (behaviour cloning; give it policy_train data)
  value        every dataset given, with half the pairs passed through the frozen tokenizer (and,
               with value.imagined_pair_fraction > 0, some taken from the world model trained
               into ``out`` before it)
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from pathlib import Path
from typing import Sequence

from dreamsteer_jax.configs import Config, get_config
from dreamsteer_jax.data.loader import WindowLoader
from dreamsteer_jax.data.prefetch import Prefetcher
from dreamsteer_jax.data.shards import STEP_FIELDS
from dreamsteer_jax.models import vision as vision_lib
from dreamsteer_jax.train import trainer

COMPONENT_DIRS = {"tokenizer": "tokenizer", "world-model": "world_model", "policy": "policy", "value": "value"}


def train_config(cfg: Config, component: str, steps: int | None, batch_size: int | None, seed: int,
                 time_limit_s: float | None = None) -> trainer.TrainConfig:
    """The preset's ``TrainConfig`` of ``component`` ("tokenizer", "world-model", "policy", "value") with the
    command line's choices: ``steps`` / ``batch_size`` replace the preset's where given (None keeps it), and
    ``seed`` / ``time_limit_s`` always. ``dreamsteer train`` and ``benchmarks/value_train_cost.py`` build
    their training loops from it."""
    tc = getattr(cfg.train, COMPONENT_DIRS[component])
    overrides = {"seed": seed, "time_limit_s": time_limit_s}
    if steps is not None:
        overrides["steps"] = steps
    if batch_size is not None:
        overrides["batch_size"] = batch_size
    return dataclasses.replace(tc, **overrides)


def _tokenizer_params(cfg: Config, path: str | None, out: str):
    """The frozen tokenizer: from ``path``, else ``out``'s own (stored in the dtype its
    ``bundle.json`` records, e.g. bfloat16 in a compacted bundle), as float32 parameters."""
    from dreamsteer_jax.bundle import load_component
    from dreamsteer_jax.models import ModelParams
    from dreamsteer_jax.train.tokenizer_train import load_tokenizer

    where = path or os.path.join(out, "tokenizer")
    if not os.path.isdir(where):
        raise FileNotFoundError(f"frozen tokenizer: no checkpoint at {where!r}; train it first "
                                f"(dreamsteer train tokenizer --out {out}) or pass --tokenizer DIR")
    if path is not None:
        return load_tokenizer(cfg.vision, path)
    return ModelParams.of(load_component(out, cfg, "tokenizer", _stored_dtype(out)))


def _existing_manifest(out: str) -> dict:
    """``out/bundle.json`` as written so far ({} when there is none yet)."""
    import json

    path = Path(out) / "bundle.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _stored_dtype(out: str) -> str:
    """The parameter dtype ``out/bundle.json`` records (float32 when there is none)."""
    return _existing_manifest(out).get("param_dtype", "float32")


def train_component(component: str, preset: str, data: Sequence[str], out: str, steps: int | None = None,
                    batch_size: int | None = None, tokenizer: str | None = None, seed: int = 0,
                    progress: bool = True, time_limit_s: float | None = None, init_from: str | None = None,
                    init_step: int = 0, overrides: Sequence[str] = ()) -> list[dict]:
    """Trains ``component`` on ``data`` into ``out/<component>``; returns the logged metrics.
    ``time_limit_s``: stop early (and save) after this much training wall time.
    ``init_from``: a bundle folder whose ``component`` this run continues (warm start: its
    weights, a fresh optimizer and schedule); ``init_step``: the steps those weights were trained
    (the world model's curriculum continues from there). A run folder with checkpoints under
    ``out`` still resumes from them first. ``overrides``: "path=value" edits of the preset
    (``configs.get_config``), e.g. "policy.target_loss_weight=1.0"; pass the same ones to
    ``finalize_bundle`` so the bundle records them."""
    if component not in COMPONENT_DIRS:
        raise KeyError(f"component {component!r} unknown; valid: {sorted(COMPONENT_DIRS)}")
    if not data:
        raise ValueError("train: no --data folders given")
    cfg = get_config(preset, overrides)
    tc = train_config(cfg, component, steps, batch_size, seed, time_limit_s)
    workers = max(1, min(8, (os.cpu_count() or 2) - 1))
    prefetchers = contextlib.ExitStack()  # closes the worker threads when training ends or fails
    batches = lambda loader: prefetchers.enter_context(Prefetcher(loader.batch, workers=workers))  # noqa: E731
    run_dir = os.path.join(out, "runs", COMPONENT_DIRS[component])
    init = None
    if init_from is not None:
        from dreamsteer_jax.bundle import warm_start_component

        init = warm_start_component(init_from, preset, cfg, COMPONENT_DIRS[component])
    with prefetchers:
        if component == "tokenizer":
            from dreamsteer_jax.train.tokenizer_train import train_tokenizer

            loader = WindowLoader(data, window=1, batch_size=tc.batch_size, seed=seed,
                                  fields=("images", "view_mask", "valid"))
            _, history = train_tokenizer(cfg.vision, batches(loader), tc, run_dir, progress=progress, init=init)
            _move(run_dir, "tokenizer", out)
        elif component == "world-model":
            from dreamsteer_jax.train.wm_train import train_world_model

            vision_params = _tokenizer_params(cfg, tokenizer, out)
            loader = WindowLoader(data, window=cfg.train.wm_window, batch_size=tc.batch_size, seed=seed)
            _, history = train_world_model(cfg.world_model, vision_lib.ConvTokenizer(cfg.vision), vision_params,
                                           batches(loader), tc, run_dir, loss_cfg=cfg.train.wm_loss, progress=progress,
                                           init=init, init_step=init_step)
            _move(run_dir, "world_model", out)
        elif component == "policy":
            from dreamsteer_jax.train.policy_train import train_policy

            labels = ("target_pos",) if cfg.policy.target_loss_weight > 0 else ()
            loader = WindowLoader(data, window=cfg.policy.horizon + 1, batch_size=tc.batch_size, seed=seed,
                                  episode_filter=lambda m: m["kind"] == "noisy_expert", fields=(*STEP_FIELDS, *labels))
            scenes = _policy_scenes(cfg, data, seed, progress)
            _, history = train_policy(cfg.policy, batches(loader), tc, run_dir, progress=progress, init=init,
                                      scene_batch=scenes)
            _move(run_dir, "model", out, "policy")
        else:
            from dreamsteer_jax.train.value_train import tokenizer_reconstruct, train_value

            vision_params = _tokenizer_params(cfg, tokenizer, out)
            reconstruct = tokenizer_reconstruct(vision_lib.ConvTokenizer(cfg.vision), vision_params,
                                                cfg.vision.num_views, cfg.value.view_index)
            window = max(2 * cfg.value.max_gap, cfg.steer.horizon) + 1
            labels = ("target_pos",) if cfg.value.target_loss_weight > 0 else ()
            loader = WindowLoader(data, window=window, batch_size=tc.batch_size, seed=seed, fields=(*STEP_FIELDS, *labels))
            _, history = train_value(cfg.value, batches(loader), tc, run_dir, reconstruct=reconstruct, progress=progress,
                                     init=init, imagine=_imagine(cfg, vision_params, out))
            _move(run_dir, "model", out, "value")
    return history


def _imagine(cfg: Config, vision_params, out: str):
    """The value's ``imagine`` (train.value_train.world_model_imagine) from the world model trained
    into ``out``, when ``value.imagined_pair_fraction > 0``; else None."""
    if cfg.value.imagined_pair_fraction <= 0:
        return None
    from dreamsteer_jax.bundle import load_component
    from dreamsteer_jax.models import ModelParams
    from dreamsteer_jax.train.value_train import world_model_imagine

    if not (Path(out) / "world_model").is_dir():
        raise FileNotFoundError(f"value.imagined_pair_fraction={cfg.value.imagined_pair_fraction}: the value trains "
                                f"on the world model's imagination, but {out!r} has no world_model yet; train it first "
                                f"(dreamsteer train world-model --out {out})")
    wm = ModelParams.of(load_component(out, cfg, "world_model", _stored_dtype(out)))
    return world_model_imagine(vision_lib.ConvTokenizer(cfg.vision), vision_params, wm, cfg.steer)


def _policy_scenes(cfg: Config, data: Sequence[str], seed: int, progress: bool):
    """``cfg.train.policy_scenes`` label-only scenes of the policy data's task as a
    ``SceneBatches`` (None when 0); the task is the one the first data folder's episodes ran."""
    if not cfg.train.policy_scenes:
        return None
    if cfg.policy.target_loss_weight <= 0:
        raise ValueError(f"train.policy_scenes={cfg.train.policy_scenes} trains the policy's localisation head; "
                         "set policy.target_loss_weight > 0")
    from dreamsteer_jax.data.scenes import SceneBatches, render_scenes
    from dreamsteer_jax.data.shards import read_manifest
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.sim.tasks import task_names

    task = read_manifest(data[0]).get("config", {}).get("task")
    if task not in task_names():
        raise ValueError(f"train.policy_scenes={cfg.train.policy_scenes}: label-only scenes are rendered from the "
                         f"simulated task the data ran, but {data[0]} records task {task!r} (not one of "
                         f"{task_names()}); set train.policy_scenes=0 for data from elsewhere")
    scenes = render_scenes(make_env(task, cfg.env), cfg.train.policy_scenes, seed=seed, progress=progress)
    return SceneBatches(scenes, min(cfg.train.policy_scene_batch, cfg.train.policy_scenes), seed=seed)


def _move(run_dir: str, name: str, out: str, dest: str | None = None) -> None:
    """Places the trained parameters at ``out/<dest or name>`` (the bundle layout)."""
    src, dst = Path(run_dir) / name, Path(out) / (dest or name)
    if not src.is_dir():
        raise FileNotFoundError(f"training left no parameters at {src}")
    if dst.exists():
        import shutil

        shutil.rmtree(dst)
    os.replace(src, dst)


def update_bundle_manifest(out: str, preset: str, overrides: Sequence[str] = (), trained: str | None = None) -> Path:
    """Writes ``out/bundle.json`` for the components trained into ``out`` so far: the config is
    ``preset`` with the overrides an earlier manifest there recorded (same preset) followed by
    ``overrides`` (a later override of the same path wins; an override stays recorded until one
    sets that path again, e.g. back to the preset's value). Once all four components are in
    ``out`` it is a loadable bundle. The earlier manifest's other records are kept; where it says
    the parameters are stored in a compact dtype (``compact_bundle``), the component just
    ``trained`` into ``out`` (its folder name, saved in float32) is cast to that dtype too."""
    from dreamsteer_jax.bundle import COMPONENTS, manifest_records, write_manifest

    earlier: tuple[str, ...] = ()
    kept: dict = {}  # what an earlier manifest recorded besides the config (provenance, param_dtype)
    old = _existing_manifest(out)
    if old.get("preset") == preset:
        earlier = tuple(old.get("config", {}).get("overrides", ()))
        kept = manifest_records(old)
    merged = (*earlier, *(o for o in overrides if o not in earlier))
    cfg = get_config(preset, merged)
    dtype = kept.get("param_dtype", "float32")  # the manifest was read above: no second read
    if trained is not None and dtype != "float32":
        import jax.numpy as jnp

        from dreamsteer_jax.bundle import cast_module_params, load_component
        from dreamsteer_jax.train import checkpoint

        module = cast_module_params(load_component(out, cfg, trained, "float32"), jnp.dtype(dtype))
        checkpoint.save_model(module, str(Path(out) / trained))
    present = [c for c in COMPONENTS if (Path(out) / c).is_dir()]
    return write_manifest(out, cfg, components=present, extra=kept)


def finalize_bundle(out: str, preset: str, extra: dict | None = None, overrides: Sequence[str] = ()) -> Path:
    """Writes ``out/bundle.json`` once all four components are in ``out`` (the config: ``preset``
    with ``overrides``, which ``load_bundle`` re-applies)."""
    from dreamsteer_jax.bundle import COMPONENTS, write_manifest

    missing = [c for c in COMPONENTS if not (Path(out) / c).is_dir()]
    if missing:
        raise FileNotFoundError(f"bundle {out!r}: components {missing} not trained yet")
    return write_manifest(out, get_config(preset, overrides), extra=extra)

