"""Looking at a run: Rerun recordings (``.rrd``) and overlay videos (``.mp4``).

* :mod:`~deformjax.viz.palette`   -- one stable colour per node slot id, shared by both outputs,
  so a node that stays on its material keeps its colour in the viewer and in the video.
* :mod:`~deformjax.viz.scene`     -- :class:`Scene`: what one input holds (colour/depth frames,
  camera, mask, cloud, graphs, fingertips, ground truth, rollouts), gathered from a synthetic
  trajectory, a track file or a recording with its track; :func:`load_scene` picks the loader.
* :mod:`~deformjax.viz.run_folder` -- a ``reproduce`` run folder's stage cache as a scene.
* :mod:`~deformjax.viz.rerun_log` -- :func:`log_scene`: a :class:`Scene` onto a ``frame``
  timeline (and seconds) of a Rerun recording. Needs the optional extra ``viz``
  (``pip install -e ".[viz]"``); :func:`require_rerun` says so when it is missing.
* :mod:`~deformjax.viz.video`     -- overlay videos: the graph drawn on the colour frames with
  OpenCV (mp4v), one frame at a time; rollouts beside the observation.
"""

from __future__ import annotations

from deformjax.viz.palette import slot_colors

__all__ = ["slot_colors"]
