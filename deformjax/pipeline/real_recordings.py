"""The real preset's recordings (:mod:`deformjax.pipeline.real`): finding them in a folder
(:func:`find_recordings`, read by :mod:`deformjax.io.real`), choosing the held-out press and
its training presses (:func:`choose_split`), the ROI that places the segmentation on each
(:func:`label_roi`, :func:`known_roi`), and what the report says where a split leaves nothing
to train on (:func:`no_training_note`), the test press has no labels (:data:`UNLABELLED_NOTE`)
or the presses cannot share one dataset (:func:`mixed_rates_note`, :func:`mixed_widths_note`).

Split: the test press is ``test_recording`` (default :data:`DEFAULT_TEST`, else the first
labelled recording by name); training takes the presses named by ``train_recordings`` where
they are given, else the other recordings of the same object (the folder name's first word:
``plasticine_*``), since a sponge that springs back teaches a plastic block the wrong release.
Where the held-out object has no other press, training takes every other recording (other
objects: a prediction of the press from other materials, which the report says,
:func:`split_note`, rather than none). Plasticine: train on the long-side and short-side
presses, test on the centre press, a dent between the two in position and depth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deformjax.pipeline.real_preset import KNOWN_ROIS, RealPreset

DEFAULT_TEST = "plasticine_centre"
UNSCORED = (
    "the contour distance, the silhouette IoU, the labels carried and the flow floor (it "
    "carries the labels) cannot be scored; the track's loop closure and a label-free comparison "
    "with the tracked outline are reported instead"
)
"""What the report says cannot be scored on a test recording without labels, and what is."""
UNLABELLED_NOTE = f"no contour labels (fixed_control_points.npy): {UNSCORED}"
"""What the report says of a test recording without labels."""


def default_folder() -> Path:
    """``../shared/real`` next to the repository holding this package."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "real"


def find_recordings(folder: Path):
    """The recording folders under ``folder`` (read with :func:`deformjax.io.real.read_real`),
    by name; ``ValueError`` naming the folder when it holds none."""
    from deformjax.io import real

    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(
            f"real recordings folder {str(folder)!r} does not exist; give the folder that holds "
            f"the recordings (sub-folders with video.mp4 or images/): deformjax reproduce "
            f"--preset real FOLDER"
        )
    recs = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        if (sub / real.VIDEO_FILE).is_file() or (sub / real.IMAGES_DIR).is_dir():
            recs.append(real.read_real(sub))
    if not recs:
        raise ValueError(
            f"{str(folder)!r} holds no real recording (a sub-folder with video.mp4 or images/)"
        )
    return recs


def object_of(name: str) -> str:
    """The object a recording folder's name says: its first word (``plasticine_centre`` ->
    ``plasticine``)."""
    return name.split("_")[0]


def choose_split(recs, test: str | None, train: tuple[str, ...] | None = None):
    """``(test recording, training recordings)`` (see the module docstring): ``train`` names the
    training presses (in that order; ``ValueError`` for a name not in the folder, the test
    press itself or a name twice); without it, the other presses of the test press's object,
    else every other recording. A named test recording without labels is allowed: it is tracked
    and predicted, and the report says which scores its missing labels leave out
    (:data:`UNLABELLED_NOTE`)."""
    labelled = [r for r in recs if r.labels_px is not None]
    names = [r.name for r in recs]
    named_test = test is not None
    if test is None:
        if not labelled:
            raise ValueError(
                f"no recording has contour labels (fixed_control_points.npy) to choose the "
                f"held-out press by; name it with --test-recording NAME (one of {names}): a "
                f"press without labels is tracked (from a roi.txt, x y w h, a rectangle inside "
                f"the object on frame 0, in its folder), predicted and compared with its own "
                f"tracking"
            )
        test = DEFAULT_TEST if DEFAULT_TEST in [r.name for r in labelled] else labelled[0].name
    if test not in names:
        raise ValueError(f"--test-recording {test!r} is not one of the recordings {names}")
    held = recs[names.index(test)]
    if train is not None:
        train = list(train)
        unknown = [n for n in train if n not in names]
        if unknown:
            raise ValueError(
                f"--train-recordings {' '.join(unknown)}: not among the recordings {names}"
            )
        if test in train:
            default = (
                ""
                if named_test
                else " (the default held-out press: name another with --test-recording)"
            )
            raise ValueError(
                f"--train-recordings names the held-out press {test!r}{default}: a press "
                f"cannot train the model that predicts it; leave it out"
            )
        twice = sorted({n for n in train if train.count(n) > 1})
        if twice:
            raise ValueError(f"--train-recordings names {' '.join(twice)} more than once")
        if not train:
            raise ValueError("--train-recordings needs at least one recording")
        return held, [recs[names.index(n)] for n in train]
    family = object_of(test)
    same = [r for r in recs if r.name != test and object_of(r.name) == family]
    # other objects at the held-out press's frame rate: a dataset holds one frame period
    # (mixed_rates_note), and a recording at another rate would keep the rest from training
    return held, same or [r for r in recs if r.name != test and same_rate(r, held)]


