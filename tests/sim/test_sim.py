"""The physics grasping benchmark (hmt_jax.sim): camera geometry, the hand, the policies,
the clearing loop, workers, outputs and the table command. Small scenes, a few minutes."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="pybullet (the sim extra) is not installed")

from hmt_jax.deploy.predictor import GraspPredictor  # noqa: E402
from hmt_jax.sim import runner, scenes  # noqa: E402
from hmt_jax.sim.camera import CameraConfig, render  # noqa: E402
from hmt_jax.sim.policies import (  # noqa: E402
    AnalyticPolicy,
    NetworkPolicy,
    Policy,
    Proposal,
    make_policy,
    pixel_grasp,
)
from hmt_jax.testing import SHARED, box_object  # noqa: E402

BOX = (0.03, 0.08, 0.05)  # x, y, z sizes, metres: the analytic grasp closes across x


@pytest.fixture()
def box_dir(tmp_path):
    return box_object(tmp_path / "objects", BOX)


def _strip_timing(attempts):
    return [{k: v for k, v in a.items() if k != "timing"} for a in attempts]


class FixedPolicy(Policy):
    """Proposes a grasp ``offset`` metres (x, y) from the first object's mask centroid, or
    nothing with ``offset=None``."""

    name = "fixed"

    def __init__(self, offset=None):
        self.offset = offset

    def propose(self, obs, rng):
        if self.offset is None:
            return None
        rows, cols = np.nonzero(obs.seg == obs.objects[0])
        px = CameraConfig().metres_per_px
        r = rows.mean() - self.offset[1] / px  # image rows run along world -y
        c = cols.mean() + self.offset[0] / px
        try:
            grasp = GraspPredictor.to_robot(pixel_grasp((r, c), 0.0, 60.0), obs.depth, obs.camera)
        except ValueError:  # aimed beyond the image: nothing to grasp there
            return None
        return Proposal(grasp[0], (r, c), 0.0, 60.0, np.zeros((4, 2)))


# --------------------------------------------------------------------------- geometry


def test_camera_depth_and_deprojection_match_the_world():
    """A box top seen at the pixel the intrinsics predict, at the right depth, and the
    predictor's deprojection (the robot path) lands back on it."""
    import pybullet as p

    cfg = CameraConfig()
    client = p.connect(p.DIRECT)
    try:
        scenes.reset_world(client)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.02, 0.05])
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.02, 0.02, 0.05])
        p.createMultiBody(0, col, vis, [0.08, -0.05, 0.05])
        frame = render(client, cfg)
    finally:
        p.disconnect(client)
    r, c = cfg.world_to_pixel((0.08, -0.05, 0.1))
    assert r > cfg.height / 2 and c > cfg.width / 2  # +x is right, -y is down the image
    ri, ci = int(round(r)), int(round(c))
    assert frame.depth[ri, ci] == pytest.approx(cfg.height_m - 0.1, abs=1e-3)
    assert frame.depth[5, 5] == pytest.approx(cfg.height_m, abs=1e-3)  # the table
    g = GraspPredictor.to_robot(pixel_grasp((r, c), 0.0, 20.0), frame.depth, cfg.camera_model())
    np.testing.assert_allclose(g[0].position, [0.08, -0.05, 0.1], atol=1.5e-3)
    # 20 px across the image at 0.65 m: the opening in metres from the intrinsics.
    assert g[0].opening_m == pytest.approx(20 * (cfg.height_m - 0.1) / cfg.focal_px, rel=1e-3)
    # The stated framing: the centred square crop spans crop_m at the table.
    assert min(cfg.width, cfg.height) * cfg.metres_per_px == pytest.approx(cfg.crop_m)


def test_depth_noise_option_makes_holes_and_keeps_scale():
    import pybullet as p

    cfg = CameraConfig(noise=True)
    client = p.connect(p.DIRECT)
    try:
        scenes.reset_world(client)
        frame = render(client, cfg, np.random.default_rng(0))
        with pytest.raises(ValueError, match="rng"):
            render(client, cfg)
    finally:
        p.disconnect(client)
    valid = frame.depth > 0
    assert 0.9 < valid.mean() < 1.0  # speckle holes, as the synthetic sensor
    assert abs(np.median(frame.depth[valid]) - cfg.height_m) < 2e-3


