"""Grasp geometry, reference-exact evaluation, training targets and annotation readers (numpy).

Conventions (GR-ConvNet, skumra/robotic-grasping@183c6f6): points are ``(row, col)``; a grasp is
``(center, angle, length = gripper opening, width = jaw size)``, angle in [-pi/2, pi/2),
positive anti-clockwise. See docs/evaluation.md for the protocol.

Network output -> grasps: four paths, each for one use. The first three return identical
grasps (tested); the fourth the same but for near-ties.

- ``decode_reference.post_process`` + ``decode_reference.detect_grasps`` (numpy, scipy): the
  reference's post-processing and ``peak_local_max``, bit for bit, on whole smoothed maps.
  The definition the others are tested against; also what the figures draw.
- ``decode_fast.detect_grasps_raw`` (numpy): the same grasps from the raw maps, smoothing only
  the patches around the peaks and certifying the peaks instead of max-filtering every pixel;
  the fast evaluator where JAX is not wanted.
- ``decode_jax.detect_grasps_exact`` (jitted JAX quality map + ``decode_fast``'s
  certification): the reference's grasps exactly, the fastest (docs/benchmarks.md); the
  evaluator of training and ``evaluate.py`` (``metric.score_predictions``, the rectangle
  metric over batches).
- ``decode_jax.post_process`` + ``decode_jax.detect_grasps`` (JAX, all in the graph, jit-able
  with a symbolic batch): the post-processing inside exports and ``GraspPredictor``
  (``hmt_jax.deploy.inference``); float32 maps, so on near-ties its peaks can differ from the
  reference's (docs/evaluation.md, "In-graph post-processing (exports)").
"""

from hmt_jax.grasp.geometry import grasp_to_points, points_to_grasp
from hmt_jax.grasp.io import (
    GraspFile,
    GraspFormatError,
    Skipped,
    read_cornell_grasps,
    read_jacquard_grasps,
    read_ocid_grasps,
)
from hmt_jax.grasp.iou import rect_iou
from hmt_jax.grasp.targets import draw_grasp_maps, training_targets

__all__ = [
    "GraspFile",
    "GraspFormatError",
    "Skipped",
    "draw_grasp_maps",
    "grasp_to_points",
    "points_to_grasp",
    "read_cornell_grasps",
    "read_jacquard_grasps",
    "read_ocid_grasps",
    "rect_iou",
    "training_targets",
]
