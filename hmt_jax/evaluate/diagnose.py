"""Why a trained model fails: failure causes, train vs validation, angle and opening errors.

    python -m hmt_jax.evaluate.diagnose --workdir runs/synthetic_grasp --figures 8
    python -m hmt_jax.evaluate.diagnose --checkpoint runs/x/best --train-examples 0 \\
        --out runs/x/diagnosis

On one checkpoint (default: the run's ``best``), scores the validation split and the first
``--train-examples`` training examples (un-augmented, as evaluation sees them) and writes
``diagnosis.json``, ``failures_NNN.png`` (predicted maps above the target maps of failing
validation scenes) and ``loss_terms.png`` (every loss term per round, from the run's
``metrics.jsonl``) to ``--out`` (default ``<run>/diagnosis``). Per split:

* ``causes``: each image's top-1 grasp classed by :func:`failure_cause` (success, no
  detection, wrong location, angle off, opening off, angle and opening off, position offset),
  and ``near_miss``: failures whose best IoU was within 0.05 below the run's threshold;
* ``on_object``: how often the top-1 centre lies on an object (datasets with a ``mask``);
* ``positive_pixels``: at the target's grasp pixels, the fraction whose predicted angle is
  within 30 degrees of the target's, the median angle error, and the median ratio of the
  predicted to the target opening;
* ``top1_opening``: the labelled opening of the grasp nearest each top-1 centre, its median
  and the accuracy per band of it (:data:`OPENING_BANDS` px): which grasps the top-1 picks.
  Wide openings leave the rectangle metric the least tolerance (its jaw is half the opening);
* ``target_maps`` (validation only): the accuracy of the split's own target maps scored as
  predictions, per quality drawing (``hmt_jax.grasp.targets.training_targets``): what
  perfect maps of each drawing would reach.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from hmt_jax import cli
from hmt_jax.config import ANGLE_THRESHOLD, IOU_THRESHOLD, QUALITY_TARGETS, WIDTH_SCALE
from hmt_jax.files import atomic_write_text
from hmt_jax.grasp.geometry import angle_difference, grasp_to_points, points_to_grasp
from hmt_jax.grasp.iou import rect_iou

CAUSES = (
    "success",
    "no detection",
    "wrong location",
    "angle off",
    "opening off",
    "angle and opening off",
    "position offset",
)


# Bands of the labelled opening (px) for ``top1_opening``: [0, 40), [40, 60), [60, 80), >= 80.
OPENING_BANDS = (40.0, 60.0, 80.0)


def nearest_label_opening(det: np.ndarray, gt_points: np.ndarray) -> float:
    """det: (5,) ``[row, col, angle, length, width]``; gt_points (M, 4, 2) -> the opening (px)
    of the label whose centre is nearest the detection's (NaN without a detection)."""
    if np.isnan(det[0]) or not len(gt_points):
        return float("nan")
    centre, _, length, _ = points_to_grasp(np.asarray(gt_points, np.float64), integer_center=False)
    return float(length[np.argmin(np.hypot(*(centre - np.asarray(det[:2], np.float64)).T))])


def opening_bands(openings, success) -> dict:
    """(N,) labelled openings at the top-1 (NaN: none) and (N,) success -> the median opening
    and, per band of :data:`OPENING_BANDS`, the count and accuracy."""
    openings, success = np.asarray(openings, np.float64), np.asarray(success, bool)
    edges = (0.0, *OPENING_BANDS, np.inf)
    bands = {}
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        name = f">= {lo:g}" if np.isinf(hi) else f"{lo:g}-{hi:g}"
        m = (openings >= lo) & (openings < hi)
        bands[name] = {
            "count": int(m.sum()),
            "accuracy": float(success[m].mean()) if m.any() else None,
        }
    known = openings[~np.isnan(openings)]
    return {"median_px": float(np.median(known)) if known.size else None, "bands": bands}


