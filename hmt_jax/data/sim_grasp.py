"""Physics-labelled grasp scenes: every stored rectangle was tried with the simulated gripper.

The scenes, camera and gripper are the PyBullet benchmark's (``hmt_jax.sim``): a scene of
``scenes.build_scene`` is settled, rendered by ``camera.render`` (the benchmark camera's
centred 480 x 480 square, what ``GraspPredictor`` crops from its 640 x 480 frame), and the
hand of ``gripper.Gripper`` is loaded and parked. The physics state is then saved
(``pybullet.saveState``) and every grasp candidate is executed from that state
(``restoreState``): each trial starts from the same settled scene, as if rebuilt.

**Candidates** (Jacquard-style, Depierre et al. 2018), per visible object: ``positions``
seed pixels drawn on its segmentation mask, ``angles`` directions through each (evenly
spaced, random offset); along each line the contiguous run of the mask through the seed
gives a pair of contact points. The pair is antipodal if the mask's outward normal at
both ends lies within ``FRICTION_CONE_DEG`` of the line; the grasp centre is the pair's
midpoint, its opening the run's length times each of ``openings`` (plus 4 px), its jaw size
one of ``JAW_SIZES_M`` (the rectangle's width: the simulated fingers are 21 mm across
whatever it says). A candidate is skipped, and counted by reason (``SKIP_REASONS``), if it
is not antipodal, wider than the gripper's stroke allows, has a jaw end outside the image
or on the object itself, has no depth, or exceeds the scene's ``max_trials`` budget
(candidates are shuffled first, so the budget takes a uniform sample).

**Trials.** The candidate goes through ``GraspPredictor.to_robot`` (the benchmark
policies' path from pixels to metres) and ``Gripper.execute``; only the candidate's
object counts as graspable, so lifting a neighbour is not a success. Successes become
``grasps``, failures ``negatives`` with their cause (``gripper.CAUSES``).

**Objects.** Training configs draw from the benchmark's ``pybullet-train`` objects (the
``pybullet`` test ids never appear: ``check_no_test_objects``) or from a folder of
``<name>/model.urdf`` objects. Clutter scenes draw their objects from one of several
disjoint pools (scene ``i``: pool ``i % pools``), so that the pool index is an object id
for object-wise splits; an isolated scene's id is its object's.

Scene ``index`` of a config is a pure function of ``(config, seed, index)`` and the object
set: ``generate_scene`` computes the same example in any process.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
import zlib
from pathlib import Path

import numpy as np

from hmt_jax.data import raw
from hmt_jax.deploy.planning import height_map

# The benchmark camera's centred square: same focal length and pose as its 640 x 480 frame.
IMAGE_SIZE = 480
JAW_SIZES_M = (0.01, 0.02, 0.03, 0.04)
# The objects and fingers have friction 1.0: a cone of atan(1.0) = 45 degrees.
FRICTION_CONE_DEG = 45.0
MIN_OBJECT_PIXELS = 40
EXTRA_OPENING_PX = 4.0
SKIP_REASONS = (
    "not antipodal",
    "wider than the stroke",
    "jaw outside the image",
    "jaw end on the object",
    "no depth",
    "over the trial budget",
)
# Per object, not per candidate: objects in a scene that got no candidate at all.
OBJECT_SKIPS = ("too few visible pixels",)
# Random streams of a scene (stream 0 is scenes.build_scene's layout).
CANDIDATE_STREAM = 11


@dataclasses.dataclass(frozen=True)
class GenConfig:
    """What one builder config generates."""

    name: str
    scenario: str  # hmt_jax.sim.scenes.SCENARIOS: isolated, light, moderate, heavy
    num_scenes: int
    positions: int  # seed pixels per object
    angles: int  # directions per seed pixel
    openings: tuple[float, ...]  # opening = contact width x factor + 4 px, one trial each
    max_trials: int  # per scene
    num_objects: int | None = None  # objects per scene (None: the scenario's)
    seed: int = 0
    depth_noise: bool = False
    base: str | None = None  # "light" for "light-8": the scenes are that config's first ones
    # "physics": every candidate tried by the simulated hand (the docstring); "geometric":
    # no trial, a candidate is kept where the planner's fit and clearance check pass
    # (``geometric_labels``).
    labels: str = "physics"
    # Frames per built scene: frame k is the scene after k objects were taken away one by
    # one (as a clearing would), each settled; scene index = build * frames + k.
    frames: int = 1
    # Builds cycle through these scenarios (empty: ``scenario`` only).
    scenarios: tuple[str, ...] = ()

    @property
    def family(self) -> str:
        return self.base or self.name

    def seed_key(self) -> int:
        """The scene seed handed to ``build_scene``: keyed by config family and seed."""
        return zlib.crc32(f"sim_grasp/{self.family}/{self.seed}".encode())

    def per_scene(self) -> int:
        from hmt_jax.sim.scenes import SCENARIOS

        return self.num_objects or SCENARIOS[self.scenario]

    def build_of(self, index: int) -> tuple[int, int, str]:
        """Scene ``index`` -> (its build, its frame in the build, the build's scenario)."""
        build, frame = divmod(index, self.frames)
        scenario = self.scenarios[build % len(self.scenarios)] if self.scenarios else self.scenario
        return build, frame, scenario


CONFIGS = {
    "isolated": GenConfig("isolated", "isolated", 1800, positions=5, angles=6,
                          openings=(1.2, 1.6), max_trials=48),
    "light": GenConfig("light", "light", 1000, positions=3, angles=4, openings=(1.2, 1.6),
                       max_trials=60),
    "moderate": GenConfig("moderate", "moderate", 500, positions=2, angles=4,
                          openings=(1.2, 1.6), max_trials=80),
    "heavy": GenConfig("heavy", "heavy", 300, positions=2, angles=3, openings=(1.2, 1.6),
                       max_trials=100),
    # Tests and quick checks: 3 scenes of 2 objects, a handful of trials each.
    "smoke": GenConfig("smoke", "light", 3, positions=2, angles=3, openings=(1.3,),
                       max_trials=8, num_objects=2),
    # Geometric labels on cleared clutter (the planner's rule, no trials): light, packed and
    # pile builds (the cheap ones to settle), 5 frames each as objects are taken away.
    "geometric": GenConfig("geometric", "light", 2000, positions=0, angles=0, openings=(),
                           max_trials=0, labels="geometric", frames=5,
                           scenarios=("light", "packed", "pile")),
    "geometric_smoke": GenConfig("geometric_smoke", "light", 4, positions=0, angles=0,
                                 openings=(), max_trials=0, labels="geometric", frames=2,
                                 num_objects=3, scenarios=("light", "packed")),
}  # fmt: skip
# Why a geometric candidate was not kept (``geometric_labels``).
GEOMETRIC_SKIPS = ("no depth", "nothing fits", "fit left the object", "hand obstructed",
                   "duplicate")  # fmt: skip


def config_for(name: str) -> GenConfig:
    """A config by name; ``<config>-<N>`` is the first N scenes of ``<config>``."""
    if name in CONFIGS:
        return CONFIGS[name]
    m = re.fullmatch(r"([a-z]+)-(\d+)", name)
    if m and m.group(1) in CONFIGS and int(m.group(2)) >= 1:
        base = CONFIGS[m.group(1)]
        return dataclasses.replace(base, name=name, num_scenes=int(m.group(2)), base=base.name)
    raise ValueError(
        f"sim_grasp config {name!r}: choose from {tuple(CONFIGS)} or <config>-<N> (its first "
        "N scenes)"
    )


# --------------------------------------------------------------------------- objects


def train_objects(objects_dir: str | Path | None = None):
    """The objects training scenes draw from: ``pybullet-train``, or a manual folder.

    Raises FileNotFoundError / ValueError naming a bad folder."""
    from hmt_jax.sim.scenes import object_set

    if objects_dir is None:
        specs = object_set("pybullet-train")
    else:
        try:
            specs = object_set(objects_dir=objects_dir)
        except (FileNotFoundError, ValueError) as e:
            msg = str(e).replace("--objects-dir", "manual dir")
            raise type(e)(f"sim_grasp: {msg}") from None
    check_no_test_objects(specs)
    return specs


def check_no_test_objects(specs) -> None:
    """AssertionError if an object of the benchmark's ``pybullet`` test set is among ``specs``."""
    from hmt_jax.sim.scenes import object_set

    test = object_set("pybullet")
    names = {s.name for s in test}
    paths = {str(Path(s.urdf).resolve()) for s in test}
    bad = [s.name for s in specs if s.name in names or str(Path(s.urdf).resolve()) in paths]
    if bad:
        raise AssertionError(f"benchmark test objects in a training object set: {bad[:10]}")


def object_number(spec, position: int) -> int:
    """An object's id: the ``random_urdfs`` number, else its position in the sorted folder."""
    m = re.fullmatch(r"random_(\d+)", spec.name)
    return int(m.group(1)) if m else position


def objects_digest(specs) -> str:
    """Short hash of an object set (names and files): keys the resumable work folder."""
    h = hashlib.sha256("\n".join(f"{s.name}={s.urdf}" for s in specs).encode())
    return h.hexdigest()[:10]


def pools(specs, cfg: GenConfig) -> list[list[int]]:
    """Disjoint pools of object positions for the clutter scenes (one per object group);
    isolated: one pool per object."""
    n = len(specs)
    if cfg.scenario == "isolated":
        return [[i] for i in range(n)]
    k = cfg.per_scene()
    count = n // (4 * k)
    if count < 2:
        count = 2 if n >= 2 * k else 1
    return [list(range(j, n, count)) for j in range(count)]


def scene_group(specs, cfg: GenConfig, index: int) -> int:
    """Scene ``index``'s object id for splits: its object (isolated) or its build's pool."""
    return cfg.build_of(index)[0] % len(pools(specs, cfg))


# --------------------------------------------------------------------------- candidates


@dataclasses.dataclass
class Candidate:
    obj: int  # scene object index (mask value - 1)
    center: tuple[float, float]  # (row, col)
    angle: float  # rad, the rectangles' convention
    length: float  # opening, px
    width: float  # jaw size, px


def _run(mask: np.ndarray, p0: np.ndarray, u: np.ndarray, step: float = 0.5) -> tuple:
    """-> (t_lo, t_hi): the contiguous run of ``mask`` along p0 + t u, t in px."""
    h, w = mask.shape

    def inside(t):
        r, c = np.round(p0 + t * u).astype(int)
        return 0 <= r < h and 0 <= c < w and mask[r, c]

    lo = hi = 0.0
    while inside(hi + step):
        hi += step
    while inside(lo - step):
        lo -= step
    return lo, hi


def _normal(grad_r, grad_c, p) -> np.ndarray:
    """The mask's outward normal (unit, (row, col)) at pixel ``p`` (zero if flat there)."""
    h, w = grad_r.shape
    r, c = (int(min(max(round(v), 0), s - 1)) for v, s in zip(p, (h, w), strict=True))
    n = -np.array([grad_r[r, c], grad_c[r, c]])
    norm = np.linalg.norm(n)
    return n / norm if norm > 1e-6 else np.zeros(2)


def sample_candidates(labels: np.ndarray, k: int, cfg: GenConfig, rng, px_per_m: float):
    """Candidates on object ``k`` (``labels == k + 1``) -> (candidates, skip counts)."""
    import cv2

    mask = labels == k + 1
    pts = np.argwhere(mask)
    skips = dict.fromkeys(SKIP_REASONS, 0)
    if len(pts) < MIN_OBJECT_PIXELS:
        return None, skips
    blur = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.5)
    grad_r, grad_c = np.gradient(blur)
    cos_cone = math.cos(math.radians(FRICTION_CONE_DEG))
    out = []
    h, w = mask.shape
    for _ in range(cfg.positions):
        p0 = pts[rng.integers(len(pts))].astype(np.float64)
        offset = rng.uniform(0, math.pi / cfg.angles)
        for j in range(cfg.angles):
            angle = -math.pi / 2 + offset + j * math.pi / cfg.angles
            u = np.array([-math.sin(angle), math.cos(angle)])  # (d_row, d_col); rows point down
            lo, hi = _run(mask, p0, u)
            a, b = p0 + lo * u, p0 + hi * u
            n_a, n_b = _normal(grad_r, grad_c, a - 0.5 * u), _normal(grad_r, grad_c, b + 0.5 * u)
            if n_a @ -u < cos_cone or n_b @ u < cos_cone:
                skips["not antipodal"] += len(cfg.openings)
                continue
            center = p0 + u * (lo + hi) / 2
            contact = hi - lo + 1.0
            for f in cfg.openings:
                length = contact * f + EXTRA_OPENING_PX
                ends = [center + s * u * length / 2 for s in (-1, 1)]
                if any(not (0 <= e[0] <= h - 1 and 0 <= e[1] <= w - 1) for e in ends):
                    skips["jaw outside the image"] += 1
                    continue
                if any(mask[int(round(e[0])), int(round(e[1]))] for e in ends):
                    skips["jaw end on the object"] += 1
                    continue
                jaw = float(rng.choice(JAW_SIZES_M)) * px_per_m
                out.append(Candidate(k, (float(center[0]), float(center[1])), angle, length, jaw))
    return out, skips


