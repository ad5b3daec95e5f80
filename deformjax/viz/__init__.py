"""Looking at a run: Rerun recordings (``.rrd``) and overlay videos (``.mp4``).

* :mod:`~deformjax.viz.palette`   -- one stable colour per node slot id, shared by both outputs,
  so a node that stays on its material keeps its colour in the viewer and in the video.
* :mod:`~deformjax.viz.scene`     -- :class:`Scene`: what one input holds (colour/depth frames,
  camera, mask, cloud, graphs, fingertips, ground truth, rollouts), gathered from a synthetic
  trajectory, a track file, a recording with its track, or a ``reproduce`` run folder.
* :mod:`~deformjax.viz.rerun_log` -- :func:`log_scene`: a :class:`Scene` onto a ``frame``
  timeline (and seconds) of a Rerun recording. Needs the optional extra ``viz``
  (``pip install -e ".[viz]"``); :func:`require_rerun` says so when it is missing.
* :mod:`~deformjax.viz.video`     -- :func:`write_overlay_video`: the graph drawn on the colour
  frames with OpenCV (mp4v), one frame at a time.
"""

from __future__ import annotations

from deformjax.viz.palette import slot_colors

__all__ = ["slot_colors"]