def failure_cause(
    det: np.ndarray,
    gt_points: np.ndarray,
    *,
    on_object: bool | None = None,
    threshold: float = IOU_THRESHOLD,
) -> str:
    """The cause of one image's top-1 result, by counterfactual edits of the detection.

    det: (5,) ``[row, col, angle, length, width]`` (NaN: none); gt_points: (M, 4, 2).
    A failure is "wrong location" when its centre is off every object (``on_object`` False)
    or, without a mask, farther than half the longest label from every label centre; else it
    is "angle off" when taking some label's angle would make it succeed, "opening off" when
    taking some label's opening (and the evaluator's jaw, half of it) would, "angle and
    opening off" when only both would, and "position offset" otherwise (the rectangle has the
    label's shape but sits too far from it)."""
    if np.isnan(det[0]):
        return "no detection"
    gt = np.asarray(gt_points, np.float64)
    centre, angle, length, width = points_to_grasp(gt, integer_center=False)  # (M, 2), (M,)...
    row = np.asarray(det, np.float64)

    def success(angles, lengths, widths):
        pts = grasp_to_points(np.broadcast_to(row[:2], centre.shape), angles, lengths, widths)
        return bool(np.any(rect_iou(pts, gt) > threshold))

    m = len(gt)
    own = (np.full(m, row[2]), np.full(m, row[3]), np.full(m, row[4]))
    if success(*own):
        return "success"
    far = np.min(np.hypot(*(centre - row[:2]).T)) > 0.5 * np.max(length)
    if on_object is False or (on_object is None and far):
        return "wrong location"
    if success(angle, own[1], own[2]):
        return "angle off"
    if success(own[0], length, length / 2):
        return "opening off"
    if success(angle, length, length / 2):
        return "angle and opening off"
    return "position offset"


def positive_pixel_errors(
    angle: np.ndarray, width: np.ndarray, target: np.ndarray, width_scale: float = WIDTH_SCALE
) -> dict:
    """angle, width (N, H, W) post-processed maps (rad, px); target (N, H, W, 4) training
    targets -> angle and opening errors over the target's grasp pixels."""
    pos = target[..., 0] > 0
    if not pos.any():
        return {"pixels": 0}
    t_angle = 0.5 * np.arctan2(target[..., 2], target[..., 1])
    err = np.abs(angle_difference(angle[pos], t_angle[pos]))
    t_open = target[..., 3][pos] * width_scale
    ratio = width[pos] / np.maximum(t_open, 1e-6)
    return {
        "pixels": int(pos.sum()),
        "angle_within_30deg": float(np.mean(err <= ANGLE_THRESHOLD)),
        "angle_error_median_deg": float(np.degrees(np.median(err))),
        "opening_ratio_median": float(np.median(ratio)),
    }


def _target_figure(rgb, target, width_scale=WIDTH_SCALE) -> np.ndarray:
    """The target maps in :func:`grasp_figure`'s layout (quality, angle, width)."""
    from hmt_jax.figures import grasp_figure

    angle = 0.5 * np.arctan2(target[..., 2], target[..., 1])
    angle = np.where(target[..., 0] > 0, angle, np.nan)
    return grasp_figure(
        rgb,
        target[..., 0],
        angle,
        target[..., 3] * width_scale,
        np.zeros((0, 4, 2)),
        None,
        title="targets",
    )


def _masks_for(task, indices, source=None) -> dict[int, np.ndarray] | None:
    """Object label maps of ``indices`` in the evaluation frame, or None without masks."""
    from hmt_jax.data import transforms

    source = task.source if source is None else source
    out = {}
    for i in indices:
        ex = source[int(i)]
        if "mask" not in ex:
            return None
        mask = ex["mask"]
        if isinstance(mask, bytes):
            mask = cv2.imdecode(np.frombuffer(mask, np.uint8), cv2.IMREAD_UNCHANGED)
        mask = np.asarray(mask).reshape(mask.shape[:2])
        pts = np.asarray(ex["grasps"], np.float64)
        a = transforms.protocol_affine(task.protocol, mask.shape, pts)
        s = task.protocol.size
        out[int(i)] = cv2.warpAffine(
            mask, a, (s, s), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT
        )
    return out


def _on_object(masks, index: int, d) -> bool | None:
    """Whether detection ``d``'s centre lies on an object of scene ``index``'s mask (None: no
    masks, or no detection)."""
    if masks is None or np.isnan(d[0]):
        return None
    mask = masks[index]
    r, c = (int(np.clip(v, 0, s - 1)) for v, s in zip(d[:2], mask.shape, strict=True))
    return bool(mask[r, c] > 0)


def _score_target_maps(hits: dict, gt_points, gt_count, shape, match: dict) -> None:
    """Adds to ``hits[quality]`` the successes of each quality drawing's perfect maps of the
    batch, scored as one batch of predictions."""
    from hmt_jax.grasp.metric import score_predictions
    from hmt_jax.grasp.targets import training_targets

    for quality in hits:
        perfect = training_targets(gt_points, gt_count, shape, quality=quality)
        hits[quality] += int(score_predictions(perfect, gt_points, gt_count, **match)[0].sum())


