"""hmt_jax.deploy.planning: a network's grasps fitted to the depth image and checked for the hand's
clearance, on rendered height fields (numpy only, no physics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmt_jax.deploy.planning import (
    GraspPlanner,
    HandGeometry,
    face_angle,
    fit_grasp,
    height_map,
    map_candidates,
    obstruction,
    pixel_grasp,
    world_to_pixel,
)
from hmt_jax.deploy.predictor import CameraModel, GraspPredictor, PixelGrasps

CAM_H = 0.75  # camera above the table, metres
F = 500.0  # px
SIZE = 400  # square image
PX_M = CAM_H / F  # metres per pixel at the table (1.5 mm)


def camera() -> CameraModel:
    """Looking straight down from CAM_H: columns along +x, rows along -y (the simulator's)."""
    T = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, CAM_H], [0, 0, 0, 1]], np.float64)
    c = SIZE / 2 - 0.5
    return CameraModel(fx=F, fy=F, cx=c, cy=c, cam_to_base=T)


def _rays(h: float):
    """World (x, y) (SIZE, SIZE) where each pixel's ray meets the plane z = h."""
    cam = camera()
    rows, cols = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    d = CAM_H - h
    return (cols - cam.cx) * d / F, -(rows - cam.cy) * d / F


def scene(*boxes) -> np.ndarray:
    """Depth (SIZE, SIZE) of boxes (x, y, size_x, size_y, height) metres on a table at z = 0,
    seen through the pinhole: a pixel sees the highest top its ray meets (walls ignored)."""
    z = np.zeros((SIZE, SIZE))
    for bx, by, sx, sy, h in boxes:
        x, y = _rays(h)
        inside = (np.abs(x - bx) <= sx / 2) & (np.abs(y - by) <= sy / 2)
        z = np.where(inside, np.maximum(z, h), z)
    return (CAM_H - z).astype(np.float32)


def pixel_of(depth, x, y) -> tuple[float, float, float]:
    """(row, col) of the pixel that sees the surface above world (x, y), and its height."""
    z = 0.0
    for _ in range(2):
        r, c = world_to_pixel(np.array([[x, y, z]]), camera())
        z = float(CAM_H - depth[int(round(r[0])), int(round(c[0]))])
    return float(r[0]), float(c[0]), z


def robot_grasp(depth, x, y, yaw, opening_m):
    """The grasp at world (x, y) closing along ``yaw`` through the predictor's deprojection."""
    r, c, z = pixel_of(depth, x, y)
    # Image angles run anti-clockwise with rows pointing down: world yaw maps to the same angle.
    length = opening_m * F / (CAM_H - z)
    return GraspPredictor.to_robot(pixel_grasp((r, c), yaw, length), depth, camera())[0]


def test_height_map_and_world_to_pixel_invert_each_other():
    depth = scene((0.02, -0.03, 0.04, 0.06, 0.05))
    cam = camera()
    h = height_map(depth, cam)
    r, c = world_to_pixel(np.array([[0.02, -0.03, 0.05]]), cam)
    assert h[int(round(r[0])), int(round(c[0]))] == pytest.approx(0.05, abs=1e-6)
    assert np.nanmin(h) == pytest.approx(0.0, abs=1e-6)


def test_fit_centres_and_opens_on_the_object_between_the_fingers():
    """A grasp 1 cm off a 4 cm box's centre, opened to 12 cm: the fit moves it onto the box
    and opens it to the box's 4 cm across the closing direction."""
    depth = scene((0.0, 0.0, 0.04, 0.08, 0.05))
    g = robot_grasp(depth, 0.01, 0.0, 0.0, 0.12)  # closing along x, across the 4 cm side
    fitted = fit_grasp(g, height_map(depth, camera()), camera())
    assert fitted.position[0] == pytest.approx(0.0, abs=2 * PX_M)
    assert fitted.position[2] == pytest.approx(0.05, abs=1e-3)
    assert fitted.opening_m == pytest.approx(0.04, abs=3 * PX_M)


def test_fit_turns_a_chord_of_a_can_into_its_diameter():
    """A grasp 2.5 cm off a 7 cm can's axis, across the closing line: closing there would
    pinch a chord (the contacts' normals oblique, a slip); the fit moves it onto the axis."""
    cam = camera()
    x, y = _rays(0.1)
    depth = np.where(x**2 + y**2 <= 0.035**2, CAM_H - 0.1, CAM_H).astype(np.float32)
    g = robot_grasp(depth, 0.0, 0.025, 0.0, 0.06)  # closing along x at y = 2.5 cm
    fitted = fit_grasp(g, height_map(depth, cam), cam)
    np.testing.assert_allclose(fitted.position[:2], [0.0, 0.0], atol=2 * PX_M)
    assert fitted.opening_m == pytest.approx(0.07, abs=3 * PX_M)


