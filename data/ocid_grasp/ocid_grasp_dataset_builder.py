"""ocid_grasp: OCID-Grasp (Ainetter & Fraundorfer, ICRA 2021), grasps on the OCID clutter scenes.

The examples are the images listed in ``data_split/*.txt`` (lines ``<sequence>,<file>.png``;
their union is the released selection). For each: ``<sequence>/rgb/<file>``, the 16-bit
depth ``<sequence>/depth/<file>`` in millimetres (stored in metres; zero readings inpainted
and flagged in ``depth_valid``), the rectangles of ``<sequence>/Annotations/<stem>.txt``
(4-line ``x y`` blocks read by ``hmt_jax.grasp.io.read_ocid_grasps``, corners then put in
GR-ConvNet's order, see :func:`ocid_to_gr_order`), each rectangle's object class
from ``Annotations_per_class/<stem>/<class id>/<stem>.txt`` (-1 where a rectangle appears in
no per-class file; counted), and the class-labelled mask ``seg_mask_labeled_combi/<file>``.
Which split files list an image is kept in ``data_split``.

OCID scenes grow object by object within a sequence, so object-wise splits keep whole
sequences apart (``metadata["groups"]`` is the sequence index; ``object_id`` is -1: an
image shows many objects).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from hmt_jax.data import features, raw
from hmt_jax.data.builders import GraspBuilder
from hmt_jax.grasp.io import read_ocid_grasps

# The 31 OCID-Grasp classes (0 is the background of the segmentation masks), after
# grasp_det_seg_cnn's ``OCID_class_dict.cls_names``.
CLASS_NAMES = (
    "background",
    "apple",
    "ball",
    "banana",
    "bell_pepper",
    "binder",
    "bowl",
    "cereal_box",
    "coffee_mug",
    "flashlight",
    "food_bag",
    "food_box",
    "food_can",
    "glue_stick",
    "hand_towel",
    "instant_noodles",
    "keyboard",
    "kleenex",
    "lemon",
    "lime",
    "marker",
    "orange",
    "peach",
    "pear",
    "potato",
    "shampoo",
    "soda_can",
    "sponge",
    "stapler",
    "tomato",
    "toothpaste",
    "unknown",
)


def ocid_to_gr_order(points: np.ndarray) -> np.ndarray:
    """(M, 4, 2) corners in OCID-Grasp's order -> GR-ConvNet's (p0->p1 the gripper opening).

    OCID-Grasp writes the rectangle's jaw first: its opening runs along p1->p2, as both the
    dataset authors' loader (grasp_det_seg_cnn: opening |p2 - p1|, angle of p0->p1 minus
    90 degrees) and other public OCID loaders read it, while Cornell files and
    ``hmt_jax.grasp`` put the opening on p0->p1. Starting the corners at p1 turns one into
    the other without moving the rectangle.
    """
    return np.roll(points, -1, axis=-2)


def _key(native_rect: np.ndarray) -> tuple:
    """A rectangle's identity across the two annotation files: its corners as written."""
    return tuple(np.round(native_rect.reshape(-1), 3).tolist())


