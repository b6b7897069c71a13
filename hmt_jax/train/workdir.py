"""One run per workdir, resumed only with the settings it was started with.

``claim_workdir(workdir, config)`` is what ``train_and_evaluate`` holds while it trains:

* a lock (``<workdir>/.lock``, ``flock``): a second run on the same folder is refused with the
  holder's process id, host and command instead of interleaving metrics and checkpoints. The
  operating system releases the lock when the holder exits, however it exits, so a killed
  run leaves no stale lock.
* the stored ``config.json`` compared with the new configuration: where the folder holds
  training state (checkpoints, a report) and a setting differs, resuming would silently
  continue the old run, so it is refused naming every differing field, unless the caller
  allows the change (``train.py --allow-changed-config``). Settings that do not change what
  is computed (``RESUMABLE_FIELDS``: paths, workers, checkpoint cadence) may always change.

``truncate_metrics`` drops the ``metrics.jsonl`` rows past the step a run resumes from, so
that a rerun does not append a second copy of the epochs after its checkpoint.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

from hmt_jax.cli import UserError
from hmt_jax.config import DEFAULTS, FIELDS, RESUMABLE_FIELDS, Config
from hmt_jax.files import atomic_write_text

try:
    import fcntl
except ImportError:  # not POSIX: no lock (documented in docs/reliability.md)
    fcntl = None

LOCK_NAME = ".lock"
# What makes a folder hold a run that a new command would resume (fold folders included).
_RUN_STATE = ("checkpoints/*", "best/*", "report.json", "metrics.jsonl")


class WorkdirBusyError(UserError):
    pass


class ConfigChangedError(UserError):
    pass


def _json(value):
    return json.loads(json.dumps(value))


def config_differences(saved: dict, want: Config | dict, ignore=()) -> list[str]:
    """``"field: A there, B here"`` for each field whose stored and new values differ.

    A field missing from ``saved`` (a config written before the field existed) counts as the
    field's default, so adding a setting does not make every earlier run look changed.
    """
    want = want.to_dict() if isinstance(want, Config) else dict(want)
    saved, want = _json(saved), _json(want)
    out = []
    for k in sorted(set(saved) | set(want)):
        if k in ignore:
            continue
        a = saved.get(k, _json(DEFAULTS.get(k)))
        b = want.get(k, _json(DEFAULTS.get(k)))
        if a != b:
            out.append(f"{k}: {a!r} there, {b!r} here")
    return out


def has_run_state(workdir: Path) -> bool:
    """Whether ``workdir`` holds checkpoints, metrics or a report (its own or a fold's)."""
    return any(
        next(workdir.glob(prefix + pattern), None) is not None
        for prefix in ("", "fold_*/")
        for pattern in _RUN_STATE
    )


def check_resumable(workdir: Path, config: Config, allow_changed: bool = False) -> list[str]:
    """Raises ConfigChangedError if ``workdir`` holds a run of other settings (module doc);
    -> the differences allowed with ``allow_changed`` (empty when none)."""
    path = workdir / "config.json"
    if not path.exists() or not has_run_state(workdir):
        return []
    try:
        saved = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigChangedError(
            f"{path}: unreadable ({e}); cannot tell which settings the run in {workdir} used: "
            "repair or delete that file, or choose another --workdir"
        ) from None
    diff = config_differences(saved, config, ignore=RESUMABLE_FIELDS)
    if diff and not allow_changed:
        raise ConfigChangedError(
            f"{workdir} holds a run with other settings ({'; '.join(diff)}): rerun with its "
            "settings to resume it, choose another --workdir, or pass --allow-changed-config "
            "to resume it with the new ones"
        )
    if diff:
        _check_same_network(workdir, saved, config)
    if diff:
        print(f"{workdir}: resuming with changed settings: {'; '.join(diff)}", file=sys.stderr)
    return diff


def _check_same_network(workdir: Path, saved: dict, config: Config) -> None:
    """Refuses (before anything is built or written) a change of settings that gives the
    network other parameters: its checkpoints cannot be restored into it, and orbax would
    say so in a diff of the whole structure, after the dataset is built."""
    from hmt_jax.config import NETWORK_FIELDS

    fields = [f for f in NETWORK_FIELDS if f in saved]
    net_diff = config_differences({f: saved[f] for f in fields}, config, ignore=_not(fields))
    if not net_diff:
        return
    from hmt_jax.train.state import parameter_shapes

    try:
        old = config.replace(**{f: saved[f] for f in fields})
    except (TypeError, ValueError):  # a stored value this version no longer accepts
        old = None
    if old is not None and parameter_shapes(old) == parameter_shapes(config):
        return  # e.g. another dropout: the same parameters, it resumes
    raise ConfigChangedError(
        f"{workdir} holds a run of another network ({'; '.join(net_diff)}): its checkpoints "
        "cannot be resumed by this one, even with --allow-changed-config; rerun with its "
        "settings or choose another --workdir"
    )


def _not(fields) -> set[str]:
    return set(FIELDS) - set(fields)


class WorkdirLock:
    """An exclusive ``flock`` on ``<workdir>/.lock`` holding the holder's description."""

    def __init__(self, workdir: str | Path):
        self.path = Path(workdir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> WorkdirLock:
        if fcntl is None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 4096).decode(errors="replace")
            os.close(fd)
            raise WorkdirBusyError(
                f"{self.path.parent} is in use by {_describe_holder(holder)}: wait for that "
                "run to end (or stop it), or choose another --workdir"
            ) from None
        except OSError as e:  # a filesystem without flock (some network mounts)
            os.close(fd)
            print(f"{self.path}: cannot lock ({e.strerror}); not guarding it", file=sys.stderr)
            return self
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join([os.path.basename(sys.argv[0]), *sys.argv[1:]]),
            "started": datetime.datetime.now().isoformat(timespec="seconds"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        # The file stays: deleting it would let a third process lock a new inode while a
        # second one still waits on the old.
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> WorkdirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def training_holder(workdir: str | Path) -> str | None:
    """Who holds ``workdir``'s lock (a training running there), or None. Takes a shared
    lock for an instant: never blocks, nor delays, a training that starts meanwhile."""
    path = Path(workdir) / LOCK_NAME
    if fcntl is None or not path.exists():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _describe_holder(os.pread(fd, 4096, 0).decode(errors="replace"))
    except OSError:  # no flock here: cannot tell
        return None
    finally:
        os.close(fd)
    return None


def _describe_holder(text: str) -> str:
    try:
        h = json.loads(text)
        return f"process {h['pid']} on {h['host']} ({h['command']}, started {h['started']})"
    except (json.JSONDecodeError, KeyError, TypeError):
        return "another process (no description in the lock file)"


@contextlib.contextmanager
def claim_workdir(
    workdir: str | Path, config: Config, *, allow_changed: bool = False, lock: bool = True
) -> Iterator[Path]:
    """Holds ``workdir``'s lock (``lock``: on the one process that writes) and refuses a run
    of other settings (module doc) for the duration of the block."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    with WorkdirLock(workdir) if lock else contextlib.nullcontext():
        check_resumable(workdir, config, allow_changed)
        yield workdir


def truncate_metrics(workdir: Path, step: int) -> int:
    """Keeps the ``metrics.jsonl`` rows up to ``step`` (and drops a line a crash cut short);
    -> how many rows were dropped."""
    path = Path(workdir) / "metrics.jsonl"
    if not path.exists():
        return 0
    lines = path.read_text().splitlines()
    kept = []
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and row.get("step", 0) <= step:
            kept.append(line)
    dropped = len([x for x in lines if x.strip()]) - len(kept)
    if dropped:
        atomic_write_text(path, "".join(x + "\n" for x in kept))
        print(
            f"{path}: dropped {dropped} row(s) after step {step}, the checkpoint resumed from",
            file=sys.stderr,
        )
    return dropped


__all__ = [
    "ConfigChangedError",
    "WorkdirBusyError",
    "WorkdirLock",
    "check_resumable",
    "claim_workdir",
    "config_differences",
    "has_run_state",
    "training_holder",
    "truncate_metrics",
]
