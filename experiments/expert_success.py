"""Scripted-expert success per task and object (issue: the tasks are solvable).

    python experiments/expert_success.py --episodes 64 --preset sim

Writes results/expert_success.json (+ .md): one row per (task, object) with Wilson 95% CIs.
"""

from __future__ import annotations

import dataclasses
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    tasks: tuple[str, ...] = ("policy_train", "heldout_ood", "instruction_following")
    episodes: int = 64
    preset: str = "sim"
    seed: int = 0
    noise: float = 0.0  # scale of the noisy-expert preset (0 = deterministic expert)
    results: str = "results"


def main(args: Args) -> None:
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.sim.expert import evaluate_expert

    t0 = time.time()
    rows, summary = [], {}
    for task in args.tasks:
        t1 = time.time()
        res = evaluate_expert(task, episodes=args.episodes, seed=args.seed, preset=args.preset, noise=args.noise)
        for obj, r in res["per_object"].items():
            rows.append({"method": "expert", "task": task, "object": obj, **r})
        rows.append({"method": "expert", "task": task, "object": "ALL", **res["overall"], "wall_s": time.time() - t1})
        summary[task] = res["overall"]["rate"]
        print(rows[-1], flush=True)
    write_results("expert_success", rows, summary,
                  run_meta("expert_success", args.preset, args.seed, time.time() - t0, config=dataclasses.asdict(args)),
                  args.results)


if __name__ == "__main__":
    main(tyro.cli(Args))
