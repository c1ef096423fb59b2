"""Checkpoint bundles: the four frozen models of a preset in one folder.

Layout::

    DIR/bundle.json     {"format_version", "preset", "config": Config.to_dict(), "components": [...]}
    DIR/tokenizer/      orbax parameter checkpoints (train.checkpoint.save_model)
    DIR/world_model/
    DIR/policy/
    DIR/value/

``load_bundle`` rebuilds each model from the preset's config, with the overrides the bundle was
trained with (``Config.overrides``, recorded in its manifest) re-applied, and refuses a bundle whose
stored config differs from that (a mismatched checkpoint/config pair), naming the first differing field.
Bundled checkpoints ship inside the package under ``dreamsteer_jax/checkpoints/<preset>``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx, traverse_util

from dreamsteer_jax.configs import Config, get_config
from dreamsteer_jax.manifests import read_versioned_json, write_json_atomic
from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models import policy as policy_lib
from dreamsteer_jax.models import value as value_lib
from dreamsteer_jax.models import vision as vision_lib
from dreamsteer_jax.steer.pipeline import SteerParams, SteerSystem
from dreamsteer_jax.models import world_model as wm_lib
from dreamsteer_jax.train import checkpoint

FORMAT_VERSION = 1
COMPONENTS = ("tokenizer", "world_model", "policy", "value")
BUNDLED_DIR = Path(__file__).parent / "checkpoints"


def bundled_path(preset: str) -> Path:
    return BUNDLED_DIR / preset


def _field_default(field: dataclasses.Field) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return dataclasses.MISSING


def config_difference(stored: Any, current: Any, path: str = "config",
                      sides: tuple[str, str] = ("bundle", "preset")) -> str | None:
    """The first config field, at any depth, where a stored config (JSON: a bundle's manifest, or
    ``dataclasses.asdict`` of a config) and a current one (a config dataclass) differ, as
    ``"<path>: <sides[0]> has <stored>, <sides[1]> has <current>"``; None when they match. A field
    the stored config does not record was added to the code after it was written: it matches when
    the current value is that field's default (the behaviour the bundle was trained with)."""
    if dataclasses.is_dataclass(current) and isinstance(stored, dict):
        fields = {f.name: f for f in dataclasses.fields(current)}
        extra = sorted(set(stored) - set(fields))
        if extra:
            return f"{path}.{extra[0]} (in the {sides[0]} only)"
        for name, field in sorted(fields.items()):
            value = getattr(current, name)
            if name not in stored:
                if value == _field_default(field):
                    continue
                return f"{path}.{name}: the {sides[0]} predates this field, the {sides[1]} sets {value!r}"
            d = config_difference(stored[name], value, f"{path}.{name}", sides)
            if d:
                return d
        return None
    current = json.loads(json.dumps(current))  # tuples -> lists, as stored
    return None if stored == current else f"{path}: {sides[0]} has {stored!r}, {sides[1]} has {current!r}"


def write_manifest(out: str | os.PathLike, cfg: Config, components=COMPONENTS, extra: dict | None = None) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format_version": FORMAT_VERSION, "preset": cfg.name, "config": json.loads(json.dumps(cfg.to_dict())),
                "components": list(components), **(extra or {})}
    return write_json_atomic(out / "bundle.json", manifest)


def manifest_records(manifest: dict) -> dict:
    """What a manifest records besides its format, preset, config and component list
    (provenance, ``param_dtype``): the part a rewritten manifest keeps."""
    return {k: v for k, v in manifest.items() if k not in ("format_version", "preset", "config", "components")}


CONFIG_PART = {"tokenizer": "vision", "world_model": "world_model", "policy": "policy", "value": "value"}


def read_manifest(path: str | os.PathLike, cfg: Config, components: tuple[str, ...] | list[str] = COMPONENTS) -> dict:
    """The bundle's manifest, after checking that the config of each of ``components`` (default:
    all) matches ``cfg``'s; the others may differ (a bundle whose policy is being retrained with
    a changed policy config can still lend its tokenizer, world model and value)."""
    manifest = read_versioned_json(path, "bundle.json", FORMAT_VERSION, "checkpoint bundle")
    for part in (CONFIG_PART[c] for c in components):
        diff = config_difference(manifest["config"].get(part), getattr(cfg, part), f"config.{part}")
        if diff:
            raise ValueError(f"checkpoint bundle '{path}' does not match preset {cfg.name!r}: {diff}")
    return manifest


def cast_module_params(module: nnx.Module, dtype) -> nnx.Module:
    """Casts a module's floating ``nnx.Param`` leaves (concrete arrays or abstract shapes) to
    ``dtype`` in place; statistics and other variables keep their dtype."""
    params = nnx.state(module, nnx.Param)

    def cast(x):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            return x
        return jax.ShapeDtypeStruct(x.shape, dtype) if isinstance(x, jax.ShapeDtypeStruct) else x.astype(dtype)

    nnx.update(module, jax.tree.map(cast, params))
    return module


