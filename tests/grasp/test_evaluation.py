"""hmt_jax.grasp.metric.evaluate_batches: what it scores and how it times."""

from __future__ import annotations

import types

import numpy as np
import pytest

from hmt_jax.grasp import metric


def _batches(n_batches, size, valid):
    for b in range(n_batches):
        yield {
            "image": np.zeros((size, 32, 32, 4), np.float32),
            "gt_points": np.tile(
                np.array([[[8, 8], [8, 24], [24, 24], [24, 8]]], np.float32), (size, 1, 1, 1)
            ),
            "gt_count": np.ones(size, np.int32),
            "index": np.arange(b * size, (b + 1) * size),
            "valid": np.arange(size) < valid,
        }


def test_latency_is_per_real_image_not_per_padded_row(monkeypatch):
    # A forward pass of a padded batch of 8 rows, 2 of them real, takes 80 ms on a fake clock.
    now = [0.0]
    monkeypatch.setattr(metric, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))

    def predict(image):
        now[0] += 0.080
        return np.zeros((*image.shape[:3], 4), np.float32)

    result = metric.evaluate_batches(predict, _batches(3, size=8, valid=2))
    assert result.count == 6
    assert np.isclose(result.latency_ms, 40.0)  # 80 ms / 2 images (not / 8 rows: 10 ms)


def test_unpadded_batches_time_every_row(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(metric, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))

    def predict(image):
        now[0] += 0.040
        return np.zeros((*image.shape[:3], 4), np.float32)

    result = metric.evaluate_batches(predict, _batches(2, size=4, valid=4))
    assert result.count == 8 and np.isclose(result.latency_ms, 10.0)


def _two_grasp_scene():
    """A 96 px scene with two labelled grasps at angle 0: a wide one (opening 60, quality 0.9)
    and a narrow one (opening 20, quality 0.8), as a network output (1, 96, 96, 4)."""
    from hmt_jax.grasp.geometry import grasp_to_points

    pred = np.zeros((1, 96, 96, 4), np.float32)
    pred[..., 1] = 1.0  # cos 2a = 1: angle 0 everywhere
    pred[0, 20:40, 20:40, 0], pred[0, 20:40, 20:40, 3] = 0.9, 60 / 150
    pred[0, 56:76, 56:76, 0], pred[0, 56:76, 56:76, 3] = 0.8, 20 / 150
    centres = np.array([[30.0, 30.0], [66.0, 66.0]])
    gt = grasp_to_points(centres, np.zeros(2), np.array([60.0, 20.0]), np.array([30.0, 10.0]))
    return pred, gt[None].astype(np.float32), np.array([2])


def test_slack_ranking_prefers_the_narrower_of_two_likely_grasps():
    from hmt_jax.grasp.decode_reference import rerank

    pred, gt, count = _two_grasp_scene()
    _, _, quality = metric.score_predictions(pred, gt, count)
    _, _, slack = metric.score_predictions(pred, gt, count, rank="slack")
    # (a peak anywhere on the plateau of its square: smoothing leaves its centre flat)
    assert ((quality[0, 0, :2] >= 20) & (quality[0, 0, :2] < 40)).all()  # 0.9 beats 0.8 ...
    assert ((slack[0, 0, :2] >= 56) & (slack[0, 0, :2] < 76)).all()  # 0.8 x 0.87 > 0.9 x 0.6
    np.testing.assert_allclose(slack[0, 0, 3], 20.0, rtol=1e-5)  # its opening, unchanged
    # Top-2: the same two grasps, each on its own quality peak, in the other order.
    _, _, q2 = metric.score_predictions(pred, gt, count, num_grasps=2)
    _, _, s2 = metric.score_predictions(pred, gt, count, num_grasps=2, rank="slack")
    np.testing.assert_array_equal(s2[0], q2[0, ::-1])
    # rerank: quality x (1 - clip(opening / scale)); NaN rows (no peak) last; ties stable.
    g = np.full((1, 4, 5), np.nan, np.float32)
    g[0, :3] = [[1, 1, 0, 150, 75], [2, 2, 0, 60, 30], [3, 3, 0, 30, 15]]
    peak_q = np.array([[0.9, 0.5, 0.375, 0.0]], np.float32)  # scores 0, 0.3, 0.3
    out = rerank(g, peak_q, "slack", 4)
    np.testing.assert_array_equal(out[0, :3, 0], [2, 3, 1])
    assert np.isnan(out[0, 3, 0])
    np.testing.assert_array_equal(rerank(g, peak_q, "quality", 2), g[:, :2])


def test_ranking_is_the_same_in_jax_and_in_the_exported_inference():
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from hmt_jax.deploy.inference import inference_fn
    from hmt_jax.grasp.decode_reference import rerank

    pred, gt, count = _two_grasp_scene()
    g = np.full((1, 3, 5), np.nan, np.float32)
    g[0, :2] = [[1, 1, 0, 120, 60], [2, 2, 0, 30, 15]]
    peak_q = np.array([[0.9, 0.5, 0.0]], np.float32)
    np.testing.assert_array_equal(
        np.asarray(jax.jit(lambda a, b: rerank(a, b, "slack", 3))(g, peak_q)),
        rerank(g, peak_q, "slack", 3),
    )

    class Fixed(nnx.Module):  # a "network" whose output is the scene's maps
        def __init__(self, out):
            self.out = nnx.Variable(jnp.asarray(out))

        def __call__(self, x):
            return self.out.value + 0.0 * x[..., :1]

    image = np.zeros((1, 96, 96, 4), np.float32)
    for rank in ("quality", "slack"):
        got = jax.jit(inference_fn(Fixed(pred), 1, rank=rank))(image)["grasps"]
        _, _, want = metric.score_predictions(pred, gt, count, rank=rank)
        np.testing.assert_allclose(np.asarray(got)[0, 0, :2], want[0, 0, :2], atol=1e-4)
    with pytest.raises(ValueError, match="rank 'width'"):
        inference_fn(Fixed(pred), 1, rank="width")
    with pytest.raises(ValueError, match="rank 'width'"):
        rerank(g, peak_q, "width", 1)


def test_peak_quality_reads_each_grasps_centre_in_numpy_and_jax():
    import jax.numpy as jnp

    from hmt_jax.grasp.decode_reference import peak_quality

    q = np.arange(2 * 6 * 7, dtype=np.float32).reshape(2, 6, 7)
    g = np.full((2, 2, 5), np.nan, np.float32)
    g[0, 0, :2], g[0, 1, :2], g[1, 0, :2] = (1, 2), (5, 6), (3, 0)
    want = np.array([[q[0, 1, 2], q[0, 5, 6]], [q[1, 3, 0], q[1, 0, 0]]])  # NaN row: (0, 0)
    np.testing.assert_array_equal(peak_quality(q, g), want)
    np.testing.assert_array_equal(np.asarray(peak_quality(jnp.asarray(q), jnp.asarray(g))), want)
