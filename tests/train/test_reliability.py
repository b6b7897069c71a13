"""Faults and bad input around a training run: each ends in one clear message, keeps what was
done and loses nothing silently (docs/reliability.md lists them with these tests).

Training runs use the tiny preset on the 48-scene ``smoke`` config with the flags of the
resume test in tests/train/test_train.py (2 epochs of 3 steps), so that they share its compiled
programs through the persistent compilation cache.
"""

from __future__ import annotations

import errno
import json
import logging
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest

from hmt_jax import cli
from hmt_jax.config import Config
from hmt_jax.testing import REPO, train_with_signal
from hmt_jax.train.checkpoints import CheckpointSaveError, DamagedCheckpointError
from hmt_jax.train.workdir import (
    ConfigChangedError,
    WorkdirBusyError,
    WorkdirLock,
    check_resumable,
    config_differences,
    truncate_metrics,
)

sys.path.insert(0, str(REPO))
import evaluate  # noqa: E402
import train  # noqa: E402


@pytest.fixture(scope="module")
def data_dir(smoke_data_dir):
    return smoke_data_dir  # conftest.py


# GG-CNN2 at 64 px: what these tests check (signals, checkpoints, skipped steps) is the
# loop's, whatever the network; its step compiles in seconds where the tiny HMT's takes tens.
def _args(data_dir, *extra):
    return [
        *("--dataset-config", "smoke", "--data-dir", str(data_dir)),
        *("--model", "ggcnn2", "--preset", "tiny"),
        *("--epochs", "2", "--batch-size", "4", "--max-steps-per-epoch", "3"),
        *("--checkpoint-every-steps", "2"),
        *extra,
    ]


def _steps(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir()) if directory.is_dir() else []


def _rows(workdir: Path) -> list[dict]:
    return [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]


# --------------------------------------------------------------------------- signals


@pytest.fixture(scope="module")
def interrupted(data_dir, tmp_path_factory):
    """A run sent SIGINT just after its first epoch ended (step 3 of 6), while the epoch's
    checkpoint saves are still in flight."""
    workdir = tmp_path_factory.mktemp("interrupted") / "run"
    proc = train_with_signal(_args(data_dir, "--workdir", workdir), at=3, how="SIGINT")
    return workdir, proc


