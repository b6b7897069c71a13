"""Rectangle IoU for many pairs at once: reference-exact ``raster`` and exact-area ``polygon``.

``raster`` is the IoU of GR-ConvNet's ``GraspRectangle.iou`` (skumra/robotic-grasping@183c6f6):
zero when the grasp angles differ by more than ``angle_threshold`` (30 degrees) modulo pi,
otherwise the pixel IoU of the two rectangles rasterised by ``skimage.draw.polygon`` on a canvas
big enough for both (nothing is clipped except negative pixels, which skimage never draws), and
zero when either rectangle has no pixel. It is what published Cornell/Jacquard accuracies use.

``polygon`` is the geometric IoU of the two convex quadrilaterals (Sutherland-Hodgman
clipping and the shoelace formula) behind the same angle gate: the truth that ``raster``
approximates. docs/evaluation.md says how far apart the two are on the fixtures.
"""

from __future__ import annotations

import numpy as np

from hmt_jax.config import ANGLE_THRESHOLD
from hmt_jax.grasp.geometry import angle_gate
from hmt_jax.grasp.raster import (
    _convex_setup,
    _take_setup,
    bbox_rows_cols,
    polygon_areas,
    polygon_intersections,
    polygon_pixels_reference,
)

MODES = ("raster", "polygon")


def rect_iou(
    pred_points, gt_points, mode: str = "raster", angle_threshold: float = ANGLE_THRESHOLD
):
    """IoU of rectangle pairs.

    Args:
      pred_points: (..., 4, 2) corner points ``(row, col)`` (the reference's ``self``).
      gt_points: (..., 4, 2), broadcasting against ``pred_points``.
      mode: "raster" (reference-exact pixel IoU) or "polygon" (exact area IoU).
      angle_threshold: the gate, radians.

    Returns:
      (...,) float64 IoU over the broadcast leading shape.
    """
    return rect_iou_where(pred_points, gt_points, mode, angle_threshold, None)


