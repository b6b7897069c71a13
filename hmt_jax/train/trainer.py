"""Training and evaluation loop: ``train_and_evaluate(config, workdir)``.

What a run writes under ``workdir`` (per fold in ``workdir/fold_k`` with cross-validation):

* ``checkpoints/``: the latest ``keep_checkpoints`` full states (model, optimiser, step, RNG,
  data-iterator position) for resuming; ``best/``: the model with the best validation accuracy.
* ``metrics.jsonl``: one JSON line per epoch; ``tb/``: TensorBoard event files;
  ``learning_curve.png``: train loss and validation accuracy per epoch, redrawn every epoch.
* ``report.json``: the final validation result (and over folds, mean and spread).

Rerunning the same command resumes from the latest checkpoint. Training is deterministic for
a seed, so a run killed at any point and restarted ends with the parameters an uninterrupted
run reaches. What guards a run against faults (a second run on the folder, changed settings,
a failed save, a signal, a damaged checkpoint) is in ``hmt_jax.train.workdir`` and
``hmt_jax.train.checkpoints``; docs/reliability.md lists each fault and what is kept.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from flax import nnx
from tqdm.auto import tqdm

from hmt_jax import parallel
from hmt_jax.cli import RunError
from hmt_jax.config import Config
from hmt_jax.files import atomic_write_text
from hmt_jax.grasp.metric import EvalResult, aggregate_folds, evaluate_config, gather_results
from hmt_jax.models.loss import grasp_loss_terms, total_loss
from hmt_jax.train.checkpoints import (
    discard_after,
    finish_saves,
    raise_save_errors,
    remove_unfinished_saves,
    restore_newest_intact,
    restore_state,
    run_managers,
    save_state,
    stop_on_signals,
    stop_training,
)
from hmt_jax.train.state import (  # noqa: F401  (re-exported: the training API)
    build_model,
    build_optimizer,
    init_state,
    learning_rate,
    parameter_shapes,
)
from hmt_jax.train.workdir import claim_workdir, truncate_metrics

log = logging.getLogger("hmt_jax.train")


class NonFiniteLossError(RunError):
    pass


def all_finite(tree) -> jax.Array:
    """Whether every floating-point leaf of ``tree`` is finite (RNG keys and counters aside)."""
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def make_train_step(graphdef, loss_weighting: str = "mean", width_weight: float = 1.0):
    """One Adam step on a batch; a non-finite loss, gradient or updated state (parameters,
    BatchNorm statistics, Adam's moments) leaves the state untouched.

    ``state`` is the nnx state of (model, optimiser); the step returns the new state and the
    loss terms. Skipping by selection (rather than a Python branch) keeps the step a single
    compiled program and makes a skipped step cost nothing to resume from.
    """

    def train_step(state, batch):
        # A copy: merged without it, the model's variables are ``state``'s own, the update
        # writes through to them and the selection below would keep the update either way.
        model, optimizer = nnx.merge(graphdef, state, copy=True)
        model.train()

        def loss_fn(model):
            pred = model(batch["image"])
            terms = grasp_loss_terms(pred, batch["target"], loss_weighting)
            return total_loss(terms, width_weight), terms

        (loss, terms), grads = nnx.value_and_grad(loss_fn, has_aux=True)(model)
        optimizer.update(model, grads)
        new_state = nnx.state((model, optimizer))
        # The state too: a finite but huge gradient overflows Adam's second moment (or the
        # BatchNorm statistics) and leaves non-finite parameters behind a finite loss.
        finite = jnp.isfinite(loss) & all_finite(grads) & all_finite(new_state)
        new_state = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new_state, state)
        return new_state, {"loss": loss, "finite": finite, **terms}

    return train_step


def make_predict_fn(graphdef):
    def predict(state, image):
        model, _ = nnx.merge(graphdef, state)
        model.eval()
        return model(image)

    return predict


# --------------------------------------------------------------------------- one fold


@dataclasses.dataclass
class _Epoch:
    """Running sums of one epoch's steps (the metrics.jsonl record's train_* fields)."""

    loss_sum: float = 0.0
    terms: dict = dataclasses.field(default_factory=dict)
    steps: int = 0
    skipped: int = 0
    images: int = 0
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    def add(self, out: dict, images: int) -> bool:
        """Counts one step's output; -> whether it was finite (else it was skipped)."""
        self.steps += 1
        self.images += images
        if not bool(out["finite"]):
            self.skipped += 1
            return False
        self.loss_sum += float(out["loss"])
        for k, v in out.items():
            if k not in ("loss", "finite"):
                self.terms[k] = self.terms.get(k, 0.0) + float(v)
        return True

    def state(self) -> dict:
        """The sums so far, JSON (saved with a mid-epoch checkpoint: a run resumed there
        continues them, and writes the epoch's row an uninterrupted run writes)."""
        return {
            "loss_sum": self.loss_sum,
            "terms": self.terms,
            "steps": self.steps,
            "skipped": self.skipped,
            "images": self.images,
            "seconds": time.perf_counter() - self.t0,
        }

    @classmethod
    def from_state(cls, s: dict | None) -> _Epoch:
        if not s:
            return cls()
        return cls(
            loss_sum=s["loss_sum"],
            terms=dict(s["terms"]),
            steps=s["steps"],
            skipped=s["skipped"],
            images=s["images"],
            # the time the epoch took before the interruption, not the time in between
            t0=time.perf_counter() - s["seconds"],
        )

    def record(self) -> dict:
        good = self.steps - self.skipped
        return {
            # None (JSON null), not 0: an epoch whose every step was skipped has no loss.
            "train_loss": self.loss_sum / good if good else None,
            **{f"train_{k}": v / good for k, v in self.terms.items()},
            "skipped_nonfinite": self.skipped,
            "images_per_s": self.images / max(time.perf_counter() - self.t0, 1e-9),
        }


