"""Does the world model use its actions, and where does its error sit? Two cheap diagnostics.

    python experiments/wm_action_use.py --data runs/sim_data/world_world_train --batches 8

On recorded windows of a dataset (batches of 16 by default):
  action swap    the model's error with each window's own actions against another window's
                 (the batch rolled by one; states, and the dead-reckoned states of the open
                 loop, stay the window's own): teacher forced (one step, ``train.wm_losses``)
                 and after the open-loop objective's ``horizon``-frame rollout. An action-blind
                 model scores the same either way; ``won`` is the fraction of windows where
                 the own actions give the lower error.
  moving patches after a ``horizon``-frame rollout from the first frame, the share of the
                 copy-last-frame error that the 10 % most-changing patches (per window and view)
                 carry, and the model's error over copy-last's on those patches and on the rest.
Writes results/wm_action_use.json (+ .md).
"""

from __future__ import annotations

import dataclasses
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    data: str  # a dataset folder (`dreamsteer generate ...`, or a build's world_world_train)
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    batches: int = 8
    batch_size: int = 16
    horizon: int = 9  # open-loop frames before the supervised one (the probe's H = 10 frames)
    seed: int = 123
    results: str = "results"


def window_errors(module, batch, horizon: int):
    """Per-window errors of one batch (leading B everywhere): teacher forcing own / swapped /
    copy-last, open loop own / swapped, and [B, V, P] last-frame rollout errors of the model and
    of copy-last, with the view mask [B, V] and whether the whole window is valid [B]."""
    import jax
    import jax.numpy as jnp

    from dreamsteer_jax.train import wm_losses as L
    from dreamsteer_jax.train import wm_train as wt

    wm, emb = module.wm, module.wm.embodiment
    z, ctl, vm, valid = wt._inputs(module, batch, horizon + 2)
    swapped = dict(ctl, **{emb.action_field: jnp.roll(ctl[emb.action_field], 1, axis=0)})
    mean = lambda terms: terms[0] / jnp.maximum(terms[1], 1.0)  # noqa: E731
    tf = lambda c: jax.vmap(lambda *a: L.teacher_forcing_terms(wm, *a))(z, c, vm, valid)  # noqa: E731
    ol = lambda c: jax.vmap(lambda *a: L.open_loop_terms(wm, *a, horizon))(z, c, vm, valid)  # noqa: E731
    (tf_own, copy), (tf_swap, _) = tf(ctl), tf(swapped)

    def last_frame(z, ctl, vm):
        first = {f: ctl[f][:1] for f in emb.state_fields}
        imagined = wm.rollout(z[:1], {emb.action_field: ctl[emb.action_field][:horizon], **first}, vm, horizon)
        return jnp.sum((imagined[-1] - z[horizon]) ** 2, -1), jnp.sum((z[0] - z[horizon]) ** 2, -1)  # [V, P]

    e_model, e_copy = jax.vmap(last_frame)(z, ctl, vm)
    return {"tf_own": mean(tf_own), "tf_swapped": mean(tf_swap), "tf_copy": mean(copy),
            "ol_own": mean(ol(ctl)), "ol_swapped": mean(ol(swapped)),
            "patch_model": e_model, "patch_copy": e_copy, "view_mask": vm, "valid": jnp.all(valid, axis=1)}


def moving_patch_figures(patch_model, patch_copy, top_fraction: float = 0.1) -> dict:
    """[N, P] last-frame errors of the model and of copy-last (one row per window and present
    view) -> the figures of the module doc."""
    import numpy as np

    top = patch_copy >= np.quantile(patch_copy, 1.0 - top_fraction, axis=1, keepdims=True)
    return {"copy_error_share_top": float(patch_copy[top].sum() / patch_copy.sum()),
            "model_over_copy_top": float(patch_model[top].sum() / patch_copy[top].sum()),
            "model_over_copy_rest": float(patch_model[~top].sum() / max(patch_copy[~top].sum(), 1e-12))}


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.data.loader import WindowLoader
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.train import wm_train as wt

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    bundle_id = fingerprint(args.checkpoints, args.preset)
    graphdef, state = nnx.split(wt.WMTrainModule(params.world_model.merge(), system.vision, params.vision))
    errors = jax.jit(lambda s, b: window_errors(nnx.merge(graphdef, s), b, args.horizon))
    loader = WindowLoader(args.data, window=args.horizon + 2, batch_size=args.batch_size, seed=args.seed)
    outs = []
    for i in range(args.batches):
        batch = {k: jnp.asarray(v) for k, v in loader.batch(i).items() if getattr(v, "dtype", None) != object}
        outs.append(jax.device_get(errors(state, batch)))
    res = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    ok = res["valid"]
    rows = []
    for kind in ("tf", "ol"):
        own, swap = res[f"{kind}_own"][ok], res[f"{kind}_swapped"][ok]
        rows.append({"metric": f"{kind}_mse", "actions": "own", "value": float(own.mean()), "n": int(ok.sum())})
        rows.append({"metric": f"{kind}_mse", "actions": "swapped", "value": float(swap.mean()), "n": int(ok.sum()),
                     "won": float(np.mean(own < swap)), "won_by_10pct": float(np.mean(own < 0.9 * swap))})
    rows.append({"metric": "tf_mse", "actions": "copy_last", "value": float(res["tf_copy"][ok].mean()),
                 "n": int(ok.sum())})
    present = res["view_mask"] & ok[:, None]  # [B, V]
    patches = moving_patch_figures(res["patch_model"][present], res["patch_copy"][present])
    rows += [{"metric": k, "value": v, "n": int(present.sum())} for k, v in patches.items()]
    summary = {f"{r['metric']}_{r.get('actions', '')}".rstrip("_"): r["value"] for r in rows}
    meta = run_meta("wm_action_use", args.preset, args.seed, time.time() - t0,
                    config=dataclasses.asdict(args), bundle=bundle_id)
    write_results("wm_action_use", rows, summary, meta, args.results,
                  columns=["metric", "actions", "value", "won", "won_by_10pct", "n"])
    for r in rows:
        print(r, flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
