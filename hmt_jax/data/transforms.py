"""Per-example geometry, augmentation, normalisation and targets of the training protocols.

Every protocol maps the source image to a ``size`` x ``size`` network input through one
affine transform (:func:`protocol_affine`), applied to the RGB image, the depth map and the
grasp rectangles alike, so rectangles move with every crop, rotation, zoom and resize:

1. a square *window* of the source (side ``window`` pixels, or the image's short side),
   centred on the ground-truth centre (the mean of all rectangle corners, truncated to an
   integer as the reference's ``GraspRectangles.center``) and clamped inside the image, or
   the whole image;
2. a rotation by ``k * 90`` degrees anti-clockwise, about the ground-truth centre (Cornell,
   as the reference rotates before cropping) or about the window centre;
3. a zoom by ``z`` (keep the central ``z`` fraction of the window, as ``Image.zoom``);
4. scaling of the window to ``size`` (pixel centres aligned: ``x' = (x + 0.5) s - 0.5``).

Protocols (:data:`PROTOCOLS`), after the GR-ConvNet data loaders the paper's baselines use:

- ``cornell``: window 224 around the ground-truth centre, rotation about that centre;
  training draws k from {0, 1, 2, 3} and z from U[0.5, 1.0].
- ``jacquard``: the whole 1024 image resized to 224, rotation and zoom about the image
  centre, same draws.
- ``ocid_grasp``: the 480 x 480 square (the short side of the 640 x 480 frame) around the
  ground-truth centre, resized to 224, so that every annotated object of the cluttered scene
  stays in view; same draws about the window centre.
- ``synthetic_grasp``: the whole 224 image, same draws about its centre.
- ``sim_grasp``: the whole 480 x 480 benchmark frame resized to 224 (as ``GraspPredictor``
  crops and resizes the simulated camera's frames), same draws about its centre.

Evaluation uses k = 0, z = 1. Differences from the reference, on purpose: one resampling
instead of rotate-crop-zoom-resize in sequence (the reference resamples up to three times),
rectangle corners kept in floating point instead of truncated to integers after each step,
image and rectangles transformed about the same exact centre, and the depth mean taken over
the final network input (the reference takes it before zooming). Borders outside the source
are filled by reflection (``skimage`` ``mode='symmetric'`` = OpenCV ``BORDER_REFLECT``).

Normalisation as the baselines: depth minus its mean, clipped to [-1, 1]; RGB / 255 minus
its mean. Modalities: ``d`` (1 channel), ``rgb`` (3), ``rgbd`` (4: depth, R, G, B).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from hmt_jax.config import MODALITY_CHANNELS as MODALITIES  # noqa: F401 (modality -> channels)
from hmt_jax.deploy.inference import network_input, normalise_depth, normalise_rgb  # noqa: F401


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How one dataset's images become network inputs (see the module docstring)."""

    name: str
    window: int | None  # source window side in pixels; None: the image's short side
    centre_on_gt: bool  # window around the ground-truth centre (else the image centre)
    rotate_about_gt: bool  # rotation centre: ground-truth centre (else the window centre)
    size: int = 224
    rotations: tuple[int, ...] = (0, 1, 2, 3)  # multiples of 90 degrees drawn in training
    zoom: tuple[float, float] = (0.5, 1.0)  # training zoom range

    def with_size(self, size: int) -> Protocol:
        return dataclasses.replace(self, size=size, window=self.window and size)


PROTOCOLS = {
    "cornell": Protocol("cornell", window=224, centre_on_gt=True, rotate_about_gt=True),
    "jacquard": Protocol("jacquard", window=None, centre_on_gt=False, rotate_about_gt=False),
    "ocid_grasp": Protocol("ocid_grasp", window=None, centre_on_gt=True, rotate_about_gt=False),
    "synthetic_grasp": Protocol(
        "synthetic_grasp", window=None, centre_on_gt=False, rotate_about_gt=False
    ),
    # The benchmark camera's 480 x 480 square, resized to the input as a robot's frames are.
    "sim_grasp": Protocol("sim_grasp", window=None, centre_on_gt=False, rotate_about_gt=False),
}


