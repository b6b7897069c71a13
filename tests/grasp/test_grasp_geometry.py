"""Grasp <-> rectangle conversions in the reference's conventions."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.grasp.geometry import (
    angle_gate,
    grasp_to_points,
    points_to_grasp,
    rect_angle,
)


def _as_gr(center, angle, length, width):
    """The reference's Grasp.as_gr, scalar by scalar, written out as its formulas read."""
    xo, yo = np.cos(angle), np.sin(angle)
    y1, x1 = center[0] + length / 2 * yo, center[1] - length / 2 * xo
    y2, x2 = center[0] - length / 2 * yo, center[1] + length / 2 * xo
    return np.array(
        [
            [y1 - width / 2 * xo, x1 - width / 2 * yo],
            [y2 - width / 2 * xo, x2 - width / 2 * yo],
            [y2 + width / 2 * xo, x2 + width / 2 * yo],
            [y1 + width / 2 * xo, x1 + width / 2 * yo],
        ]
    )


def test_grasp_to_points_is_bit_identical_to_as_gr_and_batches():
    rng = np.random.default_rng(0)
    c = rng.uniform(0, 300, (3, 5, 2))
    a, l, w = rng.uniform(-2, 2, (3, 5)), rng.uniform(0, 80, (3, 5)), rng.uniform(0, 40, (3, 5))
    pts = grasp_to_points(c, a, l, w)
    assert pts.shape == (3, 5, 4, 2)
    for idx in np.ndindex(3, 5):
        np.testing.assert_array_equal(pts[idx], _as_gr(c[idx], a[idx], l[idx], w[idx]))


def test_round_trip_and_conventions():
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 300, (50, 2))
    a = rng.uniform(-np.pi / 2, np.pi / 2, 50)
    l, w = rng.uniform(1, 80, 50), rng.uniform(1, 40, 50)
    center, angle, length, width = points_to_grasp(
        grasp_to_points(c, a, l, w), integer_center=False
    )
    np.testing.assert_allclose(center, c, atol=1e-9)
    np.testing.assert_allclose(angle, a, atol=1e-12)
    np.testing.assert_allclose(length, l, rtol=1e-12)
    np.testing.assert_allclose(width, w, rtol=1e-12)
    # Angles are folded into [-pi/2, pi/2): a grasp and its 180-degree turn are the same.
    assert np.all(rect_angle(grasp_to_points(c, a + np.pi, l, w)) < np.pi / 2)
    np.testing.assert_allclose(rect_angle(grasp_to_points(c, a + np.pi, l, w)), a, atol=1e-9)
    # Positive angle = anti-clockwise in the image: p0 -> p1 goes up (row decreases).
    p = grasp_to_points([50.0, 50.0], 0.3, 20.0, 4.0)
    assert p[1, 0] < p[0, 0] and p[1, 1] > p[0, 1]


def test_integer_center_truncates_toward_zero_like_astype_int():
    pts = np.array([[[-1.0, 2.0], [-2.0, 3.0], [-2.0, 5.0], [-1.0, 4.0]]])  # mean (-1.5, 3.5)
    center = points_to_grasp(pts)[0]
    np.testing.assert_array_equal(center, [[-1.0, 3.0]])


def test_angle_gate_wraps_modulo_pi():
    p = grasp_to_points([10.0, 10.0], np.radians(85), 10.0, 5.0)
    q = grasp_to_points([10.0, 10.0], np.radians(-85), 10.0, 5.0)  # 10 degrees apart mod 180
    assert angle_gate(p, q)
    assert not angle_gate(p, grasp_to_points([10.0, 10.0], np.radians(40), 10.0, 5.0))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 2\)"):
        points_to_grasp(np.zeros((3, 2)))
