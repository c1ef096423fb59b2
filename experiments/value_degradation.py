"""Does the value model read image degradation as progress? A check on the steering signal.

    python experiments/value_degradation.py --data runs/sim_data/world_world_train --frames 32

Steering scores decoded imagined frames, which an MSE-trained world model blurs more with each
rollout step. If the value model scored that blur as progress (or regress), every imagined clip
would carry a bias unrelated to the chunk. From ``frames`` recorded frames (scored view) of a
dataset, this scores H-frame clips that stay at the current frame while its latents drift:
  static          z_t repeated: 0 up to float error (the critic is antisymmetric)
  drift_to_mean   z_t + (k/H) * lambda * (mean z - z_t) for k = 1..H: the regression-to-the-mean
                  blur of an uncertain world model, growing along the clip
  latent_noise    z_t + sigma * N(0, 1), fresh at each step
and, for scale, the recorded next H frames through the tokenizer ("true_future"). Every clip's
first frame is the decoded current frame, as in the pipeline. Writes
results/value_degradation.json (+ .md): mean and std of the trajectory score per clip kind.
"""

from __future__ import annotations

import dataclasses
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    data: str  # a dataset folder (`dreamsteer generate ...`, or a build's world_world_train); its first shard is read
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    frames: int = 32
    horizon: int = 10
    drift: tuple[float, ...] = (0.1, 0.3, 0.6)  # lambda values
    noise: tuple[float, ...] = (0.02, 0.05)  # sigma values
    seed: int = 0
    results: str = "results"


def sample_windows(arrays: dict, horizon: int, n: int, rng) -> tuple[list[int], list[int]]:
    """``n`` (episode, t) pairs whose frames t..t+horizon are all valid steps."""
    import numpy as np

    windows = np.lib.stride_tricks.sliding_window_view(np.asarray(arrays["valid"]), horizon + 1, axis=1)
    eps, ts = np.nonzero(windows.all(axis=-1))  # row-major: episode, then start step
    if len(eps) < n:
        raise ValueError(f"--frames: expected at most {len(eps)} (windows of {horizon + 1} valid steps "
                         f"in the first shard), got {n}")
    pick = rng.choice(len(eps), n, replace=False)
    return eps[pick].tolist(), ts[pick].tolist()


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.data.shards import load_shard, read_manifest
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.steer.pipeline import decode_view, score_frames

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    bundle_id = fingerprint(args.checkpoints, args.preset)
    view, h = cfg.steer.score_view, args.horizon
    arrays, meta = load_shard(args.data, read_manifest(args.data)["shards"][0]["name"])
    rng = np.random.default_rng(args.seed)
    eps, ts = sample_windows(arrays, h, args.frames, rng)
    clips = np.stack([arrays["images"][e, t:t + h + 1] for e, t in zip(eps, ts)])  # [N, H+1, V, h, w, 3]
    tok = text_lib.Tokenizer.from_config(cfg.policy.text)
    tokens = jnp.asarray(np.stack([tok.encode(meta[e]["instruction"])[0] for e in eps]))

    encode = jax.jit(jax.vmap(jax.vmap(lambda x: system.vision.encode(params.vision, x))))  # [N, F, V, ...]
    decode = jax.jit(lambda z: decode_view(system, params, z, view))  # [N, F, V, P, Dx] -> [N, F, h, w, 3]
    score = jax.jit(jax.vmap(lambda cur, frames, t: score_frames(system, params, cur, frames, t)))
    z = encode(jnp.asarray(clips))  # [N, H+1, V, P, Dx]
    z_now = z[:, :1]  # [N, 1, V, P, Dx]
    z_mean = z_now.mean(axis=(0, 2, 3), keepdims=True)
    k = (jnp.arange(1, h + 1, dtype=jnp.float32) / h)[None, :, None, None, None]
    current = decode(z_now)[:, 0]  # [N, h, w, 3]

    def scored(kind: str, param: float | None, z_future) -> dict:
        s = np.asarray(score(current, decode(z_future), tokens))
        return {"method": kind, "param": param, "mean_score": float(s.mean()), "std_score": float(s.std()),
                "n": len(s)}

    keys = jax.random.split(jax.random.key(args.seed), len(args.noise))
    rows = [scored("true_future", None, z[:, 1:]), scored("static", None, jnp.repeat(z_now, h, axis=1))]
    rows += [scored("drift_to_mean", lam, z_now + k * lam * (z_mean - z_now)) for lam in args.drift]
    rows += [scored("latent_noise", sig, z_now + sig * jax.random.normal(key, (z.shape[0], h, *z.shape[2:])))
             for sig, key in zip(args.noise, keys)]
    for r in rows:
        print(r, flush=True)
    meta_out = run_meta("value_degradation", args.preset, args.seed, time.time() - t0, data=args.data,
                        checkpoints=args.checkpoints, frames=args.frames, horizon=h, bundle=bundle_id)
    write_results("value_degradation", rows, {"horizon": h, "frames": args.frames}, meta_out, args.results)


if __name__ == "__main__":
    main(tyro.cli(Args))
