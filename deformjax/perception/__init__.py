"""Perception: RGB-D frames to the object's point cloud and the fingertips' poses (thesis
Sections 3.2.2 and 4.3.1), with OpenCV.

* :mod:`~deformjax.perception.segmentation` -- :class:`Segmenter` (HSV back-projection + depth
  crop); :func:`edges_on_mask` / :class:`MaskEdgeFilter` (graph edges that leave the mask).
* :mod:`~deformjax.perception.graphcut`     -- :class:`GraphCutSegmenter` (two-class colour model
  + ``cv2.grabCut`` propagated frame to frame, the manipulator cut out; beyond the thesis).
* :mod:`~deformjax.perception.pusher`       -- :func:`track_pusher` (the fingertip ball found by
  colour), :func:`read_pusher` (``finger_position.txt``).
* :mod:`~deformjax.perception.contact`      -- :class:`PusherContact` (predicted nodes kept out of
  the pusher and on the object; beyond the thesis).
* :mod:`~deformjax.perception.cloud`        -- :func:`point_cloud`, :func:`organized_cloud`,
  :func:`silhouette_points` (the 2-D path).
* :mod:`~deformjax.perception.markers`      -- ArUco detection, PnP + depth-plane refinement,
  :func:`fingertip_poses`.
* :mod:`~deformjax.perception.gaps`         -- :func:`fill_gaps` (Section 4.3.1's interpolation).
* :mod:`~deformjax.perception.sequence`     -- :func:`observe_rgbd` / :func:`observe_color`: a whole
  recording to padded clouds (+ poses), and :func:`make_segmenter` (the set-up from ROI/metadata).
* :mod:`~deformjax.perception.overlay`      -- graphs drawn on color frames (the 2-D path's PNG
  strip).
* :mod:`~deformjax.perception.flow`         -- :class:`~deformjax.perception.flow.FlowPredictor`
  (flow-guided tracking: the nodes moved by the image motion before each ADAPTATION; beyond
  the thesis), on :mod:`~deformjax.perception.flow_field` (the dense optical flow on the object)
  and :mod:`~deformjax.perception.carry` (nodes carried by a flow field, 2-D pixels or 3-D
  points on the depth surface). Imported on its own, not from this package.

Conventions: images RGB ``uint8``; depth ``uint16`` aligned to color with ``depth_scale`` metres
per unit (0 = no measurement); camera frame x right, y down, z forward (m); poses are position +
quaternion ``(w, x, y, z)``.
"""

from deformjax.geometry import quaternion_to_rotation, rotation_to_quaternion
from deformjax.perception.cloud import (
    organized_cloud,
    point_cloud,
    silhouette_points,
    subsample_indices,
)
from deformjax.perception.contact import PusherContact
from deformjax.perception.gaps import fill_gaps
from deformjax.perception.graphcut import GraphCutSegmenter
from deformjax.perception.markers import (
    MarkerConfig,
    custom_dictionary,
    detect_fingertips,
    detect_markers,
    fingertip_poses,
    rotation_angle_deg,
)
from deformjax.perception.pusher import PusherTrack, read_pusher, track_pusher
from deformjax.perception.segmentation import (
    MaskEdgeFilter,
    Segmenter,
    color_mask,
    depth_mask,
    edges_on_mask,
    hs_histogram,
    iou,
)
from deformjax.perception.sequence import (
    ColorObservation,
    RGBDObservation,
    make_segmenter,
    observe_color,
    observe_rgbd,
)

__all__ = [
    "Segmenter",
    "GraphCutSegmenter",
    "MaskEdgeFilter",
    "edges_on_mask",
    "PusherTrack",
    "PusherContact",
    "track_pusher",
    "read_pusher",
    "color_mask",
    "depth_mask",
    "hs_histogram",
    "iou",
    "organized_cloud",
    "point_cloud",
    "silhouette_points",
    "subsample_indices",
    "MarkerConfig",
    "custom_dictionary",
    "detect_markers",
    "detect_fingertips",
    "fingertip_poses",
    "rotation_to_quaternion",
    "quaternion_to_rotation",
    "rotation_angle_deg",
    "fill_gaps",
    "make_segmenter",
    "observe_rgbd",
    "observe_color",
    "RGBDObservation",
    "ColorObservation",
]
