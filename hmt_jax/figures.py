"""PNG figures in the paper's style: grasps on the RGB image, then quality, angle and width maps.

Drawn with OpenCV (already a dependency) so that no plotting library is needed on a robot.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hmt_jax.config import WIDTH_SCALE
from hmt_jax.files import atomic_write_bytes

GT_COLOUR = (0, 200, 0)  # RGB
PRED_COLOUR = (230, 30, 30)
PRED_JAW_COLOUR = (30, 30, 230)


def colourise(m: np.ndarray, lo: float, hi: float, colormap=cv2.COLORMAP_JET) -> np.ndarray:
    """(H, W) float -> (H, W, 3) uint8 RGB with a fixed range so figures are comparable."""
    m = np.nan_to_num(np.asarray(m, np.float32), nan=lo)
    scaled = np.clip((m - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    bgr = cv2.applyColorMap((255 * scaled).astype(np.uint8), colormap)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def polylines(img: np.ndarray, points: np.ndarray, colour, thickness=1):
    """points (M, 4, 2) in (row, col) -> closed polygons drawn on img (RGB, in place)."""
    for rect in np.asarray(points, np.float64):
        if not np.all(np.isfinite(rect)):
            continue
        xy = np.round(rect[:, ::-1]).astype(np.int32).reshape(-1, 1, 2)  # (col, row) for cv2
        cv2.polylines(img, [xy], True, colour, thickness, lineType=cv2.LINE_AA)


def grasp_figure(rgb, q, angle, width, pred_points, gt_points=None, title: str = "") -> np.ndarray:
    """rgb (H, W, 3) uint8; q, angle, width (H, W); pred_points (k, 4, 2); gt_points (M, 4, 2).

    Returns an (H + 18, 4 W, 3) uint8 RGB panel: image with ground truth (green) and predicted
    (red, jaws blue) rectangles, quality in [0, 1], angle in [-pi/2, pi/2], width in [0, 150].
    """
    rgb = np.ascontiguousarray(np.asarray(rgb, np.uint8)).copy()
    h, w = rgb.shape[:2]
    if gt_points is not None:
        polylines(rgb, gt_points, GT_COLOUR)
    polylines(rgb, pred_points, PRED_COLOUR, 2)
    for rect in np.asarray(pred_points, np.float64):  # mark the jaws (edges p1-p2, p3-p0)
        if np.all(np.isfinite(rect)):
            for a, b in ((1, 2), (3, 0)):
                pa = tuple(int(v) for v in np.round(rect[a, ::-1]))
                pb = tuple(int(v) for v in np.round(rect[b, ::-1]))
                cv2.line(rgb, pa, pb, PRED_JAW_COLOUR, 2, lineType=cv2.LINE_AA)
    panels = [
        rgb,
        colourise(q, 0.0, 1.0),
        colourise(angle, -np.pi / 2, np.pi / 2, cv2.COLORMAP_HSV),
        colourise(width, 0.0, WIDTH_SCALE),
    ]
    labels = ["grasps" + (f" {title}" if title else ""), "quality", "angle", "width"]
    out = []
    for p, label in zip(panels, labels, strict=True):
        head = np.full((18, w, 3), 255, np.uint8)
        cv2.putText(head, label, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(np.concatenate([head, p[:h, :w]], axis=0))
    return np.concatenate(out, axis=1)


def batch_grasp_figure(batch, i: int, q, angle, width, det, note: str = "") -> np.ndarray:
    """:func:`grasp_figure` of row ``i`` of an evaluation batch (``rgb``, ``gt_points``,
    ``gt_count``, ``index``), with that row's maps q, angle, width (H, W) and detections
    det (k, 5) ``[row, col, angle, length, width]`` (NaN rows: none). Titled ``#<index>``
    and ``note``."""
    from hmt_jax.grasp.match import detection_points

    det = np.asarray(det, np.float64).reshape(-1, 5)
    det = det[~np.isnan(det[:, 0])]
    pts = detection_points(det) if len(det) else np.zeros((0, 4, 2))
    gt = batch["gt_points"][i][: int(batch["gt_count"][i])]
    title = f"#{int(batch['index'][i])}" + (f" {note}" if note else "")
    return grasp_figure(batch["rgb"][i], q, angle, width, pts, gt, title=title)


def save_png(path: str | Path, rgb_image: np.ndarray) -> Path:
    path = Path(path)
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb_image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed for an image of shape {rgb_image.shape}")
    return atomic_write_bytes(path, png.tobytes())


_SERIES_COLOURS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
]


def _curve_panel(x, series: dict, title: str, log: bool, ylim=None, size=(360, 260)):
    """One panel: every series of ``series`` ({label: values per x}) against ``x``; the y
    range is the data's, or ``ylim`` (lo, hi)."""
    w, h = size
    left, right, top, bottom = 52, 16, 22, 30
    img = np.full((h, w, 3), 255, np.uint8)
    x = np.asarray(x, np.float64)
    vals = {k: np.asarray(v, np.float64) for k, v in series.items()}
    # An empty panel draws its frame (a run whose epochs so far have no loss terms).
    finite = np.concatenate(
        [np.zeros(0)] + [v[np.isfinite(v) & ((v > 0) | (not log))] for v in vals.values()]
    )
    if not finite.size:
        finite = np.array([0.0, 1.0])
    lo, hi = (float(finite.min()), float(finite.max())) if ylim is None else ylim
    tf = np.log10 if log else (lambda v: v)
    if log:
        lo, hi = max(lo, 1e-12), max(hi, 1e-12)
    ylo, yhi = tf(lo), tf(hi)
    if yhi - ylo < 1e-12:
        ylo, yhi = ylo - 0.5, yhi + 0.5
    xlo, xhi = float(x.min()), float(x.max()) if len(x) > 1 else float(x.min()) + 1

    def px(xv, yv):
        u = left + (xv - xlo) / max(xhi - xlo, 1e-12) * (w - left - right)
        v = top + (1 - (tf(yv) - ylo) / (yhi - ylo)) * (h - top - bottom)
        return int(round(u)), int(round(v))

    black, font = (0, 0, 0), cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (left, top), (w - right, h - bottom), black, 1)
    cv2.putText(img, title, (left, 15), font, 0.42, black, 1, cv2.LINE_AA)
    for yv, ty in ((hi, top + 4), (lo, h - bottom)):
        cv2.putText(img, f"{yv:.3g}", (2, ty), font, 0.35, black, 1, cv2.LINE_AA)
    for xv, tx in ((xlo, left - 4), (xhi, w - right - 14)):
        cv2.putText(img, f"{xv:g}", (tx, h - bottom + 13), font, 0.35, black, 1, cv2.LINE_AA)
    cv2.putText(img, "round", ((w - 30) // 2, h - 4), font, 0.35, black, 1, cv2.LINE_AA)
    for k, (label, v) in enumerate(vals.items()):
        colour = _SERIES_COLOURS[k % len(_SERIES_COLOURS)]
        ok = np.isfinite(v) & ((v > 0) if log else True)
        pts = [px(a, b) for a, b in zip(x[ok], v[ok], strict=True)]
        for a, b in zip(pts, pts[1:], strict=False):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 2, colour, -1, cv2.LINE_AA)
        ty = top + 14 + 13 * k
        cv2.putText(img, label, (left + 6, ty), font, 0.35, colour, 1, cv2.LINE_AA)
    return img


def curves_figure(x, panels: dict[str, dict[str, list]], log=(), ylim=None) -> np.ndarray:
    """Per-round curves side by side: ``panels`` maps a title to {label: values per x}; titles
    in ``log`` get a log y axis, titles in ``ylim`` ({title: (lo, hi)}) a fixed range.
    -> (260, 360 * len(panels), 3) uint8 RGB."""
    ylim = ylim or {}
    return np.concatenate(
        [_curve_panel(x, s, t, t in log, ylim.get(t)) for t, s in panels.items()], axis=1
    )


def learning_curve_figure(metrics: list[dict]) -> np.ndarray:
    """A run's ``metrics.jsonl`` records -> train loss and validation accuracy per round."""
    x = [m["epoch"] for m in metrics]
    return curves_figure(
        x,
        {
            "train loss (log)": {"train loss": [m["train_loss"] for m in metrics]},
            "val grasp accuracy": {"val": [m["val_accuracy"] for m in metrics]},
        },
        log={"train loss (log)"},
        ylim={"val grasp accuracy": (0.0, 1.0)},
    )
