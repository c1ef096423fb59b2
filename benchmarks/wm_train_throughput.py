"""World-model training throughput at the paper's scale (random latents, one GPU).

    python benchmarks/wm_train_throughput.py                    # GPU: paper preset, batch 2
    python benchmarks/wm_train_throughput.py --preset tiny --batch 2 --warmup 1 --steps 2   # CPU smoke

One teacher-forcing update (the trainer's recipe: float32 master weights cast to bf16 for the
forward/backward pass, AdamW + clipping from ``trainer.make_optimizer``, donated state) on
``batch`` windows of ``window`` frames (paper: T_c = 16) of random latents with all views present.
The frozen visual encoder is not part of this measurement (the world model trains on its latents).
``warmup`` untimed steps, then ``steps`` timed steps (each ended by ``block_until_ready``;
throughput from the median). Visual tokens/s per GPU = batch * window * V * P / step time; MFU = analytic FLOPs
(``world_model.train_flops``: 3 x forward) / step time / ``peak_tflops``.
A second row times the forward pass alone (the same teacher-forcing loss, no gradient) on the same
batch: the paper preset's "one forward" time. The summary records the parameter count.
Writes results/wm_train_throughput.json (+ .md).

Memory (measured on an H100, session 7): batch 4 asked cuDNN for 108 GiB and failed (no remat), so the
default is batch 2; peak memory is recorded in the row where the backend reports it.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "paper"
    batch: int = 2
    window: int | None = None  # frames per training window (default: the preset's wm_window)
    views: int | None = None  # default: the preset's num_views
    warmup: int = 20
    steps: int = 50
    attention: str = "cudnn"  # world-model attention_impl (cuDNN where it applies, else XLA)
    bf16: bool = True
    peak_tflops: float = 989.0  # dense bf16 peak of the card (H100 SXM / H200)
    seed: int = 0
    results: str = "results"


def fake_batch(cfg, batch: int, window: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(batch, window, 4))
    return {
        "z": rng.normal(size=(batch, window, cfg.num_views, cfg.num_patches, cfg.latent_dim)).astype(np.float32),
        "actions": np.concatenate([rng.normal(0, 0.02, (batch, window, 6)), rng.uniform(size=(batch, window, 1))],
                                  -1).astype(np.float32),
        "ee_pos": rng.normal(0.4, 0.1, (batch, window, 3)).astype(np.float32),
        "ee_quat": (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32),
        "gripper_width": rng.uniform(0, 0.08, (batch, window, 1)).astype(np.float32),
        "view_mask": np.ones((batch, cfg.num_views), bool),
        "valid": np.ones((batch, window), bool),
    }


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from dreamsteer_jax.configs import get_config
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import world_model as wm
    from dreamsteer_jax.train import wm_losses as L
    from dreamsteer_jax.train.trainer import TrainConfig, apply_optimizer, make_optimizer

    t_start = time.time()
    full = get_config(args.preset)
    cfg = dataclasses.replace(full.world_model, attention_impl=args.attention or None,
                              num_views=args.views or full.world_model.num_views)
    window = args.window or full.train.wm_window
    model = wm.WorldModel(cfg, rngs=nnx.Rngs(args.seed))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    del model
    train_cfg = TrainConfig(steps=max(args.warmup + args.steps, 1), lr=1e-4, weight_decay=1e-2,
                            warmup_steps=min(10, args.warmup + args.steps), grad_clip=1.0, bf16=args.bf16)
    tx = make_optimizer(train_cfg)
    opt_state = tx.init(params)
    dt = jnp.bfloat16 if args.bf16 else jnp.float32
    cast = lambda tree: jax.tree.map(  # noqa: E731
        lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)

    def loss_fn(p, batch):
        m = nnx.merge(graphdef, cast(p), rest)
        controls = {k: batch[k] for k in ("actions", "ee_pos", "ee_quat", "gripper_width")}
        loss, _ = L.teacher_forcing_loss(m, batch["z"].astype(dt), controls, batch["view_mask"], batch["valid"])
        return loss

    def update(p, o, batch):
        loss, grads = jax.value_and_grad(loss_fn)(p, batch)
        p, o, _ = apply_optimizer(tx, train_cfg, grads, o, p, train_cfg.warmup_steps, train_cfg.steps)
        return p, o, loss

    update = jax.jit(update, donate_argnums=(0, 1))
    batch = jax.device_put(fake_batch(cfg, args.batch, window, args.seed))
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    print(f"wm_train_throughput: {jax.devices()[0].device_kind}, preset {args.preset}, {n_params / 1e6:.0f}M params, "
          f"batch {args.batch} x {window} frames x {cfg.num_tokens} visual tokens, {'bf16' if args.bf16 else 'fp32'}, "
          f"attention {args.attention}", flush=True)
    t0 = time.perf_counter()
    try:
        new_params, new_opt, loss = update(params, opt_state, batch)
        loss.block_until_ready()
    except Exception as e:  # noqa: BLE001 - e.g. cuDNN refusing a shape at compile time
        if args.attention != "cudnn":
            raise
        print(f"!! cuDNN attention failed ({type(e).__name__}: {str(e)[:300]}); rerunning with XLA attention", flush=True)
        return main(dataclasses.replace(args, attention="xla"))
    params, opt_state = new_params, new_opt
    compile_s = time.perf_counter() - t0
    print(f"first step (compile) {compile_s:.1f} s, loss {float(loss):.4f}", flush=True)
    state = {"params": params, "opt": opt_state}

    def train_step():
        state["params"], state["opt"], out = update(state["params"], state["opt"], batch)
        return out

    times = _timed(train_step, args.warmup - 1, args.steps)
    loss = train_step()
    step_s = float(np.median(times))
    tokens = args.batch * window * cfg.num_tokens
    flops = wm.train_flops(cfg, args.batch, window)
    tflops = flops / step_s / 1e12
    mem = {}
    try:
        stats = jax.devices()[0].memory_stats() or {}
        mem = {"peak_gib": stats.get("peak_bytes_in_use", 0) / 2**30, "limit_gib": stats.get("bytes_limit", 0) / 2**30}
    except Exception:  # noqa: BLE001 - not every backend reports memory
        pass
    row = {"variant": "teacher_forcing", "batch": args.batch, "window": window, "views": cfg.num_views,
           "median_ms": 1000.0 * step_s, "p90_ms": 1000.0 * float(np.percentile(times, 90)), "calls": args.steps,
           "mean_ms": 1000.0 * float(np.mean(times)),
           "visual_tokens_per_s": tokens / step_s, "tflops": tflops, "mfu_pct": 100.0 * tflops / args.peak_tflops,
           "gflop_per_step": flops / 1e9, "compile_s": compile_s, "final_loss": float(loss), **mem}
    print(f"step {1000 * step_s:.1f} ms, {tokens / step_s:,.0f} visual tokens/s, {tflops:.1f} TFLOP/s, "
          f"MFU {row['mfu_pct']:.1f}% of {args.peak_tflops:.0f}" + (f", peak memory {mem['peak_gib']:.1f} GiB" if mem else ""),
          flush=True)
    forward = jax.jit(loss_fn)
    t0 = time.perf_counter()
    forward(state["params"], batch).block_until_ready()
    fwd_compile_s = time.perf_counter() - t0
    fwd_times = _timed(lambda: forward(state["params"], batch), args.warmup - 1, args.steps)
    fwd_s = float(np.median(fwd_times))
    fwd_tflops = flops / 3 / fwd_s / 1e12
    rows = [row, {"variant": "forward", "batch": args.batch, "window": window, "views": cfg.num_views,
                  "median_ms": 1000.0 * fwd_s, "p90_ms": 1000.0 * float(np.percentile(fwd_times, 90)),
                  "calls": args.steps, "mean_ms": 1000.0 * float(np.mean(fwd_times)),
                  "visual_tokens_per_s": tokens / fwd_s, "tflops": fwd_tflops,
                  "mfu_pct": 100.0 * fwd_tflops / args.peak_tflops, "gflop_per_step": flops / 3 / 1e9,
                  "compile_s": fwd_compile_s}]
    print(f"forward only {1000 * fwd_s:.1f} ms, {fwd_tflops:.1f} TFLOP/s", flush=True)
    summary = {"params": n_params, "forward_ms": 1000.0 * fwd_s,
               "visual_tokens_per_s_per_gpu": tokens / step_s, "mfu_pct": row["mfu_pct"], "peak_tflops": args.peak_tflops,
               "flops": "analytic: world_model.train_flops (3 x forward, useful attention keys only)",
               "note": "per-step wall times, each ended by block_until_ready; throughput from the median step"}
    write_results("wm_train_throughput", rows, summary,
                  run_meta("wm_train_throughput", args.preset, args.seed, time.time() - t_start,
                           config=dataclasses.asdict(args)),
                  args.results, columns=["variant", "batch", "window", "views", "median_ms", "visual_tokens_per_s",
                                         "tflops", "mfu_pct", "compile_s"])


def _timed(fn, warmup: int, calls: int) -> list[float]:
    """Wall seconds of ``calls`` calls of ``fn`` (each ended by ``block_until_ready``) after ``warmup`` untimed ones."""
    import jax

    for _ in range(max(warmup, 0)):
        jax.block_until_ready(fn())
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times


if __name__ == "__main__":
    main(tyro.cli(Args))
