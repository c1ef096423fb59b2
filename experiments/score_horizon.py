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
candidate (random), the best policy sample; and how well the pipeline's score (consecutive,
k = H) ranks one state's candidates as their true gains do (``within_state_spearman``, per kind of
frames, over the policy samples and over all candidates), and how well that score on imagined
clips ranks the candidates as the same score on their true clips does (``imagined_real_spearman``).
Writes results/score_horizon.json (+ .md) and the per-state arrays the rows come from
(``gain``, ``source`` [S, C] and ``<frames>_<rule>`` [S, C, H] per-step scores) to
results/score_horizon_arrays.npz, so other rules can be tried on them without probing again
(``--from-arrays``).

Comparing two bundles (say a retrained world model against the shipped one) on the same states:

    python experiments/score_horizon.py --checkpoints <new bundle> --baseline <old run>/score_horizon_arrays.npz

adds, per row, the gain of this run's pick over the baseline run's pick by the same rule, paired
state by state (``over_baseline`` +- ``over_baseline_se``): the paired difference is several times
tighter than the difference of two ``over_policy`` figures, which share the states' variance.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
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
    from_arrays: str | None = None  # a score_horizon_arrays.npz: report from it, no probing
    baseline: str | None = None  # a score_horizon_arrays.npz of another bundle on the same states


def rule_score(per_step, rule: str, k: int):
    """A candidate's score [S, C] by ``rule`` at ``k`` frames from its per-step scores [S, C, H]."""
    return per_step[:, :, :k].sum(-1) if rule == "consecutive" else per_step[:, :, k - 1]  # anchored, cross


def _picks(per_step, source, rule: str, k: int) -> dict:
    """The candidate each state picks [S] in each pool (``eval.probe.candidate_pools``), by ``rule`` at k."""
    from dreamsteer_jax.eval.probe import candidate_pools, masked_argmax

    s = rule_score(per_step, rule, k)
    return {pool: masked_argmax(s, mask) for pool, mask in candidate_pools(source).items()}


def selection_rows(gain, source, scores: dict, horizons, baseline: dict | None = None) -> list[dict]:
    """Rows of selection gain per (frames, rule, k, candidates). ``gain`` [S, C], ``source`` [S, C],
    ``scores[(frames, rule)]`` [S, C, H] per-step pair scores. With ``baseline`` (``read_arrays`` of another
    bundle's scores of the same states' candidates), each row also has the gain of its pick over the
    baseline's pick, paired state by state (``over_baseline`` +- ``over_baseline_se``)."""
    from dreamsteer_jax.eval.probe import paired_lift, selection

    rows = []
    for (frames, rule), per_step in scores.items():
        for k in horizons:
            base = _picks(baseline[frames, rule], source, rule, k) if baseline is not None else {}
            for cands, pick in _picks(per_step, source, rule, k).items():
                row = {"frames": frames, "rule": rule, "k": int(k), "candidates": cands, **selection(gain, source, pick)}
                if baseline is not None:
                    row["over_baseline"], row["over_baseline_se"] = paired_lift(gain, pick, base[cands])
                rows.append(row | {"n": int(gain.shape[0])})
    return rows


def pipeline_scores(scores: dict, h: int) -> dict:
    """The pipeline's score (consecutive, k = H) [S, C] per kind of frames scored."""
    return {frames: rule_score(per_step, rule, h) for (frames, rule), per_step in scores.items()
            if rule == "consecutive"}


def score_gain_agreement(gain, source, pipeline: dict) -> dict:
    """Within-state Spearman (``eval.probe.within_state_spearman``) of the pipeline's score
    (``pipeline_scores``) with the true gain, per kind of frames, over the policy samples and over
    all candidates. Keys ``"<frames>/<pool>"``, values ``{mean, se, n}``."""
    from dreamsteer_jax.eval.probe import candidate_pools, within_state_spearman

    return {f"{frames}/{pool}": within_state_spearman(score, gain, mask)
            for frames, score in pipeline.items() for pool, mask in candidate_pools(source).items()}