# --------------------------------------------------------------------------- execution


def test_box_is_lifted_by_its_analytic_grasp(box_dir):
    res = runner.run(
        runner.SimConfig(objects_dir=str(box_dir), trials=3, policy="analytic"), progress=False
    )
    assert res["summary"]["attempts"] == 3
    assert res["summary"]["successes"] == 3, res["causes"]
    assert res["per_object"] == {
        "box": {"attempts": 3, "successes": 3, "rate": 1.0, "placed": 3, "lost": 0,
                "skipped": 0, "reasons": []},
    }  # fmt: skip
    for a in res["attempts"]:
        # Across the box's 3 cm side, wherever its yaw put it.
        assert a["grasp_world"][4] == pytest.approx(BOX[0], abs=0.006)
        assert a["grasp_world"][2] == pytest.approx(BOX[2], abs=0.003)  # its top
        assert a["lifted"] == ["box"] and a["target"] == "box" and a["hit"] is None
        # The pads' height at the grasp (3 cm below the top), not after the lift.
        assert a["pad_z_m"] == pytest.approx(BOX[2] - 0.03, abs=0.004)


def test_grasp_beside_the_object_fails_with_its_cause(box_dir):
    config = runner.SimConfig(objects_dir=str(box_dir), trials=1)
    res = runner.run(config, policy=FixedPolicy(offset=(0.0, 0.12)), progress=False)
    (a,) = res["attempts"]
    assert not a["success"]
    assert a["cause"] == "empty close"
    assert res["summary"]["removed"] == 0
    assert res["causes"] == {"empty close": 1}
    assert a["target"] is None and a["hit"] is None  # its centre was on bare table


def test_policy_that_proposes_nothing_counts_a_no_grasp_attempt(box_dir):
    res = runner.run(
        runner.SimConfig(objects_dir=str(box_dir), trials=2), policy=FixedPolicy(None),
        progress=False,
    )  # fmt: skip
    assert res["summary"]["attempts"] == 2
    assert [a["cause"] for a in res["attempts"]] == ["no grasp", "no grasp"]
    assert res["per_object"]["box"] == {
        "attempts": 2, "successes": 0, "rate": 0.0, "placed": 2, "lost": 0, "skipped": 0,
        "reasons": [],
    }  # fmt: skip
    # In clutter a "no grasp" counts for no object, and says so.
    cfg = runner.SimConfig(objects_dir=str(box_dir), scenario="light", scenes=1, num_objects=1,
                           max_failures=1)  # fmt: skip
    res = runner.run(cfg, policy=FixedPolicy(None), progress=False)
    assert res["per_object"]["(no grasp)"]["attempts"] == 1


def test_network_policy_goes_through_the_predictor(box_dir):
    """A stub network answering in its own 32 px frame: the predictor's crop, resize and
    deprojection must put the executed grasp on the box for it to be lifted."""
    cfg = CameraConfig()
    size = 32

    class Stub:
        def __call__(self, x):
            r, c = self.target  # full-image pixels -> the network's
            s = min(cfg.width, cfg.height)
            r0, c0 = (cfg.height - s) // 2, (cfg.width - s) // 2
            k = size / s
            length = 0.05 / cfg.metres_per_px * k  # a 5 cm opening
            grasps = np.array([[[(r - r0) * k, (c - c0) * k, self.angle, length, 4]]], np.float32)
            q = np.zeros((1, size, size), np.float32)
            q[0, int(grasps[0, 0, 0]), int(grasps[0, 0, 1])] = 0.9
            corners = np.zeros((1, 1, 4, 2), np.float32)
            return {"grasps": grasps, "corners": corners, "q": q, "angle": q, "width": q}

    stub = Stub()
    meta = {"image_size": size, "in_channels": 4, "modality": "rgbd", "num_grasps": 1}

    class Aim(NetworkPolicy):
        def propose(self, obs, rng):
            # Where and how to aim, in full-image pixels: the analytic policy's first choice.
            mask = obs.seg == obs.objects[0]
            (stub.target, stub.angle, _) = next(AnalyticPolicy().grasps_on(mask, 2.0))
            return super().propose(obs, rng)

    policy = Aim(GraspPredictor(stub, meta), "stub", "stub", warm_up=False, planner="top1")
    res = runner.run(runner.SimConfig(objects_dir=str(box_dir), trials=2), policy=policy,
                     progress=False)  # fmt: skip
    assert res["summary"]["successes"] == 2, res["causes"]


