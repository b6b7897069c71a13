"""post_process_output and detect_grasps (peak_local_max semantics), batched."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.grasp.decode_reference import (
    detect_grasps,
    detect_grasps_reference,
    peak_positions,
    post_process,
    post_process_reference,
)
from hmt_jax.testing import FIXTURES


def _fixture():
    with np.load(FIXTURES / "grasp_postprocess.npz") as z:
        return {k: z[k] for k in z.files if k != "meta"}


def test_post_process_and_peaks_equal_reference_fixture():
    f = _fixture()
    q, ang, width = post_process(f["raw"])
    assert q.dtype == np.float32 and q.shape == f["raw"][:, 0].shape
    n = len(f["processed"])
    # q and width: the same scipy passes in float32 -> bit-identical. angle: torch's float32
    # atan2 may differ from numpy's by an ulp before smoothing -> ~1e-7 of pi/2.
    np.testing.assert_array_equal(q[:n], f["processed"][:, 0])
    np.testing.assert_array_equal(width[:n], f["processed"][:, 2])
    np.testing.assert_allclose(ang[:n], f["processed"][:, 1], rtol=0, atol=1e-6)
    for key in ("peaks_1", "peaks_5"):
        want = f[key]
        got = detect_grasps(q, ang, width, num_peaks=want.shape[1])
        np.testing.assert_array_equal(got[..., :2], want[..., :2])  # positions and NaN rows
        np.testing.assert_allclose(got[..., 2:], want[..., 2:], rtol=1e-6, atol=1e-6)
    assert np.isnan(f["peaks_5"]).any() and not np.isnan(f["peaks_5"][:, 0, 1:]).all()


def test_twins_equal_fast_paths():
    f = _fixture()
    raw = f["raw"][:6]
    fast, ref = post_process(raw), post_process_reference(raw)
    for a, b in zip(fast, ref, strict=True):
        np.testing.assert_array_equal(a, b)
    q, ang, width = fast
    np.testing.assert_array_equal(
        detect_grasps(q, ang, width, 5), detect_grasps_reference(q, ang, width, 5)
    )


def _plateau_maps(rng, n, size=64):
    """Maps with exact ties: quantised values, flat plateaus, peaks near the border."""
    q = np.round(rng.uniform(0, 1, (n, size, size)) * 4) / 4
    q = q.astype(np.float32)
    q[1] = 0.5  # constant: skimage returns no peak for a trivial image
    q[2, 10:40, 10:40] = 0.9  # one big plateau: ties broken in row-major order
    q[3] = 0.0
    q[3, 5, 30] = 1.0  # inside the 20 px border: excluded
    q[3, 30, 30] = q[3, 30, 51] = q[3, 51, 30] = 0.8  # exactly 21 apart: all kept
    q[4] = 0.2  # equal to threshold_abs: not above it
    q[4, 30, 30] = 0.2000001
    return q


@pytest.mark.parametrize("num_peaks", [1, 3, 7])
def test_peaks_equal_skimage_peak_local_max(num_peaks):
    feature = pytest.importorskip("skimage.feature")
    rng = np.random.default_rng(num_peaks)
    q = _plateau_maps(rng, 8)
    q[5:] = np.asarray(
        [np.asarray(post_process(rng.normal(0, 1, (1, 4, 64, 64)))[0][0]) for _ in range(3)]
    )
    got = peak_positions(q, num_peaks)
    for i in range(len(q)):
        want = feature.peak_local_max(q[i], min_distance=20, threshold_abs=0.2, num_peaks=num_peaks)
        n = len(want)
        np.testing.assert_array_equal(got[i, :n], want, err_msg=f"image {i}")
        assert (got[i, n:] == -1).all()
    assert (got[1] == -1).all() and (got[4, 0] == [30, 30]).all()


def test_input_checks():
    with pytest.raises(ValueError, match=r"\(N, 4, H, W\)"):
        post_process(np.zeros((2, 3, 8, 8)))
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        detect_grasps(np.zeros((8, 8)), np.zeros((8, 8)), np.zeros((8, 8)))
