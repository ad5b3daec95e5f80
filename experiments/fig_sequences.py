"""Figures 3.10-3.12 and 4.6: point cloud and graph sequences of the small sponge in 3-D (GNG,
C-GNG, BC-GNG; the augmented graph with contact nodes).

Runnable alone: `python experiments/fig_sequences.py --preset quick --out runs/quick` writes PNGs
and `sequences.json` under OUT/figures/. It shares the stage cache of `deformjax reproduce` with the
same --out, so after a reproduce run it only redraws.
"""

import sys

from deformjax.pipeline.run import run_experiment

if __name__ == "__main__":
    sys.exit(run_experiment("sequences"))