@dataclasses.dataclass
class _Fold:
    """What one fold's training works with; built by :func:`_setup`."""

    config: Config
    workdir: Path
    data: Any
    mesh: Any
    graphdef: Any
    train_step: Callable
    predict: Callable
    latest: Any  # orbax CheckpointManager of checkpoints/
    best: Any  # ... of best/
    metadata: dict
    steps_per_epoch: int
    total_steps: int
    primary: bool  # process 0: the one that writes metrics, figures and reports
    writer: Any = None  # TensorBoard (primary only)


def _setup(config: Config, workdir: Path, data) -> tuple[_Fold, Any]:
    """-> the fold's fixed parts and a freshly initialised (replicated) state."""
    mesh = parallel.make_mesh()
    n_proc = jax.process_count()
    if config.optim.batch_size % (len(mesh.local_devices) * n_proc):
        raise ValueError(
            f"--batch-size {config.optim.batch_size} must be a multiple of the {len(mesh.devices)} "
            "devices it is sharded over"
        )
    steps_per_epoch = data.train_size // config.optim.batch_size
    if config.optim.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, config.optim.max_steps_per_epoch)
    if steps_per_epoch < 1:
        raise ValueError(
            f"training split has {data.train_size} examples, fewer than one batch of "
            f"{config.optim.batch_size}"
        )
    total_steps = steps_per_epoch * config.optim.epochs
    graphdef, state = init_state(config, config.seed, total_steps)
    if config.optim.init_weights:
        from hmt_jax.models.weights import init_from_weights

        state = init_from_weights(graphdef, state, config.optim.init_weights)
    primary = jax.process_index() == 0
    if primary:
        remove_unfinished_saves(workdir / "checkpoints", workdir / "best")
    parallel.barrier("trainer.cleanup")
    latest, best = run_managers(workdir, config.optim.keep_checkpoints)
    fold = _Fold(
        config=config,
        workdir=workdir,
        data=data,
        mesh=mesh,
        graphdef=graphdef,
        train_step=jax.jit(
            make_train_step(graphdef, config.optim.loss, config.optim.width_weight),
            donate_argnums=0,
        ),
        predict=jax.jit(make_predict_fn(graphdef)),
        latest=latest,
        best=best,
        metadata={
            "config": config.to_dict(),
            "train_size": data.train_size,
            "val_size": data.val_size,
        },
        steps_per_epoch=steps_per_epoch,
        total_steps=total_steps,
        primary=primary,
    )
    return fold, parallel.replicate(state, mesh)


