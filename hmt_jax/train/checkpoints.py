"""Checkpoints: the run's managers, saving and restoring a training state, loading a model,
and what keeps them safe from faults (failed saves, signals, damaged files).

A checkpoint step folder holds ``state`` (the nnx state of model and optimiser), ``meta`` (the
run's config and split sizes, JSON) and, in the run's ``checkpoints/``, ``data``: the input
iterator's position, one ``process_<k>-of-<n>.json`` per process (grain's orbax handler), so
each process of a multi-host run resumes its own shard. Orbax's multi-host rules hold: every
process calls every save and restore; replicated arrays and JSON are written once.
``load_model`` rebuilds a network from a checkpoint for evaluation, export and prediction.

The training loop (``hmt_jax.train.trainer.train_fold``) saves with orbax in the background. This
module is what keeps that safe:

* ``remove_unfinished_saves``: a save cut short (the process was killed while writing) leaves
  an orbax temporary folder; it is removed, and named, before a run resumes.
* ``raise_save_errors``: a background save that failed (a full disk) stops the run at the
  next step with one ``CheckpointSaveError`` naming the path, the cause and what was kept,
  not at the next save an epoch later; its partial folder is removed.
* ``restore_newest_intact``: a checkpoint that cannot be read back is moved aside (named on
  one line) and the one before it restored; ``discard_after`` then deletes the checkpoints
  newer than that step (a best one), which the resumed run saves again. In a multi-host run
  the processes agree on the step, and process 0 alone moves a damaged one.
* ``restore_or_explain``: a checkpoint that reads but does not fit the network restored into
  it (another model) is one ``CheckpointMismatchError`` line naming the differing network
  settings, not orbax's diff of the whole structure.
* ``check_finite_model``: ``load_model`` (so evaluation, export, the predictor) refuses a
  model with non-finite parameters, as a diverged run left them before the training step
  kept its state finite.
* ``stop_on_signals``: SIGINT / SIGTERM set a flag that the loop checks after each step; it
  then finishes the pending saves, saves the current step and raises ``TrainingInterrupted``
  saying what was kept. A second signal interrupts at once (the pending save is then left
  unfinished and removed by the next run).
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from hmt_jax.cli import RunError, UserError
from hmt_jax.config import NETWORK_FIELDS
from hmt_jax.models.common import NonFiniteModelError, check_finite_model

# orbax writes step N to "N.orbax-checkpoint-tmp..." and renames it to "N" when complete.
TMP_MARK = ".orbax-checkpoint-tmp"
DAMAGED_DIR = "damaged_checkpoints"


class CheckpointSaveError(RunError):
    pass


class DamagedCheckpointError(UserError):
    pass


class CheckpointMismatchError(UserError):
    pass


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped by a signal after saving; ``signum`` is the signal's number."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


def _say(message: str) -> None:
    from tqdm.auto import tqdm

    tqdm.write(message, file=sys.stderr)


def cause(exc: BaseException, limit: int = 300) -> str:
    """The innermost cause of ``exc``, one line: what tensorstore / the OS said."""
    while (exc.__cause__ or exc.__context__) is not None:
        exc = exc.__cause__ or exc.__context__
    text = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."


def remove_unfinished_saves(*directories: str | Path, say: bool = True) -> list[Path]:
    """Deletes orbax's temporary folders under ``directories`` (``say``: naming each on
    stderr); -> what was deleted."""
    removed = []
    for d in map(Path, directories):
        if not d.is_dir():
            continue
        for p in sorted(d.iterdir()):
            if TMP_MARK in p.name:
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
                if say:
                    _say(f"removed {p}: an unfinished checkpoint save (a run stopped mid-write)")
    return removed


def _join_orbax_writers(timeout: float = 60.0) -> None:
    """Waits for the writer threads of a failed save: orbax reports the first failure while
    the others go on writing, and removing the folder under them, or exiting the process,
    makes each of them print a traceback."""
    deadline = time.monotonic() + timeout
    for t in threading.enumerate():
        if t is not threading.current_thread() and type(t).__module__.startswith("orbax."):
            t.join(max(0.0, deadline - time.monotonic()))


def save_error(manager, exc: BaseException, step: int | None = None) -> CheckpointSaveError:
    """The error to raise for a failed save in ``manager``, after removing its partial folder
    (``step``: the one being saved; by default read from that folder's name)."""
    _join_orbax_writers()
    manager.reload()
    removed = remove_unfinished_saves(manager.directory, say=False)
    if step is None and removed:
        step = removed[0].name.split(".")[0]
    steps = manager.all_steps()
    kept = f"kept step {max(steps)}, the newest complete one" if steps else "none is complete"
    return CheckpointSaveError(
        f"saving checkpoint step {step if step is not None else '?'} in {manager.directory} "
        f"failed: {cause(exc)}; {kept}: fix that and rerun the same command to resume"
    )


def raise_save_errors(*managers) -> None:
    """Raises CheckpointSaveError for a background save that has failed (module doc)."""
    for m in managers:
        if not m.is_saving_in_progress():
            try:
                m.wait_until_finished()  # joins the finished save; raises what it raised
            except Exception as e:  # noqa: BLE001 - whatever stopped the save is reported
                raise save_error(m, e) from e


# --------------------------------------------------------------------------- save / restore


def run_managers(workdir: str | Path, keep: int):
    """-> (latest, best) checkpoint managers of a run folder: the newest ``keep`` full states
    in ``checkpoints/``, and in ``best/`` the one with the highest validation accuracy."""
    import orbax.checkpoint as ocp

    workdir = Path(workdir)

    def barriers(name):
        # Both managers save the same step at an epoch's end; across processes orbax's
        # barriers are named by step, so without a prefix of their own the two collide.
        return ocp.options.MultiprocessingOptions(barrier_sync_key_prefix=name)

    latest = ocp.CheckpointManager(
        (workdir / "checkpoints").absolute(),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, multiprocessing_options=barriers("latest")
        ),
    )
    best = ocp.CheckpointManager(
        (workdir / "best").absolute(),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=1,
            best_fn=lambda m: m["val_accuracy"],
            best_mode="max",
            create=True,
            multiprocessing_options=barriers("best"),
        ),
    )
    return latest, best


