"""Pixel rasterisation of polygons exactly as ``skimage.draw.polygon`` does it, without skimage.

skimage (0.26) tests every integer pixel ``(r, c)`` of the polygon's bounding box (rows
``max(0, floor(min r)) .. ceil(max r)``, likewise columns, cut to ``shape - 1`` when a shape is
given) with a crossing-number test (O'Rourke, ``skimage/_shared/geometry.pyx``) and keeps the
pixels that are inside, on an edge, or within 1e-12 of a vertex. Negative pixels are never
produced.

Two implementations of that rule live here:

- :func:`point_in_polygon` / :func:`polygon_pixels_reference`: the test itself, pixel by pixel
  (vectorised over pixels). It is the plain twin and the fallback.
- :func:`row_spans`: the fast path. For a row ``y`` the crossing test of one edge is the sign
  of ``t(x) = ((X0 - x) y1 - (X1 - x) y0) / (y1 - y0)``, which is ``X_cross - x`` up to rounding;
  its sign is exact for every integer ``x`` at least half a pixel from the crossing, so only
  the integer nearest the crossing needs the literal float expression. A row of a convex
  polygon is then one run of columns ``[lo, hi]``, from which areas and intersections are
  sums of run lengths. Rows whose pixel set is not a single run (non-convex or self-crossing
  quadrilaterals, isolated vertex pixels) mark their polygon ``irregular``; callers send
  those to the pixel-by-pixel path, so the result is exact either way.
"""

from __future__ import annotations

import numpy as np

VERTEX_EPS = 1e-12  # skimage's vertex tolerance in point_in_polygon


