"""In-graph (JAX) post-processing and peak detection, for exported inference functions.

``hmt_jax.grasp.decode_reference`` is the numpy evaluator, equal to GR-ConvNet's reference; these
are its JAX twins so that an exported artifact (``hmt_jax.deploy.export``) returns grasps with no
numpy/scipy step on the robot. Everything is jit-able with a symbolic batch dimension.

- ``post_process`` smooths with explicit float32 taps in scipy's own symmetric order
  (``x0 w0 + sum_k (x[-k] + x[k]) w_k``, one 1-D pass per axis, rows first). No convolution
  op is used: on GPUs XLA runs float32 convolutions in TF32 by default (~1e-3 error), and
  the symmetric order makes mirror-image pixels bit-equal, as they are in scipy, so
  symmetric ties stay ties. scipy accumulates each pass in float64 and rounds to float32;
  we stay in float32, so the maps differ by a few float32 ulps (a-priori bound
  ``QUALITY_EPS_SCALE`` = 2**-19 of the input's scale).
- ``detect_grasps`` is exactly ``peak_local_max(q, min_distance, threshold_abs, num_peaks)``
  on the maps it is given: plateau maxima of a (2d+1)² window clipped to the image (scipy's
  ``mode="nearest"``), no peak at all in a trivial image (every pixel a window maximum), a
  border of d pixels excluded, strictly above the threshold, strongest first with ties in
  row-major order, and greedy suppression of candidates at Chebyshev distance < d from a
  kept one. Given the numpy evaluator's maps it returns the numpy evaluator's rows bit for bit.

The only divergence is therefore in q: where two pixels that decide a peak differ by less
than the float32 error (about 1e-7 of the scale), scipy's float64 filtering and ours can
rank them differently, and the grasp moves (to a neighbour on a flat top, or to another peak
of almost equal quality). How often that happens, and the maps' measured distance from
scipy's, are in docs/evaluation.md, "In-graph post-processing (exports)" (measured by
``benchmarks/eval_bench.py --agreement``). NaN/inf maps: unspecified. Reported accuracies
come from the numpy evaluator or ``detect_grasps_exact``.

``detect_grasps_exact`` is the fast evaluator: the float32 q from here plus
``hmt_jax.grasp.decode_fast``'s certification gives the reference's peaks provably exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hmt_jax.grasp import decode_fast
from hmt_jax.grasp.decode_reference import (
    MIN_DISTANCE,
    THRESHOLD_ABS,
    WIDTH_SCALE,
    gaussian_weights,
)

# |q_float32 - q_scipy| <= QUALITY_EPS_SCALE * max|pos| per image, for the sigma-2 filter of
# ``gaussian_filter``, in any summation order, with or without FMA: a pass rounds each of its 9
# terms 3 times (float32 weight, pair sum, product) and sums them with 8 roundings (11u of the
# scale), scipy rounds its float64 sum once (u): 12u per pass; the second pass adds its own 12u
# to the first's, 24u in all (u = 2**-24). 2**-19 = 32u covers the second-order terms; the
# measured error is ~2.5u (tests check the bound, detect_grasps_exact checks it at every peak).
QUALITY_EPS_SCALE = 2.0**-19


def _taps(sigma: float) -> np.ndarray:
    return gaussian_weights(sigma).astype(np.float32)


def _filter_axis(x: jax.Array, w: np.ndarray, axis: int) -> jax.Array:
    """One 1-D pass of a symmetric kernel w (2r+1,) along axis, edges replicated."""
    r = (len(w) - 1) // 2
    n = x.shape[axis]
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r, r)
    # The barrier keeps the edge padding out of the tap loop: XLA:CPU vectorises plain shifted
    # slices of a materialised array ~2x better than a fused pad.
    xp = jax.lax.optimization_barrier(jnp.pad(x, pad, mode="edge"))

    def tap(k):
        return jax.lax.slice_in_dim(xp, r + k, r + k + n, axis=axis)

    out = tap(0) * w[r]
    for k in range(r, 0, -1):  # scipy's order: the outermost pair first
        out = out + (tap(-k) + tap(k)) * w[r - k]
    return out


def gaussian_filter(img: jax.Array, sigma: float) -> jax.Array:
    """img (B, H, W) -> (B, H, W) float32: ``gaussian_filter(mode="nearest", truncate=4)``."""
    w = _taps(sigma)
    img = img.astype(jnp.float32)
    return _filter_axis(_filter_axis(img, w, 1), w, 2)


def gaussian_filter_reference(img: jax.Array, sigma: float) -> jax.Array:
    """Plain twin of :func:`gaussian_filter`: the 2-D kernel applied as a sum of shifted maps."""
    w = _taps(sigma)
    r = (len(w) - 1) // 2
    h, wd = img.shape[1:]
    xp = jnp.pad(img.astype(jnp.float32), ((0, 0), (r, r), (r, r)), mode="edge")
    out = jnp.zeros(img.shape, jnp.float32)
    for i in range(2 * r + 1):
        for j in range(2 * r + 1):
            out = out + xp[:, i : i + h, j : j + wd] * (w[i] * w[j])
    return out


def post_process(pred: jax.Array, width_scale: float = WIDTH_SCALE):
    """pred (B, H, W, 4) network output [pos, cos, sin, width] -> q, angle, width (B, H, W).

    float16/bfloat16 outputs are widened to float32 first, as the numpy evaluator does; the
    width map is the width output times ``width_scale`` (px), smoothed.
    """
    if pred.ndim != 4 or pred.shape[-1] != 4:
        raise ValueError(f"pred must have shape (B, H, W, 4), got {pred.shape}")
    pred = pred.astype(jnp.float32)
    q = gaussian_filter(pred[..., 0], 2.0)
    angle = gaussian_filter(jnp.arctan2(pred[..., 2], pred[..., 1]) / 2.0, 2.0)
    width = gaussian_filter(pred[..., 3] * width_scale, 1.0)
    return q, angle, width


def _window_max_axis(x: jax.Array, d: int, axis: int) -> jax.Array:
    """Max over [i - d, i + d] along axis, clipped to the array: (2d+1) by doubling spans."""
    size = 2 * d + 1
    n = x.shape[axis]
    pad = [(0, 0)] * x.ndim
    pad[axis] = (d, d)
    span = {1: jnp.pad(x, pad, constant_values=-jnp.inf)}  # span[s][i] = max xp[i : i + s]
    s = 1
    while 2 * s <= size:
        a = span[s]
        m = a.shape[axis]
        span[2 * s] = jnp.maximum(
            jax.lax.slice_in_dim(a, 0, m - s, axis=axis), jax.lax.slice_in_dim(a, s, m, axis=axis)
        )
        s *= 2
    out, off = None, 0
    for s in sorted(span, reverse=True):  # size as a sum of powers of two
        if size - off >= s:
            part = jax.lax.slice_in_dim(span[s], off, off + n, axis=axis)
            out = part if out is None else jnp.maximum(out, part)
            off += s
    return out


def window_max(q: jax.Array, d: int) -> jax.Array:
    """q (B, H, W) -> (B, H, W): max of the (2d+1)² window, clipped (= scipy mode="nearest")."""
    return _window_max_axis(_window_max_axis(q, d, 1), d, 2)


def window_max_reference(q: jax.Array, d: int) -> jax.Array:
    """Plain twin of :func:`window_max`: one 2-D reduce_window."""
    size = 2 * d + 1
    return jax.lax.reduce_window(q, -jnp.inf, jax.lax.max, (1, size, size), (1, 1, 1), "SAME")


def peak_mask(q: jax.Array, min_distance: int = MIN_DISTANCE, threshold_abs=THRESHOLD_ABS):
    """q (B, H, W) -> (B, H, W) bool: peak_local_max's candidates, before spacing."""
    d = min_distance
    h, w = q.shape[1:]
    cand = q == window_max(q, d)
    trivial = jnp.all(cand, axis=(1, 2))  # skimage: no peak in an image of window maxima
    rows = jnp.arange(h)[:, None]
    cols = jnp.arange(w)[None, :]
    inside = (rows >= d) & (rows < h - d) & (cols >= d) & (cols < w - d)  # (H, W)
    # q > python float compares in q's float32, as numpy does (NEP 50).
    return cand & ~trivial[:, None, None] & inside[None] & (q > threshold_abs)


