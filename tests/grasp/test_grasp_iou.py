"""Rasterisation and rectangle IoU: reference-exact raster mode, geometric polygon mode."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.grasp.geometry import grasp_to_points
from hmt_jax.grasp.iou import polygon_iou_exact, rect_iou, rect_iou_reference
from hmt_jax.grasp.raster import (
    polygon_areas,
    polygon_areas_reference,
    polygon_intersections,
    polygon_intersections_reference,
    polygon_pixels_reference,
)
from hmt_jax.testing import FIXTURES


def _pairs():
    with np.load(FIXTURES / "grasp_iou_pairs.npz") as z:
        return z["pred"], z["gt"], z["iou"]


def test_raster_iou_equals_reference_on_every_fixture_pair():
    pred, gt, want = _pairs()
    got = rect_iou(pred, gt)
    np.testing.assert_array_equal(got, want)  # exact: pixel counts and the same division
    assert (want > 0).mean() > 0.2  # the fixture exercises real overlaps, not only the gate


def test_plain_twin_equals_fast_path_on_fixture_sample():
    pred, gt, want = _pairs()
    sel = slice(0, 300)
    np.testing.assert_array_equal(rect_iou_reference(pred[sel], gt[sel]), want[sel])


def _hard_polygons(rng, n):
    """Quads that stress the rasteriser: integer corners on lattice points, edges through
    pixel centres, negative coordinates, degenerate and self-crossing quads, float rectangles."""
    out = []
    for i in range(n):
        kind = i % 6
        if kind == 0:  # arbitrary integer quads (often non-convex or self-crossing)
            p = rng.integers(-4, 30, (4, 2)).astype(float)
        elif kind == 1:  # arbitrary float quads
            p = rng.uniform(-4, 30, (4, 2))
        elif kind in (2, 3):  # float rectangles as Grasp.as_gr makes them
            p = grasp_to_points(
                rng.uniform(-3, 30, 2),
                rng.uniform(-np.pi, np.pi),
                rng.uniform(0, 30),
                rng.uniform(0, 12),
            )
            if kind == 3:
                p = np.rint(p)  # Cornell-style integer corners
        elif kind == 4:  # axis-aligned and 45-degree integer rectangles (crossings on lattice)
            c = rng.integers(0, 25, 2).astype(float)
            a = rng.choice([0.0, np.pi / 2, np.pi / 4, -np.pi / 4])
            p = np.rint(grasp_to_points(c, a, rng.integers(0, 20), rng.integers(0, 10)))
        else:  # degenerate: repeated vertices, zero width, lines
            p = np.repeat(rng.integers(0, 20, (2, 2)).astype(float), 2, axis=0)
            p = p[rng.permutation(4)] if rng.random() < 0.5 else p
        out.append(p)
    return np.array(out)


def test_areas_and_pixels_match_skimage_polygon():
    skdraw = pytest.importorskip("skimage.draw")
    rng = np.random.default_rng(0)
    polys = _hard_polygons(rng, 1200)
    want = np.array([len(skdraw.polygon(p[:, 0], p[:, 1])[0]) for p in polys])
    np.testing.assert_array_equal(polygon_areas(polys), want)
    shape = (17, 23)  # clipped at an image edge, as the training targets are
    want = np.array([len(skdraw.polygon(p[:, 0], p[:, 1], shape)[0]) for p in polys])
    np.testing.assert_array_equal(polygon_areas(polys, shape), want)
    for p in polys[:300]:
        rr, cc = skdraw.polygon(p[:, 0], p[:, 1])
        r2, c2 = polygon_pixels_reference(p)
        np.testing.assert_array_equal(rr, r2)
        np.testing.assert_array_equal(cc, c2)


def test_intersections_match_skimage_pixel_sets():
    skdraw = pytest.importorskip("skimage.draw")
    rng = np.random.default_rng(1)
    a = _hard_polygons(rng, 900)
    b = _hard_polygons(rng, 900)[rng.permutation(900)]
    want = []
    for p, q in zip(a, b, strict=True):
        s1 = set(zip(*skdraw.polygon(p[:, 0], p[:, 1]), strict=True))
        s2 = set(zip(*skdraw.polygon(q[:, 0], q[:, 1]), strict=True))
        want.append(len(s1 & s2))
    np.testing.assert_array_equal(polygon_intersections(a, b), want)
    np.testing.assert_array_equal(polygon_intersections_reference(a[:200], b[:200]), want[:200])
    np.testing.assert_array_equal(polygon_areas_reference(a[:200]), polygon_areas(a[:200]))


def test_raster_iou_matches_twin_on_hard_cases_and_broadcasts():
    rng = np.random.default_rng(2)
    a = _hard_polygons(rng, 240).reshape(4, 60, 4, 2)
    b = _hard_polygons(rng, 60)
    got = rect_iou(a[:, :, None], b[None, None])  # (4, 60, 60)
    assert got.shape == (4, 60, 60)
    sel = (slice(None), slice(0, 12))
    want = rect_iou_reference(a[sel][:, :, None], b[None, None])
    np.testing.assert_array_equal(got[sel], want)
    assert np.count_nonzero(want) > 20


def test_gate_and_edge_cases():
    sq = grasp_to_points([20.0, 20.0], 0.0, 10.0, 10.0)
    assert rect_iou(sq, sq) == 1.0
    # Same rectangle rotated 31 degrees: fails the 30 degree gate; 29 degrees passes.
    assert rect_iou(grasp_to_points([20.0, 20.0], np.radians(31), 10.0, 10.0), sq) == 0.0
    assert rect_iou(grasp_to_points([20.0, 20.0], np.radians(29), 10.0, 10.0), sq) > 0.5
    # A rectangle entirely at negative coordinates has no pixel: IoU 0, as the reference.
    neg = grasp_to_points([-20.0, -20.0], 0.0, 10.0, 10.0)
    assert rect_iou(neg, neg) == 0.0
    # NaN rectangles (missing detections) give 0 rather than an exception.
    assert rect_iou(np.full((4, 2), np.nan), sq) == 0.0
    with pytest.raises(ValueError, match="mode"):
        rect_iou(sq, sq, mode="pixels")
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 2\)"):
        rect_iou(np.zeros((3, 2)), sq)


def test_polygon_iou_known_areas():
    # Two axis-aligned 10x10 squares offset by 5 columns: inter 50, union 150.
    a = grasp_to_points([10.0, 10.0], 0.0, 10.0, 10.0)
    b = grasp_to_points([10.0, 15.0], 0.0, 10.0, 10.0)
    assert rect_iou(a, b, mode="polygon") == pytest.approx(1 / 3, rel=1e-12)
    # A square and itself rotated 45 degrees (past the gate, so no gate here): the
    # intersection is a regular octagon with inradius 5, area 8 * 25 * tan(pi/8).
    r = grasp_to_points([10.0, 10.0], np.pi / 4, 10.0, 10.0)
    octagon = 200 * np.tan(np.pi / 8)
    got = polygon_iou_exact(a[None], r[None])[0]
    assert got == pytest.approx(octagon / (200 - octagon), rel=1e-12)
    assert rect_iou(a, r, mode="polygon") == 0.0  # the 30 degree gate applies in both modes
    # Orientation (clockwise or not) does not matter; disjoint rectangles give 0.
    assert polygon_iou_exact(a[None, ::-1], b[None])[0] == pytest.approx(1 / 3, rel=1e-12)
    far = grasp_to_points([100.0, 100.0], 0.0, 10.0, 10.0)
    assert rect_iou(a, far, mode="polygon") == 0.0


def test_polygon_iou_agrees_with_fine_raster():
    # Geometric truth vs a 1/16-pixel sampling of the same rectangles: within sampling error.
    rng = np.random.default_rng(4)
    c = rng.uniform(8, 12, (40, 2))
    a = grasp_to_points(c, rng.uniform(-0.4, 0.4, 40), rng.uniform(4, 10, 40), [4.0] * 40)
    b = grasp_to_points(c + rng.uniform(-2, 2, (40, 2)), rng.uniform(-0.4, 0.4, 40),
                        rng.uniform(4, 10, 40), [4.0] * 40)  # fmt: skip
    got = polygon_iou_exact(a, b)
    g = (np.arange(0, 24 * 16) + 0.5) / 16
    rr, cc = np.meshgrid(g, g, indexing="ij")

    def inside(p):  # convex: same side of all four edges
        s = [
            (p[(k + 1) % 4, 1] - p[k, 1]) * (rr - p[k, 0]) - (p[(k + 1) % 4, 0] - p[k, 0])
            * (cc - p[k, 1])
            for k in range(4)
        ]  # fmt: skip
        return np.all(np.array(s) >= 0, 0) | np.all(np.array(s) <= 0, 0)

    for i in range(40):
        ia, ib = inside(a[i]), inside(b[i])
        approx = (ia & ib).sum() / (ia | ib).sum()
        assert got[i] == pytest.approx(approx, abs=0.02)