def test_fit_moves_a_grasp_at_the_end_of_a_long_box_to_its_middle():
    """A 21 cm box (a cracker box on its side) grasped across its 7 cm, 8 cm from its middle:
    ``middle=True`` moves the grasp to the middle, where its weight does not turn it out of
    the fingers; the default keeps it in place along the box (longer than twice the
    opening)."""
    cam = camera()
    box = scene((0.0, 0.0, 0.07, 0.21, 0.06))
    height = height_map(box, cam)
    g = robot_grasp(box, 0.0, 0.08, 0.0, 0.09)  # closing along x, across the 7 cm side
    fitted = fit_grasp(g, height, cam, middle=True)
    assert fitted.position[1] == pytest.approx(0.0, abs=2 * PX_M)
    assert fitted.opening_m == pytest.approx(0.07, abs=3 * PX_M)
    kept = fit_grasp(g, height, cam)
    assert kept.position[1] == pytest.approx(0.08, abs=PX_M)
    # A grasp at one end of a box that widens beyond the stroke at its middle keeps its place.
    tee = scene((0.0, 0.0, 0.07, 0.21, 0.06), (0.0, -0.02, 0.16, 0.04, 0.06))
    g = robot_grasp(tee, 0.0, 0.08, 0.0, 0.09)
    assert fit_grasp(g, height_map(tee, cam), cam, middle=True).position[1] == pytest.approx(
        0.08, abs=PX_M
    )


def test_fit_refuses_a_grasp_on_bare_table_and_one_wider_than_the_stroke():
    depth = scene((0.0, 0.0, 0.04, 0.08, 0.05))
    height = height_map(depth, camera())
    assert fit_grasp(robot_grasp(depth, 0.08, 0.0, 0.0, 0.05), height, camera()) is None
    wide = scene((0.0, 0.0, 0.13, 0.05, 0.05))  # 13 cm + the 2 cm margin > 14 cm stroke
    g = robot_grasp(wide, 0.0, 0.0, 0.0, 0.1)
    assert fit_grasp(g, height_map(wide, camera()), camera()) is None
    # The same object closed across its 5 cm side fits.
    g = robot_grasp(wide, 0.0, 0.0, math.pi / 2, 0.1)
    assert fit_grasp(g, height_map(wide, camera()), camera()).opening_m == pytest.approx(
        0.05, abs=3 * PX_M
    )


def _rotated_box(size_x, size_y, h, deg):
    """Depth of a box centred at the origin, turned ``deg`` about the vertical."""
    x, y = _rays(h)
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    inside = (np.abs(c * x + s * y) <= size_x / 2) & (np.abs(-s * x + c * y) <= size_y / 2)
    return np.where(inside, CAM_H - h, CAM_H).astype(np.float32)


def test_face_angle_is_the_pads_tilt_to_the_faces_and_flags_a_corner_cut():
    """Across a box's sides the faces are parallel to the pads (0); closing at 20 degrees to
    the box's axis tilts them by 20; a can across its axis is 0; a line that cuts a flat
    16 x 21 cm box's corner (the YCB cracker box lying flat, wider than the stroke) meets
    faces turned ~60 degrees, past the friction cone."""
    cam = camera()
    box = scene((0.0, 0.0, 0.07, 0.21, 0.06))
    h = height_map(box, cam)
    for yaw_deg, tilt in ((0, 0.0), (20, 20.0)):
        g = fit_grasp(robot_grasp(box, 0.0, 0.0, math.radians(yaw_deg), 0.09), h, cam)
        assert face_angle(g, h, cam) == pytest.approx(tilt, abs=2.5)  # 1 px over 2.1 cm
    # Near the box's end the pads close on what is there: still parallel.
    g = fit_grasp(robot_grasp(box, 0.0, 0.1, 0.0, 0.09), h, cam)
    assert face_angle(g, h, cam) == pytest.approx(0.0, abs=2.5)
    x, y = _rays(0.1)
    can = np.where(x**2 + y**2 <= 0.035**2, CAM_H - 0.1, CAM_H).astype(np.float32)
    hc = height_map(can, cam)
    g = fit_grasp(robot_grasp(can, 0.0, 0.0, 0.0, 0.06), hc, cam)
    assert face_angle(g, hc, cam) < 5.0
    flat = _rotated_box(0.16, 0.21, 0.06, 30)
    hf = height_map(flat, cam)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    corner = np.array([c * 0.08 - s * 0.105, s * 0.08 + c * 0.105]) * (1 - 0.02 / 0.13)
    g = fit_grasp(robot_grasp(flat, *corner, 0.0, 0.06), hf, cam)
    assert g is not None and g.opening_m < 0.12  # the corner fits the stroke ...
    assert face_angle(g, hf, cam) > 45.0  # ... but its faces are outside the friction cone