def same_rate(a, b) -> bool:
    """Whether recordings ``a`` and ``b`` play at one frame rate (within 0.01 fps, a video
    container's rounding of its rate)."""
    return abs(float(a.fps) - float(b.fps)) <= 0.01


def split_note(held, train) -> str | None:
    """What the report says where training takes presses of other objects than ``held``'s
    (:func:`choose_split`'s fallback, or ``--train-recordings``), naming them; ``None`` where
    every training press is of the held-out object."""
    family = object_of(held.name)
    other = [r.name for r in train if object_of(r.name) != family]
    if not other:
        return None
    return (
        f"the training presses are of other objects than {family} ({', '.join(other)}; the "
        f"folder name up to its first '_' is the object): a model of other materials predicting "
        f"this one, whose release (spring back or keep the dent) it may not know; record more "
        f"presses of one object as OBJECT_PRESS (as plasticine_centre, plasticine_longside) "
        f"to train on it alone, or choose with --train-recordings"
    )


def no_training_note(held, recs, skipped: dict | None = None, train=None) -> str:
    """Why there is no training press for ``held`` among ``recs``: the presses :func:`choose_split`
    picked (``train``, default its choice without ``--train-recordings``) were all skipped
    (``skipped``: name -> why, as the tracking reports it), the other recordings are all at
    another frame rate, or the folder holds ``held`` alone."""
    picked = [r.name for r in (choose_split(recs, held.name)[1] if train is None else train)]
    lost = {n: why for n, why in (skipped or {}).items() if n in picked}
    if lost:
        return "no training recording left to train on: " + "; ".join(
            f"{n} was not tracked ({why})" for n, why in lost.items()
        )
    others = [r for r in recs if r.name != held.name]
    if others and not picked:  # all at other frame rates than the held-out press's
        each = ", ".join(f"{r.name} {float(r.fps):.6g} fps" for r in others)
        return (
            f"no other recording at {held.name}'s frame rate ({float(held.fps):.6g} fps) to "
            f"train on ({each}): a dataset holds one frame period; put presses of the same "
            f"object, at its rate, beside it"
        )
    return (
        f"no other recording to train on (the folder holds {held.name} alone); put presses "
        f"of the same object beside it, named OBJECT_PRESS (as plasticine_centre and "
        f"plasticine_longside)"
    )


def known_roi(rec) -> tuple[int, int, int, int] | None:
    """:data:`KNOWN_ROIS`' rectangle for ``rec``'s folder name in ``rec``'s own pixels, or
    ``None``. At the dataset's frame size (:func:`~deformjax.io.real.is_dataset_frame_size`) as
    it is; at another size of the dataset's aspect (the height within a pixel of the width's
    share of 964), a resized copy, its edges scaled with the frame on each axis and rounded;
    at any other shape (cropped, or another camera under the same name) ``None``, since a
    rectangle chosen on the dataset's frame would place the segmentation off the object."""
    from deformjax.io.real import REFERENCE_FRAME_SIZE, is_dataset_frame_size

    roi = KNOWN_ROIS.get(rec.name)
    if roi is None or is_dataset_frame_size(rec.frame_size):
        return roi
    (W0, H0), (W, H) = REFERENCE_FRAME_SIZE, rec.frame_size
    if abs(H - H0 * W / W0) > 1.0:
        return None
    x, y, w, h = roi
    fx, fy = W / W0, H / H0
    x0, y0, x1, y1 = round(x * fx), round(y * fy), round((x + w) * fx), round((y + h) * fy)
    return (x0, y0, max(1, x1 - x0), max(1, y1 - y0))


def unlabelled_note(rec) -> str:
    """What the report says of a test recording without labels: why its label file is not
    used (:attr:`~deformjax.io.real.RealRecording.labels_note`) where it has one, and what cannot
    be scored (:data:`UNSCORED`)."""
    if getattr(rec, "labels_note", None):
        return f"{rec.labels_note}; {UNSCORED}"
    return UNLABELLED_NOTE


