"""Network output -> grasps: GR-ConvNet's ``post_process_output`` and ``detect_grasps``
(skumra/robotic-grasping@183c6f6 ``inference/post_process.py``, ``utils/dataset_processing/
grasp.py``), batched over images.

Smoothing is ``skimage.filters.gaussian(x, sigma, preserve_range=True)``, which is
``scipy.ndimage.gaussian_filter(x, sigma, mode="nearest", truncate=4.0)`` in the input's float32;
filtering a batch with sigma 0 on the batch axis performs the same passes per image, so the
quality map is bit-identical to the reference's. Peaks follow skimage 0.26
``peak_local_max(q, min_distance=20, threshold_abs=0.2, num_peaks=k)``:

- candidates are pixels equal to the maximum of their 41x41 window (edges replicated), above
  ``threshold_abs``, at least ``min_distance`` pixels from every border; an image whose pixels
  all equal their window maximum (e.g. constant) has none;
- candidates are ranked by value, ties in row-major order (a stable sort of the row-major list);
- greedily, each candidate is kept unless within Chebyshev distance ``< min_distance`` of one
  already kept, until ``num_peaks`` are kept (skimage's ``ensure_spacing``).

What orders the grasps (:func:`rerank`, ``Config.eval.rank``): "quality", the reference's, is the
peaks' quality. "slack" (ours) takes the :data:`SLACK_CANDIDATES` best peaks by quality, each
where the reference would put it, and orders them by quality x ``1 - opening / width_scale``
(clipped to [0, 1]), the fraction of the gripper's maximum opening left unused: of two about
equally likely grasps the one needing the narrower opening comes first, and no grasp moves
off its quality peak.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy import ndimage

# The reference's post_process multiplies the width output by 150 (hmt_jax.config).
from hmt_jax.config import RANKINGS, WIDTH_SCALE

MIN_DISTANCE = 20
THRESHOLD_ABS = 0.2


# How many of the best quality peaks the "slack" ranking reorders (module docstring).
SLACK_CANDIDATES = 5


def candidates(rank: str, num_grasps: int) -> int:
    """How many quality peaks to detect so that :func:`rerank` can return ``num_grasps``."""
    if rank not in RANKINGS:
        raise ValueError(f"rank {rank!r}: choose from {RANKINGS}")
    # 0 gives a detector that never returns a grasp, and a negative k slices off the end
    # (-3 of 5 candidates returned 2).
    if isinstance(num_grasps, bool) or int(num_grasps) != num_grasps or num_grasps < 1:
        raise ValueError(f"--num-grasps {num_grasps}: must be a whole number >= 1")
    return num_grasps if rank == "quality" else max(num_grasps, SLACK_CANDIDATES)


def _xp(a):
    """numpy for a numpy array, else jax.numpy (imported only where a jax array is passed)."""
    if isinstance(a, np.ndarray):
        return np
    import jax.numpy as jnp

    return jnp


def peak_quality(q, grasps):
    """q (B, H, W) quality map, grasps (B, K, 5) at its peaks (NaN rows: none), numpy or jax ->
    (B, K) q at each grasp's centre (at pixel (0, 0) for a NaN row)."""
    xp = _xp(grasps)
    rows = xp.nan_to_num(grasps[..., :2]).astype(xp.int32)  # (B, K, 2)
    flat = rows[..., 0] * q.shape[2] + rows[..., 1]  # (B, K)
    return xp.take_along_axis(q.reshape(q.shape[0], -1), flat, axis=1)


def rerank(grasps, peak_q, rank: str, num_grasps: int, width_scale: float = WIDTH_SCALE):
    """grasps (B, K, 5) ``[row, col, angle, length, width]`` of the K best quality peaks in
    quality order (NaN rows: none), peak_q (B, K) their quality, numpy or jax -> (B,
    num_grasps, 5): the first ``num_grasps`` by quality ("quality": unchanged) or by quality x
    ``1 - clip(length / width_scale, 0, 1)`` ("slack"; ties keep the quality order)."""
    candidates(rank, num_grasps)  # checks the name
    if rank == "quality":
        return grasps[:, :num_grasps]
    xp = _xp(grasps)
    slack = 1.0 - xp.clip(grasps[..., 3] / width_scale, 0.0, 1.0)
    score = xp.where(xp.isnan(grasps[..., 0]), -xp.inf, peak_q * slack)  # (B, K)
    order = xp.argsort(-score, axis=-1, stable=True)[:, :num_grasps]
    return xp.take_along_axis(grasps, order[..., None], axis=1)


