"""Are the steering candidates' actions in the world model's training distribution?

    python experiments/candidate_actions.py --states 8 --results results/cpu/candidate_actions

Compares per-step action statistics (translation and rotation norms, gripper channel) of
  - each world-data kind (``sim.expert.POLICIES`` on ``world_train``: what the world model and the
    value are trained on), ``--episodes`` episodes of ``--steps`` control steps each, no rendering;
  - each candidate source (the policy samples as FK deltas, each primitive) at the probe states
    (``eval.probe.probe_batches``, heldout_ood), beside their mean value score on true and on
    imagined frames, their true progress gain, and the per-step pair scores of their imagined and
    real clips (``eval.probe.clip_scores``, consecutive rule: the steps sum to the scores).
Writes ``candidate_actions.json`` rows ``{"group", "kind" ("data"|"candidate"), "n", "dp_mean", "dp_p90",
"drot_mean", "grip_mean", "grip_binary_share", ["score_real", "score_imagined", "gain",
"imagined_per_step", "real_per_step"]}``; its summary holds ``decoding_gap``: the value's pair score
from each probe state's true frame to the same frame through the tokenizer (encode -> decode),
which is 0 for a critic that does not read decoding as progress.
"""

from __future__ import annotations

import dataclasses
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    states: int = 8
    batch: int = 8
    episodes: int = 4  # per data kind
    steps: int = 50
    seed: int = 0
    results: str = "results"


def action_stats(actions) -> dict:
    """Per-step statistics of actions [..., 7] (dp 3, rotvec 3, gripper 1)."""
    import numpy as np

    a = np.asarray(actions, np.float64).reshape(-1, 7)
    dp, drot, grip = np.linalg.norm(a[:, :3], axis=1), np.linalg.norm(a[:, 3:6], axis=1), a[:, 6]
    return {"n": len(a), "dp_mean": float(dp.mean()), "dp_p90": float(np.quantile(dp, 0.9)),
            "drot_mean": float(drot.mean()), "grip_mean": float(grip.mean()),
            "grip_binary_share": float(np.isin(np.round(grip, 3), (0.0, 1.0)).mean())}


def data_actions(env, kind: str, episodes: int, steps: int, seed: int):
    """Executed actions [episodes, steps, 7] of data kind ``kind`` from fresh resets
    (``sim.expert.run_episodes``)."""
    import jax

    from dreamsteer_jax.sim import expert as expert_lib

    rngs = jax.random.split(jax.random.key(seed), episodes)
    return expert_lib.run_episodes(env, expert_lib.POLICIES[kind], rngs, expert_lib.policy_noise(kind), steps)[2]


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table
    from dreamsteer_jax.eval.probe import clip_scores, probe_batches
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim import expert as expert_lib
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.steer.candidates import source_groups

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    bundle_id = fingerprint(args.checkpoints, args.preset)
    rows = []
    world = make_env("world_train", cfg.env)
    for kind in expert_lib.POLICIES:
        rows.append({"group": kind, "kind": "data",
                     **action_stats(data_actions(world, kind, args.episodes, args.steps, args.seed))})
        print(rows[-1], flush=True)
    env = make_env("heldout_ood", cfg.env)
    table = jnp.asarray(instruction_table(env, text_lib.Tokenizer.from_config(cfg.policy.text)))
    per_step = clip_scores(system, params)
    gap = jax.jit(jax.vmap(lambda a, b, tok: system.value.progress(params.value, a, b, tok)))
    keys = ("source", "actions", "score_real", "score_imagined", "gain")
    res = {k: [] for k in (*keys, "imagined_per_step", "real_per_step", "decoding_gap")}
    for _, tokens, out in probe_batches(env, system, cfg.steer, params, table, args.states, args.batch, args.seed):
        scores = per_step(tokens, out)
        out = jax.device_get(out)
        for k in keys:
            res[k].append(out[k])
        res["imagined_per_step"].append(np.asarray(scores["imagined", "consecutive"]))
        res["real_per_step"].append(np.asarray(scores["real", "consecutive"]))
        res["decoding_gap"].append(np.asarray(gap(out["current"], out["current_decoded"], tokens)))
    res = {k: np.concatenate(v) for k, v in res.items()}
    for name, mask in source_groups(res["source"], "policy_samples").items():
        rows.append({"group": name, "kind": "candidate", **action_stats(res["actions"][mask]),
                     **{k: float(res[k][mask].mean()) for k in ("score_real", "score_imagined", "gain")},
                     **{k: np.round(res[k][mask].mean(0), 4).tolist() for k in ("imagined_per_step", "real_per_step")}})
        print(rows[-1], flush=True)
    summary = {"decoding_gap": {"mean": float(res["decoding_gap"].mean()), "std": float(res["decoding_gap"].std()),
                                "n": int(res["decoding_gap"].size)}}
    print(summary, flush=True)
    cols = ["group", "kind", "n", "dp_mean", "dp_p90", "drot_mean", "grip_mean", "grip_binary_share", "score_real",
            "score_imagined", "gain"]
    meta = run_meta("candidate_actions", args.preset, args.seed, time.time() - t0,
                    config=dataclasses.asdict(args), bundle=bundle_id)
    write_results("candidate_actions", rows, summary, meta, args.results, columns=cols,
                  notes="dp / drot: per-step translation (m) and rotation (rad) norms; grip: the gripper channel "
                        "(data: 0 open / 1 closed commands).")


if __name__ == "__main__":
    main(tyro.cli(Args))