class MapStub:
    """A network whose maps peak ``offset_m`` along the closing direction from the analytic
    policy's first grasp on the box, at that grasp's angle, with a 5 cm opening."""

    size = 64

    def __init__(self, offset_m: float):
        self.offset_m = offset_m
        self.target = self.angle = None

    def aim(self, obs):
        mask = obs.seg == obs.objects[0]
        (r, c), self.angle, _ = next(AnalyticPolicy().grasps_on(mask, 2.0))
        px = self.offset_m / CameraConfig().metres_per_px
        self.target = (r - px * math.sin(self.angle), c + px * math.cos(self.angle))

    def __call__(self, x):
        cfg, n = CameraConfig(), self.size
        s = min(cfg.width, cfg.height)
        r0, c0 = (cfg.height - s) // 2, (cfg.width - s) // 2
        k = n / s
        r, c = (self.target[0] - r0) * k, (self.target[1] - c0) * k
        length = 0.05 / cfg.metres_per_px * k
        rr, cc = np.mgrid[0:n, 0:n]
        q = 0.9 * np.exp(-((rr - r) ** 2 + (cc - c) ** 2) / 4.0)[None].astype(np.float32)
        grasps = np.array([[[int(r), int(c), self.angle, length, 4]]], np.float32)
        return {
            "grasps": grasps,
            "corners": np.zeros((1, 1, 4, 2), np.float32),
            "q": q,
            "angle": np.full_like(q, self.angle),
            "width": np.full_like(q, length),
        }


def _map_stub_policy(stub: MapStub, planner: str) -> NetworkPolicy:
    meta = {"image_size": stub.size, "in_channels": 4, "modality": "rgbd", "num_grasps": 1}

    class Aim(NetworkPolicy):
        def propose(self, obs, rng):
            stub.aim(obs)
            return super().propose(obs, rng)

    return Aim(GraspPredictor(stub, meta), "stub", "stub", warm_up=False, planner=planner)


def test_clearance_planner_fits_a_grasp_aimed_beside_the_box(box_dir):
    """The network's grasp 2.5 cm off the 3 cm box along the closing direction: executed as
    it is, a finger lands on the box; the planner centres it on the box, which is lifted.
    ``antipodal`` lifts it too: on the rendered, noisy depth its sides are parallel faces."""
    config = runner.SimConfig(objects_dir=str(box_dir), trials=2)
    top1 = runner.run(config, policy=_map_stub_policy(MapStub(0.025), "top1"), progress=False)
    assert top1["summary"]["successes"] == 0
    fitted = runner.run(config, policy=_map_stub_policy(MapStub(0.025), "clearance"),
                        progress=False)  # fmt: skip
    assert fitted["summary"]["successes"] == 2, fitted["causes"]
    faces = runner.run(config, policy=_map_stub_policy(MapStub(0.025), "antipodal"),
                       progress=False)  # fmt: skip
    assert faces["summary"]["successes"] == 2, faces["causes"]
    for a in fitted["attempts"] + faces["attempts"]:
        # Opened to the box, not the network's 5 cm: its side wall, seen in perspective from
        # up to 8 cm off the optical axis, widens the 3 cm by up to 5 mm, plus a 1.5 mm step.
        assert BOX[0] <= a["grasp_world"][4] <= BOX[0] + 0.008
        assert a["policy_info"]["obstruction_m"] <= 0


