"""Offline proposal-count curve: how one-step selection scales with the number of policy samples K.

    python experiments/proposal_probe.py --checkpoints runs/sim_bundle --states 64 --ks 1 3 5 7 16 32

The closed-loop sweep (`proposal_count.py`, success vs K) needs hundreds of GPU episodes per K.
This probe predicts its shape in one pass: from the probe states of `eval.probe` (held-out
episodes advanced through reach, grasp and transport) it samples K_max = max(--ks) policy chunks
plus the 8 primitives, rolls every one out in the true simulator and in the world model, and
scores both clips with the learned value (the summary's ``within_state_spearman`` says how well
each score ranks one state's candidates: value error, world-model error, both). Because the
policy samples are i.i.d., the first k of them are a draw of k proposals, so one probe gives, for
every k, the mean true progress gain of the candidate each selector picks among the first k
samples (with or without the primitives):

  best             the candidate with the highest true gain (oracle_all's choice: the ceiling)
  argmax_real      the highest value score on TRUE frames (oracle_world's choice)
  argmax_imagined  the highest value score on decoded imagination (DreamSteer's choice)

k = 1 without primitives is the unsteered policy. Writes `results/proposal_probe.{json,md,png}`;
``rows`` carry ``k``, ``primitives``, ``selector``, ``value`` (mean gain), ``se`` (standard error
over states) and ``primitive_rate``. The per-state arrays the curve is computed from (``gain``,
``score_real``, ``score_imagined``, ``source``: [states, K_max + 8]) go to
`proposal_probe_arrays.npz`, so other selectors can be evaluated on them without probing again.
``summary.by_phase`` splits the states by the task phase they were advanced to (reach, grasp, transport,
place: ``phase_breakdown``), since a critic can rank one phase's chunks and not another's.
"""

from __future__ import annotations

import dataclasses
import os
import time

import tyro

SELECTORS = ("best", "argmax_real", "argmax_imagined")
KEEP = ("gain", "score_real", "score_imagined", "source")  # the probe outputs this script reads


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    task: str = "heldout_ood"
    ks: tuple[int, ...] = (1, 3, 5, 7, 16, 32)
    states: int = 64
    batch: int = 4  # states per compiled batch; K_max = 32 with every probe output: ~15 GB on the CPU, 8: over 24
    seed: int = 0
    results: str = "results"
    from_arrays: str | None = None  # a proposal_probe_arrays.npz: recompute the curve from it, no probing


def selection_curve(res: dict, ks: tuple[int, ...]) -> list[dict]:
    """Rows of the offline selection gain per (k, primitives, selector) from probe outputs ``res``
    (``gain``, ``score_real``, ``score_imagined``, ``source``: [S, C], numpy)."""
    from dreamsteer_jax.eval.probe import candidate_subset, masked_argmax, selection

    gain, source = res["gain"], res["source"]
    n = gain.shape[0]
    scores = {"best": gain, "argmax_real": res["score_real"], "argmax_imagined": res["score_imagined"]}
    rows = []
    for primitives in (False, True):
        for k in ks:
            mask = candidate_subset(source, k, primitives)
            for name in SELECTORS:
                pick = masked_argmax(scores[name], mask)
                rows.append({"k": k, "primitives": primitives, "selector": name,
                             **selection(gain, source, pick), "n": int(n)})
    for r in rows:
        r["value"] = r.pop("selection_gain")
    return rows


def rank_agreement(res: dict) -> dict:
    """Within-state Spearman (``eval.probe.within_state_spearman``) of the three score pairs that
    decide selection: the value on true frames against the true gain (value error), imagination's
    score against the true frames' (world-model error) and against the gain (both), over the policy
    samples and over all candidates. Keys ``"<a>~<b>/<pool>"``, values ``{mean, se, n}``."""
    from dreamsteer_jax.eval.probe import candidate_pools, within_state_spearman

    pairs = {"real~gain": ("score_real", "gain"), "imagined~real": ("score_imagined", "score_real"),
             "imagined~gain": ("score_imagined", "gain")}
    return {f"{name}/{pool}": within_state_spearman(res[a], res[b], mask)
            for name, (a, b) in pairs.items() for pool, mask in candidate_pools(res["source"]).items()}


