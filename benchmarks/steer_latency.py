"""Steering-step imagination latency at the paper's scale: 13 candidates x H=10 world-model rollouts.

    python benchmarks/steer_latency.py                                  # GPU: paper preset, 1 and 2 views
    python benchmarks/steer_latency.py --preset tiny --calls 3 --views 1 --warmup 1   # CPU smoke run

One run, one set of random weights and inputs per view count (bf16 parameters and activations,
fp32 accumulation inside the matmuls, fp32 norms/softmax; one ground-truth context frame),
four variants of the same computation:

  cached      ``world_model.rollout_candidates``: ONE jit; the control stream of all candidates
              and frames in one pass, then H visual-only steps batched over candidates with
              per-layer KV rings updated in place (see ``WorldModel._imagine``)
  recompute   one jit, ``jax.vmap`` over candidates of ``rollout_recompute``: every step reruns
              the whole (Tctx + H - 1)-frame buffer (no cache)
  sequential  a Python loop over candidates calling a jitted single-candidate cached
              ``world_model.rollout`` (how the paper ran them: one after another)
  torch       the PyTorch port (benchmarks/torch_world_model.py) with the same weights,
              ``torch.compile`` + ``F.scaled_dot_product_attention``; checked against ``cached``
              first (skipped with a printed reason when torch is missing)

Timings: median and p90 over ``calls`` calls after ``warmup`` calls, each ended by
``block_until_ready`` (torch: ``cuda.synchronize``). FLOPs are counted analytically
(``world_model.rollout_flops``); TFLOP/s uses each variant's own count; ``pct_of_floor`` =
floor / median with floor = the cached (necessary) FLOPs / the card's peak dense bf16 rate
(``--peak-tflops``; H100 SXM and H200: 989). Writes results/steer_latency.json (+ .md).
"""

from __future__ import annotations

import dataclasses
import functools
import re
import time
from pathlib import Path

import numpy as np
import tyro

VARIANTS = ("cached", "recompute", "sequential", "torch")


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "paper"
    views: tuple[int, ...] = (1, 2)
    candidates: int = 13
    horizon: int = 10
    calls: int = 30
    warmup: int = 3
    variants: tuple[str, ...] = VARIANTS
    dtype: str = "bfloat16"
    attention: str = "cudnn"  # world-model attention_impl ("cudnn" where it applies, else XLA; "xla")
    peak_tflops: float = 989.0  # dense bf16 peak of the card (H100 SXM / H200)
    torch_compile: bool = True
    torch_mode: str | None = None  # torch.compile mode (None = default; e.g. "max-autotune-no-cudagraphs")
    # lax.scan unroll of the cached rollout's H steps (SteerConfig.rollout_unroll; >= H: no loop)
    unroll: int = 1
    # the cached rollout's H steps as this many scans, each attending only the filled KV-ring slots
    # (WorldModel._imagine; 1: one scan reading every slot at every step)
    ring_segments: int = 1
    # world-model ring_attention: the cached rollout's one-frame temporal attention over the KV ring
    # ("sdpa": attention.attend, einsums with a query length of 1; "reduce": attention.attend_one_query)
    ring_attention: str = "sdpa"
    dump_hlo: bool = False  # write the cached variant's optimised HLO next to the results
    profile: str | None = None  # folder for a jax.profiler trace of 3 cached calls per view count (summarised
    # into the results by benchmarks/trace_summary.py: kernels, idle fraction, time by kernel category)
    check_tol: float = 0.05  # agreement check: max |diff| <= tol * max |cached|
    out_scale: float = 0.1  # random output head: the untrained zero head would predict "no change"
    seed: int = 0
    results: str = "results"


def time_calls(fn, calls: int, warmup: int, sync) -> list[float]:
    """Per-call milliseconds of ``calls`` calls after ``warmup`` untimed ones (compiled already)."""
    for _ in range(warmup):
        sync(fn())
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        sync(fn())
        times.append(1000.0 * (time.perf_counter() - t0))
    return times