def test_obstruction_sees_a_neighbour_under_a_finger_and_a_taller_one_under_the_palm():
    hand = HandGeometry()
    target = (0.0, 0.0, 0.04, 0.06, 0.05)
    free = scene(target)
    g = fit_grasp(robot_grasp(free, 0.0, 0.0, 0.0, 0.05), height_map(free, camera()), camera())
    assert obstruction(g, height_map(free, camera()), camera(), hand) <= 0
    # A box 1.5 cm beside the target, where a finger goes down (closing along x).
    finger = scene(target, (0.02 + 0.015 + 0.01, 0.0, 0.02, 0.06, 0.05))
    assert obstruction(g, height_map(finger, camera()), camera(), hand) > 0.02
    # A taller box under the palm (it spans 20 cm along the closing direction), beyond the
    # fingers.
    palm = scene(target, (0.08, 0.0, 0.02, 0.04, 0.12))
    excess = obstruction(g, height_map(palm, camera()), camera(), hand)
    # pad 3 cm below the 5 cm top, palm underside 3.9 cm above the pad: 12 - 5.9 cm.
    assert excess == pytest.approx(0.12 - (0.05 - 0.03 + 0.039), abs=1e-3)


def _maps(depth, peaks):
    """Network-resolution maps (S = 100, over the whole square image) with Gaussian quality
    peaks at world points: peaks [(x, y, angle, opening_m, q)]."""
    S = 100
    scale = SIZE / S
    rr, cc = np.mgrid[0:S, 0:S].astype(np.float64)
    q = np.zeros((S, S))
    angle = np.zeros((S, S))
    width = np.zeros((S, S))
    for x, y, a, opening, quality in peaks:
        r, c, _ = pixel_of(depth, x, y)
        bump = quality * np.exp(-((rr - r / scale) ** 2 + (cc - c / scale) ** 2) / 8)
        here = bump > q
        q = np.maximum(q, bump)
        angle[here] = a
        width[here] = opening * F / CAM_H / scale
    g = PixelGrasps(
        center=np.zeros((0, 2)),
        angle=np.zeros(0),
        length=np.zeros(0),
        width=np.zeros(0),
        quality=np.zeros(0),
        corners=np.zeros((0, 4, 2)),
        maps={"q": q.astype(np.float32), "angle": angle, "width": width},
    )
    return g


def test_map_candidates_are_the_peaks_in_image_pixels_in_quality_or_slack_order():
    depth = scene()
    g = _maps(depth, [(0.0, 0.0, 0.3, 0.40, 0.9), (0.1, 0.05, -0.2, 0.02, 0.6)])
    cands = map_candidates(g, depth.shape, num=5)
    assert len(cands) == 2
    (r, c), a, length, q = cands[0]
    r_true, c_true = world_to_pixel(np.array([[0.0, 0.0, 0.0]]), camera())
    assert abs(r - r_true[0]) <= 4 and abs(c - c_true[0]) <= 4  # one network pixel is 4 px
    assert a == pytest.approx(0.3) and q == pytest.approx(0.9, abs=0.01)
    assert length == pytest.approx(0.40 * F / CAM_H, rel=1e-6)
    # Slack is counted in network pixels (100 over the image's 400): the narrow grasp
    # (0.6 x (1 - 6.7 / 150)) beats the wide one (0.9 x (1 - 66.7 / 150)).
    slack = map_candidates(g, depth.shape, num=5, rank="slack")
    assert slack[0][3] == pytest.approx(0.6, abs=0.05)  # the peak pixel, off the bump centre


