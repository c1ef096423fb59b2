"""Does the base policy fit its own training distribution, open loop? (Separates underfitting
from closed-loop drift when the policy fails.)

    python experiments/policy_fit.py --episodes 8 --windows 64

Generates fresh ``noisy_expert`` episodes on the task (``policy_train``: the policy's own training
distribution), takes ``windows`` demo chunks as ``train.policy_train.policy_examples`` builds them,
samples K chunks from the policy at each chunk's start observation and compares:

  endpoint_error_m   |FK(sample[-1]) - FK(demo[-1])| (end-effector position after H steps)
  mean_endpoint_error_m  the same for the mean of the K sampled end points (bias without spread)
  demo_travel_m      |FK(demo[-1]) - FK(demo[0])|: how far the demo moves; an error close to it
                     means the samples carry little of the demonstrated motion
  joint_error_rad    mean |sample - demo| over the H target rows and 7 joints
  demo_joint_motion_rad  mean |demo[t] - demo[0]| over the same rows
  gripper_error      mean |sample - demo| of the gripper command (in [0, 1])
  target_response_slope  on approach windows (gripper open, target >= 5 cm away in xy): the
                     least-squares slope of the chunk's xy displacement (mean of the K samples'
                     end points) on the xy offset from the end effector to the target's grasp
                     point, both axes pooled; demo_target_response_slope the same for the demo
                     chunks. A policy that reaches for the average object position instead of
                     the one in its images has a slope far below the demos' (needs the dataset's
                     ``target_pos`` field; left out for data without it)
``--data DIR`` evaluates on an existing dataset instead (e.g. the policy's training data: small
error there but large on fresh episodes = overfitting; large on both = underfitting).
Writes results/policy_fit.json (+ .md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import tempfile
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    task: str = "policy_train"
    episodes: int = 8
    windows: int = 64
    num_samples: int = 5
    seed: int = 123
    results: str = "results"
    # An existing dataset folder (e.g. the policy's own training data) instead of fresh episodes:
    # a small error there and a large one on fresh episodes means overfitting, large on both underfitting.
    data: str | None = None


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.data.generate import generate_dataset
    from dreamsteer_jax.data.loader import WindowLoader
    from dreamsteer_jax.data.shards import STEP_FIELDS, read_manifest
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim import kinematics as kin
    from dreamsteer_jax.train import policy_train as pt

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    bundle_id = fingerprint(args.checkpoints, args.preset)
    h = cfg.policy.horizon
    with contextlib.nullcontext(args.data) if args.data is not None else tempfile.TemporaryDirectory() as data:
        if args.data is None:
            generate_dataset("noisy_expert", args.task, args.episodes, data, preset=args.preset, seed=args.seed,
                             batch=args.episodes)
        labelled = "target_pos" in read_manifest(data)["fields"]
        fields = (*STEP_FIELDS, "target_pos") if labelled else None
        raw = WindowLoader([data], window=h + 1, batch_size=args.windows, seed=args.seed, fields=fields).batch(0)
    ex = pt.policy_examples(raw, text_lib.Tokenizer.from_config(cfg.policy.text), h)
    keep = ex["weight"] > 0
    obs = pt.observation_of({k: jnp.asarray(v) for k, v in ex.items()})
    sample = jax.jit(jax.vmap(lambda o, t, r: system.policy.sample(params.policy, o, t, r, args.num_samples)))
    chunks = np.asarray(sample(obs, jnp.asarray(ex["tokens"]), jax.random.split(jax.random.key(args.seed),
                                                                              args.windows)))[keep]
    demo = ex["chunk"][keep]  # [N, H+1, 8]
    ee = jax.jit(jax.vmap(lambda q: kin.fk(q)[0]))
    end_sample = np.asarray(ee(jnp.asarray(chunks[:, :, -1, :7].reshape(-1, 7)))).reshape(*chunks.shape[:2], 3)
    end_demo, start_demo = np.asarray(ee(jnp.asarray(demo[:, -1, :7]))), np.asarray(ee(jnp.asarray(demo[:, 0, :7])))
    figures = {
        "endpoint_error_m": float(np.linalg.norm(end_sample - end_demo[:, None], axis=-1).mean()),
        # the error of the K samples' mean end point: bias alone, without the samples' spread
        "mean_endpoint_error_m": float(np.linalg.norm(end_sample.mean(1) - end_demo, axis=-1).mean()),
        "demo_travel_m": float(np.linalg.norm(end_demo - start_demo, axis=-1).mean()),
        "joint_error_rad": float(np.abs(chunks[:, :, 1:, :7] - demo[:, None, 1:, :7]).mean()),
        "demo_joint_motion_rad": float(np.abs(demo[:, 1:, :7] - demo[:, :1, :7]).mean()),
        "gripper_error": float(np.abs(chunks[:, :, 1:, 7] - demo[:, None, 1:, 7]).mean()),
    }
    counts = {k: int(keep.sum()) for k in figures}
    if labelled:
        offset = (ex["target_pos"][keep] - start_demo)[:, :2]
        approach = (demo[:, 0, 7] < 0.5) & (np.linalg.norm(offset, axis=-1) >= 0.05)
        for name, end in (("target_response_slope", end_sample.mean(1)), ("demo_target_response_slope", end_demo)):
            moved = (end - start_demo)[approach, :2]
            figures[name] = _pooled_slope(offset[approach], moved)
            counts[name] = int(approach.sum())
    rows = [{"metric": k, "value": v, "n": counts[k]} for k, v in figures.items()]
    for r in rows:
        print(r, flush=True)
    write_results("policy_fit", rows, figures,
                  run_meta("policy_fit", args.preset, args.seed, time.time() - t0,
                           config=dataclasses.asdict(args), bundle=bundle_id),
                  args.results, columns=["metric", "value", "n"])


def _pooled_slope(x, y) -> float:
    """Least-squares slope of y on x [N, 2] with one intercept per axis, both axes pooled."""
    if len(x) < 2:
        return float("nan")
    xc, yc = x - x.mean(0), y - y.mean(0)
    return float((xc * yc).sum() / max((xc * xc).sum(), 1e-12))


if __name__ == "__main__":
    main(tyro.cli(Args))
