"""How the command-line programs end: their result, or one line saying what went wrong.

    def main(argv=None) -> int:
        p = argparse.ArgumentParser(...)
        cli.add_debug_flag(p)
        ...

    if __name__ == "__main__":
        sys.exit(cli.run(main))

``run(main)`` calls ``main(argv)`` and turns the errors a user can act on into one message on
stderr (``train.py: error: ...``, the form argparse uses) and an exit status:

* 2, bad input: ``ValueError`` (our argument and data checks), ``FileNotFoundError`` and the
  other errors about a named path, ``UserError`` (a busy workdir, changed settings, a damaged
  checkpoint): the same as argparse's status for a bad flag.
* 1, a run that could not go on: ``RunError`` (non-finite training, a checkpoint save that
  failed) and any other ``OSError`` (a full disk: the message names the path and the cause).
* 130 / 143: stopped by SIGINT / SIGTERM (128 + the signal number, the shell's convention).

Anything else is a bug and keeps Python's traceback. ``--debug`` anywhere on the command line
shows the traceback of every error, and what a failed orbax save or restore logs from its
background threads, which is otherwise hidden because the error itself reports it once.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import traceback
from collections.abc import Callable, Sequence

EXIT_USAGE = 2
EXIT_FAILED = 1


class UserError(Exception):
    """An error the user fixes by changing the command or its inputs (exit status 2)."""


class RunConflictError(UserError):
    """A run folder holds a run of another configuration (a grid's cell, a lever's report)."""


class RunError(RuntimeError):
    """A run that could not go on (exit status 1): the message says why and what was kept."""


# Errors of input the user named: a missing, misplaced or unreadable path or a bad value.
USER_ERRORS = (
    UserError,
    ValueError,
    FileNotFoundError,
    FileExistsError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
)


def add_debug_flag(parser) -> None:
    parser.add_argument(
        "--debug", action="store_true", help="on an error, show the Python traceback"
    )


def exit_status(exc: BaseException) -> int | None:
    """The exit status ``run`` ends with for ``exc``; None for a bug (traceback, status 1)."""
    if isinstance(exc, KeyboardInterrupt):
        return 128 + getattr(exc, "signum", signal.SIGINT)
    if isinstance(exc, USER_ERRORS):
        return EXIT_USAGE
    if isinstance(exc, RunError | OSError):
        return EXIT_FAILED
    return None


class _HideOrbaxErrors(logging.Filter):
    """Drops the log records a failed orbax save or restore leaves behind: orbax's own ERROR
    records and asyncio's "exception was never retrieved" for its abandoned tasks. Each such
    failure reaches the caller as one exception, which ``run`` reports."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.ERROR:
            return True
        if f"{os.sep}orbax{os.sep}" in record.pathname:
            return False
        return not (record.name == "asyncio" and "exception was never retrieved" in str(record.msg))


_HIDE = _HideOrbaxErrors()
_LOGGERS = ("absl", "asyncio")


def _quiet_unraisable(unraisable) -> None:
    # orbax's tensorstore callbacks of a failed restore land on its closed event loop when
    # collected, often at exit: "Event loop is closed", nothing a user can act on.
    exc = unraisable.exc_value
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return
    _previous_unraisablehook(unraisable)


_previous_unraisablehook = sys.unraisablehook


def _hide_background_noise(hide: bool) -> None:
    # Left in place after run returns: the noise comes when the objects are collected,
    # usually as the process exits.
    global _previous_unraisablehook
    for name in _LOGGERS:
        (logging.getLogger(name).addFilter if hide else logging.getLogger(name).removeFilter)(_HIDE)
    if hide and sys.unraisablehook is not _quiet_unraisable:
        _previous_unraisablehook = sys.unraisablehook
        sys.unraisablehook = _quiet_unraisable


def _close_progress_bars() -> None:
    # A bar left open by the error would have the message appended to its last line.
    try:
        from tqdm import tqdm
    except ImportError:
        return
    for bar in list(getattr(tqdm, "_instances", ())):
        bar.close()


def run(
    main: Callable[[Sequence[str] | None], int | None],
    argv: Sequence[str] | None = None,
    prog: str | None = None,
) -> int:
    """-> ``main(argv)``'s exit status, or the status of the error it raised (module doc)."""
    args = list(sys.argv[1:] if argv is None else argv)
    prog = prog or os.path.basename(sys.argv[0]) or "hmt_jax"
    debug = "--debug" in args
    _hide_background_noise(not debug)
    try:
        return int(main(args) or 0)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - sorted by exit_status
        status = exit_status(e)
        _close_progress_bars()
        if debug or status is None:
            traceback.print_exc()
            if status is None:
                return EXIT_FAILED
        message = str(e) or type(e).__name__
        if isinstance(e, KeyboardInterrupt) and not str(e):
            message = "interrupted"
        print(f"{prog}: error: {message}", file=sys.stderr)
        return status


__all__ = [
    "EXIT_FAILED",
    "EXIT_USAGE",
    "RunError",
    "UserError",
    "add_debug_flag",
    "exit_status",
    "run",
]