def rect_iou_where(pred_points, gt_points, mode, angle_threshold, valid):
    """rect_iou restricted to pairs where ``valid`` (broadcast shape, or None) is True."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    a = np.asarray(pred_points, dtype=np.float64)
    b = np.asarray(gt_points, dtype=np.float64)
    for name, x in (("pred_points", a), ("gt_points", b)):
        if x.ndim < 2 or x.shape[-2:] != (4, 2):
            raise ValueError(f"{name} must have shape (..., 4, 2), got {x.shape}")
    lead = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    if lead == ():  # one pair: compute it as a batch of one
        v = None if valid is None else np.reshape(valid, (1,))
        return rect_iou_where(a[None], b[None], mode, angle_threshold, v)[0]
    cand = angle_gate(a, b, angle_threshold)  # (lead)
    if valid is not None:
        cand = cand & valid
    cand = np.broadcast_to(cand, lead)
    iou = np.zeros(lead, dtype=np.float64)
    if mode == "raster":
        # Integer scan boxes must overlap for any common pixel: a cheap filter before areas.
        ar0, ar1, ac0, ac1 = bbox_rows_cols(a)
        br0, br1, bc0, bc1 = bbox_rows_cols(b)
        cand = cand & (np.maximum(ar0, br0) <= np.minimum(ar1, br1))
        cand &= np.maximum(ac0, bc0) <= np.minimum(ac1, bc1)
        # Areas once per rectangle that takes part in some pair (not once per pair): a
        # ground-truth set is shared by K detections and a detection by M rectangles.
        ua, area_a, ia_map = _unique_operand(a, _needed(cand, a.shape[:-2]))
        ub, area_b, ib_map = _unique_operand(b, _needed(cand, b.shape[:-2]))
        cand &= (area_a > 0) & (area_b > 0)
        idx = np.nonzero(cand)
        if idx[0].size:
            ia = np.broadcast_to(ia_map, lead)[idx]  # which needed rectangle each pair uses
            ib = np.broadcast_to(ib_map, lead)[idx]
            inter = polygon_intersections(
                ua["points"][ia], ub["points"][ib],
                _take_setup(ua["setup"], ia), _take_setup(ub["setup"], ib),
            )  # fmt: skip
            union = np.broadcast_to(area_a, lead)[idx] + np.broadcast_to(area_b, lead)[idx] - inter
            iou[idx] = inter / union
        return iou
    idx = np.nonzero(cand)
    if idx[0].size:
        pa = np.broadcast_to(a, lead + (4, 2))[idx]
        pb = np.broadcast_to(b, lead + (4, 2))[idx]
        iou[idx] = polygon_iou_exact(pa, pb)
    return iou


def _needed(cand, shape):
    """Which entries of an operand of shape ``shape`` (broadcast to cand's) appear in a pair."""
    pad = (1,) * (cand.ndim - len(shape)) + tuple(shape)
    axes = tuple(i for i, (s, c) in enumerate(zip(pad, cand.shape, strict=True)) if s != c)
    return cand.any(axis=axes, keepdims=True).reshape(shape) if axes else cand.reshape(shape)


def _unique_operand(points, needed):
    """The needed rectangles of one operand, their setup, areas and an index map.

    points (..., 4, 2), needed (...,) -> (dict(points (Q, 4, 2), setup), area (...,) zero where
    not needed, map (...,) int64 into the Q needed rectangles).
    """
    sel = points[needed]  # (Q, 4, 2)
    setup = _convex_setup(sel)
    area = np.zeros(points.shape[:-2], dtype=np.int64)
    area[needed] = polygon_areas(sel, setup=setup)
    index = np.zeros(points.shape[:-2], dtype=np.int64)
    index[needed] = np.arange(len(sel))
    return {"points": sel, "setup": setup}, area, index


def rect_iou_reference(pred_points, gt_points, mode="raster", angle_threshold=ANGLE_THRESHOLD):
    """Plain per-pair twin of :func:`rect_iou` (the reference's algorithm, one pair at a time)."""
    a = np.asarray(pred_points, dtype=np.float64)
    b = np.asarray(gt_points, dtype=np.float64)
    lead = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = np.broadcast_to(a, lead + (4, 2)).reshape(-1, 4, 2)
    b = np.broadcast_to(b, lead + (4, 2)).reshape(-1, 4, 2)
    out = np.zeros(a.shape[0])
    for i in range(a.shape[0]):
        if not angle_gate(a[i], b[i], angle_threshold):
            continue
        if mode == "polygon":
            out[i] = polygon_iou_exact(a[i : i + 1], b[i : i + 1])[0]
            continue
        rr1, cc1 = polygon_pixels_reference(a[i])
        rr2, cc2 = polygon_pixels_reference(b[i])
        if rr1.size == 0 or rr2.size == 0:
            continue
        canvas = np.zeros((max(rr1.max(), rr2.max()) + 1, max(cc1.max(), cc2.max()) + 1))
        canvas[rr1, cc1] += 1
        canvas[rr2, cc2] += 1
        out[i] = np.sum(canvas == 2) / np.sum(canvas > 0)
    return out.reshape(lead)


# ---------------------------------------------------------------------------------------------
# Exact polygon IoU


def shoelace_area(poly, count=None) -> np.ndarray:
    """Signed shoelace area of polygons in (row, col) coordinates.

    poly (P, V, 2), count (P,) valid vertices (None: all V) -> (P,) float64. Positive when
    the vertices turn from the row axis toward the column axis; callers use only |area| and
    the sign's consistency.
    """
    poly = np.asarray(poly, dtype=np.float64)
    nv = poly.shape[1]
    if count is None:
        count = np.full(poly.shape[0], nv)
    i = np.arange(nv)
    nxt = np.where(i[None] + 1 < count[:, None], i[None] + 1, 0)  # (P, V)
    q = np.take_along_axis(poly, nxt[..., None], axis=1)
    cross = poly[..., 0] * q[..., 1] - poly[..., 1] * q[..., 0]
    cross = np.where(i[None] < count[:, None], cross, 0.0)
    return 0.5 * cross.sum(-1)


def _clip_halfplane(poly, count, e0, e1):
    """Keeps the part of convex polygons left of directed lines e0->e1 (cross >= 0).

    poly (P, V, 2), count (P,), e0/e1 (P, 2) -> (P, V + 1, 2) polygon, (P,) count.
    """
    p, nv, _ = poly.shape
    i = np.arange(nv)
    live = i[None] < count[:, None]  # (P, V)
    nxt = np.where(i[None] + 1 < count[:, None], i[None] + 1, 0)
    q = np.take_along_axis(poly, nxt[..., None], axis=1)  # next vertex (P, V, 2)
    d = e1 - e0  # (P, 2)

    def side(pt):
        return d[:, None, 0] * (pt[..., 1] - e0[:, None, 1]) - d[:, None, 1] * (
            pt[..., 0] - e0[:, None, 0]
        )

    s_cur = side(poly)  # (P, V)
    s_nxt = side(q)
    inside_cur = s_cur >= 0
    inside_nxt = s_nxt >= 0
    crosses = live & (inside_cur != inside_nxt)
    with np.errstate(invalid="ignore", divide="ignore"):
        tt = s_cur / (s_cur - s_nxt)
    cross_pt = poly + np.where(crosses, tt, 0.0)[..., None] * (q - poly)
    # Each vertex emits itself (if inside) then the crossing (if its edge leaves/enters).
    cand = np.stack([poly, cross_pt], axis=2).reshape(p, 2 * nv, 2)
    keep = np.stack([live & inside_cur, crosses], axis=2).reshape(p, 2 * nv)
    order = np.argsort(~keep, axis=1, kind="stable")[:, : nv + 1]
    out = np.take_along_axis(cand, order[..., None], axis=1)
    return out, keep.sum(1)


def polygon_iou_exact(a, b) -> np.ndarray:
    """Exact area IoU of convex quadrilaterals (no gate): a, b (P, 4, 2) -> (P,) float64.

    ``a`` is clipped by the four edges of ``b`` (Sutherland-Hodgman). Both are taken as
    convex; a self-crossing quadrilateral (rounded corners of a rectangle thinner than a
    pixel) gives the area of its convex clip, which for such slivers is ~0 either way.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    p = a.shape[0]
    area_a = np.abs(shoelace_area(a))
    sb = shoelace_area(b)
    area_b = np.abs(sb)
    # Clip against b traversed so that its interior is on the cross >= 0 side.
    b = np.where((sb < 0)[:, None, None], b[:, ::-1], b)
    poly = a
    count = np.full(p, 4)
    for k in range(4):
        poly, count = _clip_halfplane(poly, count, b[:, k], b[:, (k + 1) % 4])
        poly = poly[:, :8]  # a quad clipped by 4 half-planes keeps at most 8 vertices
        count = np.minimum(count, 8)
    inter = np.abs(shoelace_area(poly, count))
    union = area_a + area_b - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return np.where(np.isfinite(iou), iou, 0.0)
