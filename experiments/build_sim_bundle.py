"""Builds the `sim` checkpoint bundle end to end on one GPU: data -> tokenizer -> policy -> world
model -> value -> bundle, then a first steered-vs-unsteered check on held-out objects.

    python experiments/build_sim_bundle.py --out runs/sim_bundle --results results

Data (all generated here with MJX; nothing is downloaded):
  policy data   noisy_expert demonstrations on `policy_train` (narrow: cubes only)
  world data    expert + noisy_expert + play + primitives + expert_branches on `world_train`
                (broad procedural objects, never the held-out ones; --world-kinds) plus the policy data;
                ``--world-tasks world_train world_named`` adds other instances of the held-out and
                instruction-following object categories (``sim.catalogue.named_variants``: the
                evaluated instances never, the policy data never)
The policy trains on the policy data only; tokenizer, value and world model on the world data.

Rebuilding part of a bundle: ``--components policy --base dreamsteer_jax/checkpoints/sim`` trains
only the policy (generating only the data it needs, with the whole budget) and takes the other
components from the base bundle. ``--warm-start`` continues the trained components from the base's
weights (e.g. ``--components world-model --base ... --warm-start`` trains the shipped world model on).
Writes `<results>/bundle_training.json` (+ .md) with data sizes, losses, PSNR and timings.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    out: str = "runs/sim_bundle"
    data: str = "runs/sim_data"
    results: str = "results"
    preset: str = "sim"
    seed: int = 0
    policy_episodes: int = 384
    # control steps recorded per policy demonstration (None: the preset's episode length; the
    # expert succeeds in about 45 steps, so 64 keeps every success and costs about half the simulation)
    policy_episode_steps: int | None = None
    # an existing policy dataset (`dreamsteer generate --kind noisy_expert ...`) to train on instead
    # of generating ``policy_episodes`` new ones
    policy_data: str | None = None
    world_episodes: int = 256  # per data kind
    # the world dataset's data kinds (sim.expert.POLICIES); the shipped bundle's world model was
    # trained before expert_branches existed, on the first four
    world_kinds: tuple[str, ...] = ("expert", "noisy_expert", "play", "primitives", "expert_branches")
    # the tasks the world data is generated on, ``world_episodes`` per kind on each (sim.tasks:
    # world_train = procedural objects, world_named = scaled, recoloured instances of the named
    # held-out / instruction-following categories, for the world model and the critic only)
    world_tasks: tuple[str, ...] = ("world_train",)
    # existing world datasets (e.g. the `world_world_train` folder of an earlier build's --data) to
    # train on instead of generating new ones (then --world-tasks is not used)
    world_data: tuple[str, ...] = ()
    # the world model also trains on the policy demonstrations; off: on the world data only (the
    # policy demos otherwise outnumber each world kind's episodes)
    world_model_policy_data: bool = True
    gen_batch: int = 128  # episodes simulated at once while generating data
    tokenizer_steps: int | None = None  # None: the preset's schedule
    policy_steps: int | None = None
    value_steps: int | None = None
    world_model_steps: int | None = None
    policy_batch_size: int | None = None  # None: the preset's batch size
    check_trials: int = 64  # per method, heldout_ood, for the first policy vs full comparison; 0 skips it
    # Wall budget (s) of the whole build: after data generation, what is left (minus
    # ``reserve_s`` for bundling) is shared among the components by ``TRAIN_SHARE``; a component
    # whose steps do not fit its share ends its schedule (annealed) at the step count that fits,
    # measured after a few steps, and stops at its share in any case (TrainConfig.time_limit_s).
    # None: no limit.
    budget_s: float | None = None
    reserve_s: float = 25.0  # seconds of --budget-s kept back for writing the bundle
    compact: bool = True  # store bundle parameters in bfloat16
    components: tuple[str, ...] = ("tokenizer", "policy", "value", "world-model")  # the ones trained here
    base: str | None = None  # bundle the components not trained here are copied from
    # the components trained here continue from --base's weights (fresh optimizer and schedule;
    # the world model's curriculum continues at the base's step count) instead of a fresh init
    warm_start: bool = False
    # "path=value" edits of the preset for the components trained here (configs.get_config), e.g.
    # --override policy.target_loss_weight=1.0; the bundle records them and load_bundle re-applies them
    override: tuple[str, ...] = ()


# Shares of the training time when a budget is set (about what each took on one H100).
TRAIN_SHARE = {"tokenizer": 0.08, "policy": 0.32, "value": 0.2, "world-model": 0.4}


def main(args: Args) -> None:
    import jax

    from dreamsteer_jax.bundle import compact_bundle, read_manifest
    from dreamsteer_jax.configs import get_config
    from dreamsteer_jax.data.generate import generate_dataset
    from dreamsteer_jax.data.shards import read_manifest as read_data_manifest
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.train.entry import COMPONENT_DIRS, finalize_bundle, train_component

    t_start = time.time()
    unknown = set(args.components) - set(TRAIN_SHARE)
    if unknown or not args.components:
        raise ValueError(f"--components: expected a non-empty subset of {sorted(TRAIN_SHARE)}, got {args.components}")
    if (set(args.components) != set(TRAIN_SHARE) or args.warm_start) and args.base is None:
        raise ValueError("--base: needed when --components does not train all four (the rest comes from it) "
                         "and for --warm-start")
    from dreamsteer_jax.sim.expert import POLICIES
    from dreamsteer_jax.sim.tasks import get_task

    bad_kinds = [k for k in args.world_kinds if k not in POLICIES]
    if bad_kinds or not args.world_kinds:
        raise ValueError(f"--world-kinds: expected data kinds among {sorted(POLICIES)}, got {list(args.world_kinds)}")
    if not args.world_tasks:
        raise ValueError("--world-tasks: expected at least one task, got none")
    for task in args.world_tasks:
        get_task(task)  # unknown names fail here, before any data is generated
    rows = []
    data = Path(args.data)
    # (kinds, task, episodes, role, reused folder or None); the list index seeds the generation
    specs = [(("noisy_expert",), "policy_train", args.policy_episodes, "policy", args.policy_data)]
    if args.world_data:
        specs += [(args.world_kinds, "", 0, "world", d) for d in args.world_data]
    else:
        specs += [(args.world_kinds, task, args.world_episodes * len(args.world_kinds), "world", None)
                  for task in args.world_tasks]
    # the datasets each trained component reads; only those are generated (or reused)
    reads = {"policy": {"policy"}, "tokenizer": {"world", "policy"}, "value": {"world", "policy"},
             "world-model": {"world", "policy"} if args.world_model_policy_data else {"world"}}
    needed = set().union(*(reads[c] for c in args.components))
    dirs = {}
    for i, (kind, task, n, role, reuse) in enumerate(specs):  # i seeds the generation: stable whatever is skipped
        if role not in needed:
            continue
        t0 = time.time()
        if reuse is not None:
            d, m = Path(reuse), read_data_manifest(reuse)
            stage = f"reuse {reuse}"
        else:
            d = data / f"{role}_{task.replace('/', '_')}"
            if d.exists():
                shutil.rmtree(d)
            m = generate_dataset(kind, task, n, str(d), preset=args.preset, seed=args.seed * 100 + i,
                                 batch=args.gen_batch, steps=args.policy_episode_steps if role == "policy" else None)
            stage = f"generate {'+'.join(kind)}/{task}"
        dirs.setdefault(role, []).append(str(d))
        succ = _episode_success_rate(str(d))
        rows.append({"stage": stage, "episodes": m["episodes"], "success_rate": succ,
                     "wall_s": time.time() - t0})
        print(rows[-1], flush=True)
    world = dirs.get("world", []) + dirs.get("policy", [])
    wm_data = world if args.world_model_policy_data else dirs.get("world", [])
    out = args.out
    # components not trained here come from the base bundle, before training: value and world
    # model train on the (possibly copied) tokenizer's latents
    copied = [COMPONENT_DIRS[c] for c in TRAIN_SHARE if c not in args.components]
    cfg = get_config(args.preset, args.override)
    # copied components must match this run's config; warm-started ones are read with the base's
    # own config and may gain parameters (bundle.warm_start_component checks them)
    base_manifest = read_manifest(args.base, cfg, copied) if args.base is not None else {}
    _copy_components(args.base, out, cfg, copied, base_manifest.get("param_dtype", "float32"))
    steps = {"tokenizer": args.tokenizer_steps, "policy": args.policy_steps, "value": args.value_steps,
             "world-model": args.world_model_steps}
    # the world model before the value: with value.imagined_pair_fraction > 0 the value trains on
    # the imagination of the world model in ``out`` (trained here or copied from the base)
    order = tuple((c, ds) for c, ds in (("tokenizer", world), ("policy", dirs.get("policy", [])),
                                         ("world-model", wm_data), ("value", world)) if c in args.components)
    trained_steps = {}
    for i, (component, ds) in enumerate(order):
        t0 = time.time()
        limit = None
        if args.budget_s is not None:
            left = args.budget_s - args.reserve_s - (t0 - t_start)
            limit = max(left, 10.0) * TRAIN_SHARE[component] / sum(TRAIN_SHARE[c] for c, _ in order[i:])
        batch = args.policy_batch_size if component == "policy" else None
        key = COMPONENT_DIRS[component]
        warm = {"init_from": args.base, "init_step": _trained_steps(base_manifest, key)} if args.warm_start else {}
        history = train_component(component, args.preset, ds, out, steps=steps[component], batch_size=batch,
                                  seed=args.seed, time_limit_s=limit, overrides=args.override, **warm)
        last = history[-1] if history else {}
        trained_steps[key] = last.get("step")
        rows.append({"stage": f"train {component}", "steps": last.get("step"), "time_limit_s": limit, **warm,
                     "loss": last.get("loss"),
                     "steps_per_s": last.get("steps_per_s"), "wall_s": time.time() - t0,
                     **({"psnr_train": last["psnr"]} if "psnr" in last else {})})
        print(rows[-1], flush=True)
    shutil.rmtree(Path(out) / "runs", ignore_errors=True)  # resumable run state; the bundle keeps parameters
    finalize_bundle(out, args.preset, extra={"data": {r: [Path(p).name for p in ps] for r, ps in dirs.items()},
                                             "trained": list(args.components),
                                             "trained_on": jax.devices()[0].device_kind,
                                             "steps": trained_steps,
                                             **({"warm_started": {c: _trained_steps(base_manifest, c)
                                                                  for c in trained_steps}} if args.warm_start else {}),
                                             **(_base_provenance(base_manifest, copied) if copied else {})},
                    overrides=args.override)
    if args.compact:
        compact_bundle(out, args.preset)
    check = _first_check(out, args.preset, args.check_trials, args.seed) if args.check_trials else []
    rows += check
    for r in check:
        print(r, flush=True)
    summary = {"bundle_mb": _size_mb(out),
               "check": {r["method"]: r["rate"] for r in check}}
    meta = run_meta("bundle_training", args.preset, args.seed, wall_s=time.time() - t_start,
                    config=dataclasses.asdict(args))
    write_results("bundle_training", rows, summary, meta, args.results)


def _trained_steps(manifest: dict, key: str) -> int:
    """Steps the bundle described by ``manifest`` trained component ``key`` (its folder name,
    e.g. ``world_model``) for in total: its own ``steps`` record plus the steps it was warm-started
    from, else the record of the base it copied the component from, and so on down the chain of
    bases (a component copied through several rebuilds is recorded only where it was trained; 0
    when no record says)."""
    record = manifest
    while record:
        if key in record.get("steps", {}):
            return int(record["steps"][key]) + int(record.get("warm_started", {}).get(key, 0))
        record = record.get("base", {})
    return 0


def _base_provenance(base_manifest: dict, copied: list[str]) -> dict:
    """What the manifest says about the components copied from the base bundle: their names and
    the base manifest's own record of how it was trained (without its config)."""
    return {"copied_from_base": copied,
            "base": {k: v for k, v in base_manifest.items() if k not in ("config", "format_version", "components")}}


