"""Protocol geometry: the image warp equals the reference's rotate-then-crop, rectangles move
with the pixels, strong downscales do not alias, normalisation and channel order."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage.transform import rotate

from hmt_jax.data import transforms as T
from hmt_jax.grasp.geometry import grasp_to_points


def _rects(rng, n, h, w, scale=1.0, margin=80):
    """n random rectangles well inside an (h, w) image; ``scale`` multiplies their size."""
    m = margin * scale
    centre = np.stack([rng.uniform(m, h - m, n), rng.uniform(m, w - m, n)], -1)
    return grasp_to_points(
        centre,
        rng.uniform(-np.pi / 2, np.pi / 2, n),
        scale * rng.uniform(30, 60, n),
        scale * rng.uniform(10, 20, n),
    )


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_cornell_warp_equals_reference_rotate_then_crop(k):
    # GR-ConvNet's CornellDataset.get_rgb with zoom 1: skimage rotate about the ground-truth
    # centre (mode 'symmetric'), then crop 224 at the clamped top-left.
    rng = np.random.default_rng(k)
    img = rng.random((480, 640)).astype(np.float32)
    pts = _rects(rng, 5, 480, 640)
    c = T.gt_centre(pts).astype(int)
    top = max(0, min(c[0] - 112, 480 - 224))
    left = max(0, min(c[1] - 112, 640 - 224))
    ref = rotate(img, 90 * k, center=(c[1], c[0]), mode="symmetric", preserve_range=True, order=1)
    ref = ref[top : top + 224, left : left + 224]
    a = T.protocol_affine(T.PROTOCOLS["cornell"], img.shape, pts, rot_k=k)
    ours = T.warp(img, a, 224)
    # A quarter turn about an integer pixel maps pixel centres onto pixel centres: both are a
    # permutation of the input up to float rounding in the interpolation weights.
    np.testing.assert_allclose(ours, ref, atol=1e-5)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_cornell_points_equal_reference_rectangle_ops(k):
    # GraspRectangles.rotate(rot, center), offset((-top, -left)), at zoom 1, without the
    # reference's integer truncation.
    rng = np.random.default_rng(10 + k)
    pts = _rects(rng, 4, 480, 640)
    c = T.gt_centre(pts)
    top = max(0, min(int(c[0]) - 112, 480 - 224))
    left = max(0, min(int(c[1]) - 112, 640 - 224))
    ang = k * np.pi / 2
    rot = np.array([[np.cos(-ang), np.sin(-ang)], [-np.sin(-ang), np.cos(-ang)]])
    ref = (rot @ (pts - c).reshape(-1, 2).T).T.reshape(pts.shape) + c - [top, left]
    a = T.protocol_affine(T.PROTOCOLS["cornell"], (480, 640), pts, rot_k=k)
    np.testing.assert_allclose(T.transform_points(pts, a), ref, atol=1e-9)


def _mask(points, shape):
    m = np.zeros(shape, np.uint8)
    for p in points:
        cv2.fillPoly(m, [np.round(p[:, ::-1] * 16).astype(np.int32)], 1, shift=4)
    return m.astype(bool)


@pytest.mark.parametrize(
    "name, shape",
    [
        ("cornell", (480, 640)),
        ("jacquard", (1024, 1024)),
        ("ocid_grasp", (480, 640)),
        ("synthetic_grasp", (224, 224)),
    ],
)
def test_rectangles_move_with_the_pixels(name, shape):
    rng = np.random.default_rng(7)
    p = T.PROTOCOLS[name]
    # Sized to stay ~30 x 10 px or more in the 224 output of each protocol, and far enough
    # from the border that no reflected copy of a rectangle enters the output.
    if name == "cornell":
        pts = _rects(rng, 3, *shape, margin=200)
    else:
        pts = _rects(rng, 3, *shape, scale=min(shape) / 224)
    src = _mask(pts, shape).astype(np.float32)
    for k, z in [(0, 1.0), (1, 0.8), (2, 0.6), (3, 0.5)]:
        a = T.protocol_affine(p, shape, pts, k, z)
        warped = T.warp(src, a, 224) > 0.5
        drawn = _mask(T.transform_points(pts, a), (224, 224))
        iou = (warped & drawn).sum() / max((warped | drawn).sum(), 1)
        # Boundary pixels differ by resampling (and Jacquard's 4.6x downscale): IoU, not equality.
        assert iou > 0.85, (name, k, z, iou)


def test_zoom_keeps_the_central_fraction():
    pts = np.array([[[100.0, 80.0], [100.0, 140.0], [120.0, 140.0], [120.0, 80.0]]])
    a1 = T.protocol_affine(T.PROTOCOLS["synthetic_grasp"], (224, 224), pts, 0, 1.0)
    a2 = T.protocol_affine(T.PROTOCOLS["synthetic_grasp"], (224, 224), pts, 0, 0.5)
    np.testing.assert_allclose(a1, [[1, 0, 0], [0, 1, 0]], atol=1e-12)
    # Zoom 0.5 doubles distances from the centre (111.5, 111.5).
    q = T.transform_points(np.array([111.5 + 10, 111.5 - 4.0]), a2)
    np.testing.assert_allclose(q, [111.5 + 20, 111.5 - 8.0])


def test_jacquard_resize_does_not_alias():
    # A 1-pixel checkerboard averages to grey; point sampling would give a random pattern.
    img = (np.indices((1024, 1024)).sum(0) % 2).astype(np.float32)
    pts = np.array([[[500.0, 500.0], [500.0, 540.0], [520.0, 540.0], [520.0, 500.0]]])
    for z in (1.0, 0.5):
        a = T.protocol_affine(T.PROTOCOLS["jacquard"], img.shape, pts, 1, z)
        out = T.warp(img, a, 224)
        assert abs(out.mean() - 0.5) < 0.01 and out.std() < 0.05


def test_ocid_window_is_the_short_side_around_the_ground_truth():
    pts = np.array([[[200.0, 600.0], [200.0, 630.0], [210.0, 630.0], [210.0, 600.0]]])
    a = T.protocol_affine(T.PROTOCOLS["ocid_grasp"], (480, 640), pts)
    # Centre near the right edge: the 480 window is clamped to columns [160, 640).
    corners = T.transform_points(np.array([[0.0, 160.0], [479.0, 639.0]]), a)
    np.testing.assert_allclose(
        corners,
        [
            [-0.5 + 0.5 * 224 / 480, -0.5 + 0.5 * 224 / 480],
            [223.5 - 0.5 * 224 / 480, 223.5 - 0.5 * 224 / 480],
        ],
    )


def test_normalisation_and_channel_order():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.8, (224, 224)).astype(np.float32)
    depth[0, 0] = 5.0  # far outlier: clipped to 1 after the mean is removed
    x = T.network_input(rgb, depth, "rgbd")
    assert x.shape == (224, 224, 4) and x.dtype == np.float32
    np.testing.assert_allclose(x[..., 0], np.clip(depth - depth.mean(), -1, 1), atol=1e-6)
    assert x[0, 0, 0] == 1.0
    rgbn = rgb / 255.0
    np.testing.assert_allclose(x[..., 1:], rgbn - rgbn.mean(), atol=1e-6)
    np.testing.assert_array_equal(T.network_input(rgb, depth, "d"), x[..., :1])
    np.testing.assert_array_equal(T.network_input(rgb, depth, "rgb"), x[..., 1:])
    with pytest.raises(ValueError, match="modality 'rgbx'"):
        T.network_input(rgb, depth, "rgbx")


def test_example_without_rectangles_is_an_error():
    ex = {
        "rgb": np.zeros((8, 8, 3), np.uint8),
        "depth": np.ones((8, 8), np.float32),
        "grasps": np.zeros((0, 4, 2), np.float32),
        "image_id": b"x",
    }
    with pytest.raises(ValueError, match="b'x' has no grasp rectangle"):
        T.apply(ex, T.PROTOCOLS["jacquard"])
