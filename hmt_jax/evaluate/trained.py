"""Evaluate trained checkpoints: grasp accuracy per fold and overall, latency, figures.

``evaluate.py``'s driver: loads the run's checkpoints and data and writes the report; the
scoring is ``hmt_jax.grasp.metric``'s.

``evaluate(workdir_or_checkpoint, ...)`` is what ``evaluate.py`` calls. A run folder written
by ``train.py`` holds ``config.json`` and either ``best/`` or ``fold_k/best/`` per fold; each
fold's best checkpoint is scored on that fold's validation split (rebuilt from the same seed,
so it is exactly the split it was selected on), and folds aggregate to mean and spread.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from hmt_jax.config import Config
from hmt_jax.figures import batch_grasp_figure, save_png
from hmt_jax.files import atomic_write_text
from hmt_jax.grasp.metric import (
    aggregate_folds,
    evaluate_config,
    maps_from_prediction,
    protocol_summary,
)
from hmt_jax.train.checkpoints import load_model


def measure_latency(model, config: Config, repeats: int = 20, warmup: int = 3) -> dict:
    """Median forward time of one image (batch 1) after warm-up, on the default device."""
    fwd = nnx.jit(lambda m, x: m(x))
    x = jax.numpy.zeros(
        (1, config.model.image_size, config.model.image_size, config.model.in_channels)
    )
    for _ in range(warmup):
        jax.block_until_ready(fwd(model, x))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(model, x))
        times.append(time.perf_counter() - t0)
    dev = jax.devices()[0]
    return {
        "median_ms": 1e3 * float(np.median(times)),
        "device": f"{dev.platform}:{dev.device_kind}",
        "repeats": repeats,
    }


def write_figures(model, config, data, n: int, out_dir: Path) -> list[str]:
    paths = []
    fwd = nnx.jit(lambda m, x: m(x))
    for batch in data.eval_batches(pad_to_multiple=config.eval.eval_batch_size):
        pred = np.asarray(fwd(model, batch["image"]))
        q, angle, width = maps_from_prediction(pred, config.data.width_scale)
        from hmt_jax.grasp.decode_reference import candidates, detect_grasps, peak_quality, rerank

        # The grasps the score counts: the candidate peaks in the run's order (Config.eval.rank).
        k = candidates(config.eval.rank, config.eval.num_grasps)
        det = detect_grasps(q, angle, width, num_peaks=k)  # (B, k, 5)
        det = rerank(
            det,
            peak_quality(q, det),
            config.eval.rank,
            config.eval.num_grasps,
            config.data.width_scale,
        )
        for i in np.flatnonzero(batch["valid"]):
            if len(paths) >= n:
                return paths
            fig = batch_grasp_figure(batch, i, q[i], angle[i], width[i], det[i])
            paths.append(str(save_png(out_dir / f"grasp_{len(paths):03d}.png", fig)))
    return paths


def _is_checkpoint(path: Path) -> bool:
    """A step folder (``meta/``, ``state/``) or a manager folder of numbered step folders."""
    if (path / "meta").is_dir() or (path / "state").is_dir():
        return True
    return any(p.is_dir() and p.name.isdigit() for p in path.iterdir())


def _steps_in(directory: Path) -> list[int]:
    if not directory.is_dir():
        return []
    return sorted(int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit())


def find_checkpoints(path: str | Path) -> list[tuple[int | None, Path]]:
    """A run folder -> [(fold, its best checkpoint)], a checkpoint folder -> [(None, it)];
    FileNotFoundError saying what is there instead (a run with no best model yet, a folder
    that holds no run). Creates nothing."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such run folder or checkpoint")
    folds = [p for p in path.glob("fold_*/best") if p.parent.name[5:].isdigit()]
    if folds:
        folds.sort(key=lambda p: int(p.parent.name[5:]))
        return [(int(p.parent.name[5:]), p) for p in folds]
    if (path / "best").is_dir() and _steps_in(path / "best"):
        return [(None, path / "best")]
    if _is_checkpoint(path):
        return [(None, path)]
    latest = [d for d in (path / "checkpoints", *path.glob("fold_*/checkpoints")) if _steps_in(d)]
    if latest:
        d = latest[0]
        raise FileNotFoundError(
            f"{path}: no best/ checkpoint yet (one is saved when an epoch ends with a finite "
            f"step); {d} holds step(s) {', '.join(map(str, _steps_in(d)))}: evaluate one with "
            f"--checkpoint {d}"
        )
    raise FileNotFoundError(
        f"{path}: holds no checkpoint (no best/, fold_*/best/ or step folder): not a run "
        "folder written by train.py, or one whose training has not saved yet"
    )


