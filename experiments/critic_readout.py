"""Is the ranking of the candidates in the imagined frames at all? A readout fitted to the true gains.

    python experiments/critic_readout.py --train-states 128 --test-states 64 --batch 16   # CPU ~40 min

Imagination-scored steering fails in two places at once: the world model draws the candidates'
outcomes, and the critic reads them. The probes (``proposal_probe.py``) show the critic's score on
imagined clips ranks one state's candidates at a within-state Spearman of about 0.18 with their
true gain (0.31 on true frames). This asks whether a better READOUT of the same imagined frames
would rank them better, i.e. whether training the critic on the world model's imagination can help
or only a better world model can.

From probe states of ``world_train`` (training objects; ``eval.probe.probe_batches``: K policy
samples + 8 primitives each, rolled out in the world model and the true simulator) it fits a ridge
regression from the frozen critic's per-frame features (``ValueModel.frame_features``,
instruction conditioned) to the true progress gain over the chunk:

  x_c = features(last frame of candidate c) - features(the current frame it starts from)

with x and the gain centred within each state (selection only compares one state's candidates).
The ridge weight is chosen by 4-fold cross-validation over the training states (folds drawn at
random: consecutive probe states differ in their task phase, ``eval.probe.ADVANCE_CYCLE``). Then,
on probe states of ``--test-task`` (held-out objects, the states every probe uses), it compares
three scores per candidate, on imagined frames (decoded, what steering sees) and on true frames:

  critic          the critic's own trajectory score (the pipeline's)
  readout         the ridge fitted on that frame kind's features over all candidates
  readout_policy  the same fitted over the policy samples only (ranking them, not telling them
                  from the primitives)

(the true gain's own pick, the ceiling, is ``best`` in the summary),

reporting the within-state Spearman with the gain (``eval.probe.within_state_spearman``) and the
one-step selection lift over the first policy sample (``eval.probe.selection``) among all
candidates and among the policy samples. A readout of imagined frames that ranks far better than
the critic says the information is there and the critic should be trained on imagination; one
that does not says the world model has to improve. Linear readout only: a bound from below.
Writes results/critic_readout.json (+ .md) and the arrays the figures come from
(``critic_readout_arrays.npz``: ``train_*`` / ``test_*`` gains, sources, critic scores and
features); ``--from-arrays`` refits and reports from such a file without probing again.
"""

from __future__ import annotations

import dataclasses
import os
import time

import tyro

FRAMES = ("imagined", "real")
KEEP = ("gain", "source", "imagined", "real", "current", "current_decoded", "score_imagined", "score_real")


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    train_task: str = "world_train"
    test_task: str = "heldout_ood"
    train_states: int = 128
    test_states: int = 64
    batch: int = 16
    ridges: tuple[float, ...] = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)  # candidate ridge weights (cross-validated)
    seed: int = 0
    results: str = "results"
    from_arrays: str | None = None  # a critic_readout_arrays.npz: refit and report from it, no probing


def centred(x, mask):
    """``x`` [S, C, ...] minus its mean over each state's candidates where ``mask`` [S, C] is True."""
    m = mask.reshape(mask.shape + (1,) * (x.ndim - 2)).astype(x.dtype)
    return x - (x * m).sum(1, keepdims=True) / m.sum(1, keepdims=True)


def fit_ridge(x, y, ridge: float, mask):
    """Least squares ``w`` [F] of ``y`` [S, C] on ``x`` [S, C, F], both centred within each state over
    the candidates in ``mask`` [S, C] (the others are left out), with an L2 penalty ``ridge`` times
    the number of rows (so the weight does not depend on the data size)."""
    import numpy as np

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    xs, ys = centred(x, mask)[mask], centred(y, mask)[mask]
    a = xs.T @ xs + ridge * xs.shape[0] * np.eye(xs.shape[1])
    return np.linalg.solve(a, xs.T @ ys)


def choose_ridge(x, y, ridges, mask, folds: int = 4, seed: int = 0) -> tuple[float, dict]:
    """The ridge weight with the best mean within-state Spearman (over ``mask``) across ``folds``
    random folds of the states (fit on the others); returns it and every weight's cross-validated
    figure."""
    import numpy as np

    from dreamsteer_jax.eval.probe import within_state_spearman

    fold = np.random.default_rng(seed).permutation(x.shape[0]) % folds
    cv = {}
    for r in ridges:
        rhos = [within_state_spearman(x[fold == f] @ fit_ridge(x[fold != f], y[fold != f], r, mask[fold != f]),
                                      y[fold == f], mask[fold == f])["mean"] for f in range(folds)]
        cv[r] = float(np.nanmean(rhos))
    return max(cv, key=cv.get), cv


