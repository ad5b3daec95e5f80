"""experiments/bench_dynamics.py runs and prints its JSON keys (slow).

Times are not asserted (speed is the benchmark's business, not a test's); what is checked is that
every key is there with a sensible value, that the bfloat16 step's products stay bfloat16, and that
XLA's FLOP counts match the model (the forward pass ~87 MFLOP; forward + backward about 3x).
"""

import io
import json
import runpy
import sys
from contextlib import redirect_stdout
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

TIMING_KEYS = [
    "train_step_ms_b1",
    "train_step_ms_b32",
    "forward_ms_b1",
    "rollout_800_scan_ms",
    "rollout_800_loop_ms",
    "rollout_vmap16_ms",
    "relational_train_step_ms_b1",
    "relational_rollout_800_scan_ms",
    "relational_train_step_over_propnet_b1",
    "relational_rollout_over_propnet_800",
    "relational_preset_train_step_ms_b1_unroll1",
    "relational_preset_train_step_ms_b1_unroll3",
    "relational_preset_train_step_ms_b1_unroll3_over_propnet",
    "relational_preset_train_step_ms_b8_unroll1",
    "relational_preset_train_step_ms_b8_unroll3",
    "relational_preset_train_step_ms_b8_unroll1_per_sample_over_propnet",
    "relational_preset_train_step_ms_b8_unroll3_per_sample_over_propnet",
    "relational_preset_rollout_800_scan_ms",
    "relational_preset_rollout_over_propnet_800",
    "torch_train_step_ms_b1",
    "params",
]


@pytest.fixture(scope="module")
def bench():
    script = Path(__file__).parents[1] / "experiments" / "bench_dynamics.py"
    argv, sys.argv = sys.argv, [str(script), "--repeats", "1", "--quick"]
    buf = io.StringIO()
    try:
        with redirect_stdout(buf):
            with pytest.raises(SystemExit) as exit_:
                runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv = argv
    assert exit_.value.code == 0
    return json.loads(buf.getvalue())


def test_timing_keys_present_and_positive(bench):
    for k in TIMING_KEYS:
        assert k in bench, k
    assert bench["params"] == 491_003
    for k in TIMING_KEYS[:-2]:
        assert bench[k] > 0, k
    torch_ms = bench["torch_train_step_ms_b1"]
    assert torch_ms is None or torch_ms > 0
    assert (bench["speedup_vs_torch_b1"] is None) == (torch_ms is None)


def test_bfloat16_step_has_no_float32_products(bench):
    assert bench["bf16_train_float32_products"] == 0


def test_flop_counts_match_the_model(bench):
    # 37 nodes, 160 edges, factorised thesis PropNet: 43.3 M multiply-adds in the forward pass
    assert 80 < bench["forward_mflop"] < 95
    assert 2.5 < bench["train_step_mflop"] / bench["forward_mflop"] < 3.2
    assert bench["largest_product_gflops"] > 0 and bench["train_step_gflops_b1"] > 0
