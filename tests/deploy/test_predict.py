"""GraspPredictor: crop/resize done and undone, and grasp synthesis on known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.deploy.predictor import CameraModel, GraspPredictor, PixelGrasps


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
    # A centre beyond the image reads no pixel: no depth there, not some other region's.
    depth = np.full((200, 200), 0.8)
    for centre in ((-40, 100), (100, -40), (260, 100), (100, 260)):
        with pytest.raises(ValueError, match="no valid depth"):
            GraspPredictor.to_robot(_grasps([centre], [0.0], [10.0]), depth, cam)
    (edge,) = GraspPredictor.to_robot(_grasps([(-1, 100)], [0.0], [10.0]), depth, cam)
    assert edge.depth_m == pytest.approx(0.8)  # 1 px beyond: the window still holds rows 0-1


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


def _recording_predictor(modality):
    """A predictor over a stand-in network that records its input and finds no grasp."""
    seen = {}
    channels = {"d": 1, "rgb": 3, "rgbd": 4}[modality]

    def infer(x):
        seen["x"] = x
        q = np.zeros((1, 32, 32), np.float32)
        return {
            "grasps": np.full((1, 1, 5), np.nan, np.float32),
            "corners": np.zeros((1, 1, 4, 2), np.float32),
            **{"q": q, "angle": q, "width": q},
        }

    meta = {"image_size": 32, "in_channels": channels, "modality": modality, "num_grasps": 1}
    return GraspPredictor(infer, meta), seen


def test_depth_in_millimetres_is_refused_or_converted():
    pred, seen = _recording_predictor("d")
    depth = np.full((40, 40), 0.7, np.float32)
    depth[5:15, 10:20] = 0.65
    mm = np.round(depth * 1000).astype(np.uint16)  # a sensor's raw depth
    with pytest.raises(ValueError, match=r"depth is uint16: expected float metres; .*=0\.001"):
        pred.predict(depth=mm)
    with pytest.raises(ValueError, match=r"depth median is 700, expected metres \(0\.05-20\.0 m\)"):
        pred.predict(depth=mm.astype(np.float32))
    pred.predict(depth=depth)
    in_metres = seen["x"]
    pred.predict(depth=mm, depth_scale=0.001)  # stated units are converted
    np.testing.assert_allclose(seen["x"], in_metres, atol=1e-6)
    with pytest.raises(ValueError, match=r"depth must be \(H, W\) metres, got shape \(40, 40, 3\)"):
        pred.predict(depth=np.repeat(depth[..., None], 3, axis=-1))
    # to_robot checks the same: millimetres as metres put the grasp hundreds of metres away.
    cam, g = _camera_looking_down(), _grasps([(120, 140)], [0.0], [10.0])
    with pytest.raises(ValueError, match="depth median is 800, expected metres"):
        GraspPredictor.to_robot(g, np.full((200, 200), 800.0), cam)
    (a,) = GraspPredictor.to_robot(g, np.full((200, 200), 800, np.uint16), cam, depth_scale=1e-3)
    assert a.depth_m == pytest.approx(0.8) and a.opening_m == pytest.approx(10 * 0.8 / 500)


def test_rgb_dtype_range_and_shape_are_named():
    pred, _ = _recording_predictor("rgb")
    rgb01 = np.random.default_rng(0).uniform(0.0, 1.0, (40, 40, 3)).astype(np.float32)
    with pytest.raises(
        ValueError, match=r"rgb is float32 .*; expected uint8 .*: pass \(rgb \* 255"
    ):
        pred.predict(rgb=rgb01)
    with pytest.raises(ValueError, match=r"rgb is float64 with values in \[0, 255\]; expected"):
        pred.predict(rgb=np.linspace(0, 255, 40 * 40 * 3).reshape(40, 40, 3))
    for gray in (np.zeros((40, 40), np.uint8), np.zeros((40, 40, 1), np.uint8)):
        with pytest.raises(ValueError, match=r"must be \(H, W, 3\) uint8, got shape .*grayscale"):
            pred.predict(rgb=gray)
    pred.predict(rgb=(rgb01 * 255).round().astype(np.uint8))  # the conversion it suggests


def test_to_robot_refuses_a_bad_camera_and_depth_of_another_size():
    good = _camera_looking_down()
    # A zero focal length gave [nan, nan, nan] and an infinite opening; a NaN in the pose a
    # NaN coordinate; a scaled "rotation" (a pose in millimetres) positions off by 1000x.
    for kw, needle in (
        ({"fx": 0.0}, r"CameraModel fx=0.0: must be a positive focal length in px"),
        ({"fy": float("nan")}, r"CameraModel fy=nan: must be a positive"),
        ({"cx": float("inf")}, r"CameraModel cx=inf: must be finite"),
    ):
        with pytest.raises(ValueError, match=needle):
            CameraModel(**{"fx": 500.0, "fy": 500.0, "cx": 100.0, "cy": 100.0, **kw})
    nan_pose = good.cam_to_base.copy()
    nan_pose[0, 3] = np.nan
    with pytest.raises(ValueError, match="cam_to_base has 1 non-finite entries"):
        CameraModel(500.0, 500.0, 100.0, 100.0, nan_pose)
    with pytest.raises(ValueError, match=r"not a rigid transform .*\|R R\^T - I\| = 1e\+06"):
        CameraModel(500.0, 500.0, 100.0, 100.0, good.cam_to_base * 1000)
    with pytest.raises(ValueError, match=r"must be \(4, 4\), got \(3, 4\)"):
        CameraModel(500.0, 500.0, 100.0, 100.0, np.eye(4)[:3])
    # Grasps predicted on one image, depth of another size: read at the wrong pixel before.
    pred, _ = _recording_predictor("d")
    grasps = pred.predict(depth=np.full((200, 200), 0.8, np.float32))
    assert grasps.image_shape == (200, 200)
    g = _grasps([(120, 140)], [0.0], [10.0])
    g.image_shape = (200, 200)
    with pytest.raises(
        ValueError, match=r"depth is 100x100 px, the grasps were predicted on a 200x200"
    ):
        GraspPredictor.to_robot(g, np.full((100, 100), 0.8), good)
    # Intrinsics of another resolution.
    with pytest.raises(
        ValueError, match=r"principal point \(cx=100.0, cy=100.0\) lies outside the 80x60"
    ):
        GraspPredictor.to_robot(_grasps([(20, 20)], [0.0], [10.0]), np.full((60, 80), 0.8), good)
    (a,) = GraspPredictor.to_robot(g, np.full((200, 200), 0.8), good)
    assert np.isfinite(a.position).all()


def test_images_too_small_for_the_network_are_refused_naming_the_minimum():
    pred, seen = _recording_predictor("rgbd")  # a 32 px input: at least 16 px a side
    assert pred.min_side == 16
    for h, w in ((1, 1), (4, 4), (8, 1000), (15, 40)):
        with pytest.raises(ValueError, match=rf"image is {h}x{w} px: this model needs at least 16"):
            pred.predict(rgb=np.zeros((h, w, 3), np.uint8), depth=np.ones((h, w), np.float32))
    pred.predict(rgb=np.zeros((16, 40, 3), np.uint8), depth=np.ones((16, 40), np.float32))
    assert seen["x"].shape == (1, 32, 32, 4)