def save_state(manager, step, state, metadata, metrics=None, iterator=None) -> None:
    """Saves ``state`` (and the position of the grain ``iterator``, per process) as ``step``;
    a save that fails at once (a full disk) raises CheckpointSaveError."""
    import grain
    import orbax.checkpoint as ocp

    items = {"state": ocp.args.StandardSave(state), "meta": ocp.args.JsonSave(metadata)}
    if iterator is not None:
        items["data"] = grain.checkpoint.CheckpointSave(iterator)
    finish_saves(manager)  # orbax waits for the previous save anyway: name its failure
    try:
        manager.save(step, args=ocp.args.Composite(**items), metrics=metrics)
    except Exception as e:  # noqa: BLE001 - a save that fails at once (a full disk) stops the run
        raise save_error(manager, e, step) from e


def _iterator_item(manager, step, iterator):
    """The restore argument for ``iterator``: grain's per-process files, or the one JSON state
    that checkpoints written before them hold (restored with ``set_state``)."""
    import grain
    import jax
    import orbax.checkpoint as ocp

    name = f"process_{jax.process_index()}-of-{jax.process_count()}.json"
    if (Path(manager.directory) / str(step) / "data" / name).exists():
        return grain.checkpoint.CheckpointRestore(iterator), None
    return ocp.args.JsonRestore(), iterator


def restore_state(path_or_manager, abstract_state, step=None, iterator=None):
    """-> (state, metadata) of ``step`` (default: the newest) from a manager or a checkpoint
    directory; with ``iterator``, also moves that grain iterator to the saved position."""
    import orbax.checkpoint as ocp

    if isinstance(path_or_manager, ocp.CheckpointManager):
        manager = path_or_manager
    else:
        manager = ocp.CheckpointManager(
            Path(path_or_manager).absolute(), options=ocp.CheckpointManagerOptions(create=False)
        )
    step = manager.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {manager.directory}")
    items = {"state": ocp.args.StandardRestore(abstract_state), "meta": ocp.args.JsonRestore()}
    legacy = None
    if iterator is not None:
        items["data"], legacy = _iterator_item(manager, step, iterator)
    restored = manager.restore(step, args=ocp.args.Composite(**items))
    if legacy is not None:
        legacy.set_state(restored["data"])
    return restored["state"], restored["meta"]


def _locate(checkpoint: Path, step: int | None = None):
    """-> (its orbax manager, the step to read) of a manager dir or a step dir."""
    import orbax.checkpoint as ocp

    if not checkpoint.is_dir():
        raise FileNotFoundError(f"{checkpoint}: no such checkpoint folder")
    if (checkpoint / "meta").is_dir() or (checkpoint / "state").is_dir():
        if not checkpoint.name.isdigit():
            raise FileNotFoundError(
                f"{checkpoint}: a checkpoint step folder, but orbax finds a step only under its "
                f"number, not {checkpoint.name!r}: rename it to its step (e.g. "
                f"{checkpoint.parent / '1'}) or give the folder that holds it"
            )
        manager_dir, step = checkpoint.parent, int(checkpoint.name)
    else:
        manager_dir = checkpoint
    manager = ocp.CheckpointManager(manager_dir, options=ocp.CheckpointManagerOptions(create=False))
    step = manager.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{checkpoint}: no checkpoint found (expected a step folder)")
    return manager, step