def diagnose_split(
    fwd,
    task,
    *,
    figures: int = 0,
    out_dir: Path | None = None,
    name="val",
    target_maps: bool = False,
    rank: str = "quality",
    iou_threshold: float = IOU_THRESHOLD,
    iou_mode: str = "raster",
):
    """Scores ``task``'s validation split with ``fwd`` (image batch -> (B, H, W, 4)) and
    classifies every result, its peaks ranking ``rank`` (``Config.eval.rank``) and a match needing
    ``iou_threshold`` (``Config.eval.iou_threshold``, ``iou_mode``: the run's own metric);
    ``target_maps``: also scores the split's own target maps (ranked by quality), per quality
    drawing. -> (summary dict, figure paths)."""
    from hmt_jax.figures import batch_grasp_figure, save_png
    from hmt_jax.grasp.metric import maps_from_prediction, score_predictions
    from hmt_jax.grasp.targets import training_targets

    causes = dict.fromkeys(CAUSES, 0)
    near_miss, on_object, with_mask, count = 0, 0, 0, 0
    match = dict(iou_threshold=iou_threshold, iou_mode=iou_mode)
    angles, widths, targets, paths = [], [], [], []
    openings, successes = [], []
    target_hits = dict.fromkeys(QUALITY_TARGETS, 0)
    for batch in task.eval_batches():
        pred = np.asarray(fwd(batch["image"]))
        valid = np.asarray(batch["valid"])
        success, max_iou, det = score_predictions(
            pred, batch["gt_points"], batch["gt_count"], num_grasps=1, rank=rank, **match
        )
        q, angle, width = maps_from_prediction(pred)
        masks = _masks_for(task, batch["index"][valid])
        gt_points, gt_count = batch["gt_points"][valid], batch["gt_count"][valid]
        if target_maps:
            _score_target_maps(target_hits, gt_points, gt_count, pred.shape[1:3], match)
        for i in np.flatnonzero(valid):
            n = int(batch["gt_count"][i])
            gt = batch["gt_points"][i][:n]
            target = training_targets(
                gt, n, pred.shape[1:3], quality=getattr(task, "quality_target", "binary")
            )
            angles.append(angle[i])
            widths.append(width[i])
            targets.append(target)
            d = det[i, 0]
            openings.append(nearest_label_opening(d, gt))
            successes.append(bool(success[i]))
            on = _on_object(masks, int(batch["index"][i]), d)
            if on is not None:
                on_object, with_mask = on_object + on, with_mask + 1
            cause = (
                "success"
                if success[i]
                else failure_cause(d, gt, on_object=on, threshold=iou_threshold)
            )
            causes[cause] += 1
            near_miss += (not success[i]) and iou_threshold - 0.05 < max_iou[i, 0] <= iou_threshold
            count += 1
            if cause != "success" and out_dir is not None and len(paths) < figures:
                top = batch_grasp_figure(batch, i, q[i], angle[i], width[i], d, note=cause)
                panel = np.concatenate([top, _target_figure(batch["rgb"][i], target)], axis=0)
                path = out_dir / f"failures_{name}_{len(paths):03d}.png"
                paths.append(str(save_png(path, panel)))
    summary = {
        "count": count,
        "accuracy": causes["success"] / max(count, 1),
        "causes": causes,
        "near_miss": int(near_miss),
        "on_object": on_object / with_mask if with_mask else None,
        "positive_pixels": positive_pixel_errors(
            np.stack(angles), np.stack(widths), np.stack(targets)
        ),
        "top1_opening": opening_bands(openings, successes),
    }
    if target_maps:
        summary["target_maps"] = {k: v / max(count, 1) for k, v in target_hits.items()}
    return summary, paths


def loss_terms_figure(metrics: list[dict]) -> np.ndarray:
    """Every ``train_*`` loss term and the validation accuracy per round -> RGB curve panel."""
    from hmt_jax.figures import curves_figure

    # Over every row: an epoch whose steps were all skipped has no terms (NaN there).
    keys = sorted({k for m in metrics for k in m if k.startswith("train_") and k != "train_loss"})
    series = {k[6:]: [m.get(k) for m in metrics] for k in keys}
    return curves_figure(
        [m["epoch"] for m in metrics],
        {"loss terms (log)": series, "val accuracy": {"val": [m["val_accuracy"] for m in metrics]}},
        log={"loss terms (log)"},
        ylim={"val accuracy": (0.0, 1.0)},
    )