def _restore_or_init(fold: _Fold, state):
    """-> (state, step, train iterator, progress): the newest intact checkpoint's, or the
    fresh state at step 0 (progress: the epoch's sums so far and the non-finite streak).
    Also drops what a resumed run will redo (metrics and checkpoints past the restored step)
    and opens the TensorBoard writer."""
    train_iter = fold.data.train_iterator(
        num_epochs=fold.config.optim.epochs, seed=fold.config.seed
    )
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    restored = restore_newest_intact(
        fold.latest,
        lambda s: restore_state(fold.latest, abstract, s, iterator=train_iter),
        fold.workdir,
        fold.config,
    )
    step, progress = 0, {}
    if restored is not None:
        step, (state, meta) = restored
        # Checkpoints written before the progress was saved have none: the epoch restarts
        # its sums at the resumed step, as it did then.
        progress = meta.get("progress") or {}
        state = parallel.replicate(state, fold.mesh)
        tqdm.write(f"resumed from step {step} in {fold.latest.directory}", file=sys.stderr)
    if fold.primary:
        truncate_metrics(fold.workdir, step)
        from tensorboardX import SummaryWriter

        # Hides the events of a run before this one past the resumed step.
        fold.writer = SummaryWriter(str(fold.workdir / "tb"), purge_step=step + 1 if step else None)
    discard_after(step, fold.latest, fold.best)
    parallel.barrier("trainer.restored")
    return state, step, train_iter, progress


def _evaluate(fold: _Fold, state) -> EvalResult:
    """The validation split scored with ``state``; over processes, each scores its shard on
    its own devices and the results are gathered (every process gets the whole split's)."""
    config, mesh = fold.config, fold.mesh
    shard = parallel.process_shard()
    if shard[1] == 1:

        def predict_fn(image):
            return fold.predict(state, parallel.shard_batch({"image": image}, mesh)["image"])

        pad = _eval_batch(config, mesh)
    else:  # shards of unequal length: no collective inside the loop, a local copy of state
        local = jax.tree.map(lambda x: x.addressable_data(0), state)

        def predict_fn(image):
            return fold.predict(local, image)

        pad = config.eval.eval_batch_size
    result = evaluate_config(
        predict_fn,
        # Every batch padded to the full size: one compiled shape for the whole evaluation.
        fold.data.eval_batches(pad_to_multiple=pad, shard=shard),
        config,
    )
    return gather_results(result, shard)


def _eval_batch(config: Config, mesh) -> int:
    n = len(mesh.devices)
    return -(-config.eval.eval_batch_size // n) * n


def _best_accuracy(workdir: Path) -> float | None:
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return None
    accs = [json.loads(line)["val_accuracy"] for line in path.read_text().splitlines() if line]
    return max(accs) if accs else None


def _log_epoch(workdir: Path, writer, record: dict):
    """Appends ``record`` to metrics.jsonl and TensorBoard and redraws learning_curve.png."""
    from hmt_jax.figures import learning_curve_figure, save_png

    with open(workdir / "metrics.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")
    metrics = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines() if x]
    save_png(workdir / "learning_curve.png", learning_curve_figure(metrics))
    if writer is not None:
        for k, v in record.items():
            if isinstance(v, int | float) and k not in ("epoch", "step"):
                writer.add_scalar(k, v, record["step"])
        writer.flush()


def _end_epoch(fold: _Fold, state, step: int, acc: _Epoch, bar) -> dict:
    """Validation, the metrics record and (unless every step of the epoch was skipped) the
    best checkpoint; -> the epoch's report."""
    epoch = step // fold.steps_per_epoch
    result = _evaluate(fold, state)
    record = {
        "epoch": epoch,
        "step": step,
        **acc.record(),
        "val_accuracy": result.accuracy,
        "val_correct": int(result.success.sum()),
        "val_count": result.count,
    }
    loss = record["train_loss"]
    bar.write(
        f"epoch {epoch}/{fold.config.optim.epochs}: "
        + ("loss -" if loss is None else f"loss {loss:.4f}")
        + f"  val grasp accuracy {100 * result.accuracy:.2f}% "
        f"({record['val_correct']}/{result.count})"
        + (f"  skipped {acc.skipped} non-finite steps" if acc.skipped else "")
    )
    if fold.primary:
        _log_epoch(fold.workdir, fold.writer, record)
    if acc.skipped < acc.steps:  # not the unchanged model of a wholly skipped epoch
        save_state(fold.best, step, state, fold.metadata, {"val_accuracy": result.accuracy})
    return {**result.summary(), "epoch": epoch, "step": step}


