"""Evaluate a pretrained weights file (no run folder): what ``evaluate.py --weights`` calls.

    python evaluate.py --weights grconvnet3_cornell_rgbd_ch16.npz --model grconvnet \\
        --dataset jacquard --manual-dir DIR --protocol reference --subset all --out OUT

Protocols (docs/evaluation.md):

- ``default``: ours, as for every checkpoint: the TFDS build of the dataset
  (``hmt_jax.data.make_task``), our transforms (``hmt_jax.data.transforms``), the network's
  width output times ``--width-scale`` (the scale it was trained with), top-k and the
  rectangle metric;
- ``reference``: GR-ConvNet's own Jacquard evaluation, exactly: its ``JacquardDataset``
  input read from the raw files under ``--manual-dir``
  (``hmt_jax.data.jacquard_reference``), its post-processing with the width x 150 whatever
  the network was trained with, top-1 and ``max_iou > 0.25``. Jacquard only.

``subset``: ``val`` the validation split (default: ours from the dataset's split settings;
reference: the last 10% of the sorted views, as its ``evaluate.py``), ``all`` every view.
``OUT/eval_report.json`` holds the summary (the keys of a checkpoint's report) and
``per_image``: ``{"name", "success", "max_iou", "grasp"}`` per scored view, where name is the
dataset's image id (Jacquard: ``<k>_<object>`` as in its file names), ``max_iou`` the best
IoU of the top-k grasps with any ground-truth rectangle (null: no grasp detected) and
``grasp`` the top-1 ``[row, col, angle, opening, jaw]`` in input pixels (null: none).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from hmt_jax.config import WIDTH_SCALE, Config
from hmt_jax.grasp.metric import aggregate_folds, evaluate_config, protocol_summary

PROTOCOLS = ("default", "reference")
# One jitted forward for every call: networks of the same architecture share its programs.
_forward = nnx.jit(lambda m, x: m(x))
SUBSETS = ("val", "all")


class EvaluateWeightsError(ValueError):
    """Flags that do not fit together (e.g. --protocol reference with --num-grasps 5)."""


def _reference_data(config: Config, subset: str, overrides: dict):
    from hmt_jax.data.jacquard_reference import ReferenceJacquard

    if config.data.dataset != "jacquard":
        raise EvaluateWeightsError(
            f"--protocol reference reproduces GR-ConvNet's Jacquard evaluation: use --dataset "
            f"jacquard, not {config.data.dataset!r} (or --protocol default)"
        )
    if not config.data.manual_dir:
        raise EvaluateWeightsError("--protocol reference reads the raw views: give --manual-dir")
    wrong = {
        "--dataset-config": (config.data.dataset_config, (None, "perfect"), "perfect depth"),
        "--num-grasps": (overrides.get("num_grasps"), (None, 1), "top-1"),
        "--iou-mode": (overrides.get("iou_mode"), (None, "raster"), "raster IoU"),
        "--width-scale": (overrides.get("width_scale"), (None, WIDTH_SCALE), "width x 150"),
        "--rank": (overrides.get("rank"), (None, "quality"), "quality ranking"),
    }
    for flag, (value, allowed, what) in wrong.items():
        if value not in allowed:
            raise EvaluateWeightsError(
                f"{flag} {value}: the reference protocol is the reference's {what}; use "
                "--protocol default for other settings"
            )
    data = ReferenceJacquard(
        Path(config.data.manual_dir),
        modality=config.model.modality,
        output_size=config.model.image_size,
        subset=subset,
        train_fraction=1.0 - config.data.val_fraction,
        eval_batch_size=config.eval.eval_batch_size,
    )
    return data, data.names


def _default_data(config: Config, subset: str, out_dir: Path):
    from hmt_jax.data import make_task

    task = make_task(config, workdir=out_dir)
    if subset == "all":
        every = np.sort(np.concatenate([task.train_indices, task.val_indices]))
        task = dataclasses.replace(task, val_indices=every)
    return task, task.records["image_id"]


def per_image_records(result, names) -> list[dict]:
    """One ``{"name", "success", "max_iou", "grasp"}`` per scored image (module doc)."""
    out = []
    for idx, ok, ious, grasps in zip(
        result.index, result.success, result.max_iou, result.grasps, strict=True
    ):
        found = ~np.isnan(grasps[:, 0])
        out.append(
            {
                "name": str(names[int(idx)]),
                "success": bool(ok),
                "max_iou": float(np.max(ious[found])) if found.any() else None,
                "grasp": [float(v) for v in grasps[0]] if found[0] else None,
            }
        )
    return out


def evaluate_weights(
    weights: str | Path,
    *,
    model: str = "grconvnet",
    protocol: str = "default",
    subset: str = "val",
    overrides: dict | None = None,
    figures: int = 0,
    out_dir: str | Path,
) -> dict:
    """Scores a weights file on a dataset; writes ``out_dir/eval_report.json`` (+ figures).

    ``overrides``: Config fields (dataset, dataset_config, manual_dir, data_dir, split,
    num_grasps, iou_mode, width_scale, ...); None values are ignored."""
    from hmt_jax.evaluate.trained import measure_latency, write_figures
    from hmt_jax.models.weights import load_weights_model

    if protocol not in PROTOCOLS:
        raise EvaluateWeightsError(f"--protocol {protocol!r}: choose from {PROTOCOLS}")
    if subset not in SUBSETS:
        raise EvaluateWeightsError(f"--subset {subset!r}: choose from {SUBSETS}")
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    net, config, arch = load_weights_model(weights, model, **overrides)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if protocol == "reference":
        data, names = _reference_data(config, subset, overrides)
    else:
        data, names = _default_data(config, subset, out_dir)
    with tqdm(total=data.val_size, desc=f"evaluate {Path(weights).name}", unit="img") as bar:
        result = evaluate_config(
            lambda x: _forward(net, x),
            data.eval_batches(pad_to_multiple=config.eval.eval_batch_size),
            config,
            progress=bar,
        )
    fold = {"fold": None, "checkpoint": str(weights), **result.summary()}
    report = {
        "weights": str(weights),
        "model": model,
        "architecture": arch.to_dict(),
        "dataset": config.data.dataset,
        "subset": subset,
        "per_fold": [fold],
        **aggregate_folds([fold]),
        "latency": measure_latency(net, config, repeats=5, warmup=1),
        "figures": write_figures(net, config, data, figures, out_dir) if figures else [],
        "protocol": {"name": protocol, **protocol_summary(config)},
        "per_image": per_image_records(result, names),
    }
    (out_dir / "eval_report.json").write_text(json.dumps(report, indent=2))
    return report
