"""The reference's own Jacquard evaluation input, read straight from a Jacquard folder.

GR-ConvNet's ``utils/data/jacquard_data.py: JacquardDataset`` (skumra/robotic-grasping@183c6f6)
as its ``evaluate.py`` uses it (no augmentation: rotation 0, zoom 1), for ``evaluate.py
--protocol reference``; our default protocol (``hmt_jax.data.transforms``) differs on purpose
(docs/evaluation.md). Per view ``<k>_<object>``:

- depth: ``<k>_<object>_perfect_depth.tiff`` as stored (no inpainting), minus its mean over
  the whole 1024 x 1024 view, clipped to [-1, 1] (``DepthImage.normalise``), then resized to
  ``output_size`` (float32 throughout);
- RGB: ``<k>_<object>_RGB.png`` resized as uint8 (the resize's float result truncated back
  to uint8, as ``Image.resize`` does), then / 255 minus its mean over all pixels and channels;
- the resize is ``skimage.transform.resize(img, shape, preserve_range=True)`` (bilinear,
  anti-aliasing Gaussian of sigma (factor - 1) / 2, ``mode='reflect'``, clipped to the input's
  range), which is scipy's ``gaussian_filter`` and ``zoom`` (:func:`reference_resize`);
  rotation by 0 and zoom by 1 are identities there and are left out;
- channels ``[depth, R, G, B]`` of what the network takes (``d``: depth, ``rgb``: R, G, B);
- ground truth: every line of ``<k>_<object>_grasps.txt`` at scale ``output_size / 1024``
  (``load_from_jacquard_file``), then the rotation by 0 and zoom by 1 about the centre that
  ``get_gtbb`` applies, each of which truncates the corners to integers.

The input equals the reference's bit for bit on the recorded views
(``tests/fixtures/grconvnet_pretrained_0.npz``; tests/evaluate/test_pretrained_eval.py).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy import ndimage

from hmt_jax.data import raw
from hmt_jax.grasp.io import read_jacquard_grasps

SUFFIX = "_grasps.txt"
SOURCE_SIZE = 1024  # the reference scales ground truth by output_size / 1024 for every view


def reference_resize(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``skimage.transform.resize(img, shape, preserve_range=True)`` (scikit-image 0.26 with
    its defaults: order 1, mode 'reflect', anti-aliasing when shrinking, clip) with scipy.

    img (H, W) or (H, W, C); uint8 is computed in float64, float32 stays float32; returns
    (shape[0], shape[1][, C]) in that float type (the caller casts back, as the reference)."""
    img = np.asarray(img)
    x = img if img.dtype.char in "df" else img.astype(np.float64)
    factors = np.divide(img.shape[:2], shape)
    extra = (0.0,) * (img.ndim - 2)
    if np.any(factors > 1):
        sigma = tuple(np.maximum(0.0, (factors - 1) / 2)) + extra
        x = ndimage.gaussian_filter(x, sigma, mode="mirror")
    out = ndimage.zoom(
        x, tuple(1 / factors) + (1.0,) * (img.ndim - 2), order=1, mode="mirror", grid_mode=True
    )
    lo, hi = (np.min(img), np.max(img)) if img.size else (0, 0)
    return np.clip(out, lo, hi, out=out)


