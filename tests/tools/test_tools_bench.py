"""hmt_jax.tools.bench: the benchmarks' timing loop and script loader.

The clock is scripted (each call of the timed function advances it by a known amount), so the
figures are exact and the tests do not depend on the machine's load.
"""

from __future__ import annotations

import sys

import jax.numpy as jnp
import pytest

from hmt_jax.tools import bench


class ScriptedClock:
    """Wall and CPU clocks that only move when a timed function says so."""

    def __init__(self):
        self.now = 0.0
        self.cpu = 0.0

    def advance(self, seconds, cpu=None):
        self.now += seconds
        self.cpu += seconds if cpu is None else cpu


@pytest.fixture
def clock(monkeypatch):
    c = ScriptedClock()
    monkeypatch.setattr(bench, "_wall", lambda: c.now)
    monkeypatch.setattr(bench, "_cpu", lambda: c.cpu)
    return c


def scripted(clock, durations, cpu=None):
    """A function whose i-th call takes durations[i] s of wall (cpu[i] s of CPU) time and
    returns i; records how many times it ran."""
    calls = []

    def fn():
        i = len(calls)
        calls.append(i)
        clock.advance(durations[i], None if cpu is None else cpu[i])
        return i

    return fn, calls


def test_first_call_apart_and_median_of_the_timed_calls(clock):
    # first call (compile) 9 s, one warm-up of 5 s, then five timed calls
    fn, calls = scripted(clock, [9.0, 5.0, 3.0, 1.0, 4.0, 1.5, 2.0], cpu=[0] * 2 + [6, 2, 8, 3, 4])
    t = bench.time_calls(fn, repeats=5, warmup=1, block=False)
    assert len(calls) == 7
    assert t.first == 9.0 and t.warmup == (5.0,)
    assert t.times == (3.0, 1.0, 4.0, 1.5, 2.0)
    assert t.median == 2.0 and t.min == 1.0  # neither the compile nor the warm-up counts
    assert t.cpu_median == 4.0
    assert t.result == 0  # the first call's output


def test_min_time_extends_up_to_max_repeats(clock):
    fn, calls = scripted(clock, [1.0] + [0.25] * 20)
    t = bench.time_calls(fn, repeats=2, max_repeats=10, min_time=1.0, block=False)
    # timed calls go on until 1 s has passed: four calls of 0.25 s
    assert len(t.times) == 4 and len(calls) == 5
    t = bench.time_calls(
        scripted(clock, [1.0] + [0.25] * 20)[0],
        repeats=2,
        max_repeats=3,
        min_time=10.0,
        block=False,
    )
    assert len(t.times) == 3  # max_repeats caps min_time


def test_slow_warmup_caps_the_timed_calls(clock):
    fn, _ = scripted(clock, [1.0, 2.0] + [2.0] * 10)
    t = bench.time_calls(fn, repeats=7, warmup=1, slow=(1.5, 3), block=False)
    assert len(t.times) == 3
    fn, _ = scripted(clock, [1.0, 1.0] + [1.0] * 10)
    assert len(bench.time_calls(fn, repeats=7, warmup=1, slow=(1.5, 3), block=False).times) == 7


class SlowToFinish:
    """Stands in for an asynchronously dispatched array: ready only after 2 s."""

    def __init__(self, clock):
        self.clock = clock
        self.blocked = 0

    def block_until_ready(self):
        self.blocked += 1
        self.clock.advance(2.0)
        return self


def test_blocks_on_outputs_inside_the_timed_interval(clock):
    out = SlowToFinish(clock)

    def fn():
        clock.advance(0.5)
        return {"y": out}  # a pytree: every leaf is blocked on

    t = bench.time_calls(fn, repeats=3)
    assert out.blocked == 4 and t.first == 2.5 and t.times == (2.5, 2.5, 2.5)
    t = bench.time_calls(fn, repeats=3, block=False)
    assert out.blocked == 4 and t.median == 0.5  # dispatch only


