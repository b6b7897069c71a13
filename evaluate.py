"""Evaluate trained checkpoints with the rectangle metric (top-1, 30 degrees, IoU > 0.25).

    python evaluate.py --workdir runs/synthetic_grasp --figures 8
    python evaluate.py --checkpoint runs/cornell/fold_0/best --iou-mode polygon
    python evaluate.py --weights grconvnet3_cornell_rgbd_ch16.npz --model grconvnet \
        --dataset jacquard --manual-dir DIR --protocol reference --subset all --out OUT

Prints accuracy per fold and overall with counts, the median forward latency per image on
the device used, and writes ``eval_report.json`` and N PNG figures (grasps on the RGB image
beside the quality, angle and width maps). The logic is ``hmt_jax.evaluate.trained.evaluate``;
a pretrained weights file (``--weights``, e.g. the authors' GR-ConvNet) is scored by
``hmt_jax.evaluate.pretrained.evaluate_weights``, with ``per_image`` results in the report.
"""

from __future__ import annotations

import argparse
import sys

from hmt_jax import cli
from hmt_jax.config import DATASET_DEFAULTS, add_config_flags

# The Config fields evaluate.py overrides in the run's stored config (their flags:
# hmt_jax.config.add_config_flags).
EVAL_FLAGS = (
    "dataset_config", "manual_dir", "data_dir", "split", "num_grasps", "iou_mode",
    "width_scale", "rank",
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="a run folder written by train.py")
    src.add_argument("--checkpoint", help="one checkpoint folder (e.g. RUN/best)")
    src.add_argument("--weights", help="a pretrained weights file (.npz, hmt_jax.models.weights)")
    p.add_argument("--dataset", choices=tuple(DATASET_DEFAULTS), help="evaluate on another dataset")
    p.add_argument("--figures", type=int, default=0, help="write N PNG figures")
    p.add_argument("--out", help="output folder (default: <workdir>/eval)")
    cli.add_debug_flag(p)
    p.add_argument("--model", choices=("grconvnet",), help="--weights: the network it holds")
    p.add_argument(
        "--protocol",
        choices=("default", "reference"),
        default="default",
        help="--weights: ours, or GR-ConvNet's own Jacquard evaluation (docs/evaluation.md)",
    )
    p.add_argument(
        "--subset", choices=("val", "all"), default="val", help="--weights: split or every view"
    )
    add_config_flags(
        p,
        EVAL_FLAGS,
        help={
            "width_scale": "opening px = width output x this (trained with; 150)",
            "rank": "what the top-k peaks rank (default: the run's; quality for --weights)",
        },
    )
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.weights is None and (args.model or args.protocol != "default" or args.subset != "val"):
        p.error("--model, --protocol and --subset apply to --weights")

    from hmt_jax.evaluate.trained import evaluate

    overrides = {"dataset": args.dataset, **{f: getattr(args, f) for f in EVAL_FLAGS}}
    if args.weights:
        report = _evaluate_weights(p, args, overrides)
    else:
        report = evaluate(
            args.workdir or args.checkpoint,
            overrides=overrides,
            figures=args.figures,
            out_dir=args.out,
        )
    for f in report["per_fold"]:
        name = "all" if f["fold"] is None else f"fold {f['fold']}"
        step = f"  (checkpoint step {f['step']})" if f.get("step") is not None else ""
        print(f"{name:>8}: {100 * f['accuracy']:.2f}%  ({f['correct']}/{f['count']}){step}")
    print(
        f"overall: {100 * report['accuracy_mean']:.2f}% +- {100 * report['accuracy_std']:.2f} "
        f"over {report['folds']} fold(s); pooled {100 * report['pooled_accuracy']:.2f}% "
        f"({report['correct']}/{report['count']})"
    )
    lat = report["latency"]
    print(f"latency: {lat['median_ms']:.1f} ms per image (median, batch 1) on {lat['device']}")
    if report["figures"]:
        print(f"figures: {len(report['figures'])} PNG in {report['figures'][0].rsplit('/', 1)[0]}")
    return 0


def _evaluate_weights(p, args, overrides) -> dict:
    from hmt_jax.data.raw import DataFileError
    from hmt_jax.evaluate.pretrained import EvaluateWeightsError, evaluate_weights
    from hmt_jax.models.weights import WeightsFileError

    if not args.out:
        p.error("--weights needs --out (there is no run folder to write into)")
    try:
        return evaluate_weights(
            args.weights,
            model=args.model or "grconvnet",
            protocol=args.protocol,
            subset=args.subset,
            overrides=overrides,
            figures=args.figures,
            out_dir=args.out,
        )
    except (WeightsFileError, EvaluateWeightsError, DataFileError, FileNotFoundError) as e:
        p.exit(2, f"{p.prog}: error: {e}\n")


if __name__ == "__main__":
    sys.exit(cli.run(main))