def list_views(root: str | Path) -> list[Path]:
    """Every ``*_grasps.txt`` under ``root`` (any depth), sorted by path as the reference's
    sorted glob. Raises ``FileNotFoundError`` naming ``root`` when there is none."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: Jacquard folder not found")
    files = sorted(root.rglob(f"*{SUFFIX}"), key=str)
    if not files:
        raise FileNotFoundError(
            f"{root}: no Jacquard views (no *{SUFFIX} file under it); a Jacquard folder holds "
            f"<object>/<k>_<object>_RGB.png, _perfect_depth.tiff and _grasps.txt per view"
        )
    return files


def view_name(grasp_file: Path) -> str:
    """``.../<object>/<k>_<object>_grasps.txt`` -> ``<k>_<object>``."""
    return Path(grasp_file).name[: -len(SUFFIX)]


def _truncating_identity(points: np.ndarray, c: int) -> np.ndarray:
    """``GraspRectangle.rotate(0, (c, c))`` then ``zoom(1.0, (c, c))``: each maps the corners
    through ``M (p - c) + c`` with M the identity and truncates them to integers."""
    centre = np.array([c, c], np.float64).reshape(1, 2)
    t = -0.0  # rotate() builds R from -angle
    rot = np.array([[np.cos(t), np.sin(t)], [-1 * np.sin(t), np.cos(t)]])
    zoom = np.array([[1 / 1.0, 0], [0, 1 / 1.0]])
    out = np.empty_like(points)
    for i, p in enumerate(points):  # one rectangle at a time, as the reference
        p = (np.dot(rot, (p - centre).T).T + centre).astype(int)
        out[i] = (np.dot(zoom, (p - centre).T).T + centre).astype(int)
    return out


def _full_size(img: np.ndarray, path: Path, s: int) -> np.ndarray:
    if img.shape[:2] != (SOURCE_SIZE, SOURCE_SIZE):
        raise raw.DataFileError(
            path,
            f"{img.shape[0]}x{img.shape[1]}: the reference protocol scales ground truth by "
            f"{s}/{SOURCE_SIZE} and needs Jacquard's {SOURCE_SIZE}x{SOURCE_SIZE} views",
        )
    return img


def load_view(grasp_file: str | Path, output_size: int = 224, modality: str = "rgbd") -> dict:
    """One view -> ``image`` (S, S, C) float32 channels-last, ``gt_points`` (M, 4, 2) float64
    (integer-valued), ``rgb`` (S, S, 3) uint8 (the resized RGB, for figures), ``name``."""
    grasp_file = Path(grasp_file)
    stem = view_name(grasp_file)
    base = grasp_file.parent / stem
    s = output_size
    rgb_path, depth_path = Path(f"{base}_RGB.png"), Path(f"{base}_perfect_depth.tiff")
    rgb = _full_size(raw.read_rgb(rgb_path), rgb_path, s)
    rgb_s = reference_resize(rgb, (s, s)).astype(np.uint8)
    parts = []
    if "d" in modality:
        depth = _full_size(raw.read_depth_tiff(depth_path), depth_path, s)
        if not np.all(np.isfinite(depth)):
            raise raw.DataFileError(
                depth_path, "non-finite depth: the reference protocol does not inpaint"
            )
        d = np.clip(depth - depth.mean(), -1, 1)
        parts.append(reference_resize(d, (s, s)).astype(d.dtype)[..., None])
    if "rgb" in modality:
        x = rgb_s.astype(np.float32) / 255.0
        x -= x.mean()
        parts.append(x)
    g = read_jacquard_grasps(grasp_file, scale=s / SOURCE_SIZE)
    if len(g.points) == 0:
        raise raw.DataFileError(grasp_file, "no grasp rectangle")
    return {
        "image": np.concatenate(parts, axis=-1).astype(np.float32),
        "gt_points": _truncating_identity(g.points, s // 2).astype(np.float64),
        "rgb": rgb_s,
        "name": stem,
    }


@dataclasses.dataclass
class ReferenceJacquard:
    """The views of a Jacquard folder in the reference's evaluation input (module doc).

    ``subset``: ``"all"`` every view; ``"val"`` what the reference's ``evaluate.py`` scores by
    default (``--split 0.9``, no ``--ds-shuffle``): the views from ``floor(0.9 n)`` on, in
    sorted order. ``eval_batches`` yields the batches ``hmt_jax.grasp.metric.evaluate_batches``
    takes (``image``, ``gt_points``, ``gt_count``, ``rgb``, ``index``, ``valid``)."""

    root: Path
    modality: str = "rgbd"
    output_size: int = 224
    subset: str = "all"
    train_fraction: float = 0.9
    eval_batch_size: int = 8

    def __post_init__(self):
        if self.subset not in ("all", "val"):
            raise ValueError(f"--subset {self.subset!r}: choose from ('val', 'all')")
        self.files = list_views(self.root)
        n = len(self.files)
        start = 0 if self.subset == "all" else int(np.floor(self.train_fraction * n))
        self.indices = np.arange(start, n)
        if len(self.indices) == 0:
            raise FileNotFoundError(
                f"{self.root}: {n} view(s), none in the reference's validation split"
            )
        self.names = [view_name(f) for f in self.files]

    @property
    def val_size(self) -> int:
        return len(self.indices)

    def eval_batches(self, pad_to_multiple: int = 1, batch_size: int | None = None):
        from hmt_jax.data.pipeline import EvalBatcher, pad_batch

        bs = batch_size or self.eval_batch_size
        bs = -(-bs // pad_to_multiple) * pad_to_multiple
        batcher = EvalBatcher()
        for start in range(0, len(self.indices), bs):
            elements = []
            for i in self.indices[start : start + bs]:
                v = load_view(self.files[i], self.output_size, self.modality)
                elements.append(
                    {
                        "image": v["image"],
                        "gt_points": v["gt_points"].astype(np.float32),
                        "gt_count": np.int32(len(v["gt_points"])),
                        "rgb": v["rgb"],
                        "index": np.int64(i),
                    }
                )
            batch = batcher(elements)
            n = len(elements)
            yield pad_batch(batch, -(-n // pad_to_multiple) * pad_to_multiple)
