"""Which grasp a parallel-jaw hand can execute top-down: a network's candidates checked
against the depth image (numpy only; the robot side of ``GraspPredictor``).

A grasp detector scores pixels; it does not know the hand. In clutter its best grasp often
puts a finger on the object beside the target or on the target's own rim, or the palm on a
taller neighbour, and the deterministic loop repeats that grasp on the unchanged scene. The
planner turns the network's quality map into grasps the hand can reach:

1. **Candidates**: the quality map's local maxima (``min_distance`` apart, above
   ``threshold``), in the network's order, each with the angle the network predicts there,
   then turned from it (``TURNS``), each also moved 1.5 and 3 cm either way across its
   closing direction (``shifts``: along the object, where a tall part of it or a neighbour
   blocks the palm).
2. **Fit** (``fit_grasp``): along the closing line through the candidate, the scene's height
   at the finger pads' level gives the contiguous extent of what lies between the fingers;
   the grasp is centred on it and opened to it (``middle=True``: then moved to the middle
   of a long object along it). A candidate whose centre is on the table (an empty close) or
   whose extent exceeds the stroke is dropped.
3. **Clearance** (``obstruction``): the fingers' and the palm's footprints at the fitted
   grasp (the hand's dimensions, ``HandGeometry``) must reach their depth without meeting the
   scene. Where no candidate is clear, a shallower grip (``grips``: the pads 2 cm below the
   surface instead of the hand's 3) is fitted and checked on each (a box lying on another).
4. **Faces** (``max_face_deg``, default ``ANTIPODAL_DEG``; None turns it off, the
   simulator's ``clearance`` planner): the pads must close on faces tilted at most that far
   from them (``face_angle``), not across a box's corner, where the object turns out of the
   fingers however clear they are. A box wider than the stroke everywhere (the YCB cracker
   box lying flat) then has no grasp, instead of a corner that slips.
5. **Memory**: a grasp that failed on a scene is not proposed again within ``exclude_m`` /
   ``exclude_rad`` of itself until something was lifted (``GraspPlanner.failed``,
   ``GraspPlanner.reset``).

The first candidate that passes is returned (with ``middle=True``, where every candidate's
middle is blocked, the same grasps where the network put them along the object, tried last);
where none passes, the least obstructed one; where nothing fits at all (every candidate on bare
table, wider than the stroke, or tried and failed), None: the hand has nothing to grasp.

Coordinates: the camera model's base frame with the table top at ``table_z`` (the
simulator's world has it at 0).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from hmt_jax.deploy.predictor import CameraModel, PixelGrasps, RobotGrasp, square_crop


@dataclasses.dataclass(frozen=True)
class HandGeometry:
    """A parallel-jaw hand about its finger pads' centre, metres; defaults: the simulator's
    Panda hand with a 140 mm stroke (``hmt_jax.sim.gripper``, its collision meshes)."""

    stroke_m: float = 0.14  # both fingers fully open
    finger_out_m: float = 0.026  # a finger's reach outwards from its inner face
    finger_across_m: float = 0.021  # a finger's size across the closing direction
    finger_below_pad_m: float = 0.007  # fingertip below the pad centre
    palm_along_m: float = 0.204
    palm_across_m: float = 0.063
    palm_above_pad_m: float = 0.039  # palm underside above the pad centre
    margin_m: float = 0.02  # the executed opening: planned opening + margin
    finger_depth_m: float = 0.03  # pad centre below the grasp's surface point
    floor_m: float = 0.012  # lowest pad centre above the table

    def pad_z(self, surface_z: float, table_z: float = 0.0) -> float:
        """Height the pads close at for a grasp on a surface at ``surface_z``."""
        return max(surface_z - self.finger_depth_m, table_z + self.floor_m)

    def closing_level(self, pad_z: float) -> float:
        """Height at which what lies between the fingers is measured for pads at ``pad_z``:
        3 mm above the fingertips."""
        return pad_z - self.finger_below_pad_m + 0.003


def height_map(depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Depth (H, W) metres -> the base-frame z (H, W) of every pixel's surface point (NaN
    where there is no depth)."""
    h, w = depth.shape
    rows, cols = np.mgrid[0:h, 0:w]
    z = np.where(depth > 0, depth, np.nan).astype(np.float64)
    p_cam = np.stack([(cols - camera.cx) * z / camera.fx, (rows - camera.cy) * z / camera.fy, z])
    T = np.asarray(camera.cam_to_base, np.float64)
    return np.tensordot(T[2, :3], p_cam, axes=1) + T[2, 3]


