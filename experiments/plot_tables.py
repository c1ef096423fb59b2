"""Redraws the steering tables' plots from their results files (a PNG beside each JSON).

    python experiments/plot_tables.py --results results

`steering_tables.py` already redraws a table's plot after every write; this script is for files
copied back from a GPU call or edited by hand. The drawing is `dreamsteer_jax.eval.table_plots`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro

from dreamsteer_jax.eval.table_plots import TABLES, plot_table


@dataclasses.dataclass(frozen=True)
class Args:
    results: str = "results"
    tables: tuple[str, ...] = TABLES


def main(args: Args) -> list[Path]:
    """Plots every table of ``args.tables`` whose JSON exists in ``args.results``; returns the PNGs."""
    written = []
    for name in args.tables:
        src = Path(args.results) / f"{name}.json"
        if not src.exists():
            print(f"no {src}: skipped", flush=True)
            continue
        payload = json.loads(src.read_text())
        plot_table(name, payload["rows"], payload.get("summary", {}), src.with_suffix(".png"))
        written.append(src.with_suffix(".png"))
        print(f"wrote {written[-1]}", flush=True)
    return written


if __name__ == "__main__":
    main(tyro.cli(Args))
