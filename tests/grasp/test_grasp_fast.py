"""grasp.decode_fast (the fast evaluator) is bit-identical to post_process + detect_grasps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from hmt_jax.grasp import decode_fast, decode_jax
from hmt_jax.grasp import decode_reference as pp
from hmt_jax.testing import FIXTURES


@pytest.fixture(scope="module")
def fixture():
    with np.load(FIXTURES / "grasp_postprocess.npz") as z:
        f = {k: z[k] for k in z.files if k != "meta"}
    f["raw"] = f["raw"].astype(np.float32)
    return f


def _slow(raw, k):
    return pp.detect_grasps(*pp.post_process(raw), num_peaks=k)


def test_gaussian_weights_are_scipy_s():
    for sigma in (1.0, 2.0):
        w = pp.gaussian_weights(sigma)
        r = len(w) // 2
        impulse = np.zeros(4 * r + 1)
        impulse[2 * r] = 1.0
        got = ndimage.gaussian_filter1d(impulse, sigma, mode="constant", truncate=4.0)
        np.testing.assert_array_equal(got[r : 3 * r + 1], w)


@pytest.mark.parametrize("sigma,radius", [(2.0, 8), (1.0, 4)])
def test_smooth_patches_bit_identical_to_the_map(sigma, radius):
    rng = np.random.default_rng(int(sigma))
    x = rng.normal(0, 1, (3, 40, 33)).astype(np.float16).astype(np.float32)
    full = ndimage.gaussian_filter(x, (0, sigma, sigma), mode="nearest", truncate=4.0)
    img, r, c = np.meshgrid(np.arange(3), np.arange(40), np.arange(33), indexing="ij")
    img, r, c = img.ravel(), r.ravel(), c.ravel()  # every pixel: edges and corners included
    patches = decode_fast.gather_patches(x, img, r, c, radius)
    got = decode_fast.smooth_patches(patches, sigma)
    np.testing.assert_array_equal(got, full[img, r, c])
    pick = rng.choice(len(img), 50, replace=False)
    np.testing.assert_array_equal(
        decode_fast.smooth_patches_reference(patches[pick], sigma), got[pick]
    )
    with pytest.raises(ValueError, match="patch must be"):
        decode_fast.smooth_patches(patches[:, 1:], sigma)


@pytest.mark.parametrize("path", ["numpy", "jax"])
def test_fixture_bit_identical(fixture, path):
    approx = None if path == "numpy" else decode_jax._approx_quality
    raw = fixture["raw"]
    for k in (1, 5):
        stats = {}
        got = decode_fast.detect_grasps_raw(raw, k, approx=approx, stats=stats)
        # Every column, NaN rows included: positions, angle, length and jaw are the same bits.
        np.testing.assert_array_equal(got, _slow(raw, k))
        np.testing.assert_array_equal(got[..., :2], fixture[f"peaks_{k}"][..., :2])
        assert stats["images"] == 24 and stats["recomputed"] == 0  # all decided by the bound
    np.testing.assert_array_equal(decode_jax.detect_grasps_exact(raw, 5), got)


def _hard_raw(rng, n=10, size=72):
    """Raw maps where float32 cannot decide: plateaus, mirror ties, near ties, NaN, noise."""
    raw = rng.normal(0, 0.05, (n, 4, size, size)).astype(np.float32)
    yy, xx = np.mgrid[:size, :size]
    for i in range(n):
        cy, cx = rng.uniform(24, 48, 2)
        raw[i, 0] += np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 60)
    raw[0, 0] = 0.0
    raw[0, 0, 20:50, 20:50] = 0.9  # a plateau: exact ties in q
    raw[1, 0] = raw[1, 0][:, ::-1] + raw[1, 0]  # mirror-symmetric: tied maxima
    raw[2, 0, 40, 36] = raw[2, 0, 40, 35] = 2.0  # two equal pixels on top of a blob: near tie
    raw[3, 0, 30, 30] = np.nan  # non-finite: the dense path's semantics, whatever they are
    raw[4, 0] = 0.1  # nothing above threshold
    raw[5, 0] = rng.normal(0.3, 1.0, (size, size))  # noise: many possible maxima
    raw[6, 0] = 1.0  # constant above threshold: trivial image
    return raw


@pytest.mark.parametrize("path", ["numpy", "jax"])
@pytest.mark.parametrize("k", [1, 3])
def test_hard_maps_bit_identical(path, k):
    approx = None if path == "numpy" else decode_jax._approx_quality
    raw = _hard_raw(np.random.default_rng(k))
    stats = {}
    got = decode_fast.detect_grasps_raw(raw, k, approx=approx, stats=stats)
    np.testing.assert_array_equal(got, _slow(raw, k))
    # The NaN map, the plateau and constant maps (too many possible maxima), the mirror ties.
    assert stats["nonfinite"] == 1 and stats["crowded"] >= 2 and stats["close"] >= 1
    assert stats["recomputed"] == stats["nonfinite"] + stats["crowded"] + stats["close"]
    assert np.isnan(got[4]).all() and np.isnan(got[6]).all()


def _perturbed(eps_scale, rng, bad=False):
    """An approximation of scipy's q off by up to eps (or 10 eps at every pixel if bad)."""

    def approx(pos):
        q = pp.post_process(np.stack([pos] * 4, 1))[0].astype(np.float64)
        eps = eps_scale * np.abs(pos).max((1, 2))
        noise = rng.uniform(-1, 1, q.shape) * eps[:, None, None]
        q_approx = (q + (10 * eps[:, None, None] if bad else noise)).astype(np.float32)
        # float32 rounding of the perturbed value adds up to half an ulp: widen eps for it.
        eps = eps + np.abs(q_approx).max((1, 2)) * 2.0**-24
        return q_approx, decode_fast.maybe_mask(q_approx, eps), eps

    return approx