def test_sigint_finishes_the_pending_save_and_says_what_was_kept(interrupted):
    workdir, proc = interrupted
    assert proc.returncode == 130, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert "SIGINT: stopping after this step, once its checkpoint is saved" in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last == (
        f"train.py: error: stopped by SIGINT at step 3: kept checkpoint step 3 in "
        f"{(workdir / 'checkpoints').absolute()}; rerun the same command to resume"
    )
    # Complete checkpoints only (no orbax temporary folder), the epoch's among them.
    assert _steps(workdir / "checkpoints") == ["2", "3"]
    assert _steps(workdir / "best") == ["3"]
    mgr = ocp.CheckpointManager((workdir / "checkpoints").absolute())
    meta = mgr.restore(3, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    assert meta["config"]["epochs"] == 2
    assert [r["step"] for r in _rows(workdir)] == [3]


def test_unfinished_and_damaged_checkpoints_are_named_and_resume_truncates_the_metrics(
    interrupted, data_dir, tmp_path, capsys
):
    from hmt_jax.train.trainer import train_and_evaluate

    workdir = tmp_path / "run"
    shutil.copytree(interrupted[0], workdir)
    data = workdir / "checkpoints" / "3" / "state" / "ocdbt.process_0" / "d"
    max(data.iterdir(), key=lambda p: p.stat().st_size).unlink()  # one data file lost
    unfinished = workdir / "checkpoints" / "4.orbax-checkpoint-tmp"  # a save cut short
    (unfinished / "state").mkdir(parents=True)
    config, _ = train.parse_args(_args(data_dir))
    report = train_and_evaluate(config, workdir)
    err = capsys.readouterr().err
    assert f"removed {unfinished}: an unfinished checkpoint save" in err
    moved = workdir / "damaged_checkpoints" / "checkpoints-3"
    assert f"checkpoint {(workdir / 'checkpoints' / '3').absolute()} is damaged: " in err
    assert f"moved it to {moved}" in err and moved.is_dir()
    assert "resumed from step 2" in err
    # The epoch-1 row came from the lost step 3: dropped on resume, then written once again.
    assert "dropped 1 row(s) after step 2" in err
    assert [(r["epoch"], r["step"]) for r in _rows(workdir)] == [(1, 3), (2, 6)]
    assert report["step"] == 6 and _steps(workdir / "checkpoints")[-1] == "6"


# orbax's abandoned restore tasks end on its closed event loop when collected (an
# "Event loop is closed" that cli.run hides from a command line's stderr).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_evaluate_names_a_damaged_checkpoint(interrupted, tmp_path, capsys):
    from hmt_jax.evaluate.trained import evaluate as evaluate_run

    workdir = tmp_path / "run"
    shutil.copytree(interrupted[0], workdir)
    (workdir / "best" / "3" / "state" / "manifest.ocdbt").unlink()
    with pytest.raises(DamagedCheckpointError, match="best/3 is damaged: "):
        evaluate_run(workdir)
    status = cli.run(evaluate.main, ["--workdir", str(workdir)], prog="evaluate.py")
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "Traceback" not in err[0]
    assert err[0].startswith(
        f"evaluate.py: error: checkpoint {(workdir / 'best' / '3').absolute()}"
    )
    assert not (workdir / "eval").exists()


def test_signals_outside_the_loop_stop_at_once_inside_after_the_step():
    import os
    import signal

    from hmt_jax.train.checkpoints import TrainingInterrupted, stop_on_signals

    before = signal.getsignal(signal.SIGTERM)
    with stop_on_signals() as stop:
        # Unarmed (building the dataset): at once, nothing to wait for.
        with pytest.raises(TrainingInterrupted, match="stopped by SIGTERM") as e:
            os.kill(os.getpid(), signal.SIGTERM)
        assert cli.exit_status(e.value) == 143
        stop.armed = True  # the training loop: noted, acted on after the step
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signum == signal.SIGTERM
        assert signal.getsignal(signal.SIGTERM) is before  # a second one acts at once
    assert signal.getsignal(signal.SIGTERM) is before


# --------------------------------------------------------------------------- full disk


def test_full_disk_stops_the_run_at_the_failed_save(data_dir, tmp_path, monkeypatch):
    from orbax.checkpoint._src.handlers import json_checkpoint_handler as jch

    from hmt_jax.train.trainer import train_and_evaluate

    real = jch.JsonCheckpointHandler._save_fn

    async def full_disk(self, item, directory):
        if "checkpoints/2." in str(directory):  # the mid-epoch save of step 2
            raise OSError(errno.ENOSPC, "No space left on device", str(directory / "metadata"))
        return await real(self, item, directory)

    monkeypatch.setattr(jch.JsonCheckpointHandler, "_save_fn", full_disk)
    seen = []
    workdir = tmp_path / "run"
    config, _ = train.parse_args(_args(data_dir))
    with pytest.raises(CheckpointSaveError) as err:
        train_and_evaluate(config, workdir, on_step=lambda step, _: seen.append(step))
    msg = str(err.value)
    assert msg.startswith(f"saving checkpoint step 2 in {(workdir / 'checkpoints').absolute()}")
    assert "No space left on device" in msg and "rerun the same command to resume" in msg
    assert seen[-1] <= 3  # at once: the next step, not the next save an epoch later
    assert _steps(workdir / "checkpoints") == []  # the partial folder is gone
    assert cli.exit_status(err.value) == cli.EXIT_FAILED


# --------------------------------------------------------------------------- non-finite


class _NaNImages:
    """A real task whose training images are NaN: every step is non-finite."""

    def __init__(self, task):
        self.task = task
        self.train_size, self.val_size = task.train_size, task.val_size
        self.split_report = task.split_report

    def train_iterator(self, num_epochs=None, seed=0):
        # A grain map keeps it a checkpointable grain iterator, as the loop saves it.
        ds = self.task.train_dataset(num_epochs, seed)
        return iter(ds.map(lambda b: {**b, "image": np.full_like(b["image"], np.nan)}))

    def eval_batches(self, **kw):
        return self.task.eval_batches(**kw)


def test_non_finite_hyper_parameters_are_argument_errors(capsys):
    for value in ("nan", "inf", "-inf"):
        with pytest.raises(SystemExit) as e:
            train.parse_args([f"--lr={value}"])
        assert e.value.code == 2
        assert f"--lr {float(value)}: must be a finite number" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--val-fraction nan: must be a finite number"):
        Config.create(val_fraction=float("nan"))


def test_a_run_with_only_non_finite_steps_fails_without_a_best_checkpoint(data_dir, tmp_path):
    from hmt_jax.data import make_task
    from hmt_jax.train.trainer import NonFiniteLossError, train_fold

    config, _ = train.parse_args(_args(data_dir))
    task = _NaNImages(make_task(config, workdir=tmp_path))
    with pytest.raises(NonFiniteLossError) as e:
        train_fold(config, tmp_path / "run", task)
    # An epoch's worth (3 steps) of skips in a row ends it: no epoch of nothing goes by.
    assert str(e.value).startswith(
        "every training step was non-finite (steps 1-3): nothing was learned; "
    )
    assert _steps(tmp_path / "run" / "best") == []


class _OneNaNBatchPerEpoch(_NaNImages):
    """Training images NaN at the first step of each epoch (of 3 steps) only."""

    def train_iterator(self, num_epochs=None, seed=0):
        seen = [0]

        def poison(b):
            seen[0] += 1
            return {**b, "image": np.full_like(b["image"], np.nan)} if seen[0] % 3 == 1 else b

        return iter(self.task.train_dataset(num_epochs, seed).map(poison))


def test_skipped_steps_are_reported_per_epoch(data_dir, tmp_path):
    from hmt_jax.data import make_task
    from hmt_jax.train.trainer import train_fold

    config, _ = train.parse_args(_args(data_dir, "--checkpoint-every-steps", "0"))
    task = _OneNaNBatchPerEpoch(make_task(config, workdir=tmp_path))
    report = train_fold(config, tmp_path / "run", task)
    assert report["skipped_nonfinite_per_epoch"] == [1, 1]
    saved = json.loads((tmp_path / "run" / "report.json").read_text())
    assert saved["skipped_nonfinite_per_epoch"] == [1, 1]
    # The loss averages the two finite steps of each epoch; a skipped one counts as nothing.
    assert all(
        np.isfinite(r["train_loss"]) and r["skipped_nonfinite"] == 1
        for r in _rows(tmp_path / "run")
    )


def _ggcnn2_args(data_dir, *extra):
    return [
        *("--dataset-config", "smoke", "--data-dir", str(data_dir), "--model", "ggcnn2"),
        *("--batch-size", "4", "--max-steps-per-epoch", "3", "--epochs", "3"),
        *extra,
    ]


def test_a_skipped_step_leaves_the_whole_state_untouched(data_dir, tmp_path):
    """The step's rollback is real (nnx.merge shares the state's variables unless copied),
    and a finite loss whose update overflows is skipped too."""
    import jax

    from hmt_jax.data import make_task
    from hmt_jax.train.trainer import all_finite, init_state, make_train_step

    config, _ = train.parse_args(_ggcnn2_args(data_dir, "--lr", "1e9"))
    task = make_task(config, workdir=tmp_path)
    graphdef, state = init_state(config, 0, 9)
    step = jax.jit(make_train_step(graphdef))
    it = task.train_iterator(num_epochs=1, seed=0)
    finite = []
    for _ in range(4):
        b = next(it)
        before = [np.asarray(x).copy() for x in jax.tree.leaves(state) if x.dtype.kind == "f"]
        state, out = step(state, {"image": b["image"], "target": b["target"]})
        finite.append(bool(out["finite"]))
        assert bool(all_finite(state)), f"step {len(finite)} left a non-finite state"
        if not finite[-1]:
            after = [np.asarray(x) for x in jax.tree.leaves(state) if x.dtype.kind == "f"]
            for x, y in zip(before, after, strict=True):
                np.testing.assert_array_equal(x, y)
    assert finite[0] and not all(finite)  # 1e9 diverges within these steps


def test_a_diverging_run_stops_naming_the_step_and_keeps_only_finite_models(
    data_dir, tmp_path, capsys
):
    from hmt_jax.deploy import export
    from hmt_jax.train.checkpoints import NonFiniteModelError, load_model, run_managers, save_state
    from hmt_jax.train.trainer import NonFiniteLossError, all_finite, train_and_evaluate

    config, _ = train.parse_args(_ggcnn2_args(data_dir, "--lr", "1e9"))
    workdir = tmp_path / "run"
    with pytest.raises(NonFiniteLossError) as e:
        train_and_evaluate(config, workdir)
    ckpts = (workdir / "checkpoints").absolute()
    assert str(e.value) == (
        "training diverged: every step since step 3 had a non-finite loss, gradient or update "
        f"(3 in a row, to step 5); kept checkpoint step 3 in {ckpts} (finite: the parameters "
        "after step 2); lower --lr (now 1e+09) or check the data"
    )
    assert cli.exit_status(e.value) == cli.EXIT_FAILED
    assert not (workdir / "report.json").exists()
    for d in ("checkpoints", "best"):
        mgr = ocp.CheckpointManager((workdir / d).absolute())
        for s in mgr.all_steps():
            state = mgr.restore(s, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
            assert bool(all_finite(state["state"])), f"{d}/{s} is not finite"
    model, saved = load_model(workdir / "best")  # finite, so it loads
    # A checkpoint of non-finite parameters (one saved before this check) is refused by
    # everything that loads one: evaluation, export, the predictor.
    from flax import nnx

    from hmt_jax.train.trainer import init_state

    graphdef, state = init_state(saved)
    model, opt = nnx.merge(graphdef, state)
    model.heads.kernel[...] = model.heads.kernel[...] * np.nan
    latest, best = run_managers(tmp_path / "old", 1)
    save_state(best, 3, nnx.state((model, opt)), {"config": saved.to_dict()}, {"val_accuracy": 0})
    best.wait_until_finished()
    with pytest.raises(NonFiniteModelError, match=r"best/3: \d[\d,]* of [\d,]+ parameters are non"):
        load_model(tmp_path / "old" / "best")
    argv = ["--checkpoint", str(tmp_path / "old" / "best"), "--out", str(tmp_path / "m.hmt")]
    capsys.readouterr()
    assert cli.run(export.main, argv, prog="export") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "parameters are non-finite" in err
    assert not (tmp_path / "m.hmt").exists()


# --------------------------------------------------------------------------- the workdir

HOLD_LOCK = r"""
import sys
sys.path.insert(0, sys.argv[1])
from hmt_jax.train.workdir import WorkdirLock
lock = WorkdirLock(sys.argv[2]).acquire()
print("locked", flush=True)
sys.stdin.read()
"""


def test_second_run_on_a_workdir_is_refused_naming_the_holder(tmp_path):
    from hmt_jax.train.trainer import train_and_evaluate

    workdir = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(REPO), str(workdir)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(WorkdirBusyError, match=f"in use by process {holder.pid} on "):
            train_and_evaluate(Config.create(preset="tiny"), workdir)
        assert not (workdir / "config.json").exists()  # refused before writing anything
    finally:
        holder.communicate("", timeout=60)
    with WorkdirLock(workdir):  # the holder is gone: the lock is free, no stale file blocks it
        pass


def test_changed_settings_are_refused_naming_the_fields(tmp_path):
    from hmt_jax.train.trainer import train_and_evaluate

    workdir = tmp_path / "run"
    old = Config.for_dataset("synthetic_grasp", preset="tiny", epochs=2)
    (workdir / "checkpoints" / "3").mkdir(parents=True)
    stored = old.to_dict()
    del stored["use_skips"]  # written before that field existed: its default is assumed
    (workdir / "config.json").write_text(json.dumps(stored))
    new = old.replace(epochs=3, lr=5e-4)
    with pytest.raises(ConfigChangedError) as e:
        train_and_evaluate(new, workdir)
    assert "epochs: 2 there, 3 here; lr: 0.001 there, 0.0005 here" in str(e.value)
    assert "--allow-changed-config" in str(e.value)
    # untouched (compared as JSON: the stored zoom pair reads back as a list)
    assert json.loads((workdir / "config.json").read_text()) == json.loads(json.dumps(stored))
    assert check_resumable(workdir, new, allow_changed=True) == [
        "epochs: 2 there, 3 here",
        "lr: 0.001 there, 0.0005 here",
    ]
    # Where data lives, workers, checkpoint cadence, the fold trained: the same run.
    same = old.replace(num_workers=2, data_dir="/elsewhere", checkpoint_every_steps=5)
    assert check_resumable(workdir, same) == []
    # No training state yet (the first command failed before a checkpoint): nothing to resume.
    shutil.rmtree(workdir / "checkpoints")
    assert check_resumable(workdir, new) == []
    assert config_differences({"preset": "tiny"}, {"preset": "small"}) == [
        "preset: 'tiny' there, 'small' here"
    ]


def test_resume_drops_metrics_rows_after_the_checkpoint_and_cut_lines(tmp_path, capsys):
    rows = [{"epoch": 1, "step": 3}, {"epoch": 2, "step": 6}]
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"epoch": 3, "st')
    assert truncate_metrics(tmp_path, 3) == 2
    assert _rows(tmp_path) == rows[:1]
    assert "dropped 2 row(s) after step 3" in capsys.readouterr().err
    assert truncate_metrics(tmp_path, 3) == 0


# --------------------------------------------------------------------------- early errors


def test_bad_flags_fail_before_the_dataset_is_built(capsys):
    from hmt_jax.config import PRESETS, SCAN_IMPLS
    from hmt_jax.models.hmt import PRESETS as MODEL_PRESETS
    from hmt_jax.ops import IMPLS

    assert set(SCAN_IMPLS) == {"auto", *IMPLS} and PRESETS == MODEL_PRESETS
    for argv, needle in (
        (["--scan-impl", "nonsense"], "argument --scan-impl: invalid choice: 'nonsense'"),
        (["--max-steps-per-epoch", "-1"], "--max-steps-per-epoch -1: must be >= 0"),
        (["--checkpoint-every-steps", "-2"], "--checkpoint-every-steps -2: must be >= 0"),
    ):
        with pytest.raises(SystemExit) as e:
            train.parse_args(argv)
        assert e.value.code == 2 and needle in capsys.readouterr().err
    with pytest.raises(ValueError, match="--scan-impl 'nonsense': choose from"):
        Config.create(scan_impl="nonsense")


def test_evaluate_a_missing_folder_creates_nothing(tmp_path, capsys):
    from hmt_jax.evaluate.trained import evaluate as evaluate_run
    from hmt_jax.train.checkpoints import load_model

    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="no such run folder or checkpoint"):
        evaluate_run(missing)
    with pytest.raises(FileNotFoundError, match="no such checkpoint folder"):
        load_model(missing / "best")
    assert cli.run(evaluate.main, ["--workdir", str(missing)], prog="evaluate.py") == 2
    assert capsys.readouterr().err == (
        f"evaluate.py: error: {missing}: no such run folder or checkpoint\n"
    )
    assert list(tmp_path.iterdir()) == []


def test_export_cli_one_line_for_a_missing_checkpoint(tmp_path, capsys):
    from hmt_jax.deploy import export

    argv = ["--checkpoint", str(tmp_path / "none"), "--out", str(tmp_path / "m.hmt")]
    assert cli.run(export.main, argv, prog="python -m hmt_jax.deploy.export") == 2
    err = capsys.readouterr().err
    want = f"{tmp_path / 'none'}: no such checkpoint folder"
    assert err == f"python -m hmt_jax.deploy.export: error: {want}\n"
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- the CLI


def _raises(exc):
    def main(argv):
        raise exc

    return main


@pytest.mark.parametrize(
    "exc, status",
    [
        (ValueError("--thing 3: must be even"), 2),
        (FileNotFoundError("/data/x: no such file"), 2),
        (ConfigChangedError("W holds a run with other settings"), 2),
        (OSError(errno.ENOSPC, "No space left on device", "/full/f"), 1),
        (CheckpointSaveError("saving checkpoint step 2 ... failed"), 1),
        (KeyboardInterrupt(), 130),
    ],
)
def test_cli_user_errors_are_one_line(exc, status, capsys):
    assert cli.run(_raises(exc), [], prog="prog") == status
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("prog: error: ") and "Traceback" not in err
    assert (str(exc) or "interrupted") in err


def test_cli_debug_shows_the_traceback_and_bugs_keep_it(capsys, monkeypatch):
    assert cli.run(_raises(ValueError("bad")), ["--debug"], prog="prog") == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.endswith("prog: error: bad\n")
    assert cli.run(_raises(ZeroDivisionError("a bug")), [], prog="prog") == 1
    assert "Traceback" in capsys.readouterr().err  # not ours to summarise
    # orbax's own log of a failed background save is hidden: the run's error says it once.
    hide = cli._HideOrbaxErrors()
    orbax_file = str(Path(ocp.__file__).parent / "checkpoint_manager.py")
    record = logging.LogRecord("absl", logging.ERROR, orbax_file, 1, "save failed", (), None)
    assert not hide.filter(record)
    record.levelno, record.pathname = logging.WARNING, orbax_file
    assert hide.filter(record)
    record.levelno, record.pathname = logging.ERROR, __file__
    assert hide.filter(record)
    lost = logging.LogRecord(
        "asyncio", logging.ERROR, "x", 1, "Task exception was never retrieved", (), None
    )
    assert not hide.filter(lost)
    passed = []
    monkeypatch.setattr(cli, "_previous_unraisablehook", passed.append)
    closed = types.SimpleNamespace(exc_value=RuntimeError("Event loop is closed"))
    other = types.SimpleNamespace(exc_value=RuntimeError("something else"))
    cli._quiet_unraisable(closed)
    cli._quiet_unraisable(other)
    assert passed == [other]


def test_train_cli_missing_manual_dir_is_one_message(tmp_path):
    missing = tmp_path / "cornell"
    proc = subprocess.run(
        [sys.executable, "train.py", "--dataset", "cornell", "--manual-dir", str(missing)]
        + ["--preset", "tiny", "--workdir", str(tmp_path / "run")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"train.py: error: cornell: manual dir {missing} does not exist" in proc.stderr
    assert proc.stderr.count("Download the Cornell grasping dataset") == 1


# --------------------------------------------------------------------------- diagnose, evaluate


def test_diagnose_names_a_missing_or_empty_folder_and_writes_nothing(tmp_path):
    missing, empty = tmp_path / "nowhere", tmp_path / "empty"
    empty.mkdir()
    for path, needle in (
        (missing, f"{missing}: no such run folder or checkpoint"),
        (empty, f"{empty}: holds no checkpoint (no best/, fold_*/best/ or step folder)"),
    ):
        # python -m: what was a 15-line traceback (and a diagnosis/ beside the folder)
        proc = subprocess.run(
            [sys.executable, "-m", "hmt_jax.evaluate.diagnose", "--workdir", str(path)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 2, proc.stderr[-2000:]
        assert proc.stderr.count("\n") == 1, proc.stderr
        assert proc.stderr.startswith(f"python -m hmt_jax.evaluate.diagnose: error: {needle}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]
    assert list(empty.iterdir()) == []


def test_loss_terms_figure_of_a_run_with_a_wholly_skipped_epoch():
    from hmt_jax.evaluate.diagnose import loss_terms_figure

    rows = [
        {"epoch": 1, "train_loss": 1.2, "train_cos": 0.5, "val_accuracy": 0.1},
        # every step skipped: no terms (train_loss null, or 0.0 from runs before that)
        {"epoch": 2, "train_loss": None, "skipped_nonfinite": 3, "val_accuracy": 0.1},
        {"epoch": 3, "train_loss": 0.0, "skipped_nonfinite": 3, "val_accuracy": 0.1},
    ]
    assert loss_terms_figure(rows).shape[2] == 3  # was KeyError: 'train_cos'
    assert loss_terms_figure(rows[1:]).shape[2] == 3


def test_evaluate_names_a_run_without_best_and_a_renamed_step_folder(tmp_path, capsys):
    from hmt_jax.train.checkpoints import load_model

    run = tmp_path / "run"
    for d in ("checkpoints/2/state", "checkpoints/3/state", "best"):  # no best model yet
        (run / d).mkdir(parents=True)
    assert cli.run(evaluate.main, ["--workdir", str(run)], prog="evaluate.py") == 2
    assert capsys.readouterr().err == (
        f"evaluate.py: error: {run}: no best/ checkpoint yet (one is saved when an epoch ends "
        f"with a finite step); {run / 'checkpoints'} holds step(s) 2, 3: evaluate one with "
        f"--checkpoint {run / 'checkpoints'}\n"
    )
    assert not (run / "eval").exists()
    renamed = tmp_path / "my_model"  # a step folder copied under another name
    (renamed / "state").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="a checkpoint step folder, but orbax finds a "):
        load_model(renamed)  # was: invalid literal for int() with base 10: 'my_model'


# --------------------------------------------------------------------------- another network


@pytest.fixture(scope="module")
def ggcnn2_run(data_dir, tmp_path_factory):
    """A finished GG-CNN2 run: 1 epoch of 2 steps."""
    from hmt_jax.train.trainer import train_and_evaluate

    workdir = tmp_path_factory.mktemp("ggcnn2") / "run"
    config, _ = train.parse_args(
        _ggcnn2_args(data_dir, "--epochs", "1", "--max-steps-per-epoch", "2")
    )
    train_and_evaluate(config, workdir)
    return config, workdir


def test_allow_changed_config_with_another_network_is_one_line_and_changes_nothing(
    ggcnn2_run, tmp_path, capsys, monkeypatch
):
    from hmt_jax.train.checkpoints import CheckpointMismatchError
    from hmt_jax.train.trainer import parameter_shapes, train_and_evaluate

    config, original = ggcnn2_run
    workdir = tmp_path / "run"
    shutil.copytree(original, workdir)
    stored = (workdir / "config.json").read_text()
    other = config.replace(model="grconvnet")

    def not_built(*a, **k):
        raise AssertionError("the dataset was built before the settings were checked")

    with monkeypatch.context() as mp:
        mp.setattr("hmt_jax.data.make_task", not_built)
        with pytest.raises(ConfigChangedError) as e:
            train_and_evaluate(other, workdir, allow_changed_config=True)
    assert str(e.value) == (
        f"{workdir} holds a run of another network (model: 'ggcnn2' there, 'grconvnet' here): "
        "its checkpoints cannot be resumed by this one, even with --allow-changed-config; "
        "rerun with its settings or choose another --workdir"
    )
    assert capsys.readouterr().err == ""  # not even the "resuming with changed settings" note
    assert (workdir / "config.json").read_text() == stored
    # A workdir whose config.json an earlier command already rewrote (the checkpoints are
    # still GG-CNN2's): the restore's mismatch is one line too, naming the difference, where
    # orbax printed its 185-line structure diff.
    (workdir / "config.json").write_text(json.dumps(other.to_dict()))
    with pytest.raises(CheckpointMismatchError) as e:
        train_and_evaluate(other, workdir)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 400, msg
    assert msg.startswith(
        f"checkpoint {(workdir / 'checkpoints').absolute() / '2'} does not fit the network "
        "restored into it (model: 'ggcnn2' there, 'grconvnet' here): "
    )
    assert json.loads((workdir / "config.json").read_text())["model"] == "grconvnet"  # as it was
    # A change of a network field that leaves the parameters as they are still resumes.
    drop = Config.create(model="grconvnet", dropout=0.1)
    assert parameter_shapes(drop) == parameter_shapes(drop.replace(dropout=0.3))


def test_evaluate_records_the_step_and_says_when_a_training_holds_the_run(
    ggcnn2_run, tmp_path, capsys
):
    from hmt_jax.evaluate.trained import evaluate as evaluate_run
    from hmt_jax.train.workdir import training_holder

    _, workdir = ggcnn2_run
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(REPO), str(workdir)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"  # a training running there
        report = evaluate_run(workdir, out_dir=tmp_path / "eval")
    finally:
        holder.communicate("", timeout=60)
    err = capsys.readouterr().err
    assert f"note: {workdir} is in use by process {holder.pid} on " in err
    assert "its best checkpoint is the best so far, not the final one" in err
    saved = json.loads((tmp_path / "eval" / "eval_report.json").read_text())
    assert saved["per_fold"][0]["step"] == report["per_fold"][0]["step"] == 2  # was absent
    assert saved["training_running"].startswith(f"process {holder.pid} on ")
    assert training_holder(workdir) is None  # it has exited: nobody holds the run
