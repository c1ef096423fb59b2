"""World-model quality, value quality and real-vs-imagined consistency on held-out objects.

    python experiments/imagination_quality.py --checkpoints runs/sim_bundle --states 256

From held-out (`heldout_ood`) states along noisy-expert episodes, every steering candidate
(K=5 policy samples + 8 primitives, H=10) is rolled out both in the true simulator and in the
world model. Writes:
  results/wm_quality.json      latent MSE per rollout step 1..10, world model vs copy-last-frame;
                               action sensitivity: whether each candidate's imagined outcome is
                               nearest its own true outcome, and how far imagined outcomes spread
                               apart relative to the true ones
                               (+ wm_quality.png, wm_rollouts.gif: true | imagined, scored view)
  results/value_quality.json   Spearman of value trajectory scores (true frames) with the true
                               progress gain; pairwise ranking accuracy among chunks of one state
  results/wm_consistency.json  value scores on real vs imagined clips: Pearson r (95% CI), Spearman;
                               mean scores per candidate source (policy samples, each primitive)
and the tokenizer's reconstruction PSNR on the held-out frames (in wm_quality's summary).
"""

from __future__ import annotations

import dataclasses
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    task: str = "heldout_ood"
    states: int = 256
    batch: int = 64
    seed: int = 0
    results: str = "results"
    videos: int = 4  # candidates shown in wm_rollouts.gif (0: no video)


def main(args: Args) -> None:
    if args.videos < 0:
        raise ValueError(f"Args.videos: expected >= 0 candidates (0: no video), got {args.videos}")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.eval.metrics import pearson, spearman
    from dreamsteer_jax.eval.probe import probe_batches
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.train.tokenizer_train import evaluate_psnr
    from dreamsteer_jax.train.value_train import pairwise_ranking_accuracy

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    bundle_id = fingerprint(args.checkpoints, args.preset)
    env = make_env(args.task, cfg.env)
    table = jnp.asarray(instruction_table(env, text_lib.Tokenizer.from_config(cfg.policy.text)))
    outs, psnrs = [], []
    observe = jax.jit(jax.vmap(env.observe))
    for states, _, out in probe_batches(env, system, cfg.steer, params, table, args.states, args.batch, args.seed):
        outs.append(jax.device_get(out))
        obs = jax.device_get(observe(states))
        psnrs.append(evaluate_psnr(params.vision, np.asarray(obs.images), np.asarray(obs.view_mask)))
        print(f"probed {sum(len(o['gain']) for o in outs)}/{args.states} states, {time.time() - t0:.0f} s", flush=True)
    res = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    n_states, c, h = res["mse_world_model"].shape
    meta = lambda name: run_meta(name, args.preset, args.seed, time.time() - t0,  # noqa: E731
                                 config=dataclasses.asdict(args), bundle=bundle_id)

    # --- world model: latent MSE per step
    rows = []
    for name, key in (("world_model", "mse_world_model"), ("copy_last", "mse_copy_last")):
        per_step = res[key].reshape(-1, h)
        for k in range(h):
            rows.append({"method": name, "metric": "latent_mse", "step": k + 1, "value": float(per_step[:, k].mean()),
                         "std": float(per_step[:, k].std()), "n": int(per_step.shape[0])})
    sens = action_sensitivity(res)
    rows += [{"method": "world_model", "metric": k, "step": h, "value": v, "n": n_states * c} for k, v in sens.items()]
    wm = {r["step"]: r["value"] for r in rows if r["method"] == "world_model" and r["metric"] == "latent_mse"}
    cp = {r["step"]: r["value"] for r in rows if r["method"] == "copy_last"}
    summary = {"latent_mse_world_model": {s: wm[s] for s in (1, 5, 10)},
               "latent_mse_copy_last": {s: cp[s] for s in (1, 5, 10)},
               "ratio_world_model_over_copy_last": {s: wm[s] / cp[s] for s in (1, 5, 10)},
               **sens, "action_identification_chance": 1.0 / c,
               "tokenizer_psnr_db_heldout": float(np.mean(psnrs)), "states": n_states, "candidates": c}
    write_results("wm_quality", rows, summary, meta("wm_quality"), args.results,
                  columns=["method", "metric", "step", "value", "std", "n"])

    # --- value: against the true progress gain, on true frames
    groups = np.repeat(np.arange(n_states), c)
    s_real, gain = res["score_real"].ravel(), res["gain"].ravel()
    vrows = [{"metric": "spearman", "value": spearman(s_real, gain), "n": int(s_real.size),
              "what": "trajectory score (true frames) vs true progress gain, all chunks"},
             {"metric": "pairwise_accuracy", "value": pairwise_ranking_accuracy(s_real, gain, groups),
              "n": int(n_states), "what": "ordering of chunks from the same state (pairs with different gains)"}]
    for suffix, frames, why in (("imagined", "decoded imagined frames", "what steering sees"),
                                ("reconstructed", "true frames through the tokenizer",
                                 "the decoder's domain without the world model's errors")):
        s_k = res[f"score_{suffix}"].ravel()
        vrows.append({"metric": f"spearman_{suffix}", "value": spearman(s_k, gain), "n": int(s_k.size),
                      "what": f"trajectory score ({frames}: {why}) vs true progress gain"})
        vrows.append({"metric": f"pairwise_accuracy_{suffix}", "value": pairwise_ranking_accuracy(s_k, gain, groups),
                      "n": int(n_states), "what": f"as pairwise_accuracy, scoring {frames}"})
    vrows += selection_rows(res)
    write_results("value_quality", vrows, {"_".join(filter(None, (r["metric"], r.get("selector")))): r["value"]
                                           for r in vrows}, meta("value_quality"),
                  args.results)

    # --- consistency: value on real vs imagined clips of the same chunks (paper: r = 0.66)
    s_imag = res["score_imagined"].ravel()
    r, ci = pearson(s_real, s_imag)
    crows = [{"metric": "pearson", "value": r, "ci95": list(ci), "n": int(s_real.size)},
             {"metric": "spearman", "value": spearman(s_real, s_imag), "n": int(s_real.size)}]
    crows += scores_by_source(res)
    write_results("wm_consistency", crows, {"pearson": r, "pearson_ci95": list(ci), "spearman": crows[1]["value"],
                                            "paper_pearson": 0.66}, meta("wm_consistency"), args.results)
    for rr in (summary, vrows, crows):
        print(rr, flush=True)
    try:  # pictures last: every figure above is already written if a plotting package is missing
        _plot(rows, f"{args.results}/wm_quality.png")
        if args.videos > 0:
            _video(res, args.videos, f"{args.results}/wm_rollouts.gif")
    except ImportError as e:
        print(f"skipped the plot / video: {e}", flush=True)


