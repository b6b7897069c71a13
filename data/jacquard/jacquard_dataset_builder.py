"""jacquard: the Jacquard grasping dataset (Depierre et al., IROS 2018), read from a manual dir.

Every ``<k>_<object>_grasps.txt`` found anywhere under the manual dir is one example (a second
file of the same name, in a copy of the object folder, is skipped and named), with
its siblings ``<k>_<object>_RGB.png``, ``_perfect_depth.tiff`` or ``_stereo_depth.tiff``
(config ``perfect``, the default, or ``stereo``) and ``_mask.png``. Every grasp line is kept
as a rectangle (corner points as GR-ConvNet's ``load_from_jacquard_file`` at scale 1) and in
its native form ``x;y;theta_deg;opening;jaw``. Depth is float32 metres as stored; the stereo
map's invalid pixels (-1) are inpainted and flagged in ``depth_valid``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from hmt_jax.data import features, raw
from hmt_jax.data.builders import GraspBuilder
from hmt_jax.grasp.io import read_jacquard_grasps

SUFFIX = "_grasps.txt"


@dataclasses.dataclass
class JacquardConfig(tfds.core.BuilderConfig):
    depth: str = "perfect"  # "perfect" (rendered) or "stereo" (simulated stereo, with holes)


class Builder(GraspBuilder, tfds.core.GeneratorBasedBuilder):
    """Jacquard: 1024x1024 renders of ShapeNet objects with simulated grasp annotations."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}
    BUILDER_CONFIGS = [
        JacquardConfig(name="perfect", description="Rendered (perfect) depth.", depth="perfect"),
        JacquardConfig(name="stereo", description="Simulated stereo depth.", depth="stereo"),
    ]
    DEFAULT_CONFIG_NAME = "perfect"
    MANUAL_DOWNLOAD_INSTRUCTIONS = """\
    Register at https://jacquard.liris.cnrs.fr/ and download the dataset parts
    (Jacquard_Dataset_0.zip ... Jacquard_Dataset_11.zip, or the sample pack Samples.zip).
    Extract them into the manual dir, any folder depth, keeping each object folder intact:

        <manual_dir>/<any>/<object_id>/<k>_<object_id>_RGB.png
        <manual_dir>/<any>/<object_id>/<k>_<object_id>_perfect_depth.tiff
        <manual_dir>/<any>/<object_id>/<k>_<object_id>_stereo_depth.tiff
        <manual_dir>/<any>/<object_id>/<k>_<object_id>_mask.png
        <manual_dir>/<any>/<object_id>/<k>_<object_id>_grasps.txt

    Every *_grasps.txt under the manual dir becomes one example.
    """

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict(
                {
                    "image_id": tfds.features.Text(),  # "<k>_<object>"
                    "object": tfds.features.Text(),  # the object folder's hash name
                    "object_id": np.int32,  # index of ``object`` in the sorted object names
                    "rgb": tfds.features.Image(shape=(None, None, 3)),
                    "depth": features.depth_feature(),
                    "depth_valid": features.valid_feature(),
                    "mask": tfds.features.Image(shape=(None, None, 1)),
                    "grasps": tfds.features.Tensor(shape=(None, 4, 2), dtype=np.float32),
                    # x; y; theta (degrees); opening; jaw size, as in the file. Raw bytes:
                    # an unencoded float64 Tensor would be stored as float32.
                    "grasps_jacquard": tfds.features.Tensor(
                        shape=(None, 5), dtype=np.float64, encoding="bytes"
                    ),
                }
            ),
            metadata=tfds.core.MetadataDict(),
            disable_shuffling=True,  # record i is the i-th example (see hmt_jax.data.builders)
            homepage="https://jacquard.liris.cnrs.fr/",
        )

    def _split_generators(self, dl_manager):
        manual = self._check_manual_dir(dl_manager)
        files = sorted(manual.rglob(f"*{SUFFIX}"))
        if not files:
            raise FileNotFoundError(
                f"jacquard: no *{SUFFIX} under {manual}.\n{self.MANUAL_DOWNLOAD_INSTRUCTIONS}"
            )
        return {"train": self._generate_examples(files)}

    def _example(self, grasp_file: Path, objects: dict[str, int]) -> dict:
        stem = grasp_file.name[: -len(SUFFIX)]  # "<k>_<object>"
        obj = stem.split("_", 1)[1] if "_" in stem else stem
        g = read_jacquard_grasps(grasp_file, on_error="skip")
        self.summary.skip_lines(g.skipped)
        if len(g.points) == 0:
            raise raw.DataFileError(grasp_file, "no valid grasp rectangle")
        base = grasp_file.parent / stem
        rgb = raw.read_rgb(f"{base}_RGB.png")
        depth_path = f"{base}_{self.builder_config.depth}_depth.tiff"
        depth, valid = raw.prepare_depth(raw.read_depth_tiff(depth_path), depth_path)
        mask = raw.read_gray(f"{base}_mask.png")
        if rgb.shape[:2] != depth.shape or mask.shape != depth.shape:
            raise raw.DataFileError(
                base, f"sizes differ: RGB {rgb.shape[:2]}, depth {depth.shape}, mask {mask.shape}"
            )
        return {
            "image_id": stem,
            "object": obj,
            "object_id": objects[obj],
            "rgb": raw.encode_png(rgb),
            "depth": depth,
            "depth_valid": valid,
            "mask": raw.encode_png(mask),
            "grasps": g.points.astype(np.float32),
            "grasps_jacquard": g.native,
        }

    def _generate_examples(self, files: list[Path]):
        names = sorted({f.name[: -len(SUFFIX)].split("_", 1)[-1] for f in files})
        objects = {n: i for i, n in enumerate(names)}
        image_ids, object_ids = [], []
        first: dict[str, Path] = {}
        for f in files:
            stem = f.name[: -len(SUFFIX)]
            if stem in first:
                # Two copies of one view (an object folder extracted twice): an image-wise
                # split could put one in training and the other in validation.
                self.summary.skip(
                    f, f"same image id {stem!r} as {first[stem]} (a copy of its object folder?)"
                )
                continue
            first[stem] = f
            try:
                ex = self._example(f, objects)
            except raw.DataFileError as e:
                self.summary.skip(e.path, e.reason)
                continue
            key = self.summary.written
            self.summary.written += 1
            self.summary.count("grasps", len(ex["grasps"]))
            image_ids.append(ex["image_id"])
            object_ids.append(ex["object_id"])
            yield key, ex
        self.info.metadata["object_names"] = names
        self._finish({"image_id": image_ids, "object_id": object_ids, "groups": object_ids})