def world_to_pixel(xyz: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (N, 3) metres -> their (rows, cols) (N,) in the image."""
    T = np.asarray(camera.cam_to_base, np.float64)
    p_cam = (np.asarray(xyz, np.float64) - T[:3, 3]) @ T[:3, :3]  # R^T (p - t), row-wise
    z = p_cam[:, 2]
    return camera.cy + camera.fy * p_cam[:, 1] / z, camera.cx + camera.fx * p_cam[:, 0] / z


def _heights_at(xyz: np.ndarray, height: np.ndarray, camera: CameraModel) -> np.ndarray:
    """The height map at the pixels under points (N, 3) -> (N,) (NaN outside or no depth)."""
    rows, cols = world_to_pixel(xyz, camera)
    h, w = height.shape
    r, c = np.round(rows).astype(int), np.round(cols).astype(int)
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    out = np.full(len(xyz), np.nan)
    out[inside] = height[r[inside], c[inside]]
    return out


def hand_boxes(hand: HandGeometry, opening_m: float, pad_z: float) -> list[tuple]:
    """The hand's footprint for a grasp opened to ``opening_m`` (+ the margin) with its pads
    at ``pad_z``: boxes ``(offset along the closing direction, size along it, size across,
    the height the scene must stay below)``, metres; 3 mm added along the closing direction
    on each side, what the hand brushes past on the way down."""
    opening = min(opening_m + hand.margin_m, hand.stroke_m)
    finger_at = opening / 2 + hand.finger_out_m / 2
    tip = pad_z - hand.finger_below_pad_m
    boxes = [(s * finger_at, hand.finger_out_m + 0.006, hand.finger_across_m, tip) for s in (1, -1)]
    boxes.append(
        (0.0, hand.palm_along_m + 0.006, hand.palm_across_m, pad_z + hand.palm_above_pad_m)
    )
    return boxes


def box_points(centre_xy, u, boxes, step: float) -> list[tuple[np.ndarray, float]]:
    """``hand_boxes`` about ``centre_xy`` (2,) with the closing direction ``u`` (2,) ->
    [(grid points (N, 2), height limit)] spaced ``step`` (the same units)."""
    v = np.array([-u[1], u[0]])
    out = []
    for offset, size_u, size_v, limit in boxes:
        a = np.arange(-size_u / 2, size_u / 2 + 1e-9, step) + offset
        b = np.arange(-size_v / 2, size_v / 2 + 1e-9, step)
        aa, bb = np.meshgrid(a, b, indexing="ij")
        out.append((np.asarray(centre_xy)[:2] + aa.reshape(-1, 1) * u + bb.reshape(-1, 1) * v,
                    limit))  # fmt: skip
    return out


def obstruction(
    g: RobotGrasp,
    height: np.ndarray,
    camera: CameraModel,
    hand: HandGeometry = HandGeometry(),
    table_z: float = 0.0,
    sample_m: float = 0.003,
) -> float:
    """How far (m) the scene rises above the fingertips or the palm at grasp ``g`` (opened to
    ``g.opening_m`` + the margin); <= 0: the hand reaches its depth without touching."""
    pad_z = hand.pad_z(float(g.position[2]), table_z)
    u = np.array([math.cos(g.yaw), math.sin(g.yaw)])  # closing direction, base frame
    worst = -np.inf
    for xy, limit in box_points(g.position, u, hand_boxes(hand, g.opening_m, pad_z), sample_m):
        pts = np.concatenate([xy, np.full((len(xy), 1), limit)], axis=1)
        below = _heights_at(pts, height, camera)
        below = below[np.isfinite(below)]
        if below.size:
            worst = max(worst, float(below.max()) - limit)
    return worst


def _run(height, camera, xy, direction, level, half_band, within, reach, step):
    """Along ``xy + t direction`` (t in [-reach, reach] m), the contiguous stretch where the
    scene under a band ``half_band`` m either side rises above ``level``, nearest ``t = 0``
    within ``|t| <= within`` -> (t_lo, t_hi) m; None if nothing is there or the stretch
    reaches ``reach``."""
    t = np.arange(-reach, reach + 1e-9, step)  # (T,)
    normal = np.array([-direction[1], direction[0]])
    across = np.linspace(-half_band, half_band, 5)  # (5,)
    pts = np.asarray(xy)[:2] + t[:, None, None] * direction + across[None, :, None] * normal
    pts = np.concatenate([pts.reshape(-1, 2), np.full((pts.size // 2, 1), level)], axis=1)
    prof = _heights_at(pts, height, camera).reshape(len(t), len(across))
    occupied = np.nanmax(np.where(np.isnan(prof), -np.inf, prof), axis=1) > level  # (T,)
    mid = len(t) // 2
    hits = np.nonzero(occupied & (np.abs(t) <= max(within, step)))[0]
    if hits.size == 0:
        return None
    lo = hi = int(hits[np.argmin(np.abs(hits - mid))])
    while lo > 0 and occupied[lo - 1]:
        lo -= 1
    while hi < len(t) - 1 and occupied[hi + 1]:
        hi += 1
    if lo == 0 or hi == len(t) - 1:
        return None
    return float(t[lo]), float(t[hi])


def fit_grasp(
    g: RobotGrasp,
    height: np.ndarray,
    camera: CameraModel,
    hand: HandGeometry = HandGeometry(),
    table_z: float = 0.0,
    step_m: float = 0.0015,
    grip_m: float | None = None,
    middle: bool = False,
) -> RobotGrasp | None:
    """``g`` centred on, and opened to, what lies between its fingers at pad level; None if
    nothing does (they would close on bare table) or it is wider than the stroke allows.

    The pads close ``grip_m`` below the surface at ``g`` (default: the hand's
    ``finger_depth_m``; never lower than its floor above the table); the returned position's
    z is where the executor, which goes ``finger_depth_m`` below it, puts them there.

    At the pads' level (3 mm above the fingertips), along the closing line through ``g``,
    the stretch where the scene under a finger's width rises above it, nearest the centre
    within ``g``'s opening, is what the fingers close around: the grasp is centred on it and
    opened to it. Then it is centred across the closing line too, where the object's extent
    there is at most twice the opening (a can's chord becomes its diameter, a brick's corner
    its middle; a long object keeps its place along itself), and refitted.

    ``middle=True``: moved to the middle of the object's extent across the closing line
    whatever its length (looked for as far as twice the stroke either side: a ~29 cm object
    grasped at one end), where a heavy box's weight does not turn it out of the fingers;
    where the extent is longer, or the object too wide to close on at its middle, the grasp
    keeps its place (a middle wider than the stroke too). Not the default: measured no better
    on training objects (docs/sim.md)."""
    surface = _heights_at(np.asarray(g.position, np.float64)[None], height, camera)[0]
    z = float(g.position[2]) if not np.isfinite(surface) else float(surface)
    grip = hand.finger_depth_m if grip_m is None else grip_m
    pad = max(z - grip, table_z + hand.floor_m)
    level = hand.closing_level(pad)
    u = np.array([math.cos(g.yaw), math.sin(g.yaw)])
    v = np.array([-u[1], u[0]])
    reach = hand.stroke_m / 2 + 0.01
    half_band = hand.finger_across_m / 2
    xy = np.asarray(g.position[:2], np.float64)
    along = _run(height, camera, xy, u, level, half_band, g.opening_m / 2, reach, step_m)
    if along is None:
        return None  # nothing between the fingers, or more than the stroke
    xy = xy + (along[0] + along[1]) / 2 * u
    opening = along[1] - along[0] + step_m
    across_reach = 2 * hand.stroke_m + 0.01 if middle else reach
    across = _run(height, camera, xy, v, level, step_m, opening / 2, across_reach, step_m)
    if across is not None and (middle or across[1] - across[0] <= 2 * opening):
        xy2 = xy + (across[0] + across[1]) / 2 * v
        again = _run(height, camera, xy2, u, level, half_band, opening / 2, reach, step_m)
        # middle=True: a middle too wide to close on keeps the grasp where it was (without
        # it, the default's behaviour, the refit is dropped below as wider than the stroke).
        fits = again is not None and again[1] - again[0] + step_m + hand.margin_m <= hand.stroke_m
        if again is not None and (fits or not middle):
            xy = xy2 + (again[0] + again[1]) / 2 * u
            opening = again[1] - again[0] + step_m
    if opening + hand.margin_m > hand.stroke_m:
        return None
    position = np.array([*xy, pad + hand.finger_depth_m])
    T = np.asarray(camera.cam_to_base, np.float64)
    depth_m = float(((position - T[:3, 3]) @ T[:3, :3])[2])
    rows, cols = world_to_pixel(position[None], camera)
    return dataclasses.replace(
        g, position=position, opening_m=float(opening), depth_m=depth_m, pixel=(rows[0], cols[0])
    )


def face_angle(
    g: RobotGrasp,
    height: np.ndarray,
    camera: CameraModel,
    hand: HandGeometry = HandGeometry(),
    step_m: float = 0.0015,
) -> float:
    """The steepest tilt (degrees) between a finger pad and the face it closes on, at a grasp
    ``g`` fitted by ``fit_grasp``: 0 where the faces are parallel to the pads (a box across
    its sides, a can across its axis), 45 where the closing line cuts a box's corner
    diagonally, 90 where a pad's edge closes on nothing or on more than the stroke (a corner
    cut close to its tip).

    The object's extent along the closing line is measured at the pads' level on the two
    lines through the pads' edges (``finger_across_m`` apart, or the object's own width across
    the closing line where it is narrower than a pad); each end's shift between the two
    lines over their distance is that face's tilt. Past the friction cone (45 degrees for the
    simulator's friction 1.0) the pads push the object out instead of holding it."""
    pad = float(g.position[2]) - hand.finger_depth_m
    level = hand.closing_level(pad)
    u = np.array([math.cos(g.yaw), math.sin(g.yaw)])
    v = np.array([-u[1], u[0]])
    xy = np.asarray(g.position[:2], np.float64)
    reach = hand.stroke_m / 2 + 0.01
    half = hand.finger_across_m / 2
    lo, hi = -half, half
    across = _run(height, camera, xy, v, level, step_m, step_m, 2 * hand.stroke_m, step_m)
    if across is not None:  # an object narrower than the pad: its own width
        lo, hi = max(lo, across[0] + step_m), min(hi, across[1] - step_m)
    if hi - lo < 2 * step_m:
        return 0.0  # a pin under the pads' centre: no face to tilt
    ends = []
    for t in (lo, hi):
        run = _run(height, camera, xy + t * v, u, level, step_m, g.opening_m / 2 + step_m,
                   reach, step_m)  # fmt: skip
        if run is None:
            return 90.0
        ends.append(run)
    shift = max(abs(ends[1][0] - ends[0][0]), abs(ends[1][1] - ends[0][1]))
    return math.degrees(math.atan2(shift, hi - lo))


