"""Grasp-detection evaluation of a model over evaluation batches (the rectangle metric).

The scoring itself, for any predict function and batches (training's validation uses it);
``hmt_jax.evaluate.trained`` is ``evaluate.py``'s driver around it (checkpoints, reports, figures).

A prediction is correct when one of its top-k grasps (k = 1 by the protocol) has an angle
within 30 degrees of some ground-truth rectangle and a Jaccard index above 0.25 with it,
scored by ``hmt_jax.grasp`` exactly as GR-ConvNet's ``calculate_iou_match`` does
(see docs/evaluation.md).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable

import jax
import numpy as np

from hmt_jax.config import IOU_THRESHOLD
from hmt_jax.grasp.decode_jax import detect_grasps_exact
from hmt_jax.grasp.decode_reference import (
    WIDTH_SCALE,
    _smooth,
    candidates,
    peak_quality,
    post_process,
    rerank,
)
from hmt_jax.grasp.match import match_grasps


@dataclasses.dataclass
class EvalResult:
    success: np.ndarray  # (N,) bool per image
    max_iou: np.ndarray  # (N, k) best IoU of each predicted grasp
    grasps: np.ndarray  # (N, k, 5) [row, col, angle, length, width], NaN-padded
    index: np.ndarray  # (N,) dataset index of each image
    latency_ms: float | None = None  # median of a batch's forward time / its unpadded images

    @property
    def accuracy(self) -> float:
        return float(np.mean(self.success)) if self.success.size else float("nan")

    @property
    def count(self) -> int:
        return int(self.success.size)

    def summary(self) -> dict:
        return {
            "accuracy": self.accuracy,
            "correct": int(np.sum(self.success)),
            "count": self.count,
            "latency_ms_per_image": self.latency_ms,
        }


def maps_from_prediction(
    pred: np.ndarray, width_scale: float = WIDTH_SCALE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pred: (B, H, W, 4) network output [pos, cos, sin, width] -> smoothed q, angle, width."""
    raw = np.moveaxis(np.asarray(pred, np.float32), -1, 1)  # (B, 4, H, W)
    return post_process(raw, width_scale)


def score_predictions(
    pred: np.ndarray,
    gt_points: np.ndarray,
    gt_count: np.ndarray,
    *,
    num_grasps: int = 1,
    iou_mode: str = "raster",
    iou_threshold: float = IOU_THRESHOLD,
    width_scale: float = WIDTH_SCALE,
    rank: str = "quality",
):
    """pred (B, H, W, 4), gt_points (B, M, 4, 2), gt_count (B,) -> (success, max_iou, grasps).

    ``width_scale``: gripper opening in px = width output x this (the reference's 150);
    ``rank``: what orders the grasps (``hmt_jax.grasp.decode_reference.rerank``; the reference's
    "quality")."""
    # Equal to post_process + detect_grasps of the reference, computed without smoothing the
    # whole angle and width maps (docs/evaluation.md, "Fast evaluation").
    raw = np.moveaxis(np.asarray(pred, np.float32), -1, 1)  # (B, 4, H, W)
    k = candidates(rank, num_grasps)
    grasps = detect_grasps_exact(raw, k, width_scale=width_scale)  # (B, k, 5)
    if rank != "quality":
        q = _smooth(raw[:, 0], 2.0)  # (B, H, W): the reference's quality map, as the peaks'
        grasps = rerank(grasps, peak_quality(q, grasps), rank, num_grasps, width_scale)
    det_count = np.sum(~np.isnan(grasps[..., 0]), axis=-1)
    max_iou, success = match_grasps(
        grasps, det_count, gt_points, gt_count, threshold=iou_threshold, mode=iou_mode
    )
    return success, max_iou, grasps


