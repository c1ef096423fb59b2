"""Results files (shared/docs/results.md shape) and Markdown tables.

``write_results(name, rows, summary, preset, seed, wall_s, out_dir)`` writes
``<out_dir>/<name>.json`` with a ``meta`` block (git commit, dirty flag, device, backend, versions,
preset, seed, date, command, wall time) and ``<out_dir>/<name>.md`` with the rows as a table.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping, Sequence


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


@functools.lru_cache(maxsize=1)
def source_version() -> tuple[str, bool]:
    """(git commit, dirty) of the code this process runs, read once: on the first call, which
    importers make at import time, so a results file rewritten later in a long run still names
    the commit it started from even if the checkout moved on meanwhile. ``DREAMSTEER_COMMIT`` /
    ``DREAMSTEER_DIRTY`` override it (GPU jobs run from an exported snapshot without ``.git``)."""
    commit = os.environ.get("DREAMSTEER_COMMIT") or _git("rev-parse", "HEAD") or "unknown"
    dirty = os.environ.get("DREAMSTEER_DIRTY")
    dirty = (dirty == "1") if dirty is not None else bool(_git("status", "--porcelain", "--untracked-files=no"))
    return commit, dirty


def run_meta(name: str, preset: str, seed: int, wall_s: float | None = None, **extra) -> dict:
    """The ``meta`` block of a results file, read off the running process."""
    import jax

    commit, dirty = source_version()
    dev = jax.devices()[0]
    versions = {}
    for pkg in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "chex", "mujoco", "mujoco-mjx", "numpy"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return {
        "name": name,
        "commit": commit,
        "dirty": dirty,
        "device": getattr(dev, "device_kind", str(dev)),
        "backend": jax.default_backend(),
        "num_devices": jax.device_count(),
        "versions": versions,
        "preset": preset,
        "seed": seed,
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "wall_s": wall_s,
        **extra,
    }


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, float) for x in v):
        return f"[{v[0]:.3f}, {v[1]:.3f}]"
    return str(v)


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> str:
    if not rows:
        return "(no rows)\n"
    columns = list(columns or dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(columns) + " |", "| " + " | ".join("---" for _ in columns) + " |"]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_results(name: str, rows: list[dict], summary: dict, meta: dict, out_dir: str | os.PathLike = "results",
                  columns: Sequence[str] | None = None, notes: str = "") -> Path:
    """Writes ``<name>.json`` and ``<name>.md``; returns the JSON path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = {"meta": meta, "rows": rows, "summary": summary}
    path = out / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=1, default=float))
    os.replace(tmp, path)
    md = [f"# {name}", "", f"commit `{meta['commit'][:10]}`{' (dirty)' if meta.get('dirty') else ''}, "
          f"device {meta['device']}, preset `{meta['preset']}`, seed {meta['seed']}"
          + (f", {meta['wall_s']:.0f} s" if meta.get("wall_s") else ""), "", f"`{meta['command']}`", "",
          markdown_table(rows, columns)]
    if summary:
        md += ["", "Summary:", "", "```json", json.dumps(summary, indent=1, default=float), "```"]
    if notes:
        md += ["", notes]
    (out / f"{name}.md").write_text("\n".join(md) + "\n")
    return path


def print_rate_table(title: str, result: Mapping[str, Any]) -> None:
    """Prints ``{"overall": rate_row, "per_object": {name: rate_row}}`` as a Markdown table."""
    rows = [{"object": k, **v} for k, v in result.get("per_object", {}).items()]
    rows.append({"object": "ALL", **result["overall"]})
    print(f"\n{title}\n")
    print(markdown_table(rows, ["object", "trials", "successes", "rate", "ci95"]))


source_version()  # pin the commit at import (see its docstring)
