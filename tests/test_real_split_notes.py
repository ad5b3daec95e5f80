"""What the real preset says where a folder of recordings cannot give a prediction: no labels
to choose the held-out press by, no press of the same object to train on, presses at different
frame rates. Recordings are built in memory (no frames are read)."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from deformjax.io.real import RealRecording
from deformjax.pipeline.real_dynamics import held_out_dataset
from deformjax.pipeline.real_preset import RealPreset
from deformjax.pipeline.real_recordings import (
    choose_split,
    mixed_rates_note,
    no_training_note,
    split_note,
)


def _rec(name: str, labelled: bool = True, fps: float = 40.0) -> RealRecording:
    labels = np.zeros((4, 5, 2)) if labelled else None
    return RealRecording(
        name=name,
        folder=Path("/nonexistent") / name,
        num_frames=4,
        frame_size=(64, 48),
        fps=fps,
        finger_xy_px=None,
        finger_radius_px=5.0,
        labels_px=labels,
    )


def test_a_folder_without_labels_is_told_to_name_its_held_out_press():
    recs = [_rec("clay_a", False), _rec("clay_b", False)]
    with pytest.raises(ValueError, match="--test-recording NAME") as err:
        choose_split(recs, None)
    assert "clay_a" in str(err.value) and "clay_b" in str(err.value)
    held, train = choose_split(recs, "clay_b")  # named, it is allowed (scored without labels)
    assert held.name == "clay_b" and [r.name for r in train] == ["clay_a"]


def test_an_object_without_other_presses_trains_on_every_other_recording_and_says_so():
    recs = [_rec("press-centre"), _rec("press-longside"), _rec("sponge_a", False)]
    held, train = choose_split(recs, "press-centre")
    # a hyphen is not the separator: every name is its own object, so none has a second press
    assert [r.name for r in train] == ["press-longside", "sponge_a"]
    note = split_note(held, train)
    assert "other objects than press-centre" in note
    assert "press-longside" in note and "sponge_a" in note and "first '_'" in note
    # presses of one object keep to themselves, and then there is nothing to say
    clay = [_rec("clay_a"), _rec("clay_b", False), _rec("sponge_a", False)]
    held, train = choose_split(clay, "clay_a")
    assert [r.name for r in train] == ["clay_b"] and split_note(held, train) is None


def test_no_training_press_says_why():
    alone = [_rec("clay_a")]
    held, train = choose_split(alone, "clay_a")
    assert train == []
    assert "holds clay_a alone" in no_training_note(held, alone)
    # presses that were picked but not tracked: their reason
    clay = [_rec("clay_a"), _rec("clay_b", False)]
    held, train = choose_split(clay, "clay_a")
    note = no_training_note(held, clay, {"clay_b": "no labels and no roi.txt"})
    assert "clay_b was not tracked (no labels and no roi.txt)" in note
    assert "alone" not in note
    # a recording skipped that training did not pick is not the reason
    three = [*clay, _rec("sponge_a", False)]
    note = no_training_note(held, three, {"sponge_a": "no roi"}, train=[three[1]])
    assert "sponge_a" not in note


def test_the_fallback_keeps_to_the_held_out_press_frame_rate():
    """A dataset holds one frame period: other objects at another rate would keep the rest from
    training, so the fallback leaves them out (named, they are taken and the dataset says why)."""
    recs = [
        _rec("clay_a"),
        _rec("sponge_b", fps=30.0),
        _rec("sponge_c"),
        _rec("foam_d", fps=40.004),
    ]
    held, train = choose_split(recs, "clay_a")
    assert [r.name for r in train] == ["sponge_c", "foam_d"]  # within a container's rounding
    held, train = choose_split(recs, "clay_a", ("sponge_b",))
    assert [r.name for r in train] == ["sponge_b"]
    # none at its rate: the note names the rates, not a folder holding the press alone
    slow = [_rec("clay_a"), _rec("sponge_b", fps=30.0)]
    held, train = choose_split(slow, "clay_a")
    assert train == []
    note = no_training_note(held, slow)
    assert "sponge_b 30 fps" in note and "clay_a's frame rate (40 fps)" in note
    assert "alone" not in note


def test_named_training_presses_are_taken_in_order_and_checked():
    recs = [_rec("clay_a"), _rec("clay_b"), _rec("clay_c"), _rec("sponge_a", False)]
    held, train = choose_split(recs, "clay_a", ("sponge_a", "clay_c"))
    assert held.name == "clay_a" and [r.name for r in train] == ["sponge_a", "clay_c"]
    assert "sponge_a" in split_note(held, train) and "clay_c" not in split_note(held, train)
    for bad, what in (
        (("clay_x",), "clay_x: not among the recordings"),
        (("clay_b", "clay_a"), "names the held-out press 'clay_a': a press"),
        (("clay_b", "clay_b"), "clay_b more than once"),
        ((), "at least one recording"),
    ):
        with pytest.raises(ValueError, match=what):
            choose_split(recs, "clay_a", bad)
    with pytest.raises(ValueError, match="the default held-out press"):  # none named
        choose_split([_rec("plasticine_centre"), *recs], None, ("plasticine_centre",))
    with pytest.raises(ValueError, match="sequence of recording names"):
        RealPreset(train_recordings="clay_b")
    assert RealPreset(train_recordings=["clay_b"]).train_recordings == ("clay_b",)


def test_presses_at_different_frame_rates_are_named_with_their_rates():
    """Every 2nd frame tracked: a 30 fps video gives tracks 1/15 s apart, a 40 fps one 1/20 s."""
    preset = RealPreset()
    assert preset.step == 2  # the periods below are the preset's
    tracks = {
        "clay_a": (None, SimpleNamespace(dt=2 / 40)),
        "clay_b": (None, SimpleNamespace(dt=2 / 40)),
        "clay_c": (None, SimpleNamespace(dt=2 / 30)),
    }
    named = [(n, tr) for n, (_, tr) in tracks.items()]
    note = mixed_rates_note(preset, named)
    assert "clay_c 30 fps" in note and "clay_a 40 fps" in note and "no model" in note
    assert mixed_rates_note(preset, named[:2]) is None  # one rate: nothing to say
    # the dataset is not attempted: the note is the reason the prediction is not made
    held, train = (
        SimpleNamespace(name="clay_c"),
        [SimpleNamespace(name=n) for n in ("clay_a", "clay_b")],
    )
    ds, why = held_out_dataset(preset, held, train, tracks)
    assert ds is None and why == note
