"""`results/wm_consistency.json`: written by `experiments/imagination_quality.py`, which probes the world model and the
critic against the true simulator from the same states and chunks in one pass (wm_quality,
value_quality and wm_consistency together; see its docstring).

    python experiments/wm_consistency.py --checkpoints runs/sim_bundle --states 256
"""

import tyro

from imagination_quality import Args, main

if __name__ == "__main__":
    main(tyro.cli(Args))
