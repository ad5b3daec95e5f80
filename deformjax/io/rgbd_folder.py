"""RGB-D image folders: color images and 16-bit depth PNGs aligned to color, plus an intrinsics
JSON.

Layout (what :func:`write_rgbd_folder` writes and :func:`read_rgbd_folder` reads)::

    DIR/intrinsics.json   {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "depth_scale": 0.001, "fps":
    30} DIR/color/000000.png  color (any image format OpenCV reads; "rgb/" is accepted too)
    DIR/depth/000000.png  uint16 depth aligned to color, depth_scale metres per unit, 0 = none

The JSON may give ``"K": [[fx,0,cx],[0,fy,cy],[0,0,1]]`` instead of fx/fy/cx/cy (RealSense's
``ppx``/``ppy`` names are accepted for cx/cy), and optionally ``"meta"`` (e.g. ``"object_color"``,
``"depth_range_m"``, ``"roi"``) that ``deformjax track`` uses as defaults. Color and depth files
are paired by file name stem, or by natural-sort order when the stems differ but the counts agree.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from deformjax.io.images import imread_depth, imread_rgb, list_images, natural_sort
from deformjax.io.recording import Frame, Recording

INTRINSICS_FILE = "intrinsics.json"


def read_intrinsics_json(path: str | os.PathLike) -> dict:
    """``{"K": [3,3], "depth_scale": float, "fps": float, "meta": dict}`` from an intrinsics
    JSON.
    """
    path = os.fspath(path)
    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path!r} is missing: an RGB-D folder needs intrinsics.json with fx, fy, "
            f"cx, cy and depth_scale"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot parse {path!r} as JSON ({err})") from None
    try:
        if "K" in data:
            K = np.asarray(data["K"], np.float64).reshape(3, 3)
        else:
            cx = data.get("cx", data.get("ppx"))
            cy = data.get("cy", data.get("ppy"))
            K = np.array([[data["fx"], 0, cx], [0, data["fy"], cy], [0, 0, 1]], np.float64)
        depth_scale = float(data["depth_scale"])
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(
            f"{path!r} must give fx, fy, cx, cy (or K) and depth_scale (metres per depth "
            f"unit, e.g. 0.001); problem: {err!r}"
        ) from None
    return {
        "K": K,
        "depth_scale": depth_scale,
        "fps": float(data.get("fps", 30.0)),
        "meta": dict(data.get("meta", {})),
    }


def _pair(color: list[Path], depth: list[Path], folder: str) -> list[tuple[Path, Path]]:
    by_stem = {p.stem: p for p in depth}
    if all(p.stem in by_stem for p in color):
        return [(p, by_stem[p.stem]) for p in color]
    if len(color) == len(depth):
        return list(zip(color, depth))
    raise ValueError(
        f"RGB-D folder {folder!r}: {len(color)} color and {len(depth)} depth images whose "
        f"names do not match; name each pair alike (color/000012.png + depth/000012.png)"
    )


def read_rgbd_folder(folder: str | os.PathLike) -> Recording:
    """A :class:`Recording` of an RGB-D folder (see the module docstring)."""
    folder = Path(folder)
    info = read_intrinsics_json(folder / INTRINSICS_FILE)
    color_dir = next((folder / n for n in ("color", "rgb") if (folder / n).is_dir()), None)
    if color_dir is None or not (folder / "depth").is_dir():
        raise ValueError(
            f"RGB-D folder {str(folder)!r} needs color/ (or rgb/) and depth/ subfolders, "
            f"has {natural_sort(p.name for p in folder.iterdir())}"
        )
    pairs = _pair(list_images(color_dir), list_images(folder / "depth"), os.fspath(folder))
    if not pairs:
        raise ValueError(f"RGB-D folder {str(folder)!r} holds no images")
    fps = info["fps"]

    def frames():
        for t, (c, d) in enumerate(pairs):
            yield Frame(imread_rgb(c), imread_depth(d), t / fps)

    return Recording(
        source=os.fspath(folder),
        num_frames=len(pairs),
        dt=1.0 / fps,
        frame_fn=frames,
        intrinsics=info["K"],
        depth_scale=info["depth_scale"],
        meta=info["meta"],
    )


def write_rgbd_folder(
    folder: str | os.PathLike,
    rgb: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    depth_scale: float,
    fps: float = 30.0,
    meta: dict | None = None,
) -> None:
    """Write ``rgb [T,H,W,3] uint8`` and ``depth [T,H,W] uint16`` as an RGB-D folder (lossless
    PNGs).
    """
    folder = Path(folder)
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    if depth.dtype != np.uint16:
        raise ValueError(f"depth must be uint16 sensor units, got {depth.dtype}")
    if rgb.shape[:3] != depth.shape:
        raise ValueError(f"rgb {rgb.shape} and depth {depth.shape} must agree in T, H, W")
    (folder / "color").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    for t in range(rgb.shape[0]):
        cv2.imwrite(
            os.fspath(folder / "color" / f"{t:06d}.png"), cv2.cvtColor(rgb[t], cv2.COLOR_RGB2BGR)
        )
        cv2.imwrite(os.fspath(folder / "depth" / f"{t:06d}.png"), depth[t])
    K = np.asarray(intrinsics, np.float64)
    with open(folder / INTRINSICS_FILE, "w") as fh:
        json.dump(
            {
                "fx": K[0, 0],
                "fy": K[1, 1],
                "cx": K[0, 2],
                "cy": K[1, 2],
                "depth_scale": float(depth_scale),
                "fps": float(fps),
                "meta": _jsonable(meta or {}),
            },
            fh,
            indent=1,
        )


def _jsonable(d: dict) -> dict:
    return {
        k: (np.asarray(v).tolist() if isinstance(v, (np.ndarray, np.generic)) else v)
        for k, v in d.items()
    }
