"""Redraws the steering tables' plots from their results files (a PNG beside each JSON).

    python experiments/plot_tables.py --results results
    python experiments/plot_tables.py --overlay A/proposal_count.json=H200 B/proposal_count.json=H100 --out k.png

`steering_tables.py` already redraws a table's plot after every write; this script is for files
copied back from a GPU call or edited by hand. ``--overlay PATH=LABEL ...`` draws several results
files of one table (e.g. reruns on other machines, which must not be merged into one file: each
records its own device and commit) into ``--out``, each method of each file as its own series
"method (LABEL)". The drawing is `dreamsteer_jax.eval.table_plots`.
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
    overlay: tuple[str, ...] = ()  # PATH=LABEL results files of one table, drawn together into --out
    out: str | None = None


def overlay(specs: tuple[str, ...], out: str | Path) -> Path:
    """Draws the results files ``specs`` ("PATH=LABEL") of one table into ``out``, their rows'
    methods renamed "method (LABEL)"; the table is the files' ``meta.name``."""
    rows, names = [], set()
    for spec in specs:
        path, sep, label = spec.rpartition("=")
        if not sep or not path or not label:
            raise ValueError(f"--overlay: expected PATH=LABEL, got {spec!r}")
        payload = json.loads(Path(path).read_text())
        names.add(payload["meta"]["name"])
        rows += [{**r, "method": f"{r['method']} ({label})"} for r in payload["rows"]]
    if len(names) != 1:
        raise ValueError(f"--overlay: expected files of one table, got tables {sorted(names)}")
    plot_table(names.pop(), rows, {}, out)
    print(f"wrote {out}", flush=True)
    return Path(out)


def main(args: Args) -> list[Path]:
    """Plots every table of ``args.tables`` whose JSON exists in ``args.results`` (or, with
    ``args.overlay``, the overlay into ``args.out``); returns the PNGs."""
    if args.overlay:
        if args.out is None:
            raise ValueError("--overlay: expected --out PATH.png, got none")
        return [overlay(args.overlay, args.out)]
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