def point_in_polygon(points, r, c) -> np.ndarray:
    """skimage's ``point_in_polygon != OUTSIDE`` for integer pixels.

    Args:
      points: (..., V, 2) polygon vertices ``(row, col)``, float64.
      r, c: pixel row/col coordinates broadcasting against ``points[..., 0, 0]``.

    Returns:
      bool array of the broadcast shape: inside, on an edge or at a vertex.
    """
    points = np.asarray(points, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    yp = points[..., 0]  # (..., V)
    xp = points[..., 1]
    nv = points.shape[-2]
    x1 = xp[..., nv - 1] - c
    y1 = yp[..., nv - 1] - r
    r_cross = np.zeros(np.broadcast_shapes(x1.shape, y1.shape), dtype=np.int64)
    l_cross = np.zeros_like(r_cross)
    vertex = np.zeros(r_cross.shape, dtype=bool)
    eps = VERTEX_EPS
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(nv):
            x0 = xp[..., i] - c
            y0 = yp[..., i] - r
            vertex |= (-eps < x0) & (x0 < eps) & (-eps < y0) & (y0 < eps)
            t = (x0 * y1 - x1 * y0) / (y1 - y0)
            r_cross += ((y0 > 0) != (y1 > 0)) & (t > 0)
            l_cross += ((y0 < 0) != (y1 < 0)) & (t < 0)
            x1, y1 = x0, y0
    return vertex | ((r_cross & 1) == 1) | ((l_cross & 1) == 1)


def bbox_rows_cols(points, shape=None):
    """skimage's scan box: points (..., V, 2) -> r0, r1, c0, c1 (...,) float64, inclusive.

    Empty boxes (``r0 > r1``) come out for NaN polygons and polygons outside ``shape``.
    """
    points = np.asarray(points, dtype=np.float64)
    lo = points[..., 0, :]  # (..., 2) running (row, col) minimum over vertices
    hi = points[..., 0, :]
    for i in range(1, points.shape[-2]):  # elementwise: faster than a reduce over 4
        lo = np.minimum(lo, points[..., i, :])
        hi = np.maximum(hi, points[..., i, :])
    with np.errstate(invalid="ignore"):
        r0 = np.maximum(0.0, np.floor(lo[..., 0]))
        r1 = np.ceil(hi[..., 0])
        c0 = np.maximum(0.0, np.floor(lo[..., 1]))
        c1 = np.ceil(hi[..., 1])
    if shape is not None:
        r1 = np.minimum(r1, shape[0] - 1)
        c1 = np.minimum(c1, shape[1] - 1)
    bad = ~(np.isfinite(r0) & np.isfinite(r1) & np.isfinite(c0) & np.isfinite(c1))
    r0, r1 = np.where(bad, 0.0, r0), np.where(bad, -1.0, r1)
    c0, c1 = np.where(bad, 0.0, c0), np.where(bad, -1.0, c1)
    return r0, r1, c0, c1


def polygon_pixels_reference(points, shape=None) -> tuple[np.ndarray, np.ndarray]:
    """Plain twin of ``skimage.draw.polygon(points[:, 0], points[:, 1], shape)``.

    points (V, 2) ``(row, col)`` -> (rr, cc) int64 pixel coordinates in row-major order.
    """
    points = np.asarray(points, dtype=np.float64)
    r0, r1, c0, c1 = (float(v) for v in bbox_rows_cols(points, shape))
    if r1 < r0 or c1 < c0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rows = np.arange(r0, r1 + 1)  # (R,)
    cols = np.arange(c0, c1 + 1)  # (C,)
    inside = point_in_polygon(points, rows[:, None], cols[None, :])  # (R, C)
    rr, cc = np.nonzero(inside)
    return (rr + int(r0)).astype(np.int64), (cc + int(c0)).astype(np.int64)


def _include_vertices(X, y0, lo, hi, irregular):
    """Pixels within ``VERTEX_EPS`` of a vertex are in regardless of the crossing count: the
    runs ``lo, hi`` (P, R) widened to each such vertex column (``X``: (V, P, 1) vertex columns,
    ``y0``: (V, P, R) vertex rows minus the rows), and ``irregular`` where a vertex lies
    apart from its row's run. -> (lo, hi, irregular)."""
    eps = VERTEX_EPS
    vx = np.rint(X)  # (V, P, 1)
    dx = X - vx
    on_col = (-eps < dx) & (dx < eps)
    if not on_col.any():
        return lo, hi, irregular
    on_vertex = on_col & (-eps < y0) & (y0 < eps)  # (V, P, R)
    for i in range(X.shape[0]):
        sel = on_vertex[i]
        if not sel.any():
            continue
        v = np.broadcast_to(vx[i], sel.shape)
        empty = lo > hi
        near = (v >= lo - 1) & (v <= hi + 1)
        irregular = irregular | (sel & ~empty & ~near)
        upd = sel & (empty | near)
        lo = np.where(upd, np.minimum(lo, v), lo)
        hi = np.where(upd, np.maximum(hi, v), hi)
    return lo, hi, irregular


def row_spans_literal(points, rows, width: int | None = None):
    """Columns ``[lo, hi]`` of each polygon's pixels on given rows, by skimage's crossing rule.

    The general (any simple or self-crossing polygon) but slower twin of :func:`row_spans`.

    Args:
      points: (P, V, 2) float64 vertices ``(row, col)``.
      rows: (P, R) integer-valued float64 rows; negative rows (padding) give empty runs.
      width: image width to cut columns at (skimage's ``shape[1]``), or None.

    Returns:
      lo, hi: (P, R) float64 inclusive column runs (``lo > hi`` when empty; ``hi - lo + 1``
      pixels otherwise), and regular: (P,) bool, False where some row is not a single run (the
      runs of that polygon are then meaningless; use :func:`point_in_polygon`).
    """
    points = np.asarray(points, dtype=np.float64)
    nv = points.shape[-2]
    # Edge-major layout (V, P, R): the reductions over edges become elementwise minimum/maximum
    # of contiguous slices, which numpy does far faster than a reduce over a length-4 axis.
    pts = np.moveaxis(points, 1, 0)  # (V, P, 2)
    Y = pts[:, :, None, 0]  # (V, P, 1)
    X = pts[:, :, None, 1]
    Xp = np.roll(X, 1, axis=0)  # previous vertex: skimage's x1
    y0 = Y - rows[None]  # (V, P, R)
    y1 = np.roll(y0, 1, axis=0)
    up = y0 > 0
    down = y0 < 0
    right = up != np.roll(up, 1, axis=0)  # edges whose crossing counts for the ray to the right
    left = down != np.roll(down, 1, axis=0)
    den = y1 - y0  # zero only where an edge does not straddle the row (masked out below)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        n = np.rint((X * y1 - Xp * y0) / den)  # integer column nearest the crossing
        # The literal skimage expression at that column decides its side exactly.
        t = ((X - n) * y1 - (Xp - n) * y0) / den
    k = n - (t <= 0)  # last column with t > 0 (pixel left of the crossing)
    m = n + (t >= 0)  # first column with t < 0
    inf = np.inf
    rk_lo = np.where(right, k, inf)
    rk_hi = np.where(right, k, -inf)
    lm_lo = np.where(left, m, inf)
    lm_hi = np.where(left, m, -inf)
    n_right = right[0].astype(np.int8)
    n_left = left[0].astype(np.int8)
    r_lo, r_hi, l_lo, l_hi = rk_lo[0], rk_hi[0], lm_lo[0], lm_hi[0]
    for i in range(1, nv):
        r_lo = np.minimum(r_lo, rk_lo[i])
        r_hi = np.maximum(r_hi, rk_hi[i])
        l_lo = np.minimum(l_lo, lm_lo[i])
        l_hi = np.maximum(l_hi, lm_hi[i])
        n_right += right[i]
        n_left += left[i]
    r_lo = r_lo + 1  # (P, R): odd right-crossings on (k_a, k_b]
    l_hi = l_hi - 1  # odd left-crossings on [m_a, m_b)
    irregular = (n_right > 2) | (n_left > 2)
    # Empty runs become (inf, -inf) so that min/max below merge only real runs.
    r_empty = r_lo > r_hi
    r_lo, r_hi = np.where(r_empty, inf, r_lo), np.where(r_empty, -inf, r_hi)
    l_empty = l_lo > l_hi
    l_lo, l_hi = np.where(l_empty, inf, l_lo), np.where(l_empty, -inf, l_hi)
    both = ~r_empty & ~l_empty
    irregular |= both & (np.maximum(r_lo, l_lo) > np.minimum(r_hi, l_hi) + 1)
    lo = np.minimum(r_lo, l_lo)
    hi = np.maximum(r_hi, l_hi)
    lo, hi, irregular = _include_vertices(X, y0, lo, hi, irregular)
    lo = np.maximum(lo, 0.0)
    if width is not None:
        hi = np.minimum(hi, width - 1.0)
    neg = rows < 0
    lo = np.where(neg, 0.0, lo)
    hi = np.where(neg, -1.0, hi)
    irregular &= ~neg
    return lo, hi, ~irregular.any(-1)


_EXACT_INT = 2.0**20  # integer coordinates below this keep every product below exact


def _convex_setup(points):
    """Half-plane form of strictly convex polygons: points (P, V, 2) -> dict.

    Edge i (vertex i-1 -> i) lies on the line ``col = (C + row * dX) / dY`` with
    ``C = X dY - Y dX``; for integer corners C, dX, dY are exact integers, so a line's column at
    an integer row is correctly rounded and exactly an integer when the true one is. Edges are
    sorted into left boundaries (``col >= line``) and right ones, padded by repetition to
    ``S_left`` / ``S_right`` slots: arrays (S, P, 1).
    """
    P, V, _ = points.shape
    Y = points[..., 0]  # (P, V)
    X = points[..., 1]
    prev = np.roll(np.arange(V), 1)  # vertex i-1 (indexing: faster than np.roll on arrays)
    nxt = np.roll(np.arange(V), -1)
    dY = Y - Y[:, prev]
    dX = X - X[:, prev]
    C = X * dY - Y * dX
    horiz = dY == 0
    dYs = np.where(horiz, 1.0, dY)
    turn = dX * dY[:, nxt] - dY * dX[:, nxt]  # (P, V)
    # Reductions over the 4 vertices as explicit column sums: numpy's reduce over a short axis
    # is many times slower than a few elementwise ops.
    with np.errstate(invalid="ignore"):
        pos, neg = _col_all(turn > 0), _col_all(turn < 0)
        convex = pos | neg  # every turn the same way: no repeated or collinear vertices
        cy = (_col_sum(Y) / V)[:, None]
        cx = (_col_sum(X) / V)[:, None]
        at_c = (C + cy * dX) / dYs
        left = (cx > at_c) & ~horiz  # centroid right of the line: a left bound
        right = (cx < at_c) & ~horiz
    n_left = _col_sum(left.astype(np.int64))
    n_right = _col_sum(right.astype(np.int64))
    convex &= (n_left > 0) & (n_right > 0)
    # Each side's edges into slots 0..k-1 (rank = running count), padded with its first edge.
    lines = np.stack([C, dX, dYs], axis=-1)  # (P, V, 3)
    prow = np.arange(P)[:, None]
    slots = {}
    for name, side, cnt in (("lo", left, n_left), ("hi", right, n_right)):
        k = max(1, int(cnt[convex].max())) if convex.any() else 1
        e = np.broadcast_to(side.argmax(1)[:, None], (P, k)).copy()  # (P, k) edge indices
        rank = np.cumsum(side, axis=1) - 1
        pp, vv = np.nonzero(side & (rank < k))
        e[pp, rank[pp, vv]] = vv
        g = lines[prow, e]  # (P, k, 3)
        slots[name] = tuple(np.ascontiguousarray(g[..., j].T)[:, :, None] for j in range(3))
    flat = points.reshape(P, 2 * V)
    integer = _col_all((flat == np.rint(flat)) & (np.abs(flat) < _EXACT_INT))
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = _col_max(np.where(horiz, 0.0, np.abs(dX / dYs)))  # (P,)
    # Rounding error of a line's column is ~1e-16 of this; 1e-9 of it is a wide safety margin.
    scale = 1.0 + _col_max(np.abs(flat)) * (1.0 + slope)
    tol = np.where(integer, 0.0, 1e-9 * scale)  # (P,)
    vrow = np.rint(Y)
    near_vertex_row = np.where(np.abs(Y - vrow) < tol[:, None], vrow, np.nan)  # (P, V)
    return dict(
        slots=slots,
        convex=convex,
        tol=tol,
        near_vertex_row=near_vertex_row,
        ymin=_col_min(Y),
        ymax=_col_max(Y),
    )


def _col_sum(a):
    out = a[:, 0].copy()
    for i in range(1, a.shape[1]):
        out += a[:, i]
    return out


def _col_all(a):
    out = a[:, 0].copy()
    for i in range(1, a.shape[1]):
        out &= a[:, i]
    return out


def _col_max(a):
    out = a[:, 0].copy()
    for i in range(1, a.shape[1]):
        np.maximum(out, a[:, i], out=out)
    return out


def _col_min(a):
    out = a[:, 0].copy()
    for i in range(1, a.shape[1]):
        np.minimum(out, a[:, i], out=out)
    return out


def _bound(slot, rows, reduce):
    """max/min over a side's edges of their column at each row: rows (P, R) -> (P, R)."""
    C, dX, dY = slot
    out = None
    for i in range(C.shape[0]):
        v = rows * dX[i]
        v += C[i]
        v /= dY[i]
        out = v if out is None else reduce(out, v, out=out)
    return out


def _take_setup(c: dict, idx) -> dict:
    """The setup of polygons ``idx`` (fancy index) out of a setup of many."""
    out = {k: v[idx] for k, v in c.items() if k != "slots"}
    out["slots"] = {k: tuple(a[:, idx] for a in v) for k, v in c["slots"].items()}
    return out


def _fast_spans(rows, c: dict, width=None):
    """Half-plane runs: rows (P, R), setup c -> lo, hi (P, R) and redo (P, R) bool or None."""
    b_lo = _bound(c["slots"]["lo"], rows, np.maximum)  # (P, R)
    b_hi = _bound(c["slots"]["hi"], rows, np.minimum)
    inside = (rows >= c["ymin"][:, None]) & (rows <= c["ymax"][:, None])
    lo = np.where(inside, np.ceil(b_lo), np.inf)
    hi = np.where(inside, np.floor(b_hi), -np.inf)
    redo = None if c["convex"].all() else ~c["convex"][:, None] & (rows >= 0)
    tol = c["tol"]
    if np.any(tol > 0):
        t = tol[:, None]
        near = np.abs(b_lo - np.rint(b_lo)) < t
        near |= np.abs(b_hi - np.rint(b_hi)) < t
        near &= inside
        for i in range(c["near_vertex_row"].shape[1]):
            near |= rows == c["near_vertex_row"][:, i : i + 1]
        near &= rows >= 0
        redo = near if redo is None else redo | near
    np.maximum(lo, 0.0, out=lo)
    if width is not None:
        np.minimum(hi, width - 1.0, out=hi)
    neg = rows < 0
    if neg.any():
        lo[neg] = 0.0
        hi[neg] = -1.0
    if redo is not None and not redo.any():
        redo = None
    return lo, hi, redo


def row_spans(points, rows, width: int | None = None, setup: dict | None = None):
    """Columns ``[lo, hi]`` of each polygon's pixels on given rows, skimage-exact (fast path).

    Same contract as :func:`row_spans_literal` (``setup``: :func:`_convex_setup` of
    ``points``, when the caller has it). A strictly convex polygon is the intersection of its
    edges' half-planes, and skimage's pixels are exactly the integers of that closed set on
    each row ``y``: ``[ceil(max left line(y)), floor(min right line(y))]``. With integer
    corners those bounds are exact (see :func:`_convex_setup`); with float corners a row whose
    bound lies within ``tol`` of an integer, or that passes within ``tol`` of a vertex (where
    skimage's 1e-12 vertex rule applies), is redone by the literal rule, as are non-convex
    polygons. ``tol`` is ~1e7 times the worst rounding error, so the fast rows are certain.
    """
    points = np.asarray(points, dtype=np.float64)
    rows = np.asarray(rows, dtype=np.float64)
    c = _convex_setup(points) if setup is None else setup
    lo, hi, redo = _fast_spans(rows, c, width)
    regular = np.ones(points.shape[0], dtype=bool)
    if redo is not None:
        p, r = np.nonzero(redo)
        llo, lhi, lreg = row_spans_literal(points[p], rows[p, r][:, None], width)
        lo[p, r] = llo[:, 0]
        hi[p, r] = lhi[:, 0]
        regular[p[~lreg]] = False
    return lo, hi, regular


# Polygon rows per chunk: keeps the (P, R) temporaries in cache.
_CHUNK_ROWS = 1 << 13


def _row_chunks(r0, nrows):
    """Yields (idx, rows): polygons of similar height together, rows (p, R) padded with -1."""
    order = np.argsort(-nrows, kind="stable")
    order = order[nrows[order] > 0]
    start = 0
    while start < len(order):
        step = max(1, _CHUNK_ROWS // int(nrows[order[start]]))
        idx = order[start : start + step]
        start += step
        j = np.arange(int(nrows[idx[0]]))
        yield idx, np.where(j < nrows[idx, None], r0[idx, None] + j, -1.0)


def _pick_counts(points, c, shape=None):
    """Lattice points of strictly convex integer polygons by Pick's theorem, where valid.

    skimage keeps exactly the closed polygon's lattice points (see :func:`row_spans`), so
    for an integer polygon inside the image quadrant (and ``shape``) the count is
    ``area + boundary / 2 + 1``, boundary = sum of gcd(|dx|, |dy|) over the edges.
    Returns counts (P,) int64 and ok (P,) bool (False: count by rows instead).
    """
    Y = points[..., 0]
    X = points[..., 1]
    ok = c["convex"] & (c["tol"] == 0) & (_col_min(Y) >= 0) & (_col_min(X) >= 0)
    if shape is not None:
        ok &= (_col_max(Y) <= shape[0] - 1) & (_col_max(X) <= shape[1] - 1)
    if not ok.any():
        return np.zeros(len(points), dtype=np.int64), ok
    Yo, Xo = Y[ok], X[ok]
    prev = np.roll(np.arange(Y.shape[1]), 1)
    Yp, Xp = Yo[:, prev], Xo[:, prev]
    dY = (Yo - Yp).astype(np.int64)
    dX = (Xo - Xp).astype(np.int64)
    twice_area = np.abs(_col_sum(Xo * Yp - Yo * Xp))
    boundary = _col_sum(np.gcd(np.abs(dY), np.abs(dX)))
    out = np.zeros(len(points), dtype=np.int64)
    out[ok] = (twice_area.astype(np.int64) + boundary) // 2 + 1
    return out, ok


def polygon_areas(points, shape=None, setup: dict | None = None) -> np.ndarray:
    """Pixel counts of ``skimage.draw.polygon``: points (..., V, 2) -> (...,) int64.

    ``setup``: :func:`_convex_setup` of the flattened points, if the caller has it.
    """
    points = np.asarray(points, dtype=np.float64)
    lead = points.shape[:-2]
    flat = points.reshape((-1,) + points.shape[-2:])
    if flat.shape[0] == 0:
        return np.zeros(lead, dtype=np.int64)
    if setup is None:
        setup = _convex_setup(flat)
    out, done = _pick_counts(flat, setup, shape)
    r0, r1, c0, c1 = bbox_rows_cols(flat, shape)
    nrows = np.where((r1 >= r0) & (c1 >= c0) & ~done, r1 - r0 + 1, 0).astype(np.int64)
    width = None if shape is None else shape[1]
    redo_p, redo_r, redo_n = [], [], []
    for idx, rows in _row_chunks(r0, nrows):
        lo, hi, redo = _fast_spans(rows, _take_setup(setup, idx), width)
        run = np.maximum(hi - lo + 1, 0)
        out[idx] = run.sum(-1).astype(np.int64)
        if redo is not None:
            p, r = np.nonzero(redo)
            redo_p.append(idx[p])
            redo_r.append(rows[p, r])
            redo_n.append(run[p, r])
    if redo_p:
        # All rows the fast path cannot decide, at once, by the literal rule.
        p, r, n = (np.concatenate(x) for x in (redo_p, redo_r, redo_n))
        lo, hi, regular = row_spans_literal(flat[p], r[:, None], width)
        np.add.at(out, p, (np.maximum(hi - lo + 1, 0)[:, 0] - n).astype(np.int64))
        for q in np.unique(p[~regular]):  # rows with more than one run: pixel by pixel
            out[q] = _pixel_mask(flat[q], r0[q], r1[q], c0[q], c1[q]).sum()
    return out.reshape(lead)


def polygon_areas_reference(points, shape=None, setup=None) -> np.ndarray:
    """Plain twin of :func:`polygon_areas`: pixel by pixel, one polygon at a time."""
    points = np.asarray(points, dtype=np.float64)
    flat = points.reshape((-1,) + points.shape[-2:])
    out = [len(polygon_pixels_reference(p, shape)[0]) for p in flat]
    return np.array(out, dtype=np.int64).reshape(points.shape[:-2])


def _pixel_mask(points, r0, r1, c0, c1) -> np.ndarray:
    rows = np.arange(r0, r1 + 1)
    cols = np.arange(c0, c1 + 1)
    return point_in_polygon(points, rows[:, None], cols[None, :])


def polygon_intersections(a, b, setup_a=None, setup_b=None) -> np.ndarray:
    """Pixels in both ``polygon(a)`` and ``polygon(b)`` (no shape): a, b (P, V, 2) -> (P,) int64.

    ``setup_a`` / ``setup_b``: :func:`_convex_setup` of a / b, if the caller has them.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    out = np.zeros(a.shape[0], dtype=np.int64)
    if a.shape[0] == 0:
        return out
    ar0, ar1, ac0, ac1 = bbox_rows_cols(a)
    br0, br1, bc0, bc1 = bbox_rows_cols(b)
    r0 = np.maximum(ar0, br0)
    r1 = np.minimum(ar1, br1)
    c0 = np.maximum(ac0, bc0)
    c1 = np.minimum(ac1, bc1)
    nrows = np.where((r1 >= r0) & (c1 >= c0), r1 - r0 + 1, 0).astype(np.int64)
    sa = _convex_setup(a) if setup_a is None else setup_a
    sb = _convex_setup(b) if setup_b is None else setup_b
    redo_p, redo_r, redo_n = [], [], []
    for idx, rows in _row_chunks(r0, nrows):
        alo, ahi, aredo = _fast_spans(rows, _take_setup(sa, idx))
        blo, bhi, bredo = _fast_spans(rows, _take_setup(sb, idx))
        both = np.maximum(np.minimum(ahi, bhi) - np.maximum(alo, blo) + 1, 0)
        out[idx] = both.sum(-1).astype(np.int64)
        redo = aredo if bredo is None else (bredo if aredo is None else aredo | bredo)
        if redo is not None:
            p, r = np.nonzero(redo)
            redo_p.append(idx[p])
            redo_r.append(rows[p, r])
            redo_n.append(both[p, r])
    if redo_p:
        p, r, n = (np.concatenate(x) for x in (redo_p, redo_r, redo_n))
        alo, ahi, areg = row_spans_literal(a[p], r[:, None])
        blo, bhi, breg = row_spans_literal(b[p], r[:, None])
        both = np.maximum(np.minimum(ahi, bhi) - np.maximum(alo, blo) + 1, 0)[:, 0]
        np.add.at(out, p, (both - n).astype(np.int64))
        for q in np.unique(p[~(areg & breg)]):  # rows with more than one run: pixel by pixel
            ma = _pixel_mask(a[q], r0[q], r1[q], c0[q], c1[q])
            mb = _pixel_mask(b[q], r0[q], r1[q], c0[q], c1[q])
            out[q] = (ma & mb).sum()
    return out


def polygon_intersections_reference(a, b, setup_a=None, setup_b=None) -> np.ndarray:
    """Plain twin of :func:`polygon_intersections`: pixel sets, one pair at a time."""
    out = []
    for p, q in zip(np.asarray(a, np.float64), np.asarray(b, np.float64), strict=True):
        s1 = set(zip(*polygon_pixels_reference(p), strict=True))
        out.append(len(s1.intersection(zip(*polygon_pixels_reference(q), strict=True))))
    return np.array(out, dtype=np.int64)
