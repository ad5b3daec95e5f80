"""Figures 4.7-4.8: IN and PropNet training and validation curves (velocity MSE, m^2/s^2, semi-log).

Runnable alone: `python experiments/fig_training.py --preset quick --out runs/quick` writes PNGs and
`training.json` under OUT/figures/. It shares the stage cache of `deformjax reproduce` with the same
--out, so after a reproduce run it only redraws.
"""

import sys

from deformjax.pipeline.run import run_experiment

if __name__ == "__main__":
    sys.exit(run_experiment("training"))