def map_candidates(
    grasps: PixelGrasps,
    image_shape: tuple[int, int],
    num: int = 40,
    min_distance: int = 4,
    threshold: float = 0.1,
    rank: str = "quality",
    width_scale: float = 150.0,
) -> list[tuple[tuple[float, float], float, float, float]]:
    """The quality map's local maxima (``grasps.maps`` at network resolution) -> up to
    ``num`` candidates ``((row, col), angle rad, opening px, quality)`` in the full image's
    pixels, ordered by quality (``rank="slack"``: quality x (1 - opening / width_scale) at
    network resolution, the detector's "slack" order)."""
    import cv2

    q = np.asarray(grasps.maps["q"], np.float32)  # (S, S)
    angle = np.asarray(grasps.maps["angle"])
    width = np.asarray(grasps.maps["width"])
    size = q.shape[0]
    kernel = np.ones((2 * min_distance + 1, 2 * min_distance + 1), np.uint8)
    peaks = (q >= cv2.dilate(q, kernel)) & (q > threshold)
    rr, cc = np.nonzero(peaks)
    score = q[rr, cc]
    if rank == "slack":
        score = score * (1.0 - np.clip(width[rr, cc] / width_scale, 0.0, 1.0))
    order = np.argsort(-score, kind="stable")[:num]
    r0, c0, s = square_crop(*image_shape)
    scale = s / size
    return [
        (
            (float(rr[i] * scale + r0), float(cc[i] * scale + c0)),
            float(angle[rr[i], cc[i]]),
            float(width[rr[i], cc[i]] * scale),
            float(q[rr[i], cc[i]]),
        )
        for i in order
    ]