def imagined_real_agreement(source, pipeline: dict) -> dict:
    """Within-state Spearman of the pipeline's score (``pipeline_scores``) on imagined clips with the
    same score on the true simulator's clips of the same candidates, per pool: does imagination keep
    the critic's ranking? Keys the pools of ``eval.probe.candidate_pools``, values ``{mean, se, n}``;
    empty when either kind of frames was not scored."""
    from dreamsteer_jax.eval.probe import candidate_pools, within_state_spearman

    if not {"imagined", "real"} <= set(pipeline):
        return {}
    return {pool: within_state_spearman(pipeline["imagined"], pipeline["real"], mask)
            for pool, mask in candidate_pools(source).items()}


def read_arrays(path: str) -> dict:
    """A score_horizon_arrays.npz as ``{"gain", "source", (frames, rule): [S, C, H]}``."""
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    missing = {"gain", "source"} - set(arrays)
    if missing:
        raise ValueError(f"{path}: expected score_horizon arrays with 'gain' and 'source', missing {sorted(missing)}")
    return {tuple(k.split("_", 1)) if k not in ("gain", "source") else k: v for k, v in arrays.items()}


def check_baseline(baseline: dict, res: dict, path: str) -> None:
    """The baseline must score the same states' candidates (same true gains) under the same rules."""
    if baseline["gain"].shape != res["gain"].shape or not np.allclose(baseline["gain"], res["gain"], atol=1e-5):
        raise ValueError(f"Args.baseline: {path} has gains of shape {baseline['gain'].shape} that differ from this "
                         f"run's {res['gain'].shape}: not the same probe states (use the same --task, --states, --seed)")
    missing = sorted(set(res) - set(baseline))
    if missing:
        raise ValueError(f"Args.baseline: {path} lacks the scores {missing} of this run")


def probe(args: Args) -> tuple[dict, int]:
    """Probe the bundle: ``{"gain", "source", (frames, rule): per-step scores}`` and the horizon H."""
    import jax.numpy as jnp

    from dreamsteer_jax.bundle import load_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.eval.probe import clip_scores, probe_batches
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    h = cfg.steer.horizon
    check_horizons(args.horizons, h)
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
    return res, h


def check_horizons(horizons, h: int) -> None:
    if not all(1 <= k <= h for k in horizons):
        raise ValueError(f"horizons: expected values in 1..{h} (the steering horizon), got {horizons}")


def main(args: Args) -> None:
    from dreamsteer_jax.bundle import fingerprint
    from dreamsteer_jax.eval.probe import policy_sample_argmax, selection
    from dreamsteer_jax.eval.report import markdown_table, run_meta, write_results

    t0 = time.time()
    baseline = read_arrays(args.baseline) if args.baseline else None  # a bad path fails before probing
    if args.from_arrays:
        res = read_arrays(args.from_arrays)
        h = next(v.shape[-1] for k, v in res.items() if isinstance(k, tuple))  # per-step scores [S, C, H]
        check_horizons(args.horizons, h)
    else:
        res, h = probe(args)
    if baseline is not None:
        check_baseline(baseline, res, args.baseline)
    gain, source = res.pop("gain"), res.pop("source")
    rows = selection_rows(gain, source, res, args.horizons, baseline)
    pipeline = pipeline_scores(res, h)
    summary = {"policy_first_sample": float(gain[:, 0].mean()), "best": float(gain.max(1).mean()),
               "random": float(gain.mean()),
               "best_policy_sample": selection(gain, source, policy_sample_argmax(gain, source))["selection_gain"],
               "states": int(gain.shape[0]), "candidates": int(gain.shape[1]), "horizon": h,
               "within_state_spearman": score_gain_agreement(gain, source, pipeline),
               "imagined_real_spearman": imagined_real_agreement(source, pipeline)}
    cols = ["frames", "rule", "k", "candidates", "selection_gain", "se", "over_policy", "over_policy_se",
            *(["over_baseline", "over_baseline_se"] if baseline else []), "primitive_rate", "n"]
    write_results("score_horizon", rows, summary,
                  run_meta("score_horizon", args.preset, args.seed, time.time() - t0,
                           config=dataclasses.asdict(args),
                           bundle=None if args.from_arrays else fingerprint(args.checkpoints, args.preset)),
                  args.results, columns=cols,
                  notes="selection_gain: mean true progress gain over the chunk of the argmax candidate; "
                        "baselines in the summary (policy_first_sample = no steering).")
    print(markdown_table(rows, cols), summary, flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
