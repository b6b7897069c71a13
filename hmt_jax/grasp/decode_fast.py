"""Reference-exact grasps from raw network maps, without smoothing or max-filtering every map.

``postprocess.detect_grasps(*postprocess.post_process(raw))`` smooths three maps per image and
runs a 41 x 41 maximum filter; for a Cornell-sized evaluation (885 maps of 224 x 224) that is
seconds of scipy time, while the answer depends on a few pixels per image. Here:

- **angle and width** are only needed at the peaks: :func:`smooth_patches` replays scipy's
  ``correlate1d`` arithmetic (float64 sums ``x0 w0 + sum_k (x[-k] + x[k]) w_k``, the outermost
  pair first, rounded to float32 after each pass, edges replicated) on the 17 x 17 (9 x 9)
  patch around each peak, so the values are bit-identical to the full maps' (tested);
- **peaks** come from a quality map ``q`` that may be approximate, with a per-image bound
  ``|q - q_scipy| <= eps`` (``eps = 0`` for scipy's own map). :func:`certified_peaks` decides
  every comparison ``peak_local_max`` makes with a margin of ``2 eps``: a candidate is the
  maximum of its 41 x 41 window, hence of its 3 x 3 one, so only the few pixels near a 3 x 3
  maximum (``maybe``) have their window searched; an image where some comparison is closer
  than the margin (ties, plateaus, near-ties, candidates of equal value), has more than
  ``MAX_POINTS`` such pixels, or has non-finite values is recomputed densely with scipy.
  The peaks are therefore exactly the reference's, whatever the approximation, as long as the
  bound holds; it is checked at every returned peak.

``hmt_jax.grasp.decode_jax.detect_grasps_exact`` supplies the approximate q (float32 XLA filtering);
:func:`detect_grasps_raw` without ``approx`` uses scipy's q and numpy only.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import ndimage

from hmt_jax.grasp.decode_reference import (
    MIN_DISTANCE,
    THRESHOLD_ABS,
    WIDTH_SCALE,
    _smooth,
    gaussian_weights,
    nonzero3,
    peak_positions,
    spaced_peaks,
)

MAX_POINTS = 32  # more possible 3x3 maxima in one image (noise-like maps): dense scipy instead
_CHUNK = 2048  # windows gathered at once: 2048 x 41 x 41 float32 = 14 MB

Approx = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def gather_patches(x, img, rows, cols, radius):
    """x (N, H, W), points (P,) -> (P, 2r+1, 2r+1) patches centred on them, edges replicated."""
    h, w = x.shape[1:]
    off = np.arange(-radius, radius + 1)
    rr = np.clip(rows[:, None] + off, 0, h - 1)  # (P, 2r+1)
    cc = np.clip(cols[:, None] + off, 0, w - 1)
    return x[img[:, None, None], rr[:, :, None], cc[:, None, :]]


def _scipy_pass(a, w):
    """One scipy correlate1d pass over axis 1 of a (P, 2r+1, ...): float64 sums -> float32."""
    r = (len(w) - 1) // 2
    a = a.astype(np.float64)
    out = a[:, r] * w[r]
    for k in range(r, 0, -1):  # NI_Correlate1D's symmetric loop: jj = -r .. -1
        out = out + (a[:, r - k] + a[:, r + k]) * w[r - k]
    return out.astype(np.float32)


def smooth_patches(patch, sigma):
    """patch (P, 2r+1, 2r+1) float32 -> (P,) float32: ``gaussian_filter(x, sigma,
    mode="nearest", truncate=4)`` at each patch centre, bit-identical to filtering the map."""
    w = gaussian_weights(sigma)
    if patch.shape[1:] != (len(w), len(w)):
        raise ValueError(
            f"patch must be (P, {len(w)}, {len(w)}) for sigma {sigma}, got {patch.shape}"
        )
    return _scipy_pass(_scipy_pass(patch, w), w)  # rows first (axis 1), then columns


def smooth_patches_reference(patch, sigma):
    """Plain twin of :func:`smooth_patches`: scipy on each patch, the centre value taken."""
    r = patch.shape[1] // 2
    return np.array(
        [ndimage.gaussian_filter(p, sigma, mode="nearest", truncate=4.0)[r, r] for p in patch],
        dtype=np.float32,
    ).reshape(len(patch))


def grasp_rows(raw, peaks, width_scale: float = WIDTH_SCALE):
    """raw (N, 4, H, W) float32, peaks (N, k, 2) -1 padded -> (N, k, 5) float64 rows
    [row, col, angle, length, width] equal to ``postprocess.detect_grasps``'s (of maps
    post-processed with ``width_scale``)."""
    n, k, _ = peaks.shape
    out = np.full((n, k, 5), np.nan)
    i, j = np.nonzero(peaks[..., 0] >= 0)
    if len(i) == 0:
        return out
    r, c = peaks[i, j, 0], peaks[i, j, 1]
    cos = gather_patches(raw[:, 1], i, r, c, 8)  # (P, 17, 17)
    sin = gather_patches(raw[:, 2], i, r, c, 8)
    angle = smooth_patches(np.arctan2(sin, cos) / 2.0, 2.0)
    length = smooth_patches(gather_patches(raw[:, 3], i, r, c, 4) * width_scale, 1.0)
    out[i, j] = np.stack([r, c, angle, length, length / 2], axis=-1)  # jaw = opening / 2
    return out


def _window_max_without_centre(q, img, rows, cols, d):
    """Max of q over each point's (2d+1)² window minus the point: (P,) float64.

    The points are at least d from every border (``maybe`` says so), so windows are whole."""
    out = np.empty(len(img))
    if len(img) == 0:  # also maps smaller than a window
        return out
    win = sliding_window_view(q, (2 * d + 1, 2 * d + 1), axis=(1, 2))  # (N, H-2d, W-2d, s, s)
    for s in range(0, len(img), _CHUNK):
        sl = slice(s, s + _CHUNK)
        wv = win[img[sl], rows[sl] - d, cols[sl] - d].astype(np.float64)  # (p, s, s)
        wv[:, d, d] = -np.inf
        out[sl] = wv.max((1, 2))
    return out


def certified_peaks(
    q, maybe, eps, num_peaks=1, *, exact_q: Callable[[np.ndarray], np.ndarray], stats=None
):
    """``peak_local_max`` peaks of the exact quality map, decided from an approximate one.

    Args:
      q: (N, H, W) approximate quality map, ``|q - q_exact| <= eps`` per image.
      maybe: (N, H, W) bool, a superset of the candidates of q_exact (every pixel within
        2 eps of its 3x3 maximum, above threshold - eps, at least MIN_DISTANCE from the border).
      eps: (N,) the bound.
      exact_q: image indices (K,) -> their exact quality maps (K, H, W), for the images the
        bound cannot decide.

      stats: optional dict, receives why images were recomputed: ``nonfinite`` (NaN/inf eps),
        ``crowded`` (more than MAX_POINTS possible maxima), ``close`` (a comparison within the
        margin).

    Returns:
      (peaks (N, num_peaks, 2) int64 -1 padded, recomputed (K,) indices of the images redone).
    """
    n = len(q)
    d = MIN_DISTANCE
    eps = np.asarray(eps, np.float64)
    thr = float(np.float32(THRESHOLD_ABS))  # numpy compares float32 maps with float32(0.2)
    img, rr, cc = nonzero3(maybe)
    nonfinite = ~np.isfinite(eps)
    crowded = ~nonfinite & (np.bincount(img, minlength=n) > MAX_POINTS)
    undecided = nonfinite | crowded
    keep = ~undecided[img]
    img, rr, cc = img[keep], rr[keep], cc[keep]
    v = q[img, rr, cc].astype(np.float64)
    e = eps[img]
    others = _window_max_without_centre(q, img, rr, cc, d)
    sure = (v > others + 2 * e) & (v > thr + e)  # then q_exact beats its window and threshold
    sure_not = (v < others - 2 * e) | (v <= thr - e)
    undecided[img[~(sure | sure_not)]] = True
    img, rr, cc, v, e = img[sure], rr[sure], cc[sure], v[sure], e[sure]
    # The greedy spacing needs the exact ranking: consecutive values more than 2 eps apart.
    order = np.lexsort((-v, img))
    same = img[order][1:] == img[order][:-1]
    close = same & (v[order][:-1] - v[order][1:] <= 2 * e[order][1:])
    undecided[img[order][1:][close]] = True
    keep = ~undecided[img]
    peaks = spaced_peaks(img[keep], rr[keep], cc[keep], v[keep], n, num_peaks, d)
    redo = np.flatnonzero(undecided)
    if stats is not None:
        stats.update(
            nonfinite=int(nonfinite.sum()),
            crowded=int(crowded.sum()),
            close=len(redo) - int(nonfinite.sum()) - int(crowded.sum()),
        )
    if len(redo):
        peaks[redo] = peak_positions(exact_q(redo), num_peaks)
    return peaks, redo


def _check_bound(pos, q, eps, peaks, redo):
    """The bound, checked where it decided something: at every peak not recomputed."""
    mask = peaks[..., 0] >= 0
    mask[redo] = False
    i, j = np.nonzero(mask)
    if len(i) == 0:
        return
    r, c = peaks[i, j, 0], peaks[i, j, 1]
    exact = smooth_patches(gather_patches(pos, i, r, c, 8), 2.0).astype(np.float64)
    err = np.abs(q[i, r, c] - exact)
    bad = err > eps[i]
    if bad.any():
        t = int(np.argmax(bad))
        raise RuntimeError(
            f"approximate quality map is off by {err[t]:.3g} > eps {eps[i[t]]:.3g} at image "
            f"{i[t]}, pixel ({r[t]}, {c[t]}): its error bound does not hold"
        )


def maybe_mask(q, eps):
    """q (N, H, W), eps (N,) -> (N, H, W) bool: the pixels that may be candidates of the exact
    map: within 2 eps of their 3x3 maximum, above threshold - eps, d or more from the border."""
    n, h, w = q.shape
    d = MIN_DISTANCE
    e = np.asarray(eps, np.float64).reshape(n, 1, 1)
    maybe = np.zeros(q.shape, dtype=bool)
    if h > 2 * d and w > 2 * d:
        # Only pixels d or more from the border can be peaks: their 3x3 windows need no edge
        # handling, so two separable shifted maxima replace a (slower) maximum_filter.
        ring = q[:, d - 1 : h - d + 1, d - 1 : w - d + 1]  # the interior and a 1-pixel ring
        m = np.maximum(np.maximum(ring[:, :, :-2], ring[:, :, 1:-1]), ring[:, :, 2:])
        m = np.maximum(np.maximum(m[:, :-2], m[:, 1:-1]), m[:, 2:])  # (N, H-2d, W-2d)
        core = q[:, d : h - d, d : w - d]
        if not e.any():  # exact map: compare in float32, as numpy's evaluator does
            maybe[:, d : h - d, d : w - d] = (core >= m) & (core > THRESHOLD_ABS)
        else:
            thr = float(np.float32(THRESHOLD_ABS))
            maybe[:, d : h - d, d : w - d] = (core >= m - 2 * e) & (core > thr - e)
    return maybe


def _numpy_quality(pos):
    """scipy's exact q, eps 0; NaN eps (recompute densely) for maps with NaN or inf."""
    q = _smooth(pos, 2.0)
    eps = np.zeros(len(q))
    eps[~np.isfinite(pos.sum((1, 2)))] = np.nan  # one cheap pass; a huge sum only costs time
    return q, maybe_mask(q, np.zeros(len(q))), eps


