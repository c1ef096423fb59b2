"""Steering-step latency of the sim preset, stage by stage and end to end, and closed-loop steered
episodes per second at several numbers of parallel environments.

    python experiments/latency.py                                   # GPU: random weights
    python experiments/latency.py --checkpoints dreamsteer_jax/checkpoints/sim
    python experiments/latency.py --preset tiny --calls 3 --envs 2 --episode-length 10   # CPU smoke run

Stages of ONE steering step (one environment, the "full" method: K policy samples + 8 primitives),
each its own jitted function fed with the previous stage's outputs (computed beforehand):

  policy_sample  K flow-matching samples (joint chunks) + FK to Cartesian candidates
  encode         the observation's views -> latents
  rollout        world-model imagination of every candidate (``rollout_candidates``)
  decode         imagined latents -> the scored view's frames (+ the reconstructed current frame)
  value          pairwise progress summed over the horizon, every candidate
  select         argmax over valid candidates
  steer_step     all of the above as the ONE jitted ``steer`` function (end to end)

Each: median / p90 of ``calls`` calls after ``warmup``, ``block_until_ready``. The stages do not add
up exactly to ``steer_step`` (one program fuses across stage boundaries and skips host dispatches).
Closed loop: ``eval.closed_loop.run_episodes`` with ``envs`` environments in one batch (one compiled
episode program per batch size), run ``--env-chunk`` at a time inside that program (bounded memory):
episodes/s = envs / wall seconds of a second (compiled) run.
Writes results/latency.json (+ .md), rewritten after every measurement (a run cut short keeps
what it measured).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import tyro

STAGES = ("policy_sample", "encode", "rollout", "decode", "value", "select", "steer_step")


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "sim"
    checkpoints: str | None = None  # a bundle folder; default: random weights
    task: str = "heldout_ood"
    calls: int = 30
    warmup: int = 3
    envs: tuple[int, ...] = (64, 256, 1024)
    episode_length: int | None = None  # control steps per episode (default: the preset's)
    episode_repeats: int = 1  # timed closed-loop runs per batch size (after the compiling one)
    env_chunk: int | None = 128  # closed loop: environments run at once inside the program (None: all;
    # the sim preset needs ~300 MB each: 1024 at once ran out of memory on an H200, and chunks of 256
    # on an 80 GB H100 (a 68.3 GiB allocation); 1024 in chunks of 128 ran on an H200, results/latency_closed_loop_1024.md)
    stages: tuple[str, ...] = STAGES  # which of STAGES to time (empty: closed loop only)
    # "path=value" config edits, e.g. steer.world_model_dtype=bfloat16 (a bf16 rollout: half its memory)
    override: tuple[str, ...] = ()
    seed: int = 0  # random weights (without --checkpoints), resets and episodes
    results: str = "results"  # folder the results files are written to


def timed(fn, calls: int, warmup: int) -> tuple[dict, float]:
    """(timing fields, first-call seconds); ``fn`` returns a pytree of arrays."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(1000.0 * (time.perf_counter() - t0))
    return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)), "calls": calls,
            "first_call_s": first}, first


def stage_rows(args: Args, cfg, system, params, env, tokenizer, rows: list[dict], save) -> list[dict]:
    """Per-stage and end-to-end timings of one steering step, appended to ``rows`` (``save()``
    after each)."""
    import jax
    import jax.numpy as jnp

    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.steer import pipeline as pl
    from dreamsteer_jax.steer.candidates import build_candidates, gripper_command_of
    from dreamsteer_jax.steer.selectors import select_by_index

    steer_cfg, meth = pl.method_config("full", cfg.steer)
    state = jax.jit(env.reset)(jax.random.key(args.seed))
    obs = jax.jit(env.observe)(state)
    table = instruction_table(env, tokenizer)
    tokens = jnp.asarray(table[int(state.target_object), int(state.receptacle)])
    k = jnp.int32(steer_cfg.max_samples)
    rng = jax.random.key(args.seed + 1)
    view = steer_cfg.score_view

    @jax.jit
    def propose(params, obs, tokens, rng):
        chunks = system.policy.sample(params.policy, obs, tokens, rng, steer_cfg.max_samples)
        return build_candidates(chunks, k, meth.use_policy, meth.use_primitives, steer_cfg.primitive_displacement,
                                gripper_command_of(obs.gripper_width, steer_cfg.open_width))

    encode = jax.jit(lambda params, images: system.vision.encode(params.vision, images))
    rollout = jax.jit(lambda params, obs, z0, actions: pl.imagine_latents(system, params, obs, z0, actions,
                                                                                   steer_cfg.world_model_dtype))

    @jax.jit
    def decode(params, z0, z):
        frames = pl.decode_view(system, params, z, view)
        current = pl.to_uint8(system.vision.decode(params.vision, z0)[view])
        return jnp.concatenate([jnp.broadcast_to(current, (frames.shape[0], 1, *frames.shape[2:])), frames], axis=1)

    value = jax.jit(lambda params, clips, tokens: jax.vmap(system.value.trajectory_score, in_axes=(None, 0, None))(
        params.value, clips, tokens))
    select = jax.jit(lambda scores, valid, rng: select_by_index(meth.selector, scores, valid, rng))
    steer = jax.jit(pl.make_steer(system, steer_cfg))  # compiled only when timed (lazy)

    cands = propose(params, obs, tokens, rng)
    z0 = encode(params, obs.images)
    z = rollout(params, obs, z0, cands.actions)
    clips = decode(params, z0, z)
    scores = value(params, clips, tokens)
    stages = [
        ("policy_sample", lambda: propose(params, obs, tokens, rng)),
        ("encode", lambda: encode(params, obs.images)),
        ("rollout", lambda: rollout(params, obs, z0, cands.actions)),
        ("decode", lambda: decode(params, z0, z)),
        ("value", lambda: value(params, clips, tokens)),
        ("select", lambda: select(scores, cands.valid, rng)),
        ("steer_step", lambda: steer(params, obs, tokens, rng, k, meth)),
    ]
    for name, fn in stages:
        if name not in args.stages:
            continue
        t, _ = timed(fn, args.calls, args.warmup)
        rows.append({"variant": name, "stage": name, "candidates": steer_cfg.num_candidates, **t})
        print(f"{name:>14}: median {t['median_ms']:.3f} ms, p90 {t['p90_ms']:.3f} ms (first call {t['first_call_s']:.1f} s)",
              flush=True)
        save()
    return rows


