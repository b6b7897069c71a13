"""Multi-host data parallelism with real processes: two local CPU processes, one device each,
launched by environment variables only, train exactly what one process with two devices trains
on the same global batch, read disjoint examples, and evaluate to the same counts."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest

from hmt_jax.testing import REPO, TRAIN_WITH_SIGNAL, two_cpu_devices_env

# GG-CNN2 (BatchNorm, 64 px): what is tested is the data parallelism, and its train step
# compiles in seconds where the tiny HMT's takes ~40 s in each of the three processes.
ARGS = [
    "--dataset-config",
    "smoke",
    "--model",
    "ggcnn2",
    "--preset",
    "tiny",
    "--batch-size",
    "4",
    "--epochs",
    "2",
    "--max-steps-per-epoch",
    "3",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS",)}
    return {**env, "JAX_PLATFORMS": "cpu", **extra}


@pytest.fixture(scope="module")
def data_dir(smoke_data_dir):
    return smoke_data_dir  # conftest.py


def _train(workdir, data_dir, env, *extra, kill_at=None, **kw):
    # kill_at: SIGKILL the process after that step, once its checkpoint is on disk
    # (hmt_jax.testing.TRAIN_WITH_SIGNAL), as a machine that dies.
    if kill_at is None:
        head = [str(REPO / "train.py")]
    else:
        head = ["-c", TRAIN_WITH_SIGNAL, str(REPO), str(kill_at), "SIGKILL"]
    return subprocess.Popen(
        [
            sys.executable,
            *head,
            *ARGS,
            *extra,
            "--data-dir",
            str(data_dir),
            "--workdir",
            str(workdir),
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def _wait(*procs, timeout=900, status=0):
    outs = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        outs.append((p.returncode, out, err))
    allowed = status if isinstance(status, tuple) else (status,)
    for rc, _out, err in outs:
        assert rc in allowed, f"train.py ended {rc}, not {status}:\n{err[-3000:]}"
    return outs


def _two_processes(workdir, data_dir, *extra, kill_at=None):
    """train.py in two processes of one device each, launched by environment variables."""
    port = _free_port()
    return [
        _train(
            workdir,
            data_dir,
            _env(
                JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                JAX_NUM_PROCESSES="2",
                JAX_PROCESS_ID=str(i),
            ),
            *extra,
            kill_at=kill_at,
        )
        for i in range(2)
    ]


@pytest.fixture(scope="module")
def two_process_run(data_dir, tmp_path_factory):
    """An uninterrupted 2-process run: (workdir, each process's (status, stdout, stderr))."""
    two = tmp_path_factory.mktemp("two_processes") / "run"
    return two, _wait(*_two_processes(two, data_dir))


def _params(workdir: Path):
    """The last checkpoint's model state, restored on this one-device process (checkpoints
    load onto another device count, as evaluation does)."""
    from flax import nnx

    from hmt_jax.train.checkpoints import load_model

    model, _ = load_model(workdir / "checkpoints")
    return int(ocp.CheckpointManager((workdir / "checkpoints").absolute()).latest_step()), (
        nnx.state(model)
    )


def _metrics(workdir: Path) -> list[dict]:
    return [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines() if x]


def test_two_processes_train_what_one_process_with_two_devices_trains(
    data_dir, tmp_path, two_process_run
):
    one = tmp_path / "one_process"
    ref = _train(one, data_dir, two_cpu_devices_env())
    _wait(ref)

    two, outs = two_process_run
    # Process 0 alone reports; both see the whole validation split's count.
    assert "validation grasp accuracy" in outs[0][1]
    assert "validation grasp accuracy" in outs[1][1]

    m1, m2 = _metrics(one), _metrics(two)
    assert [r["step"] for r in m2] == [3, 6]  # one set of rows, written by process 0
    for a, b in zip(m1, m2, strict=True):
        np.testing.assert_allclose(b["train_loss"], a["train_loss"], rtol=1e-5)
        assert (b["val_correct"], b["val_count"]) == (a["val_correct"], a["val_count"])
    r1 = json.loads((one / "report.json").read_text())
    r2 = json.loads((two / "report.json").read_text())
    assert (r2["correct"], r2["count"]) == (r1["correct"], r1["count"])

    (s1, p1), (s2, p2) = _params(one), _params(two)
    assert s1 == s2 == 6
    import jax

    leaves1, leaves2 = jax.tree.leaves(p1), jax.tree.leaves(p2)
    assert len(leaves1) == len(leaves2)
    for a, b in zip(leaves1, leaves2, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f":  # float32 rounding: the reductions run in another order
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(a).max()))
        elif a.dtype.kind in "iub":
            np.testing.assert_array_equal(b, a)
    # Each process's iterator position is saved apart, as grain's orbax handler writes it.
    data = two / "checkpoints" / "6" / "data"
    assert sorted(p.name for p in data.glob("process_*.json")) == [
        "process_0-of-2.json",
        "process_1-of-2.json",
    ]