def _copy_components(base: str | None, out: str, cfg, components: list[str], stored: str) -> None:
    """Writes ``components`` of the bundle at ``base`` (parameters stored as ``stored``) into
    ``out`` as float32 parameters (the build's own format, compacted with the rest at the end),
    replacing any left at ``out``."""
    from dreamsteer_jax.bundle import load_component
    from dreamsteer_jax.train import checkpoint

    for c in components:
        checkpoint.save_model(load_component(base, cfg, c, stored), str(Path(out) / c))


def _episode_success_rate(path: str) -> float:
    import numpy as np

    from dreamsteer_jax.data.shards import load_shard, read_manifest

    m = read_manifest(path)
    succ = [np.asarray(load_shard(path, s["name"])[0]["episode_success"]) for s in m["shards"]]
    return float(np.concatenate(succ).mean())


def _first_check(bundle: str, preset: str, trials: int, seed: int) -> list[dict]:
    """policy vs full on heldout_ood, both in one compiled batch (per-episode traced methods)."""
    import numpy as np

    from dreamsteer_jax.bundle import load_bundle
    from dreamsteer_jax.eval.closed_loop import run_episodes
    from dreamsteer_jax.eval.metrics import rate_row
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.steer.pipeline import SteerConfig, method

    cfg, system, params = load_bundle(bundle, preset)
    env = make_env("heldout_ood", cfg.env)
    names = ["policy", "full"]
    methods = [method(n)[1] for n in names for _ in range(trials)]
    t0 = time.time()
    res = run_episodes(env, system, params, SteerConfig(scorer="world_model"), cfg.execute_steps,
                       text_lib.Tokenizer.from_config(cfg.policy.text), methods, len(methods), seed=seed,
                       batch=len(methods), rng_index=np.tile(np.arange(trials), len(names)))
    wall = time.time() - t0
    rows = []
    for i, n in enumerate(names):
        s = res.success[i * trials:(i + 1) * trials]
        rows.append({"stage": "first check heldout_ood", "method": n, **rate_row(int(s.sum()), trials),
                     "wall_s": wall})
    return rows


def _size_mb(path: str) -> float:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file()) / 2**20


if __name__ == "__main__":
    main(tyro.cli(Args))