def test_runner_tells_the_policy_each_outcome_and_each_new_scene(box_dir):
    calls = []

    class Recording(FixedPolicy):
        def reset(self):
            calls.append("reset")

        def outcome(self, proposal, success):
            calls.append(success)

    cfg = runner.SimConfig(scenario="light", scenes=2, num_objects=1, max_failures=2,
                           objects_dir=str(box_dir))  # fmt: skip
    runner.run(cfg, policy=Recording(offset=(0.0, 0.12)), progress=False)  # beside the box
    assert calls == ["reset", False, False, "reset", False, False]


def test_repeated_failures_on_an_unchanged_scene_count_once():
    def attempt(success, grasp, moved=0.0):
        return {"success": success, "grasp_world": grasp, "scene_moved_m": moved}

    g = [0.01, 0.02, 0.05, 0.3, 0.06]
    near = [0.012, 0.02, 0.05, 0.3 + math.radians(3), 0.062]  # within 5 mm, 5 deg, 5 mm
    other = [0.05, 0.02, 0.05, 0.3, 0.06]
    scene = [
        attempt(False, g),
        attempt(False, near),  # the same grasp again: a repeat
        attempt(False, other),  # another grasp
        attempt(False, g, moved=0.02),  # a repeat, but it moved an object ...
        attempt(False, g),  # ... so this one is on a changed scene: not a repeat
        attempt(True, g, moved=None),
        attempt(False, g),  # after a success: new scene
        attempt(False, None),
        attempt(False, None),  # "no grasp" twice
    ]
    assert runner.mark_repeats(scene) == 3
    assert [a["repeat"] for a in scene] == [False, True, False, True, False, False, False,
                                            False, True]  # fmt: skip


def test_wilson_interval_has_width_at_0_and_100_percent():
    lo, hi = runner.wilson_interval(20, 20)
    assert hi == 1.0 and 0.8 < lo < 0.87  # 83.9% for 20 of 20
    lo, hi = runner.wilson_interval(0, 20)
    assert lo == 0.0 and 0.13 < hi < 0.2
    lo, hi = runner.wilson_interval(50, 100)
    assert lo == pytest.approx(0.404, abs=1e-3) and hi == pytest.approx(0.596, abs=1e-3)
    assert runner.wilson_interval(0, 0) is None


# --------------------------------------------------------------------------- clearing


@pytest.fixture(scope="module")
def light_runs():
    """Two small light-clutter scenes cleared by the analytic policy, with 1 and 2 workers."""
    config = runner.SimConfig(scenario="light", scenes=2, num_objects=3, seed=3)
    one = runner.run(config, workers=1, progress=False)
    two = runner.run(config, workers=2, progress=False)
    return config, one, two


def test_same_results_with_one_and_two_workers(light_runs):
    _, one, two = light_runs
    assert one["summary"]["attempts"] >= 4
    assert _strip_timing(one["attempts"]) == _strip_timing(two["attempts"])
    assert one["summary"] == two["summary"]
    assert one["per_object"] == two["per_object"]
    strip = lambda s: {k: v for k, v in s.items() if k != "build_s"}  # noqa: E731
    assert [strip(s) for s in one["scenes"]] == [strip(s) for s in two["scenes"]]


def test_clearing_a_light_scene_ends_by_the_stopping_rule(light_runs, box_dir):
    config, one, _ = light_runs
    for scene in one["scenes"]:
        mine = [a for a in one["attempts"] if a["scene"] == scene["scene"]]
        assert scene["ended"] in ("clear", "failures")
        if scene["ended"] == "clear":
            assert not scene["remaining"]
            lost_later = sum(len(a.get("lost", [])) for a in mine)
            assert scene["removed"] + lost_later == len(scene["placed"])
        else:
            assert scene["remaining"]
            assert [a["success"] for a in mine[-config.max_failures :]] == [False] * 4
        # No earlier run of failures reached the limit.
        run = 0
        for a in mine[:-1]:
            run = 0 if a["success"] else run + 1
            assert run < config.max_failures
    # A policy that never grasps: the scene stops after exactly --max-failures attempts.
    cfg = runner.SimConfig(scenario="light", scenes=1, num_objects=2, max_failures=2)
    res = runner.run(cfg, policy=FixedPolicy(offset=(0.0, 0.3)), progress=False)
    assert res["summary"]["attempts"] == 2
    assert res["scenes"][0]["ended"] == "failures"