class Builder(GraspBuilder, tfds.core.GeneratorBasedBuilder):
    """OCID-Grasp: 1763 real cluttered-table RGB-D images (640x480) with 75k grasp rectangles."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}
    MANUAL_DOWNLOAD_INSTRUCTIONS = """\
    Download OCID_grasp.zip (link in https://github.com/stefan-ainetter/grasp_det_seg_cnn,
    "To prepare the dataset") and extract it so that the manual dir holds its content:

        <manual_dir>/data_split/*.txt          lines "<sequence>,<file>.png" (required)
        <manual_dir>/<sequence>/rgb/<file>.png               e.g. ARID20/table/top/seq05
        <manual_dir>/<sequence>/depth/<file>.png             16-bit, millimetres
        <manual_dir>/<sequence>/Annotations/<stem>.txt
        <manual_dir>/<sequence>/Annotations_per_class/<stem>/<class id>/<stem>.txt
        <manual_dir>/<sequence>/seg_mask_labeled_combi/<file>.png   (optional)

    (a manual dir holding a single OCID_grasp/ folder with that content works too).
    """

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict(
                {
                    "image_id": tfds.features.Text(),  # "<sequence>/<stem>"
                    "sequence": tfds.features.Text(),
                    "object_id": np.int32,  # -1: a scene has many objects (see docstring)
                    "rgb": tfds.features.Image(shape=(None, None, 3)),
                    "depth": features.depth_feature(),
                    "depth_valid": features.valid_feature(),
                    "seg_mask": tfds.features.Image(shape=(None, None, 1)),
                    "grasps": tfds.features.Tensor(shape=(None, 4, 2), dtype=np.float32),
                    "grasps_ocid": tfds.features.Tensor(
                        shape=(None, 4, 2), dtype=np.float64, encoding="bytes"
                    ),
                    "grasp_class": tfds.features.Tensor(shape=(None,), dtype=np.int32),
                    "data_split": tfds.features.Sequence(tfds.features.Text()),
                }
            ),
            metadata=tfds.core.MetadataDict(class_names=list(CLASS_NAMES)),
            disable_shuffling=True,  # record i is the i-th example (see hmt_jax.data.builders)
            homepage="https://github.com/stefan-ainetter/grasp_det_seg_cnn",
        )

    def _split_generators(self, dl_manager):
        manual = self._check_manual_dir(dl_manager)
        if not (manual / "data_split").is_dir() and (manual / "OCID_grasp").is_dir():
            manual = manual / "OCID_grasp"
        split_dir = manual / "data_split"
        if not split_dir.is_dir():
            raise FileNotFoundError(
                f"ocid_grasp: {split_dir} not found.\n{self.MANUAL_DOWNLOAD_INSTRUCTIONS}"
            )
        items: dict[tuple[str, str], list[str]] = {}
        for f in sorted(split_dir.glob("*.txt")):
            for lineno, line in enumerate(f.read_text().splitlines(), 1):
                if not line.strip():
                    continue
                parts = [p.strip() for p in line.split(",")]
                if len(parts) != 2 or not parts[1]:
                    raise ValueError(f"{f}:{lineno}: expected '<sequence>,<file>', got {line!r}")
                items.setdefault((parts[0], parts[1]), []).append(f.stem)
        if not items:
            raise FileNotFoundError(f"ocid_grasp: no image listed in {split_dir}/*.txt")
        return {"train": self._generate_examples(manual, items)}

    def _classes(self, seq_dir: Path, stem: str) -> dict[tuple, int]:
        out = {}
        per_class = seq_dir / "Annotations_per_class" / stem
        if not per_class.is_dir():
            return out
        for cdir in sorted(per_class.iterdir()):
            f = cdir / f"{stem}.txt"
            if not (cdir.is_dir() and cdir.name.isdigit() and f.is_file()):
                continue
            g = read_ocid_grasps(f, on_error="skip")
            for rect in g.native:
                out.setdefault(_key(rect), int(cdir.name))
        return out

    def _example(self, manual: Path, seq: str, name: str, splits: list[str]) -> dict:
        seq_dir = manual / seq
        stem = Path(name).stem
        ann = seq_dir / "Annotations" / f"{stem}.txt"
        if not ann.is_file():
            raise raw.DataFileError(ann, "file not found")
        g = read_ocid_grasps(ann, on_error="skip")
        self.summary.skip_lines(g.skipped)
        if len(g.points) == 0:
            raise raw.DataFileError(ann, "no valid grasp rectangle")
        rgb = raw.read_rgb(seq_dir / "rgb" / name)
        depth_path = seq_dir / "depth" / name
        depth, valid = raw.prepare_depth(raw.read_depth_png_mm(depth_path), depth_path)
        if depth.shape != rgb.shape[:2]:
            raise raw.DataFileError(depth_path, f"depth is {depth.shape}, RGB is {rgb.shape[:2]}")
        mask_path = seq_dir / "seg_mask_labeled_combi" / name
        if mask_path.is_file():
            mask = raw.read_gray(mask_path)
        else:
            mask = np.zeros(depth.shape, np.uint8)
            self.summary.count("seg_mask_missing")
        classes = self._classes(seq_dir, stem)
        grasp_class = np.array([classes.get(_key(r), -1) for r in g.native], np.int32)
        self.summary.count("grasps_without_class", int((grasp_class < 0).sum()))
        return {
            "image_id": f"{seq}/{stem}",
            "sequence": seq,
            "object_id": -1,
            "rgb": raw.encode_png(rgb),
            "depth": depth,
            "depth_valid": valid,
            "seg_mask": raw.encode_png(mask),
            "grasps": ocid_to_gr_order(g.points).astype(np.float32),
            "grasps_ocid": g.native,
            "grasp_class": grasp_class,
            "data_split": splits,
        }

    def _generate_examples(self, manual: Path, items: dict[tuple[str, str], list[str]]):
        sequences = sorted({seq for seq, _ in items})
        seq_index = {s: i for i, s in enumerate(sequences)}
        image_ids, groups = [], []
        for (seq, name), split_files in sorted(items.items()):
            try:
                ex = self._example(manual, seq, name, split_files)
            except raw.DataFileError as e:
                self.summary.skip(e.path, e.reason)
                continue
            key = self.summary.written
            self.summary.written += 1
            self.summary.count("grasps", len(ex["grasps"]))
            image_ids.append(ex["image_id"])
            groups.append(seq_index[seq])
            yield key, ex
        self.info.metadata["sequences"] = sequences
        self._finish({"image_id": image_ids, "object_id": [-1] * len(image_ids), "groups": groups})