def test_real_jax_call():
    """On a real jitted function: positive times, output kept, median within the calls."""
    import jax

    f = jax.jit(lambda x: jnp.sin(x) @ x)
    t = bench.time_calls(lambda: f(jnp.ones((64, 64))), repeats=3)
    assert t.first > 0 and all(s > 0 for s in t.times)
    assert min(t.times) <= t.median <= max(t.times)
    assert t.result.shape == (64, 64)


def test_interleaved_alternates(clock):
    order = []

    def make(name, seconds):
        def fn():
            order.append(name)
            clock.advance(seconds)

        return fn

    a, b = bench.time_interleaved([make("a", 1.0), make("b", 3.0)], repeats=3, block=False)
    assert order == ["a", "b"] * 3
    assert a.times == (1.0,) * 3 and b.median == 3.0 and a.first is None


def test_bad_arguments():
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        bench.time_calls(lambda: None, repeats=0)
    with pytest.raises(ValueError, match="warmup must be non-negative"):
        bench.time_calls(lambda: None, repeats=1, warmup=-1)
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        bench.time_interleaved([lambda: None], repeats=0)


def test_load_script(tmp_path, monkeypatch):
    # recorded as absent, so the module load_script registers is removed afterwards
    monkeypatch.setitem(sys.modules, "sibling_bench_xyz", None)
    script = tmp_path / "sibling_bench_xyz.py"
    script.write_text("import dataclasses\n@dataclasses.dataclass\nclass P:\n    x: int = 3\n")
    mod = bench.load_script(script)
    assert mod.P().x == 3
    assert bench.load_script(script) is mod  # imported once
    with pytest.raises(FileNotFoundError, match="no Python file at .*missing.py"):
        bench.load_script(tmp_path / "missing.py")


def _model_bench():
    from pathlib import Path

    return bench.load_script(Path(__file__).parents[2] / "benchmarks" / "model_bench.py")


def test_model_bench_breakdown_variant_and_table():
    from flax import nnx

    from hmt_jax.models import HMT, HMTConfig
    from hmt_jax.models.summary import count_params

    mb = _model_bench()
    r = mb.bench_one(
        "tiny",
        "reference",
        in_channels=1,
        repeats=1,
        train_batch=1,
        train_repeats=1,
        train=False,
        overrides=mb.BREAKDOWN["no Mamba"],
    )
    full = count_params(HMT(HMTConfig.preset("tiny", in_channels=1), rngs=nnx.Rngs(0)))
    assert r["overrides"] == {"use_mamba": False} and r["params"] < full
    assert r["forward_ms"] > 0

    # the table reads each variant's saving off the full model's step, in BREAKDOWN's order
    steps = [1000.0, 400.0, 900.0, 950.0, 990.0, 700.0, 650.0]
    fake = [{"params": 1e6, "forward_ms": 1.0, "train_step_ms": t} for t in steps]
    rows = mb._breakdown_table(fake, 8)
    assert rows[2].startswith("| full |") and rows[2].endswith("| - | - |")
    assert rows[3] == "| no Mamba | 1.00 M | 1.0 | 400 | 600 | 60% |"
    assert rows[-2].startswith("| d_state 4 |") and rows[-2].endswith("| 300 | 30% |")
    assert rows[-1].startswith("| d_state 4, expand 1 |") and rows[-1].endswith("| 350 | 35% |")
    from hmt_jax.config import EMBEDDED_HMT

    assert mb.BREAKDOWN["d_state 4, expand 1"] == EMBEDDED_HMT  # the default's network


def test_model_bench_breakdown_refuses_several_presets(capsys):
    with pytest.raises(SystemExit) as e:
        _model_bench().main(["--breakdown", "--presets", "small", "tiny"])
    assert e.value.code == 2
    assert "--breakdown times one preset" in capsys.readouterr().err
