"""Grasp prediction for a robot: images of any size in, grasps in pixels and metres out.

    from hmt_jax.deploy.predictor import GraspPredictor, CameraModel
    predictor = GraspPredictor.from_export("model.hmt")       # or .from_checkpoint("RUN/best")
    predictor = GraspPredictor.from_onnx("model.onnx")        # onnxruntime, no jax needed
    predictor = GraspPredictor.from_weights("grconvnet3_cornell_rgbd_ch16.npz",
                                            model="grconvnet", width_scale=112.0)
    grasps = predictor.predict(rgb=rgb, depth=depth)            # pixels of the input image
    cam = CameraModel(fx=615.0, fy=615.0, cx=320.0, cy=240.0, cam_to_base=T)  # T: (4, 4)
    g = predictor.to_robot(grasps, depth, cam)[0]               # best grasp, robot frame
    g.position, g.yaw, g.opening_m

Inputs are checked, not guessed: RGB is ``(H, W, 3)`` uint8 in R, G, B order (``cv2.imread``
gives B, G, R), depth ``(H, W)`` float metres. A sensor's integer depth (millimetres) is
refused unless ``depth_scale`` says how many metres one unit is (0.001 for millimetres), and
a depth image whose median is outside ``DEPTH_RANGE_M`` is refused as being in other units.

``predict`` takes the centred square crop of the image (side min(H, W)), resizes it to the
network's input size, runs the network and the reference post-processing, and maps the
grasps back to the input image's pixels. Grasp synthesis (the paper's Sec. III-C): the best
pixel and the depth there (median over a small neighbourhood, ignoring invalid depth) give a
3D point through the camera intrinsics; a 4x4 camera-to-base transform takes it, and the
gripper's in-plane direction, to the robot frame.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from hmt_jax.config import WIDTH_SCALE


@dataclasses.dataclass(frozen=True)
class CameraModel:
    fx: float
    fy: float
    cx: float
    cy: float
    cam_to_base: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        # Checked here, once: a zero focal length or a NaN in the pose gives NaN or infinite
        # robot coordinates that nothing downstream would question.
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"CameraModel {name}={v}: must be a positive focal length in px")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"CameraModel {name}={getattr(self, name)}: must be finite (px)")
        T = np.asarray(self.cam_to_base, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"CameraModel cam_to_base must be (4, 4), got {T.shape}")
        if not np.isfinite(T).all():
            raise ValueError(
                f"CameraModel cam_to_base has {int((~np.isfinite(T)).sum())} non-finite entries"
            )
        R = T[:3, :3]
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > 1e-3 or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError(
                "CameraModel cam_to_base is not a rigid transform (a rotation, a translation "
                f"in metres and the row 0 0 0 1): |R R^T - I| = {err:.3g}, det R = "
                f"{np.linalg.det(R):.3g}, last row {T[3].tolist()}"
            )

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


@dataclasses.dataclass
class PixelGrasps:
    """k grasps in the input image's pixels, best first."""

    center: np.ndarray  # (k, 2) (row, col)
    angle: np.ndarray  # (k,) rad, anti-clockwise from the image's horizontal
    length: np.ndarray  # (k,) gripper opening, px
    width: np.ndarray  # (k,) jaw size, px
    quality: np.ndarray  # (k,)
    corners: np.ndarray  # (k, 4, 2) (row, col)
    maps: dict  # "q", "angle", "width": (S, S) at network resolution (over the crop)
    image_shape: tuple[int, int] | None = None  # (H, W) of the image predicted on

    def __len__(self) -> int:
        return len(self.quality)


@dataclasses.dataclass
class RobotGrasp:
    position: np.ndarray  # (3,) metres, robot base frame
    yaw: float  # rad, rotation about the base z axis of the gripper's closing direction
    opening_m: float  # gripper opening, metres
    quality: float
    depth_m: float  # camera-frame depth used
    pixel: tuple[float, float]  # (row, col) in the input image


def square_crop(h: int, w: int) -> tuple[int, int, int]:
    s = min(h, w)
    return (h - s) // 2, (w - s) // 2, s


