"""`results/proposal_count.json`: one table of `experiments/steering_tables.py` (see its docstring).

    python experiments/proposal_count.py --checkpoints runs/sim_bundle --k-trials 100
"""

import dataclasses

import tyro

from steering_tables import Args, main

if __name__ == "__main__":
    main(dataclasses.replace(tyro.cli(Args), tables=("proposal_count",)))