def _check_peak_args(q, num_peaks, min_distance):
    if q.ndim != 3:
        raise ValueError(f"q must have shape (B, H, W), got {q.shape}")
    if num_peaks < 1 or min_distance < 1:
        raise ValueError(
            f"num_peaks and min_distance must be >= 1, got {num_peaks}, {min_distance}"
        )


def _grasp_rows(r, c, ok, angle, width):
    """Peaks r, c, ok (B, k) -> (B, k, 5) [row, col, angle, length, jaw], NaN where not ok."""
    wd = angle.shape[2]
    flat = r * wd + c  # (B, k)
    ang = jnp.take_along_axis(angle.reshape(angle.shape[0], -1), flat, axis=1)
    length = jnp.take_along_axis(width.reshape(width.shape[0], -1), flat, axis=1)
    rf, cf = r.astype(jnp.float32), c.astype(jnp.float32)
    out = jnp.stack([rf, cf, ang, length, length / 2], -1)  # reference: jaw = opening / 2
    return jnp.where(ok[..., None], out, jnp.nan)


def detect_grasps(
    q,
    angle,
    width,
    num_peaks: int = 1,
    min_distance: int = MIN_DISTANCE,
    threshold_abs=THRESHOLD_ABS,
):
    """q, angle, width (B, H, W) -> (B, num_peaks, 5) [row, col, angle, length, width] float32.

    NaN rows where an image has fewer peaks. length is the width map at the peak (the gripper
    opening) and the jaw is length / 2, as GR-ConvNet's ``detect_grasps``.
    """
    _check_peak_args(q, num_peaks, min_distance)
    h, w = q.shape[1:]
    d = min_distance
    score = jnp.where(peak_mask(q, d, threshold_abs), q, -jnp.inf).reshape(-1, h * w)  # (B, HW)
    flat_r = jnp.arange(h * w) // w  # (HW,)
    flat_c = jnp.arange(h * w) % w

    def pick(score, _):
        i = jnp.argmax(score, axis=-1)  # (B,) the first maximum: ties in row-major order
        ok = jnp.take_along_axis(score, i[:, None], -1)[:, 0] > -jnp.inf
        r, c = i // w, i % w
        cheb = jnp.maximum(jnp.abs(flat_r[None] - r[:, None]), jnp.abs(flat_c[None] - c[:, None]))
        score = jnp.where(cheb < d, -jnp.inf, score)  # skimage keeps peaks exactly d apart
        return score, (r, c, ok)

    _, (r, c, ok) = jax.lax.scan(pick, score, None, length=num_peaks)  # each (k, B)
    return _grasp_rows(r.T, c.T, ok.T, angle, width)


