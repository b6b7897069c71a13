"""Detections vs ground truth: Grasp.max_iou and calculate_iou_match's success rule."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.grasp.geometry import grasp_to_points
from hmt_jax.grasp.match import count_from_padding, match_grasps, match_grasps_reference
from hmt_jax.testing import FIXTURES


def _fixture():
    with np.load(FIXTURES / "grasp_match.npz") as z:
        return {k: z[k] for k in z.files if k != "meta"}


def test_match_equals_reference_fixture_everywhere():
    f = _fixture()
    max_iou, success = match_grasps(f["det"], f["det_count"], f["gt"], f["gt_count"])
    np.testing.assert_array_equal(max_iou, f["max_iou"])
    np.testing.assert_array_equal(success, f["success"])
    assert 0.2 < f["success"].mean() < 0.8  # both outcomes are exercised


def test_plain_twin_and_nan_rows():
    f = _fixture()
    sel = slice(0, 40)
    det = f["det"][sel].copy()
    # NaN rows instead of det_count: the same detections.
    det[np.arange(det.shape[1])[None, :] >= f["det_count"][sel, None]] = np.nan
    got = match_grasps(det, None, f["gt"][sel], f["gt_count"][sel])
    ref = match_grasps_reference(det, None, f["gt"][sel], f["gt_count"][sel])
    for a, b, c in zip(got, ref, (f["max_iou"][sel], f["success"][sel]), strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_threshold_is_strict_and_polygon_mode():
    gt = grasp_to_points([50.0, 50.0], 0.0, 40.0, 20.0)[None, None]  # (1, 1, 4, 2)
    det = np.array([[[50.0, 50.0, 0.0, 40.0, 20.0]]])
    max_iou, success = match_grasps(det, [1], gt, [1], threshold=1.0)
    assert max_iou[0, 0] == 1.0 and not success[0]  # IoU must exceed the threshold
    max_iou, success = match_grasps(det, [1], gt, [1], mode="polygon")
    assert max_iou[0, 0] == pytest.approx(1.0) and success[0]


def test_gt_count_from_zero_padding_and_empty_sets():
    f = _fixture()
    np.testing.assert_array_equal(count_from_padding(f["gt"]), f["gt_count"])
    got = match_grasps(f["det"][:5], f["det_count"][:5], f["gt"][:5], None)
    np.testing.assert_array_equal(got[0], f["max_iou"][:5])
    max_iou, success = match_grasps(np.zeros((2, 1, 5)), None, np.zeros((2, 0, 4, 2)), 0)
    assert max_iou.shape == (2, 1) and not success.any()
    with pytest.raises(ValueError, match="det"):
        match_grasps(np.zeros((2, 5)), None, np.zeros((2, 1, 4, 2)), 1)
