"""cross_scan / cross_merge: VM-UNet's four scan orders, exact on non-square maps."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmt_jax.ops import cross_merge, cross_scan, cross_scan_own


@pytest.mark.parametrize("hw", [(3, 5), (5, 3), (1, 4), (4, 4)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_orders(hw):
    h, w = hw
    b, d = 2, 3
    x = np.arange(b * d * h * w, dtype=np.float32).reshape(b, d, h, w)
    xs = np.asarray(cross_scan(jnp.asarray(x)))
    assert xs.shape == (b, 4, d, h * w)
    for hh in range(h):
        for ww in range(w):
            np.testing.assert_array_equal(xs[:, 0, :, hh * w + ww], x[:, :, hh, ww])  # row-major
            np.testing.assert_array_equal(xs[:, 1, :, ww * h + hh], x[:, :, hh, ww])  # column
    np.testing.assert_array_equal(xs[:, 2], xs[:, 0, :, ::-1])
    np.testing.assert_array_equal(xs[:, 3], xs[:, 1, :, ::-1])


@pytest.mark.parametrize("hw", [(3, 5), (7, 2)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_merge_inverts_and_is_the_adjoint(hw):
    h, w = hw
    r = np.random.default_rng(0)
    # integers in float32: sums of four are exact, so equality is exact
    x = jnp.asarray(r.integers(-50, 50, (2, 3, h, w)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(cross_merge(cross_scan(x), h, w)), 4 * np.asarray(x))
    # cross_merge is the transpose of cross_scan: <scan(x), y> = <x, merge(y)>
    y = jnp.asarray(r.integers(-50, 50, (2, 4, 3, h * w)), jnp.float32)
    lhs = float(jnp.sum(cross_scan(x) * y))
    rhs = float(jnp.sum(x * cross_merge(y, h, w)))
    assert lhs == rhs
    # and autodiff agrees: the VJP of cross_scan is cross_merge
    _, vjp = jax.vjp(cross_scan, x)
    np.testing.assert_array_equal(np.asarray(vjp(y)[0]), np.asarray(cross_merge(y, h, w)))


def test_merge_per_direction_placement():
    """Each direction alone lands where cross_scan took it from (k=1: l = w*H + h)."""
    h, w = 2, 3
    y = np.zeros((1, 4, 1, h * w), np.float32)
    y[0, 1, 0, 1 * h + 0] = 1.0  # k=1, l = w*H + h with (h, w) = (0, 1)
    y[0, 3, 0, h * w - 1 - (2 * h + 1)] = 2.0  # k=3 reversed column-major, (h, w) = (1, 2)
    out = np.asarray(cross_merge(jnp.asarray(y), h, w))[0, 0]
    want = np.zeros((h, w), np.float32)
    want[0, 1] = 1.0
    want[1, 2] = 2.0
    np.testing.assert_array_equal(out, want)


@pytest.mark.parametrize("hw", [(3, 5), (5, 3), (1, 4)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_cross_scan_own_is_each_directions_own_order(hw):
    """cross_scan_own(p)[:, k] == cross_scan(p[:, k])[:, k]: SS2D's x_proj computed on the grid
    and then ordered equals x_proj of the directional copies."""
    h, w = hw
    p = jnp.asarray(np.arange(2 * 4 * 3 * h * w, dtype=np.float32).reshape(2, 4, 3, h, w))
    got = np.asarray(cross_scan_own(p))
    assert got.shape == (2, 4, 3, h * w)
    for k in range(4):
        np.testing.assert_array_equal(got[:, k], np.asarray(cross_scan(p[:, k]))[:, k])
    with pytest.raises(ValueError, match=r"p must be \(B, 4, D, H, W\)"):
        cross_scan_own(p[:, :3])


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"y must be \(B, 4, D, 3\*5\)"):
        cross_merge(jnp.zeros((1, 4, 2, 14)), 3, 5)
    with pytest.raises(ValueError, match=r"x must be \(B, D, H, W\)"):
        cross_scan(jnp.zeros((2, 3, 4)))
