"""Grasp policies: an observation (one camera frame) in, one grasp (or none) out.

``make_policy(spec)`` reads ``--policy``:

* ``random``: a uniformly random pixel of the centred square crop (what the networks see) and
  a random angle, the gripper fully open: the floor any policy must beat.
* ``analytic``: a reference that knows the objects: from the simulator's segmentation it
  takes the object whose top is highest (the least covered in clutter), grasps it at its
  mask's centroid across the mask's narrow (minor principal) axis, and opens to the mask's
  local width there. It is how the harness is checked: where it fails, the gripper or the
  approach is at fault, not a network.
* a trained network: a ``train.py`` run folder (its ``best`` checkpoint, the first fold's in
  a k-fold run) or a checkpoint folder, a ``.hmt`` export, an ``.onnx`` export, or a
  GR-ConvNet weights file (``.npz``, the authors' Cornell network of ``../shared/models``,
  through ``GraspPredictor.from_weights``). Frames go through ``GraspPredictor.predict``
  (crop, resize, network, post-processing) and ``GraspPredictor.to_robot`` (deprojection
  with the camera's intrinsics and pose), the path a robot's frames take.

Every policy returns a ``Proposal`` in both the image's pixels and world metres; the
analytic and random ones also go through ``to_robot``, so the three share the geometry.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from hmt_jax.predict import CameraModel, GraspPredictor, PixelGrasps, RobotGrasp
from hmt_jax.sim.gripper import (
    FINGER_ACROSS_M,
    FINGER_BELOW_PAD_M,
    FINGER_OUT_M,
    PALM_ABOVE_PAD_M,
    PALM_ACROSS_M,
    PALM_ALONG_M,
    STROKE_M,
    GripperConfig,
)


@dataclasses.dataclass
class Observation:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 where the sensor has no reading
    seg: np.ndarray  # (H, W) int32 body id per pixel (-1: nothing); only ``analytic`` uses it
    camera: CameraModel
    objects: list[int]  # body ids of the objects still on the table


@dataclasses.dataclass
class Proposal:
    grasp: RobotGrasp  # world frame: position = surface point (3,) m, yaw rad, opening_m m
    center: tuple[float, float]  # (row, col) in the image
    angle: float  # rad, anti-clockwise from the image's horizontal
    length_px: float  # opening in image pixels
    corners: np.ndarray  # (4, 2) (row, col): the rectangle to draw
    info: dict = dataclasses.field(default_factory=dict)  # policy-specific, kept per attempt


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


def _first_reachable(grasps: PixelGrasps, depth, camera) -> Proposal | None:
    """The best grasp that has valid depth around its centre, in metres; None if none has."""
    for i in range(len(grasps)):
        one = PixelGrasps(
            center=grasps.center[i : i + 1],
            angle=grasps.angle[i : i + 1],
            length=grasps.length[i : i + 1],
            width=grasps.width[i : i + 1],
            quality=grasps.quality[i : i + 1],
            corners=grasps.corners[i : i + 1],
            maps={},
        )
        try:
            robot = GraspPredictor.to_robot(one, depth, camera)[0]
        except ValueError:  # no valid depth there
            continue
        return Proposal(
            grasp=robot,
            center=(float(one.center[0, 0]), float(one.center[0, 1])),
            angle=float(one.angle[0]),
            length_px=float(one.length[0]),
            corners=np.asarray(one.corners[0], np.float64),
        )
    return None


class Policy:
    name = "policy"

    def propose(self, obs: Observation, rng: np.random.Generator) -> Proposal | None:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"policy": self.name}


class RandomPolicy(Policy):
    name = "random"

    def propose(self, obs, rng):
        h, w = obs.depth.shape
        s = min(h, w)
        r = (h - s) // 2 + rng.uniform(0, s - 1)
        c = (w - s) // 2 + rng.uniform(0, s - 1)
        angle = rng.uniform(-math.pi / 2, math.pi / 2)
        z = float(np.median(obs.depth[obs.depth > 0])) if (obs.depth > 0).any() else 1.0
        length = STROKE_M * obs.camera.fx / z  # the whole stroke, in pixels at that depth
        return _first_reachable(pixel_grasp((r, c), angle, length), obs.depth, obs.camera)


class AnalyticPolicy(Policy):
    """Centroid and narrow axis of the highest object's mask (see the module docstring).

    In clutter the first candidate can put a finger or the palm on a neighbour, so the
    candidates (the centroid and points along the long axis, the narrow axis and directions
    turned from it) are checked against the depth image: the ground under both fingers
    must be below their tips and the ground under the palm below its underside, with the
    hand's dimensions from ``hmt_jax.sim.gripper``. The first free candidate of the highest
    object that has one is proposed, else the least obstructed candidate.
    """

    name = "analytic"
    min_pixels = 20
    offsets = (0.0, 0.15, -0.15, 0.3, -0.3)  # along the long axis, fractions of its extent
    turns = (0.0, math.pi / 6, -math.pi / 6, math.pi / 3, -math.pi / 3, math.pi / 2)
    sample_m = 0.003  # spacing of the points checked under the fingers and the palm

    def __init__(self, gripper: GripperConfig | None = None):
        self.gripper = gripper or GripperConfig()

    def propose(self, obs, rng):
        depth, seg = obs.depth, obs.seg
        candidates = []
        for body in obs.objects:
            mask = (seg == body) & (depth > 0)
            if mask.sum() >= self.min_pixels:
                candidates.append((float(np.percentile(depth[mask], 5)), body, mask))
        height = height_map(depth, obs.camera)
        best = None
        for _, _, mask in sorted(candidates, key=lambda t: t[:2]):
            # The object's width is measured over the fingers' width (across the opening).
            band = FINGER_ACROSS_M / 2 * obs.camera.fx / float(np.median(depth[mask]))
            for g in self.grasps_on(mask, band):
                prop = _first_reachable(pixel_grasp(*g), depth, obs.camera)
                if prop is None or prop.grasp.opening_m > STROKE_M - 0.01:
                    continue  # no depth there, or too wide for the gripper
                excess = self.obstruction(prop.grasp, height, obs.camera)
                prop.info["obstruction_m"] = excess
                if excess <= 0:
                    return prop
                if best is None or excess < best[0]:
                    best = (excess, prop)
        return best[1] if best else None

    def grasps_on(self, mask: np.ndarray, band_px: float):
        """mask (H, W) bool -> candidate (center (row, col), angle rad, length px), the
        centroid across the narrow axis first; the length is the mask's extent in a strip
        2 ``band_px`` wide."""
        pts = np.argwhere(mask).astype(np.float64)  # (N, 2) row, col
        centroid = pts.mean(axis=0)
        _, evecs = np.linalg.eigh(np.cov(pts.T) + 1e-9 * np.eye(2))
        minor, major = evecs[:, 0], evecs[:, 1]  # (d_row, d_col), eigh sorts ascending
        along = (pts - centroid) @ major
        extent = along.max() - along.min()
        for off in self.offsets:
            target = centroid + major * off * extent
            # The mask pixel nearest the point (a curved object's centroid can miss it).
            p0 = pts[np.argmin(((pts - target) ** 2).sum(axis=1))]
            rel = pts - p0
            for turn in self.turns:
                c, s = math.cos(turn), math.sin(turn)
                u = np.array([c * minor[0] - s * minor[1], s * minor[0] + c * minor[1]])
                v = np.array([-u[1], u[0]])
                strip = np.sort((rel @ u)[np.abs(rel @ v) <= band_px])
                # The contiguous run of the strip through p0 (a concave mask can cross it
                # twice).
                zero = int(np.argmin(np.abs(strip)))
                lo = hi = zero
                while lo > 0 and strip[lo] - strip[lo - 1] <= 1.5:
                    lo -= 1
                while hi < len(strip) - 1 and strip[hi + 1] - strip[hi] <= 1.5:
                    hi += 1
                a, b = strip[lo], strip[hi]
                center = p0 + u * (a + b) / 2
                angle = math.atan2(-u[0], u[1])  # image rows point down
                angle = (angle + math.pi / 2) % math.pi - math.pi / 2
                yield (float(center[0]), float(center[1])), angle, float(b - a + 1.0)

    def obstruction(self, g: RobotGrasp, height: np.ndarray, camera: CameraModel) -> float:
        """How far (m) the scene rises above the fingertips or the palm at grasp ``g``;
        <= 0: the hand reaches its grasp depth without touching anything."""
        cfg = self.gripper
        pad_z = max(float(g.position[2]) - cfg.finger_depth_m, cfg.floor_m)
        opening = min(g.opening_m + cfg.margin_m, STROKE_M)
        u = np.array([math.cos(g.yaw), math.sin(g.yaw)])  # closing direction, world
        v = np.array([-u[1], u[0]])
        finger_at = opening / 2 + FINGER_OUT_M / 2
        boxes = [
            (s * finger_at, FINGER_OUT_M, FINGER_ACROSS_M, pad_z - FINGER_BELOW_PAD_M)
            for s in (1.0, -1.0)
        ]
        boxes.append((0.0, PALM_ALONG_M, PALM_ACROSS_M, pad_z + PALM_ABOVE_PAD_M))
        worst = -np.inf
        for offset, size_u, size_v, limit in boxes:
            # 3 mm beyond each side: what the hand would brush past on the way down.
            a = np.arange(-size_u / 2 - 0.003, size_u / 2 + 0.003 + 1e-9, self.sample_m)
            b = np.arange(-size_v / 2, size_v / 2 + 1e-9, self.sample_m)
            aa, bb = np.meshgrid(a + offset, b, indexing="ij")
            xy = g.position[:2] + aa.reshape(-1, 1) * u + bb.reshape(-1, 1) * v
            xyz = np.concatenate([xy, np.full((len(xy), 1), limit)], axis=1)
            rows, cols = world_to_pixel(xyz, camera)
            h, w = height.shape
            r, c = np.round(rows).astype(int), np.round(cols).astype(int)
            inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            below = height[r[inside], c[inside]]
            below = below[np.isfinite(below)]
            if below.size:
                worst = max(worst, float(below.max()) - limit)
        return worst


def height_map(depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Depth (H, W) metres -> the world z (H, W) of every pixel's surface point (NaN where
    there is no depth)."""
    h, w = depth.shape
    rows, cols = np.mgrid[0:h, 0:w]
    z = np.where(depth > 0, depth, np.nan).astype(np.float64)
    p_cam = np.stack([(cols - camera.cx) * z / camera.fx, (rows - camera.cy) * z / camera.fy, z])
    T = np.asarray(camera.cam_to_base, np.float64)
    return np.tensordot(T[2, :3], p_cam, axes=1) + T[2, 3]


