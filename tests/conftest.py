"""Shared test settings.

Hypothesis: no per-example deadline (the first example of a jitted function compiles) and a
modest example count, so property tests stay in the suite's time budget. Keep array shapes
fixed across examples (vary values and masks): every new shape recompiles.
"""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

from hypothesis import settings  # noqa: E402

settings.register_profile("deformjax", deadline=None, max_examples=25, derandomize=True)
settings.register_profile("thorough", deadline=None, max_examples=200)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deformjax"))
