"""Plots of the steering tables (`experiments/steering_tables.py`) from their results rows.

``plot_table(name, rows, summary, path)`` draws one PNG: bars per method and object with Wilson
95 % intervals for ``ood_objects`` (success) and ``instruction_following`` (contact with the named
object, the paper's metric), black ticks on the pooled group for the paper's numbers
(``summary.paper``); a success-vs-K curve with its interval band for ``proposal_count``.
matplotlib is imported only when drawing (it is not a core dependency).
"""

from __future__ import annotations

from pathlib import Path

TABLES = ("ood_objects", "instruction_following", "proposal_count")
# (rate field, interval field, axis label) of each table's metric, per object and in the pooled
# "average" rows alike (steering_tables.average_rows)
METRIC = {"ood_objects": ("rate", "ci95", "success rate"),
          "instruction_following": ("contact_rate", "contact_ci95", "contact with the named object")}


def _rate_and_interval(name: str, row: dict) -> tuple[float, list[float]]:
    rate, ci, _ = METRIC[name]
    if row["object"] == "average" and rate not in row:  # files before 2026-12-22 pooled the metric into "rate"
        rate, ci = "rate", "ci95"
    return row[rate], row[ci]


def _bars(ax, name: str, rows: list[dict], paper: dict) -> None:
    import numpy as np

    methods = list(dict.fromkeys(r["method"] for r in rows))
    objects = list(dict.fromkeys(r["object"] for r in rows if r["object"] != "average")) + ["average"]
    width = 0.8 / len(methods)
    paper_label = "paper (pooled)"
    by_key = {(r["method"], r["object"]): r for r in rows}
    for i, m in enumerate(methods):
        xs, ys, lo, hi = [], [], [], []
        for j, o in enumerate(objects):
            if (m, o) not in by_key:
                continue
            y, (a, b) = _rate_and_interval(name, by_key[m, o])
            xs.append(j - 0.4 + (i + 0.5) * width)
            ys.append(y)
            lo.append(max(y - a, 0.0))  # a rate of exactly 0 or 1 may sit a rounding error outside its interval
            hi.append(max(b - y, 0.0))
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=m)
        if m in paper:  # the paper's pooled number for this method
            x = len(objects) - 1 - 0.4 + (i + 0.5) * width
            ax.plot([x - width / 2, x + width / 2], [paper[m]] * 2, color="k", lw=2, label=paper_label)
            paper_label = None
    ax.set_xticks(np.arange(len(objects)), [o.replace("_", "\n") for o in objects], fontsize=7)
    ax.set_ylabel(METRIC[name][2])
    ax.legend(fontsize=6, ncol=2)


def _curve(ax, rows: list[dict]) -> None:
    for m in dict.fromkeys(r["method"] for r in rows):
        rs = sorted((r for r in rows if r["method"] == m), key=lambda r: r["k"])
        ks = [r["k"] for r in rs]
        ys, lo, hi = [r["rate"] for r in rs], [r["ci95"][0] for r in rs], [r["ci95"][1] for r in rs]
        if len(rs) == 1:  # a band of one point draws nothing: an error bar instead
            ax.errorbar(ks, ys, yerr=[[max(ys[0] - lo[0], 0.0)], [max(hi[0] - ys[0], 0.0)]], marker="o", ms=3,
                        capsize=3, label=m)
            continue
        (line,) = ax.plot(ks, ys, marker="o", ms=3, label=m)
        ax.fill_between(ks, lo, hi, alpha=0.2, color=line.get_color())
    ax.set_xscale("log", base=2)
    ks = sorted({r["k"] for r in rows})
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.set_xlabel("policy proposals K")
    ax.set_ylabel(f"success rate ({rows[0]['object']})")
    ax.legend(fontsize=7)


def plot_table(name: str, rows: list[dict], summary: dict, path: str | Path) -> None:
    """Draws table ``name`` (one of ``TABLES``) from its results ``rows`` and ``summary`` into ``path``."""
    if name not in TABLES:
        raise ValueError(f"plot_table: name expected one of {TABLES}, got {name!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5) if name != "proposal_count" else (5, 3.5))
    if name == "proposal_count":
        _curve(ax, rows)
    else:
        _bars(ax, name, rows, summary.get("paper", {}))
    ax.set_ylim(bottom=0)
    ax.set_title(name, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
