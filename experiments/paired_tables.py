"""The same method of one steering table under two bundles, paired over the same episodes.

    python experiments/paired_tables.py results/instruction_following.json results/gpu_build39/b3/instruction_following.json

Every table run draws its initial scenes from the table's seed, so two runs of one table with the same seed
(e.g. the shipped critic and a rebuilt one) play the same scenes in the same order. For each method both files
hold, this prints the two rates and their paired difference (NEW - OLD, ``metrics.paired_difference`` over the
episodes both ran, object by object) on the table's metric: ``contact_bits`` for instruction_following
(Table 3's contact with the named object), ``success_bits`` otherwise (``--bits`` picks another). A paired
interval is much tighter than two separate Wilson intervals where the bundles succeed on the same scenes, so
it is the number to read before shipping a rebuilt component.
"""

from __future__ import annotations

import dataclasses
import json

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    old: tyro.conf.Positional[str]  # a table's json (steering_tables.py)
    new: tyro.conf.Positional[str]  # the same table, run with another bundle
    bits: str | None = None  # per-episode outcome field; None: the table's metric
    methods: tuple[str, ...] = ()  # () = every method both files hold


def paired_rows(old: dict, new: dict, bits: str | None = None, methods: tuple[str, ...] = ()) -> list[dict]:
    """Per method in both tables: ``old_rate``, ``new_rate`` and ``metrics.paired_difference`` (new - old)
    over each object's episodes both ran (the first n of the longer). Raises ValueError when the tables
    are different ones or ran from different seeds, since then the episodes are not paired."""
    from dreamsteer_jax.eval.metrics import paired_difference, pool_paired_bits

    for field in ("name", "seed"):
        if old["meta"].get(field) != new["meta"].get(field):
            raise ValueError(f"paired_rows: meta.{field} differs ({old['meta'].get(field)!r} vs "
                             f"{new['meta'].get(field)!r}); the episodes are not paired")
    bits = bits or ("contact_bits" if old["meta"]["name"] == "instruction_following" else "success_bits")
    index = lambda table: {(r["method"], r["object"]): r[bits] for r in table["rows"] if bits in r}  # noqa: E731
    a, b = index(old), index(new)
    common = [k for k in a if k in b]
    out = []
    for m in dict.fromkeys(k[0] for k in common):
        if methods and m not in methods:
            continue
        keys = [k for k in common if k[0] == m]
        y, x = pool_paired_bits((b[k], a[k]) for k in keys)
        d = paired_difference(y, x)
        out.append({"method": m, "bits": bits, "objects": len(keys), "old_rate": float(x.mean()),
                    "new_rate": float(y.mean()), "diff": d["diff"], "ci95": d["ci95"], "pairs": d["pairs"],
                    "only_old": d["only_second"], "only_new": d["only_first"]})
    if not out:
        raise ValueError(f"paired_rows: no method{'s ' + str(list(methods)) if methods else ''} with {bits!r} "
                         "in both tables")
    return out


def main(args: Args) -> list[dict]:
    tables = []
    for path in (args.old, args.new):
        with open(path) as f:
            tables.append(json.load(f))
    rows = paired_rows(*tables, bits=args.bits, methods=args.methods)
    old_id, new_id = (t["meta"].get("bundle", "?") for t in tables)
    print(f"{rows[0]['bits']}: OLD {args.old} (bundle {old_id}) vs NEW {args.new} (bundle {new_id})\n")
    print("| method | episodes | old | new | new - old [95% CI] | only old | only new |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        lo, hi = r["ci95"]
        print(f"| {r['method']} | {r['pairs']} | {r['old_rate']:.2%} | {r['new_rate']:.2%} | "
              f"{100 * r['diff']:+.2f} [{100 * lo:+.1f}, {100 * hi:+.1f}] | {r['only_old']} | {r['only_new']} |")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