def _diverged(fold: _Fold, step: int, bad: int) -> NonFiniteLossError:
    """The error that ends a run whose last ``bad`` steps up to ``step`` were all skipped;
    it names what is kept (every saved state is finite: a skipped step changes nothing)."""
    first = step - bad + 1
    if first == 1:
        what = f"every training step was non-finite (steps 1-{step}): nothing was learned"
    else:
        what = (
            f"training diverged: every step since step {first} had a non-finite loss, "
            f"gradient or update ({bad} in a row, to step {step})"
        )
    kept = fold.latest.latest_step()
    if kept is None:
        kept_text = "no checkpoint saved"
    else:
        kept_text = (
            f"kept checkpoint step {kept} in {fold.latest.directory} (finite: the parameters "
            f"after step {min(kept, first - 1)})"
        )
    return NonFiniteLossError(
        f"{what}; {kept_text}; lower --lr (now {fold.config.optim.lr:g}) or check the data"
    )


def _skipped_per_epoch(workdir: Path) -> list[int]:
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line]
    return [int(r.get("skipped_nonfinite", 0)) for r in rows]


def _train_loop(fold: _Fold, state, step: int, train_iter, progress: dict, *, on_step, stop):
    """Steps from ``step`` to the end, with the periodic actions (mid-epoch checkpoints,
    end-of-epoch validation and saves, the non-finite rule, the stop request); ``progress``:
    the restored epoch sums and non-finite streak. -> (state, step, report of the last epoch
    ended here or None)."""
    config = fold.config
    bar = tqdm(
        total=fold.total_steps,
        initial=step,
        desc=f"train {fold.workdir.name}",
        unit="step",
        dynamic_ncols=True,
        disable=not fold.primary,
    )
    acc = _Epoch.from_state(progress.get("epoch"))
    consecutive_bad, report = int(progress.get("consecutive_nonfinite", 0)), None

    def save_latest():
        meta = {
            **fold.metadata,
            "progress": {"epoch": acc.state(), "consecutive_nonfinite": consecutive_bad},
        }
        save_state(fold.latest, step, state, meta, iterator=train_iter)

    if stop is not None:
        stop.armed = True  # a signal now ends the run after its step, with a checkpoint
    try:
        while step < fold.total_steps:
            batch = next(train_iter)
            batch = {"image": batch["image"], "target": batch["target"]}
            t0 = time.perf_counter()
            state, out = fold.train_step(state, parallel.shard_batch(batch, fold.mesh))
            finite = acc.add(out, config.optim.batch_size)
            raise_save_errors(fold.latest, fold.best)  # a failed background save stops now
            step += 1
            consecutive_bad = 0 if finite else consecutive_bad + 1
            # An epoch's worth of skipped steps in a row (at most the setting's) is no bad
            # batch but a model that no longer computes: going on would end the run with
            # exit 0 and the model of the step before as its result.
            if consecutive_bad >= min(config.optim.max_consecutive_nonfinite, fold.steps_per_epoch):
                finish_saves(fold.latest, fold.best)
                raise _diverged(fold, step, consecutive_bad)
            bar.set_postfix(
                loss=f"{float(out['loss']):.4f}",
                img_s=f"{config.optim.batch_size / max(time.perf_counter() - t0, 1e-9):.1f}",
                epoch=f"{math.ceil(step / fold.steps_per_epoch)}/{config.optim.epochs}",
            )
            bar.update(1)
            if step % fold.steps_per_epoch == 0:
                report = _end_epoch(fold, state, step, acc, bar)
                acc = _Epoch()
                save_latest()
            elif (
                config.optim.checkpoint_every_steps
                and step % config.optim.checkpoint_every_steps == 0
            ):
                save_latest()
            if on_step is not None:
                on_step(step, fold.latest)
            if stop:
                stop_training(stop, step, fold.latest, [fold.best], save_latest)
    finally:
        bar.close()
        if stop is not None:
            stop.armed = False
    return state, step, report


