"""One frozen ``Config`` per preset, assembled from the modules' own configs.

Presets: ``tiny`` (unit tests, CI, CPU), ``sim`` (the simulated benchmark and bundled checkpoints),
``paper`` (the paper's sizes, for speed benchmarks with random weights). Every module owns its
dataclass and its ``PRESETS``; this file only groups them, so one preset name sizes everything
consistently. Override fields with ``dataclasses.replace``, or by dotted path (``get_config("sim",
["policy.target_loss_weight=1.0"])``; the CLIs' ``--override``). A config records its overrides, so
a bundle trained with some re-applies them when it is loaded (``bundle.load_bundle``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from typing import Any

from dreamsteer_jax.models import policy as policy_lib
from dreamsteer_jax.models import value as value_lib
from dreamsteer_jax.models import vision as vision_lib
from dreamsteer_jax.models import world_model as wm_lib
from dreamsteer_jax.sim import env as env_lib
from dreamsteer_jax.steer.pipeline import SteerConfig
from dreamsteer_jax.train import trainer, wm_losses
from dreamsteer_jax.types import VIEWS

PRESET_NAMES = ("tiny", "sim", "paper")


@dataclasses.dataclass(frozen=True)
class TrainSchedule:
    """Training settings per component."""

    tokenizer: trainer.TrainConfig
    world_model: trainer.TrainConfig
    policy: trainer.TrainConfig
    value: trainer.TrainConfig
    wm_loss: wm_losses.WMLossConfig
    wm_window: int = 8  # frames per world-model training window
    # Label-only reset scenes of the policy data's task co-trained through the policy's
    # localisation head (data.scenes; needs policy.target_loss_weight > 0), and how many per step
    policy_scenes: int = 0
    policy_scene_batch: int = 64

    def __post_init__(self):
        if self.policy_scenes < 0:
            raise ValueError(f"TrainSchedule.policy_scenes: expected >= 0, got {self.policy_scenes}")
        if self.policy_scene_batch < 1:
            raise ValueError(f"TrainSchedule.policy_scene_batch: expected >= 1, got {self.policy_scene_batch}")


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    env: env_lib.EnvConfig
    vision: vision_lib.VisionConfig
    world_model: wm_lib.WorldModelConfig
    policy: policy_lib.PolicyConfig
    value: value_lib.ValueConfig
    steer: SteerConfig
    train: TrainSchedule
    execute_steps: int = 5  # control steps executed per steering step (method.md)
    overrides: tuple[str, ...] = ()  # "path=value" edits of the preset this config carries (get_config)

    def __post_init__(self):
        # env.observe always returns every view of types.VIEWS (absent ones zero and masked)
        views = len(VIEWS)
        size = self.env.render.height
        for part, n, s in (("vision", self.vision.num_views, self.vision.image_size),
                           ("policy", self.policy.num_views, self.policy.image_size)):
            if n != views or s != size:
                raise ValueError(f"Config {self.name!r}: {part} expects {n} views of {s}px, the env renders "
                                 f"{views} views of {size}px")
        if self.world_model.num_views != views:
            raise ValueError(f"Config {self.name!r}: world_model.num_views={self.world_model.num_views}, env renders {views}")
        if self.value.image_size != size:
            raise ValueError(f"Config {self.name!r}: value.image_size={self.value.image_size}, env renders {size}px")
        self.world_model.matches(self.vision)
        if self.policy.text != self.value.text:
            raise ValueError(f"Config {self.name!r}: policy.text and value.text differ; they share instruction tokens")
        if not 1 <= self.execute_steps <= self.steer.horizon:
            raise ValueError(f"Config.execute_steps: expected in [1, {self.steer.horizon}], got {self.execute_steps}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _tc(**kw) -> trainer.TrainConfig:
    return trainer.TrainConfig(**kw)


_TRAIN = {
    "tiny": TrainSchedule(
        tokenizer=_tc(steps=30, batch_size=8, lr=2e-3, warmup_steps=3, log_every=5, ckpt_every=15),
        world_model=_tc(steps=30, batch_size=4, lr=1e-3, warmup_steps=3, log_every=5, ckpt_every=15),
        policy=_tc(steps=30, batch_size=8, lr=1e-3, warmup_steps=3, log_every=5, ckpt_every=15),
        value=_tc(steps=30, batch_size=8, lr=1e-3, warmup_steps=3, log_every=5, ckpt_every=15),
        wm_loss=wm_losses.PRESETS["tiny"], wm_window=6,
    ),
    "sim": TrainSchedule(  # sized to train all four on one H100 inside one 10-minute job
        tokenizer=_tc(steps=2000, batch_size=64, lr=1e-3, warmup_steps=100, log_every=50, ckpt_every=1000),
        world_model=_tc(steps=2500, batch_size=32, lr=3e-4, warmup_steps=200, log_every=50, ckpt_every=500, bf16=True),
        # EMA of the weights, as diffusion/flow policies are usually trained
        policy=_tc(steps=4000, batch_size=64, lr=3e-4, warmup_steps=200, log_every=50, ckpt_every=1000,
                   ema_decay=0.999),
        value=_tc(steps=2500, batch_size=64, lr=3e-4, warmup_steps=100, log_every=50, ckpt_every=1000),
        wm_loss=wm_losses.PRESETS["sim"],
        wm_window=8,
        policy_scenes=8192, policy_scene_batch=32,  # the shipped policy's (results/cpu/README.md)
    ),
    "paper": TrainSchedule(
        tokenizer=trainer.PRESETS["paper"], world_model=trainer.PRESETS["paper"], policy=trainer.PRESETS["paper"],
        value=trainer.PRESETS["paper"], wm_loss=wm_losses.PRESETS["paper"], wm_window=16,
    ),
}


def get_config(preset: str, overrides: Sequence[str] = ()) -> Config:
    """The named preset with ``overrides`` ("dotted.path=value", applied in order) applied;
    raises KeyError listing the valid names (presets, fields) and ValueError for a bad value."""
    if preset not in PRESET_NAMES:
        raise KeyError(f"preset {preset!r} unknown; valid: {list(PRESET_NAMES)}")
    cfg = _preset(preset)
    for item in overrides:
        cfg = apply_override(cfg, item)
    return dataclasses.replace(cfg, overrides=tuple(overrides)) if overrides else cfg


def apply_override(cfg: Any, item: str) -> Any:
    """``cfg`` (a frozen config dataclass) with the field at ``path`` set, for ``item`` =
    "path=value", e.g. "policy.target_loss_weight=1.0" or "env.render.views=[\"left\"]".
    The value is parsed as JSON where it parses (numbers, true/false, lists, null), else taken as a
    string, and must fit the field's current type; the dataclasses' own checks then run."""
    path, sep, raw = item.partition("=")
    if not sep or not path:
        raise ValueError(f"override {item!r}: expected 'dotted.path=value'")
    names = path.strip().split(".")
    return _replace_at(cfg, names, raw.strip(), path.strip())


def _replace_at(obj: Any, names: list[str], raw: str, path: str) -> Any:
    fields = {f.name for f in dataclasses.fields(obj)} - {"overrides", "name"}
    if names[0] not in fields:
        raise KeyError(f"override {path!r}: {type(obj).__name__} has no field {names[0]!r}; valid: {sorted(fields)}")
    current = getattr(obj, names[0])
    if len(names) > 1:
        if not dataclasses.is_dataclass(current):
            raise KeyError(f"override {path!r}: {type(obj).__name__}.{names[0]} is a {type(current).__name__}, "
                           "not a config with fields")
        value = _replace_at(current, names[1:], raw, path)
    elif dataclasses.is_dataclass(current):
        raise ValueError(f"override {path!r}: {names[0]} is a {type(current).__name__}; set one of its fields "
                         f"({', '.join(f.name for f in dataclasses.fields(current))})")
    else:
        value = _parse_like(current, raw, path)
    return dataclasses.replace(obj, **{names[0]: value})


def _parse_like(current: Any, raw: str, path: str) -> Any:
    """``raw`` parsed to the type of ``current`` (the field's preset value)."""
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if current is None or value is None:
        return value
    ok = {bool: lambda v: isinstance(v, bool),
          int: lambda v: isinstance(v, int) and not isinstance(v, bool),
          float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
          str: lambda v: True,
          tuple: lambda v: isinstance(v, list)}
    kind = next((t for t in ok if isinstance(current, t)), None)
    if kind is str:
        return value if isinstance(value, str) else raw
    if kind is None or not ok[kind](value):
        raise ValueError(f"override {path!r}: expected a {type(current).__name__} like {json.dumps(current)}, "
                         f"got {raw!r}")
    if kind is tuple:
        return tuple(_parse_like(current[0], json.dumps(v), path) if current else v for v in value)
    return kind(value)


def _preset(preset: str) -> Config:
    return Config(
        name=preset,
        env=env_lib.PRESETS[preset],
        vision=vision_lib.PRESETS[preset],
        world_model=wm_lib.PRESETS[preset],
        policy=policy_lib.PRESETS[preset],
        value=value_lib.PRESETS[preset],
        steer=SteerConfig(),
        train=_TRAIN[preset],
    )