def evaluate_batches(
    predict_fn: Callable[[np.ndarray], jax.Array],
    batches: Iterable[dict],
    *,
    num_grasps: int = 1,
    iou_mode: str = "raster",
    iou_threshold: float = IOU_THRESHOLD,
    progress=None,
    width_scale: float = WIDTH_SCALE,
    rank: str = "quality",
) -> EvalResult:
    """Runs ``predict_fn`` (image batch -> (B, H, W, 4)) over eval batches and scores them.

    Batches carry ``image``, ``gt_points``, ``gt_count``, ``index`` and optionally ``valid``
    (False on padding rows added to fill the last batch; those rows are not scored).
    """
    succ, ious, grasps, index, times = [], [], [], [], []
    for batch in batches:
        t0 = time.perf_counter()
        pred = jax.block_until_ready(predict_fn(batch["image"]))
        elapsed = time.perf_counter() - t0
        pred = np.asarray(pred)
        valid = np.asarray(batch.get("valid", np.ones(len(pred), bool)))
        if valid.any():  # per real image: padding rows cost time but are not images
            times.append(elapsed / int(valid.sum()))
        s, m, g = score_predictions(
            pred[valid],
            np.asarray(batch["gt_points"])[valid],
            np.asarray(batch["gt_count"])[valid],
            num_grasps=num_grasps,
            iou_mode=iou_mode,
            iou_threshold=iou_threshold,
            width_scale=width_scale,
            rank=rank,
        )
        succ.append(s)
        ious.append(m)
        grasps.append(g)
        index.append(np.asarray(batch["index"])[valid])
        if progress is not None:
            progress.update(int(valid.sum()))
    if not succ:
        raise ValueError("evaluation got no batches: the evaluation split is empty")
    # The first batch includes compilation; the median over the rest is the steady state.
    steady = times[1:] if len(times) > 1 else times
    return EvalResult(
        success=np.concatenate(succ),
        max_iou=np.concatenate(ious),
        grasps=np.concatenate(grasps),
        index=np.concatenate(index),
        latency_ms=1e3 * float(np.median(steady)) if steady else None,
    )


def evaluate_config(predict_fn, batches: Iterable[dict], config, progress=None) -> EvalResult:
    """:func:`evaluate_batches` with the protocol settings of ``config`` (a
    ``hmt_jax.config.Config``: num_grasps, iou_mode, iou_threshold, width_scale, rank)."""
    return evaluate_batches(
        predict_fn,
        batches,
        num_grasps=config.eval.num_grasps,
        iou_mode=config.eval.iou_mode,
        iou_threshold=config.eval.iou_threshold,
        progress=progress,
        width_scale=config.data.width_scale,
        rank=config.eval.rank,
    )


def protocol_summary(config) -> dict:
    """The evaluation protocol of ``config`` as the evaluation reports record it."""
    return {
        "num_grasps": config.eval.num_grasps,
        "iou_mode": config.eval.iou_mode,
        "iou_threshold": config.eval.iou_threshold,
        "angle_threshold_deg": 30,
        "width_scale": config.data.width_scale,
        "rank": config.eval.rank,
    }


def gather_results(result: EvalResult, shard: tuple[int, int]) -> EvalResult:
    """Every process's :class:`EvalResult` of its validation shard -> the whole split's.

    ``shard = (k, n)``: this process scored validation examples k, k + n, ... (as
    ``GraspTask.eval_batches(shard=...)`` yields them); the result is in the split's order,
    as one process scoring everything gives it. Every process must call this (a collective);
    with one process it returns ``result`` unchanged."""
    k, n = shard
    if n == 1:
        return result
    from jax.experimental import multihost_utils

    counts = np.asarray(multihost_utils.process_allgather(np.array([result.count]))).reshape(n)
    longest = int(counts.max())

    def gather(a):
        a = np.asarray(a)
        padded = np.zeros((longest, *a.shape[1:]), a.dtype)
        padded[: len(a)] = a
        return np.asarray(multihost_utils.process_allgather(padded))  # (n, longest, ...)

    total = int(counts.sum())
    pos = np.arange(total)
    proc, slot = pos % n, pos // n  # split example i was scored by process i % n
    fields = {
        name: gather(getattr(result, name))[proc, slot]
        for name in ("success", "max_iou", "grasps", "index")
    }
    return EvalResult(**fields, latency_ms=result.latency_ms)


def aggregate_folds(fold_summaries: list[dict]) -> dict:
    """Mean and spread of per-fold accuracy, and the pooled accuracy over all images."""
    accs = np.array([f["accuracy"] for f in fold_summaries], np.float64)
    correct = sum(f["correct"] for f in fold_summaries)
    count = sum(f["count"] for f in fold_summaries)
    return {
        "folds": len(fold_summaries),
        "accuracy_mean": float(accs.mean()),
        "accuracy_std": float(accs.std(ddof=1)) if len(accs) > 1 else 0.0,
        "accuracy_min": float(accs.min()),
        "accuracy_max": float(accs.max()),
        "pooled_accuracy": correct / count if count else float("nan"),
        "correct": int(correct),
        "count": int(count),
    }