def diagnose(
    path: str | Path,
    *,
    train_examples: int = 200,
    figures: int = 8,
    out_dir: str | Path | None = None,
) -> dict:
    """Diagnoses the best checkpoint of run folder (or checkpoint) ``path``; see the module
    docstring. -> the dict written to ``diagnosis.json``."""
    from flax import nnx

    from hmt_jax.data import make_task
    from hmt_jax.evaluate.trained import find_checkpoints, run_folder
    from hmt_jax.figures import save_png
    from hmt_jax.train.checkpoints import load_model

    path = Path(path)
    found = find_checkpoints(path)  # before anything is written: a bad path leaves no folder
    if len(found) > 1:
        raise ValueError(
            f"{path}: a cross-validation run of {len(found)} folds: diagnose one of them, "
            f"e.g. --checkpoint {found[0][1]}"
        )
    ckpt = found[0][1]
    run = run_folder(path, ckpt)  # its split files, metrics.jsonl
    model, config = load_model(ckpt)
    task = make_task(config, workdir=run)
    out_dir = Path(out_dir) if out_dir else run / "diagnosis"
    out_dir.mkdir(parents=True, exist_ok=True)
    jit_fwd = nnx.jit(lambda m, x: m(x))

    def fwd(x):
        return jit_fwd(model, x)

    report = {"checkpoint": str(ckpt), "config": config.to_dict()}
    # The run's own ranking and match rule (the rectangle metric's IoU threshold and mode).
    metric = dict(
        rank=config.eval.rank,
        iou_threshold=config.eval.iou_threshold,
        iou_mode=config.eval.iou_mode,
    )
    report["val"], val_figs = diagnose_split(
        fwd, task, figures=figures, out_dir=out_dir, target_maps=True, **metric
    )
    if train_examples:
        source = task.source if task.train_source is None else task.train_source
        train_task = dataclasses.replace(
            task, source=source, val_indices=task.train_indices[:train_examples]
        )
        report["train"], _ = diagnose_split(fwd, train_task, name="train", **metric)
    report["figures"] = val_figs
    metrics_path = run / "metrics.jsonl"
    if metrics_path.exists():
        metrics = [json.loads(x) for x in metrics_path.read_text().splitlines() if x]
        if metrics:
            report["loss_terms_figure"] = str(
                save_png(out_dir / "loss_terms.png", loss_terms_figure(metrics))
            )
    atomic_write_text(out_dir / "diagnosis.json", json.dumps(report, indent=2))
    return report


def _print(report: dict) -> None:
    for split in ("val", "train"):
        if split not in report:
            continue
        r = report[split]
        causes = ", ".join(f"{k} {v}" for k, v in r["causes"].items() if v)
        print(
            f"{split}: {100 * r['accuracy']:.1f}% of {r['count']} ({causes}); "
            f"near misses {r['near_miss']}"
        )
        if r["on_object"] is not None:
            print(f"  top-1 centre on an object: {100 * r['on_object']:.1f}%")
        p = r["positive_pixels"]
        if p.get("pixels"):
            print(
                f"  at grasp pixels: angle within 30 deg {100 * p['angle_within_30deg']:.1f}%, "
                f"median angle error {p['angle_error_median_deg']:.1f} deg, "
                f"opening predicted/labelled {p['opening_ratio_median']:.2f}"
            )
        o = r["top1_opening"]
        if o["median_px"] is not None:
            bands = ", ".join(
                f"{k} px: {b['count']}"
                + (f" ({100 * b['accuracy']:.0f}%)" if b["accuracy"] is not None else "")
                for k, b in o["bands"].items()
            )
            print(f"  labelled opening at the top-1: median {o['median_px']:.0f} px; {bands}")
        if "target_maps" in r:
            maps = ", ".join(f"{k} {100 * v:.1f}%" for k, v in r["target_maps"].items())
            print(f"  the split's own target maps scored as predictions: {maps}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="a run folder written by train.py")
    src.add_argument("--checkpoint", help="one checkpoint folder (e.g. RUN/best)")
    p.add_argument("--train-examples", type=int, default=200, help="0: validation only")
    p.add_argument("--figures", type=int, default=8, help="PNGs of failing validation scenes")
    p.add_argument("--out", help="output folder (default: <run>/diagnosis)")
    cli.add_debug_flag(p)
    args = p.parse_args(argv)
    report = diagnose(
        args.workdir or args.checkpoint,
        train_examples=args.train_examples,
        figures=args.figures,
        out_dir=args.out,
    )
    _print(report)
    print(f"report: {Path(report['figures'][0]).parent if report['figures'] else args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m hmt_jax.evaluate.diagnose"))
