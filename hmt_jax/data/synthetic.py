"""Procedural tabletop RGB-D grasp scenes: the embedded default dataset (no download).

A scene is a top-down view (orthographic, ``PX_METRES`` per pixel) of a textured table with
``num_objects`` objects placed without overlap: boxes, upright cylinders, lying ellipsoids and
bars of random size, colour, height and orientation. Depth is the camera-to-surface distance
in metres with sensor-like noise (depth-dependent Gaussian, correlated low-frequency error,
1 mm quantisation) and holes (projector shadows beside objects, random blobs, speckle).

Grasps are antipodal rectangles derived from each object's geometry: the opening runs across
the object's narrow axis (every direction through an upright cylinder), at several places
along its long axis, each with several jaw sizes; the opening is the object's local width
plus clearance. A rectangle is kept only if both finger pads land on free table inside the
image (not on this object or a neighbour) and the opening fits a 150 px gripper; the number
dropped is reported per scene.

Everything about scene ``index`` comes from ``np.random.default_rng((seed, index))``, so a
scene is reproducible on its own, independent of the order or process that renders it.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from hmt_jax.config import WIDTH_SCALE
from hmt_jax.grasp.geometry import grasp_to_points

PX_METRES = 0.002  # 224 px ~ 45 cm of table
MAX_OPENING_PX = WIDTH_SCALE  # the width normalisation of the training targets (GR-ConvNet)
SHAPES = ("box", "cylinder", "ellipse", "bar")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """One family of scenes. ``size_px``: range of an object's long side in pixels.

    The clutter-aware options (``clutter``): ``max_objects`` > ``num_objects`` draws each
    scene's count uniformly from that range; ``gap_px`` is the range of the free gap kept
    around each object (0: objects may touch); ``tall`` is the share of boxes and cylinders
    12-26 cm tall (a chips can, a standing cereal box); ``hand_labels`` keeps a grasp only if
    the parallel-jaw hand (``hmt_jax.deploy.planning.HandGeometry``: two 26 x 21 mm fingers outside
    the opening plus its 2 cm margin, reaching 3 cm below the grasped surface, and the
    204 x 63 mm palm 3.9 cm above them) meets nothing on the way down."""

    name: str
    num_objects: int
    num_images: int
    size_px: tuple[float, float]
    image_size: int = 224
    seed: int = 0
    max_objects: int | None = None
    gap_px: tuple[float, float] = (4.0, 4.0)
    tall: float = 0.0
    hand_labels: bool = False


# The paper's real-robot tables: light / moderate / heavy clutter with 5 / 10 / 20 objects.
# Each family has its own seed so that scene i of one is not scene i of another.
CONFIGS = {
    "light": SceneConfig("light", 5, 2000, (40.0, 90.0), seed=1),
    "single": SceneConfig("single", 1, 2000, (60.0, 140.0), seed=0),
    "moderate": SceneConfig("moderate", 10, 2000, (32.0, 70.0), seed=2),
    "heavy": SceneConfig("heavy", 20, 2000, (24.0, 52.0), seed=3),
    # 48 light-clutter scenes: tests and quick end-to-end checks of a pipeline.
    "smoke": SceneConfig("smoke", 5, 48, (40.0, 90.0), seed=4),
    # 1-15 objects that may touch, some tall, labelled where the hand fits (docs/sim.md).
    "clutter": SceneConfig(
        "clutter",
        1,
        2000,
        (30.0, 90.0),
        seed=5,
        max_objects=15,
        gap_px=(0.0, 6.0),
        tall=0.15,
        hand_labels=True,
    ),  # fmt: skip
}


@dataclasses.dataclass
class Scene:
    """One rendered scene; arrays are (H, W[, C]) at ``image_size``."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 where the simulated sensor has a hole
    labels: np.ndarray  # (H, W) uint8: 0 table, k = object k-1
    points: np.ndarray  # (M, 4, 2) float32 grasp corners (row, col)
    grasp_object: np.ndarray  # (M,) int32 index of the object each grasp is on
    object_shape: np.ndarray  # (K,) int32 index into SHAPES
    object_height: np.ndarray  # (K,) float32 metres
    dropped: int  # candidate rectangles rejected (finger collision, outside image, too wide)


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """h in [0, 1), s, v in [0, 1] -> (3,) float32 RGB in [0, 1]."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return np.array(
        [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i], np.float32
    )


def _smooth_noise(rng, shape, cells, sigma=1.0) -> np.ndarray:
    """Low-frequency noise: a (cells x cells) Gaussian grid upsampled bicubically to ``shape``."""
    small = rng.normal(0.0, sigma, (cells, cells)).astype(np.float32)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def sensor_noise(
    rng, z: np.ndarray, occupied: np.ndarray, light_angle: float, px_scale: float = 1.0
) -> np.ndarray:
    """The synthetic set's depth sensor model, applied to a clean depth (H, W) metres.

    Depth-dependent Gaussian noise, a smooth bias, 1 mm quantisation and holes (0): speckle,
    the projector's shadow beside ``occupied`` (H, W) bool pixels on the side away from
    ``light_angle`` (rad, image frame), and a few blobs. ``px_scale`` is the number of pixels
    that span what one pixel of the synthetic scenes (``PX_METRES``) spans, so that shadows
    and blobs keep their size in metres at another resolution.
    """
    h, w = z.shape
    # Structured-light noise grows with the square of the distance; plus a smooth bias.
    z = z + rng.standard_normal(z.shape, dtype=np.float32) * (0.0012 * (z / 0.75) ** 2)
    z = z + _smooth_noise(rng, (h, w), 8, 0.0008)
    z = np.round(z * 1000.0) / 1000.0  # 1 mm steps like a 16-bit mm sensor
    holes = rng.random((h, w), dtype=np.float32) < 0.003
    occ = occupied.astype(np.uint8)
    dx = 4 * px_scale * np.cos(light_angle + np.pi)
    dy = 4 * px_scale * np.sin(light_angle + np.pi)
    moved = cv2.warpAffine(occ, np.float32([[1, 0, dx], [0, 1, dy]]), (w, h)) > 0
    holes |= moved & (occ == 0) & (rng.random((h, w), dtype=np.float32) < 0.7)
    for _ in range(rng.poisson(1.5)):
        cy, cx = rng.uniform(0, (h, w))
        ax = rng.uniform(2, 8, size=2) * px_scale
        blob = np.zeros((h, w), np.uint8)
        axes = (int(ax[0]), int(ax[1]))
        cv2.ellipse(blob, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, 1, -1)
        holes |= blob > 0
    return np.where(holes, 0.0, z).astype(np.float32)


def make_textures(seed: int, size: int = 448) -> list[np.ndarray]:
    """Four table textures (size, size) float32 in [0, 1]: wood, granite, cloth, mottled."""
    rng = np.random.default_rng((seed, 10**9))
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    warp = _smooth_noise(rng, (size, size), 6, 6.0)
    wood = 0.5 + 0.5 * np.sin(2 * np.pi * (yy + warp) / rng.uniform(9, 16))
    wood = 0.7 * wood + 0.3 * _smooth_noise(rng, (size, size), 60, 0.5)
    granite = sum(
        _smooth_noise(rng, (size, size), c, 1.0 / k) for k, c in ((1, 12), (2, 48), (4, 160))
    )
    granite = granite + rng.normal(0, 0.6, (size, size)).astype(np.float32)
    period = rng.uniform(3, 6)
    cloth = np.sin(2 * np.pi * xx / period) * np.sin(2 * np.pi * yy / period)
    cloth = cloth + 0.5 * _smooth_noise(rng, (size, size), 20, 1.0)
    mottled = _smooth_noise(rng, (size, size), 10, 1.0) + 0.3 * _smooth_noise(rng, (size, size), 80)
    out = []
    for t in (wood, granite, cloth, mottled):
        t = (t - t.min()) / (t.max() - t.min() + 1e-6)
        out.append(t.astype(np.float32))
    return out


class SceneGenerator:
    """Renders scene ``index`` of a :class:`SceneConfig`: ``SceneGenerator(cfg).scene(i)``."""

    def __init__(self, config: SceneConfig):
        self.config = config
        self.textures = make_textures(config.seed)

    # -- table ---------------------------------------------------------------------------
    def _table(self, rng, n: int) -> np.ndarray:
        tex = self.textures[rng.integers(len(self.textures))]
        r0, c0 = rng.integers(0, tex.shape[0] - n, size=2)
        t = tex[r0 : r0 + n, c0 : c0 + n]
        if rng.random() < 0.5:
            t = t.T
        dark = _hsv_to_rgb(rng.random(), rng.uniform(0, 0.35), rng.uniform(0.25, 0.6))
        light = _hsv_to_rgb(rng.random(), rng.uniform(0, 0.25), rng.uniform(0.55, 0.95))
        contrast = rng.uniform(0.3, 1.0)
        t = 0.5 + contrast * (t - 0.5)
        return dark + t[..., None] * (light - dark)  # (n, n, 3) float32

    # -- one object ----------------------------------------------------------------------
    def _sample_object(self, rng) -> dict:
        lo, hi = self.config.size_px
        shape = SHAPES[rng.choice(4, p=[0.3, 0.25, 0.25, 0.2])]
        length = rng.uniform(lo, hi)
        tall = self.config.tall > 0 and rng.random() < self.config.tall
        if shape == "box":
            width = length * rng.uniform(0.35, 0.9)
            height = rng.uniform(0.12, 0.26) if tall else rng.uniform(0.02, 0.10)
        elif shape == "cylinder":
            length = width = length * rng.uniform(0.45, 0.8)  # diameter
            height = rng.uniform(0.12, 0.26) if tall else rng.uniform(0.03, 0.12)
        elif shape == "ellipse":
            width = length * rng.uniform(0.35, 0.75)
            height = rng.uniform(0.02, 0.07)
        else:  # bar: a lying rod
            width = max(6.0, length * rng.uniform(0.12, 0.3))
            height = width * PX_METRES
        colour = _hsv_to_rgb(rng.random(), rng.uniform(0.35, 1.0), rng.uniform(0.3, 1.0))
        return dict(
            shape=shape, L=length, W=width, h=height, colour=colour, theta=rng.uniform(0, np.pi)
        )

    @staticmethod
    def _frame(obj, cy, cx, rows, cols):
        """Object-frame coordinates of pixel grids: u along the long axis, v across it."""
        c, s = np.cos(obj["theta"]), np.sin(obj["theta"])
        dc, dr = cols - cx, rows - cy
        return dc * c - dr * s, dc * s + dr * c

    @staticmethod
    def _inside(obj, u, v, grow: float = 0.0):
        """Footprint mask and height profile in [0, 1] (1 = the top) at object coords u, v."""
        a, b = obj["L"] / 2 + grow, obj["W"] / 2 + grow
        if obj["shape"] in ("box", "bar"):
            inside = (np.abs(u) <= a) & (np.abs(v) <= b)
            if obj["shape"] == "box":
                prof = np.ones_like(u)
            else:
                prof = np.sqrt(np.clip(1 - (v / b) ** 2, 0, 1))
        elif obj["shape"] == "cylinder":
            inside = u * u + v * v <= a * a
            prof = np.ones_like(u)
        else:
            q = (u / a) ** 2 + (v / b) ** 2
            inside = q <= 1
            prof = np.sqrt(np.clip(1 - q, 0, 1))
        return inside, prof

    def _grasps(self, rng, obj, cy, cx):
        """Candidate grasps (centres (G, 2), angles, openings, jaws) across the narrow axis."""
        theta, L, W = obj["theta"], obj["L"], obj["W"]
        scale = float(np.clip(L / 90.0, 0.5, 1.4))
        jaw_choices = np.array([8.0, 12.0, 16.0, 20.0]) * scale
        # (u, v, angle, span): centre in object coords, opening direction, object width there.
        cand = []
        if obj["shape"] == "cylinder":
            # Every direction through the centre is antipodal on a circle.
            for a in rng.uniform(0, np.pi) + np.arange(4) * np.pi / 4:
                cand.append((0.0, 0.0, a, W))
        else:
            jaw_max = jaw_choices.max()
            n = 3 if obj["shape"] == "box" else 5
            if obj["shape"] == "ellipse":
                reach = 0.5 * L / 2
            else:
                reach = max(L / 2 - jaw_max / 2 - 2.0, 0.0)
            for t in np.linspace(-reach, reach, n):
                span = W
                if obj["shape"] == "ellipse":
                    span = W * np.sqrt(max(1 - (2 * t / L) ** 2, 0.0))
                cand.append((t, 0.0, theta - np.pi / 2, span))  # opening along v (narrow axis)
            if obj["shape"] == "box" and W / L > 0.7:
                # Near-square boxes can also be taken across their long side.
                reach = max(W / 2 - jaw_max / 2 - 2.0, 0.0)
                for t in (-reach, reach):
                    cand.append((0.0, t, theta, L))
        out_c, out_a, out_l, out_w = [], [], [], []
        c, s = np.cos(theta), np.sin(theta)
        for u, v, a, span in cand:
            dcol, drow = u * c + v * s, -u * s + v * c
            opening = span * rng.uniform(1.15, 1.35) + 6.0
            for jaw in rng.choice(jaw_choices, size=2, replace=False):
                out_c.append((cy + drow, cx + dcol))
                out_a.append(a)
                out_l.append(opening)
                out_w.append(jaw)
        angle = (np.asarray(out_a) + np.pi / 2) % np.pi - np.pi / 2
        return np.asarray(out_c), angle, np.asarray(out_l), np.asarray(out_w)

    # -- the scene -----------------------------------------------------------------------
    def scene(self, index: int) -> Scene:
        """Scene ``index``; re-rolls (deterministically) the rare scene without a valid grasp."""
        for attempt in range(20):
            out = self._render(np.random.default_rng((self.config.seed, index, attempt)))
            if len(out.points):
                return out
        raise RuntimeError(f"scene {index}: no valid grasp after 20 attempts")  # pragma: no cover

    def _render(self, rng) -> Scene:
        n = self.config.image_size
        rgb = self._table(rng, n)
        height = np.zeros((n, n), np.float32)
        labels = np.zeros((n, n), np.uint8)
        objects, placed = [], []
        cfg = self.config
        count = cfg.num_objects
        if cfg.max_objects is not None:
            count = int(rng.integers(cfg.num_objects, cfg.max_objects + 1))
        for _ in range(count):
            obj = self._sample_object(rng)
            gap = float(rng.uniform(*cfg.gap_px))
            for _try in range(30):
                r = obj["L"] / 2 + 2 + gap
                cy, cx = rng.uniform(r * 0.6, n - r * 0.6, size=2)
                r0, r1 = max(int(cy - r), 0), min(int(cy + r) + 2, n)
                c0, c1 = max(int(cx - r), 0), min(int(cx + r) + 2, n)
                rows, cols = np.mgrid[r0:r1, c0:c1].astype(np.float32)
                u, v = self._frame(obj, cy, cx, rows, cols)
                grown, _ = self._inside(obj, u, v, grow=gap)  # keep a gap for fingers
                if not (labels[r0:r1, c0:c1][grown] > 0).any():
                    break
            else:
                continue  # no room left for this object
            inside, prof = self._inside(obj, u, v)
            k = len(objects) + 1
            patch = (slice(r0, r1), slice(c0, c1))
            labels[patch][inside] = k
            height[patch][inside] = obj["h"] * np.maximum(prof[inside], 0.15)
            shade = 0.62 + 0.38 * prof
            if obj["shape"] in ("box", "cylinder"):
                # Darker rim where the top face meets the sides.
                if obj["shape"] == "box":
                    edge = np.minimum(obj["L"] / 2 - np.abs(u), obj["W"] / 2 - np.abs(v))
                else:
                    edge = obj["L"] / 2 - np.sqrt(u * u + v * v)
                shade = np.where(edge < 2.0, 0.7, 0.97)
            col = obj["colour"][None, :] * shade[inside][:, None]
            rgb[patch][inside] = col
            objects.append(obj)
            placed.append((cy, cx))
        # Shadows: the occupancy shifted away from a random light, darkening the table.
        occ = (labels > 0).astype(np.float32)
        la = rng.uniform(0, 2 * np.pi)
        shift = np.float32([[1, 0, 5 * np.cos(la)], [0, 1, 5 * np.sin(la)]])
        shadow = cv2.GaussianBlur(cv2.warpAffine(occ, shift, (n, n)), (5, 5), 0) * (1 - occ)
        rgb *= (1 - 0.35 * shadow)[..., None]
        rgb += 0.015 * rng.standard_normal(rgb.shape, dtype=np.float32)
        rgb8 = np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)

        depth = self._depth(rng, height, labels, la)

        pts, owner, dropped = [], [], 0
        for k, (obj, (cy, cx)) in enumerate(zip(objects, placed, strict=True)):
            centre, angle, length, jaw = self._grasps(rng, obj, cy, cx)
            p = grasp_to_points(centre, angle, length, jaw)  # (G, 4, 2)
            ok = (length <= MAX_OPENING_PX) & self._fingers_free(p, labels)
            if self.config.hand_labels:
                ok &= hand_free(centre, angle, length, height)
            dropped += int((~ok).sum())
            pts.append(p[ok])
            owner.append(np.full(int(ok.sum()), k, np.int32))
        points = np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 4, 2), np.float32)
        return Scene(
            rgb=rgb8,
            depth=depth,
            labels=labels,
            points=points,
            grasp_object=np.concatenate(owner) if owner else np.zeros(0, np.int32),
            object_shape=np.array([SHAPES.index(o["shape"]) for o in objects], np.int32),
            object_height=np.array([o["h"] for o in objects], np.float32),
            dropped=dropped,
        )

    @staticmethod
    def _fingers_free(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """(G, 4, 2) rectangles -> (G,) True where both jaw edges (p1-p2, p3-p0) and a 3 px
        finger thickness beyond them lie inside the image on free table (label 0)."""
        n = labels.shape[0]
        t = np.linspace(0, 1, 6)[:, None]  # samples along a jaw edge
        ok = np.ones(len(points), bool)
        for a, b in ((1, 2), (3, 0)):
            pa, pb = points[:, a], points[:, b]  # (G, 2)
            # Outward direction: from the rectangle centre through the jaw edge's midpoint.
            mid = (pa + pb) / 2
            centre = points.mean(axis=1)
            out = mid - centre
            out /= np.linalg.norm(out, axis=1, keepdims=True) + 1e-9
            for off in (0.0, 3.0):
                s = pa[:, None] + t[None] * (pb - pa)[:, None] + off * out[:, None]  # (G, 6, 2)
                r = np.round(s[..., 0]).astype(np.int64)
                c = np.round(s[..., 1]).astype(np.int64)
                inb = (r >= 0) & (r < n) & (c >= 0) & (c < n)
                free = np.zeros_like(inb)
                free[inb] = labels[r[inb], c[inb]] == 0
                ok &= free.all(axis=1)
        return ok

    def _depth(self, rng, height, labels, light_angle) -> np.ndarray:
        """Camera-to-surface distance (H, W) float32 metres, with noise and holes (0)."""
        n = height.shape[0]
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
        cam = rng.uniform(0.68, 0.82)
        gx, gy = rng.uniform(-4e-5, 4e-5, size=2)  # table tilt, ~1 cm across the image
        z = cam + gx * (xx - n / 2) + gy * (yy - n / 2) - height
        return sensor_noise(rng, z, labels > 0, light_angle)


def hand_free(centre, angle, length, height, hand=None) -> np.ndarray:
    """Grasps (centres (G, 2) (row, col), angles (G,) rad, openings (G,) px) on a scene's
    height map (H, W) metres above the table -> (G,) True where the hand reaches them: at
    ``PX_METRES`` per pixel, the fingers (opened to the opening + the margin) and the palm
    of ``hand`` (``HandGeometry()``) clear everything under them, the pads ``finger_depth_m``
    below the surface at the centre. Footprint points off the image count as free table."""
    from hmt_jax.deploy.planning import HandGeometry, box_points, hand_boxes

    hand = hand or HandGeometry()
    h, w = height.shape
    ok = np.zeros(len(angle), bool)
    for k, ((r, c), a, length_px) in enumerate(zip(centre, angle, length, strict=True)):
        ri, ci = int(round(r)), int(round(c))
        if not (0 <= ri < h and 0 <= ci < w):
            continue
        pad_z = hand.pad_z(float(height[ri, ci]))
        boxes = [
            (o / PX_METRES, su / PX_METRES, sv / PX_METRES, limit)
            for o, su, sv, limit in hand_boxes(hand, length_px * PX_METRES, pad_z)
        ]
        u = np.array([-np.sin(a), np.cos(a)])  # closing direction, (d_row, d_col)
        free = True
        for pts, limit in box_points((r, c), u, boxes, step=1.5):
            pr, pc = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
            inside = (pr >= 0) & (pr < h) & (pc >= 0) & (pc < w)
            if (height[pr[inside], pc[inside]] > limit).any():
                free = False
                break
        ok[k] = free
    return ok


class SceneSource:
    """Scenes ``start .. start + count - 1`` of a family, rendered on access, as decoded records.

    A random-access source (``len``, ``[i]``) for grain, yielding what the TFDS data source of
    the built dataset yields for the pipeline's features: ``rgb`` (H, W, 3) uint8, ``depth``
    (H, W) float32 metres with holes inpainted as the builder stores it, ``grasps`` (M, 4, 2)
    float32, ``mask`` (H, W) uint8 object labels and ``image_id``. With ``start`` at the built
    dataset's size the scenes are new, never among the built (validation) scenes: fresh
    training scenes cost their rendering (~17 ms per scene on one core) instead of a build.
    """

    def __init__(self, config: SceneConfig, start: int, count: int):
        if count < 1 or start < 0:
            raise ValueError(f"SceneSource: start {start} >= 0 and count {count} >= 1 required")
        self.config, self.start, self.count = config, start, count
        self._gen = None

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> dict:
        from hmt_jax.data.raw import prepare_depth

        if not 0 <= i < self.count:
            raise IndexError(f"scene {i} of {self.count}")
        if self._gen is None:  # built lazily: cheap to pickle into grain workers
            self._gen = SceneGenerator(self.config)
        index = self.start + int(i)
        s = self._gen.scene(index)
        depth, _ = prepare_depth(s.depth, f"scene {index}")
        return {
            "rgb": s.rgb,
            "depth": depth,
            "grasps": s.points,
            "mask": s.labels,
            "image_id": f"{self.config.name}_{index:05d}",
        }

    def __repr__(self) -> str:
        return (
            f"SceneSource({self.config.name!r}, scenes {self.start}..{self.start + self.count - 1})"
        )