def detect_grasps_reference(
    q,
    angle,
    width,
    num_peaks: int = 1,
    min_distance: int = MIN_DISTANCE,
    threshold_abs=THRESHOLD_ABS,
):
    """Plain twin of :func:`detect_grasps`: skimage's loop, the candidates sorted once (stable)
    and visited one by one, each kept unless near an already kept one."""
    _check_peak_args(q, num_peaks, min_distance)
    b, h, w = q.shape
    mask = peak_mask(q, min_distance, threshold_abs).reshape(b, -1)
    vals = jnp.where(mask, q.reshape(b, -1), -jnp.inf)
    order = jnp.argsort(-vals, axis=-1, stable=True)  # (B, HW)

    def one(order, vals):
        def visit(j, state):
            kept_r, kept_c, n = state
            i = order[j]
            r, c = i // w, i % w
            far = jnp.all(jnp.maximum(jnp.abs(kept_r - r), jnp.abs(kept_c - c)) >= min_distance)
            keep = (vals[i] > -jnp.inf) & far & (n < num_peaks)
            slot = jnp.where(keep, n, num_peaks)  # out of range: dropped by mode="drop"
            kept_r = kept_r.at[slot].set(r, mode="drop")
            kept_c = kept_c.at[slot].set(c, mode="drop")
            return kept_r, kept_c, n + keep

        big = jnp.full((num_peaks,), -(10**6), jnp.int32)
        kept_r, kept_c, n = jax.lax.fori_loop(0, h * w, visit, (big, big, jnp.int32(0)))
        ok = jnp.arange(num_peaks) < n
        return jnp.where(ok, kept_r, 0), jnp.where(ok, kept_c, 0), ok

    r, c, ok = jax.vmap(one)(order, vals)
    return _grasp_rows(r, c, ok, angle, width)