@dataclasses.dataclass
class Plan:
    grasp: RobotGrasp  # the grasp to execute (fitted), base frame
    center: tuple[float, float]  # (row, col) of its centre in the image
    angle: float  # rad, image convention
    length_px: float  # opening in image pixels (fitted)
    obstruction_m: float  # <= 0: clear
    candidate: int  # which candidate (network order) it came from
    turn: float  # rad added to the network's angle
    checked: int  # candidates examined


# The pads' largest tilt to the faces they close on: inside the friction cone of the
# simulator's friction 1.0 (45 degrees), with a margin for a heavy object's torque. Set before
# any measurement, not tuned; adopted as the default on the training objects (docs/sim.md,
# "Choosing the planner").
ANTIPODAL_DEG = 30.0

# Tried in this order on each candidate: the network's angle, then turned by 15, 30, 60 and 90
# degrees (a can pressed against a box is free only along the box's edge).
TURNS = tuple(math.radians(a) for a in (0, 15, -15, 30, -30, 60, -60, 90))


class GraspPlanner:
    """Picks the first of a network's grasps the hand can execute (see the module doc)."""

    def __init__(
        self,
        hand: HandGeometry = HandGeometry(),
        turns: tuple[float, ...] = TURNS,
        grips: tuple[float | None, ...] = (None, 0.02),
        shifts: tuple[float, ...] = (0.0, 0.015, -0.015, 0.03, -0.03),
        table_z: float = 0.0,
        num_candidates: int = 40,
        min_distance: int = 4,
        threshold: float = 0.1,
        exclude_m: float = 0.015,
        exclude_rad: float = math.radians(20),
        middle: bool = False,
        max_face_deg: float | None = ANTIPODAL_DEG,
    ):
        self.hand, self.table_z, self.turns, self.grips = hand, table_z, tuple(turns), grips
        self.shifts = tuple(shifts)
        self.num_candidates, self.min_distance, self.threshold = (
            num_candidates,
            min_distance,
            threshold,
        )
        self.exclude_m, self.exclude_rad = exclude_m, exclude_rad
        self.middle = middle  # True: grasps move to the middle of long objects first
        self.max_face_deg = max_face_deg  # None: the pads' faces are not checked
        self.failures: list[tuple[np.ndarray, float]] = []

    def reset(self) -> None:
        """Forget the failed grasps (a new scene, or something was lifted)."""
        self.failures = []

    def failed(self, grasp: RobotGrasp) -> None:
        """``grasp`` failed on this scene: do not propose it again."""
        self.failures.append((np.asarray(grasp.position[:2], np.float64), float(grasp.yaw)))

    def _excluded(self, g: RobotGrasp) -> bool:
        for xy, yaw in self.failures:
            d_yaw = abs((g.yaw - yaw + math.pi / 2) % math.pi - math.pi / 2)
            if np.linalg.norm(g.position[:2] - xy) < self.exclude_m and d_yaw < self.exclude_rad:
                return True
        return False

    def plan(
        self,
        grasps: PixelGrasps,
        depth: np.ndarray,
        camera: CameraModel,
        rank: str = "quality",
        width_scale: float = 150.0,
    ) -> Plan | None:
        """A network's output (``GraspPredictor.predict``) and the frame's depth (H, W) metres
        -> the grasp to execute, or None where no candidate fits (see the module doc)."""
        height = height_map(depth, camera)
        cands = map_candidates(
            grasps,
            depth.shape,
            self.num_candidates,
            self.min_distance,
            self.threshold,
            rank,
            width_scale,
        )
        best = None
        checked = 0
        robot: dict = {}  # (candidate, turn) -> its deprojection (None: no depth there)

        def clear_plan(g: RobotGrasp, a: float, i: int, turn: float) -> Plan | None:
            """g's plan where nothing obstructs it; else None, keeping the least obstructed
            plan seen so far in ``best``."""
            nonlocal best
            if self.max_face_deg is not None and (
                face_angle(g, height, camera, self.hand) > self.max_face_deg
            ):
                return None  # it would close across a corner: it slips, however clear
            excess = obstruction(g, height, camera, self.hand, self.table_z)
            plan = _plan(g, camera, a, excess, i, turn, checked)
            if excess <= 0:
                return plan
            if best is None or excess < best.obstruction_m:
                best = plan
            return None

        # Every candidate at the hand's own depth first, then the shallower grips: a full grip
        # holds better, a shallow one only where nothing else is clear.
        for grip in self.grips:
            # middle=True: the grasps as the network placed them along a long object, where
            # its middle is blocked; tried after every candidate's middle (they slip more).
            off_middle = []
            for i, (center, angle, length, q) in enumerate(cands):
                for j, turn in enumerate(self.turns):
                    a = (angle + turn + math.pi / 2) % math.pi - math.pi / 2
                    if (i, j) not in robot:
                        one = pixel_grasp(center, a, length, quality=q)
                        robot[i, j] = _deproject(one, depth, camera)
                    if robot[i, j] is None:
                        continue
                    for shift in self.shifts:
                        checked += 1
                        g = _shifted(robot[i, j], shift)
                        fitted = fit_grasp(
                            g, height, camera, self.hand, self.table_z, grip_m=grip,
                            middle=self.middle,
                        )  # fmt: skip
                        if fitted is None or self._excluded(fitted):
                            continue
                        if (plan := clear_plan(fitted, a, i, turn)) is not None:
                            return plan
                        if not self.middle:
                            continue
                        kept = fit_grasp(
                            g, height, camera, self.hand, self.table_z, grip_m=grip, middle=False
                        )
                        far = kept is not None and (
                            np.linalg.norm(kept.position[:2] - fitted.position[:2]) > self.exclude_m
                        )
                        if far and not self._excluded(kept):
                            off_middle.append((kept, a, i, turn))
            for kept, a, i, turn in off_middle:
                checked += 1
                if (plan := clear_plan(kept, a, i, turn)) is not None:
                    return plan
        if best is not None:
            best.checked = checked
        return best


