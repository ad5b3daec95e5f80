"""``pipeline.train.train_models``: trainings side by side in threads. With a fake ``train`` (its
epochs are short sleeps): the results come back in the order asked, the longest budget starts
first, and on a failure or Ctrl-C no queued training starts and the running ones stop at their
next epoch's end (after its checkpoint: resumable)."""

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from deformjax.pipeline import train as pipeline_train
from deformjax.pipeline.context import Context
from deformjax.pipeline.presets import get_preset
from deformjax.pipeline.stages import Runner, StageResult

EPOCH_S = 0.05


def _context(tmp_path, logs):
    preset = get_preset("quick")  # relational 30 epochs, IN and PropNet 6
    return Context(preset, tmp_path, Runner(tmp_path / "stages"), False, logs.append, jobs=2)


def _fake(events, fail=()):
    def train(ctx, ds, obj, model, on_epoch_end=None):
        events.append(("start", model))
        for e in range(pipeline_train.train_config(ctx, model).epochs):
            time.sleep(EPOCH_S)
            if model in fail and e == 1:
                raise RuntimeError(f"{model} broke")
            on_epoch_end({"epoch": e + 1, "train_mse": 1.0, "val_mse": 1.0})
        events.append(("end", model))
        return StageResult(f"train/{obj}/{model}", "k", Path("."), False, 0.0, {"m": model})

    return train


ITEMS = [("obj", m, None) for m in ("in", "propnet", "relational")]


def test_results_in_the_order_asked_and_the_longest_budget_first(tmp_path, monkeypatch):
    events, logs = [], []
    monkeypatch.setattr(pipeline_train, "train", _fake(events))
    results = pipeline_train.train_models(_context(tmp_path, logs), ITEMS)
    assert [r.info["m"] for r in results] == ["in", "propnet", "relational"]
    assert events[0] == ("start", "relational")  # 30 epochs beside the others' 6 and 6
    assert events[-1] == ("end", "relational")


def test_a_failure_stops_the_others_at_their_next_epoch(tmp_path, monkeypatch):
    events, logs = [], []
    monkeypatch.setattr(pipeline_train, "train", _fake(events, fail=("in",)))
    with pytest.raises(RuntimeError, match="in broke"):
        pipeline_train.train_models(_context(tmp_path, logs), ITEMS)
    assert ("end", "relational") not in events  # stopped, not trained to its 30th epoch
    assert not any(kind == "end" for kind, _ in events)


def test_ctrl_c_starts_no_queued_training_and_stops_the_running_ones(tmp_path, monkeypatch):
    events, logs = [], []
    monkeypatch.setattr(pipeline_train, "train", _fake(events))
    threading.Timer(3 * EPOCH_S, os.kill, (os.getpid(), signal.SIGINT)).start()  # a Ctrl-C
    with pytest.raises(KeyboardInterrupt):
        pipeline_train.train_models(_context(tmp_path, logs), ITEMS)
    # relational and IN were running; PropNet, queued, never started; both stopped at their
    # next epoch instead of running on
    assert ("start", "propnet") not in events
    assert not any(kind == "end" for kind, _ in events)
