"""Does scoring fewer imagined frames rescue steering? Selection gain by scoring rule and horizon.

    python experiments/score_horizon.py --states 64 --batch 16          # the shipped sim bundle, CPU ~950 s

The steering score sums the value model's consecutive-pair progress over all H imagined frames.
The world model's error grows with the step, so a shorter horizon might rank candidates better.
From the probe states of ``imagination_quality.py`` (``eval.probe.probe_batches``: the same states
and the same K policy samples + 8 primitives), each candidate's clip is scored by two rules at k = 1..H frames:

  consecutive  sum_{t<k} progress(o_t, o_{t+1})  (k = H: the pipeline's score)
  anchored     progress(o_0, o_k)                (one pair, the current frame against frame k)
  cross        mean_i progress(o^i_k, o_k)       (frame k against every candidate's frame k,
                                                  the candidates of the state's whole pool: imagined
                                                  frames of one step share the world model's drift)

on two kinds of frames: ``imagined`` (decoded world-model rollouts, current frame through the
tokenizer: what steering sees) and ``real`` (the true simulator's frames: oracle_world's view).
For each, the selection gain is the true progress gain over the chunk of the candidate picked by
argmax, averaged over states, among all candidates and among the policy samples only; with the
share of primitives picked and, paired state by state, the gain over the first policy sample
(``over_policy`` +- ``over_policy_se``: does the rule beat no steering?). Baselines in the
summary: the first policy sample (no steering), the best candidate (the ceiling), the mean
candidate (random), the best policy sample.
Writes results/score_horizon.json (+ .md) and the per-state arrays the rows come from
(``gain``, ``source`` [S, C] and ``<frames>_<rule>`` [S, C, H] per-step scores) to
results/score_horizon_arrays.npz, so other rules can be tried on them without probing again.
"""

from __future__ import annotations

import dataclasses
import os
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    task: str = "heldout_ood"
    states: int = 64
    batch: int = 16
    horizons: tuple[int, ...] = (1, 2, 3, 5, 10)  # k values reported (each <= the steering horizon)
    seed: int = 0
    results: str = "results"


def selection_rows(gain, source, scores: dict, horizons) -> list[dict]:
    """Rows of selection gain per (frames, rule, k, candidates). ``gain`` [S, C], ``source`` [S, C],
    ``scores[(frames, rule)]`` [S, C, H] per-step pair scores."""
    from dreamsteer_jax.eval.probe import policy_sample_argmax, selection

    rows = []
    for (frames, rule), per_step in scores.items():
        for k in horizons:
            s = per_step[:, :, :k].sum(-1) if rule == "consecutive" else per_step[:, :, k - 1]  # anchored, cross
            for cands, pick in (("all", s.argmax(1)), ("policy_samples", policy_sample_argmax(s, source))):
                rows.append({"frames": frames, "rule": rule, "k": int(k), "candidates": cands,
                             **selection(gain, source, pick), "n": int(gain.shape[0])})
    return rows


def main(args: Args) -> None:
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import load_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.eval.probe import clip_scores, policy_sample_argmax, probe_batches, selection
    from dreamsteer_jax.eval.report import markdown_table, run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    h = cfg.steer.horizon
    if not all(1 <= k <= h for k in args.horizons):
        raise ValueError(f"horizons: expected values in 1..{h} (the steering horizon), got {args.horizons}")
    env = make_env(args.task, cfg.env)
    table = jnp.asarray(instruction_table(env, text_lib.Tokenizer.from_config(cfg.policy.text)))
    score_batch = clip_scores(system, params)
    acc: dict = {}
    for _, tokens, out in probe_batches(env, system, cfg.steer, params, table, args.states, args.batch, args.seed):
        batch_out = {"gain": out["gain"], "source": out["source"], **score_batch(tokens, out)}
        for k, x in batch_out.items():
            acc.setdefault(k, []).append(np.asarray(x))
        print(f"scored {sum(len(g) for g in acc['gain'])}/{args.states} states, {time.time() - t0:.0f} s", flush=True)
    res = {k: np.concatenate(v) for k, v in acc.items()}
    os.makedirs(args.results, exist_ok=True)
    np.savez_compressed(os.path.join(args.results, "score_horizon_arrays.npz"),
                        **{k if isinstance(k, str) else "_".join(k): v for k, v in res.items()})
    gain, source = res.pop("gain"), res.pop("source")
    rows = selection_rows(gain, source, res, args.horizons)
    summary = {"policy_first_sample": float(gain[:, 0].mean()), "best": float(gain.max(1).mean()),
               "random": float(gain.mean()),
               "best_policy_sample": selection(gain, source, policy_sample_argmax(gain, source))["selection_gain"],
               "states": int(gain.shape[0]), "candidates": int(gain.shape[1]), "horizon": h}
    cols = ["frames", "rule", "k", "candidates", "selection_gain", "se", "over_policy", "over_policy_se",
            "primitive_rate", "n"]
    write_results("score_horizon", rows, summary,
                  run_meta("score_horizon", args.preset, args.seed, time.time() - t0, config=dataclasses.asdict(args)),
                  args.results, columns=cols,
                  notes="selection_gain: mean true progress gain over the chunk of the argmax candidate; "
                        "baselines in the summary (policy_first_sample = no steering).")
    print(markdown_table(rows, cols), summary, flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