def gt_centre(points: np.ndarray) -> np.ndarray:
    """points (M, 4, 2) -> (2,) (row, col): mean of all corners truncated, as the reference."""
    return np.trunc(points.reshape(-1, 2).mean(axis=0))


def _mat(a: np.ndarray) -> np.ndarray:
    return np.vstack([a, [0.0, 0.0, 1.0]])


def protocol_affine(
    protocol: Protocol,
    image_shape: tuple[int, int],
    points: np.ndarray,
    rot_k: int = 0,
    zoom: float = 1.0,
) -> np.ndarray:
    """The (2, 3) affine mapping source pixel (x=col, y=row) to network-input pixel.

    image_shape: (H, W) of the source; points (M, 4, 2) (row, col) locate the ground truth.
    """
    h, w = image_shape
    side = protocol.window or min(h, w)
    if protocol.centre_on_gt:
        cr, cc = gt_centre(points)
    else:
        cr, cc = (h - 1) / 2.0, (w - 1) / 2.0
    # Window top-left, clamped inside the image (the reference's max(0, min(c - S//2, W - S))).
    if protocol.centre_on_gt:
        left = max(0, min(int(cc) - side // 2, w - side))
        top = max(0, min(int(cr) - side // 2, h - side))
    else:
        left, top = (w - side) / 2.0, (h - side) / 2.0
    if protocol.rotate_about_gt:
        rx, ry = cc, cr
    else:
        rx, ry = left + (side - 1) / 2.0, top + (side - 1) / 2.0
    # Anti-clockwise on screen (rows grow downwards), as skimage.transform.rotate.
    t = rot_k * np.pi / 2
    c, s = round(np.cos(t)), round(np.sin(t))  # exact for multiples of 90 degrees
    rot = np.array([[c, s, rx - c * rx - s * ry], [-s, c, ry + s * rx - c * ry]], np.float64)
    crop = np.array([[1.0, 0.0, -left], [0.0, 1.0, -top]])
    m = (side - 1) / 2.0
    zm = np.array([[1 / zoom, 0.0, m - m / zoom], [0.0, 1 / zoom, m - m / zoom]])
    sc = protocol.size / side
    out = np.array([[sc, 0.0, 0.5 * sc - 0.5], [0.0, sc, 0.5 * sc - 0.5]])
    return (_mat(out) @ _mat(zm) @ _mat(crop) @ _mat(rot))[:2]


def transform_points(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """points (..., 2) (row, col) through a (2, 3) (x, y) affine -> (..., 2) (row, col)."""
    xy = points[..., ::-1]
    out = xy @ affine[:, :2].T + affine[:, 2]
    return out[..., ::-1]


def warp(img: np.ndarray, affine: np.ndarray, size: int) -> np.ndarray:
    """Resample ``img`` (H, W[, C]) through ``affine`` into (size, size[, C]).

    Strong downscales (Jacquard's 1024 -> 224) first average whole pixel blocks
    (``INTER_AREA``) so that bilinear sampling does not alias; the affine is adjusted.
    """
    scale = float(np.sqrt(abs(np.linalg.det(affine[:, :2]))))
    p = int(1.0 / scale) if scale < 0.5 else 1
    if p >= 2:
        h, w = img.shape[:2]
        hs, ws = max(h // p, 1), max(w // p, 1)
        img = cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA)
        fx, fy = w / ws, h / hs  # small pixel x_s -> source (x_s + 0.5) * fx - 0.5
        up = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5]])
        affine = (_mat(affine) @ _mat(up))[:2]
    return cv2.warpAffine(
        img, affine, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )


def apply(
    example: dict,
    protocol: Protocol,
    rot_k: int = 0,
    zoom: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decoded example -> (rgb (S, S, 3) uint8, depth (S, S) float32, points (M, 4, 2) float32)."""
    rgb, depth = example["rgb"], example["depth"]
    points = np.asarray(example["grasps"], np.float64)
    if len(points) == 0:
        raise ValueError(f"example {example.get('image_id')!r} has no grasp rectangle")
    a = protocol_affine(protocol, depth.shape[:2], points, rot_k, zoom)
    s = protocol.size
    return (
        warp(rgb, a, s),
        warp(depth.astype(np.float32, copy=False), a, s),
        transform_points(points, a).astype(np.float32),
    )