def _valid_depth(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


# The depths a grasping camera sees, in metres (0.05 m: closer than any depth sensor measures;
# 20 m: farther than any table-top scene): a median outside is another unit (mm, cm).
DEPTH_RANGE_M = (0.05, 20.0)


def check_rgb(rgb) -> np.ndarray:
    """-> ``rgb`` as an (H, W, 3) uint8 array, or ValueError naming what was given."""
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[-1] != 3:
        gray = a.ndim == 2 or (a.ndim == 3 and a.shape[-1] == 1)
        raise ValueError(
            f"rgb must be (H, W, 3) uint8, got shape {a.shape}"
            + (" (a grayscale image: stack it to 3 channels)" if gray else "")
        )
    if a.dtype != np.uint8:
        given, hint = "", ""
        if np.issubdtype(a.dtype, np.floating) and a.size:
            lo, hi = float(np.nanmin(a)), float(np.nanmax(a))
            given = f" with values in [{lo:.3g}, {hi:.3g}]"
            if hi <= 1.0:
                hint = ": pass (rgb * 255).round().astype(np.uint8)"
        raise ValueError(f"rgb is {a.dtype}{given}; expected uint8 in [0, 255]{hint}")
    return a


def check_depth(depth, depth_scale: float | None = None) -> np.ndarray:
    """(H, W) or (H, W, 1) depth -> (H, W) float metres, or ValueError naming what was
    given. ``depth_scale``: metres per unit of ``depth`` (0.001 for millimetres); without it
    depth must be float metres."""
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W) metres, got shape {d.shape}")
    if depth_scale is None:
        if not np.issubdtype(d.dtype, np.floating):
            raise ValueError(
                f"depth is {d.dtype}: expected float metres; for a sensor's integer "
                "millimetres pass depth_scale=0.001"
            )
        d = d.astype(np.promote_types(d.dtype, np.float32), copy=False)
    else:
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale={depth_scale}: must be a positive number")
        d = d.astype(np.float64) * depth_scale
    valid = _valid_depth(d)
    if valid.any():
        median = float(np.median(d[valid]))
        lo, hi = DEPTH_RANGE_M
        if not lo <= median <= hi:
            scale = "" if depth_scale is None else f" after depth_scale={depth_scale}"
            raise ValueError(
                f"depth median is {median:.4g}{scale}, expected metres ({lo}-{hi} m): "
                "millimetres? pass depth_scale=0.001"
            )
    return d


