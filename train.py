"""Train HMT-Grasp (or a baseline) and report the validation grasp accuracy.

    python train.py                                   # embedded synthetic default, small preset
    python train.py --dataset cornell --manual-dir ~/data/cornell       # 5-fold, paper settings
    python train.py --dataset jacquard --manual-dir ~/data/jacquard --preset paper
    python train.py --model grconvnet --init-weights grconvnet3_cornell_rgbd_ch16.npz \
        --width-scale 112 --lr 1e-4                   # fine-tune the authors' GR-ConvNet

The per-dataset defaults are the paper's (``hmt_jax.config.DATASET_DEFAULTS``); every flag
overrides them. Rerunning the same command resumes from the latest checkpoint in --workdir
(with other settings it is refused unless --allow-changed-config); Ctrl-C stops after the
current step with a checkpoint. The logic lives in ``hmt_jax.train.trainer.train_and_evaluate``.
"""

from __future__ import annotations

import argparse
import json
import sys

from hmt_jax import cli
from hmt_jax.config import DATASET_DEFAULTS, Config, add_config_flags

# The Config fields train.py sets (their flags: hmt_jax.config.add_config_flags).
TRAIN_FLAGS = (
    "dataset_config", "manual_dir", "data_dir", "modality", "split", "fold", "folds",
    "model", "preset", "scan_impl", "use_cnn", "use_transformer", "use_mamba", "use_skips",
    "d_state", "ssm_expand", "epochs", "batch_size", "lr", "lr_schedule", "loss",
    "width_weight", "rank", "quality_target", "zoom", "train_scenes", "seed", "num_workers",
    "max_steps_per_epoch", "checkpoint_every_steps", "iou_mode", "init_weights",
    "channel_size", "dropout", "width_scale",
)  # fmt: skip


def parse_args(argv=None) -> tuple[Config, str]:
    config, workdir, _ = parse_command(argv)
    return config, workdir


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--dataset", default="synthetic_grasp", choices=tuple(DATASET_DEFAULTS))
    add_config_flags(p, TRAIN_FLAGS)
    p.add_argument("--workdir", help="run folder (default: runs/<dataset>)")
    p.add_argument(
        "--allow-changed-config",
        action="store_true",
        help="resume the run in --workdir although its stored config.json has other settings",
    )
    cli.add_debug_flag(p)
    return p


def parse_command(argv=None) -> tuple[Config, str, dict]:
    """-> (config, workdir, options of the run: ``allow_changed_config``)."""
    p = build_parser()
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
    """``on_step``: called after each training step (``trainer.train_fold``)."""
    config, workdir, options = parse_command(argv)
    from hmt_jax.train.trainer import train_and_evaluate

    report = train_and_evaluate(config, workdir, on_step=on_step, **options)
    acc = report.get("accuracy_mean", report.get("accuracy"))
    print(json.dumps({k: v for k, v in report.items() if k != "per_fold"}, indent=2))
    print(f"validation grasp accuracy: {100 * acc:.2f}%  (report: {workdir}/report.json)")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
