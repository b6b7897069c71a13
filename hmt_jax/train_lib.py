"""Training and evaluation loop: ``train_and_evaluate(config, workdir)``.

What a run writes under ``workdir`` (per fold in ``workdir/fold_k`` with cross-validation):

* ``checkpoints/``: the latest ``keep_checkpoints`` full states (model, optimiser, step, RNG,
  data-iterator position) for resuming; ``best/``: the model with the best validation accuracy.
* ``metrics.jsonl``: one JSON line per epoch; ``tb/``: TensorBoard event files.
* ``report.json``: the final validation result (and over folds, mean and spread).

Rerunning the same command resumes from the latest checkpoint. Training is deterministic for
a seed, so a run killed at any point and restarted ends with the parameters an uninterrupted
run reaches. What guards a run against faults (a second run on the folder, changed settings,
a failed save, a signal, a damaged checkpoint) is in ``hmt_jax.workdir`` and
``hmt_jax.checkpoints``; docs/reliability.md lists each fault and what is kept.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import optax
import orbax.checkpoint as ocp
from flax import nnx
from tqdm.auto import tqdm

from hmt_jax import parallel
from hmt_jax.checkpoints import (
    discard_after,
    finish_saves,
    raise_save_errors,
    remove_unfinished_saves,
    restore_newest_intact,
    save_error,
    stop_on_signals,
    stop_training,
)
from hmt_jax.cli import RunError
from hmt_jax.config import Config
from hmt_jax.evaluation import EvalResult, aggregate_folds, evaluate_batches
from hmt_jax.files import atomic_write_text
from hmt_jax.models.loss import grasp_loss_terms
from hmt_jax.workdir import claim_workdir, truncate_metrics

log = logging.getLogger("hmt_jax.train")


class NonFiniteLossError(RunError):
    pass


# --------------------------------------------------------------------------- model & state


def build_model(config: Config, *, rngs: nnx.Rngs) -> nnx.Module:
    """The network named by ``config.model`` for ``config``'s input channels and size."""
    if config.model == "hmt":
        from hmt_jax.models.hmt import HMT, HMTConfig

        mcfg = dataclasses.replace(
            HMTConfig.preset(config.preset),
            in_channels=config.in_channels,
            image_size=config.image_size,
            scan_impl=config.scan_impl,
            use_cnn=config.use_cnn,
            use_transformer=config.use_transformer,
            use_mamba=config.use_mamba,
            use_skips=config.use_skips,
        )
        return HMT(mcfg, rngs=rngs)
    from hmt_jax.models.grconvnet import build_baseline

    return build_baseline(config.model, config.in_channels, rngs=rngs)


def learning_rate(config: Config, total_steps: int | None = None):
    """Adam's step size: ``config.lr`` throughout ("constant", the paper's protocol), or
    "cosine": a linear warm-up over the first 5% of ``total_steps`` to ``config.lr``, then a
    cosine decay to 1% of it at ``total_steps``. Without ``total_steps`` (restoring a
    checkpoint, where only the optimiser state's structure matters) a one-step schedule."""
    if config.lr_schedule == "constant":
        return config.lr
    total = max(1, total_steps or 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=config.lr,
        warmup_steps=max(1, total // 20),
        decay_steps=max(2, total),
        end_value=0.01 * config.lr,
    )


def build_optimizer(
    model: nnx.Module, config: Config, total_steps: int | None = None
) -> nnx.Optimizer:
    return nnx.Optimizer(model, optax.adam(learning_rate(config, total_steps)), wrt=nnx.Param)


def init_state(config: Config, seed: int = 0, total_steps: int | None = None):
    """-> (graphdef, state) of a fresh (model, optimiser) pair for ``config``."""
    model = build_model(config, rngs=nnx.Rngs(seed))
    return nnx.split((model, build_optimizer(model, config, total_steps)))


def make_train_step(graphdef):
    """One Adam step on a batch; a non-finite loss or gradient leaves the state untouched.

    ``state`` is the nnx state of (model, optimiser); the step returns the new state and the
    loss terms. Skipping by selection (rather than a Python branch) keeps the step a single
    compiled program and makes a skipped step cost nothing to resume from.
    """

    def train_step(state, batch):
        model, optimizer = nnx.merge(graphdef, state)
        model.train()

        def loss_fn(model):
            pred = model(batch["image"])
            terms = grasp_loss_terms(pred, batch["target"])
            return sum(terms.values()), terms

        (loss, terms), grads = nnx.value_and_grad(loss_fn, has_aux=True)(model)
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
        )
        optimizer.update(model, grads)
        new_state = nnx.state((model, optimizer))
        new_state = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new_state, state)
        return new_state, {"loss": loss, "finite": finite, **terms}

    return train_step


