"""Where a critic training step's time goes: the update, or the making of its pairs.

    python benchmarks/value_train_cost.py                      # GPU: sim preset, the shipped bundle's weights
    python benchmarks/value_train_cost.py --preset tiny --steps 2   # CPU smoke

The bundle build trains the critic on pairs that ``value_train.value_pairs`` makes on the host at
every step, from one window batch: frames picked by a Python loop per window, a share passed
through the frozen tokenizer (``reconstruct``, a device round trip) and a share replaced by the world
model's decoded rollout of the window's actions (``imagine``, another round trip), while
``trainer.fit`` waits for them between updates. This times, on ``batch`` windows of the
preset's fake data (``policy_train.fake_batch``, the data contract's fields) with the pair fractions
of ``--override`` (default: the shipped sim critic's):

  host_pairs   value_pairs without reconstruct and imagine (the host's own work)
  reconstruct  one reconstruct call on the batch's frames
  imagine      one imagine call on the windows the imagined fraction draws (one per
               ``value.imagined_pairs_per_clip`` imagined pairs)
  fit_cached   trainer.fit per step on pairs made once beforehand: the update alone
  fit_inline   trainer.fit per step making the pairs inline, as the build does

Median per-call wall times (``steps`` calls after one untimed call); for the fit rows, the median
interval between fit's requests for consecutive steps' batches over ``steps`` steps after the
compiling one (fit keeps at most one update in flight, so in steady state one interval is one
step). The summary's ``pair_share`` is 1 - fit_cached / fit_inline: the share of a build step spent
making its pairs rather than updating the critic (reconstruct and imagine run on the same device
as the update, so overlapping them with it would hide only the device's idle gaps).
Writes results/value_train_cost.json (+ .md).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import tyro

SHIPPED_PAIRS = ("value.decoding_pair_fraction=0.2", "value.mismatch_pair_fraction=0.2",
                 "value.imagined_pair_fraction=0.3")


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "sim"
    checkpoints: str | None = None  # bundle folder; default: the shipped one, random weights without one
    batch: int | None = None  # windows per step (default: the preset's value batch size)
    # "path=value" edits of the pair making (e.g. value.imagined_pair_fraction=0.5), on top of the bundle's
    # own config, or of the preset with the shipped critic's pair fractions (SHIPPED_PAIRS) for random weights
    override: tuple[str, ...] = ()
    steps: int = 5
    seed: int = 0
    results: str = "results"


def main(args: Args) -> None:
    import jax

    from dreamsteer_jax.bundle import bundle_config, bundled_path, has_bundle, load_bundle, random_bundle
    from dreamsteer_jax.configs import get_config
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.train import trainer
    from dreamsteer_jax.train import value_train as vt
    from dreamsteer_jax.train.entry import train_config
    from dreamsteer_jax.train.policy_train import fake_batch

    if args.steps < 1:
        raise ValueError(f"Args.steps: expected >= 1, got {args.steps}")
    t_start = time.time()
    weights = "bundle" if has_bundle(args.checkpoints, args.preset) else "random"
    if weights == "bundle":
        _, system, params = load_bundle(args.checkpoints, args.preset)
        path = args.checkpoints if args.checkpoints is not None else bundled_path(args.preset)
        cfg = bundle_config(path, args.preset, args.override)  # the fractions change no parameter
    else:
        _, system, params = random_bundle(args.preset, args.seed)
        cfg = get_config(args.preset, (*SHIPPED_PAIRS, *args.override))
    tc = dataclasses.replace(train_config(cfg, "value", None, args.batch, args.seed, None), log_every=10**6)
    window = max(2 * cfg.value.max_gap, cfg.steer.horizon) + 1
    raws = [fake_batch(tc.batch_size, window, cfg.vision.image_size, cfg.vision.num_views, seed=args.seed + s)
            for s in range(args.steps + 1)]
    tokenizer = text_lib.Tokenizer.from_config(cfg.value.text)
    reconstruct = vt.tokenizer_reconstruct(system.vision, params.vision, cfg.vision.num_views, cfg.value.view_index)
    imagine = (vt.world_model_imagine(system.vision, params.vision, params.world_model, cfg.steer)
               if cfg.value.imagined_pair_fraction > 0 else None)
    rng = lambda s: np.random.default_rng([args.seed, s])  # noqa: E731
    make = lambda s: vt.value_pairs(raws[s], tokenizer, cfg.value, rng(s), reconstruct, imagine)  # noqa: E731
    n_pairs, n_imagined = vt.imagined_counts(cfg.value, tc.batch_size)
    frames = lambda s: raws[s]["images"][:, 0, cfg.value.view_index]  # noqa: E731
    calls = {
        "host_pairs": lambda s: vt.value_pairs(raws[s], tokenizer, cfg.value, rng(s)),
        "reconstruct": lambda s: reconstruct(frames(s)),
    }
    if imagine is not None:
        calls["imagine"] = lambda s: imagine({k: raws[s][k][:n_imagined] for k in vt.IMAGINE_FIELDS})
    print(f"value_train_cost: {jax.devices()[0].device_kind}, preset {args.preset} ({weights} weights), "
          f"batch {tc.batch_size} windows of {window} steps, {n_pairs} imagined pairs from {n_imagined} clips", flush=True)
    rows = []
    for name, fn in calls.items():
        times = _per_call(fn, args.steps)
        rows.append(_row(name, times))
        print(f"{name}: {rows[-1]['median_ms']:.1f} ms", flush=True)
    cached = [make(s) for s in range(args.steps + 1)]
    for name, get_batch in (("fit_cached", lambda s: cached[s % len(cached)]),
                            ("fit_inline", lambda s: make(s % len(raws)))):
        called = []  # when fit asked for each step's batch: one update apart once it runs steadily

        def timed_batch(step, get_batch=get_batch, called=called):
            called.append(time.perf_counter())
            return get_batch(step)

        trainer.fit(system.value.model(params.value), {"value": vt.value_loss}, lambda step: "value", timed_batch,
                    dataclasses.replace(tc, steps=args.steps + 2), None, progress=False)
        times = list(np.diff(called[1:]))  # from step 1's request on: step 0's update compiled
        rows.append({**_row(name, times), "first_step_s": called[1] - called[0]})
        print(f"{name}: {rows[-1]['median_ms']:.1f} ms per step (first step with compile "
              f"{rows[-1]['first_step_s']:.1f} s)", flush=True)
    ms = {r["variant"]: r["median_ms"] for r in rows}
    summary = {"pair_share": 1.0 - ms["fit_cached"] / ms["fit_inline"],
               "steps_per_s_inline": 1000.0 / ms["fit_inline"], "steps_per_s_cached": 1000.0 / ms["fit_cached"],
               "batch": tc.batch_size, "imagined_pairs": n_pairs, "imagined_windows": n_imagined, "weights": weights,
               "note": "fit rows: median interval between consecutive batch requests of one fit; others: median call"}
    print(f"pair making is {100 * summary['pair_share']:.0f} % of an inline step "
          f"({summary['steps_per_s_inline']:.2f} -> {summary['steps_per_s_cached']:.2f} steps/s with it hidden)",
          flush=True)
    write_results("value_train_cost", rows, summary,
                  run_meta("value_train_cost", args.preset, args.seed, time.time() - t_start,
                           config=dataclasses.asdict(args)),
                  args.results, columns=["variant", "median_ms", "calls", "first_step_s"])


def _per_call(fn, calls: int) -> list[float]:
    """Wall seconds of ``calls`` calls of ``fn(step)`` (steps 1..calls) after one untimed call (step 0)."""
    import jax

    jax.block_until_ready(fn(0))
    times = []
    for s in range(1, calls + 1):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(s))
        times.append(time.perf_counter() - t0)
    return times


def _row(variant: str, times: list[float]) -> dict:
    return {"variant": variant, "median_ms": 1000.0 * float(np.median(times)), "calls": len(times)}


if __name__ == "__main__":
    main(tyro.cli(Args))