def episode_row(args: Args, cfg, system, params, env, tokenizer, envs: int) -> dict:
    import jax

    from dreamsteer_jax.eval.closed_loop import run_episodes
    from dreamsteer_jax.steer import pipeline as pl

    steer_cfg, meth = pl.method_config("full", cfg.steer)
    run = lambda seed: run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tokenizer, meth,  # noqa: E731
                                    envs, seed=seed, batch=envs, env_chunk=args.env_chunk)
    t0 = time.perf_counter()
    res = run(args.seed)
    first = time.perf_counter() - t0
    walls = []
    for r in range(args.episode_repeats):
        t0 = time.perf_counter()
        res = run(args.seed + 1 + r)
        walls.append(time.perf_counter() - t0)
    wall = float(np.median(walls))
    steer_steps = env.cfg.episode_length // cfg.execute_steps
    row = {"variant": "closed_loop", "envs": envs, "env_chunk": args.env_chunk, "episodes_per_s": envs / wall,
           "steering_steps_per_s": envs * steer_steps / wall, "control_steps_per_s": envs * env.cfg.episode_length / wall,
           "median_ms": 1000.0 * wall, "p90_ms": 1000.0 * float(np.percentile(walls, 90)), "calls": len(walls),
           "first_call_s": first, "episode_length": env.cfg.episode_length,
           "success_rate": float(np.mean(res.success))}
    print(f"closed loop {envs:>5} envs: {row['episodes_per_s']:.2f} episodes/s, {row['steering_steps_per_s']:.1f} "
          f"steering steps/s (wall {wall:.1f} s, first call {first:.1f} s)", flush=True)
    del jax
    return row


def main(args: Args) -> None:
    import jax

    from dreamsteer_jax.bundle import fingerprint, load_bundle, random_bundle
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env

    unknown = sorted(set(args.stages) - set(STAGES))
    if unknown:
        raise ValueError(f"--stages: unknown {unknown}; valid: {list(STAGES)}")
    t_start = time.time()
    if args.checkpoints:
        cfg, system, params = load_bundle(args.checkpoints, args.preset, args.override)
        bundle_id = fingerprint(args.checkpoints, args.preset)
    else:
        cfg, system, params = random_bundle(args.preset, args.seed, args.override)
        bundle_id = "random"
    env_cfg = cfg.env if args.episode_length is None else dataclasses.replace(cfg.env, episode_length=args.episode_length)
    env = make_env(args.task, env_cfg)
    tokenizer = text_lib.Tokenizer.from_config(cfg.policy.text)
    print(f"latency: {jax.devices()[0].device_kind}, preset {args.preset}, "
          f"{'bundle ' + args.checkpoints if args.checkpoints else 'random weights'}", flush=True)
    cols = ["variant", "envs", "median_ms", "p90_ms", "calls", "episodes_per_s", "steering_steps_per_s", "first_call_s"]
    rows: list[dict] = []
    summary: dict = {"weights": args.checkpoints or "random", "task": args.task, "episode_length": env.cfg.episode_length,
                     "execute_steps": cfg.execute_steps}

    def save():
        by = {r["variant"]: r for r in rows if "envs" not in r}
        if "steer_step" in by:
            summary["steer_step_ms"] = by["steer_step"]["median_ms"]
            summary["stage_sum_ms"] = sum(by[s]["median_ms"] for s in by if s != "steer_step")
        summary["episodes_per_s"] = {str(r["envs"]): r["episodes_per_s"] for r in rows if "envs" in r}
        write_results("latency", rows, summary,
                      run_meta("latency", args.preset, args.seed, time.time() - t_start,
                               config=dataclasses.asdict(args), bundle=bundle_id),
                      args.results, columns=cols)

    if args.stages:
        stage_rows(args, cfg, system, params, env, tokenizer, rows, save)
    for envs in args.envs:
        rows.append(episode_row(args, cfg, system, params, env, tokenizer, envs))
        save()
    save()


if __name__ == "__main__":
    main(tyro.cli(Args))
