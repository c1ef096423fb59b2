"""Which components two bundles differ in (weights compared array for array, and each component's config).

    python experiments/compare_bundles.py OLD_BUNDLE [NEW_BUNDLE] [--preset sim]

NEW_BUNDLE defaults to the shipped bundle of the preset. Use it to tell which table rows of an earlier
bundle still hold. For example, oracle rows read no world model, so they carry over when only `world_model`
differs (results/README.md).
"""

from __future__ import annotations

import dataclasses

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    old: tyro.conf.Positional[str]
    new: tyro.conf.Positional[str | None] = None  # None: the shipped bundle of --preset
    preset: str = "sim"


def main(args: Args) -> list[str]:
    from dreamsteer_jax.bundle import COMPONENTS, differing_components, fingerprint

    differ = differing_components(args.old, args.new, args.preset)
    print(f"{args.old} ({fingerprint(args.old, args.preset)}) vs {args.new or 'the shipped bundle'} "
          f"({fingerprint(args.new, args.preset)}):")
    for c in COMPONENTS:
        print(f"  {c:12s} {'differs' if c in differ else 'identical'}")
    return differ


if __name__ == "__main__":
    main(tyro.cli(Args))
