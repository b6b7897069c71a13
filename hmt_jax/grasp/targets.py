"""Training targets: GR-ConvNet's ``GraspRectangles.draw`` and the network's four target maps.

Each ground-truth rectangle paints the centre third of itself (same centre, truncated to
integers like the reference's ``GraspRectangle.center``; same angle and jaw width; a third of
the gripper opening) with ``pos = 1``, ``angle = its angle``, ``width = its full opening``;
pixels are those of ``skimage.draw.polygon(..., shape)`` and later rectangles overwrite earlier
ones. The network learns ``[pos, cos 2a, sin 2a, width / 150]``, the width clipped to [0, 150]
first as one version of GR-ConvNet's ``grasp_data.py`` does (a later one divides by 112 at
224 px while still evaluating x150; docs/evaluation.md). The background angle is 0, so its cos
target is 1, as in the reference.

``quality="opening"`` (ours, a measured option, not a default): a grasp's pixels get ``pos = 1 - w``
instead of 1, ``w = clip(opening, 0, s) / s`` its width target, so the quality falls linearly
with the opening, to 0 at the gripper's maximum ``s``. With every strip at 1, a longer-trained
network fits the wide strips of wide objects best, the evaluator's smoothed peak then picks
them, and wide grasps have the least slack (the hand nearly fully open; under the rectangle
metric, whose jaw is half the opening, the least tolerance): perfect target maps score 94% of
the synthetic validation scenes with the reference's 1 and 100% with ``1 - w``, but networks
did not learn it within the embedded budget (docs/results.md, "Training levers").
"""

from __future__ import annotations

import numpy as np

from hmt_jax.config import QUALITY_TARGETS, WIDTH_SCALE
from hmt_jax.grasp.geometry import grasp_to_points, points_to_grasp
from hmt_jax.grasp.raster import (
    _convex_setup,
    _pixel_mask,
    _row_chunks,
    _take_setup,
    bbox_rows_cols,
    polygon_pixels_reference,
    row_spans,
)