def grasp_corners(grasps: jax.Array) -> jax.Array:
    """(..., 5) [row, col, angle, length, width] -> (..., 4, 2) corner points (row, col).

    ``Grasp.as_gr``'s order, as ``hmt_jax.grasp.geometry.grasp_to_points``, in float32.
    """
    r, c, a, length, jaw = (grasps[..., i] for i in range(5))
    xo, yo = jnp.cos(a), jnp.sin(a)
    y1, x1 = r + length / 2 * yo, c - length / 2 * xo
    y2, x2 = r - length / 2 * yo, c + length / 2 * xo
    dy, dx = jaw / 2 * xo, jaw / 2 * yo
    pts = [(y1 - dy, x1 - dx), (y2 - dy, x2 - dx), (y2 + dy, x2 + dx), (y1 + dy, x1 + dx)]
    return jnp.stack([jnp.stack(p, -1) for p in pts], -2)


# --- the fast evaluator: float32 q here, certified and made exact by grasp.decode_fast -----------


@jax.jit
def quality_candidates(pos: jax.Array):
    """pos (N, H, W) raw quality output -> (q (N, H, W) float32, maybe (N, H, W) bool, eps (N,)).

    ``|q - q_scipy| <= eps`` per image, and ``maybe`` holds every pixel that can be a
    ``peak_local_max`` candidate of q_scipy: within 4 eps of its 3x3 neighbourhood's maximum
    (a candidate is the maximum of its 41x41 window, so of its 3x3 one), above threshold - 2
    eps, outside the border. ``hmt_jax.grasp.decode_fast.certified_peaks`` decides the rest.
    """
    pos = pos.astype(jnp.float32)
    q = gaussian_filter(pos, 2.0)
    eps = QUALITY_EPS_SCALE * jnp.max(jnp.abs(pos), axis=(1, 2))  # (N,)
    # NaN eps: "recompute this map densely" (XLA's max does not propagate NaN).
    eps = jnp.where(jnp.all(jnp.isfinite(pos), axis=(1, 2)), eps, jnp.nan)
    m3 = _window_max_axis(_window_max_axis(q, 1, 1), 1, 2)
    d = MIN_DISTANCE
    h, w = q.shape[1:]
    rows = jnp.arange(h)[:, None]
    cols = jnp.arange(w)[None, :]
    inside = (rows >= d) & (rows < h - d) & (cols >= d) & (cols < w - d)
    e = eps[:, None, None]
    maybe = (q >= m3 - 4 * e) & (q > THRESHOLD_ABS - 2 * e) & inside[None]
    return q, maybe, eps


def _approx_quality(pos: np.ndarray):
    q, maybe, eps = quality_candidates(pos)  # numpy straight in: jnp.asarray copies op by op
    # np.asarray(x, float64) would convert op by op in JAX first; convert in numpy instead.
    return np.asarray(q), np.asarray(maybe), np.asarray(eps).astype(np.float64)


def detect_grasps_exact(
    raw, num_peaks: int = 1, *, stats: dict | None = None, width_scale: float = WIDTH_SCALE
) -> np.ndarray:
    """raw (N, 4, H, W) network output -> (N, num_peaks, 5) float64, equal to
    ``postprocess.detect_grasps(*postprocess.post_process(raw, width_scale), num_peaks)``.

    q in float32 by :func:`quality_candidates`; peaks certified against its error bound and
    recomputed with scipy for the rare images a float32 q cannot decide; angle and width
    computed exactly at the peaks only (``hmt_jax.grasp.decode_fast``). ``stats`` (a dict, optional)
    receives the counts of images decided by the bound and recomputed.
    """
    return decode_fast.detect_grasps_raw(
        raw, num_peaks, approx=_approx_quality, stats=stats, width_scale=width_scale
    )


__all__ = [
    "QUALITY_EPS_SCALE",
    "detect_grasps",
    "detect_grasps_exact",
    "detect_grasps_reference",
    "gaussian_filter",
    "gaussian_filter_reference",
    "grasp_corners",
    "peak_mask",
    "post_process",
    "quality_candidates",
    "window_max",
    "window_max_reference",
]