def action_sensitivity(res) -> dict:
    """Does the imagined outcome depend on the chunk? From the probe's last-frame latent MSEs
    (``final_mse_*`` [S, C, C]): ``action_identification`` is the fraction of candidates whose
    imagined last frame is nearer its own true last frame than any other candidate's (chance 1/C:
    an action-blind model); ``outcome_spread_ratio`` is the mean distance between two candidates'
    imagined last frames over that between their true ones (0: every chunk imagined alike)."""
    import numpy as np

    cross = res["final_mse_cross"]
    c = cross.shape[1]
    off = ~np.eye(c, dtype=bool)
    return {"action_identification": float((cross.argmin(2) == np.arange(c)).mean()),
            "outcome_spread_ratio": float(res["final_mse_imagined_pairs"][:, off].mean()
                                          / res["final_mse_true_pairs"][:, off].mean())}


def scores_by_source(res) -> list[dict]:
    """Mean value scores of true and of imagined clips, and the mean true gain, per candidate
    source: where imagination flatters or penalises a kind of chunk."""
    import numpy as np

    from dreamsteer_jax.steer.candidates import source_groups

    return [{"metric": "mean_score_by_source", "source": name, "score_real": float(res["score_real"][m].mean()),
             "score_imagined": float(res["score_imagined"][m].mean()), "gain": float(res["gain"][m].mean()),
             "n": int(m.sum())} for name, m in source_groups(res["source"], "policy_samples").items()]


def selection_rows(res) -> list[dict]:
    """One-step steering offline: the true progress gain of the candidate each selector picks, per
    probed state, averaged. ``best`` is the ceiling (oracle_all's choice), ``policy`` the first
    policy sample (no steering), ``random`` the mean over candidates; ``argmax_real`` scores true
    frames (oracle_world's choice), ``argmax_reconstructed`` true frames through the tokenizer and
    ``argmax_imagined`` decoded imagination (DreamSteer's). The ``*_policy_samples`` selectors
    choose among the policy samples only (the ``policy+steer`` row: steering without primitives)."""
    import numpy as np

    from dreamsteer_jax.eval.probe import policy_sample_argmax, selection

    gain, source = res["gain"], res["source"]  # [S, C]
    picks = {"best": gain.argmax(1), "policy": np.zeros(gain.shape[0], int),
             "argmax_real": res["score_real"].argmax(1), "argmax_reconstructed": res["score_reconstructed"].argmax(1),
             "argmax_imagined": res["score_imagined"].argmax(1)}
    for name, score in (("best", gain), ("argmax_real", res["score_real"]), ("argmax_imagined", res["score_imagined"])):
        picks[f"{name}_policy_samples"] = policy_sample_argmax(score, source)
    out = [{"metric": "selection_gain", "selector": "random", "value": float(gain.mean()), "n": int(gain.shape[0])}]
    for name, idx in picks.items():
        sel = selection(gain, source, idx)
        out.append({"metric": "selection_gain", "selector": name, "value": sel.pop("selection_gain"), **sel,
                    "n": int(gain.shape[0])})
    return out


def _plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for name in ("world_model", "copy_last"):
        rs = [r for r in rows if r["method"] == name and r["metric"] == "latent_mse"]
        ax.errorbar([r["step"] for r in rs], [r["value"] for r in rs], yerr=[r["std"] for r in rs], label=name,
                    capsize=2, marker="o", ms=3)
    ax.set_xlabel("rollout step")
    ax.set_ylabel("latent MSE")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _video(res, n, path):
    import numpy as np

    from dreamsteer_jax.eval.video import label, upscale, write_video

    frames = []
    for t in range(res["real"].shape[2]):
        tiles = [np.concatenate([label(upscale(res["real"][0, c, t], 2), "true"),
                                 label(upscale(res["imagined"][0, c, t], 2), "imagined")], axis=0) for c in range(n)]
        frames.append(np.concatenate(tiles, axis=1))
    write_video(path, np.stack(frames), fps=4)


if __name__ == "__main__":
    main(tyro.cli(Args))