def test_any_approximation_within_its_bound_gives_exact_peaks(fixture):
    rng = np.random.default_rng(0)
    raw = np.concatenate([fixture["raw"][:12], _hard_raw(rng, 8, 224)])
    want = _slow(raw, 3)
    for eps_scale in (1e-6, 1e-3, 3e-2):  # coarser and coarser: more images recomputed
        stats = {}
        got = decode_fast.detect_grasps_raw(raw, 3, approx=_perturbed(eps_scale, rng), stats=stats)
        np.testing.assert_array_equal(got, want)
    assert stats["recomputed"] > 8  # at 3e-2 some fixture maps cannot be decided either


def test_a_broken_bound_is_detected(fixture):
    with pytest.raises(RuntimeError, match="error bound does not hold"):
        decode_fast.detect_grasps_raw(
            fixture["raw"][:4], 1, approx=_perturbed(1e-6, np.random.default_rng(0), bad=True)
        )


def test_float64_and_bad_input():
    raw = _hard_raw(np.random.default_rng(3)).astype(np.float64)
    np.testing.assert_array_equal(decode_fast.detect_grasps_raw(raw, 2), _slow(raw, 2))
    with pytest.raises(ValueError, match=r"\(N, 4, H, W\)"):
        decode_fast.detect_grasps_raw(np.zeros((2, 3, 8, 8), np.float32))
    small = np.zeros((2, 4, 30, 30), np.float32)  # no pixel 20 px from every border
    assert np.isnan(decode_fast.detect_grasps_raw(small, 2)).all()


@pytest.mark.parametrize("path", ["numpy", "jax"])
def test_width_scale_is_the_post_processing_factor(fixture, path):
    # A network trained with widths / 112 (the authors' GR-ConvNets) is post-processed x 112:
    # the same peaks and angles, openings and jaws of the maps post_process(raw, 112) gives.
    approx = None if path == "numpy" else decode_jax._approx_quality
    raw = fixture["raw"]
    got = decode_fast.detect_grasps_raw(raw, 3, approx=approx, width_scale=112.0)
    want = pp.detect_grasps(*pp.post_process(raw, width_scale=112.0), num_peaks=3)
    np.testing.assert_array_equal(got, want)
    default = _slow(raw, 3)
    np.testing.assert_array_equal(got[..., :3], default[..., :3])
    np.testing.assert_allclose(got[..., 3:], default[..., 3:] * 112 / 150, rtol=1e-6)
    if path == "jax":
        np.testing.assert_array_equal(
            decode_jax.detect_grasps_exact(raw, 3, width_scale=112.0), got
        )
        _, _, w = decode_jax.post_process(np.moveaxis(raw, 1, -1), 112.0)
        np.testing.assert_allclose(w, pp.post_process(raw, 112.0)[2], rtol=1e-5, atol=1e-4)
