"""`results/ood_objects.json`: one table of `experiments/steering_tables.py` (see its docstring).

    python experiments/ood_objects.py --checkpoints runs/sim_bundle --trials 100
"""

import dataclasses

import tyro

from steering_tables import Args, main

if __name__ == "__main__":
    main(dataclasses.replace(tyro.cli(Args), tables=("ood_objects",)))