def make_predict_fn(graphdef):
    def predict(state, image):
        model, _ = nnx.merge(graphdef, state)
        model.eval()
        return model(image)

    return predict


# --------------------------------------------------------------------------- checkpoints


def _checkpoint_managers(workdir: Path, config: Config):
    latest = ocp.CheckpointManager(
        (workdir / "checkpoints").absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=config.keep_checkpoints, create=True),
    )
    best = ocp.CheckpointManager(
        (workdir / "best").absolute(),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=1,
            best_fn=lambda m: m["val_accuracy"],
            best_mode="max",
            create=True,
        ),
    )
    return latest, best


def save_model_checkpoint(manager, step, state, metadata, metrics=None, data_state=None):
    items = {"state": ocp.args.StandardSave(state), "meta": ocp.args.JsonSave(metadata)}
    if data_state is not None:
        items["data"] = ocp.args.JsonSave(data_state)
    finish_saves(manager)  # orbax waits for the previous save anyway: name its failure
    try:
        manager.save(step, args=ocp.args.Composite(**items), metrics=metrics)
    except Exception as e:  # noqa: BLE001 - a save that fails at once (a full disk) stops the run
        raise save_error(manager, e, step) from e


def restore_checkpoint(path_or_manager, abstract_state, step=None, with_data=True):
    """-> (state, metadata, data_state) from a manager or a checkpoint directory."""
    if isinstance(path_or_manager, ocp.CheckpointManager):
        manager = path_or_manager
    else:
        manager = ocp.CheckpointManager(
            Path(path_or_manager).absolute(),
            options=ocp.CheckpointManagerOptions(create=False),
        )
    step = manager.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {manager.directory}")
    items = {"state": ocp.args.StandardRestore(abstract_state), "meta": ocp.args.JsonRestore()}
    if with_data:
        items["data"] = ocp.args.JsonRestore()
    restored = manager.restore(step, args=ocp.args.Composite(**items))
    return restored["state"], restored["meta"], restored.get("data") if with_data else None


# --------------------------------------------------------------------------- training


@dataclasses.dataclass
class _Epoch:
    loss_sum: float = 0.0
    terms: dict = dataclasses.field(default_factory=dict)
    steps: int = 0
    skipped: int = 0
    images: int = 0
    seconds: float = 0.0


def _evaluate(predict, state, mesh, data, config: Config) -> EvalResult:
    def predict_fn(image):
        return predict(state, parallel.shard_batch({"image": image}, mesh)["image"])

    return evaluate_batches(
        predict_fn,
        # Every batch padded to the full size: one compiled shape for the whole evaluation.
        data.eval_batches(pad_to_multiple=_eval_batch(config, mesh)),
        num_grasps=config.num_grasps,
        iou_mode=config.iou_mode,
        iou_threshold=config.iou_threshold,
    )