# --------------------------------------------------------------------------- one scene


def p_remove(client: int, body: int) -> None:
    import pybullet as p

    p.removeBody(body, physicsClientId=client)


class SceneWorker:
    """One physics client and the gripper: generates scenes of one config and object set."""

    def __init__(self, cfg: GenConfig, objects_dir: str | Path | None = None):
        import pybullet as p

        from hmt_jax.sim.camera import CameraConfig
        from hmt_jax.sim.gripper import Gripper

        self.cfg = cfg
        self.specs = train_objects(objects_dir)
        self.pools = pools(self.specs, cfg)
        self.numbers = [object_number(s, i) for i, s in enumerate(self.specs)]
        self.camera = CameraConfig(width=IMAGE_SIZE, height=IMAGE_SIZE, noise=cfg.depth_noise)
        self.client = p.connect(p.DIRECT)
        self.gripper = Gripper(self.client)

    def close(self) -> None:
        import pybullet as p

        p.disconnect(physicsClientId=self.client)

    def build(self, index: int):
        """Builds, settles, renders scene ``index`` and (physics labels) loads the hand ->
        (state, frame, bodies in scene-object order, their set positions).

        Frame k of a build is the settled scene after k objects were taken away (a random
        one each time, from the build's own stream); consecutive frames of one build reuse
        it, any other index rebuilds and replays the removals (the same scene either way)."""
        from hmt_jax.sim.camera import render
        from hmt_jax.sim.scenes import build_scene, remove_lost, scene_rng, settle

        cfg, c = self.cfg, self.client
        build, k, scenario = cfg.build_of(index)
        pool = self.pools[build % len(self.pools)]
        seed = cfg.seed_key()
        cached = getattr(self, "_built", None)
        if cached is None or cached[0] != build or cached[1] > k:
            objects = [self.specs[i] for i in pool]
            # The isolated scenario picks objects[index % len]: give it the scene's own object.
            state = build_scene(c, scenario, objects, seed, build, cfg.num_objects)
            cached = self._built = [build, 0, state, scene_rng(scenario, seed, build, 12)]
        state, removal = cached[2], cached[3]
        while cached[1] < k:
            if state.bodies:
                body = sorted(state.bodies)[int(removal.integers(len(state.bodies)))]
                state.bodies.pop(body)
                p_remove(c, body)
                if state.bodies:
                    settle(c, state.bodies, max_s=1.0, min_s=0.1)
                remove_lost(c, state)
            cached[1] += 1
        if cfg.labels == "physics":
            self.gripper.load()
            self.gripper.park()
        frame = render(c, self.camera, scene_rng(scenario, seed, index, 1))
        by_name = {self.specs[i].name: i for i in pool}
        bodies = sorted(state.bodies)
        return state, frame, bodies, [by_name[state.bodies[b]] for b in bodies]

    def try_grasp(self, world, body: int):
        return self.gripper.execute(world.position, world.yaw, world.opening_m, [body])

    def generate(self, index: int) -> dict:
        """Scene ``index`` -> {"example": TFDS example (encoded), "counts": {...}}."""
        state, frame, bodies, positions = self.build(index)
        counts = {
            "objects_placed": len(bodies),
            "objects_failed_to_load": len(state.skipped),
            "objects_lost": len(state.lost),
            "objects_too_few_visible_pixels": 0,
        }
        labels = np.zeros(frame.seg.shape, np.uint8)
        for k, b in enumerate(bodies):
            labels[frame.seg == b] = k + 1
        if self.cfg.labels == "geometric":
            pos, neg = self._geometric_labels(frame, labels, counts)
        else:
            pos, neg = self._physics_labels(index, frame, labels, bodies, counts)
        example = self._example(index, frame, labels, pos, neg, positions)
        return {"index": index, "example": example, "counts": counts}

    def _physics_labels(self, index, frame, labels, bodies, counts) -> tuple[list, list]:
        """Every sampled candidate executed from the saved scene -> (successes, failures)."""
        import pybullet as p

        from hmt_jax.deploy.planning import pixel_grasp
        from hmt_jax.deploy.predictor import GraspPredictor
        from hmt_jax.sim.gripper import CAUSES, STROKE_M
        from hmt_jax.sim.scenes import scene_rng

        cfg, c = self.cfg, self.client
        counts.update(candidates=0, trials=0, successes=0)
        counts.update({f"failed_{cause}": 0 for cause in CAUSES if cause != "no grasp"})
        counts.update({f"skipped_{r}": 0 for r in SKIP_REASONS})
        cam_model = self.camera.camera_model()
        px_per_m = 1.0 / self.camera.metres_per_px
        rng = scene_rng(cfg.scenario, cfg.seed_key(), index, CANDIDATE_STREAM)
        candidates = []
        for k in range(len(bodies)):
            cands, skips = sample_candidates(labels, k, cfg, rng, px_per_m)
            if cands is None:
                counts["objects_too_few_visible_pixels"] += 1
                continue
            counts["candidates"] += len(cands) + sum(skips.values())
            for r, n in skips.items():
                counts[f"skipped_{r}"] += n
            candidates.extend(cands)
        order = rng.permutation(len(candidates))
        candidates = [candidates[i] for i in order]
        state_id = p.saveState(physicsClientId=c)
        pos, neg = [], []
        for cand in candidates:
            if counts["trials"] >= cfg.max_trials:
                counts["skipped_over the trial budget"] += 1
                continue
            g = pixel_grasp(cand.center, cand.angle, cand.length, cand.width)
            try:
                world = GraspPredictor.to_robot(g, frame.depth, cam_model)[0]
            except ValueError:
                counts["skipped_no depth"] += 1
                continue
            if world.opening_m + self.gripper.config.margin_m > STROKE_M:
                counts["skipped_wider than the stroke"] += 1
                continue
            counts["trials"] += 1
            p.restoreState(state_id, physicsClientId=c)
            out = self.try_grasp(world, bodies[cand.obj])
            row = (
                np.asarray(g.corners[0], np.float32),
                cand.obj,
                np.array([*world.position, world.yaw, world.opening_m], np.float32),
            )
            if out.success:
                pos.append(row)
            else:
                neg.append((*row, CAUSES.index(out.cause)))
                counts[f"failed_{out.cause}"] += 1
        p.removeState(state_id, physicsClientId=c)
        counts["successes"] = len(pos)
        return pos, neg

    def _geometric_labels(self, frame, labels, counts) -> tuple[list, list]:
        """The analytic policy's candidates on every visible object, kept where the planner's
        fit stays on the object and the hand clears the scene -> (labels, []).

        Each kept rectangle is the fitted grasp: centred on the object, opened to its extent
        between the fingers (the executor adds the margin), jaws 2 cm."""
        from hmt_jax.deploy.planning import fit_grasp, obstruction, pixel_grasp
        from hmt_jax.deploy.predictor import GraspPredictor
        from hmt_jax.sim.gripper import FINGER_ACROSS_M, hand_geometry
        from hmt_jax.sim.policies import AnalyticPolicy

        counts.update(candidates=0, labels=0)
        counts.update({f"skipped_{r}": 0 for r in GEOMETRIC_SKIPS})
        cam = self.camera.camera_model()
        hand = hand_geometry(self.gripper.config)
        height = height_map(frame.depth, cam)
        analytic = AnalyticPolicy()
        pos = []
        for k in range(int(labels.max())):
            mask = (labels == k + 1) & (frame.depth > 0)
            if mask.sum() < MIN_OBJECT_PIXELS:
                counts["objects_too_few_visible_pixels"] += 1
                continue
            band = FINGER_ACROSS_M / 2 * cam.fx / float(np.median(frame.depth[mask]))
            kept: list = []
            for center, angle, length in analytic.grasps_on(mask, band):
                counts["candidates"] += 1
                try:
                    g = GraspPredictor.to_robot(pixel_grasp(center, angle, length), frame.depth,
                                                cam)[0]  # fmt: skip
                except ValueError:
                    counts["skipped_no depth"] += 1
                    continue
                fitted = fit_grasp(g, height, cam, hand)
                reason = None
                if fitted is None:
                    reason = "nothing fits"
                else:
                    r, c = (int(round(v)) for v in fitted.pixel)
                    if not (0 <= r < mask.shape[0] and 0 <= c < mask.shape[1]) or not mask[r, c]:
                        reason = "fit left the object"
                    elif obstruction(fitted, height, cam, hand) > 0:
                        reason = "hand obstructed"
                    elif any(_near(fitted, other) for other in kept):
                        reason = "duplicate"
                if reason:
                    counts[f"skipped_{reason}"] += 1
                    continue
                kept.append(fitted)
                length_px = fitted.opening_m * cam.fx / fitted.depth_m
                jaw_px = 0.02 * cam.fx / fitted.depth_m
                rect = pixel_grasp(fitted.pixel, angle, length_px, jaw_px).corners[0]
                pos.append((np.asarray(rect, np.float32), k, np.array(
                    [*fitted.position, fitted.yaw, fitted.opening_m], np.float32)))  # fmt: skip
        counts["labels"] = len(pos)
        return pos, []

    def _example(self, index, frame, labels, pos, neg, positions) -> dict:
        cfg = self.cfg
        depth, valid = raw.prepare_depth(frame.depth, f"{cfg.name} scene {index}")

        def stack(rows, j, shape, dtype):
            return np.stack([r[j] for r in rows]).astype(dtype) if rows else np.zeros(shape, dtype)

        return {
            "image_id": f"{cfg.family}_{index:05d}",
            "scene_index": index,
            "object_id": scene_group(self.specs, cfg, index),
            "rgb": raw.encode_png(frame.rgb),
            "depth": depth,
            "depth_valid": valid,
            "mask": raw.encode_png(labels[..., None]),
            "grasps": stack(pos, 0, (0, 4, 2), np.float32),
            "grasp_object": stack(pos, 1, (0,), np.int32),
            "grasp_world": stack(pos, 2, (0, 5), np.float32),
            "negatives": stack(neg, 0, (0, 4, 2), np.float32),
            "negative_object": stack(neg, 1, (0,), np.int32),
            "negative_world": stack(neg, 2, (0, 5), np.float32),
            "negative_cause": stack(neg, 3, (0,), np.int32),
            "object_name": [self.specs[i].name for i in positions],
            "object_number": np.array([self.numbers[i] for i in positions], np.int32),
        }


def _near(a, b, within_m: float = 0.01, within_rad: float = math.radians(10)) -> bool:
    """Two fitted grasps this close (centre and yaw) label the same grasp."""
    d_yaw = abs((a.yaw - b.yaw + math.pi / 2) % math.pi - math.pi / 2)
    return float(np.linalg.norm(a.position[:2] - b.position[:2])) < within_m and d_yaw < within_rad
