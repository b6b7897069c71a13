"""Files written whole or not at all: exports, reports and figures; and a lock file.

A write that fails part-way (a full disk, a signal) must not leave a truncated file under the
final name, where the next reader takes it for a good one. Each helper writes a hidden
temporary file beside the target, flushes it to disk and renames it over the target (atomic
on POSIX within one filesystem); on any error the temporary file is removed and the target,
if it existed, is unchanged.

``exclusive_lock`` serialises a task that two processes may start on one folder (building a
dataset): the second waits for the first, saying for whom it waits.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yields a temporary path to write ``path``'s content to; renamed to ``path`` when the
    block ends without an error, deleted when it raises (or is interrupted)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


@contextlib.contextmanager
def exclusive_lock(path: str | Path, what: str, say=None) -> Iterator[bool]:
    """Holds an exclusive ``flock`` on ``path`` (created, with this process's description)
    for the block, waiting for another holder first; yields whether it waited. ``what``
    (the task it guards) is written into the file; ``say`` (default: stderr) gets one line
    naming the holder and its task before waiting. Without ``flock`` the block runs
    unguarded."""
    import datetime
    import json
    import socket
    import sys

    try:
        import fcntl
    except ImportError:  # not POSIX
        yield False
        return
    say = say or (lambda m: print(m, file=sys.stderr, flush=True))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    waited = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                h = json.loads(os.pread(fd, 4096, 0).decode(errors="replace"))
                holder = (
                    f"process {h['pid']} on {h['host']} (started {h['started']}), which is "
                    f"{h['what']}"
                )
            except (ValueError, KeyError, TypeError):
                holder = f"another process, which is {what}"
            say(f"waiting for {holder} ({path})")
            fcntl.flock(fd, fcntl.LOCK_EX)
            waited = True
        except OSError:  # a filesystem without flock (some network mounts)
            yield False
            return
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.datetime.now().isoformat(timespec="seconds"),
            "what": what,
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        yield waited
    finally:
        os.close(fd)  # drops the flock; the file stays (see WorkdirLock.release)


__all__ = ["atomic_output", "atomic_write_bytes", "atomic_write_text", "exclusive_lock"]
