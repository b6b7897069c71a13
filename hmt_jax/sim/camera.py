"""The overhead RGB-D camera: intrinsics, pose, rendering, depth in metres, optional noise.

The camera looks straight down at the table centre from ``height_m`` above it. Its vertical
field of view is set so that the centred square crop that ``GraspPredictor`` takes (side
``min(width, height)`` px) spans ``crop_m`` at the table: 0.448 m by default, the 224 px x
2 mm of the embedded synthetic training scenes (``hmt_jax.data.synthetic.PX_METRES``),
seen from 0.75 m (the middle of their 0.68-0.82 m camera heights). A network trained there
sees simulated objects at the scale and depth range it learnt; the default 640 x 480 image
is what a real RGB-D sensor delivers, so every frame also goes through the predictor's crop
and resize (480 px -> 224 px), the path a robot's frames take.

Frames (OpenCV convention): image columns run along world +x, rows along world -y, the
optical axis along world -z; ``camera_model()`` is the matching ``predict.CameraModel``.
Depth is the z-depth (along the optical axis) recovered from the OpenGL depth buffer.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from hmt_jax.deploy.predictor import CameraModel


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera above the table origin (table top at z = 0, metres)."""

    width: int = 640  # px
    height: int = 480  # px
    height_m: float = 0.75  # optical centre above the table
    crop_m: float = 0.448  # the centred square crop spans this at the table
    near: float = 0.05  # OpenGL clipping planes, metres
    far: float = 2.0
    noise: bool = False  # the synthetic set's depth sensor model (holes are 0)

    def __post_init__(self):
        if self.width < 16 or self.height < 16:
            raise ValueError(f"camera {self.width}x{self.height}: at least 16x16 px")
        if not 0 < self.crop_m < 4 * self.height_m:
            raise ValueError(f"camera crop {self.crop_m} m from {self.height_m} m: out of range")

    @property
    def focal_px(self) -> float:
        """fx = fy, px: the square crop of side min(W, H) px spans ``crop_m`` at the table."""
        return min(self.width, self.height) / 2 * self.height_m / (self.crop_m / 2)

    @property
    def fov_deg(self) -> float:
        """Vertical field of view, degrees (what OpenGL's projection takes)."""
        return math.degrees(2 * math.atan(self.height / 2 / self.focal_px))

    @property
    def metres_per_px(self) -> float:
        """Size of one image pixel on the table plane."""
        return self.height_m / self.focal_px

    def camera_model(self) -> CameraModel:
        """Intrinsics (pixel centres at integer (row, col)) and the camera-to-world pose."""
        f = self.focal_px
        cam_to_base = np.array(
            [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, self.height_m], [0, 0, 0, 1]], np.float64
        )
        return CameraModel(
            fx=f, fy=f, cx=self.width / 2 - 0.5, cy=self.height / 2 - 0.5, cam_to_base=cam_to_base
        )

    def world_to_pixel(self, xyz) -> tuple[float, float]:
        """A world point (3,) metres -> its (row, col) in the image."""
        x, y, z = (float(v) for v in xyz)
        cam = self.camera_model()
        depth = self.height_m - z
        return cam.cy + (-y) * cam.fy / depth, cam.cx + x * cam.fx / depth

    def view_matrices(self) -> tuple[list[float], list[float]]:
        import pybullet as p

        # OpenGL's image "up" is -rows = world +y, so columns run along +x.
        view = p.computeViewMatrix([0, 0, self.height_m], [0, 0, 0], [0, 1, 0])
        proj = p.computeProjectionMatrixFOV(
            self.fov_deg, self.width / self.height, self.near, self.far
        )
        return view, proj


@dataclasses.dataclass
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis; 0 = no reading
    seg: np.ndarray  # (H, W) int32 pybullet body id per pixel, -1 where nothing


def depth_from_buffer(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer values in [0, 1] (H, W) -> z-depth (H, W) float32 metres."""
    b = np.asarray(buffer, np.float64)
    return (far * near / (far - (far - near) * b)).astype(np.float32)


def render(client: int, config: CameraConfig, rng: np.random.Generator | None = None) -> Frame:
    """One RGB-D + segmentation frame from physics client ``client`` (CPU renderer).

    With ``config.noise`` the synthetic set's sensor model is applied with ``rng`` (holes
    read 0, as from a real sensor).
    """
    import pybullet as p

    view, proj = config.view_matrices()
    _, _, rgba, buf, seg = p.getCameraImage(
        config.width,
        config.height,
        view,
        proj,
        lightDirection=[0.4, -0.3, 1.0],
        shadow=1,
        renderer=p.ER_TINY_RENDERER,
        physicsClientId=client,
    )
    h, w = config.height, config.width
    rgb = np.asarray(rgba, np.uint8).reshape(h, w, 4)[..., :3].copy()
    depth = depth_from_buffer(np.reshape(buf, (h, w)), config.near, config.far)
    seg = np.asarray(seg, np.int32).reshape(h, w)  # body ids (default flags: no link index)
    if config.noise:
        from hmt_jax.data.synthetic import PX_METRES, sensor_noise

        if rng is None:
            raise ValueError("camera noise needs an rng")
        light = float(rng.uniform(0, 2 * np.pi))
        occupied = depth < config.height_m - 0.005
        depth = sensor_noise(rng, depth, occupied, light, PX_METRES / config.metres_per_px)
    return Frame(rgb=rgb, depth=depth, seg=seg)


def side_view(
    client: int, target=(0.0, 0.0, 0.15), size: tuple[int, int] = (320, 240), distance=1.0
) -> np.ndarray:
    """A perspective view from the side (for figures and animations) -> (H, W, 3) uint8."""
    import pybullet as p

    w, h = size
    view = p.computeViewMatrixFromYawPitchRoll(list(target), distance, 30.0, -20.0, 0.0, 2)
    proj = p.computeProjectionMatrixFOV(50.0, w / h, 0.05, 5.0)
    _, _, rgba, _, _ = p.getCameraImage(
        w, h, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=client
    )
    return np.asarray(rgba, np.uint8).reshape(h, w, 4)[..., :3].copy()