def detect_grasps_raw(
    raw, num_peaks=1, *, approx: Approx | None = None, stats=None, width_scale=WIDTH_SCALE
):
    """raw (N, 4, H, W) network ``[pos, cos, sin, width]`` -> (N, num_peaks, 5) float64, equal
    to ``postprocess.detect_grasps(*postprocess.post_process(raw), num_peaks)``.

    Args:
      approx: pos (N, H, W) float32 -> (q, maybe, eps) as :func:`certified_peaks` takes them;
        None: scipy's q, eps 0 (numpy only).
      stats: optional dict, filled with ``images``, ``recomputed`` (images done densely, and
        why: ``nonfinite``, ``crowded``, ``close``) and ``points`` (possible maxima).
      width_scale: the factor the width output is multiplied by (post_process's).
    """
    raw = np.asarray(raw)
    if raw.ndim != 4 or raw.shape[1] != 4:
        raise ValueError(f"raw must have shape (N, 4, H, W), got {raw.shape}")
    if raw.dtype == np.float64:  # post_process keeps float64 maps in float64: no shortcut
        from hmt_jax.grasp.decode_reference import detect_grasps, post_process

        return detect_grasps(*post_process(raw, width_scale), num_peaks)
    raw = raw.astype(np.float32, copy=False)
    pos = np.ascontiguousarray(raw[:, 0])  # (N, H, W)
    q, maybe, eps = (approx or _numpy_quality)(pos)
    # scipy's own q needs no recomputing; an approximation's does, for the undecided maps.
    exact_q = (lambda idx: q[idx]) if approx is None else (lambda idx: _smooth(pos[idx], 2.0))
    why = {}
    peaks, redo = certified_peaks(q, maybe, eps, num_peaks, exact_q=exact_q, stats=why)
    _check_bound(pos, q, np.asarray(eps, np.float64), peaks, redo)
    if stats is not None:
        stats.update(why, images=len(raw), recomputed=len(redo), points=int(maybe.sum()))
    return grasp_rows(raw, peaks, width_scale)


__all__ = [
    "MAX_POINTS",
    "maybe_mask",
    "certified_peaks",
    "detect_grasps_raw",
    "gather_patches",
    "grasp_rows",
    "smooth_patches",
    "smooth_patches_reference",
]
