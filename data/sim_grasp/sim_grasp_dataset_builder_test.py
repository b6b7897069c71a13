"""Builds sim_grasp/smoke (3 scenes, a few physics trials each) and reads it back."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="sim_grasp needs the sim extra (pybullet)")

import tensorflow_datasets as tfds  # noqa: E402

from hmt_jax.data import build_summary, load_builder, make_task, prepare  # noqa: E402
from hmt_jax.data import sim_grasp as sg  # noqa: E402
from hmt_jax.testing import REPO  # noqa: E402

DUMMY = REPO / "data" / "sim_grasp" / "dummy_data"
YCB = REPO.parent / "shared" / "data" / "ycb_objects"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("tfds")
    builder = prepare("sim_grasp", data_dir, config="smoke", workers=1)
    return builder, data_dir


def test_reads_back_with_tfds_data_source(built):
    builder, data_dir = built
    src = tfds.data_source("sim_grasp/smoke", data_dir=str(data_dir), split="train")
    summary = build_summary(builder)
    assert len(src) == summary["written"] >= 2
    ex = src[0]
    assert ex["rgb"].shape == (480, 480, 3) and ex["rgb"].dtype == np.uint8
    assert ex["depth"].shape == (480, 480) and ex["depth"].dtype == np.float32
    assert ex["mask"].shape == (480, 480, 1) and ex["depth_valid"].dtype == np.bool_
    assert ex["grasps"].shape[1:] == (4, 2) and len(ex["grasps"]) >= 1
    assert ex["grasp_world"].shape == (len(ex["grasps"]), 5)
    assert ex["negatives"].shape[1:] == (4, 2)
    assert len(ex["negative_cause"]) == len(ex["negatives"])
    names = [n.decode() for n in ex["object_name"]]
    assert len(names) == len(ex["object_number"]) == ex["mask"].max()
    assert all(n.startswith("random_") for n in names)
    assert [int(n[7:]) for n in names] == list(ex["object_number"])
    meta = builder.info.metadata
    assert meta["image_id"][0] == ex["image_id"].decode() == "smoke_00000"
    assert meta["groups"] == meta["object_id"] and len(meta["groups"]) == len(src)
    assert meta["causes"] == ["no grasp", "collision", "empty close", "slip"]


def test_records_equal_the_generator(built):
    """Scene i is a pure function of (config, seed, index): regenerated, it is the record."""
    builder, _ = built
    src = builder.as_data_source("train")
    i = builder.info.metadata["scene_index"][-1]
    worker = sg.SceneWorker(sg.config_for("smoke"))
    try:
        ex = worker.generate(i)["example"]
    finally:
        worker.close()
    rec = src[len(src) - 1]
    for key in ("grasps", "negatives", "grasp_world", "negative_cause", "object_number"):
        np.testing.assert_array_equal(rec[key], ex[key], err_msg=key)


def test_positives_lie_across_an_object(built):
    builder, _ = built
    src = builder.as_data_source("train")
    total = 0
    for j in range(len(src)):
        ex = src[j]
        labels, owner = ex["mask"][..., 0], ex["grasp_object"]
        pts = ex["grasps"].astype(np.float64)
        h, w = labels.shape
        assert (pts >= 0).all() and (pts[..., 0] <= h - 1).all() and (pts[..., 1] <= w - 1).all()
        centre = np.round(pts.mean(axis=1)).astype(int)
        assert (labels[centre[:, 0], centre[:, 1]] == owner + 1).all()
        for a, b in ((1, 2), (3, 0)):  # the jaw edges' midpoints: off the grasped object
            mid = np.round((pts[:, a] + pts[:, b]) / 2).astype(int)
            assert (labels[mid[:, 0], mid[:, 1]] != owner + 1).all()
        total += len(pts)
    assert total >= 3


def test_summary_counts_add_up(built):
    builder, _ = built
    s = build_summary(builder)
    src = builder.as_data_source("train")
    skips = sum(s[f"skipped_{r}"] for r in sg.SKIP_REASONS)
    failures = sum(s[f"failed_{c}"] for c in ("collision", "empty close", "slip"))
    assert s["candidates"] == s["trials"] + skips > 0
    assert s["trials"] == s["successes"] + failures
    stored_pos = sum(len(src[j]["grasps"]) for j in range(len(src)))
    stored_neg = sum(len(src[j]["negatives"]) for j in range(len(src)))
    assert s["successes"] == stored_pos
    assert failures == stored_neg + s["negatives_in_skipped_scenes"]
    assert s["written"] + s["skipped"] == sg.CONFIGS["smoke"].num_scenes
    assert s["generation"]["scenes"] + s["resumed_scenes"] == sg.CONFIGS["smoke"].num_scenes


def test_rebuild_resumes_from_the_work_files(built, tmp_path):
    """Deleting the built dataset but not the work folder: nothing is simulated again."""
    builder, data_dir = built
    copy = tmp_path / "tfds"
    shutil.copytree(data_dir / "downloads", copy / "downloads")
    again = prepare("sim_grasp", copy, config="smoke", workers=1)
    s = build_summary(again)
    assert s["resumed_scenes"] == 3 and s["generation"]["scenes"] == 0
    a, b = builder.as_data_source("train"), again.as_data_source("train")
    np.testing.assert_array_equal(a[0]["grasps"], b[0]["grasps"])


def test_make_task_reads_a_batch(built):
    _, data_dir = built
    task = make_task(
        dataset="sim_grasp", dataset_config="smoke", data_dir=data_dir, batch_size=2,
        val_fraction=0.34, image_size=224,
    )  # fmt: skip
    batch = next(iter(task.train_iterator(num_epochs=1, seed=0)))
    assert batch["image"].shape == (2, 224, 224, 4) and batch["target"].shape == (2, 224, 224, 4)
    assert batch["target"][..., 0].max() == 1.0  # some grasp pixels
    val = next(iter(task.eval_batches()))
    assert val["gt_points"].shape[2:] == (4, 2) and val["gt_count"].min() >= 1
    # Object-wise: the groups (object pools here) of the two sides are disjoint.
    task = make_task(
        dataset="sim_grasp", dataset_config="smoke", data_dir=data_dir, split="object",
        val_fraction=0.34,
    )  # fmt: skip
    groups = np.asarray(task.records["groups"])
    assert not set(groups[task.train_indices]) & set(groups[task.val_indices])


def test_train_objects_exclude_the_benchmark_test_set():
    from hmt_jax.sim.scenes import PYBULLET_TEST_IDS, object_set

    names = {s.name for s in sg.train_objects()}
    assert len(names) == 900 and not names & {f"random_{i:03d}" for i in PYBULLET_TEST_IDS}
    with pytest.raises(AssertionError, match="benchmark test objects"):
        sg.check_no_test_objects(object_set("pybullet")[:3])


def test_bad_manual_dir_is_an_error_naming_it(tmp_path):
    missing = tmp_path / "no_such_objects"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        prepare("sim_grasp", tmp_path / "tfds", manual_dir=missing, config="smoke", workers=1)
    empty = tmp_path / "objects"
    (empty / "mug").mkdir(parents=True)
    (empty / "mug" / "readme.txt").write_text("no urdf here")
    with pytest.raises(ValueError, match=f"{empty}.*model.urdf"):
        prepare("sim_grasp", tmp_path / "tfds", manual_dir=empty, config="smoke", workers=1)


def test_manual_dir_objects(tmp_path):
    """dummy_data: two primitive-shape objects (no meshes) in the <name>/model.urdf layout."""
    builder = prepare("sim_grasp", tmp_path, manual_dir=DUMMY, config="smoke-1", workers=1)
    ex = builder.as_data_source("train")[0]
    assert {n.decode() for n in ex["object_name"]} <= {"block", "cylinder"}
    assert builder.info.metadata["object_names"] == ["block", "cylinder"]
    assert build_summary(builder)["objects"] == str(DUMMY)


@pytest.mark.skipif(not YCB.is_dir(), reason=f"{YCB} (the 12 YCB objects) is absent")
def test_ycb_objects_in_place():
    worker = sg.SceneWorker(sg.config_for("smoke"), YCB)
    try:
        state, frame, bodies, positions = worker.build(0)
    finally:
        worker.close()
    assert bodies and all(worker.specs[i].name.startswith("Ycb") for i in positions)
    assert len(np.unique(frame.seg)) >= 2


def test_prefix_configs_are_the_first_scenes():
    light8 = sg.config_for("light-8")
    assert light8.num_scenes == 8 and light8.family == "light"
    assert light8.seed_key() == sg.CONFIGS["light"].seed_key()
    assert sg.CONFIGS["smoke"].seed_key() != sg.CONFIGS["light"].seed_key()
    with pytest.raises(ValueError, match="sim_grasp config"):
        sg.config_for("crowded")
    # Object-wise groups: clutter pools are disjoint and cover the set.
    specs = sg.train_objects()
    pools = sg.pools(specs, sg.CONFIGS["light"])
    flat = [i for p in pools for i in p]
    assert len(pools) >= 2 and sorted(flat) == list(range(len(specs)))


def test_beam_direct_runner_builds_the_same_records(built, tmp_path):
    """TFDS's Beam path (the ``beam`` extra) on Beam's DirectRunner: same records, same
    summary as the local workers."""
    beam = pytest.importorskip("apache_beam", reason="the beam extra (apache-beam) is absent")
    from hmt_jax.data import load_builder

    local, _ = built
    b = load_builder("sim_grasp", tmp_path, "smoke", workers=1)
    b.download_and_prepare(
        download_config=tfds.download.DownloadConfig(beam_runner=beam.runners.DirectRunner())
    )
    assert b.info.metadata["image_id"] == local.info.metadata["image_id"]
    s, ref = build_summary(b), build_summary(local)
    assert s["generation"] == {"runner": "beam"}
    for key in ("written", "candidates", "trials", "successes", "failed_collision"):
        assert s[key] == ref[key], key
    a, r = b.as_data_source("train"), local.as_data_source("train")
    for j in range(len(r)):
        np.testing.assert_array_equal(a[j]["grasps"], r[j]["grasps"])
        np.testing.assert_array_equal(a[j]["negatives"], r[j]["negatives"])


def test_geometric_labels_are_clear_fitted_grasps_on_cleared_frames(tmp_path):
    """geometric_smoke: 2 builds x 2 frames, no trials. Frame 1 is frame 0 less one object;
    every label's centre is on its object and the hand clears the scene there (rechecked
    with the planner on the stored depth); a frame regenerated alone is its record."""
    from hmt_jax.deploy.planning import fit_grasp, height_map, obstruction
    from hmt_jax.deploy.predictor import RobotGrasp
    from hmt_jax.sim.camera import CameraConfig
    from hmt_jax.sim.gripper import GripperConfig, hand_geometry

    cfg = sg.config_for("geometric_smoke")
    builder = prepare("sim_grasp", tmp_path, config="geometric_smoke", workers=1)
    src = builder.as_data_source("train")
    s = build_summary(builder)
    assert s["written"] == len(src) == cfg.num_scenes and "trials" not in s
    assert s["candidates"] == s["labels"] + sum(s[f"skipped_{r}"] for r in sg.GEOMETRIC_SKIPS)
    assert s["skipped_hand obstructed"] > 0  # the rule rejects some
    frames = [src[i] for i in range(len(src))]
    names = [[n.decode() for n in ex["object_name"]] for ex in frames]
    for b in range(cfg.num_scenes // cfg.frames):
        first, second = names[2 * b], names[2 * b + 1]
        assert len(second) == len(first) - 1 and set(second) < set(first)
    cam = CameraConfig(width=sg.IMAGE_SIZE, height=sg.IMAGE_SIZE).camera_model()
    hand = hand_geometry(GripperConfig())
    for ex in frames:
        assert len(ex["negatives"]) == 0 and len(ex["grasps"]) > 0
        labels, owner = ex["mask"][..., 0], ex["grasp_object"]
        centre = np.round(ex["grasps"].astype(np.float64).mean(axis=1)).astype(int)
        assert (labels[centre[:, 0], centre[:, 1]] == owner + 1).all()
        height = height_map(ex["depth"], cam)
        for world in ex["grasp_world"][:5]:
            g = RobotGrasp(world[:3].astype(np.float64), float(world[3]), float(world[4]), 1.0,
                           0.0, (0.0, 0.0))  # fmt: skip
            assert obstruction(g, height, cam, hand) <= 0
            assert fit_grasp(g, height, cam, hand) is not None
    worker = sg.SceneWorker(cfg)
    try:
        again = worker.generate(3)["example"]
    finally:
        worker.close()
    np.testing.assert_array_equal(again["grasps"], frames[3]["grasps"])


# Builds with 2 workers run in a child process: a script (or stdin) of the kind a user runs,
# and one that binds hmt_jax.datasets (as the root conftest does) before its spawned workers
# re-run it, so that they import this checkout's builder too. Each case that ends in an
# error hung forever before: a multiprocessing.Pool replaces a worker that dies while
# starting with another that dies alike.
BUILD = r"""
import os, sys
sys.path.insert(0, {repo!r})
from hmt_jax.testing import bind_checkout_datasets
bind_checkout_datasets()
if __name__ == "__main__":
    from hmt_jax import cli
    from hmt_jax.data import prepare
    if {kill_workers}:
        import hmt_jax.datasets.sim_grasp.sim_grasp_dataset_builder as m
        m._init_worker = os._exit  # every worker dies as it starts (a TypeError in it)
    def build(argv):
        b = prepare("sim_grasp", argv[0], config="smoke", workers=2)
        print(b.info.metadata["build_summary"]["generation"]["workers"])
    sys.exit(cli.run(build, [{data_dir!r}], prog="build"))