@functools.cache
def gaussian_weights(sigma: float, truncate: float = 4.0) -> np.ndarray:
    """scipy's 1-D gaussian kernel (2r+1,) float64, r = int(truncate * sigma + 0.5), sum 1.

    The same float64 values ``scipy.ndimage.gaussian_filter1d`` builds (tested), for the
    twins that replay its arithmetic (``hmt_jax.grasp.decode_fast``, ``hmt_jax.grasp.decode_jax``).
    """
    radius = int(truncate * sigma + 0.5)
    x = np.arange(-radius, radius + 1)
    phi = np.exp(-0.5 / (sigma * sigma) * x**2)
    w = phi / phi.sum()
    w.flags.writeable = False  # cached: shared by every caller
    return w


def _smooth(x, sigma):
    # x (N, H, W) float32; sigma 0 on the batch axis: scipy skips that axis entirely.
    return ndimage.gaussian_filter(x, (0.0, sigma, sigma), mode="nearest", truncate=4.0)


def post_process(raw, width_scale: float = WIDTH_SCALE):
    """raw (N, 4, H, W) network ``[pos, cos, sin, width]`` -> q, angle, width, each (N, H, W).

    float16 input is widened to float32 first (as skimage does); the results are float32.
    angle = atan2(sin, cos) / 2 (sigma 2), q (sigma 2), width * width_scale (sigma 1; the
    reference's 150 by default).
    """
    raw = np.asarray(raw)
    if raw.ndim != 4 or raw.shape[1] != 4:
        raise ValueError(f"raw must have shape (N, 4, H, W), got {raw.shape}")
    raw = raw.astype(np.float32) if raw.dtype != np.float64 else raw
    q = raw[:, 0]
    ang = np.arctan2(raw[:, 2], raw[:, 1]) / 2.0
    width = raw[:, 3] * width_scale
    return _smooth(q, 2.0), _smooth(ang, 2.0), _smooth(width, 1.0)


def post_process_reference(raw):
    """Plain twin of :func:`post_process`: one 2-D image at a time."""
    raw = np.asarray(raw)
    raw = raw.astype(np.float32) if raw.dtype != np.float64 else raw
    outs = []
    for img in raw:
        q = ndimage.gaussian_filter(img[0], 2.0, mode="nearest", truncate=4.0)
        ang = ndimage.gaussian_filter(
            np.arctan2(img[2], img[1]) / 2.0, 2.0, mode="nearest", truncate=4.0
        )
        w = ndimage.gaussian_filter(img[3] * WIDTH_SCALE, 1.0, mode="nearest", truncate=4.0)
        outs.append((q, ang, w))
    return tuple(np.stack(x) for x in zip(*outs, strict=True))


def _candidates(q, min_distance, threshold_abs):
    """Peak candidates of each image: mask (N, H, W) bool (skimage's mask before spacing)."""
    size = 2 * min_distance + 1
    qmax = ndimage.maximum_filter(q, size=(1, size, size), mode="nearest")
    mask = q == qmax
    trivial = mask.reshape(len(q), -1).all(1)  # every pixel a maximum: no peak at all
    mask &= ~trivial[:, None, None]
    mask &= q > threshold_abs
    b = min_distance  # exclude_border=True means min_distance pixels on each side
    if b:
        mask[:, :b] = False
        mask[:, -b:] = False
        mask[:, :, :b] = False
        mask[:, :, -b:] = False
    return mask


def nonzero3(mask):
    """``np.nonzero`` of a (N, H, W) bool array: image-major, row-major inside an image.

    Through ``np.flatnonzero``, which is ~20x faster than ``np.nonzero`` on 3-D masks."""
    _, h, w = mask.shape
    img, rest = np.divmod(np.flatnonzero(mask), h * w)
    rr, cc = np.divmod(rest, w)
    return img, rr, cc


