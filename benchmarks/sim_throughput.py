"""Simulator throughput: control steps per second, physics only and physics + render.

    python benchmarks/sim_throughput.py --batches 1 16 64            # CPU
    python benchmarks/sim_throughput.py --batches 1024 4096          # GPU
    python benchmarks/sim_throughput.py --variants physics+render    # one variant only

One control step = IK + ``substeps`` MJX physics steps (0.1 s of simulated time at 10 Hz);
"+render" adds the three 64x64 views of the `sim` preset each control step. Timed: ``steps``
jitted control steps (a ``lax.scan``) after one warm-up call, ``block_until_ready``; median of
``repeats``. Anchor (MuJoCo Playground, MJX Panda pick, one RTX 4090, 1024 envs): about 64k
env-steps/s state-only and 37k at 64 px, where one of its env steps is 4 physics steps (ctrl
0.02 s, sim 0.005 s); ours are 20 physics steps, so physics steps/s are printed too.
Writes results/sim_throughput.json (+ .md).
"""

from __future__ import annotations

import dataclasses
import time

import tyro

VARIANTS = ("physics", "physics+render")


@dataclasses.dataclass(frozen=True)
class Args:
    batches: tuple[int, ...] = (1, 16, 64)
    task: str = "policy_train"
    preset: str = "sim"
    steps: int = 20
    repeats: int = 3
    seed: int = 0
    variants: tuple[str, ...] = VARIANTS  # measured in this order (each batch compiles ~25 s on a GPU)
    results: str = "results"

    def __post_init__(self):
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or not self.variants:
            raise ValueError(f"--variants: expected a non-empty subset of {list(VARIANTS)}, got {list(self.variants)}")


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.sim.env import make_env

    env = make_env(args.task, args.preset)
    t_start = time.time()
    rows = []
    summary = {"substeps_per_control_step": env.cfg.substeps, "views": list(env.cfg.render.views),
               "image": [env.cfg.render.height, env.cfg.render.width],
               "anchor_playground_rtx4090_1024": {"state_env_steps_per_s": 64000, "pixels64_env_steps_per_s": 37000,
                                                  "physics_steps_per_env_step": 4}}

    def write():  # after every row: a run cut short by its time limit keeps what it measured
        write_results("sim_throughput", rows, summary,
                      run_meta("sim_throughput", args.preset, args.seed, time.time() - t_start,
                               config=dataclasses.asdict(args)),
                      args.results, columns=["variant", "batch", "control_steps_per_s", "physics_steps_per_s",
                                             "median_ms", "p90_ms", "compile_s"])

    for variant in args.variants:
        render = variant == "physics+render"

        def rollout(states, actions):
            def body(s, a):
                s = jax.vmap(env.step)(s, a)
                img = jax.vmap(env.observe)(s).images if render else jnp.zeros((), jnp.uint8)
                return s, jnp.sum(img, dtype=jnp.int32)

            return jax.lax.scan(body, states, actions)

        run = jax.jit(rollout)
        for b in args.batches:
            states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(args.seed), b))
            actions = 0.01 * jax.random.normal(jax.random.key(1), (args.steps, b, 7))
            t0 = time.time()
            jax.block_until_ready(run(states, actions))
            compile_s = time.time() - t0
            times = []
            for _ in range(args.repeats):
                t0 = time.time()
                jax.block_until_ready(run(states, actions))
                times.append(time.time() - t0)
            med = float(np.median(times))
            sps = b * args.steps / med
            rows.append({"variant": variant, "batch": b,
                         "control_steps_per_s": sps, "physics_steps_per_s": sps * env.cfg.substeps,
                         "median_ms": 1000 * med / args.steps, "p90_ms": 1000 * float(np.percentile(times, 90)) / args.steps,
                         "calls": args.repeats, "compile_s": compile_s})
            print(rows[-1], flush=True)
            write()


if __name__ == "__main__":
    main(tyro.cli(Args))