def train_fold(
    config: Config, workdir: str | Path, data, *, on_step=None, stop=None, on_restored=None
) -> dict:
    """Trains one split (``data`` from ``hmt_jax.data.make_task``) and returns its report.

    ``on_step(step, checkpoints)``, if given, is called after each step once its checkpoint
    saves are issued (``checkpoints``: the latest-checkpoint manager; its saves may still be
    in flight). ``stop`` (``hmt_jax.train.checkpoints.stop_on_signals``): when set, the run saves
    and raises ``TrainingInterrupted`` after the step. ``on_restored()``, if given, is
    called once the run's state is restored (or freshly initialised), before the first step.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    fold, state = _setup(config, workdir, data)
    state, step, train_iter, progress = _restore_or_init(fold, state)
    if on_restored is not None:
        on_restored()
    state, step, report = _train_loop(
        fold, state, step, train_iter, progress, on_step=on_step, stop=stop
    )
    finish_saves(fold.latest, fold.best)
    if fold.writer is not None:
        fold.writer.close()
    if fold.best.latest_step() is None:
        raise NonFiniteLossError(
            f"every training step was non-finite ({step} steps): nothing was learned and no "
            f"best checkpoint saved; lower --lr (now {config.optim.lr}) or check the data"
        )
    if report is None:  # resumed a finished run: evaluate the final state once more
        report = {**_evaluate(fold, state).summary(), "epoch": config.optim.epochs, "step": step}
    report["best_val_accuracy"] = _best_accuracy(workdir)
    report["skipped_nonfinite_per_epoch"] = _skipped_per_epoch(workdir)
    report["split"] = data.split_report
    if fold.primary:
        atomic_write_text(workdir / "report.json", json.dumps(report, indent=2))
    return report


def train_and_evaluate(
    config: Config, workdir: str | Path, *, allow_changed_config: bool = False, on_step=None
) -> dict:
    """Trains (every fold, with cross-validation) and returns the validation report.

    Holds ``workdir`` for the run: another process training there, or a run there of other
    settings (unless ``allow_changed_config``), is refused before anything is built
    (``hmt_jax.train.workdir``). SIGINT / SIGTERM stop the run after the current step with a
    checkpoint (``TrainingInterrupted``). ``on_step``: see ``train_fold``.
    """
    parallel.maybe_initialize_distributed()
    if config.optim.init_weights:  # the file's channel size and dropout, before comparing settings
        from hmt_jax.models.weights import resolve_init_weights

        config = resolve_init_weights(config)
    with (
        claim_workdir(
            workdir, config, allow_changed=allow_changed_config, lock=jax.process_index() == 0
        ),
        stop_on_signals() as stop,
    ):
        return _train_folds(config, Path(workdir), on_step=on_step, stop=stop)


def _train_folds(config: Config, workdir: Path, *, on_step, stop) -> dict:
    from hmt_jax.data import make_task

    def write_config():
        # Once the run's checkpoint is restored: a command that fails before (another
        # network with --allow-changed-config) leaves the stored settings those of the run.
        if jax.process_index() == 0:
            atomic_write_text(workdir / "config.json", json.dumps(config.to_dict(), indent=2))

    folds = [config.data.fold] if config.data.fold is not None else list(range(config.data.folds))
    run = functools.partial(train_fold, on_step=on_step, stop=stop, on_restored=write_config)
    if config.data.folds == 1:
        data = make_task(config, workdir=workdir)
        return run(config, workdir, data)
    reports = []
    for k in folds:
        fold_cfg = config.replace(fold=k)
        data = make_task(fold_cfg, workdir=workdir)
        reports.append(run(fold_cfg, workdir / f"fold_{k}", data))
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
    "train_and_evaluate",
    "train_fold",
]