def run_folder(path: Path, checkpoint: Path) -> Path:
    """The run folder of ``checkpoint`` found under ``path``: the nearest of ``path`` and
    the folders above it (to RUN/fold_k/best/<step>) holding a config.json; else ``path``
    (a checkpoint given alone: the folder above it)."""
    default = path.parent if checkpoint == path else path
    return next((p for p in (path, *path.parents[:3]) if (p / "config.json").exists()), default)


# The simulator's name for it (hmt_jax.sim.policies).
fold_checkpoints = find_checkpoints


def config_for_evaluation(saved: Config, overrides: dict) -> Config:
    """A run's stored config with the command line's ``overrides`` (None values dropped).

    Another ``dataset`` drops the run's ``dataset_config`` and ``manual_dir`` unless they are
    given too: they name a config and files of the dataset it trained on (a ``sim_grasp``
    run's ``isolated-1000`` is no ``synthetic_grasp`` config)."""
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if overrides.get("dataset", saved.data.dataset) != saved.data.dataset:
        overrides.setdefault("dataset_config", None)
        overrides.setdefault("manual_dir", None)
    return saved.replace(**overrides)


def evaluate(
    path: str | Path,
    *,
    overrides: dict | None = None,
    figures: int = 0,
    out_dir: str | Path | None = None,
) -> dict:
    """Scores every fold's best checkpoint under ``path``; writes eval_report.json + figures."""
    from hmt_jax.data import make_task
    from hmt_jax.train.checkpoints import checkpoint_step
    from hmt_jax.train.workdir import training_holder

    path = Path(path)
    checkpoints = find_checkpoints(path)
    out_dir = Path(out_dir) if out_dir else path / "eval"
    run = run_folder(path, checkpoints[0][1])
    holder = training_holder(run)
    if holder is not None:
        tqdm.write(
            f"note: {run} is in use by {holder}: its training is running, and its best "
            "checkpoint is the best so far, not the final one",
            file=sys.stderr,
        )
    per_fold, latency, fig_paths = [], None, []
    for fold, ckpt in checkpoints:
        # The step read, pinned: a running training may save a newer best meanwhile.
        step = checkpoint_step(ckpt)
        model, saved = load_model(ckpt, step=step)
        config = config_for_evaluation(saved, overrides or {})
        if fold is not None:
            config = config.replace(fold=fold)
        data = make_task(config, workdir=path)
        fwd = nnx.jit(lambda m, x: m(x))
        with tqdm(total=data.val_size, desc=f"evaluate fold {fold}", unit="img") as bar:
            result = evaluate_config(
                lambda x, fwd=fwd, model=model: fwd(model, x),
                data.eval_batches(pad_to_multiple=config.eval.eval_batch_size),
                config,
                progress=bar,
            )
        per_fold.append({"fold": fold, "checkpoint": str(ckpt), "step": step, **result.summary()})
        if latency is None:
            latency = measure_latency(model, config)
        if figures and not fig_paths:
            fig_paths = write_figures(model, config, data, figures, out_dir)
    report = {
        "per_fold": per_fold,
        **aggregate_folds(per_fold),
        "latency": latency,
        "figures": fig_paths,
        "protocol": protocol_summary(config),
        # Who was training in the run folder as it was evaluated (None: nobody).
        "training_running": holder,
    }
    atomic_write_text(out_dir / "eval_report.json", json.dumps(report, indent=2))
    return report
