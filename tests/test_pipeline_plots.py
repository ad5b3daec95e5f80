"""The one graph-sequence plot (``gng.plot``) and the one loss-curve plot
(``pipeline.figures.plot_loss_curves``): what they draw is counted, and bad input is refused
with a message naming the argument."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from deformjax.gng.plot import plot_graph_frame, plot_graph_sequence
from deformjax.pipeline import figures

PNG = b"\x89PNG\r\n\x1a\n"


def _graph(rng, T=4, M=9, D=3):
    pos = rng.normal(size=(T, M, D))
    mask = rng.random((T, M)) > 0.3
    adj = rng.random((T, M, M)) > 0.5
    adj = adj | adj.transpose(0, 2, 1)
    return pos, mask, adj


@pytest.mark.parametrize("dim", [2, 3])
def test_a_panel_draws_each_edge_between_active_nodes_once(dim):
    rng = np.random.default_rng(dim)
    pos, mask, adj = _graph(rng, D=dim)
    fig = Figure()
    ax = fig.add_subplot(1, 1, 1, projection="3d" if dim == 3 else None)
    edges = plot_graph_frame(ax, pos[0], mask[0], adj[0])
    m = mask[0]
    expected = sum(
        1 for i in range(len(m)) for j in range(i + 1, len(m)) if adj[0, i, j] and m[i] and m[j]
    )
    assert edges == expected > 0
    FigureCanvasAgg(fig).draw()  # 3-D lines have their (projected) segments once drawn
    assert len(ax.collections[0].get_segments()) == expected  # the edge lines
    assert len(ax.collections[1].get_offsets()) == m.sum()  # the nodes


def test_the_sequence_writes_a_png_with_contacts(tmp_path):
    rng = np.random.default_rng(0)
    pos, mask, adj = _graph(rng)
    path = plot_graph_sequence(
        tmp_path / "sub" / "seq.png",
        pos,
        mask,
        adj,
        [0, 3],
        points=rng.normal(size=(4, 30, 3)),
        contacts=rng.normal(size=(4, 3, 3)),
        contact_edges=rng.random((4, 3, 9)) > 0.5,
    )
    assert open(path, "rb").read(8) == PNG
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["seq.png"]  # no temporary left


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(node_mask=np.ones((4, 8), bool)), "node_mask must be"),
        (dict(frame_ids=[4]), "frame_ids must be indices"),
        (dict(points=np.zeros((4, 5, 2))), "points must be"),
        (dict(contacts=np.zeros((3, 3, 3))), "contacts must be"),
        (dict(contact_edges=np.zeros((4, 3, 9), bool)), "contact_edges needs contacts"),
    ],
)
def test_bad_input_is_refused_naming_the_argument(tmp_path, change, message):
    rng = np.random.default_rng(1)
    pos, mask, adj = _graph(rng)
    args = {**dict(positions=pos, node_mask=mask, adjacency=adj, frame_ids=[0]), **change}
    with pytest.raises(ValueError, match=message):
        plot_graph_sequence(tmp_path / "x.png", **args)
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("panels", ["model", "split"])
def test_the_loss_curves_write_a_png_either_way(tmp_path, panels):
    hist = {"in": {"train": [3e-6, 1e-6], "val": [4e-6, 2e-6]}, "propnet": {"train": [2e-6]}}
    path = figures.plot_loss_curves(tmp_path / f"{panels}.png", hist, panels=panels)
    assert open(path, "rb").read(8) == PNG


def test_the_loss_curves_refuse_an_unknown_layout(tmp_path):
    with pytest.raises(ValueError, match="panels must be 'model' or 'split'"):
        figures.plot_loss_curves(tmp_path / "x.png", {"in": {"train": [1.0]}}, panels="epoch")


def test_the_loss_curves_take_one_label_per_panel_and_name_a_missing_one(tmp_path):
    hist = {"normalised": {"train": [1.0, 0.5]}, "physical": {"train": [2e-6, 1e-6]}}
    labels = {"normalised": "MSE", "physical": "MSE (px$^2$/s$^2$)"}
    path = figures.plot_loss_curves(tmp_path / "two.png", hist, ylabel=labels)
    assert open(path, "rb").read(8) == PNG
    with pytest.raises(ValueError, match=r"panel\(s\) \['physical'\]"):
        figures.plot_loss_curves(tmp_path / "x.png", hist, ylabel={"normalised": "MSE"})
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("dim", [2, 3])
def test_a_graph_without_edges_is_drawn(tmp_path, dim):
    """A frame with no edge and no contact edge (a fingertip away from the object)."""
    rng = np.random.default_rng(2)
    pos, mask, _ = _graph(rng, D=dim)
    path = plot_graph_sequence(
        tmp_path / "none.png",
        pos,
        mask,
        np.zeros((4, 9, 9), bool),
        [1],
        contacts=rng.normal(size=(4, 3, dim)),
        contact_edges=np.zeros((4, 3, 9), bool),
    )
    assert open(path, "rb").read(8) == PNG
