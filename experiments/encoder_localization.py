"""Can the policy's image encoder learn where the target is, and from how many scenes?

    python experiments/encoder_localization.py --scenes 1536 --steps 600

A diagnostic for the base policy (issue 4). The policy's ``ConvEncoder`` (the `sim` preset's
channels and strides, one encoder shared by the three views) plus an MLP head is trained on one
job only: regress the named object's grasp point (x, y) from the views of freshly reset
``policy_train`` scenes (AdamW, lr 3e-4, batch 64). ``holdout`` scenes are never trained on.
Rows: the train-batch MSE (standardised units) and the held-out xy error in metres, every
``eval_every`` steps, beside the error of always answering the mean position. A large gap
between training and held-out error means the encoder memorises scenes rather than learning to
localise: then the number of distinct scenes (object placements) limits the policy, since a
behaviour-cloning set of N demos holds only N placements.
Writes results/encoder_localization.json (+ .md).
"""

from __future__ import annotations

import dataclasses
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "sim"
    task: str = "policy_train"
    scenes: int = 1536  # distinct reset scenes (object placements), training + holdout
    holdout: int = 256
    steps: int = 600
    batch: int = 64
    lr: float = 3e-4
    eval_every: int = 200
    seed: int = 0
    results: str = "results"


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax
    from flax import nnx

    from dreamsteer_jax.configs import get_config
    from dreamsteer_jax.data.scenes import render_scenes
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models.encoders import MLP, ConvEncoder
    from dreamsteer_jax.sim.env import make_env

    if not 0 < args.holdout < args.scenes:
        raise ValueError(f"holdout: expected in (0, scenes={args.scenes}), got {args.holdout}")
    t_start = time.time()
    cfg = get_config(args.preset)
    pc = cfg.policy
    env = make_env(args.task, cfg.env)

    scenes = render_scenes(env, args.scenes, seed=args.seed)
    images, xy = scenes["images"], scenes["target_pos"][:, :2]
    n_train = args.scenes - args.holdout
    center, scale = xy[:n_train].mean(0), xy[:n_train].std(0)
    labels = (xy - center) / scale

    class Localiser(nnx.Module):
        def __init__(self, rngs: nnx.Rngs):
            self.encoder = ConvEncoder(pc.image_size, pc.enc_channels, pc.enc_strides, pc.width, rngs=rngs)
            self.head = MLP(pc.num_views * pc.width, pc.width, 2, rngs=rngs)

        def __call__(self, views):  # [V, h, w, 3] -> standardised (x, y)
            return self.head(jax.vmap(self.encoder)(views).reshape(-1))

    model = Localiser(nnx.Rngs(args.seed))
    opt = nnx.Optimizer(model, optax.adamw(args.lr, weight_decay=0.01), wrt=nnx.Param)

    @nnx.jit
    def update(model, opt, x, y):
        loss, grads = nnx.value_and_grad(lambda m: jnp.mean((jax.vmap(m)(x) - y) ** 2))(model)
        opt.update(model, grads)
        return loss

    predict = nnx.jit(lambda m, x: jax.vmap(m)(x))
    baseline = float(np.linalg.norm(xy[n_train:] - center, axis=-1).mean())
    rng = np.random.default_rng(args.seed)
    rows = []
    for step in range(args.steps):
        idx = rng.integers(0, n_train, args.batch)
        loss = float(update(model, opt, jnp.asarray(images[idx]), jnp.asarray(labels[idx])))
        if (step + 1) % args.eval_every == 0 or step + 1 == args.steps:
            pred = np.concatenate([np.asarray(predict(model, jnp.asarray(images[i:i + 64])))
                                   for i in range(n_train, args.scenes, 64)]) * scale + center
            rows.append({"step": step + 1, "train_mse": loss,
                         "heldout_xy_error_m": float(np.linalg.norm(pred - xy[n_train:], axis=-1).mean()),
                         "mean_position_error_m": baseline, "train_scenes": n_train})
            print(rows[-1], flush=True)
    summary = {"final": rows[-1], "label": "grasp point (x, y) of the named object, standardised on the train scenes"}
    write_results("encoder_localization", rows, summary,
                  run_meta("encoder_localization", args.preset, args.seed, time.time() - t_start,
                           config=dataclasses.asdict(args)),
                  args.results, columns=["step", "train_scenes", "train_mse", "heldout_xy_error_m",
                                         "mean_position_error_m"])


if __name__ == "__main__":
    main(tyro.cli(Args))