def _as_sets(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim < 3 or points.shape[-2:] != (4, 2):
        raise ValueError(f"points must have shape (..., M, 4, 2), got {points.shape}")
    return points


def _prepare(points, count):
    points = _as_sets(points)
    lead = points.shape[:-3]
    m = points.shape[-3]
    pts = points.reshape((int(np.prod(lead)), m, 4, 2))  # (N, M, 4, 2)
    if count is None:
        count = np.full(lead, m)
    count = np.broadcast_to(np.asarray(count), lead).reshape(-1)  # (N,)
    if np.any(count < 0) or np.any(count > m):
        raise ValueError(f"count must lie in [0, {m}] (the padded M), got {count}")
    return lead, pts, count


def _compact(pts):
    """Rectangles (..., 4, 2) -> their centre thirds (..., 4, 2), angles and openings (...,)."""
    center, angle, length, width = points_to_grasp(pts)  # integer centre, as the reference
    return grasp_to_points(center, angle, length / 3, width), angle, length


def _label_map(pts, count, shape):
    """Index of the last rectangle covering each pixel: (N, M, 4, 2) -> (N, H, W) int64, -1 none."""
    n_img, m = pts.shape[:2]
    h, w = shape
    label = np.full(n_img * h * w, -1, dtype=np.int64)
    valid = np.arange(m)[None, :] < count[:, None]  # (N, M)
    img, rect = np.nonzero(valid)
    if img.size == 0:
        return label.reshape(n_img, h, w)
    compact, _, _ = _compact(pts[img, rect])  # (Q, 4, 2)
    r0, r1, c0, c1 = bbox_rows_cols(compact, shape)
    nrows = np.where((r1 >= r0) & (c1 >= c0), r1 - r0 + 1, 0).astype(np.int64)
    setup = _convex_setup(compact)
    flat_idx, flat_val = [], []
    for idx, rows in _row_chunks(r0, nrows):
        lo, hi, regular = row_spans(compact[idx], rows, w, _take_setup(setup, idx))
        lo, hi = lo[regular], hi[regular]  # (q, R)
        rows = rows[regular]
        q = idx[regular]
        run = np.maximum(hi - lo + 1, 0).astype(np.int64)  # pixels per (rect, row)
        total = int(run.sum())
        if total:
            run_f = run.reshape(-1)
            lo = np.where(run > 0, lo, 0.0)
            start = (img[q, None] * h + rows) * w + lo  # flat index of each run's first pixel
            first = np.repeat(np.cumsum(run_f) - run_f, run_f)
            flat_idx.append(
                np.repeat(start.reshape(-1).astype(np.int64), run_f) + np.arange(total) - first
            )
            flat_val.append(np.repeat(np.broadcast_to(rect[q, None], run.shape).reshape(-1), run_f))
        for p in idx[~regular]:  # non-convex centre thirds: pixel by pixel (rare)
            mask = _pixel_mask(compact[p], r0[p], r1[p], c0[p], c1[p])
            rr, cc = np.nonzero(mask)
            flat_idx.append((img[p] * h + rr + int(r0[p])) * w + cc + int(c0[p]))
            flat_val.append(np.full(rr.size, rect[p]))
    if flat_idx:
        # Later rectangles overwrite earlier ones: the largest index wins.
        np.maximum.at(label, np.concatenate(flat_idx), np.concatenate(flat_val))
    return label.reshape(n_img, h, w)


def _paint(points, count, shape, per_rect):
    """Maps from per-rectangle values: each pixel takes the value of its last rectangle.

    per_rect: list of (values (N, M) float64, background float) -> list of (..., H, W) float32.
    Values are looked up per rectangle, so any function of them (cos 2a, ...) equals the
    reference's per-pixel function of the drawn map exactly.
    """
    lead, pts, count = _prepare(points, count)
    h, w = (int(shape[0]), int(shape[1]))
    n_img, m = pts.shape[:2]
    label = _label_map(pts, count, (h, w))  # (N, H, W), -1 = background
    # One table for all images: entry 0 of each image's block is the background.
    key = label + 1 + (np.arange(n_img) * (m + 1))[:, None, None]
    out = []
    for values, background in per_rect:
        table = np.concatenate(
            [np.full((n_img, 1), background), np.asarray(values).reshape(n_img, m)], axis=1
        ).astype(np.float32)
        out.append(table.reshape(-1)[key].reshape(lead + (h, w)))
    return out


def draw_grasp_maps(points, count, shape):
    """The reference's ``GraspRectangles.draw(shape)``, batched.

    Args:
      points: (..., M, 4, 2) ground-truth rectangles ``(row, col)``, padded.
      count: (...,) number of real rectangles in each set (None: all M).
      shape: (H, W) of the maps.

    Returns:
      pos, angle, width: each (..., H, W) float32.
    """
    pts = _as_sets(points)
    _, angle, length, _ = points_to_grasp(pts)  # (..., M)
    pos, ang, wid = _paint(
        pts, count, shape, [(np.ones_like(angle), 0.0), (angle, 0.0), (length, 0.0)]
    )
    return pos, ang, wid


def draw_grasp_maps_reference(points, count, shape):
    """Plain twin of :func:`draw_grasp_maps`: one set and one rectangle at a time."""
    lead, pts, count = _prepare(points, count)
    h, w = (int(shape[0]), int(shape[1]))
    out = np.zeros((len(pts), 3, h, w))
    for i in range(len(pts)):
        for j in range(int(count[i])):
            rect = pts[i, j]
            compact, angle, length = _compact(rect)
            rr, cc = polygon_pixels_reference(compact, (h, w))
            out[i, 0, rr, cc] = 1.0
            out[i, 1, rr, cc] = angle
            out[i, 2, rr, cc] = length
    out = out.reshape(lead + (3, h, w)).astype(np.float32)
    return out[..., 0, :, :], out[..., 1, :, :], out[..., 2, :, :]


def _quality_values(width: np.ndarray, quality: str) -> np.ndarray:
    """Per-rectangle quality target from its width target ``w`` (..., M) in [0, 1]."""
    if quality not in QUALITY_TARGETS:
        raise ValueError(f"quality target {quality!r}: choose from {QUALITY_TARGETS}")
    return np.ones_like(width) if quality == "binary" else 1.0 - width


def training_targets(
    points, count, shape, width_scale: float = WIDTH_SCALE, quality: str = "binary"
) -> np.ndarray:
    """Network targets ``[pos, cos 2a, sin 2a, clip(width, 0, s) / s]``: (..., H, W, 4) float32.

    points (..., M, 4, 2), count (...,), shape (H, W), s = ``width_scale``: 150, the factor
    :func:`hmt_jax.grasp.decode_reference.post_process` multiplies the network's width by.
    The background has angle 0, hence cos 1 and sin 0, as in the reference. ``quality``:
    "binary" (the reference's ``pos = 1`` on grasp pixels) or "opening" (``pos = 1 - width``
    there; module docstring).
    """
    pts = _as_sets(points)
    _, angle, length, _ = points_to_grasp(pts)
    width = np.clip(length, 0.0, width_scale) / width_scale
    maps = _paint(
        pts,
        count,
        shape,
        [
            (_quality_values(width, quality), 0.0),
            (np.cos(2 * angle), 1.0),
            (np.sin(2 * angle), 0.0),
            (width, 0.0),
        ],
    )
    return np.stack(maps, axis=-1)


def training_targets_reference(
    points, count, shape, width_scale: float = WIDTH_SCALE, quality: str = "binary"
):
    """Plain twin of :func:`training_targets`: maps drawn one rectangle at a time, then the
    reference's per-pixel functions of them (on float64 angles, as the reference)."""
    _quality_values(np.zeros(0), quality)  # the same error for a bad name
    lead, pts, count = _prepare(points, count)
    h, w = (int(shape[0]), int(shape[1]))
    out = np.zeros((len(pts), h, w, 4), dtype=np.float32)
    for i in range(len(pts)):
        pos, ang, wid = np.zeros((h, w)), np.zeros((h, w)), np.zeros((h, w))
        for j in range(int(count[i])):
            compact, angle, length = _compact(pts[i, j])
            rr, cc = polygon_pixels_reference(compact, (h, w))
            pos[rr, cc], ang[rr, cc], wid[rr, cc] = 1.0, angle, length
        wid = np.clip(wid, 0.0, width_scale) / width_scale
        if quality == "opening":
            pos = np.where(pos > 0, 1.0 - wid, 0.0)
        out[i] = np.stack([pos, np.cos(2 * ang), np.sin(2 * ang), wid], axis=-1)
    return out.reshape(lead + (h, w, 4))
