"""Where the GPU time of a profiled jitted call goes, read off a ``jax.profiler`` trace.

    python benchmarks/trace_summary.py TRACE_DIR --calls 3 [--flops 2.35e13]

``jax.profiler.trace(dir)`` writes ``<dir>/plugins/profile/<run>/<host>.trace.json.gz`` (Chrome
trace format). This reads the device's stream lines (GPU kernels, memcpy/memset; not the derived
"XLA Ops"/"XLA Modules" lines, which repeat the same time) and reports, per profiled call:

  kernels_per_call, kernel_ms_per_call  number and summed duration of device activities
  busy_ms_per_call                      the union of their intervals (overlap across streams counted once)
  span_ms_per_call                      first start to last end, divided by ``calls``
  idle_fraction                         1 - busy / span: the device waiting on the host (launches,
                                        Python, synchronisation) between kernels
  by_category                           gemm (cuBLAS/CUTLASS), attention (cuDNN/flash), copy
                                        (memcpy/memset/copy/dynamic-update-slice), other (XLA
                                        fusions: elementwise, norms, reductions); ms and share each
  matmul_tflops                         ``flops`` / (gemm + attention time): how well the matrix
                                        units do while they run
  top_kernels                           the 12 costliest kernel names
  limit                                 a one-line reading of the above (launch/host gaps, small
                                        memory-bound kernels, or the matrix units)

Without a device line (a CPU run) it says so and reports nothing else.
"""

from __future__ import annotations

import collections
import gzip
import json
import re
from pathlib import Path

CATEGORIES = (  # first match wins; names of cuBLASLt/CUTLASS/cuDNN/XLA kernels on H100
    ("attention", re.compile(r"fmha|flash|cudnn|sdpa|attention", re.I)),
    ("gemm", re.compile(r"gemm|cutlass|xmma|nvjet|cublas|matmul|wgmma", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy|dynamic[-_]update[-_]slice", re.I)),
)


def category(name: str) -> str:
    for cat, pat in CATEGORIES:
        if pat.search(name):
            return cat
    return "other"


def find_trace(folder: str | Path) -> Path:
    """The newest ``*.trace.json.gz`` under ``folder``; FileNotFoundError naming the folder if none."""
    found = sorted(Path(folder).rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"no *.trace.json.gz under {folder} (was it written by jax.profiler.trace?)")
    return found[-1]


def device_events(trace: dict) -> list[dict]:
    """Complete ('X') events on the stream lines of accelerator processes ("/device:GPU:0", ...)."""
    ev = trace.get("traceEvents", [])
    procs = {e["pid"]: e.get("args", {}).get("name", "") for e in ev
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e.get("args", {}).get("name", "") for e in ev
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    devices = {pid for pid, name in procs.items() if re.search(r"/device:(GPU|TPU)", name)}
    streams = {k for k, name in threads.items() if k[0] in devices and name.lower().startswith("stream")}
    if not streams:  # no named stream lines: every device line that is not a derived op/module line
        streams = {(e["pid"], e["tid"]) for e in ev if e.get("pid") in devices and e.get("ph") == "X"
                   and not re.search(r"xla|module|ops|step", threads.get((e["pid"], e["tid"]), ""), re.I)}
    return [e for e in ev if e.get("ph") == "X" and (e.get("pid"), e.get("tid")) in streams and e.get("dur", 0) > 0]


def union_us(intervals: list[tuple[float, float]]) -> float:
    """Total length of the union of [start, end) intervals."""
    total, cur_s, cur_e = 0.0, None, None
    for s, e in sorted(intervals):
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    return total + (cur_e - cur_s if cur_e is not None else 0.0)


def summarize_events(events: list[dict], calls: int, flops: float | None = None) -> dict:
    """The per-call figures of the module docstring from device events (``ts``/``dur`` in us)."""
    if calls < 1:
        raise ValueError(f"calls: expected >= 1, got {calls}")
    if not events:
        return {"device_events": 0, "limit": "no device kernels in the trace (not a GPU run?)"}
    per_call = lambda us: us / 1000.0 / calls  # noqa: E731 - us summed over all calls -> ms per call
    spans = [(e["ts"], e["ts"] + e["dur"]) for e in events]
    kernel_us = sum(e["dur"] for e in events)
    busy_us = union_us(spans)
    span_us = max(e for _, e in spans) - min(s for s, _ in spans)
    cats: dict = collections.defaultdict(lambda: [0.0, 0])
    names: dict = collections.defaultdict(lambda: [0.0, 0])
    for e in events:
        c = cats[category(e["name"])]
        c[0] += e["dur"]
        c[1] += 1
        n = names[e["name"][:100]]
        n[0] += e["dur"]
        n[1] += 1
    by_category = {k: {"ms_per_call": per_call(us), "share": us / kernel_us, "kernels_per_call": n / calls}
                   for k, (us, n) in sorted(cats.items(), key=lambda kv: -kv[1][0])}
    out = {
        "device_events": len(events), "calls": calls,
        "kernels_per_call": len(events) / calls, "kernel_ms_per_call": per_call(kernel_us),
        "busy_ms_per_call": per_call(busy_us), "span_ms_per_call": per_call(span_us),
        "idle_fraction": 1.0 - busy_us / span_us if span_us > 0 else 0.0,
        "mean_kernel_us": kernel_us / len(events), "by_category": by_category,
        "top_kernels": [{"name": k, "ms_per_call": per_call(us), "count_per_call": n / calls}
                        for k, (us, n) in sorted(names.items(), key=lambda kv: -kv[1][0])[:12]],
    }
    mat_ms = sum(by_category.get(k, {}).get("ms_per_call", 0.0) for k in ("gemm", "attention"))
    if flops and mat_ms > 0:
        out["matmul_tflops"] = flops / (mat_ms / 1000.0) / 1e12
    out["limit"] = reading(out)
    return out


def reading(s: dict) -> str:
    """One line on what bounds the call, from the idle fraction and the matrix-unit share."""
    mat = sum(s["by_category"].get(k, {}).get("share", 0.0) for k in ("gemm", "attention"))
    if s["idle_fraction"] > 0.25:
        return (f"launch/host bound: the device idles {100 * s['idle_fraction']:.0f} % of the span "
                f"({s['kernels_per_call']:.0f} kernels per call, mean {s['mean_kernel_us']:.1f} us)")
    if mat < 0.5:
        return (f"small-kernel bound: only {100 * mat:.0f} % of device time in matmul/attention; the rest in "
                f"{s['kernels_per_call']:.0f} kernels per call (fusions, copies), mostly memory-bound")
    tf = f" at {s['matmul_tflops']:.0f} TFLOP/s while they run" if "matmul_tflops" in s else ""
    return f"matrix-unit bound: {100 * mat:.0f} % of device time in matmul/attention{tf}"


def summarize_trace(folder: str | Path, calls: int, flops: float | None = None) -> dict:
    path = find_trace(folder)
    with gzip.open(path, "rt") as f:
        trace = json.load(f)
    return {"trace": str(path), **summarize_events(device_events(trace), calls, flops)}


def main() -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder")
    p.add_argument("--calls", type=int, required=True, help="profiled calls in the trace")
    p.add_argument("--flops", type=float, default=None, help="analytic FLOPs of one call")
    a = p.parse_args()
    print(json.dumps(summarize_trace(a.folder, a.calls, a.flops), indent=1))


if __name__ == "__main__":
    main()
