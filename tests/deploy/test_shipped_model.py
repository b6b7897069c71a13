"""The model shipped in models/ (models/README.md): it loads from a clone, the robot-side
predictor and planner use it, and the simulator's command line grasps with it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hmt_jax.testing import REPO, box_object

MODEL = REPO / "models" / "hmt_clutter.hmt"


def test_the_shipped_export_is_small_documented_and_loads():
    from hmt_jax import CameraModel, GraspPlanner, GraspPredictor

    assert MODEL.stat().st_size < 15 * 2**20
    readme = (REPO / "models" / "README.md").read_text()
    assert "hmt_clutter.hmt" in readme and "python train.py" in readme
    predictor = GraspPredictor.from_export(MODEL)
    assert predictor.meta["modality"] == "rgbd" and predictor.size == 224
    # A 4 x 4 cm box 5 cm tall seen from 0.75 m by the simulator's camera (README: input
    # convention): the planner's grasp is on the box, opened wider than it, within the stroke.
    depth = np.full((480, 640), 0.75, np.float32)
    depth[220:261, 300:341] = 0.70
    rgb = np.full((480, 640, 3), 120, np.uint8)
    rgb[220:261, 300:341] = (200, 40, 40)
    pose = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.75], [0, 0, 0, 1.0]])
    camera = CameraModel(fx=803.6, fy=803.6, cx=319.5, cy=239.5, cam_to_base=pose)
    grasps = predictor.predict(rgb=rgb, depth=depth)
    plan = GraspPlanner().plan(grasps, depth, camera, rank=predictor.meta["rank"])
    assert plan is not None and plan.obstruction_m <= 0
    row, col = plan.center
    assert 220 <= row <= 260 and 300 <= col <= 340, plan.center
    # 41 px at 0.70 m is 3.6 cm; the planner opens 2 cm beyond what lies between the fingers.
    assert 0.036 < plan.grasp.opening_m < 0.14, plan.grasp.opening_m


def test_the_simulator_grasps_a_box_with_the_shipped_model(tmp_path):
    pytest.importorskip("pybullet", reason="pybullet (the sim extra) is not installed")
    from hmt_jax.sim import runner

    objects = box_object(tmp_path / "objects", (0.04, 0.06, 0.05))  # a 4 x 6 x 5 cm box
    out = tmp_path / "run"
    args = ["--policy", str(MODEL), "--objects-dir", str(objects), "--trials", "2"]
    assert runner.main([*args, "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["policy_info"]["planner"] == "antipodal"
    assert res["summary"]["successes"] == 2, res["causes"]
