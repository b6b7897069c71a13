"""Training targets: GraspRectangles.draw equality and the four network maps."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.grasp.geometry import grasp_to_points
from hmt_jax.grasp.targets import (
    draw_grasp_maps,
    draw_grasp_maps_reference,
    training_targets,
    training_targets_reference,
)
from hmt_jax.testing import FIXTURES


def _fixture():
    with np.load(FIXTURES / "grasp_draw.npz") as z:
        return z["gt"], z["gt_count"], z["maps"]


def test_draw_equals_reference_fixture_exactly():
    gt, count, maps = _fixture()
    got = draw_grasp_maps(gt, count, maps.shape[-2:])
    for k, name in enumerate(("pos", "angle", "width")):
        # Same pixels, and the same float64 values cast to float32: bit-identical.
        np.testing.assert_array_equal(got[k], maps[:, k], err_msg=name)
        assert got[k].dtype == np.float32


def _random_sets(rng, n, m, size, integer):
    center = rng.uniform(-10, size + 10, (n, m, 2))
    pts = grasp_to_points(
        center,
        rng.uniform(-np.pi, np.pi, (n, m)),
        rng.uniform(0, 60, (n, m)),
        rng.uniform(0, 30, (n, m)),
    )
    return np.rint(pts) if integer else pts


@pytest.mark.parametrize("integer", [True, False])
def test_draw_equals_plain_twin_on_border_crossing_rects(integer):
    # Rectangles that leave the image on every side exercise the shape clipping; float corners
    # (Jacquard) exercise the exact-crossing fallback.
    rng = np.random.default_rng(3 + integer)
    pts = _random_sets(rng, 6, 10, 40, integer)
    count = np.array([0, 1, 4, 10, 7, 10])
    fast = draw_grasp_maps(pts, count, (40, 48))
    ref = draw_grasp_maps_reference(pts, count, (40, 48))
    for a, b in zip(fast, ref, strict=True):
        np.testing.assert_array_equal(a, b)
    assert fast[0][0].sum() == 0 and fast[0][3].sum() > 0
    np.testing.assert_array_equal(
        training_targets(pts, count, (40, 48)), training_targets_reference(pts, count, (40, 48))
    )


def test_draw_against_skimage_oracle():
    skdraw = pytest.importorskip("skimage.draw")
    rng = np.random.default_rng(7)
    pts = _random_sets(rng, 1, 12, 32, False)[0]
    want = np.zeros((3, 32, 32))
    for r in pts:
        # The reference: centre third around the truncated-integer centre, shape-clipped.
        c = np.trunc(r.mean(0))
        dx, dy = r[1, 1] - r[0, 1], r[1, 0] - r[0, 0]
        ang = (np.arctan2(-dy, dx) + np.pi / 2) % np.pi - np.pi / 2
        length = np.hypot(dx, dy)
        width = np.hypot(*(r[2] - r[1]))
        q = grasp_to_points(c, ang, length / 3, width)
        rr, cc = skdraw.polygon(q[:, 0], q[:, 1], (32, 32))
        want[:, rr, cc] = np.array([1.0, ang, length])[:, None]
    got = draw_grasp_maps(pts, 12, (32, 32))
    for k in range(3):
        np.testing.assert_array_equal(got[k], want[k].astype(np.float32))


def test_training_targets_channels_and_batch_shape():
    gt, count, maps = _fixture()
    t = training_targets(gt[:4].reshape(2, 2, *gt.shape[1:]), count[:4].reshape(2, 2), (224, 224))
    assert t.shape == (2, 2, 224, 224, 4) and t.dtype == np.float32
    t = t.reshape(4, 224, 224, 4)
    ang = maps[:4, 1].astype(np.float64)
    np.testing.assert_array_equal(t[..., 0], maps[:4, 0])
    # cos/sin of the float32-rounded angle differ from ours (of the float64 angle) by <1 ulp
    # of the angle (~1e-7 rad), so 1e-6 absolute.
    np.testing.assert_allclose(t[..., 1], np.cos(2 * ang), atol=1e-6)
    np.testing.assert_allclose(t[..., 2], np.sin(2 * ang), atol=1e-6)
    np.testing.assert_allclose(t[..., 3], np.clip(maps[:4, 2], 0, 150) / 150, atol=1e-7)
    assert (t[..., 1][maps[:4, 0] == 0] == 1).all()  # background angle 0 -> cos 1


def test_empty_sets_and_bad_count():
    pos, ang, wid = draw_grasp_maps(np.zeros((2, 0, 4, 2)), 0, (8, 9))
    assert pos.shape == (2, 8, 9) and not pos.any()
    with pytest.raises(ValueError, match="count"):
        draw_grasp_maps(np.zeros((1, 2, 4, 2)), 3, (8, 8))
    with pytest.raises(ValueError, match=r"\(\.\.\., M, 4, 2\)"):
        draw_grasp_maps(np.zeros((2, 4, 3)), 1, (8, 8))


def test_opening_quality_target():
    # Overlapping rectangles of different openings: each pixel takes its last rectangle's
    # opening, and its quality is 1 - that opening / width_scale.
    gt, count, maps = _fixture()
    binary = training_targets(gt[:4], count[:4], (224, 224))
    t = training_targets(gt[:4], count[:4], (224, 224), quality="opening")
    np.testing.assert_array_equal(t[..., 1:], binary[..., 1:])
    on = binary[..., 0] == 1
    np.testing.assert_allclose(t[..., 0][on], 1 - binary[..., 3][on], atol=1e-7)
    assert (t[..., 0][~on] == 0).all() and (t[..., 0][on] > 0).all() and (t[..., 0][on] < 1).all()
    rng = np.random.default_rng(7)
    pts = _random_sets(rng, 4, 10, 40, False)
    count = np.array([0, 3, 10, 6])
    for scale in (150.0, 20.0):  # 20: openings above it clip, and their quality is 0
        fast = training_targets(pts, count, (40, 48), scale, quality="opening")
        ref = training_targets_reference(pts, count, (40, 48), scale, quality="opening")
        np.testing.assert_allclose(fast, ref, atol=1e-6)
    assert (fast[..., 0] == 0).mean() > (ref[..., 3] == 0).mean()  # clipped grasps draw 0
    for fn in (training_targets, training_targets_reference):
        with pytest.raises(ValueError, match="quality target 'gaussian'"):
            fn(pts, count, (40, 48), quality="gaussian")