class GraspPredictor:
    def __init__(self, infer, meta: dict):
        self._infer = infer  # image (B, S, S, C) normalised -> output dict
        self.meta = meta
        self.size = int(meta["image_size"])
        self.modality = meta["modality"]
        # The crop is magnified at most 2x, the most a training pipeline zooms (0.5).
        self.min_side = -(-self.size // 2)

    @classmethod
    def from_export(cls, path: str | Path) -> GraspPredictor:
        from hmt_jax.deploy.export import load_exported

        call, meta = load_exported(path)
        return cls(call, meta)

    @classmethod
    def from_onnx(cls, path: str | Path, threads: int | None = None) -> GraspPredictor:
        """From an ONNX export (``deploy.export_onnx``), run by onnxruntime; no jax needed."""
        from hmt_jax.deploy.export_onnx import load_onnx

        call, meta = load_onnx(path, threads=threads)
        if meta["batch"] != 1:
            raise ValueError(f"{path}: exported for batch {meta['batch']}; predict needs batch 1")
        return cls(call, meta)

    @classmethod
    def from_checkpoint(cls, path: str | Path, num_grasps: int = 1) -> GraspPredictor:
        from hmt_jax.train.checkpoints import load_model

        model, config = load_model(path)
        return cls._from_model(model, config, num_grasps)

    @classmethod
    def from_weights(
        cls,
        path: str | Path,
        model: str = "grconvnet",
        width_scale: float = WIDTH_SCALE,
        num_grasps: int = 1,
        image_size: int = 224,
    ) -> GraspPredictor:
        """From a pretrained weights file (``hmt_jax.models.weights``, e.g. the authors' GR-ConvNet
        of ``../shared/models``), no run folder needed.

        ``width_scale``: the scale the network's width output was trained with, so that
        openings come out in true pixels: 112 for the authors' released GR-ConvNets
        (``clip(width, 0, 112) / 112``); 150 (the default) reproduces the reference's
        post-processing, which overstates their openings by 150 / 112. ``image_size``: the
        network's input side (224, what it was trained at; any multiple of 4 runs)."""
        from hmt_jax.models.weights import load_weights_model

        net, config, _ = load_weights_model(
            path, model, width_scale=width_scale, image_size=image_size
        )
        return cls._from_model(net, config, num_grasps, model=model, weights=str(path))

    @classmethod
    def _from_model(cls, net, config, num_grasps: int, **extra_meta) -> GraspPredictor:
        """A predictor calling the network ``net`` jitted in-process (``config``: its
        ``Config``)."""
        import jax

        from hmt_jax.deploy.inference import inference_fn, normalisation_info

        rank = config.eval.rank
        fn = jax.jit(inference_fn(net, num_grasps, width_scale=config.data.width_scale, rank=rank))
        meta = {
            "image_size": config.model.image_size,
            "in_channels": config.model.in_channels,
            "modality": config.model.modality,
            "num_grasps": num_grasps,
            "normalisation": normalisation_info(config.model.modality),
            "width_scale": config.data.width_scale,
            "rank": rank,
            **extra_meta,
        }
        return cls(lambda x: {k: np.asarray(v) for k, v in fn(x).items()}, meta)

    # ------------------------------------------------------------------ pixels

    def preprocess(self, rgb=None, depth=None, depth_scale: float | None = None):
        """-> (network input (1, S, S, C), (r0, c0, side)) from the full-size images
        (checked by ``check_rgb`` / ``check_depth``)."""
        from hmt_jax.deploy.inference import network_input

        ref = rgb if rgb is not None else depth
        if ref is None:
            raise ValueError("predict needs rgb and/or depth")
        needs = {"rgbd": ("rgb", "depth"), "rgb": ("rgb",), "d": ("depth",)}[self.modality]
        given = {"rgb": rgb, "depth": depth}
        missing = [n for n in needs if given[n] is None]
        if missing:
            raise ValueError(f"this model takes {self.modality!r} input: pass {missing}")
        if "rgb" in needs:
            rgb = given["rgb"] = check_rgb(rgb)
        if "depth" in needs:
            depth = given["depth"] = check_depth(depth, depth_scale)
        h, w = np.shape(ref)[:2]
        for name in needs:
            if np.shape(given[name])[:2] != (h, w):
                raise ValueError(f"{name} is {np.shape(given[name])[:2]}, expected {(h, w)}")
        if min(h, w) < self.min_side:
            raise ValueError(
                f"image is {h}x{w} px: this model needs at least {self.min_side} px on each side "
                f"(its input is {self.size}x{self.size}; a smaller crop would be magnified "
                "beyond the 2x of any training zoom, and no grasp is found in it)"
            )
        r0, c0, s = square_crop(h, w)
        S = self.size
        rgb_s = depth_s = None
        if rgb is not None and "rgb" in needs:
            rgb_c = np.asarray(rgb)[r0 : r0 + s, c0 : c0 + s]
            rgb_s = cv2.resize(
                rgb_c, (S, S), interpolation=cv2.INTER_AREA if s > S else cv2.INTER_LINEAR
            )
        if depth is not None and "depth" in needs:
            d = depth[r0 : r0 + s, c0 : c0 + s]
            valid = _valid_depth(d)
            if not valid.any():
                raise ValueError("depth has no valid pixel (all NaN, zero or negative)")
            # Holes get the median depth: the network never saw NaN, and the median keeps the
            # normalisation (depth minus its mean) from being dragged by the fill value.
            d = np.where(valid, d, np.median(d[valid])).astype(np.float32)
            depth_s = cv2.resize(d, (S, S), interpolation=cv2.INTER_NEAREST)
        x = network_input(rgb_s, depth_s, self.modality)  # (S, S, C)
        return x[None].astype(np.float32), (r0, c0, s)

    def predict(self, rgb=None, depth=None, depth_scale: float | None = None) -> PixelGrasps:
        """rgb (H, W, 3) uint8 and/or depth (H, W) metres -> grasps in the input's pixels.

        ``depth_scale``: metres per unit of ``depth`` (0.001 for a sensor's millimetres)."""
        x, (r0, c0, s) = self.preprocess(rgb, depth, depth_scale)
        out = self._infer(x)
        g = out["grasps"][0]  # (k, 5) at network resolution
        keep = ~np.isnan(g[:, 0])
        g = g[keep]
        scale = s / self.size
        rows = np.clip(g[:, 0].astype(int), 0, self.size - 1)
        cols = np.clip(g[:, 1].astype(int), 0, self.size - 1)
        center = g[:, :2] * scale + np.array([r0, c0])
        corners = out["corners"][0][keep] * scale + np.array([r0, c0])
        return PixelGrasps(
            center=center,
            angle=g[:, 2],
            length=g[:, 3] * scale,
            width=g[:, 4] * scale,
            quality=out["q"][0][rows, cols],
            corners=corners,
            maps={"q": out["q"][0], "angle": out["angle"][0], "width": out["width"][0]},
            image_shape=tuple(np.shape(rgb if rgb is not None else depth)[:2]),
        )

    # ------------------------------------------------------------------ metres

    @staticmethod
    def to_robot(
        grasps: PixelGrasps,
        depth: np.ndarray,
        camera: CameraModel,
        neighbourhood: int = 5,
        depth_scale: float | None = None,
    ) -> list[RobotGrasp]:
        """Pixel grasps + depth (H, W) metres (or units of ``depth_scale`` metres) -> grasps
        in the robot base frame."""
        depth = check_depth(depth, depth_scale).astype(np.float64)
        h, w = depth.shape
        if grasps.image_shape is not None and (h, w) != tuple(grasps.image_shape):
            gh, gw = grasps.image_shape
            raise ValueError(
                f"depth is {h}x{w} px, the grasps were predicted on a {gh}x{gw} image: pass "
                "depth of the image predicted on (another size puts each grasp on another pixel)"
            )
        if not (0 <= camera.cx <= w and 0 <= camera.cy <= h):
            raise ValueError(
                f"camera principal point (cx={camera.cx}, cy={camera.cy}) lies outside the "
                f"{w}x{h} depth image: intrinsics of another resolution?"
            )
        T = np.asarray(camera.cam_to_base, np.float64)
        half = neighbourhood // 2
        out = []
        for (r, c), a, length, q in zip(
            grasps.center, grasps.angle, grasps.length, grasps.quality, strict=True
        ):
            ri, ci = int(round(r)), int(round(c))
            # Clipped to the image at both ends: a negative stop would slice from the other
            # end (a centre above the image read most of it).
            h, w = depth.shape
            r0, r1 = min(max(ri - half, 0), h), min(max(ri + half + 1, 0), h)
            c0, c1 = min(max(ci - half, 0), w), min(max(ci + half + 1, 0), w)
            patch = depth[r0:r1, c0:c1]
            valid = patch[_valid_depth(patch)]
            if valid.size == 0:
                raise ValueError(
                    f"no valid depth within {neighbourhood}x{neighbourhood} px of "
                    f"the grasp at pixel ({r:.1f}, {c:.1f})"
                )
            z = float(np.median(valid))
            p_cam = np.array([(c - camera.cx) * z / camera.fx, (r - camera.cy) * z / camera.fy, z])
            # Opening direction in the image: angle is anti-clockwise with rows pointing down.
            d_img = np.array([np.cos(a), -np.sin(a)])  # (d_col, d_row) per pixel
            d_cam = np.array([d_img[0] * z / camera.fx, d_img[1] * z / camera.fy, 0.0])
            opening = float(length * np.linalg.norm(d_cam[:2]))
            p_base = T[:3, :3] @ p_cam + T[:3, 3]
            d_base = T[:3, :3] @ d_cam
            yaw = float(np.arctan2(d_base[1], d_base[0]))
            # A parallel gripper is symmetric: report yaw in [-pi/2, pi/2).
            yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
            out.append(RobotGrasp(p_base, yaw, opening, float(q), z, (float(r), float(c))))
        return out