MODULES = {"tokenizer": vision_lib.ConvTokenizerNet, "world_model": wm_lib.WorldModel,
           "policy": policy_lib.FlowPolicyModel, "value": value_lib.ValueModel}


def _component_cfg(cfg: Config, component: str):
    return getattr(cfg, CONFIG_PART[component])


def load_component(path: str | os.PathLike, cfg: Config, component: str, stored_dtype: str | None = None
                   ) -> nnx.Module:
    """One trained module of a bundle, as float32 (bundles may store parameters in bfloat16).
    ``stored_dtype``: the bundle's ``param_dtype``; None reads it from the manifest."""
    if stored_dtype is None:
        stored_dtype = read_manifest(path, cfg, (component,)).get("param_dtype", "float32")
    cls, ccfg = MODULES[component], _component_cfg(cfg, component)
    template = cast_module_params(nnx.eval_shape(lambda: cls(ccfg, rngs=nnx.Rngs(0))), jnp.dtype(stored_dtype))
    return cast_module_params(checkpoint.load_model(template, str(Path(path) / component)), jnp.float32)


def warm_start_component(path: str | os.PathLike, preset: str, cfg: Config, component: str) -> nnx.Module:
    """A bundle's trained ``component`` as a module of ``cfg``'s config, to train on (warm start).

    The bundle's model is read with the config it was built with. Where ``cfg`` adds parameters
    that model lacks (a switch such as ``world_model.patch_embed``), they keep ``cfg``'s initial
    values; every parameter the bundle has must exist in ``cfg``'s model with the same shape
    (ValueError naming it otherwise)."""
    base_cfg = bundle_config(path, preset)
    trained = load_component(path, base_cfg, component)
    if _component_cfg(base_cfg, component) == _component_cfg(cfg, component):
        return trained
    fresh = MODULES[component](_component_cfg(cfg, component), rngs=nnx.Rngs(0))
    state = nnx.state(fresh, nnx.Param)
    # tuple keys: layer lists give integer path entries (the value model's conv stack)
    new = traverse_util.flatten_dict(nnx.to_pure_dict(state))
    old = traverse_util.flatten_dict(nnx.to_pure_dict(nnx.state(trained, nnx.Param)))
    for key, value in old.items():
        name = ".".join(map(str, key))
        if key not in new:
            raise ValueError(f"warm start from '{path}': {component} parameter {name} has no place in the new config")
        if new[key].shape != value.shape:
            raise ValueError(f"warm start from '{path}': {component} parameter {name}: "
                             f"expected shape {new[key].shape}, the bundle has {value.shape}")
    nnx.replace_by_pure_dict(state, traverse_util.unflatten_dict({**new, **old}))
    nnx.update(fresh, state)
    return fresh