def _eval_batch(config: Config, mesh) -> int:
    n = len(mesh.devices)
    return -(-config.eval_batch_size // n) * n


def _best_accuracy(workdir: Path) -> float | None:
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return None
    accs = [json.loads(line)["val_accuracy"] for line in path.read_text().splitlines() if line]
    return max(accs) if accs else None


def _log_epoch(workdir: Path, writer, record: dict):
    with open(workdir / "metrics.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")
    if writer is not None:
        for k, v in record.items():
            if isinstance(v, int | float) and k not in ("epoch", "step"):
                writer.add_scalar(k, v, record["step"])
        writer.flush()


def train_fold(config: Config, workdir: str | Path, data, *, on_step=None, stop=None) -> dict:
    """Trains one split (``data`` from ``hmt_jax.data.make_task``) and returns its report.

    ``on_step(step, checkpoints)``, if given, is called after each step once its checkpoint
    saves are issued (``checkpoints``: the latest-checkpoint manager; its saves may still be
    in flight). ``stop`` (``hmt_jax.checkpoints.stop_on_signals``): when set, the run saves
    and raises ``TrainingInterrupted`` after the step.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = parallel.make_mesh()
    n_proc = jax.process_count()
    if config.batch_size % (len(mesh.local_devices) * n_proc):
        raise ValueError(
            f"--batch-size {config.batch_size} must be a multiple of the {len(mesh.devices)} "
            "devices it is sharded over"
        )

    steps_per_epoch = data.train_size // config.batch_size
    if config.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, config.max_steps_per_epoch)
    if steps_per_epoch < 1:
        raise ValueError(
            f"training split has {data.train_size} examples, fewer than one batch of "
            f"{config.batch_size}"
        )
    total_steps = steps_per_epoch * config.epochs

    graphdef, state = init_state(config, config.seed, total_steps)
    state = parallel.replicate(state, mesh)

    train_step = jax.jit(make_train_step(graphdef), donate_argnums=0)
    predict = jax.jit(make_predict_fn(graphdef))

    remove_unfinished_saves(workdir / "checkpoints", workdir / "best")
    latest, best = _checkpoint_managers(workdir, config)
    metadata = {
        "config": config.to_dict(),
        "train_size": data.train_size,
        "val_size": data.val_size,
    }
    start_step, data_state = 0, None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    restored = restore_newest_intact(
        latest, lambda s: restore_checkpoint(latest, abstract, s), workdir
    )
    if restored is not None:
        start_step, (state, _, data_state) = restored
        state = parallel.replicate(state, mesh)
        tqdm.write(f"resumed from step {start_step} in {latest.directory}", file=sys.stderr)
    truncate_metrics(workdir, start_step)
    discard_after(start_step, latest, best)

    train_iter = data.train_iterator(num_epochs=config.epochs, seed=config.seed)
    if data_state is not None:
        train_iter.set_state(data_state)

    writer = None
    if jax.process_index() == 0:
        from tensorboardX import SummaryWriter

        # Hides the events of a run before this one past the resumed step.
        writer = SummaryWriter(
            str(workdir / "tb"), purge_step=start_step + 1 if start_step else None
        )

    consecutive_bad = 0
    report = None
    step = start_step
    bar = tqdm(
        total=total_steps,
        initial=start_step,
        desc=f"train {workdir.name}",
        unit="step",
        dynamic_ncols=True,
        disable=jax.process_index() != 0,
    )
    epoch_acc = _Epoch()
    t_epoch = time.perf_counter()
    if stop is not None:
        stop.armed = True  # a signal now ends the run after its step, with a checkpoint
    while step < total_steps:
        batch = next(train_iter)
        batch = parallel.shard_batch({"image": batch["image"], "target": batch["target"]}, mesh)
        t0 = time.perf_counter()
        state, out = train_step(state, batch)
        loss = float(out["loss"])
        finite = bool(out["finite"])
        raise_save_errors(latest, best)  # a save that failed meanwhile stops the run now
        step += 1
        dt = time.perf_counter() - t0
        if finite:
            consecutive_bad = 0
            epoch_acc.loss_sum += loss
            for k, v in out.items():
                if k not in ("loss", "finite"):
                    epoch_acc.terms[k] = epoch_acc.terms.get(k, 0.0) + float(v)
        else:
            consecutive_bad += 1
            epoch_acc.skipped += 1
            if consecutive_bad >= config.max_consecutive_nonfinite:
                bar.close()
                raise NonFiniteLossError(
                    f"{consecutive_bad} consecutive non-finite losses (step {step}); "
                    f"lower --lr (now {config.lr}) or check the data"
                )
        epoch_acc.steps += 1
        epoch_acc.images += config.batch_size
        bar.set_postfix(
            loss=f"{loss:.4f}",
            img_s=f"{config.batch_size / max(dt, 1e-9):.1f}",
            epoch=f"{math.ceil(step / steps_per_epoch)}/{config.epochs}",
        )
        bar.update(1)

        end_of_epoch = step % steps_per_epoch == 0
        if (
            config.checkpoint_every_steps
            and step % config.checkpoint_every_steps == 0
            and not end_of_epoch
        ):
            save_model_checkpoint(latest, step, state, metadata, data_state=train_iter.get_state())
        if end_of_epoch:
            epoch = step // steps_per_epoch
            epoch_acc.seconds = time.perf_counter() - t_epoch
            result = _evaluate(predict, state, mesh, data, config)
            good = max(epoch_acc.steps - epoch_acc.skipped, 1)
            record = {
                "epoch": epoch,
                "step": step,
                "train_loss": epoch_acc.loss_sum / good,
                **{f"train_{k}": v / good for k, v in epoch_acc.terms.items()},
                "skipped_nonfinite": epoch_acc.skipped,
                "images_per_s": epoch_acc.images / max(epoch_acc.seconds, 1e-9),
                "val_accuracy": result.accuracy,
                "val_correct": int(result.success.sum()),
                "val_count": result.count,
            }
            bar.write(
                f"epoch {epoch}/{config.epochs}: loss {record['train_loss']:.4f}  "
                f"val grasp accuracy {100 * result.accuracy:.2f}% "
                f"({record['val_correct']}/{result.count})"
                + (f"  skipped {epoch_acc.skipped} non-finite steps" if epoch_acc.skipped else "")
            )
            _log_epoch(workdir, writer, record)
            save_model_checkpoint(latest, step, state, metadata, data_state=train_iter.get_state())
            if epoch_acc.skipped < epoch_acc.steps:  # not the unchanged model of a skipped epoch
                save_model_checkpoint(
                    best, step, state, metadata, metrics={"val_accuracy": result.accuracy}
                )
            report = {**result.summary(), "epoch": epoch, "step": step}
            epoch_acc = _Epoch()
            t_epoch = time.perf_counter()
        if on_step is not None:
            on_step(step, latest)
        if stop:
            bar.close()
            now = (latest, step, state, metadata)
            save = functools.partial(save_model_checkpoint, *now, data_state=train_iter.get_state())
            stop_training(stop, step, latest, [best], save)
    bar.close()
    finish_saves(latest, best)
    if stop is not None:
        stop.armed = False
    if writer is not None:
        writer.close()
    if best.latest_step() is None:
        raise NonFiniteLossError(
            f"every training step was non-finite ({step} steps): nothing was learned and no "
            f"best checkpoint saved; lower --lr (now {config.lr}) or check the data"
        )
    if report is None:  # Resumed a finished run: evaluate the final state once more.
        result = _evaluate(predict, state, mesh, data, config)
        report = {**result.summary(), "epoch": config.epochs, "step": step}
    report["best_val_accuracy"] = _best_accuracy(workdir)
    report["split"] = data.split_report
    atomic_write_text(workdir / "report.json", json.dumps(report, indent=2))
    return report


def train_and_evaluate(
    config: Config, workdir: str | Path, *, allow_changed_config: bool = False, on_step=None
) -> dict:
    """Trains (every fold, with cross-validation) and returns the validation report.

    Holds ``workdir`` for the run: another process training there, or a run there of other
    settings (unless ``allow_changed_config``), is refused before anything is built
    (``hmt_jax.workdir``). SIGINT / SIGTERM stop the run after the current step with a
    checkpoint (``TrainingInterrupted``). ``on_step``: see ``train_fold``.
    """
    parallel.maybe_initialize_distributed()
    with (
        claim_workdir(
            workdir, config, allow_changed=allow_changed_config, lock=jax.process_index() == 0
        ),
        stop_on_signals() as stop,
    ):
        return _train_folds(config, Path(workdir), on_step=on_step, stop=stop)


def _train_folds(config: Config, workdir: Path, *, on_step, stop) -> dict:
    from hmt_jax.data import make_task

    atomic_write_text(workdir / "config.json", json.dumps(config.to_dict(), indent=2))
    folds = [config.fold] if config.fold is not None else list(range(config.folds))
    if config.folds == 1:
        data = make_task(config, workdir=workdir)
        return train_fold(config, workdir, data, on_step=on_step, stop=stop)
    reports = []
    for k in folds:
        fold_cfg = config.replace(fold=k)
        data = make_task(fold_cfg, workdir=workdir)
        reports.append(
            train_fold(fold_cfg, workdir / f"fold_{k}", data, on_step=on_step, stop=stop)
        )
    summary = {"per_fold": reports, **aggregate_folds(reports)}
    atomic_write_text(workdir / "report.json", json.dumps(summary, indent=2))
    return summary


__all__ = [
    "EvalResult",
    "NonFiniteLossError",
    "build_model",
    "build_optimizer",
    "make_predict_fn",
    "make_train_step",
    "restore_checkpoint",
    "train_and_evaluate",
    "train_fold",
]