def world_to_pixel(xyz: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) metres -> their (rows, cols) (N,) in the image."""
    T = np.asarray(camera.cam_to_base, np.float64)
    p_cam = (np.asarray(xyz, np.float64) - T[:3, 3]) @ T[:3, :3]  # R^T (p - t), row-wise
    z = p_cam[:, 2]
    return camera.cy + camera.fy * p_cam[:, 1] / z, camera.cx + camera.fx * p_cam[:, 0] / z


class NetworkPolicy(Policy):
    """A ``GraspPredictor``: its best grasp with valid depth, in metres via the camera."""

    def __init__(self, predictor: GraspPredictor, name: str, source: str, warm_up: bool = True):
        import time

        self.predictor = predictor
        self.name = name
        self.source = source
        self.warmup_s = None
        if warm_up:  # compile now, so that per-attempt latencies are the network's
            t = time.perf_counter()
            s = predictor.size
            predictor.predict(rgb=np.zeros((s, s, 3), np.uint8), depth=np.ones((s, s), np.float32))
            self.warmup_s = time.perf_counter() - t

    def propose(self, obs, rng):
        grasps = self.predictor.predict(rgb=obs.rgb, depth=obs.depth)
        return _first_reachable(grasps, obs.depth, obs.camera)

    def describe(self) -> dict:
        meta = self.predictor.meta
        return {
            "policy": self.name,
            "source": self.source,
            "warmup_s": self.warmup_s,
            **{k: meta.get(k) for k in ("model", "preset", "modality", "image_size")},
        }


def policy_name(spec: str) -> str:
    """Short name for tables and folders: ``random``, ``analytic`` or the file/folder's
    (a run's ``best`` checkpoint is named by its run folder)."""
    if spec in ("random", "analytic"):
        return spec
    path = Path(spec.rstrip("/"))
    if path.suffix in (".hmt", ".onnx", ".npz"):
        return path.stem
    return path.parent.name if path.name == "best" else path.name


def make_policy(spec: str, num_grasps: int = 1, gripper: GripperConfig | None = None) -> Policy:
    """``--policy``: ``random``, ``analytic``, a run folder, a checkpoint folder, a ``.hmt``
    or ``.onnx`` export, or a GR-ConvNet ``.npz`` weights file (see the module docstring);
    ``gripper``: the hand the analytic policy plans for."""
    if spec == "random":
        return RandomPolicy()
    if spec == "analytic":
        return AnalyticPolicy(gripper)
    path = Path(spec).expanduser()
    if not path.exists():
        raise FileNotFoundError(
            f"--policy {spec}: no such file or folder (or use 'random' / 'analytic')"
        )
    name = policy_name(spec)
    if path.suffix == ".hmt":
        return NetworkPolicy(GraspPredictor.from_export(path), name, spec)
    if path.suffix == ".onnx":
        return NetworkPolicy(GraspPredictor.from_onnx(path), name, spec)
    if path.suffix == ".npz":
        if not hasattr(GraspPredictor, "from_weights"):
            raise ValueError(
                f"--policy {spec}: GR-ConvNet weights need GraspPredictor.from_weights, which "
                "this version of hmt_jax.predict does not have (the weights import is not "
                "available)"
            )
        # The network was trained on openings clip(px, 0, 112) / 112 (../shared/models
        # README): 112 turns its width map back into true pixels, what a gripper needs.
        predictor = GraspPredictor.from_weights(
            path, model="grconvnet", width_scale=112.0, num_grasps=num_grasps
        )
        return NetworkPolicy(predictor, name, spec)
    if path.is_dir():
        from hmt_jax.evaluate_lib import _fold_checkpoints

        checkpoint = _fold_checkpoints(path)[0][1]
        return NetworkPolicy(GraspPredictor.from_checkpoint(checkpoint, num_grasps), name, spec)
    raise ValueError(
        f"--policy {spec}: not a run or checkpoint folder, .hmt, .onnx or .npz weights file"
    )