# --------------------------------------------------------------------------- bad input


def test_missing_or_empty_objects_dir_is_an_error_naming_it(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        runner.main(["--objects-dir", str(missing), "--trials", "1", "--quiet"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty.*no <name>/model.urdf"):
        runner.main(["--objects-dir", str(tmp_path / "empty"), "--trials", "1", "--quiet"])
    with pytest.raises(ValueError, match="--objects 'ycb'"):
        scenes.object_set("ycb")
    with pytest.raises(FileNotFoundError, match="no_such_run"):
        make_policy(str(tmp_path / "no_such_run"))


def test_urdf_that_fails_to_load_is_skipped_and_counted(box_dir):
    bad = box_dir / "broken"
    bad.mkdir()
    (bad / "model.urdf").write_text("<robot name='broken'><link name='a'><visual>")
    res = runner.run(runner.SimConfig(objects_dir=str(box_dir), trials=1), progress=False)
    by_scene = {s["scene"]: s for s in res["scenes"]}
    broken = by_scene[1]  # sorted: box, broken
    assert broken["placed"] == [] and broken["attempts"] == 0
    assert [s["object"] for s in broken["skipped"]] == ["broken"]
    assert "broken/model.urdf" in broken["skipped"][0]["reason"]
    assert res["summary"]["objects"] == 1 and res["summary"]["attempts"] == 1
    # The object that never loaded has its row, with the reason, and the table says so.
    row = res["per_object"]["broken"]
    assert row["attempts"] == 0 and row["skipped"] == 1 and row["placed"] == 0
    assert "broken/model.urdf" in row["reasons"][0]
    md = runner.render_table(res)
    assert "| broken | 0 | 0 | - | 0 | 0 | 1 |" in md
    assert "dropped: broken: failed to load 1x" in md
    assert res["summary"]["skipped"] == 1 and res["summary"]["lost"] == 0


def test_an_object_lost_while_the_scene_is_built_has_its_row(box_dir, monkeypatch):
    """An object that leaves the workspace while the scene settles (here: moved off the
    table by a stand-in for a bad inertial origin) is listed as lost, not silently gone."""
    real = scenes.settle

    def push_off(client, bodies, *a, **k):
        import pybullet as p

        for b in bodies:
            p.resetBasePositionAndOrientation(b, [1.0, 0.0, 0.1], [0, 0, 0, 1],
                                              physicsClientId=client)  # fmt: skip
        return real(client, bodies, *a, **k)

    monkeypatch.setattr(scenes, "settle", push_off)
    res = runner.run(runner.SimConfig(objects_dir=str(box_dir), trials=2), progress=False)
    assert res["summary"]["attempts"] == 0 and res["summary"]["lost"] == 2
    assert res["per_object"]["box"]["lost"] == 2 and res["per_object"]["box"]["placed"] == 0
    assert "2 object placements left the workspace" in runner.render_table(res)


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    from hmt_jax import cli

    rc = cli.run(runner.main, ["--policy", str(tmp_path / "nope.npz"), "--quiet"], prog="sim")
    err = capsys.readouterr().err
    assert rc == 2 and "sim: error: --policy" in err and "nope.npz" in err
    assert "Traceback" not in err


def test_weights_policy_predicts_a_grasp_on_a_box():
    weights = SHARED / "models" / "grconvnet3_cornell_rgbd_ch16.npz"
    if not weights.is_file():
        pytest.skip(f"pretrained GR-ConvNet weights not found at {weights} (../shared absent)")
    policy = make_policy(str(weights))
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        scenes.reset_world(client)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.05, 0.03])
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.02, 0.05, 0.03])
        body = p.createMultiBody(0, col, vis, [0.0, 0.0, 0.03])
        frame = render(client, CameraConfig())
    finally:
        p.disconnect(client)
    from hmt_jax.sim.policies import Observation

    obs = Observation(frame.rgb, frame.depth, frame.seg, CameraConfig().camera_model(), [body])
    prop = policy.propose(obs, np.random.default_rng(0))
    assert prop is not None  # a box alone on a table: the Cornell network finds a grasp
    assert np.isfinite(prop.grasp.position).all() and 0 < prop.grasp.opening_m < 0.3
    r, c = prop.center
    assert 0 <= r < frame.depth.shape[0] and 0 <= c < frame.depth.shape[1]


