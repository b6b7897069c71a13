"""Grasp geometry, reference-exact evaluation, training targets and annotation readers (numpy).

Conventions (GR-ConvNet, skumra/robotic-grasping@183c6f6): points are ``(row, col)``; a grasp is
``(center, angle, length = gripper opening, width = jaw size)``, angle in [-pi/2, pi/2),
positive anti-clockwise. See docs/evaluation.md for the protocol.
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