"""


def _build_in_child(data_dir, *, stdin: bool = False, kill_workers: bool = False):
    import os
    import signal
    import subprocess
    import sys

    script = BUILD.format(repo=str(REPO), kill_workers=kill_workers, data_dir=str(data_dir))
    if stdin:  # python - <<EOF: spawned workers cannot re-run the main script
        argv, text = [sys.executable, "-"], script
    else:
        path = data_dir.parent / f"{data_dir.name}_build.py"
        path.write_text(script)
        argv, text = [sys.executable, str(path)], None
    proc = subprocess.Popen(
        argv,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(text, timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("the build with 2 workers did not end (respawning workers that die?)")
    return proc.returncode, out, err


def test_two_workers_build_what_one_builds(built, tmp_path):
    """The process pool (spawned workers, whole builds each) writes the single process's."""
    one, _ = built
    status, out, err = _build_in_child(tmp_path / "tfds")
    assert status == 0 and out.split()[-1] == "2", err[-3000:]
    two = load_builder("sim_grasp", tmp_path / "tfds", "smoke")
    assert two.info.metadata["image_id"] == one.info.metadata["image_id"]
    a, b = one.as_data_source("train"), two.as_data_source("train")
    for i in range(len(a)):
        np.testing.assert_array_equal(a[i]["grasps"], b[i]["grasps"])