# --------------------------------------------------------------------------- outputs


def test_cli_writes_results_figures_and_gif(box_dir, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--objects-dir", str(box_dir), "--trials", "1", "--policy", "analytic"]
    assert runner.main([*args, "--figures", "1", "--gif", "1", "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res) >= {"summary", "per_object", "attempts", "config"}
    assert set(res["summary"]) == {
        "attempts", "successes", "grasp_success_rate", "objects", "removed", "removed_rate",
        "grasp_success_ci95", "repeats", "distinct_success_rate", "distinct_success_ci95",
        "skipped", "lost",
    }  # fmt: skip
    assert set(res["per_object"]["box"]) == {
        "attempts", "successes", "rate", "placed", "lost", "skipped", "reasons",
    }  # fmt: skip
    a = res["attempts"][0]
    assert {"scene", "object", "success", "cause", "grasp_px", "grasp_world"} <= set(a)
    assert res["config"]["policy"] == "analytic" and res["config"]["trials"] == 1
    assert (out / "figures" / "attempt_000.png").stat().st_size > 1000
    assert (out / "attempts.gif").stat().st_size > 1000
    assert "| box | 1 | 1 |" in capsys.readouterr().out


def test_experiments_sim_table_reuses_finished_cells(box_dir, tmp_path, monkeypatch):
    from hmt_jax.cli import RunConflictError
    from hmt_jax.experiments import paper, sim_tables

    work = tmp_path / "table"
    args = ["sim", "--policies", "random,analytic", "--scenarios", "isolated"]
    args += ["--objects-dir", str(box_dir), "--trials", "2", "--workdir", str(work)]
    assert paper.main(args) == 0
    md = (work / "sim.md").read_text()
    assert "| analytic | 100.0 [34, 100] (2) |" in md  # Wilson's 95% interval of 2 of 2
    assert "| isolated: object | random | analytic |" in md  # the paper's per-object layout
    assert re.search(r"\| box \| [0-2]/2 \| 2/2 \|", md)
    cells = json.loads((work / "sim.json").read_text())["cells"]
    assert [(c["policy"], c["status"]) for c in cells] == [("random", "done"), ("analytic", "done")]

    def no_run(*a, **k):
        raise AssertionError("a finished cell was run again")

    monkeypatch.setattr(sim_tables, "run", no_run)
    assert paper.main(args) == 0  # everything reused
    with pytest.raises(RunConflictError, match="trials: 2 there, 3 here"):
        paper.main([*args[:-4], "--trials", "3", "--workdir", str(work)])


def test_table_rows_of_seeds_and_planners_and_their_mean_and_spread(tmp_path):
    from hmt_jax.experiments import sim_tables

    rows = sim_tables.parse_rows("random,hmt=runs/a+runs/b, runs/c", ["clearance", "top1"])
    assert [(r.label, r.members) for r in rows] == [
        ("random", ("random",)),
        ("hmt (clearance)", ("runs/a", "runs/b")),
        ("hmt (top1)", ("runs/a", "runs/b")),
        ("c (clearance)", ("runs/c",)),
        ("c (top1)", ("runs/c",)),
    ]
    assert sim_tables.cell_dir(tmp_path, "runs/a", "light", "top1") == tmp_path / "a-top1-light"
    assert sim_tables.cell_dir(tmp_path, "analytic", "light") == tmp_path / "analytic-light"
    for bad in ("runs/a+runs/b", "x=analytic+random", "x="):
        with pytest.raises(ValueError, match="--policies"):
            sim_tables.parse_rows(bad, ["clearance"])

    def res(ok, n, repeats, removed, objects):
        summary = dict(successes=ok, attempts=n, repeats=repeats, removed=removed,
                       objects=objects)  # fmt: skip
        return {"summary": summary, "causes": {"collision": n - ok}, "per_object": {}}

    cell = sim_tables._cell([res(8, 10, 0, 8, 10), res(6, 10, 2, 6, 10)])
    g, d = cell["grasp_success"], cell["distinct_success"]
    assert g["rate"] == pytest.approx(0.7) and g["sd"] == pytest.approx(math.sqrt(0.02))
    assert d["per_run"] == [0.8, 0.75] and d["n"] == 18 and g["ci95"] is None
    assert cell["causes"] == {"collision": 6}
    assert sim_tables._pct(g) == "70.0 ± 14.1 (2 runs, 20)"
    assert sim_tables._cell([res(8, 10, 0, 8, 10), None])["status"] == "pending"


def test_analytic_width_on_a_drawn_mask():
    """The mask geometry alone: a 10 x 40 px bar turned 30 degrees is grasped at its centre
    across its 10 px side."""
    import cv2

    mask = np.zeros((120, 120), np.uint8)
    rect = ((60.0, 50.0), (40.0, 10.0), -30.0)  # (cx, cy), (w, h), angle: cv2 convention
    cv2.fillPoly(mask, [np.round(cv2.boxPoints(rect)).astype(np.int32)], 1)
    first = next(AnalyticPolicy().grasps_on(mask > 0, band_px=2.0))
    (r, c), angle, length = first
    assert (r, c) == pytest.approx((50.0, 60.0), abs=1.0)
    assert length == pytest.approx(11.0, abs=2.0)
    # The opening runs across the bar: perpendicular to its long side.
    long_side = math.radians(30.0)  # cv2's -30 degrees in image rows-down = +30 anti-clockwise
    assert abs(math.cos(angle - long_side)) < 0.1


def test_each_command_line_makes_its_sim_config_from_the_flags_it_has():
    from hmt_jax.experiments import sim_tables

    sim_args = runner.parse_args(
        ["--scenario", "light", "--trials", "3", "--num-objects", "4", "--camera-height", "0.9"]
    )
    cfg = runner.sim_config_from_args(sim_args)
    assert (cfg.scenario, cfg.trials, cfg.num_objects) == ("light", 3, 4)
    assert cfg.camera.height_m == 0.9

    # the table's parser has no --num-objects or camera flags: those keep SimConfig's defaults
    t_args = sim_tables.parse_args(["--trials", "5", "--depth-noise", "--max-failures", "2"])
    cfg = runner.sim_config_from_args(t_args, scenario="moderate", policy="random")
    assert (cfg.scenario, cfg.policy, cfg.trials, cfg.max_failures) == ("moderate", "random", 5, 2)
    assert cfg.depth_noise and cfg.camera.noise
    assert cfg.num_objects is None and cfg.camera.height_m == runner.CameraConfig().height_m
    with pytest.raises(ValueError, match="--trials 0"):
        runner.sim_config_from_args(t_args, trials=0)


def test_an_interrupted_run_keeps_what_finished_and_the_same_command_continues(box_dir, tmp_path):
    """Ctrl-C after two scenes: results.json holds them, marked partial; the same run then
    does the rest, and the whole equals an uninterrupted run."""
    config = runner.SimConfig(objects_dir=str(box_dir), trials=4, policy="analytic")
    whole = runner.run(config, progress=False)

    class Interrupt(AnalyticPolicy):
        def propose(self, obs, rng):
            self.calls = getattr(self, "calls", 0) + 1
            if self.calls == 3:
                raise KeyboardInterrupt
            return super().propose(obs, rng)

    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        runner.run(config, policy=Interrupt(), out=out, progress=False)
    partial = json.loads((out / "results.json").read_text())
    assert partial["partial"] is True and [s["scene"] for s in partial["scenes"]] == [0, 1]
    assert partial["summary"]["attempts"] == 2
    # Another configuration is refused, not mixed in.
    with pytest.raises(ValueError, match="another configuration .*trials"):
        runner.run(dataclasses.replace(config, trials=5), out=out, progress=False)
    res = runner.run(config, out=out, progress=False)
    assert res["partial"] is False and res["summary"] == whole["summary"]
    assert _strip_timing(res["attempts"]) == _strip_timing(whole["attempts"])
