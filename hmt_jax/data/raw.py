"""Reading and preparing the raw image files of the grasp datasets (no annotation parsing here).

Annotation files are read by ``hmt_jax.grasp.io``; this module covers the pixels: RGB PNGs,
float TIFF and 16-bit PNG depth maps, Cornell point clouds turned into depth images, hole
inpainting, and PNG encoding for TFDS (``tfds.features.Image`` only encodes numpy arrays
through TensorFlow, so builders hand it PNG bytes made here with OpenCV).

Every reader raises :class:`DataFileError` naming the file when it is missing, unreadable or
holds no usable pixel, so a builder can count the skip or stop with the path.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

# Cornell images are 640x480; its point-cloud index encodes row * 640 + col.
CORNELL_SHAPE = (480, 640)


class DataFileError(ValueError):
    """A raw data file is missing, corrupt or unusable; the message names the path."""

    def __init__(self, path: str | Path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def _imread(path: str | Path, flags: int) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataFileError(path, "file not found")
    # cv2.imread returns None (and never raises) for a truncated or non-image file.
    img = cv2.imread(str(path), flags)
    if img is None or img.size == 0:
        raise DataFileError(path, "cannot decode image (corrupt or not an image)")
    return img


def read_rgb(path: str | Path) -> np.ndarray:
    """An 8-bit colour image -> (H, W, 3) uint8 in RGB order."""
    img = _imread(path, cv2.IMREAD_COLOR)
    if img.dtype != np.uint8:
        raise DataFileError(path, f"expected an 8-bit colour image, got {img.dtype}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_gray(path: str | Path) -> np.ndarray:
    """A single-channel 8-bit image (masks, labels) -> (H, W) uint8."""
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[..., 0]
    if img.dtype != np.uint8:
        raise DataFileError(path, f"expected an 8-bit mask image, got {img.dtype}")
    return img


def read_depth_tiff(path: str | Path) -> np.ndarray:
    """A float depth TIFF (Jacquard, Cornell ``pcd*d.tiff``) -> (H, W) float32, values as stored."""
    # OpenCV decodes LZW-compressed float TIFFs; tifffile would need the imagecodecs package.
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise DataFileError(path, f"expected a single-channel depth map, got shape {img.shape}")
    return img.astype(np.float32, copy=False)


def read_depth_png_mm(path: str | Path) -> np.ndarray:
    """A 16-bit PNG depth map in millimetres (OCID) -> (H, W) float32 metres; 0 = no reading."""
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DataFileError(
            path, f"expected a 16-bit single-channel PNG, got {img.dtype} {img.shape}"
        )
    return img.astype(np.float32) / 1000.0


def read_cornell_pcd(path: str | Path, shape: tuple[int, int] = CORNELL_SHAPE) -> np.ndarray:
    """A Cornell ``pcdXXXX.txt`` point cloud -> (H, W) float32 range image in metres, 0 = no point.

    As the standard depth-generation script (GR-ConvNet ``DepthImage.from_pcd``): every data
    line is ``x y z rgb index`` in millimetres; pixel ``index`` is row ``index // W``, column
    ``index % W``, and its value is the point's range ``sqrt(x^2 + y^2 + z^2) / 1000``.
    Header and malformed lines (not 5 fields, or a non-numeric first field) are ignored, as
    there. An index outside the image raises, naming the line.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFileError(path, "file not found")
    rows = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            parts = line.split()
            if len(parts) != 5:
                continue
            try:
                x, y, z, _, idx = (float(p) for p in parts)
            except ValueError:
                continue
            rows.append((x, y, z, idx, lineno))
    if not rows:
        raise DataFileError(path, "no point lines (x y z rgb index) in the point cloud")
    pts = np.asarray(rows, dtype=np.float64)  # (P, 5)
    idx = pts[:, 3].astype(np.int64)
    h, w = shape
    bad = (idx < 0) | (idx >= h * w)
    if bad.any():
        line = int(pts[np.argmax(bad), 4])
        raise DataFileError(path, f"line {line}: pixel index {idx[bad][0]} outside {h}x{w}")
    depth = np.zeros(h * w, np.float32)
    depth[idx] = np.sqrt((pts[:, :3] ** 2).sum(axis=1)) / 1000.0
    return depth.reshape(h, w)


def inpaint_depth(
    depth: np.ndarray, invalid: np.ndarray, path: str | Path = "<array>"
) -> np.ndarray:
    """Fill the ``invalid`` pixels of ``depth`` (H, W) float32 -> (H, W) float32.

    The GR-ConvNet / GG-CNN recipe (``DepthImage.inpaint``): pad one pixel by reflection
    (OpenCV's inpainting mishandles the border), scale into [-1, 1] (cv2.inpaint wants
    float32 in range), Navier-Stokes inpainting with radius 1, crop and scale back.
    An all-invalid map cannot be filled and raises naming ``path``.
    """
    invalid = np.asarray(invalid, bool)
    if invalid.all():
        raise DataFileError(path, "depth map has no valid pixel")
    d = np.where(invalid, 0.0, depth).astype(np.float32)
    if not invalid.any():
        return d
    d = cv2.copyMakeBorder(d, 1, 1, 1, 1, cv2.BORDER_DEFAULT)
    mask = cv2.copyMakeBorder(invalid.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_DEFAULT)
    scale = float(np.abs(d).max())
    out = cv2.inpaint(d / scale, mask, 1, cv2.INPAINT_NS)
    return (out[1:-1, 1:-1] * scale).astype(np.float32)


def invalid_depth(depth: np.ndarray) -> np.ndarray:
    """Pixels without a reading: NaN, infinite, zero or negative (Jacquard stereo has -1)."""
    return ~np.isfinite(depth) | (depth <= 0)


def prepare_depth(depth: np.ndarray, path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Raw depth (H, W) -> (inpainted float32 metres, valid (H, W) bool) for storage."""
    bad = invalid_depth(depth)
    return inpaint_depth(depth, bad, path), ~bad


def encode_png(img: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB, or (H, W) / (H, W, 1) uint8 -> PNG bytes for ``tfds.features.Image``."""
    if img.ndim == 3 and img.shape[-1] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3:
        img = img[..., 0]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ValueError(f"PNG encoding failed for an array of shape {img.shape} {img.dtype}")
    return buf.tobytes()
