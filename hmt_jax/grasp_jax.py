"""In-graph (JAX) post-processing and peak detection, for exported inference functions.

``hmt_jax.grasp.postprocess`` is the numpy evaluator, equal to GR-ConvNet's reference; these
are its JAX twins so that an exported artifact returns grasps with no numpy/scipy step on the
robot. ``post_process`` matches the numpy version to float32 rounding; ``detect_grasps``
reproduces ``peak_local_max(min_distance, threshold_abs, num_peaks)`` (plateau maxima of a
(2d+1)² window, a border of d pixels excluded, greedy suppression within Chebyshev distance
d, strongest first) with ties broken in row-major order; tests compare both with the numpy
evaluator on the reference fixtures.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

WIDTH_SCALE = 150.0


def _gaussian_kernel(sigma: float, truncate: float = 4.0) -> jax.Array:
    radius = int(truncate * sigma + 0.5)
    x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    k = jnp.exp(-0.5 * (x / sigma) ** 2)
    return k / jnp.sum(k)


def gaussian_filter(img: jax.Array, sigma: float) -> jax.Array:
    """img: (B, H, W) -> (B, H, W); scipy.ndimage.gaussian_filter(mode="nearest", truncate=4)."""
    k = _gaussian_kernel(sigma)
    r = (k.shape[0] - 1) // 2
    x = jnp.pad(img, ((0, 0), (r, r), (r, r)), mode="edge")  # (B, H+2r, W+2r)
    # Separable: rows then columns, as scipy does (one 1-D pass per axis).
    x = jax.vmap(lambda a: jax.vmap(lambda row: jnp.convolve(row, k, mode="valid"))(a))(x)
    x = jnp.swapaxes(x, 1, 2)
    x = jax.vmap(lambda a: jax.vmap(lambda col: jnp.convolve(col, k, mode="valid"))(a))(x)
    return jnp.swapaxes(x, 1, 2)


def post_process(pred: jax.Array):
    """pred: (B, H, W, 4) network output [pos, cos, sin, width] -> q, angle, width (B, H, W)."""
    pred = pred.astype(jnp.float32)
    q = gaussian_filter(pred[..., 0], 2.0)
    angle = gaussian_filter(jnp.arctan2(pred[..., 2], pred[..., 1]) / 2.0, 2.0)
    width = gaussian_filter(pred[..., 3] * WIDTH_SCALE, 1.0)
    return q, angle, width


def detect_grasps(
    q, angle, width, num_peaks: int = 1, min_distance: int = 20, threshold_abs: float = 0.2
):
    """q, angle, width: (B, H, W) -> (B, num_peaks, 5) [row, col, angle, length, width], NaN-padded.

    length is the width map at the peak (the gripper opening) and the jaw size is length / 2,
    as GR-ConvNet's ``detect_grasps``.
    """
    b, h, w = q.shape
    d = min_distance
    size = 2 * d + 1
    # Plateau maxima: a pixel equal to the max of its window (constant padding: -inf).
    local_max = jax.lax.reduce_window(q, -jnp.inf, jax.lax.max, (1, size, size), (1, 1, 1), "SAME")
    rows = jnp.arange(h)[:, None]
    cols = jnp.arange(w)[None, :]
    inside = (rows >= d) & (rows < h - d) & (cols >= d) & (cols < w - d)
    cand = (q == local_max) & inside[None] & (q > threshold_abs)
    score = jnp.where(cand, q, -jnp.inf).reshape(b, h * w)  # (B, H*W)
    flat_r = jnp.broadcast_to(rows, (h, w)).reshape(-1)
    flat_c = jnp.broadcast_to(cols, (h, w)).reshape(-1)

    def pick(score, _):
        i = jnp.argmax(score, axis=-1)  # (B,) first maximum in row-major order
        ok = jnp.isfinite(jnp.take_along_axis(score, i[:, None], -1)[:, 0])
        r, c = flat_r[i], flat_c[i]
        near = (jnp.abs(flat_r[None] - r[:, None]) <= d) & (jnp.abs(flat_c[None] - c[:, None]) <= d)
        score = jnp.where(near & ok[:, None], -jnp.inf, score)
        return score, (r, c, ok)

    _, (r, c, ok) = jax.lax.scan(pick, score, None, length=num_peaks)  # each (k, B)
    r, c, ok = r.T, c.T, ok.T  # (B, k)
    bi = jnp.arange(b)[:, None]
    ang = angle[bi, r, c]
    length = width[bi, r, c]
    out = jnp.stack([r.astype(jnp.float32), c.astype(jnp.float32), ang, length, length / 2], -1)
    return jnp.where(ok[..., None], out, jnp.nan)


def grasp_corners(grasps: jax.Array) -> jax.Array:
    """(..., 5) [row, col, angle, length, width] -> (..., 4, 2) corner points (row, col)."""
    r, c, a, length, jaw = (grasps[..., i] for i in range(5))
    xo, yo = jnp.cos(a), jnp.sin(a)
    y1, x1 = r + length / 2 * yo, c - length / 2 * xo
    y2, x2 = r - length / 2 * yo, c + length / 2 * xo
    dy, dx = jaw / 2 * xo, jaw / 2 * yo
    pts = [(y1 - dy, x1 - dx), (y2 - dy, x2 - dx), (y2 + dy, x2 + dx), (y1 + dy, x1 + dx)]
    return jnp.stack([jnp.stack(p, -1) for p in pts], -2)


__all__ = ["detect_grasps", "gaussian_filter", "grasp_corners", "post_process"]
