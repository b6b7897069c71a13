"""Files written whole or not at all: exports, reports and figures.

A write that fails part-way (a full disk, a signal) must not leave a truncated file under the
final name, where the next reader takes it for a good one. Each helper writes a hidden
temporary file beside the target, flushes it to disk and renames it over the target (atomic
on POSIX within one filesystem); on any error the temporary file is removed and the target,
if it existed, is unchanged.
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


__all__ = ["atomic_output", "atomic_write_bytes", "atomic_write_text"]