def checkpoint_step(checkpoint: str | Path) -> int:
    """The step ``load_model(checkpoint)`` loads now (a manager dir's newest)."""
    return _locate(Path(checkpoint).absolute())[1]


def load_model(checkpoint: str | Path, config=None, step: int | None = None):
    """-> (model in eval mode, config) from a checkpoint dir (a manager dir or a step dir).

    ``config``: a Config to evaluate with; the network's own fields (``NETWORK_FIELDS``:
    model, preset, input, ablations, SSM sizes, GR-ConvNet width) come from the checkpoint's.
    ``step``: that step of a manager dir (default: its newest; see ``checkpoint_step``)."""
    import jax
    import orbax.checkpoint as ocp
    from flax import nnx

    from hmt_jax.config import Config
    from hmt_jax.train.state import init_state

    manager, step = _locate(Path(checkpoint).absolute(), step)
    manager_dir = Path(manager.directory)
    meta = restore_or_explain(
        manager,
        step,
        lambda s: manager.restore(s, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"],
    )
    saved = Config.create(**meta["config"])
    if config is not None:
        saved = config.replace(**{f: saved.get(f) for f in NETWORK_FIELDS})
    graphdef, state = init_state(saved)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    restored, _ = restore_or_explain(
        manager, step, lambda s: restore_state(manager, abstract, s), saved
    )
    model, _ = nnx.merge(graphdef, restored)
    model.eval()
    check_finite_model(model, f"checkpoint {manager_dir / str(step)}")
    return model, saved


# --------------------------------------------------------------------------- faults


def finish_saves(*managers) -> None:
    """Waits for the pending saves; a failed one raises CheckpointSaveError."""
    for m in managers:
        try:
            m.wait_until_finished()
        except Exception as e:  # noqa: BLE001
            raise save_error(m, e) from e


def _readable(manager, step: int) -> bool:
    """Whether checkpoint ``step`` reads back as saved (without a target structure)."""
    import orbax.checkpoint as ocp

    items = {"state": ocp.args.StandardRestore(), "meta": ocp.args.JsonRestore()}
    try:
        manager.restore(step, args=ocp.args.Composite(**items))
    except Exception:  # noqa: BLE001 - any failure to read is damage
        return False
    return True


def _network_differences(manager, step: int, config) -> list[str]:
    """The network fields (``NETWORK_FIELDS``) in which checkpoint ``step``'s saved config and
    ``config`` differ; empty if unknown."""
    import orbax.checkpoint as ocp

    from hmt_jax.train.workdir import config_differences

    try:
        meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        saved = {f: meta["config"][f] for f in NETWORK_FIELDS if f in meta["config"]}
    except Exception:  # noqa: BLE001 - a checkpoint without the config: nothing to compare
        return []
    want = {f: config.get(f) for f in NETWORK_FIELDS}
    return config_differences(saved, want, ignore=set(want) - set(saved))


def restore_or_explain(manager, step: int, restore: Callable[[int], Any], config=None) -> Any:
    """``restore(step)``, or DamagedCheckpointError naming the checkpoint if its files do not
    read back, or CheckpointMismatchError if they read but do not fit the target (another
    network: the fields in which its saved config and ``config`` differ are named). Either
    is one line; orbax's own mismatch report is a diff of the whole structure."""
    try:
        return restore(step)
    except Exception as e:  # noqa: BLE001 - sorted below into damage and mismatch
        where = Path(manager.directory) / str(step)
        if not where.exists():
            raise FileNotFoundError(
                f"checkpoint {where} was removed while being read (a training running there "
                "replaced it?): rerun to read the newer one"
            ) from e
        if not _readable(manager, step):
            raise DamagedCheckpointError(f"checkpoint {where} is damaged: {cause(e)}") from e
        diff = _network_differences(manager, step, config) if config is not None else []
        raise CheckpointMismatchError(
            f"checkpoint {where} does not fit the network restored into it"
            + (f" ({'; '.join(diff)})" if diff else "")
            + f": {cause(e).rstrip(':')}; rerun with the run's settings or choose another "
            "--workdir"
        ) from e


def restore_newest_intact(
    manager, restore: Callable[[int], Any], workdir: str | Path, config=None
) -> tuple[int, Any] | None:
    """-> (step, ``restore(step)``) of the newest checkpoint in ``manager`` that reads back,
    or None if there is none. Each damaged one newer than it is moved to
    ``<workdir>/damaged_checkpoints/`` (so that the run can save that step again) and named.

    Every process of a multi-host run calls it. They agree on each step (one that any of
    them cannot read is damaged for all, so all restore the same step), and process 0 alone
    moves a damaged folder, after every process has tried it: on a shared filesystem two
    movers, or a reader behind a mover, would race.
    """
    import jax

    from hmt_jax import parallel

    primary = jax.process_index() == 0
    damaged = []
    for step in sorted(manager.all_steps(), reverse=True):
        src = Path(manager.directory) / str(step)
        error = None
        try:
            result = restore_or_explain(manager, step, restore, config)
        except DamagedCheckpointError as e:
            error = e
        if not parallel.any_process(error is not None):
            return step, result
        dest = Path(workdir) / DAMAGED_DIR / f"{src.parent.name}-{step}"
        if primary:
            if dest.exists():
                shutil.rmtree(dest)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(src, dest)
            reason = error or f"checkpoint {src} is damaged: unreadable on another process"
            _say(f"{reason}; moved it to {dest}")
        parallel.barrier(f"checkpoints.moved.{src.parent.name}.{step}")
        manager.reload()
        damaged.append(str(dest))
    if damaged:
        raise DamagedCheckpointError(
            f"no intact checkpoint in {manager.directory}; the damaged ones were moved to "
            f"{Path(workdir) / DAMAGED_DIR}: rerun to start the run afresh"
        )
    return None


def discard_after(step: int, *managers) -> list[int]:
    """Deletes the checkpoints newer than ``step`` that a run resuming from ``step`` will
    save again (a best checkpoint of the epoch after a lost one); -> the steps deleted."""
    gone = []
    for m in managers:
        for s in sorted(m.all_steps()):
            if s > step:
                m.delete(s)
                gone.append(s)
                _say(f"removed {Path(m.directory) / str(s)}: newer than step {step}, resumed from")
    return gone


class StopRequest:
    """Set (``signum``) by the first SIGINT / SIGTERM while ``stop_on_signals`` is active and
    the training loop has armed it (``armed``); unarmed, a signal stops at once."""

    signum: int | None = None
    armed: bool = False

    def __bool__(self) -> bool:
        return self.signum is not None


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGINT, signal.SIGTERM)) -> Iterator[StopRequest]:
    """A StopRequest that SIGINT / SIGTERM set instead of interrupting, while armed (module
    doc). Outside the training loop (building the dataset, the final report) a signal raises
    TrainingInterrupted at once. Only in the main thread (where Python runs signal handlers)
    and not for a signal the process was started ignoring (a shell's background job ignores
    SIGINT); elsewhere it is never set."""
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {}

    def handler(signum, frame):
        name = signal.Signals(signum).name
        if not stop.armed:
            raise TrainingInterrupted(f"stopped by {name} (no training step under way)", signum)
        stop.signum = signum
        for s, h in previous.items():  # a second signal acts at once
            signal.signal(s, h)
        _say(
            f"\n{name}: stopping after this step, once its checkpoint is saved (send it again "
            "to stop at once)"
        )

    for s in signals:
        if signal.getsignal(s) is not signal.SIG_IGN:
            previous[s] = signal.signal(s, handler)
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def stop_training(stop: StopRequest, step: int, latest, others, save: Callable[[], None]):
    """Ends a run that ``stop`` asks to stop: finishes the pending saves, saves ``step`` to
    ``latest`` unless it was just saved, and raises TrainingInterrupted saying what was kept."""
    finish_saves(latest, *others)
    if latest.latest_step() != step:
        save()
        finish_saves(latest)
    name = signal.Signals(stop.signum).name
    raise TrainingInterrupted(
        f"stopped by {name} at step {step}: kept checkpoint step {step} in {latest.directory}; "
        "rerun the same command to resume",
        stop.signum,
    )


__all__ = [
    "CheckpointMismatchError",
    "CheckpointSaveError",
    "DamagedCheckpointError",
    "NonFiniteModelError",
    "check_finite_model",
    "checkpoint_step",
    "StopRequest",
    "discard_after",
    "TrainingInterrupted",
    "finish_saves",
    "load_model",
    "raise_save_errors",
    "remove_unfinished_saves",
    "restore_newest_intact",
    "restore_or_explain",
    "restore_state",
    "run_managers",
    "save_state",
    "save_error",
    "stop_on_signals",
    "stop_training",
]
