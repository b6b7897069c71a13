"""Train HMT-Grasp (or a baseline) and report the validation grasp accuracy.

    python train.py                                   # embedded synthetic default, small preset
    python train.py --dataset cornell --manual-dir ~/data/cornell       # 5-fold, paper settings
    python train.py --dataset jacquard --manual-dir ~/data/jacquard --preset paper
    python train.py --model grconvnet --init-weights grconvnet3_cornell_rgbd_ch16.npz \
        --width-scale 112 --lr 1e-4                   # fine-tune the authors' GR-ConvNet

The per-dataset defaults are the paper's (``hmt_jax.config.DATASET_DEFAULTS``); every flag
overrides them. Rerunning the same command resumes from the latest checkpoint in --workdir
(with other settings it is refused unless --allow-changed-config); Ctrl-C stops after the
current step with a checkpoint. The logic lives in ``hmt_jax.train_lib.train_and_evaluate``.
"""

from __future__ import annotations

import argparse
import json
import sys

from hmt_jax import cli
from hmt_jax.config import (
    DATASET_DEFAULTS,
    IOU_MODES,
    LOSS_WEIGHTINGS,
    LR_SCHEDULES,
    MODALITIES,
    MODELS,
    PRESETS,
    QUALITY_TARGETS,
    RANKINGS,
    SCAN_IMPLS,
    SPLITS,
    Config,
)


def parse_args(argv=None) -> tuple[Config, str]:
    config, workdir, _ = parse_command(argv)
    return config, workdir


def parse_command(argv=None) -> tuple[Config, str, dict]:
    """-> (config, workdir, options of the run: ``allow_changed_config``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--dataset", default="synthetic_grasp", choices=tuple(DATASET_DEFAULTS))
    p.add_argument("--dataset-config", help="TFDS builder config (e.g. jacquard: perfect|stereo)")
    p.add_argument("--manual-dir", help="folder holding the downloaded raw dataset")
    p.add_argument(
        "--data-dir", help="where built TFDS datasets are kept (default: <workdir>/../tfds)"
    )
    p.add_argument("--modality", choices=MODALITIES)
    p.add_argument("--split", choices=SPLITS, help="image-wise or object-wise split")
    p.add_argument("--fold", type=int, help="train only this fold (0-based) of --folds")
    p.add_argument("--folds", type=int, help="k of k-fold cross-validation (1: one split)")
    p.add_argument("--model", choices=MODELS)
    p.add_argument("--preset", choices=PRESETS)
    p.add_argument(
        "--scan-impl", choices=SCAN_IMPLS, help="selective-scan implementation (default auto)"
    )
    for part, what in (
        ("cnn", "the CNN encoder branch"),
        ("transformer", "the Swin Transformer branch"),
        ("mamba", "the Mamba (VSS) branch"),
        ("skips", "the decoder's skip connections"),
    ):
        p.add_argument(
            f"--no-{part}",
            dest=f"use_{part}",
            action="store_const",
            const=False,
            help=f"HMT ablation: without {what}",
        )
    p.add_argument("--d-state", type=int, help="HMT: SSM state size (default: the preset's)")
    p.add_argument(
        "--ssm-expand", type=int, help="HMT: VSS inner width / block width (default: the preset's)"
    )
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, help="constant (paper) or cosine")
    p.add_argument(
        "--loss",
        choices=LOSS_WEIGHTINGS,
        help="mean: plain mean smooth L1 (the paper protocols'); positive: plus the angle/width "
        "mean over grasp pixels (synthetic_grasp's default)",
    )
    p.add_argument(
        "--width-weight",
        type=float,
        help="multiplies the width map's loss terms (1: the paper protocols' equal weights; "
        "synthetic_grasp's default 5)",
    )
    p.add_argument(
        "--rank",
        choices=RANKINGS,
        help="what the top-k peaks rank: quality (the paper protocols') or slack (quality x "
        "(1 - opening / width scale), synthetic_grasp's default); validation, evaluation and "
        "the exports rank alike",
    )
    p.add_argument(
        "--quality-target",
        choices=QUALITY_TARGETS,
        help="the quality map on grasp pixels: binary (1, the paper protocols') or opening "
        "(1 - opening / width scale, synthetic_grasp's default)",
    )
    p.add_argument(
        "--zoom",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        help="training zoom range (1 1: none, the evaluation's scale; synthetic_grasp's "
        "default); the paper protocols': their loaders' 0.5 1",
    )
    p.add_argument(
        "--train-scenes",
        type=int,
        help="synthetic_grasp: train on N new scenes rendered on the fly (0: the built split)",
    )
    p.add_argument("--seed", type=int)
    p.add_argument("--num-workers", type=int, help="grain worker processes")
    p.add_argument("--max-steps-per-epoch", type=int, help="truncate epochs (quick checks)")
    p.add_argument("--checkpoint-every-steps", type=int)
    p.add_argument("--iou-mode", choices=IOU_MODES)
    p.add_argument(
        "--init-weights", help="grconvnet: start from a weights file (.npz, hmt_jax.weights)"
    )
    p.add_argument("--channel-size", type=int, help="grconvnet width (default 32 or the file's)")
    p.add_argument(
        "--dropout", type=float, help="grconvnet head dropout (default 0.1 or the file's)"
    )
    p.add_argument(
        "--width-scale",
        type=float,
        help="width targets clip(opening, 0, s) / s and predictions x s (default 150; the "
        "authors' released GR-ConvNets were trained with 112)",
    )
    p.add_argument("--workdir", help="run folder (default: runs/<dataset>)")
    p.add_argument(
        "--allow-changed-config",
        action="store_true",
        help="resume the run in --workdir although its stored config.json has other settings",
    )
    cli.add_debug_flag(p)
    args = vars(p.parse_args(argv))
    options = {"allow_changed_config": args.pop("allow_changed_config")}
    args.pop("debug")
    dataset = args.pop("dataset")
    workdir = args.pop("workdir") or f"runs/{dataset}"
    try:
        config = Config.for_dataset(dataset, **args)
    except ValueError as e:
        p.error(str(e))
    return config, workdir, options


def main(argv=None, *, on_step=None) -> int:
    """``on_step``: called after each training step (``train_lib.train_fold``)."""
    config, workdir, options = parse_command(argv)
    from hmt_jax.train_lib import train_and_evaluate

    report = train_and_evaluate(config, workdir, on_step=on_step, **options)
    acc = report.get("accuracy_mean", report.get("accuracy"))
    print(json.dumps({k: v for k, v in report.items() if k != "per_fold"}, indent=2))
    print(f"validation grasp accuracy: {100 * acc:.2f}%  (report: {workdir}/report.json)")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
