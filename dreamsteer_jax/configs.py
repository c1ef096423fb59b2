"""One frozen ``Config`` per preset, assembled from the modules' own configs.

Presets: ``tiny`` (unit tests, CI, CPU), ``sim`` (the simulated benchmark and bundled checkpoints),
``paper`` (the paper's sizes, for speed benchmarks with random weights). Every module owns its
dataclass and its ``PRESETS``; this file only groups them, so one preset name sizes everything
consistently. Override fields with ``dataclasses.replace`` or from the command line (tyro).
"""

from __future__ import annotations

import dataclasses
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
        wm_loss=wm_losses.WMLossConfig(h_rollout=4, tf_only_steps=800, ramp_steps=800, max_open_loop_fraction=0.5),
        wm_window=8,
    ),
    "paper": TrainSchedule(
        tokenizer=trainer.PRESETS["paper"], world_model=trainer.PRESETS["paper"], policy=trainer.PRESETS["paper"],
        value=trainer.PRESETS["paper"], wm_loss=wm_losses.PRESETS["paper"], wm_window=16,
    ),
}


def get_config(preset: str) -> Config:
    """The named preset; raises KeyError listing the valid names."""
    if preset not in PRESET_NAMES:
        raise KeyError(f"preset {preset!r} unknown; valid: {list(PRESET_NAMES)}")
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
