"""Figure 3.15: global and local displacement of GNG, C-GNG and BC-GNG with a smoothness number (RMS
second difference of node positions, mm).

Runnable alone: `python experiments/fig_displacement.py --preset quick --out runs/quick` writes PNGs
and `displacement.json` under OUT/figures/. It shares the stage cache of `deformjax reproduce` with
the same --out, so after a reproduce run it only redraws.
"""

import sys

from deformjax.pipeline.run import run_experiment

if __name__ == "__main__":
    sys.exit(run_experiment("displacement"))
