"""Figures 3.16-3.18: local displacement of nodes 1-6 and the region-correspondence error against
the ground-truth material tracks, for GNG, C-GNG and BC-GNG.

Runnable alone: `python experiments/fig_correspondence.py --preset quick --out runs/quick` writes
PNGs and `correspondence.json` under OUT/figures/. It shares the stage cache of `deformjax
reproduce` with the same --out, so after a reproduce run it only redraws.
"""

import sys

from deformjax.pipeline.run import run_experiment

if __name__ == "__main__":
    sys.exit(run_experiment("correspondence"))