def make_model(args: Args, views: int):
    """(cfg, bf16 params, z0 [1, V, P, Dx], context controls, chunks [C, H, 7], view mask,
    per-candidate full controls [C, H, .])."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from dreamsteer_jax.models import ModelParams
    from dreamsteer_jax.models import world_model as wm

    if args.preset not in wm.PRESETS:
        raise KeyError(f"--preset {args.preset!r} unknown; valid: {sorted(wm.PRESETS)}")
    base = wm.PRESETS[args.preset]  # = configs.get_config(preset).world_model, without importing the simulator
    cfg = dataclasses.replace(base, num_views=views, attention_impl=args.attention or None,
                              ring_attention=args.ring_attention)
    model = wm.WorldModel(cfg, rngs=nnx.Rngs(args.seed))
    k = model.out_proj.kernel
    model.out_proj.kernel[...] = args.out_scale / np.sqrt(cfg.d_model) * jax.random.normal(jax.random.key(1), k.shape)
    dt = jnp.dtype(args.dtype)
    params = wm.cast_params(ModelParams.of(model), dt)
    del model
    rng = np.random.default_rng(args.seed)
    z0 = jnp.asarray(rng.normal(size=(1, views, cfg.num_patches, cfg.latent_dim)), dt)
    ctx = {"actions": jnp.zeros((0, 7), jnp.float32), "ee_pos": jnp.asarray([[0.45, 0.0, 0.3]], jnp.float32),
           "ee_quat": jnp.asarray([[0.0, 1.0, 0.0, 0.0]], jnp.float32), "gripper_width": jnp.asarray([[0.04]], jnp.float32)}
    c, h = args.candidates, args.horizon
    chunks = np.concatenate([rng.uniform(-0.02, 0.02, (c, h, 3)), rng.uniform(-0.05, 0.05, (c, h, 3)),
                             rng.uniform(0, 1, (c, h, 1))], -1)
    chunks = jnp.asarray(chunks, jnp.float32)
    view_mask = jnp.ones((views,), bool)
    emb = wm.get_embodiment(cfg.embodiment)
    full = jax.vmap(lambda ch: wm.imagined_controls(emb, dict(ctx, actions=ch), 1))(chunks)
    return cfg, params, z0, ctx, chunks, view_mask, full


def run_views(args: Args, views: int, save=lambda rows, info: None) -> tuple[list[dict], dict]:
    """All variants at one view count; ``save(rows, info)`` after each measured variant."""
    import jax
    import jax.numpy as jnp

    from dreamsteer_jax.models import world_model as wm

    cfg, params, z0, ctx, chunks, view_mask, full = make_model(args, views)
    c, h = args.candidates, args.horizon
    flops = {m: wm.rollout_flops(cfg, c, 1, h, m) for m in ("cached", "recompute", "sequential")}
    floor_ms = 1000.0 * flops["cached"] / (args.peak_tflops * 1e12)
    print(f"\n## {views} view(s): {cfg.num_tokens} visual tokens/frame, {wm.param_count(cfg) / 1e6:.0f}M params, "
          f"{flops['cached'] / 1e12:.2f} TFLOP per steering step (cached); floor {floor_ms:.1f} ms at "
          f"{args.peak_tflops:.0f} TFLOP/s", flush=True)
    sync = jax.block_until_ready

    # the cached variant is compiled ahead of time so that its optimised HLO can be inspected
    t0 = time.perf_counter()
    cached = jax.jit(functools.partial(wm.rollout_candidates, unroll=args.unroll,
                                       ring_segments=args.ring_segments)).lower(
        params, z0, ctx, chunks, view_mask).compile()
    compile_cached = time.perf_counter() - t0
    hlo = cached.as_text()
    if args.dump_hlo:
        Path(args.results).mkdir(parents=True, exist_ok=True)
        Path(args.results, f"steer_latency_cached_{views}view.hlo.txt").write_text(hlo)
    recompute = jax.jit(jax.vmap(lambda p, z, ctl, vm: wm.rollout_recompute(p, z, ctl, vm, h), in_axes=(None, None, 0, None)))
    single = jax.jit(lambda p, z, ctl, vm: wm.rollout(p, z, ctl, vm, h))
    # inputs of the baselines built once, outside the timing: per candidate, H actions and the
    # context frame's state (the rollouts dead-reckon the rest themselves)
    first_state = lambda d: {f: (d[f] if f == "actions" else d[f][..., :1, :]) for f in d}  # noqa: E731
    rec_ctl = jax.device_put(first_state(full))
    seq_ctl = [jax.device_put(first_state(jax.tree.map(lambda x, i=i: x[i], full))) for i in range(c)]
    fns = {
        "cached": lambda: cached(params, z0, ctx, chunks, view_mask),
        "recompute": lambda: recompute(params, z0, rec_ctl, view_mask),
        "sequential": lambda: [single(params, z0, ctl, view_mask) for ctl in seq_ctl],
    }

    rows = []
    # every variant (torch included) is checked against the cached output, whichever variants run
    t0 = time.perf_counter()
    ref = np.asarray(sync(fns["cached"]()).astype(jnp.float32))
    first_cached = time.perf_counter() - t0 + compile_cached
    info = {"views": views, "tokens_per_frame": cfg.num_tokens, "params": wm.param_count(cfg), "floor_ms": floor_ms,
            "attention": args.attention, "unroll": args.unroll, "ring_segments": args.ring_segments,
            "ring_attention": args.ring_attention,
            "gflop": {k: v / 1e9 for k, v in flops.items()}, "hlo_cached": hlo_stats(hlo),
            "max_abs_output": float(np.max(np.abs(ref)))}
    print(f"cached HLO: {info['hlo_cached']}", flush=True)
    for variant in args.variants:  # in the order given (gpu_bench puts the slow recompute last)
        if variant == "torch":
            row, note = _torch_variant(args, cfg, params, z0, full, view_mask, ref, flops["cached"], floor_ms, views)
            info["torch"] = note
            if row is not None:
                rows.append(row)
            save(rows, info)
            continue
        if variant not in fns:
            raise ValueError(f"--variants: unknown {variant!r}; valid: {VARIANTS}")
        if variant == "cached":  # its first call made the reference above
            out, first = ref, first_cached
        else:
            t0 = time.perf_counter()
            out = fns[variant]()
            sync(out)
            first = time.perf_counter() - t0
            out = np.asarray((jnp.stack(out) if variant == "sequential" else out).astype(jnp.float32))
        times = time_calls(fns[variant], args.calls, args.warmup, sync)
        if variant == "cached" and args.profile:
            info["profile_cached"] = profile_calls(fns[variant], sync, Path(args.profile) / f"cached_{views}view",
                                                   flops["cached"])
        rows.append(_row(variant, views, times, flops.get(variant, flops["cached"]), floor_ms, args, first))
        rows[-1]["max_abs_diff_vs_cached"] = float(np.max(np.abs(out - ref)))
        print(f"{variant:>10}: median {rows[-1]['median_ms']:.2f} ms, p90 {rows[-1]['p90_ms']:.2f} ms, "
              f"{rows[-1]['tflops']:.4g} TFLOP/s, first call {first:.1f} s, max |diff| vs cached "
              f"{rows[-1]['max_abs_diff_vs_cached']:.3g}", flush=True)
        save(rows, info)
    return rows, info


def profile_calls(fn, sync, folder: Path, flops: float, calls: int = 3) -> dict:
    """Traces ``calls`` calls of ``fn`` into ``folder`` and summarises where the device time went
    (``trace_summary``: kernels per call, idle fraction, time by kernel category, what bounds it)."""
    import jax
    import trace_summary

    with jax.profiler.trace(str(folder)):
        for _ in range(calls):
            sync(fn())
    summary = trace_summary.summarize_trace(folder, calls, flops)
    cats = ", ".join(f"{k} {v['ms_per_call']:.1f} ms" for k, v in summary.get("by_category", {}).items())
    print(f"   profile: {summary['limit']}" + (f"; per call {cats}" if cats else ""), flush=True)
    return summary


def hlo_stats(text: str) -> dict:
    """Counts in the cached variant's optimised HLO that tell where time may go: kernels (fusions,
    library calls: cuBLAS/cuDNN custom calls), copies (a copy of a KV ring or of weights inside the
    step loop would show here), in-place cache updates and while loops."""
    lines = text.splitlines()
    ops = lambda pat: sum(1 for ln in lines if re.search(pat, ln))  # noqa: E731
    targets = {}
    for m in re.finditer(r'custom_call_target="([^"]+)"', text):
        targets[m.group(1)] = targets.get(m.group(1), 0) + 1
    return {"fusions": ops(r" fusion\("), "custom_calls": targets, "copies": ops(r" copy\("),
            "dynamic_update_slices": ops(r" dynamic-update-slice\("), "while_loops": ops(r" while\("),
            "cudnn_attention": sum(v for k, v in targets.items() if "fmha" in k.lower() or "cudnn" in k.lower())}


def _row(variant, views, times, flops, floor_ms, args, first_s) -> dict:
    med = float(np.median(times))
    return {"variant": variant, "views": views, "median_ms": med, "p90_ms": float(np.percentile(times, 90)),
            "calls": len(times), "tflops": flops / (med / 1000.0) / 1e12, "pct_of_floor": 100.0 * floor_ms / med,
            "gflop": flops / 1e9, "first_call_s": first_s}


def _torch_variant(args, cfg, params, z0, full, view_mask, cached_out, flops, floor_ms, views):
    """(row or None, note)."""
    try:
        import torch

        import torch_world_model as twm
    except Exception as e:  # noqa: BLE001 - any import failure means: no torch variant
        note = f"torch variant skipped: {type(e).__name__}: {e}"
        print(note, flush=True)
        return None, {"skipped": note}
    device = "cuda" if torch.cuda.is_available() else "cpu"
    tdt = {"bfloat16": torch.bfloat16, "float32": torch.float32, "float16": torch.float16}[args.dtype]
    t0 = time.perf_counter()
    model = twm.TorchWorldModel(cfg, twm.weights_from_params(params), device=device, dtype=tdt,
                                compile=args.torch_compile, compile_mode=args.torch_mode)
    z = torch.as_tensor(np.asarray(z0.astype("float32")), device=device).to(tdt)
    ctl = twm.to_torch_controls(full, device)
    vm = torch.as_tensor(np.asarray(view_mask), device=device)

    def sync(x):
        if device == "cuda":
            torch.cuda.synchronize()
        return x

    try:
        out = sync(model.rollout_candidates(z, ctl, vm))
    except Exception as e:  # noqa: BLE001 - e.g. torch.compile unavailable on this machine
        note = f"torch variant failed: {type(e).__name__}: {str(e)[:400]}"
        print(note, flush=True)
        return None, {"failed": note}
    first = time.perf_counter() - t0
    note = {"torch": torch.__version__, "device": device, "compile": args.torch_compile, "mode": args.torch_mode}
    diff, scale = twm.max_abs_diff(out, cached_out)
    note.update(max_abs_diff=diff, max_abs_output=scale, matches=bool(diff <= args.check_tol * scale))
    print(f"     torch: max |torch - cached| = {diff:.4g} (outputs up to {scale:.3g}; "
          f"{'OK' if note['matches'] else 'MISMATCH'} at tol {args.check_tol} x max)", flush=True)
    times = time_calls(lambda: model.rollout_candidates(z, ctl, vm), args.calls, args.warmup, sync)
    row = _row("torch", views, times, flops, floor_ms, args, first)
    row.update({k: note[k] for k in ("max_abs_diff", "matches")})
    print(f"{'torch':>10}: median {row['median_ms']:.2f} ms, p90 {row['p90_ms']:.2f} ms, {row['tflops']:.1f} TFLOP/s, "
          f"first call {first:.1f} s", flush=True)
    return row, note


def summarize(rows: list[dict], infos: list[dict], args: Args) -> dict:
    by = {(r["variant"], r["views"]): r["median_ms"] for r in rows}
    summary: dict = {"peak_tflops": args.peak_tflops,
                     "floor_ms": {str(i["views"]): i["floor_ms"] for i in infos},
                     "floor_definition": "cached (necessary) analytic FLOPs / peak dense bf16 TFLOP/s",
                     "per_views": infos}
    ratios = {}
    for i in infos:
        v = i["views"]
        a = by.get(("cached", v))
        if a is None:
            continue
        ratios[str(v)] = {f"{b}_over_cached": by[(b, v)] / a for b in ("recompute", "sequential", "torch") if (b, v) in by}
    summary["speedup_of_cached"] = ratios
    a1 = by.get(("cached", 1))
    if a1 is not None and args.preset == "paper":
        r = ratios.get("1", {})
        summary["targets_1view"] = {
            "cached_le_50ms": a1 <= 50.0,
            "ge_8x_recompute": r.get("recompute_over_cached", 0) >= 8 if "recompute_over_cached" in r else None,
            "ge_3x_sequential": r.get("sequential_over_cached", 0) >= 3 if "sequential_over_cached" in r else None,
            "not_slower_than_torch": r.get("torch_over_cached", 0) >= 1 if "torch_over_cached" in r else None,
        }
    return summary


def main(args: Args) -> None:
    import jax

    from dreamsteer_jax.eval.report import markdown_table, run_meta, write_results

    for v in args.variants:
        if v not in VARIANTS:
            raise ValueError(f"--variants: unknown {v!r}; valid: {VARIANTS}")
    t_start = time.time()
    print(f"steer_latency: {jax.devices()[0].device_kind}, preset {args.preset}, {args.candidates} candidates x "
          f"H={args.horizon}, {args.dtype}, attention {args.attention}, ring attention {args.ring_attention}", flush=True)
    cols = ["variant", "views", "median_ms", "p90_ms", "calls", "tflops", "pct_of_floor", "gflop", "first_call_s"]
    notes = ("TFLOP/s: each variant's own analytic FLOPs / median; pct_of_floor: (cached FLOPs / peak) / median. "
             f"Peak {args.peak_tflops:.0f} TFLOP/s dense bf16 (H100 SXM; H200 the same).")
    rows, infos = [], []

    def save(view_rows, view_info):  # rewritten after every variant: a run cut short keeps what it measured
        all_rows, all_infos = rows + view_rows, infos + [view_info]
        write_results("steer_latency", all_rows, summarize(all_rows, all_infos, args),
                      run_meta("steer_latency", args.preset, args.seed, time.time() - t_start,
                               config=dataclasses.asdict(args)),
                      args.results, columns=cols, notes=notes)

    for views in args.views:
        try:
            r, info = run_views(args, views, save)
        except Exception as e:  # noqa: BLE001 - e.g. cuDNN refusing a shape at compile time
            if args.attention != "cudnn":
                raise
            print(f"!! {views} view(s) with cuDNN attention failed ({type(e).__name__}: {str(e)[:300]}); "
                  "retrying with XLA attention", flush=True)
            r, info = run_views(dataclasses.replace(args, attention="xla"), views, save)
            info["cudnn_failed"] = f"{type(e).__name__}: {str(e)[:300]}"
        rows += r
        infos.append(info)
    summary = summarize(rows, infos, args)
    print("\n" + markdown_table(rows, cols))
    print(f"floor: cached FLOPs / {args.peak_tflops:.0f} TFLOP/s = "
          + ", ".join(f"{k} view(s) {v:.1f} ms" for k, v in summary["floor_ms"].items()))
    for v, r in summary["speedup_of_cached"].items():
        print(f"{v} view(s): " + ", ".join(f"{k} {x:.2f}x" for k, x in r.items()))
    if "targets_1view" in summary:
        print("targets (1 view):", summary["targets_1view"])


if __name__ == "__main__":
    main(tyro.cli(Args))