def test_workers_that_cannot_start_end_the_build_at_once_in_one_line(tmp_path):
    status, _, err = _build_in_child(tmp_path / "tfds", stdin=True)
    assert status == 2 and "Traceback" not in err, err[-3000:]
    assert err.strip().splitlines()[-1] == (
        "build: error: sim_grasp: cannot start 2 generation workers: each re-runs the main "
        "script, and '<stdin>' is no file (a script from stdin?): save the script to a file, "
        "or build with workers=1"
    )
    status, _, err = _build_in_child(tmp_path / "tfds2", kill_workers=True)
    assert status == 1, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("build: error: sim_grasp: a generation worker process died (")
    assert "0 scene(s) generated before are kept in " in last and "workers=1" in last


def test_an_unguarded_build_script_is_named_not_left_waiting(tmp_path):
    """A script without ``if __name__ == '__main__':``: each spawned worker re-runs it and
    would wait on the build lock its parent holds."""
    script = tmp_path / "unguarded.py"
    script.write_text(
        BUILD.format(repo=str(REPO), kill_workers=False, data_dir=str(tmp_path / "tfds")).replace(
            'if __name__ == "__main__":\n', "if True:\n"
        )
    )
    import os
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, err = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("an unguarded build script hung")
    assert proc.returncode == 1
    assert "a worker process is re-running the script that builds the dataset" in err
    assert (
        err.strip()
        .splitlines()[-1]
        .startswith("build: error: sim_grasp: a generation worker process died (")
    )
