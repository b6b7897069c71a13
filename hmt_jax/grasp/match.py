"""Detections against ground-truth sets: GR-ConvNet's ``Grasp.max_iou`` and the success rule of
``calculate_iou_match`` (skumra/robotic-grasping@183c6f6), batched over images.

A detection row is ``[row, col, angle, length, width]`` (what :func:`detect_grasps` returns);
its rectangle is ``Grasp.as_gr``. An image succeeds when any of its detections has IoU above
``threshold`` (strictly, 0.25) with some ground-truth rectangle.
"""

from __future__ import annotations

import numpy as np

from hmt_jax.config import ANGLE_THRESHOLD, IOU_THRESHOLD
from hmt_jax.grasp.geometry import grasp_to_points
from hmt_jax.grasp.iou import rect_iou_reference, rect_iou_where


def detection_points(det) -> np.ndarray:
    """det (..., 5) rows ``[row, col, angle, length, width]`` -> (..., 4, 2) corner points."""
    det = np.asarray(det, dtype=np.float64)
    return grasp_to_points(det[..., 0:2], det[..., 2], det[..., 3], det[..., 4])


def count_from_padding(gt_points) -> np.ndarray:
    """The reference's ``GraspRectangles.load_from_array`` count: stop at the first all-zero
    (``max() == 0``) rectangle. gt_points (N, M, 4, 2) -> (N,) int64."""
    gt = np.asarray(gt_points)
    stop = gt.reshape(gt.shape[:2] + (-1,)).max(-1) == 0  # (N, M)
    first = np.where(stop.any(1), stop.argmax(1), gt.shape[1])
    return first.astype(np.int64)


def _masks(det, det_count, gt_points, gt_count):
    det = np.asarray(det, dtype=np.float64)
    gt = np.asarray(gt_points, dtype=np.float64)
    if det.ndim != 3 or det.shape[-1] != 5:
        raise ValueError(f"det must have shape (N, K, 5), got {det.shape}")
    if gt.ndim != 4 or gt.shape[-2:] != (4, 2) or gt.shape[0] != det.shape[0]:
        raise ValueError(f"gt_points must have shape (N={det.shape[0]}, M, 4, 2), got {gt.shape}")
    n, k = det.shape[:2]
    m = gt.shape[1]
    det_ok = ~np.isnan(det).any(-1)  # (N, K) NaN rows are "no detection"
    if det_count is not None:
        det_ok &= np.arange(k)[None, :] < np.broadcast_to(det_count, (n,))[:, None]
    if gt_count is None:
        gt_count = count_from_padding(gt)
    gt_ok = np.arange(m)[None, :] < np.broadcast_to(gt_count, (n,))[:, None]  # (N, M)
    return det, gt, det_ok, gt_ok


def match_grasps(det, det_count, gt_points, gt_count, *, threshold=IOU_THRESHOLD, mode="raster"):
    """Max IoU of each detection over its image's ground truth, and success per image.

    Args:
      det: (N, K, 5) detections ``[row, col, angle, length, width]``; NaN rows are empty.
      det_count: (N,) detections to use per image (None: all non-NaN rows).
      gt_points: (N, M, 4, 2) ground-truth rectangles ``(row, col)``, padded.
      gt_count: (N,) real rectangles per image (None: the reference's stop at an all-zero one).
      threshold: success needs ``max_iou > threshold``.
      mode: "raster" (reference-exact) or "polygon" (exact area), see :func:`rect_iou`.

    Returns:
      max_iou (N, K) float64 (0 for empty detections, as the reference's start value), and
      success (N,) bool.
    """
    det, gt, det_ok, gt_ok = _masks(det, det_count, gt_points, gt_count)
    n, k = det.shape[:2]
    m = gt.shape[1]
    if m == 0 or k == 0:
        return np.zeros((n, k)), np.zeros(n, dtype=bool)
    pts = detection_points(np.where(det_ok[..., None], det, 0.0))  # (N, K, 4, 2)
    valid = det_ok[:, :, None] & gt_ok[:, None, :]  # (N, K, M)
    iou = rect_iou_where(pts[:, :, None], gt[:, None], mode, ANGLE_THRESHOLD, valid)  # (N, K, M)
    max_iou = np.where(valid, iou, 0.0).max(-1)
    success = ((max_iou > threshold) & det_ok).any(-1)
    return max_iou, success


def match_grasps_reference(
    det, det_count, gt_points, gt_count, *, threshold=IOU_THRESHOLD, mode="raster"
):
    """Plain twin of :func:`match_grasps`: image by image, detection by detection."""
    det, gt, det_ok, gt_ok = _masks(det, det_count, gt_points, gt_count)
    n, k = det.shape[:2]
    max_iou = np.zeros((n, k))
    success = np.zeros(n, dtype=bool)
    for i in range(n):
        for j in range(k):
            if not det_ok[i, j]:
                continue
            pts = detection_points(det[i, j])
            best = 0.0
            for g in gt[i][gt_ok[i]]:
                best = max(best, float(rect_iou_reference(pts, g, mode)))
            max_iou[i, j] = best
            success[i] |= best > threshold
    return max_iou, success