def phase_breakdown(res: dict) -> dict:
    """Per task phase of the probe states (``eval.probe.PHASES``: state i was advanced by
    ``ADVANCE_CYCLE[i % 4]``), the within-state Spearman of the value on true and on imagined frames with the
    gain, and the one-step lift over the first policy sample (``selection``'s ``over_policy``) of their
    argmax over all candidates (``full``'s pool) and over the policy samples (``policy+steer``'s). A critic
    can rank one phase's chunks and not another's: Table 3 scores the first contact (reach), Table 2 the
    whole task."""
    import numpy as np

    from dreamsteer_jax.eval.probe import (ADVANCE_CYCLE, PHASES, candidate_pools, masked_argmax, probe_advance,
                                           selection, within_state_spearman)

    advance = probe_advance(len(res["gain"]))
    out = {}
    for steps, name in zip(ADVANCE_CYCLE, PHASES):
        sel = np.flatnonzero(advance == steps)
        if sel.size == 0:
            continue
        r = {k: v[sel] for k, v in res.items()}
        row = {"states": int(sel.size), "policy_gain": float(r["gain"][:, 0].mean())}
        for pool, mask in candidate_pools(r["source"]).items():
            for frames in ("real", "imagined"):
                score = r[f"score_{frames}"]
                rho = within_state_spearman(score, r["gain"], mask)
                lift = selection(r["gain"], r["source"], masked_argmax(score, mask))
                row[f"{frames}/{pool}"] = {"rho": rho["mean"], "rho_se": rho["se"], "rho_n": rho["n"],
                                           "lift": lift["over_policy"], "lift_se": lift["over_policy_se"]}
        out[name] = row
    return out


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import load_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.eval.probe import probe_batches
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    if not args.ks or min(args.ks) < 1:
        raise ValueError(f"Args.ks: expected positive sample counts, got {args.ks}")
    t0 = time.time()
    if args.from_arrays:
        res = dict(np.load(args.from_arrays))
        k_max = int((res["source"][0] < SOURCE_PRIMITIVE).sum())
        if max(args.ks) > k_max:
            raise ValueError(f"Args.ks: expected values <= {k_max} (the policy samples in {args.from_arrays}), "
                             f"got {max(args.ks)}")
        _report(args, res, t0)
        return
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    steer_cfg = dataclasses.replace(cfg.steer, max_samples=max(args.ks))
    env = make_env(args.task, cfg.env)
    table = jnp.asarray(instruction_table(env, text_lib.Tokenizer.from_config(cfg.policy.text)))
    outs = []
    for _, _, out in probe_batches(env, system, steer_cfg, params, table, args.states, args.batch, args.seed,
                                   outputs=KEEP):
        outs.append(jax.device_get(out))
        print(f"probed {sum(len(o['gain']) for o in outs)}/{args.states} states, {time.time() - t0:.0f} s", flush=True)
    res = {k: np.concatenate([o[k] for o in outs]) for k in KEEP}
    os.makedirs(args.results, exist_ok=True)
    np.savez_compressed(os.path.join(args.results, "proposal_probe_arrays.npz"), **res)
    _report(args, res, t0)


def _report(args: Args, res: dict, t0: float) -> None:
    """Writes the curve of probe arrays ``res`` (results file, Markdown, plot)."""
    from dreamsteer_jax.bundle import fingerprint
    from dreamsteer_jax.eval.report import run_meta, write_results

    rows = selection_curve(res, tuple(sorted(set(args.ks))))
    summary = {f"{r['selector']}{'+primitives' if r['primitives'] else ''}@{r['k']}": r["value"] for r in rows}
    summary["policy"] = float(res["gain"][:, 0].mean())  # the first sample: no steering
    summary["within_state_spearman"] = rank_agreement(res)
    summary["by_phase"] = phase_breakdown(res)
    meta = run_meta("proposal_probe", args.preset, args.seed, time.time() - t0,
                    config=dataclasses.asdict(args),
                    bundle=None if args.from_arrays else fingerprint(args.checkpoints, args.preset))
    write_results("proposal_probe", rows, summary, meta, args.results,
                  columns=["k", "primitives", "selector", "value", "se", "over_policy", "over_policy_se",
                           "primitive_rate", "n"])
    print(f"wrote {args.results}/proposal_probe.json ({time.time() - t0:.0f} s)", flush=True)
    try:
        _plot(rows, f"{args.results}/proposal_probe.png")
    except ImportError as e:
        print(f"skipped the plot: {e}", flush=True)


def _plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for name in SELECTORS:
        for primitives, style in ((False, "-"), (True, "--")):
            rs = [r for r in rows if r["selector"] == name and r["primitives"] == primitives]
            ax.errorbar([r["k"] for r in rs], [r["value"] for r in rs], yerr=[r["se"] for r in rs], ls=style,
                        marker="o", ms=3, capsize=2, label=f"{name}{' + primitives' if primitives else ''}")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("policy samples k")
    ax.set_ylabel("true progress gain of the pick")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main(tyro.cli(Args))
