"""Grasp rectangle geometry in the conventions of GR-ConvNet (skumra/robotic-grasping@183c6f6).

A grasp is ``(center, angle, length, width)``: ``center`` is ``(row, col)``, ``angle`` is in
radians, positive anti-clockwise from the image's horizontal, ``length`` is the gripper opening
and ``width`` the jaw size. Its rectangle is four corner points ``(row, col)`` in the order of the
reference's ``Grasp.as_gr``: the edge p0->p1 runs along the opening (``length``), p1->p2 along
the jaw (``width``).

Every function here is vectorised over any leading batch shape and repeats the reference's
floating-point operations in the reference's order, so the corner points are bit-identical to
the reference's and the raster IoU computed from them is too.
"""

from __future__ import annotations

import numpy as np

from hmt_jax.config import ANGLE_THRESHOLD


def grasp_to_points(center, angle, length, width) -> np.ndarray:
    """Corner points of grasps, the reference's ``Grasp.as_gr``.

    Args:
      center: (..., 2) ``(row, col)``.
      angle, length, width: (...,) radians, gripper opening, jaw size.

    Returns:
      (..., 4, 2) float64 corner points ``(row, col)``.
    """
    center = np.asarray(center, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    length = np.asarray(length, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    if center.shape[-1:] != (2,):
        raise ValueError(f"center must have shape (..., 2), got {center.shape}")
    xo = np.cos(angle)  # (...,)
    yo = np.sin(angle)
    cy, cx = center[..., 0], center[..., 1]
    # Same association as the reference (``length / 2 * yo``), so the floats agree bit for bit.
    half_l = length / 2
    half_w = width / 2
    y1 = cy + half_l * yo
    x1 = cx - half_l * xo
    y2 = cy - half_l * yo
    x2 = cx + half_l * xo
    wx = half_w * xo
    wy = half_w * yo
    rows = np.stack([y1 - wx, y2 - wx, y2 + wx, y1 + wx], axis=-1)  # (..., 4)
    cols = np.stack([x1 - wy, x2 - wy, x2 + wy, x1 + wy], axis=-1)
    return np.stack([rows, cols], axis=-1)


def rect_angle(points) -> np.ndarray:
    """The reference's ``GraspRectangle.angle``: points (..., 4, 2) -> (...,) in [-pi/2, pi/2)."""
    points = np.asarray(points, dtype=np.float64)
    dx = points[..., 1, 1] - points[..., 0, 1]
    dy = points[..., 1, 0] - points[..., 0, 0]
    return (np.arctan2(-dy, dx) + np.pi / 2) % np.pi - np.pi / 2


def rect_length(points) -> np.ndarray:
    """Edge p0->p1 (gripper opening): points (..., 4, 2) -> (...,)."""
    points = np.asarray(points, dtype=np.float64)
    dx = points[..., 1, 1] - points[..., 0, 1]
    dy = points[..., 1, 0] - points[..., 0, 0]
    return np.sqrt(dx**2 + dy**2)


def rect_width(points) -> np.ndarray:
    """Edge p1->p2 (jaw size): points (..., 4, 2) -> (...,)."""
    points = np.asarray(points, dtype=np.float64)
    dy = points[..., 2, 1] - points[..., 1, 1]
    dx = points[..., 2, 0] - points[..., 1, 0]
    return np.sqrt(dx**2 + dy**2)


def rect_center(points, *, integer: bool = True) -> np.ndarray:
    """Mean of the corners: points (..., V, 2) -> (..., 2).

    ``integer=True`` is the reference's ``GraspRectangle.center`` (``mean().astype(int)``, i.e.
    truncation toward zero), which its training-target drawing uses; the values stay float64.
    """
    points = np.asarray(points, dtype=np.float64)
    # np.mean over a non-contiguous axis adds the rows one after another; do the same.
    total = points[..., 0, :]
    for i in range(1, points.shape[-2]):
        total = total + points[..., i, :]
    mean = total / points.shape[-2]
    return np.trunc(mean) if integer else mean


def points_to_grasp(points, *, integer_center: bool = True):
    """The reference's ``GraspRectangle.as_grasp``: points (..., 4, 2) -> (c, angle, length, width).

    Returns center (..., 2) ``(row, col)`` (truncated toward zero like the reference unless
    ``integer_center=False``), and angle (in [-pi/2, pi/2)), length, width, each (...,).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.shape[-2:] != (4, 2):
        raise ValueError(f"points must have shape (..., 4, 2), got {points.shape}")
    return (
        rect_center(points, integer=integer_center),
        rect_angle(points),
        rect_length(points),
        rect_width(points),
    )


def angle_difference(a, b) -> np.ndarray:
    """Signed difference of grasp angles modulo pi, in [-pi/2, pi/2) (the reference's gate)."""
    return (np.asarray(a) - np.asarray(b) + np.pi / 2) % np.pi - np.pi / 2


def angle_gate(pred_points, gt_points, angle_threshold: float = ANGLE_THRESHOLD) -> np.ndarray:
    """True where the reference's ``GraspRectangle.iou`` does not return 0 for the angle alone.

    pred_points, gt_points broadcast as (..., 4, 2) -> (...,) bool.
    """
    d = angle_difference(rect_angle(pred_points), rect_angle(gt_points))
    # ``not (|d| > thr)`` rather than ``|d| <= thr``: equal to the reference for NaN too.
    return ~(np.abs(d) > angle_threshold)
