"""The ``dreamsteer`` command: demo, expert, generate, train, eval.

Each subcommand is a function whose typed arguments tyro turns into flags
(``dreamsteer <cmd> --help`` lists them). Heavy imports happen inside the commands so that
``--help`` is instant.
"""

from __future__ import annotations

import json as json_lib
import sys
from typing import Literal, Optional

import tyro

Preset = Literal["tiny", "sim", "paper"]
Model = Literal["tokenizer", "world-model", "policy", "value"]
Kind = Literal["expert", "noisy_expert", "play", "primitives", "expert_branches"]
Method = Literal["policy", "policy+steer", "full", "random", "primitives+steer", "oracle_world", "oracle_all"]


def demo(preset: Preset = "sim", episodes: int = 3, out: str = "demo_out", seed: int = 0,
         checkpoints: Optional[str] = None, task: str = "heldout_ood", max_steps: Optional[int] = 60) -> None:
    """The main job: ``episodes`` paired steered vs unsteered episodes (the same scenes; 3 pairs take
    about 155 s on 2 CPU cores, 250 s on a first run that compiles) with the bundled checkpoints (or the
    scripted expert when none are bundled for the preset); prints a table and writes a video of
    the real view beside the candidates' imagined futures under ``out``."""
    from dreamsteer_jax.eval.demo import run_demo

    run_demo(preset=preset, episodes=episodes, out=out, seed=seed, checkpoints=checkpoints, task=task,
             max_steps=max_steps)


def expert(task: str = "policy_train", episodes: int = 64, seed: int = 0, preset: Preset = "tiny",
           noise: float = 0.0, objects: Optional[str] = None, json: bool = False) -> None:
    """Runs the privileged scripted expert; prints success overall and per object."""
    from dreamsteer_jax.eval.report import print_rate_table
    from dreamsteer_jax.sim.expert import evaluate_expert

    result = evaluate_expert(task, episodes=episodes, seed=seed, preset=preset, noise=noise, objects=objects)
    if json:
        print(json_lib.dumps(result, indent=1))
    else:
        print_rate_table(f"expert on {task} ({episodes} episodes, preset {preset})", result)


def generate(kind: Kind = "expert", split: str = "policy_train", episodes: int = 64, out: str = "data_out/expert",
             preset: Preset = "tiny", seed: int = 0, batch: int = 64, objects: Optional[str] = None,
             steps: Optional[int] = None) -> None:
    """Runs batched MJX episodes of a data policy and writes a sharded dataset to ``out``
    (``steps``: control steps per episode; default the preset's episode length)."""
    from dreamsteer_jax.data.generate import generate_dataset

    manifest = generate_dataset(kind=kind, task=split, episodes=episodes, out=out, preset=preset, seed=seed,
                                batch=batch, objects=objects, steps=steps)
    print(f"wrote {manifest['episodes']} episodes in {len(manifest['shards'])} shards to {out}")


def train(model: tyro.conf.Positional[Model], preset: Preset = "tiny", data: tuple[str, ...] = (),
          out: str = "runs/model", steps: Optional[int] = None, batch_size: Optional[int] = None,
          tokenizer: Optional[str] = None, seed: int = 0, override: tuple[str, ...] = ()) -> None:
    """Trains one component (tokenizer, world-model, policy, value) on dataset folders ``data``.
    Resumes from the latest checkpoint in ``out``. ``--override path=value ...`` edits the preset's
    config, e.g. ``--override policy.target_loss_weight=1.0 train.policy.lr=1e-4``. Updates
    ``out/bundle.json``: once all four components are trained into ``out`` it is a bundle for
    ``--checkpoints`` (recording the overrides, which loading re-applies)."""
    from dreamsteer_jax.train.entry import COMPONENT_DIRS, train_component, update_bundle_manifest

    train_component(model, preset=preset, data=list(data), out=out, steps=steps, batch_size=batch_size,
                    tokenizer=tokenizer, seed=seed, overrides=override)
    update_bundle_manifest(out, preset, override, trained=COMPONENT_DIRS[model])


def eval(method: Method = "full", task: str = "heldout_ood", trials: int = 16, preset: Preset = "tiny",  # noqa: A001
         checkpoints: Optional[str] = None, seed: int = 0, num_samples: int = 5, json: bool = False,
         out: Optional[str] = None, override: tuple[str, ...] = ()) -> None:
    """Closed-loop episodes of one method on one task; per-object success with Wilson CIs.
    ``--override path=value ...`` edits the bundle's config for this run, e.g.
    ``--override steer.primitive_displacement=0.05 execute_steps=3`` (model fields are refused)."""
    if trials < 1:
        raise ValueError(f"eval --trials: expected >= 1, got {trials}")
    if num_samples < 1:
        raise ValueError(f"eval --num-samples: expected >= 1, got {num_samples}")
    from dreamsteer_jax.eval.closed_loop import evaluate_method
    from dreamsteer_jax.eval.report import print_rate_table

    result = evaluate_method(method=method, task=task, trials=trials, preset=preset, checkpoints=checkpoints,
                             seed=seed, num_samples=num_samples, out=out, overrides=override)
    if json:
        print(json_lib.dumps(result, indent=1))
    else:
        print_rate_table(f"{method} on {task} ({trials} trials, preset {preset})", result)


def import_data(src: str, out: str, image_size: int = 32, views: tuple[str, ...] = (),
                joint_pos: Optional[str] = "observation.state:0:7", gripper: Optional[str] = "observation.state:7:8",
                gripper_kind: Literal["closure", "width"] = "closure", ee_pos: Optional[str] = None,
                ee_quat: Optional[str] = None, target_hz: float = 10.0, episodes: Optional[tuple[int, ...]] = None,
                kind: str = "noisy_expert", fk: bool = True) -> None:
    """Converts a LeRobot v2 dataset folder ``src`` into a dataset folder ``out`` for
    ``dreamsteer train`` (docs/adapters.md). ``views``: ``left=observation.images.top ...``;
    columns as ``key`` or ``key:start:stop``."""
    from dreamsteer_jax.data.lerobot import FieldMap, convert_lerobot, parse_source

    pairs = [v.split("=", 1) for v in views]
    if any(len(p) != 2 for p in pairs):
        raise SystemExit(f"--views: expected VIEW=IMAGE_KEY entries, got {list(views)}")
    src_of = lambda spec: None if spec in (None, "", "none") else parse_source(spec)  # noqa: E731
    fm = FieldMap(views=dict(pairs), joint_pos=src_of(joint_pos), gripper=src_of(gripper), gripper_kind=gripper_kind,
                  ee_pos=src_of(ee_pos), ee_quat=src_of(ee_quat))
    manifest = convert_lerobot(src, out, fm, image_size=image_size, episodes=episodes, kind=kind, fk=fk,
                               target_hz=target_hz, progress=True)
    print(f"wrote {manifest['episodes']} episodes in {len(manifest['shards'])} shards to {out} "
          f"(defaults used: {', '.join(manifest['config'].get('defaults', [])) or 'none'})")


COMMANDS = {"demo": demo, "expert": expert, "generate": generate, "train": train, "eval": eval,
            "import-data": import_data}


def _enable_compile_cache() -> None:
    """JAX's persistent compilation cache (compiling the MJX step dominates short CPU runs)."""
    import os

    import jax

    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "dreamsteer_jax", "jax_cache")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv: list[str] | None = None) -> None:
    _enable_compile_cache()
    tyro.extras.subcommand_cli_from_dict(COMMANDS, args=sys.argv[1:] if argv is None else argv,
                                         description=__doc__.splitlines()[0])


if __name__ == "__main__":
    main()