def bundle_config(path: str | os.PathLike, preset: str, overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """The config the bundle at ``path`` was built with: ``preset`` plus the overrides its manifest
    records, then ``overrides`` (e.g. steering settings for this run; one that changes a model's
    config is refused when the bundle is read)."""
    manifest = read_versioned_json(path, "bundle.json", FORMAT_VERSION, "checkpoint bundle")
    return get_config(preset, (*manifest["config"].get("overrides", ()), *overrides))


def compact_bundle(path: str | os.PathLike, preset: str, dtype: str = "bfloat16") -> None:
    """Rewrites a float32 bundle's parameters in ``dtype`` (halves the size of shipped checkpoints)."""
    cfg = bundle_config(path, preset)
    manifest = read_manifest(path, cfg)
    stored = manifest.get("param_dtype", "float32")
    for component in COMPONENTS:
        module = cast_module_params(load_component(path, cfg, component, stored), jnp.dtype(dtype))
        checkpoint.save_model(module, str(Path(path) / component))
    write_manifest(path, cfg, extra={**manifest_records(manifest), "param_dtype": dtype})


def load_modules(path: str | os.PathLike | None, preset: str, overrides: tuple[str, ...] | list[str] = ()
                 ) -> tuple[Config, dict[str, nnx.Module]]:
    """The bundle's config (``bundle_config``, ``overrides`` on top) and each of its ``COMPONENTS`` as a
    float32 module (``load_component``); default path: the one shipped for ``preset``."""
    path = Path(path) if path is not None else bundled_path(preset)
    cfg = bundle_config(path, preset, overrides)
    stored = read_manifest(path, cfg).get("param_dtype", "float32")
    return cfg, {c: load_component(path, cfg, c, stored) for c in COMPONENTS}


def load_bundle(path: str | os.PathLike | None, preset: str, overrides: tuple[str, ...] | list[str] = ()
                ) -> tuple[Config, SteerSystem, SteerParams]:
    """Loads a bundle (default: the one shipped for ``preset``) into a steering system, with the
    config it was built with (``bundle_config``; ``overrides`` are applied on top)."""
    cfg, modules = load_modules(path, preset, overrides)
    policy, policy_params = policy_lib.FlowPolicy.from_model(modules["policy"])
    critic, value_params = value_lib.ValueCritic.from_model(modules["value"])
    system = SteerSystem(policy=policy, vision=vision_lib.ConvTokenizer(cfg.vision), value=critic)
    params = SteerParams(policy=policy_params, vision=ModelParams.of(modules["tokenizer"]),
                         world_model=ModelParams.of(modules["world_model"]), value=value_params)
    return cfg, system, params


def fingerprint(path: str | os.PathLike | None, preset: str) -> str:
    """Short sha256 over every file of a bundle folder (default: the shipped one of ``preset``),
    relative paths and contents: names the exact weights a results file was measured with, wherever
    the folder was copied to."""
    import hashlib

    root = Path(path) if path is not None else bundled_path(preset)
    digest = hashlib.sha256()
    for f in sorted(q for q in root.rglob("*") if q.is_file()):
        digest.update(f.relative_to(root).as_posix().encode() + b"\0")
        digest.update(f.read_bytes())
    return digest.hexdigest()[:16]


def differing_components(a: str | os.PathLike | None, b: str | os.PathLike | None, preset: str) -> list[str]:
    """The ``COMPONENTS`` in which two bundles (None: the shipped one of ``preset``) differ: in any
    parameter array (compared exactly, after loading as float32) or in the component's config. Bundle
    files differ whenever a component is saved again, so ``fingerprint`` alone cannot tell whether
    a table row measured on one bundle holds for another; a method that reads none of the returned
    components runs the same on both."""
    import numpy as np

    (cfg_a, mods_a), (cfg_b, mods_b) = load_modules(a, preset), load_modules(b, preset)
    out = []
    for c in COMPONENTS:
        la, lb = jax.tree.leaves(nnx.state(mods_a[c])), jax.tree.leaves(nnx.state(mods_b[c]))
        same = (_component_cfg(cfg_a, c) == _component_cfg(cfg_b, c) and len(la) == len(lb)
                and all(x.shape == y.shape and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))
        if not same:
            out.append(c)
    return out


def has_bundle(path: str | os.PathLike | None, preset: str) -> bool:
    path = Path(path) if path is not None else bundled_path(preset)
    return (path / "bundle.json").exists() and all((path / c).is_dir() for c in COMPONENTS)


def random_bundle(preset: str, seed: int = 0, overrides: tuple[str, ...] | list[str] = ()
                  ) -> tuple[Config, SteerSystem, SteerParams]:
    """Randomly initialised models of a preset with ``overrides`` (``configs.get_config``; tests,
    speed benchmarks)."""
    cfg = get_config(preset, overrides)
    k = jax.random.split(jax.random.key(seed), 4)
    policy = policy_lib.FlowPolicy(cfg.policy)
    vision = vision_lib.ConvTokenizer(cfg.vision)
    critic = value_lib.ValueCritic(cfg.value)
    params = SteerParams(policy=policy.init(k[0]), vision=vision.init(k[1]),
                         world_model=wm_lib.init_world_model(cfg.world_model, k[2]), value=critic.init(k[3]))
    return cfg, SteerSystem(policy=policy, vision=vision, value=critic), params


def load_bundle_or_random(path: str | os.PathLike | None, preset: str) -> tuple[Config, SteerSystem, SteerParams]:
    """``load_bundle`` where ``path`` (default: the shipped bundle of ``preset``) holds one, else
    ``random_bundle(preset)``; says which it used (notebooks, which must also run without one)."""
    if has_bundle(path, preset):
        print(f"loaded the {preset} bundle from {path or 'the package'}")
        return load_bundle(path, preset)
    print(f"no {preset} bundle: random weights (imagined frames are noise, scores meaningless)")
    return random_bundle(preset)


def save_random_bundle(out: str | os.PathLike, preset: str, seed: int = 0, overrides: tuple[str, ...] = ()) -> Path:
    """Writes randomly initialised models of ``preset`` (with ``overrides``) as a bundle folder at
    ``out`` (smoke runs and tests of the ``--checkpoints`` path, e.g. ``dreamsteer eval --preset tiny``)."""
    cfg = get_config(preset, overrides)
    keys = jax.random.split(jax.random.key(seed), len(COMPONENTS))
    for key, component in zip(keys, COMPONENTS):
        module = MODULES[component](_component_cfg(cfg, component), rngs=nnx.Rngs(key))
        checkpoint.save_model(module, str(Path(out) / component))
    return write_manifest(out, cfg, extra={"random_weights": True, "seed": seed})