def _shifted(g: RobotGrasp, shift_m: float) -> RobotGrasp:
    """``g`` moved ``shift_m`` across its closing direction (along the object it grasps)."""
    if shift_m == 0.0:
        return g
    v = np.array([-math.sin(g.yaw), math.cos(g.yaw), 0.0])
    return dataclasses.replace(g, position=np.asarray(g.position, np.float64) + shift_m * v)


def pixel_grasp(center, angle: float, length: float, width: float = 20.0, quality=1.0):
    """One grasp rectangle in pixels -> ``PixelGrasps`` (what ``predict`` returns)."""
    from hmt_jax.grasp.geometry import grasp_to_points

    c = np.asarray(center, np.float64)[None]
    corners = grasp_to_points(c, np.array([angle]), np.array([length]), np.array([width]))
    return PixelGrasps(
        center=c,
        angle=np.array([angle]),
        length=np.array([length]),
        width=np.array([width]),
        quality=np.array([quality]),
        corners=np.asarray(corners, np.float64),
        maps={},
    )


def _to_robot(one: PixelGrasps, depth, camera) -> RobotGrasp:
    from hmt_jax.deploy.predictor import GraspPredictor

    return GraspPredictor.to_robot(one, depth, camera)[0]


def _deproject(grasp, depth: np.ndarray, camera) -> RobotGrasp | None:
    """``_to_robot``, or None where the depth image has no depth at the grasp's centre."""
    try:
        return _to_robot(grasp, depth, camera)
    except ValueError:
        return None


def _plan(g: RobotGrasp, camera, angle, excess, i, turn, checked) -> Plan:
    rows, cols = world_to_pixel(np.asarray(g.position, np.float64)[None], camera)
    # Opening in pixels at the grasp's depth (the same scale to_robot used).
    length_px = g.opening_m * camera.fx / g.depth_m if g.depth_m > 0 else 0.0
    return Plan(g, (float(rows[0]), float(cols[0])), angle, float(length_px), excess, i, turn,
                checked)  # fmt: skip
