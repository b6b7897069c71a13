"""hmt_jax.evaluation.evaluate_batches: what it scores and how it times."""

from __future__ import annotations

import types

import numpy as np

from hmt_jax import evaluation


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
    monkeypatch.setattr(evaluation, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))

    def predict(image):
        now[0] += 0.080
        return np.zeros((*image.shape[:3], 4), np.float32)

    result = evaluation.evaluate_batches(predict, _batches(3, size=8, valid=2))
    assert result.count == 6
    assert np.isclose(result.latency_ms, 40.0)  # 80 ms / 2 images (not / 8 rows: 10 ms)


def test_unpadded_batches_time_every_row(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(evaluation, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))

    def predict(image):
        now[0] += 0.040
        return np.zeros((*image.shape[:3], 4), np.float32)

    result = evaluation.evaluate_batches(predict, _batches(2, size=4, valid=4))
    assert result.count == 8 and np.isclose(result.latency_ms, 10.0)
