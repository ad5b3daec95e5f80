"""``dynamics.checkpoints.check_resumable``'s graph-settings message: the flags to rebuild the
run's own dataset, including a setting the run left to its track files."""

import dataclasses

import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics.checkpoints import ResumeRefused, check_resumable
from deformjax.dynamics.layout import GraphConfig
from deformjax.dynamics.train_config import TrainConfig


@pytest.fixture(scope="module")
def dataset():
    tracks = [D.demo_tracks(seed=s, frames=20, num_nodes=6, capacity=8) for s in range(3)]
    return D.build_dataset(tracks, seed=0, graph_cfg=GraphConfig(contact_radius=0.03))


def _meta(dataset, **graph):
    cfg = TrainConfig(epochs=1)
    graph_cfg = dataclasses.replace(dataset.graph_cfg, **graph).to_dict()
    return {"train_cfg": cfg.to_dict(), "split": dataset.split, "graph_cfg": graph_cfg}, cfg


def test_the_runs_own_graph_settings_are_accepted(dataset):
    meta, cfg = _meta(dataset)
    check_resumable("run", meta, cfg, dataset, dataset_name="ds.npz")


@pytest.mark.parametrize(
    "graph, named, not_named",
    [
        ({"contact_radius": 0.05}, "with the run's --contact-radius 0.05", None),
        # a run whose radius was the track files' own: there is no value to pass
        ({"contact_radius": None}, "no --contact-radius (the track files' own)", "None)"),
    ],
)
def test_other_graph_settings_name_the_flags_that_rebuild_the_runs_dataset(
    dataset, graph, named, not_named
):
    meta, cfg = _meta(dataset, **graph)
    with pytest.raises(ResumeRefused, match="other graph settings") as err:
        check_resumable("run", meta, cfg, dataset, dataset_name="ds.npz")
    assert named in str(err.value) and "ds.npz" in str(err.value)
    assert not_named is None or f"--contact-radius {not_named}" not in str(err.value)
