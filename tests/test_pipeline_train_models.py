"""Stage units side by side in threads (``reproduce --jobs``), with fakes whose work is short
sleeps. ``pipeline.train.train_models``: the results come back in the order asked, the longest
budget starts first, and on a failure or Ctrl-C no queued training starts and the running ones
stop at their next epoch's end (after its checkpoint: resumable); every failure is said, the
first in the order asked raised. ``pipeline.dataset.prebuild_tracks``: on Ctrl-C no queued
trajectory starts, and a running observation's track is not started."""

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


def _fake(events, fail=None):
    fail = {} if fail is None else fail  # model: the epoch (from 0) it fails in

    def train(ctx, ds, obj, model, on_epoch_end=None):
        events.append(("start", model))
        for e in range(pipeline_train.train_config(ctx, model).epochs):
            time.sleep(EPOCH_S)
            if fail.get(model) == e:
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
    monkeypatch.setattr(pipeline_train, "train", _fake(events, fail={"in": 1}))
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


def test_every_failure_is_said_and_the_first_in_the_order_asked_is_raised(tmp_path, monkeypatch):
    """Relational (asked last) and IN (asked first), started together, both fail in their
    first epoch, whichever first: IN's error is raised, relational's logged; PropNet, queued,
    is cancelled or stopped at its first epoch's end (not a failure of its own)."""
    events, logs = [], []
    monkeypatch.setattr(pipeline_train, "train", _fake(events, fail={"relational": 0, "in": 0}))
    with pytest.raises(RuntimeError, match="in broke"):
        pipeline_train.train_models(_context(tmp_path, logs), ITEMS)
    assert logs == ["[stage] train: also failed: relational broke"]


def test_ctrl_c_while_observing_side_by_side_starts_no_track(tmp_path, monkeypatch):
    from deformjax.pipeline import dataset as pipeline_dataset

    events = []

    def observe(ctx, obj, seed):
        events.append(("observe", seed))
        time.sleep(6 * EPOCH_S)
        return seed

    def track(ctx, obs, obj, seed, method, qe_max):
        events.append(("track", seed))

    monkeypatch.setattr(pipeline_dataset, "observe", observe)
    monkeypatch.setattr(pipeline_dataset, "track", track)
    ctx = _context(tmp_path, [])
    assert pipeline_dataset.untimed_seeds(ctx, "small_sponge") == [1, 2, 3, 4, 5, 6, 7]
    threading.Timer(2 * EPOCH_S, os.kill, (os.getpid(), signal.SIGINT)).start()  # a Ctrl-C
    with pytest.raises(KeyboardInterrupt):
        pipeline_dataset.prebuild_tracks(ctx, "small_sponge", "bcgng")
    # at most the two running observations (1 and 2); no queued one, no track after them
    assert all(kind == "observe" and seed in (1, 2) for kind, seed in events), events