def test_process_shards_are_disjoint_blocks_of_the_global_batch(data_dir):
    from hmt_jax.data import make_task

    task = make_task(
        dataset="synthetic_grasp", dataset_config="smoke", data_dir=data_dir, batch_size=4
    )
    whole = task.train_iterator(num_epochs=2, seed=3, shard=(0, 1))
    parts = [task.train_iterator(num_epochs=2, seed=3, shard=(k, 2)) for k in range(2)]
    seen = [[], []]
    for _ in range(15):
        g = next(whole)
        blocks = [next(p) for p in parts]
        for k, b in enumerate(blocks):
            assert b["image"].shape[0] == 2
            seen[k].extend(b["index"].tolist())
        # Concatenated in process order, the blocks are the one-process batch, augmentation
        # included.
        np.testing.assert_array_equal(np.concatenate([b["index"] for b in blocks]), g["index"])
        np.testing.assert_array_equal(np.concatenate([b["image"] for b in blocks]), g["image"])
    # Within an epoch (43 examples, 10 global batches) the two processes read disjoint ones.
    first_epoch = [set(s[:20]) for s in seen]
    assert not first_epoch[0] & first_epoch[1]
    with pytest.raises(ValueError, match="multiple of the process count"):
        task.train_iterator(num_epochs=1, seed=0, shard=(0, 3))
    # Validation shards interleave: together each example once.
    val = [
        np.concatenate([b["index"][b["valid"]] for b in task.eval_batches(shard=(k, 2))])
        for k in range(2)
    ]
    assert sorted(np.concatenate(val)) == sorted(task.val_indices)


def test_environment_launch_needs_all_three_variables(monkeypatch):
    from hmt_jax import parallel

    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1")
    monkeypatch.delenv("JAX_NUM_PROCESSES", raising=False)
    monkeypatch.delenv("SLURM_NTASKS", raising=False)
    monkeypatch.delenv("OMPI_COMM_WORLD_SIZE", raising=False)
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES"):
        parallel.maybe_initialize_distributed()
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    monkeypatch.setenv("JAX_PROCESS_ID", "0")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two'"):
        parallel.maybe_initialize_distributed()


def test_two_processes_killed_then_resumed_past_a_damaged_checkpoint_equal_uninterrupted(
    data_dir, tmp_path, two_process_run
):
    """Both processes SIGKILLed after step 5 (checkpoints every step), the newest checkpoint
    then damaged: the resumed 2-process run moves it aside once (process 0; every process
    found it unreadable first), resumes both processes from step 4, mid-epoch, and ends with
    the parameters and metrics rows of the uninterrupted run."""
    straight, _ = two_process_run
    killed = tmp_path / "killed"
    every = ("--checkpoint-every-steps", "1")
    # Each process kills itself once checkpoint 5 is on disk; the one that gets there second
    # may first be aborted by JAX's coordination service for its dead peer (SIGABRT, -6):
    # either way no process outlives step 5 and checkpoint 5 is complete (checked below).
    outs = _wait(*_two_processes(killed, data_dir, *every, kill_at=5), status=(-9, -6))
    assert -9 in [rc for rc, _, _ in outs]
    assert "resumed" not in outs[0][2]
    ckpts = killed / "checkpoints"
    assert sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())[-1] == 5
    files = sorted((ckpts / "5" / "state").rglob("d/*"), key=lambda p: p.stat().st_size)
    files[-1].unlink()  # the largest data file lost
    outs = _wait(*_two_processes(killed, data_dir, *every))
    moved = killed / "damaged_checkpoints" / "checkpoints-5"
    err0, err1 = outs[0][2], outs[1][2]
    assert err0.count(f"moved it to {moved}") == 1 and "moved it to" not in err1
    assert moved.is_dir()
    assert "resumed from step 4" in err0 and "resumed from step 4" in err1
    rows = [
        [{k: v for k, v in r.items() if k != "images_per_s"} for r in _metrics(w)]
        for w in (killed, straight)
    ]
    assert [r["step"] for r in rows[0]] == [3, 6] and rows[0] == rows[1]
    (s1, p1), (s2, p2) = _params(killed), _params(straight)
    assert s1 == s2 == 6
    import jax

    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2), strict=True):
        # Same program, same processes, same data in the same order: bit-identical.
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
