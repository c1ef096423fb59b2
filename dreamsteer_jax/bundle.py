"""Checkpoint bundles: the four frozen models of a preset in one folder.

Layout::

    DIR/bundle.json     {"format_version", "preset", "config": Config.to_dict(), "components": [...]}
    DIR/tokenizer/      orbax parameter checkpoints (train.checkpoint.save_model)
    DIR/world_model/
    DIR/policy/
    DIR/value/

``load_bundle`` rebuilds each model from the preset's config and refuses a bundle whose stored
config differs from it (a mismatched checkpoint/config pair), naming the first differing field.
Bundled checkpoints ship inside the package under ``dreamsteer_jax/checkpoints/<preset>``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from flax import nnx

from dreamsteer_jax.configs import Config, get_config
from dreamsteer_jax.models import policy as policy_lib
from dreamsteer_jax.models import value as value_lib
from dreamsteer_jax.models import vision as vision_lib
from dreamsteer_jax.steer.pipeline import SteerParams, SteerSystem
from dreamsteer_jax.train import checkpoint
from dreamsteer_jax.train.tokenizer_train import load_tokenizer
from dreamsteer_jax.train.wm_train import load_world_model

FORMAT_VERSION = 1
COMPONENTS = ("tokenizer", "world_model", "policy", "value")
BUNDLED_DIR = Path(__file__).parent / "checkpoints"


def bundled_path(preset: str) -> Path:
    return BUNDLED_DIR / preset


def _first_difference(a: Any, b: Any, path: str = "config") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{path}.{k} (present in only one)"
            d = _first_difference(a[k], b[k], f"{path}.{k}")
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return None if a == b else f"{path}: bundle has {a!r}, preset has {b!r}"


def write_manifest(out: str | os.PathLike, cfg: Config, components=COMPONENTS, extra: dict | None = None) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format_version": FORMAT_VERSION, "preset": cfg.name, "config": json.loads(json.dumps(cfg.to_dict())),
                "components": list(components), **(extra or {})}
    tmp = out / ".bundle.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, out / "bundle.json")
    return out / "bundle.json"


def read_manifest(path: str | os.PathLike, cfg: Config) -> dict:
    p = Path(path) / "bundle.json"
    if not p.exists():
        raise FileNotFoundError(f"checkpoint bundle '{path}': no bundle.json")
    try:
        manifest = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"checkpoint bundle '{path}': bundle.json is not valid JSON ({e})") from e
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"checkpoint bundle '{path}': format_version expected {FORMAT_VERSION}, "
                         f"got {manifest.get('format_version')}")
    want = json.loads(json.dumps(cfg.to_dict()))
    for part in ("vision", "world_model", "policy", "value"):
        diff = _first_difference(manifest["config"].get(part), want[part], f"config.{part}")
        if diff:
            raise ValueError(f"checkpoint bundle '{path}' does not match preset {cfg.name!r}: {diff}")
    return manifest


def _load_module(cls, cfg, path: str):
    template = nnx.eval_shape(lambda: cls(cfg, rngs=nnx.Rngs(0)))
    return checkpoint.load_model(template, path)


def load_bundle(path: str | os.PathLike | None, preset: str) -> tuple[Config, SteerSystem, SteerParams]:
    """Loads a bundle (default: the one shipped for ``preset``) into a steering system."""
    cfg = get_config(preset)
    path = Path(path) if path is not None else bundled_path(preset)
    read_manifest(path, cfg)
    vision_params = load_tokenizer(cfg.vision, str(path / "tokenizer"))
    wm_params = load_world_model(cfg.world_model, str(path / "world_model"))
    policy, policy_params = policy_lib.FlowPolicy.from_model(
        _load_module(policy_lib.FlowPolicyModel, cfg.policy, str(path / "policy")))
    critic, value_params = value_lib.ValueCritic.from_model(
        _load_module(value_lib.ValueModel, cfg.value, str(path / "value")))
    system = SteerSystem(policy=policy, vision=vision_lib.ConvTokenizer(cfg.vision), value=critic)
    params = SteerParams(policy=policy_params, vision=vision_params, world_model=wm_params, value=value_params)
    return cfg, system, params


def has_bundle(path: str | os.PathLike | None, preset: str) -> bool:
    path = Path(path) if path is not None else bundled_path(preset)
    return (path / "bundle.json").exists() and all((path / c).is_dir() for c in COMPONENTS)


def random_bundle(preset: str, seed: int = 0) -> tuple[Config, SteerSystem, SteerParams]:
    """Randomly initialised models of a preset (tests, speed benchmarks)."""
    import jax

    from dreamsteer_jax.models import world_model as wm_lib

    cfg = get_config(preset)
    k = jax.random.split(jax.random.key(seed), 4)
    policy = policy_lib.FlowPolicy(cfg.policy)
    vision = vision_lib.ConvTokenizer(cfg.vision)
    critic = value_lib.ValueCritic(cfg.value)
    params = SteerParams(policy=policy.init(k[0]), vision=vision.init(k[1]),
                         world_model=wm_lib.init_world_model(cfg.world_model, k[2]), value=critic.init(k[3]))
    return cfg, SteerSystem(policy=policy, vision=vision, value=critic), params


