"""hmt_jax.grasp.decode_jax (in-graph post-processing for exports) against the numpy evaluator."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from hmt_jax.grasp import decode_jax as gj
from hmt_jax.grasp import decode_reference as pp
from hmt_jax.grasp.geometry import grasp_to_points
from hmt_jax.testing import FIXTURES

# Tolerance of the float32 maps against scipy's (float64 sums rounded to float32 per pass), as
# a fraction of each image's input scale: the a-priori bound is 24 float32 ulps of the scale
# (QUALITY_EPS_SCALE's comment), 2**-19 = 32 ulps; measured ~2.5 ulps.
MAP_TOL = 2.0**-19

# Jitted once per shape: eager op-by-op dispatch of the 17-tap filters is ~10x slower.
post_process = jax.jit(gj.post_process)
detect = jax.jit(gj.detect_grasps, static_argnums=3)
detect_plain = jax.jit(gj.detect_grasps_reference, static_argnums=3)
gaussian = jax.jit(gj.gaussian_filter, static_argnums=1)
gaussian_plain = jax.jit(gj.gaussian_filter_reference, static_argnums=1)
window_max = jax.jit(gj.window_max, static_argnums=1)
window_max_plain = jax.jit(gj.window_max_reference, static_argnums=1)


@pytest.fixture(scope="module")
def fixture():
    with np.load(FIXTURES / "grasp_postprocess.npz") as z:
        f = {k: z[k] for k in z.files if k != "meta"}
    f["raw"] = f["raw"].astype(np.float32)  # stored as float16: widen as the evaluator does
    return f


@pytest.fixture(scope="module")
def jax_maps(fixture):
    pred = np.moveaxis(fixture["raw"], 1, -1)  # (N, 4, H, W) -> the network's (N, H, W, 4)
    return tuple(np.asarray(m) for m in post_process(pred))


def _scale(x):  # (N, H, W) -> (N, 1, 1)
    return np.abs(x).max((1, 2), keepdims=True)


def test_post_process_within_float32_of_numpy(fixture, jax_maps):
    raw = fixture["raw"]
    ref = pp.post_process(raw)
    inputs = (raw[:, 0], np.arctan2(raw[:, 2], raw[:, 1]) / 2, raw[:, 3] * 150)
    for name, got, want, x in zip(("q", "angle", "width"), jax_maps, ref, inputs, strict=True):
        assert got.dtype == np.float32 and got.shape == want.shape
        err = np.abs(got - want) / _scale(x)
        assert err.max() <= MAP_TOL, (name, err.max())
        assert np.count_nonzero(got != want) > 0  # float32 sums: not scipy's bits (documented)
    # The a-priori bound the certified evaluator relies on holds with room to spare.
    err_q = np.abs(jax_maps[0] - ref[0]).max((1, 2))
    assert (err_q <= gj.QUALITY_EPS_SCALE * _scale(raw[:, 0])[:, 0, 0] / 4).all()


def test_peaks_equal_reference_fixture(fixture, jax_maps):
    q, ang, width = (jnp.asarray(m) for m in jax_maps)
    for key in ("peaks_1", "peaks_5"):
        want = fixture[key]
        got = np.asarray(detect(q, ang, width, want.shape[1]))
        assert got.dtype == np.float32
        # Positions exactly, NaN rows included: 0 of 24 images move (docs/evaluation.md).
        np.testing.assert_array_equal(got[..., :2], want[..., :2])
        # angle: float32 atan2 + filter (~1e-7 of pi/2); length/jaw: 32 ulps of the 150 scale.
        np.testing.assert_allclose(got[..., 2], want[..., 2], rtol=0, atol=1e-6)
        np.testing.assert_allclose(got[..., 3:], want[..., 3:], rtol=0, atol=150 * MAP_TOL)
    assert np.isnan(fixture["peaks_5"][:, -1]).any()  # the fixture exercises short lists


def _adversarial_maps(rng, n=12, size=80):
    """Maps whose peaks hinge on exact ties, plateaus, borders and the threshold (peaks are
    allowed at rows/cols 20..59)."""
    q = (np.round(rng.uniform(0, 1, (n, size, size)) * 4) / 4).astype(np.float32)
    q[1] = 0.5  # constant: trivial image, no peak
    q[2] *= 0.5
    q[2, 10:40, 10:40] = 0.9  # plateau across the border: first allowed pixel in row-major
    q[3] = 0.0
    q[3, 5, 30] = 1.0  # inside the 20 px border: excluded
    q[3, 30, 30] = q[3, 30, 50] = q[3, 50, 30] = 0.8  # exactly 20 apart: all kept
    q[3, 43, 43] = 0.8  # a tie 13 px from all three: suppressed by (30, 30)
    q[4] = 0.2  # equal to threshold_abs: not above it
    q[4, 30, 30] = np.nextafter(np.float32(0.2), np.float32(1))
    q[5] = 0.1  # all below threshold
    q[6] = 0.0
    q[6, 25:28, 25:28] = 0.7  # 3x3 plateau: its top-left pixel wins...
    q[6, 25, 44] = 0.7  # ...and this tie 19 px away is suppressed
    q[7] = -1.0
    q[7, 20, 20] = q[7, 59, 59] = 0.3  # the corners of the allowed area
    q[8] = np.linspace(0, 1, size * size, dtype=np.float32).reshape(size, size)  # ramp
    q[9] = q[9][::-1]  # quantised (many ties), flipped
    q[10, :, : size // 2] = q[10, :, size // 2 :][:, ::-1]  # mirror-symmetric ties
    q[11] = rng.normal(0.5, 0.2, (size, size))  # no ties
    return q


@pytest.mark.parametrize("num_peaks", [1, 4, 9])
def test_detect_grasps_equals_numpy_on_adversarial_maps(num_peaks):
    rng = np.random.default_rng(num_peaks)
    q = _adversarial_maps(rng)
    angle = rng.uniform(-1.5, 1.5, q.shape).astype(np.float32)
    width = rng.uniform(0, 100, q.shape).astype(np.float32)
    want = pp.detect_grasps(q, angle, width, num_peaks)
    args = (jnp.asarray(q), jnp.asarray(angle), jnp.asarray(width), num_peaks)
    fast = np.asarray(detect(*args))
    plain = np.asarray(detect_plain(*args))
    # Same maps in: the gathered values are the same float32 numbers, so everything is exact.
    np.testing.assert_array_equal(fast, want.astype(np.float32))
    np.testing.assert_array_equal(plain, fast)
    got = fast[..., :2]
    for i in (1, 5, 8):  # trivial, below threshold, a ramp's maximum on the border
        assert np.isnan(got[i]).all()
    assert (got[2, 0] == [20, 20]).all() and (got[4, 0] == [30, 30]).all()
    assert (got[6, 0] == [25, 25]).all()
    np.testing.assert_array_equal(got[7, :2], [[20, 20], [59, 59]][:num_peaks])
    if num_peaks >= 4:
        np.testing.assert_array_equal(got[3, :3], [[30, 30], [30, 50], [50, 30]])
        assert np.isnan(got[3, 3:]).all() and np.isnan(got[6, 1:]).all()  # k > peaks: NaN


def test_detect_grasps_matches_skimage():
    feature = pytest.importorskip("skimage.feature")
    q = _adversarial_maps(np.random.default_rng(5))
    got = np.asarray(detect(jnp.asarray(q), jnp.asarray(q), jnp.asarray(q), 6))
    for i in range(len(q)):
        want = feature.peak_local_max(q[i], min_distance=20, threshold_abs=0.2, num_peaks=6)
        n = len(want)
        np.testing.assert_array_equal(got[i, :n, :2], want, err_msg=f"image {i}")
        assert np.isnan(got[i, n:]).all()


def test_filters_equal_their_twins_and_scipy():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, (3, 48, 40)).astype(np.float32)
    for d in (1, 5, 20):
        want = ndimage.maximum_filter(x, size=(1, 2 * d + 1, 2 * d + 1), mode="nearest")
        np.testing.assert_array_equal(np.asarray(window_max(jnp.asarray(x), d)), want)
        np.testing.assert_array_equal(np.asarray(window_max_plain(jnp.asarray(x), d)), want)
    for sigma in (1.0, 2.0):
        want = ndimage.gaussian_filter(x, (0, sigma, sigma), mode="nearest", truncate=4.0)
        fast = np.asarray(gaussian(jnp.asarray(x), sigma))
        plain = np.asarray(gaussian_plain(jnp.asarray(x), sigma))
        scale = np.abs(x).max()
        assert np.abs(fast - want).max() <= MAP_TOL * scale
        # The plain twin sums 289 (81) rounded terms in float32: ~10x the fast path's error.
        assert np.abs(plain - want).max() <= 16 * MAP_TOL * scale


def test_symmetric_maps_give_bit_symmetric_q_and_scipy_s_tie_break():
    # Two equal blobs mirrored about the vertical axis: scipy's q is exactly mirror-symmetric,
    # so the peak is a tie broken in row-major order (the left blob). Ours must be symmetric
    # bit for bit too, or the right blob could win.
    h, w = 64, 64
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    blob = np.exp(-((yy - 31.5) ** 2 + (xx - 22.0) ** 2) / 50).astype(np.float32)
    pos = blob + blob[:, ::-1]
    raw = np.stack([pos, np.ones_like(pos), np.zeros_like(pos), 0.2 * pos])[None]  # (1, 4, H, W)
    q = np.asarray(gaussian(jnp.asarray(raw[:, 0]), 2.0))
    np.testing.assert_array_equal(q, q[:, :, ::-1])
    np.testing.assert_array_equal(q, q[:, ::-1, :])  # and about the horizontal axis (31.5)
    want = pp.detect_grasps(*pp.post_process(raw), 2)
    got = np.asarray(detect(*post_process(np.moveaxis(raw, 1, -1)), 2))
    np.testing.assert_array_equal(got[..., :2], want[..., :2])
    assert want[0, 0, 1] < w / 2 and want[0, 0, 0] == 31  # the tie: first in row-major


def test_grasp_corners_equal_geometry(fixture):
    rows = fixture["peaks_5"].reshape(-1, 5)
    rows = rows[~np.isnan(rows[:, 0])]
    rng = np.random.default_rng(1)
    extra = np.stack(
        [
            rng.uniform(0, 224, 200),
            rng.uniform(0, 224, 200),
            rng.uniform(-np.pi, np.pi, 200),
            rng.uniform(1, 150, 200),
            rng.uniform(1, 75, 200),
        ],
        -1,
    )
    rows = np.concatenate([rows, extra])
    got = np.asarray(gj.grasp_corners(jnp.asarray(rows, jnp.float32)))
    want = grasp_to_points(rows[:, :2], rows[:, 2], rows[:, 3], rows[:, 4])
    # float32 inputs and cos/sin (1 ulp = 6e-8 of 150 px) and coordinates up to ~300 px
    # (ulp 3e-5): 1e-4 px.
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    assert np.isnan(np.asarray(gj.grasp_corners(jnp.full((2, 5), jnp.nan)))).all()


def _infer(pred):
    q, angle, width = gj.post_process(pred)
    grasps = gj.detect_grasps(q, angle, width, num_peaks=3)
    return {"q": q, "grasps": grasps, "corners": gj.grasp_corners(grasps)}


def test_export_with_symbolic_batch(fixture):
    (b,) = jax.export.symbolic_shape("b")
    spec = jax.ShapeDtypeStruct((b, 224, 224, 4), jnp.float32)
    exported = jax.export.export(jax.jit(_infer), platforms=("cpu", "cuda"))(spec)
    assert str(exported.in_avals[0].shape[0]) == "b"
    assert exported.out_avals[1].shape[1:] == (3, 5)  # grasps (b, 3, 5)
    call = jax.export.deserialize(bytearray(exported.serialize())).call
    pred = np.moveaxis(fixture["raw"][:5], 1, -1)
    direct = jax.jit(_infer)(pred)
    for n in (1, 5):  # two batch sizes through the same artifact
        out = {k: np.asarray(v) for k, v in call(pred[:n]).items()}
        want = {k: np.asarray(v)[:n] for k, v in direct.items()}
        # Same graph, compiled again from the serialized module: XLA may fuse differently
        # (FMA), so the float values get the maps' tolerance; positions must not move.
        scale = _scale(pred[:n, ..., 0])
        assert (np.abs(out["q"] - want["q"]) <= MAP_TOL * scale).all()
        np.testing.assert_array_equal(out["grasps"][..., :2], want["grasps"][..., :2])
        np.testing.assert_allclose(out["corners"], want["corners"], rtol=0, atol=1e-3)
    np.testing.assert_array_equal(
        np.asarray(direct["grasps"])[..., :2], fixture["peaks_5"][:5, :3, :2]
    )


def test_input_checks():
    with pytest.raises(ValueError, match=r"\(B, H, W, 4\)"):
        gj.post_process(jnp.zeros((2, 4, 8, 8)))
    z = jnp.zeros((8, 8))
    with pytest.raises(ValueError, match=r"\(B, H, W\)"):
        gj.detect_grasps(z, z, z)
    z = jnp.zeros((1, 8, 8))
    with pytest.raises(ValueError, match="num_peaks"):
        gj.detect_grasps(z, z, z, num_peaks=0)