def test_planner_skips_the_blocked_peak_for_a_clear_one_and_remembers_failures():
    """The best peak's finger would land on a neighbour; the planner executes the second
    peak, fitted; after that fails it moves on, and forgets once something was lifted."""
    a = (-0.08, 0.0, 0.04, 0.06, 0.05)
    a_neighbour = (-0.08 + 0.045, 0.0, 0.02, 0.06, 0.06)
    b = (0.10, 0.05, 0.03, 0.05, 0.04)
    depth = scene(a, a_neighbour, b)
    g = _maps(depth, [(-0.08, 0.0, 0.0, 0.06, 0.9), (0.10, 0.05, 0.0, 0.1, 0.7)])
    planner = GraspPlanner(turns=(0.0,))
    plan = planner.plan(g, depth, camera())
    assert plan.candidate == 1 and plan.obstruction_m <= 0
    # Seen from 10 cm off the optical axis, b's top hides ~5 mm beyond its far edge at the
    # pads' level, which the fit counts as occupied, and the near wall (not drawn here) leaves
    # ~4 mm of table visible under the top's near edge: the grasp moves out by up to 5 mm.
    assert 0.10 <= plan.grasp.position[0] <= 0.10 + 0.006
    assert 0.03 <= plan.grasp.opening_m <= 0.03 + 0.01
    planner.failed(plan.grasp)
    again = planner.plan(g, depth, camera())
    assert again.candidate != 1 or again.obstruction_m > 0  # not the failed grasp again
    planner.reset()
    assert planner.plan(g, depth, camera()).candidate == 1


def test_planner_turns_the_network_angle_to_clear_a_neighbour():
    """Closing along x is blocked by a neighbour on the +x side; 30 degrees turned is free."""
    target = (0.0, 0.0, 0.04, 0.04, 0.05)
    neighbour = (0.05, 0.0, 0.02, 0.02, 0.05)
    depth = scene(target, neighbour)
    g = _maps(depth, [(0.0, 0.0, 0.0, 0.05, 0.9)])
    plan = GraspPlanner().plan(g, depth, camera())
    assert plan.obstruction_m <= 0 and plan.turn != 0.0
    assert fit_grasp(plan.grasp, height_map(depth, camera()), camera()) is not None


def test_planner_proposes_nothing_where_nothing_fits_and_the_least_obstructed_if_blocked():
    depth = scene()  # an empty table: every peak is on bare table
    assert GraspPlanner().plan(_maps(depth, [(0.0, 0.0, 0.4, 0.05, 0.9)]), depth, camera()) is None
    assert GraspPlanner().plan(_maps(depth, []), depth, camera()) is None
    # A box wider than the stroke both ways: nothing fits either.
    flat = scene((0.0, 0.0, 0.16, 0.2, 0.06))
    assert GraspPlanner().plan(_maps(flat, [(0.0, 0.0, 0.0, 0.1, 0.9)]), flat, camera()) is None
    # A box walled in by taller ones on every side: it fits, nothing is clear, the least
    # obstructed grasp is proposed with its obstruction.
    walls = [(0.0, 0.05, 0.2, 0.02, 0.15), (0.0, -0.05, 0.2, 0.02, 0.15)]
    walls += [(0.05, 0.0, 0.02, 0.08, 0.15), (-0.05, 0.0, 0.02, 0.08, 0.15)]
    boxed = scene((0.0, 0.0, 0.03, 0.03, 0.05), *walls)
    plan = GraspPlanner().plan(_maps(boxed, [(0.0, 0.0, 0.0, 0.04, 0.9)]), boxed, camera())
    assert plan is not None and plan.obstruction_m > 0.05


def test_planner_grips_shallower_where_full_depth_would_put_the_fingers_on_a_support():
    """A 3 cm box lying on a 6 cm box too wide to grasp: 3 cm deep the fingertips meet the
    support, 2 cm deep they clear it (tips at 6.3 cm); the executor's 3 cm descent from the
    returned z puts the pads 2 cm below the top."""
    depth = scene((0.0, 0.0, 0.16, 0.2, 0.06), (0.0, 0.0, 0.04, 0.04, 0.09))
    g = _maps(depth, [(0.0, 0.0, 0.0, 0.05, 0.9)])
    plan = GraspPlanner(turns=(0.0,)).plan(g, depth, camera())
    assert plan.obstruction_m <= 0
    hand = HandGeometry()
    assert plan.grasp.position[2] - hand.finger_depth_m == pytest.approx(0.09 - 0.02, abs=1e-3)
    # At the hand's own 3 cm the support is between the fingers too: wider than the stroke.
    assert GraspPlanner(turns=(0.0,), grips=(None,)).plan(g, depth, camera()) is None


