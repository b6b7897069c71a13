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
import functools
import math
from pathlib import Path

import numpy as np

from hmt_jax.deploy.planning import (
    ANTIPODAL_DEG,
    GraspPlanner,
    height_map,
    obstruction,
    pixel_grasp,
)
from hmt_jax.deploy.predictor import CameraModel, GraspPredictor, PixelGrasps, RobotGrasp
from hmt_jax.sim.gripper import FINGER_ACROSS_M, STROKE_M, GripperConfig, hand_geometry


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

    def reset(self) -> None:
        """A new scene begins."""

    def outcome(self, proposal: Proposal, success: bool) -> None:
        """What ``proposal`` did when executed (the runner calls this after each attempt)."""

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
        return obstruction(g, height, camera, hand_geometry(self.gripper), sample_m=self.sample_m)


PLANNERS = ("antipodal", "clearance", "middle", "top1")


class NetworkPolicy(Policy):
    """A ``GraspPredictor`` and how its grasps become one to execute (``planner``):

    * ``antipodal`` (the default): ``deploy.planning.GraspPlanner`` as it comes: the quality
      map's peaks in the network's order, each fitted to the depth between the fingers and
      checked for the fingers' and the palm's clearance and for the faces the pads close on
      (within ``ANTIPODAL_DEG`` of parallel to them, not across a box's corner), a grasp that
      failed on the unchanged scene not proposed again; the first that passes is executed.
    * ``clearance``: the same without the faces' check (``max_face_deg=None``), the default
      until the faces' check measured better on training objects (docs/sim.md).
    * ``middle``: ``clearance`` with each grasp first moved to the middle of a long object
      along it (``GraspPlanner(middle=True)``), where its weight turns it out of the fingers
      less; measured no better than ``clearance`` on training objects (docs/sim.md), so not
      the default.
    * ``top1``: the network's best grasp with valid depth, as it is (the image protocol's
      top-1: what the network alone does).
    """

    def __init__(
        self,
        predictor: GraspPredictor,
        name: str,
        source: str,
        warm_up: bool = True,
        planner: str = "antipodal",
        gripper: GripperConfig | None = None,
    ):
        import time

        if planner not in PLANNERS:
            raise ValueError(f"--planner {planner!r}: choose from {PLANNERS}")
        self.predictor = predictor
        self.name = name
        self.source = source
        self.planner_name = planner
        self.planner = GraspPlanner(
            hand_geometry(gripper or GripperConfig()),
            middle=planner == "middle",
            max_face_deg=ANTIPODAL_DEG if planner == "antipodal" else None,
        )
        self.warmup_s = None
        if warm_up:  # compile now, so that per-attempt latencies are the network's
            t = time.perf_counter()
            s = predictor.size
            predictor.predict(rgb=np.zeros((s, s, 3), np.uint8), depth=np.ones((s, s), np.float32))
            self.warmup_s = time.perf_counter() - t

    def propose(self, obs, rng):
        grasps = self.predictor.predict(rgb=obs.rgb, depth=obs.depth)
        if self.planner_name == "top1":
            return _first_reachable(grasps, obs.depth, obs.camera)
        meta = self.predictor.meta
        plan = self.planner.plan(
            grasps,
            obs.depth,
            obs.camera,
            rank=meta.get("rank", "quality"),
            width_scale=float(meta.get("width_scale", 150.0)),
        )
        if plan is None:
            return None
        corners = pixel_grasp(plan.center, plan.angle, plan.length_px).corners[0]
        info = dict(
            obstruction_m=plan.obstruction_m,
            candidate=plan.candidate,
            turn_rad=plan.turn,
            checked=plan.checked,
        )
        return Proposal(plan.grasp, plan.center, plan.angle, plan.length_px, corners, info)

    def reset(self) -> None:
        self.planner.reset()

    def outcome(self, proposal: Proposal, success: bool) -> None:
        if success:
            self.planner.reset()  # the scene changed
        else:
            self.planner.failed(proposal.grasp)

    def describe(self) -> dict:
        meta = self.predictor.meta
        return {
            "policy": self.name,
            "source": self.source,
            "planner": self.planner_name,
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


def make_policy(
    spec: str,
    num_grasps: int = 1,
    gripper: GripperConfig | None = None,
    planner: str = "antipodal",
) -> Policy:
    """``--policy``: ``random``, ``analytic``, a run folder, a checkpoint folder, a ``.hmt``
    or ``.onnx`` export, or a GR-ConvNet ``.npz`` weights file (see the module docstring);
    ``gripper``: the hand the analytic policy and the planner plan for; ``planner``: how a
    network's grasps are chosen (``NetworkPolicy``)."""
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
    net = functools.partial(NetworkPolicy, name=name, source=spec, planner=planner, gripper=gripper)
    if path.suffix == ".hmt":
        return net(GraspPredictor.from_export(path))
    if path.suffix == ".onnx":
        return net(GraspPredictor.from_onnx(path))
    if path.suffix == ".npz":
        if not hasattr(GraspPredictor, "from_weights"):
            raise ValueError(
                f"--policy {spec}: GR-ConvNet weights need GraspPredictor.from_weights, which "
                "this version of hmt_jax.deploy.predictor does not have (the weights import is not "
                "available)"
            )
        # The network was trained on openings clip(px, 0, 112) / 112 (../shared/models
        # README): 112 turns its width map back into true pixels, what a gripper needs.
        predictor = GraspPredictor.from_weights(
            path, model="grconvnet", width_scale=112.0, num_grasps=num_grasps
        )
        return net(predictor)
    if path.is_dir():
        from hmt_jax.evaluate.trained import fold_checkpoints

        checkpoint = fold_checkpoints(path)[0][1]
        return net(GraspPredictor.from_checkpoint(checkpoint, num_grasps))
    raise ValueError(
        f"--policy {spec}: not a run or checkpoint folder, .hmt, .onnx or .npz weights file"
    )