def readout_rows(test: dict, scores: dict) -> list[dict]:
    """Rows per (frames, score, candidates): within-state Spearman with the gain and the selection
    lift of the argmax, on the probe outputs ``test`` (``gain``, ``source`` [S, C]); ``scores`` maps
    (frames, score name) to [S, C]."""
    from dreamsteer_jax.eval.probe import candidate_pools, masked_argmax, selection, within_state_spearman

    gain, source = test["gain"], test["source"]
    rows = []
    for (frames, name), s in scores.items():
        for cands, mask in candidate_pools(source).items():
            rho = within_state_spearman(s, gain, mask)
            rows.append({"frames": frames, "score": name, "candidates": cands, "spearman": rho["mean"],
                         "spearman_se": rho["se"], "spearman_n": rho["n"],
                         **selection(gain, source, masked_argmax(s, mask)), "n": int(gain.shape[0])})
    return rows


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import load_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.eval.probe import probe_batches
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env

    if args.train_states < 8 or args.test_states < 2:
        raise ValueError(f"train_states, test_states: expected >= 8 (4 folds) and >= 2, "
                         f"got {args.train_states}, {args.test_states}")
    t0 = time.time()
    if args.from_arrays:
        arrays = dict(np.load(args.from_arrays))
        split = lambda name: {k[len(name) + 1:]: v for k, v in arrays.items() if k.startswith(name + "_")}  # noqa: E731
        _report(args, split("train"), split("test"), t0)
        return
    cfg, system, params = load_bundle(args.checkpoints, args.preset)

    def features_of(tokens, current_decoded, current, imagined, real):
        """Per candidate [C, Df] for each frame kind: its last frame's features minus the start's."""
        def delta(start, last):  # [h, w, 3], [C, h, w, 3]
            f = system.value.frame_features(params.value, jnp.concatenate([last, start[None]]), tokens)
            return f[:-1] - f[-1]

        return {"imagined": delta(current_decoded, imagined[:, -1]), "real": delta(current, real[:, -1])}

    batched_features = jax.jit(jax.vmap(features_of))

    def probe(task: str, n: int) -> dict:
        env = make_env(task, cfg.env)
        table = jnp.asarray(instruction_table(env, text_lib.Tokenizer.from_config(cfg.policy.text)))
        acc: dict = {}
        for _, tokens, out in probe_batches(env, system, cfg.steer, params, table, n, args.batch, args.seed,
                                            outputs=KEEP):
            f = batched_features(tokens, out["current_decoded"], out["current"], out["imagined"], out["real"])
            kept = {"gain": out["gain"], "source": out["source"], "score_imagined": out["score_imagined"],
                    "score_real": out["score_real"], **{f"features_{k}": v for k, v in f.items()}}
            for k, v in jax.device_get(kept).items():
                acc.setdefault(k, []).append(np.asarray(v))  # float32 as computed; the fit casts up
            print(f"{task}: probed {sum(len(g) for g in acc['gain'])}/{n} states, {time.time() - t0:.0f} s",
                  flush=True)
        return {k: np.concatenate(v) for k, v in acc.items()}

    train = probe(args.train_task, args.train_states)
    test = probe(args.test_task, args.test_states)
    os.makedirs(args.results, exist_ok=True)
    np.savez_compressed(os.path.join(args.results, "critic_readout_arrays.npz"),
                        **{f"{split}_{k}": v for split, res in (("train", train), ("test", test)) for k, v in res.items()})
    _report(args, train, test, t0)


def _report(args: Args, train: dict, test: dict, t0: float) -> None:
    """Fits the readouts on ``train``, scores ``test`` (probe arrays) and writes the results file."""
    from dreamsteer_jax.bundle import fingerprint
    from dreamsteer_jax.eval.probe import candidate_pools
    from dreamsteer_jax.eval.report import markdown_table, run_meta, write_results

    scores, chosen = {}, {}
    pools = candidate_pools(train["source"])
    for frames in FRAMES:
        x = train[f"features_{frames}"]
        scores[frames, "critic"] = test[f"score_{frames}"]
        for name, mask in (("readout", pools["all"]), ("readout_policy", pools["policy_samples"])):
            ridge, cv = choose_ridge(x, train["gain"], args.ridges, mask, seed=args.seed)
            scores[frames, name] = test[f"features_{frames}"] @ fit_ridge(x, train["gain"], ridge, mask)
            chosen[f"{frames}/{name}"] = {"ridge": ridge, "cv_spearman": cv}
    rows = readout_rows(test, scores)
    gain = test["gain"]
    summary = {"policy_first_sample": float(gain[:, 0].mean()), "best": float(gain.max(1).mean()),
               "ridge": chosen, "train_states": int(train["gain"].shape[0]), "test_states": int(gain.shape[0]),
               "candidates": int(gain.shape[1]), "feature_dim": int(train["features_real"].shape[-1])}
    cols = ["frames", "score", "candidates", "spearman", "spearman_se", "spearman_n", "selection_gain", "se",
            "over_policy", "over_policy_se", "primitive_rate", "n"]
    write_results("critic_readout", rows, summary,
                  run_meta("critic_readout", args.preset, args.seed, time.time() - t0,
                           config=dataclasses.asdict(args),
                           bundle=None if args.from_arrays else fingerprint(args.checkpoints, args.preset)),
                  args.results, columns=cols,
                  notes="readout: ridge from the critic's features (last frame minus start) to the true gain, "
                        f"fitted on {args.train_task} probe states, scored on {args.test_task} ones.")
    print(markdown_table(rows, cols), summary, flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