def peak_positions(q, num_peaks=1, min_distance=MIN_DISTANCE, threshold_abs=THRESHOLD_ABS):
    """``peak_local_max`` of each image: q (N, H, W) -> (N, num_peaks, 2) int64, -1 padded."""
    q = np.asarray(q)
    mask = _candidates(q, min_distance, threshold_abs)
    img, rr, cc = nonzero3(mask)
    return spaced_peaks(img, rr, cc, q[img, rr, cc], len(q), num_peaks, min_distance)


def spaced_peaks(img, rr, cc, vals, n, num_peaks=1, min_distance=MIN_DISTANCE):
    """skimage's ``ensure_spacing`` on candidate lists -> (n, num_peaks, 2) int64, -1 padded.

    img, rr, cc, vals (P,): candidates in image-major, row-major order (as ``np.nonzero``
    lists them) with their values; ranked by value, ties in that order.
    """
    order = np.lexsort((-vals, img))  # by image, then value descending; ties keep row-major
    img, rr, cc = img[order], rr[order], cc[order]
    counts = np.bincount(img, minlength=n)
    cmax = int(counts.max()) if n else 0
    out = np.full((n, num_peaks, 2), -1, dtype=np.int64)
    if cmax == 0:
        return out
    # Pad each image's ranked candidates to (N, C).
    rank = np.arange(len(img)) - np.repeat(np.cumsum(counts) - counts, counts)
    cr = np.zeros((n, cmax), dtype=np.int64)
    cc_ = np.zeros((n, cmax), dtype=np.int64)
    live = np.zeros((n, cmax), dtype=bool)
    cr[img, rank], cc_[img, rank], live[img, rank] = rr, cc, True
    rows = np.arange(n)
    for k in range(num_peaks):
        # The best candidate not yet suppressed is kept; it suppresses its neighbours.
        has = live.any(1)
        first = live.argmax(1)
        pr, pc = cr[rows, first], cc_[rows, first]
        out[has, k, 0], out[has, k, 1] = pr[has], pc[has]
        near = np.maximum(np.abs(cr - pr[:, None]), np.abs(cc_ - pc[:, None])) < min_distance
        live &= ~near
        if not live.any():
            break
    return out


def _rows_from_peaks(peaks, angle, width):
    n, k, _ = peaks.shape
    out = np.full((n, k, 5), np.nan)
    i, j = np.nonzero(peaks[..., 0] >= 0)
    r, c = peaks[i, j, 0], peaks[i, j, 1]
    length = width[i, r, c]  # the reference: g.length = width_img[peak]; g.width = length / 2
    out[i, j] = np.stack([r, c, angle[i, r, c], length, length / 2], axis=-1)
    return out


def detect_grasps(q, angle, width, num_peaks=1):
    """Grasps at the quality peaks: q, angle, width (N, H, W) -> (N, num_peaks, 5) float64.

    Rows ``[row, col, angle, length, width]`` with length = width map at the peak and width =
    length / 2 (the reference's jaw); NaN rows where an image has fewer peaks.
    """
    q = np.asarray(q)
    if q.ndim != 3:
        raise ValueError(f"q must have shape (N, H, W), got {q.shape}")
    peaks = peak_positions(q, num_peaks)
    return _rows_from_peaks(peaks, np.asarray(angle), np.asarray(width))


def detect_grasps_reference(q, angle, width, num_peaks=1):
    """Plain twin of :func:`detect_grasps`: one image at a time, candidates one by one."""
    q = np.asarray(q)
    n = len(q)
    peaks = np.full((n, num_peaks, 2), -1, dtype=np.int64)
    for i in range(n):
        mask = _candidates(q[i : i + 1], MIN_DISTANCE, THRESHOLD_ABS)[0]
        coords = np.argwhere(mask)
        coords = coords[np.argsort(-q[i][mask], kind="stable")]
        kept = []
        for p in coords:
            if all(np.max(np.abs(p - o)) >= MIN_DISTANCE for o in kept):
                kept.append(p)
            if len(kept) == num_peaks:
                break
        for j, p in enumerate(kept):
            peaks[i, j] = p
    return _rows_from_peaks(peaks, np.asarray(angle), np.asarray(width))
