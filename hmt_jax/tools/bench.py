"""What the benchmark scripts (``benchmarks/*.py``) share: how a call is timed, and loading
one script from another.

A figure is the median of timed calls. The first call is timed apart (``Timing.first``): for
a jitted function it includes tracing and compilation, so ``first - median`` is the compile
time the benchmarks report. Optional warm-up calls follow (timed into ``Timing.warmup``,
left out of the median), then the timed calls. Each call's output is passed to
``jax.block_until_ready`` inside its timed interval, so asynchronous dispatch is not
mistaken for speed (``block=False`` for code that does not return JAX arrays; jax is then
not imported). Wall and process CPU seconds are both recorded: on a shared machine the wall
time includes waiting for a core and the CPU time does not (every thread of the process
counts, so on an idle machine a multithreaded call has CPU time above its wall time).

    from hmt_jax.tools.bench import time_calls
    t = time_calls(lambda: step(model, x), repeats=5)
    t.first - t.median, t.median, t.cpu_median     # compile, call, CPU seconds

``time_interleaved`` times several calls alternately instead, so that the slow drift of a
shared machine's speed falls on all of them alike (for A/B comparisons). ``load_script``
imports a sibling benchmark by its path (``benchmarks/`` is a folder of scripts, not a
package).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

# The clocks, as module attributes so that a test can replace them with a scripted clock.
_wall = time.perf_counter
_cpu = time.process_time


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds of the calls ``time_calls`` made.

    times, cpu_times: wall and process CPU seconds of each timed call (same order).
    first: wall seconds of the first call (compilation included), None from
        ``time_interleaved``.
    warmup: wall seconds of each warm-up call (not in the median).
    result: the first call's output (None from ``time_interleaved``).
    """

    times: tuple[float, ...]
    cpu_times: tuple[float, ...]
    first: float | None = None
    warmup: tuple[float, ...] = ()
    result: Any = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def median(self) -> float:
        """Median wall seconds of the timed calls."""
        return statistics.median(self.times)

    @property
    def cpu_median(self) -> float:
        """Median process CPU seconds of the timed calls."""
        return statistics.median(self.cpu_times)

    @property
    def min(self) -> float:
        """Fastest timed call, wall seconds."""
        return min(self.times)


def _call(fn: Callable[[], Any], block: bool) -> tuple[Any, float, float]:
    """(output, wall s, CPU s) of one call, its output blocked on inside the interval."""
    t, c = _wall(), _cpu()
    out = fn()
    if block:
        import jax

        jax.block_until_ready(out)
    return out, _wall() - t, _cpu() - c


def time_calls(
    fn: Callable[[], Any],
    *,
    repeats: int,
    warmup: int = 0,
    max_repeats: int | None = None,
    min_time: float = 0.0,
    slow: tuple[float, int] | None = None,
    block: bool = True,
) -> Timing:
    """Times ``fn()`` (no arguments): a first call, ``warmup`` calls, then the timed calls.

    repeats: timed calls, at least 1.
    max_repeats, min_time: with ``max_repeats`` above ``repeats``, timed calls go on past
        ``repeats`` while less than ``min_time`` seconds have passed since the first timed
        call began, up to ``max_repeats`` calls.
    slow: ``(seconds, n)``: when a warm-up call takes longer than ``seconds``, at most ``n``
        timed calls (for implementations that take seconds per call).
    block: call ``jax.block_until_ready`` on each output inside its timed interval.
    Returns a ``Timing``; ``.median`` is the figure.
    """
    if repeats < 1:
        raise ValueError(f"time_calls: repeats must be at least 1, got {repeats}")
    if warmup < 0:
        raise ValueError(f"time_calls: warmup must be non-negative, got {warmup}")
    most = max(repeats, max_repeats or repeats)
    result, first, _ = _call(fn, block)
    warm = []
    for _ in range(warmup):
        warm.append(_call(fn, block)[1])
        if slow is not None and warm[-1] > slow[0]:
            repeats, most = min(repeats, slow[1]), min(most, slow[1])
    times, cpu_times = [], []
    start = _wall()
    while len(times) < most and (len(times) < repeats or _wall() - start < min_time):
        _, wall, cpu = _call(fn, block)
        times.append(wall)
        cpu_times.append(cpu)
    return Timing(tuple(times), tuple(cpu_times), first, tuple(warm), result)


def time_interleaved(
    fns: Sequence[Callable[[], Any]], *, repeats: int, block: bool = True
) -> list[Timing]:
    """Times every ``fns[i]()`` ``repeats`` times, alternating: one call of each, in order,
    per round. No first or warm-up call: warm every function up before. -> one ``Timing``
    per function."""
    if repeats < 1:
        raise ValueError(f"time_interleaved: repeats must be at least 1, got {repeats}")
    walls: list[list[float]] = [[] for _ in fns]
    cpus: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, wall, cpu in zip(fns, walls, cpus, strict=True):
            _, w, c = _call(fn, block)
            wall.append(w)
            cpu.append(c)
    return [Timing(tuple(w), tuple(c)) for w, c in zip(walls, cpus, strict=True)]


def load_script(path, name: str | None = None):
    """Imports the Python file ``path`` as a module (default name: its stem) and returns it;
    a module of that name already imported from the same file is returned as it is.

    For one benchmark that uses another:
    ``load_script(Path(__file__).with_name("scan_bench.py"))``. Raises FileNotFoundError
    naming the path when there is no such file.
    """
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_script: no Python file at {path}")
    name = name or path.stem
    loaded = sys.modules.get(name)
    if (
        loaded is not None
        and Path(getattr(loaded, "__file__", "") or "").resolve() == path.resolve()
    ):
        return loaded
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    # registered before it runs, as an import does: dataclasses and pickling look it up
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return module
