"""`deformjax reproduce --preset thesis` through every stage at a reduced size (slow).

The thesis preset's full run takes hours; what this checks is that its settings fit together:
the relational model on the flow-guided tracks, calibrated at rest, its last epochs on 3-step
unrolls (capped at the command line's one epoch), IN and PropNet on the thesis' BC-GNG tracks,
and every model scored, its numbers finite.
"""

import json
import math
from pathlib import Path

import pytest

from deformjax import cli

pytestmark = pytest.mark.slow


def test_thesis_preset_runs_every_stage_at_a_reduced_size(tmp_path):
    out = tmp_path / "thesis"
    argv = ["reproduce", "--preset", "thesis", "--objects", "small_sponge", "--trajectories", "3"]
    argv += ["--split", "1", "1", "1", "--frames", "30", "--epochs", "1", "--out", str(out)]
    assert cli.main([*argv, "--no-progress"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["failures"] == {}
    assert m["preset"]["train_by_model"]["relational"]["multi_step_epochs"] == 1
    dyn = m["dynamics"]
    assert {dyn[k]["tracks"] for k in ("in", "propnet")} == {"bcgng"}
    assert dyn["relational"]["tracks"] == "bcgng_flow"
    for model in ("in", "propnet", "relational"):
        assert math.isfinite(dyn[model]["single_step_rmse_m"]), model
        assert math.isfinite(dyn[model]["contact"]["rmse_material_m"]), model
    runs = out / "stages" / "train" / "small_sponge" / "relational"
    (config,) = runs.glob("*/model/config.json")
    meta = json.loads(config.read_text())
    assert meta["model_cfg"]["rest_calibration"] is True
    assert (meta["train_cfg"]["multi_step"], meta["train_cfg"]["multi_step_epochs"]) == (3, 1)
    assert Path(out / "report.md").stat().st_size > 0
