"""Working memory of one steering step, stage by stage, from XLA's own accounting.

    python benchmarks/step_memory.py --preset sim --envs 1 4      # CPU: compiles only, ~30 s
    python benchmarks/step_memory.py --preset tiny --envs 1 2     # smoke run

Compiles (never runs) the stages of one steering step with random weights, for the preset's
candidate set (K policy samples + 8 primitives, horizon H): the world-model rollout of every
candidate from one context frame, the decode of the scored view, the value model's trajectory
scores, and the whole one-jit ``steer`` step for ``envs`` environments (vmapped), the rollout and
the step once per ``--world-model-dtypes`` entry (float32 and a bf16 rollout, side by side). For
each it reports ``compiled.memory_analysis()``: temporary and output bytes. XLA's numbers depend on the
backend's buffer assignment, so a CPU compile approximates the GPU's; what it answers is which
stage holds the memory and how it grows with the number of environments (the closed loop's
``env_chunk`` in ``eval.closed_loop`` exists because 1024 sim-preset environments at once did not
fit an H200). Writes results/step_memory.json (+ .md).
"""

from __future__ import annotations

import dataclasses
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "sim"
    task: str = "heldout_ood"
    envs: tuple[int, ...] = (1, 4)  # environment counts for the whole steering step
    # world-model rollout precisions compared side by side (SteerConfig.world_model_dtype); the
    # decode and value stages do not depend on it and are compiled once
    world_model_dtypes: tuple[str, ...] = ("float32", "bfloat16")
    seed: int = 0  # the random weights
    results: str = "results"  # folder the results files are written to

    def __post_init__(self):
        if not self.envs or any(n < 1 for n in self.envs):
            raise ValueError(f"--envs: expected counts >= 1, got {list(self.envs)}")
        from dreamsteer_jax.steer.pipeline import WORLD_MODEL_DTYPES

        if not self.world_model_dtypes or any(d not in WORLD_MODEL_DTYPES for d in self.world_model_dtypes):
            raise ValueError(f"--world-model-dtypes: expected some of {list(WORLD_MODEL_DTYPES)}, "
                             f"got {list(self.world_model_dtypes)}")


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp

    from dreamsteer_jax.bundle import random_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.steer import pipeline as pl

    t_start = time.time()
    cfg, system, params = random_bundle(args.preset, seed=args.seed)
    env = make_env(args.task, cfg.env)
    steer_cfg, meth = pl.method_config("full", cfg.steer)
    obs = jax.eval_shape(lambda k: env.observe(env.reset(k)), jax.random.key(0))
    tokens = jnp.asarray(instruction_table(env, text_lib.Tokenizer.from_config(cfg.policy.text))[0, 0])
    c, h, view = steer_cfg.num_candidates, steer_cfg.horizon, steer_cfg.score_view
    z0 = jax.eval_shape(lambda im: system.vision.encode(params.vision, im), obs.images)
    z = jax.ShapeDtypeStruct((c, h, *z0.shape), z0.dtype)
    actions = jax.ShapeDtypeStruct((c, h, 7), jnp.float32)
    size = obs.images.shape[-3:]
    current = jax.ShapeDtypeStruct(size, jnp.uint8)
    frames = jax.ShapeDtypeStruct((c, h, *size), jnp.uint8)
    k = jnp.int32(steer_cfg.max_samples)

    def steer_envs(n, dcfg):
        steer = pl.make_steer(system, dcfg)
        batched = jax.vmap(lambda o, r: steer(params, o, tokens, r, k, meth))
        stacked = jax.tree.map(lambda x: jax.ShapeDtypeStruct((n, *x.shape), x.dtype), obs)
        return batched, (stacked, jax.eval_shape(lambda: jax.random.split(jax.random.key(0), n)))

    stages = [  # (variant, envs, world_model_dtype or None where it does not apply, fn, shapes)
        ("decode", 1, None, lambda z: pl.decode_view(system, params, z, view), (z,)),
        ("value", 1, None, lambda cur, f: jax.vmap(lambda fc: pl.score_frames(system, params, cur, fc, tokens))(f),
         (current, frames)),
    ]
    for dtype in args.world_model_dtypes:
        dcfg = dataclasses.replace(steer_cfg, world_model_dtype=dtype)
        stages += [("rollout", 1, dtype, lambda o, z0, a, d=dtype: pl.imagine_latents(system, params, o, z0, a, d),
                    (obs, z0, actions)),
                   *[("steer_step", n, dtype, *steer_envs(n, dcfg)) for n in args.envs]]
    rows = []
    for name, n, dtype, fn, shapes in stages:
        t0 = time.perf_counter()
        mem = jax.jit(fn).lower(*shapes).compile().memory_analysis()
        row = {"variant": name, "world_model_dtype": dtype or "-", "envs": n, "candidates": c,
               "temp_mib": mem.temp_size_in_bytes / 2**20, "output_mib": mem.output_size_in_bytes / 2**20,
               "compile_s": time.perf_counter() - t0}
        rows.append(row)
        print(f"{name:>10} {dtype or '':>8} x{n}: temp {row['temp_mib']:.1f} MiB, output {row['output_mib']:.1f} MiB",
              flush=True)
    summary = {"horizon": h, "steer_step_mib_per_env": {}}
    for dtype in args.world_model_dtypes:  # the growth per environment: what one more environment costs
        steps = sorted((r for r in rows if r["variant"] == "steer_step" and r["world_model_dtype"] == dtype),
                       key=lambda r: r["envs"])
        if len(steps) > 1:
            a, b = steps[0], steps[-1]
            summary["steer_step_mib_per_env"][dtype] = (b["temp_mib"] - a["temp_mib"]) / (b["envs"] - a["envs"])
    write_results("step_memory", rows, summary,
                  run_meta("step_memory", args.preset, args.seed, time.time() - t_start, config=dataclasses.asdict(args)),
                  args.results)


if __name__ == "__main__":
    main(tyro.cli(Args))
