"""Figure 4.9: rollout position RMSE per frame for several observation intervals T, with the 1 mm
line and the horizon marked.

Runnable alone: `python experiments/fig_rollout.py --preset quick --out runs/quick` writes PNGs and
`rollout.json` under OUT/figures/. It shares the stage cache of `deformjax reproduce` with the same
--out, so after a reproduce run it only redraws.
"""

import sys

from deformjax.pipeline.run import run_experiment

if __name__ == "__main__":
    sys.exit(run_experiment("rollout"))
