"""Figure: do the nodes stay on their material? Nodes coloured by id over the first frame, the
deepest press and the last frame, the thesis' BC-GNG (top row) beside the flow-guided BC-GNG
(bottom row), on every real recording and one synthetic object.

A node's colour is fixed by where it sat on frame 0 (:func:`deformjax.gng.plot.start_colours`:
hue the angle around the frame-0 centroid, brightness the distance from it), so a graph that
follows the material keeps its rainbow in place on the object, and a node that slid shows up as
a colour among the wrong neighbours. Nodes that did not exist on frame 0 are grey.
``deformjax reproduce --preset real`` draws the same colouring for the flow-guided tracks of
every recording (``real_nodes.png``, :mod:`deformjax.pipeline.real_figures`). Synthetic graphs
(camera-frame metres) are projected with the camera's intrinsics.

Reads the tracks and frames that ``experiments/bench_correspondence.py --save DIR`` writes:

    python experiments/bench_correspondence.py --save runs/correspondence
    python experiments/fig_real_nodes.py --tracks runs/correspondence --out runs/correspondence

and writes ``OUT/real_nodes_<recording>.png`` and ``OUT/synthetic_nodes_<object>.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from deformjax.gng.plot import plot_graph_frame, start_colours

ROWS = (("bcgng", "BC-GNG (thesis)"), ("bcgng_flow", "flow-guided BC-GNG"))


def _project(positions: np.ndarray, K: np.ndarray | None) -> np.ndarray:
    if K is None or positions.shape[-1] == 2:
        return positions
    z = np.where(positions[..., 2:3] > 1e-9, positions[..., 2:3], np.nan)
    return (positions[..., :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def draw(path: Path, title: str, frames: dict, tracks: dict, K=None, labels=None) -> str:
    """One PNG: a row per method in ``tracks`` (ROWS order), a column per frame in ``frames``."""
    ids = [int(t) for t in frames.get("track_ids", frames["ids"])]  # indices into the tracks
    titles = [int(t) for t in frames["ids"]]  # the recording's frame numbers
    rows = [(m, name) for m, name in ROWS if m in tracks]
    uv = {m: _project(tracks[m]["positions"], K) for m, _ in rows}
    first = rows[0][0]
    colours = start_colours(uv[first][0], tracks[first]["node_mask"][0])
    # crop: every shown node of every method, plus a margin
    shown = np.concatenate([uv[m][t][tracks[m]["node_mask"][t]] for m, _ in rows for t in ids])
    H, W = frames["rgb"].shape[1:3]
    margin = 0.15 * max(np.ptp(shown[:, 0]), np.ptp(shown[:, 1]))
    x0, y0 = np.clip(np.floor(shown.min(0) - margin), 0, [W - 1, H - 1]).astype(int)
    x1, y1 = np.clip(np.ceil(shown.max(0) + margin), 1, [W, H]).astype(int)
    aspect = (y1 - y0) / max(x1 - x0, 1)
    fig = Figure(figsize=(3.2 * len(ids), 3.2 * aspect * len(rows) + 0.8))
    axes = fig.subplots(len(rows), len(ids), squeeze=False)
    names = labels or ["first frame", "deepest press", "last frame"]
    for r, (m, row_name) in enumerate(rows):
        pos, mask, adj = uv[m], tracks[m]["node_mask"], tracks[m]["adjacency"]
        for c, t in enumerate(ids):
            ax = axes[r, c]
            plot_graph_frame(
                ax,
                pos[t],
                mask[t],
                adj[t],
                node_colors=colours,
                image=frames["rgb"][c][y0:y1, x0:x1],
                image_extent=(x0, x1, y1, y0),
                node_size=18,
                edge_color="white",
                edge_width=0.4,
                edge_alpha=0.5,
            )
            ax.set_xlim(x0, x1)
            ax.set_ylim(y1, y0)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{names[c]} (frame {titles[c]})", fontsize=9)
            if c == 0:
                ax.set_ylabel(row_name, fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return str(path)


def _load(folder: Path) -> tuple[dict, dict]:
    frames = dict(np.load(folder / "frames.npz"))
    tracks = {
        m: dict(np.load(folder / f"{m}.npz")) for m, _ in ROWS if (folder / f"{m}.npz").is_file()
    }
    return frames, tracks


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--tracks", default="runs/correspondence", help="bench_correspondence --save DIR"
    )
    p.add_argument("--out", default=None, help="output folder (default: --tracks)")
    args = p.parse_args(argv)
    root = Path(args.tracks)
    out = Path(args.out or root)
    written = []
    for kind in ("real", "synthetic"):
        for folder in sorted((root / kind).glob("*")) if (root / kind).is_dir() else []:
            if not (folder / "frames.npz").is_file():
                continue
            frames, tracks = _load(folder)
            if not tracks:
                continue
            K = frames.get("intrinsics")
            units = "QE_max 8 px" if kind == "real" else "QE_max 5 mm"
            written.append(
                draw(
                    out / f"{kind}_nodes_{folder.name}.png",
                    f"{folder.name} ({kind}, {units}): node colour = where the node sat on frame 0",
                    frames,
                    tracks,
                    K=K,
                )
            )
    if not written:
        print(
            f"fig_real_nodes: no tracks under {root}; run "
            f"python experiments/bench_correspondence.py --save {root} first",
            file=sys.stderr,
        )
        return 1
    print(json.dumps({"figures": written}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