def _central_half(points) -> tuple[int, int, int, int]:
    """``(x, y, w, h)``: the central half of the bounding box of ``points [P, 2]``."""
    (x0, y0), (x1, y1) = np.min(points, 0), np.max(points, 0)
    w, h = x1 - x0, y1 - y0
    return (int(x0 + w / 4), int(y0 + h / 4), int(w / 2), int(h / 2))


def label_roi(rec) -> tuple[int, int, int, int]:
    """The full-resolution ROI of a recording: its ``roi.txt``, else from its labels (or from
    the one frame a label file that repeats it holds), else :func:`known_roi`."""
    if rec.roi_px is not None:
        return tuple(rec.roi_px)
    if rec.labels_px is None and getattr(rec, "static_label_frame_px", None) is not None:
        return _central_half(rec.static_label_frame_px)
    if rec.labels_px is None:
        roi = known_roi(rec)
        if roi is None:
            known = (
                f"; the ROI known for {rec.name} is in the dataset's 1288x964 frames, not in "
                f"these {rec.frame_size[0]}x{rec.frame_size[1]} ones"
                if rec.name in KNOWN_ROIS
                else " and no known ROI"
            )
            raise ValueError(
                f"{rec.name}: no contour labels to place the segmentation's ROI from{known}; "
                f"write 'x y w h' (pixels of a rectangle inside the object on the first "
                f"frame) into {rec.name}/roi.txt, or add fixed_control_points.npy"
            )
        return roi
    from deformjax.io.real import label_polygon

    return _central_half(label_polygon(rec, 0))


def mixed_widths_note(preset: RealPreset, named_tracks) -> str | None:
    """What the report says where the tracks ``named_tracks`` (``[(name, Tracks)]``) were
    tracked on frames of different widths (the track files' ``image_width_px``), naming each
    recording and its tracked size; ``None`` where they share one width (or do not record it).
    A recording narrower than the preset's tracked width is tracked as it is, never enlarged
    (:func:`~deformjax.pipeline.real_scores.recording_preset`), and a dataset holds pixels of
    one size (:func:`deformjax.dynamics.data.check_compatible` refuses such tracks), so the
    prediction is then not made."""
    from deformjax.dynamics.data import size_label, tracked_image_size
    from deformjax.io.real import REFERENCE_WIDTH_PX

    sizes = {name: tracked_image_size(tr) for name, tr in named_tracks}
    widths = {size[0] for size in sizes.values() if size is not None}
    if len(widths) < 2:
        return None
    each = ", ".join(
        size_label(name, size) for name, size in sorted(sizes.items()) if size is not None
    )
    width = round(REFERENCE_WIDTH_PX * preset.scale)
    return (
        f"the recordings were tracked at different widths ({each}): a recording narrower than "
        f"{width} px is tracked at its own width, never enlarged, and a dataset holds pixels of "
        f"one size, so no model was trained; resize the narrower recordings to at least "
        f"{width} px wide (python experiments/transform_recording.py SRC DST --size W,H) or "
        f"leave them out of the folder"
    )


def mixed_rates_note(preset: RealPreset, named_tracks) -> str | None:
    """What the report says where the tracks ``named_tracks`` (``[(name, Tracks)]``) have
    different frame periods (``Tracks.dt``, as :func:`deformjax.dynamics.build_dataset` compares
    them), naming each recording with its video's frame rate (``preset.step / dt``: every
    ``step``-th frame is tracked whatever the rate); ``None`` where they share one. A dataset
    holds one frame period, so the prediction is then not made. Tracks that record no period
    are not compared."""
    from deformjax.io.real import IMAGES_FPS

    dts = {name: float(tr.dt) for name, tr in named_tracks if getattr(tr, "dt", None)}
    if len({round(dt, 9) for dt in dts.values()}) < 2:
        return None
    each = ", ".join(f"{name} {preset.step / dt:.6g} fps" for name, dt in sorted(dts.items()))
    return (
        f"the recordings run at different frame rates ({each}): their tracks have different "
        f"frame periods and a dataset holds one, so no model was trained; record the presses "
        f"of one object at one frame rate, or leave the others out of the folder or of "
        f"--train-recordings (a folder of images without a video plays at {IMAGES_FPS:g} fps)"
    )
