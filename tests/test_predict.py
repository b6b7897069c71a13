"""GraspPredictor: crop/resize done and undone, and grasp synthesis on known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.predict import CameraModel, GraspPredictor, PixelGrasps


def _rot_x(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _camera_looking_down():
    # Camera 1 m above the base origin's (0.5, 0) point, optical axis pointing down.
    T = np.eye(4)
    T[:3, :3] = _rot_x(np.pi)
    T[:3, 3] = [0.5, 0.0, 1.0]
    return CameraModel(fx=500.0, fy=500.0, cx=100.0, cy=100.0, cam_to_base=T)


def _grasps(center, angle, length):
    k = len(angle)
    return PixelGrasps(
        center=np.asarray(center, float),
        angle=np.asarray(angle, float),
        length=np.asarray(length, float),
        width=np.asarray(length, float) / 2,
        quality=np.ones(k),
        corners=np.zeros((k, 4, 2)),
        maps={},
    )


def test_to_robot_on_a_table_plane():
    cam = _camera_looking_down()
    depth = np.full((200, 200), 0.8)
    depth[119:122, 139:142] = np.nan  # holes at the grasp centre are ignored...
    depth[118, 138] = 0.0  # ...and so are zeros
    g = _grasps([(120, 140), (100, 100)], [0.0, np.pi / 4], [50.0, 50.0])
    a, b = GraspPredictor.to_robot(g, depth, cam, neighbourhood=5)
    # Pixel (row 120, col 140) at 0.8 m: camera (0.064, 0.032, 0.8) -> base (0.564, -0.032, 0.2).
    np.testing.assert_allclose(a.position, [0.564, -0.032, 0.2], atol=1e-12)
    assert a.depth_m == pytest.approx(0.8)
    assert a.yaw == pytest.approx(0.0)
    assert a.opening_m == pytest.approx(50 * 0.8 / 500)
    # The principal point maps straight down; a 45 degree image grasp (anti-clockwise, rows
    # down) becomes +45 degrees about base z after the camera's flip about x.
    np.testing.assert_allclose(b.position, [0.5, 0.0, 0.2], atol=1e-12)
    assert b.yaw == pytest.approx(np.pi / 4)


def test_to_robot_median_ignores_outliers_and_reports_missing_depth():
    cam = _camera_looking_down()
    depth = np.full((200, 200), 0.8)
    depth[120, 140] = 5.0  # one spike in the 5x5 window does not move the median
    (a,) = GraspPredictor.to_robot(_grasps([(120, 140)], [0.0], [10.0]), depth, cam)
    assert a.depth_m == pytest.approx(0.8)
    depth[115:126, 135:146] = np.nan
    with pytest.raises(ValueError, match=r"no valid depth .* \(120.0, 140.0\)"):
        GraspPredictor.to_robot(_grasps([(120, 140)], [0.0], [10.0]), depth, cam)


def test_predict_undoes_crop_and_resize():
    size = 32
    seen = {}

    def infer(x):
        seen["x"] = x
        grasps = np.full((1, 2, 5), np.nan, np.float32)
        grasps[0, 0] = [16, 8, 0.3, 10, 5]
        corners = np.zeros((1, 2, 4, 2), np.float32)
        corners[0, 0] = [[0, 0], [0, 32], [32, 32], [32, 0]]
        q = np.zeros((1, size, size), np.float32)
        q[0, 16, 8] = 0.9
        return {"grasps": grasps, "corners": corners, "q": q, "angle": q, "width": q}

    meta = {"image_size": size, "in_channels": 1, "modality": "d", "num_grasps": 2}
    pred = GraspPredictor(infer, meta)
    depth = np.full((100, 60), 0.7, np.float32)  # tall image: the crop is rows 20..80
    depth[0, 0] = np.nan  # outside the crop
    g = pred.predict(depth=depth)
    assert seen["x"].shape == (1, size, size, 1)
    assert np.all(np.isfinite(seen["x"]))
    assert len(g) == 1  # NaN rows dropped
    scale = 60 / size
    np.testing.assert_allclose(g.center[0], [20 + 16 * scale, 8 * scale], rtol=1e-6)
    assert g.length[0] == pytest.approx(10 * scale)
    assert g.angle[0] == pytest.approx(0.3)
    assert g.quality[0] == pytest.approx(0.9)
    np.testing.assert_allclose(g.corners[0, 2], [20 + 60, 60], rtol=1e-6)


def test_predict_rejects_wrong_input():
    meta = {"image_size": 32, "in_channels": 4, "modality": "rgbd", "num_grasps": 1}
    pred = GraspPredictor(lambda x: None, meta)
    with pytest.raises(ValueError, match="'rgbd' input: pass \\['depth'\\]"):
        pred.predict(rgb=np.zeros((40, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="depth is \\(30, 40\\), expected \\(40, 40\\)"):
        pred.predict(rgb=np.zeros((40, 40, 3), np.uint8), depth=np.ones((30, 40)))
    with pytest.raises(ValueError, match="no valid pixel"):
        pred.predict(rgb=np.zeros((40, 40, 3), np.uint8), depth=np.zeros((40, 40)))
