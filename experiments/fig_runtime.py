"""Figures 3.13-3.14: runtime per frame of GNG, C-GNG and BC-GNG at QE_max 0.007, 0.005 and 0.003 m
(semi-log), and the mean per frame beside the thesis' 80.7 / 7.4 / 0.4 s.

Runnable alone: `python experiments/fig_runtime.py --preset quick --out runs/quick` writes PNGs and
`runtime.json` under OUT/figures/. It shares the stage cache of `deformjax reproduce` with the same
--out, so after a reproduce run it only redraws.
"""

import sys

from deformjax.pipeline.run import run_experiment

if __name__ == "__main__":
    sys.exit(run_experiment("runtime"))