def test_planner_moves_a_grasp_along_the_object_where_the_palm_meets_a_tall_part():
    """A 3 cm wide bar ending in a 15 cm tall block: the network's grasp 2 cm from the block
    puts the palm (6.3 cm across the closing direction) on it; 1.5 cm further along the bar
    it is clear."""
    depth = scene((0.0, -0.03, 0.03, 0.1, 0.05), (0.0, 0.04, 0.03, 0.04, 0.15))
    g = _maps(depth, [(0.0, 0.0, 0.0, 0.05, 0.9)])
    blocked = GraspPlanner(turns=(0.0,), shifts=(0.0,)).plan(g, depth, camera())
    assert blocked.obstruction_m > 0.05
    plan = GraspPlanner(turns=(0.0,)).plan(g, depth, camera())
    assert plan.obstruction_m <= 0
    assert plan.grasp.position[1] == pytest.approx(-0.015, abs=2 * PX_M)
    assert plan.grasp.opening_m == pytest.approx(0.03, abs=0.01)


def test_planner_tries_a_long_box_at_its_middle_first_and_off_it_only_where_that_is_blocked():
    """``middle=True``, the network's grasp 8 cm from a 21 cm box's middle: the plan closes at
    the middle (the default: where the network put it); with
    a tall block beside the middle, where a finger goes down, every candidate's middle is
    blocked and the grasp where the network put it, clear, comes after them."""
    box = (0.0, 0.0, 0.07, 0.21, 0.06)
    g_end = (0.0, 0.08, 0.0, 0.09, 0.9)
    free = scene(box)
    plan = GraspPlanner(turns=(0.0,), shifts=(0.0,), middle=True).plan(
        _maps(free, [g_end]), free, camera()
    )
    assert plan.obstruction_m <= 0
    assert plan.grasp.position[1] == pytest.approx(0.0, abs=2 * PX_M)
    plan = GraspPlanner(turns=(0.0,), shifts=(0.0,)).plan(_maps(free, [g_end]), free, camera())
    assert plan.grasp.position[1] == pytest.approx(0.08, abs=2 * PX_M)
    blocked = scene(box, (0.06, 0.0, 0.02, 0.04, 0.15))
    maps = _maps(blocked, [g_end])
    plan = GraspPlanner(turns=(0.0,), shifts=(0.0,), middle=True).plan(maps, blocked, camera())
    assert plan.obstruction_m <= 0
    assert plan.grasp.position[1] == pytest.approx(0.08, abs=2 * PX_M)
    # Every shift was tried at the middle before it (each lands on the blocked middle).
    planner = GraspPlanner(turns=(0.0,), middle=True)
    plan = planner.plan(maps, blocked, camera())
    assert plan.grasp.position[1] == pytest.approx(0.08, abs=2 * PX_M)
    assert plan.checked == len(planner.shifts) + 1


def test_planner_checks_the_faces_and_skips_a_corner_cut_for_the_box_beside_it():
    """The best peak cuts the flat box's corner (clear, it fits the stroke); with the faces
    checked (the default) the planner closes on the narrow box instead, and where only the
    corner is offered it proposes nothing (a grasp that would slip is not a grasp); without
    the check (``max_face_deg=None``, the ``clearance`` planner) it takes the corner."""
    cam = camera()
    flat = _rotated_box(0.16, 0.21, 0.06, 30)
    x, y = _rays(0.05)
    narrow = (np.abs(x - 0.02) <= 0.02) & (np.abs(y + 0.2) <= 0.03)  # 4 x 6 cm, 20 cm away
    depth = np.where(narrow, CAM_H - 0.05, flat).astype(np.float32)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    corner = np.array([c * 0.08 - s * 0.105, s * 0.08 + c * 0.105]) * (1 - 0.02 / 0.13)
    peaks = [(*corner, 0.0, 0.06, 0.9), (0.02, -0.2, 0.0, 0.05, 0.6)]
    g = _maps(depth, peaks)
    kw = dict(turns=(0.0,), shifts=(0.0,))
    assert GraspPlanner(**kw, max_face_deg=None).plan(g, depth, cam).candidate == 0
    plan = GraspPlanner(**kw).plan(g, depth, cam)
    assert plan.candidate == 1 and plan.obstruction_m <= 0
    only_corner = _maps(depth, peaks[:1])
    assert GraspPlanner(**kw).plan(only_corner, depth, cam) is None
