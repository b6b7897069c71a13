"""cornell: the Cornell grasping dataset (Jiang, Moseson, Saxena 2011; Lenz et al. 2015).

Every ``pcdXXXXcpos.txt`` under the manual dir is one example: its RGB ``pcdXXXXr.png``, its
positive rectangles (read as GR-ConvNet's ``load_from_cornell_file``: NaN rectangles
skipped and counted), its negative rectangles ``pcdXXXXcneg.txt`` when present, and depth:
``pcdXXXXd.tiff`` when present (what the standard generation script writes, already
inpainted), else computed from the ``pcdXXXX.txt`` point cloud the way that script does
(pixel index -> row/col, the point's range in metres, holes inpainted with OpenCV's
Navier-Stokes method). Files are found by name anywhere below the manual dir, so both the
original layout (``01/`` ... ``10/``) and flat re-packagings work.

Object ids (for object-wise splits) come from the release's image-to-object mapping file
``processedData/z.txt`` (lines: image number, object id, category), or from a file
``object_ids.txt`` in the same form. Without either, every ``object_id`` is -1 and an
object-wise split refuses to run (image-wise splits are unaffected).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from hmt_jax.data import features, raw
from hmt_jax.data.builders import GraspBuilder
from hmt_jax.grasp.io import read_cornell_grasps

MAPPING_FILES = ("z.txt", "object_ids.txt")
_ID = re.compile(r"^(?:pcd)?(\d+)$")


def read_object_mapping(path: Path) -> tuple[dict[int, int], int]:
    """``z.txt`` / ``object_ids.txt`` -> ({image number: object id}, number of conflicting lines).

    The release's ``processedData/z.txt`` has one or more lines per image: the 4-digit image
    number, the object id, the object's category (then more). Repeated lines occur; as the
    public tools that read it, the first line of an image wins, and lines that disagree with
    it are counted. A line that does not parse raises naming file and line.
    """
    out, conflicts = {}, 0
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            m = _ID.match(parts[0])
            if len(parts) < 2 or m is None or not parts[1].lstrip("-").isdigit():
                raise ValueError(
                    f"{path}:{lineno}: expected '<image number> <object id> [category ...]', "
                    f"got {line.strip()!r}"
                )
            image, obj = int(m.group(1)), int(parts[1])
            if image in out:
                conflicts += out[image] != obj
                continue
            out[image] = obj
    return out, conflicts


class Builder(GraspBuilder, tfds.core.GeneratorBasedBuilder):
    """Cornell: 885 RGB-D images (640x480) of ~240 objects with hand-labelled grasp rectangles."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}
    MANUAL_DOWNLOAD_INSTRUCTIONS = """\
    Download the Cornell grasping dataset (the original page
    http://pr.cs.cornell.edu/grasping/rect_data/data.php is offline; the same files are
    mirrored, e.g. on Kaggle as "Cornell Grasp"). Extract the folders 01 ... 10 into the
    manual dir (any depth; files are found by name):

        <manual_dir>/<any>/pcdXXXXr.png       RGB image (required)
        <manual_dir>/<any>/pcdXXXXcpos.txt    positive grasp rectangles (required)
        <manual_dir>/<any>/pcdXXXXd.tiff      depth, or instead:
        <manual_dir>/<any>/pcdXXXX.txt        the point cloud (depth is computed from it)
        <manual_dir>/<any>/pcdXXXXcneg.txt    negative rectangles (optional)
        <manual_dir>/<any>/z.txt              image -> object id mapping, in the release's
                                              processedData.zip (optional; needed for
                                              object-wise splits; or object_ids.txt with
                                              lines "<image number> <object id>")
    """

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict(
                {
                    "image_id": tfds.features.Text(),  # "pcdXXXX"
                    "object_id": np.int32,  # from z.txt / object_ids.txt; -1 if unknown
                    "rgb": tfds.features.Image(shape=(None, None, 3)),
                    "depth": features.depth_feature(),  # metres (range of the point)
                    "depth_valid": features.valid_feature(),
                    "grasps": tfds.features.Tensor(shape=(None, 4, 2), dtype=np.float32),
                    # The corners as written in pcdXXXXcpos.txt: x, y.
                    "grasps_cornell": tfds.features.Tensor(
                        shape=(None, 4, 2), dtype=np.float64, encoding="bytes"
                    ),
                    "negative_grasps": tfds.features.Tensor(shape=(None, 4, 2), dtype=np.float32),
                }
            ),
            metadata=tfds.core.MetadataDict(),
            disable_shuffling=True,  # record i is the i-th example (see hmt_jax.data.builders)
            homepage="http://pr.cs.cornell.edu/grasping/rect_data/data.php",
        )

    def _split_generators(self, dl_manager):
        manual = self._check_manual_dir(dl_manager)
        files: dict[str, Path] = {}
        for p in manual.rglob("*"):
            if p.is_file() and (p.name.startswith("pcd") or p.name in MAPPING_FILES):
                if p.name in files:
                    raise ValueError(f"cornell: {p} and {files[p.name]} have the same name")
                files[p.name] = p
        ids = sorted(n[: -len("cpos.txt")] for n in files if n.endswith("cpos.txt"))
        if not ids:
            raise FileNotFoundError(
                f"cornell: no pcdXXXXcpos.txt under {manual}.\n{self.MANUAL_DOWNLOAD_INSTRUCTIONS}"
            )
        return {"train": self._generate_examples(ids, files)}

    def _depth(self, image_id: str, files: dict[str, Path], shape) -> tuple:
        tiff = files.get(f"{image_id}d.tiff")
        if tiff is not None:
            d = raw.read_depth_tiff(tiff)
            self.summary.count("depth_from_tiff")
            src = tiff
        else:
            pcd = files.get(f"{image_id}.txt")
            if pcd is None:
                where = files[f"{image_id}cpos.txt"].parent
                raise raw.DataFileError(
                    where / f"{image_id}.txt", f"no depth: neither this nor {image_id}d.tiff found"
                )
            d = raw.read_cornell_pcd(pcd, shape)
            self.summary.count("depth_from_point_cloud")
            src = pcd
        if d.shape != tuple(shape):
            raise raw.DataFileError(src, f"depth is {d.shape}, RGB is {tuple(shape)}")
        return raw.prepare_depth(d, src)

    def _example(self, image_id: str, files: dict[str, Path], objects: dict[int, int]) -> dict:
        cpos = files[f"{image_id}cpos.txt"]
        g = read_cornell_grasps(cpos, on_error="skip")
        self.summary.skip_lines(g.skipped)
        if len(g.points) == 0:
            raise raw.DataFileError(cpos, "no valid grasp rectangle")
        rgb_path = files.get(f"{image_id}r.png")
        if rgb_path is None:
            raise raw.DataFileError(f"{image_id}r.png", "file not found")
        rgb = raw.read_rgb(rgb_path)
        depth, valid = self._depth(image_id, files, rgb.shape[:2])
        neg = np.zeros((0, 4, 2), np.float32)
        if f"{image_id}cneg.txt" in files:
            n = read_cornell_grasps(files[f"{image_id}cneg.txt"], on_error="skip")
            self.summary.skip_lines(n.skipped)
            neg = n.points.astype(np.float32)
        number = int(_ID.match(image_id).group(1))
        return {
            "image_id": image_id,
            "object_id": objects.get(number, -1),
            "rgb": raw.encode_png(rgb),
            "depth": depth,
            "depth_valid": valid,
            "grasps": g.points.astype(np.float32),
            "grasps_cornell": g.native,
            "negative_grasps": neg,
        }

    def _generate_examples(self, ids: list[str], files: dict[str, Path]):
        objects: dict[int, int] = {}
        mapping = next((files[n] for n in MAPPING_FILES if n in files), None)
        if mapping is not None:
            objects, conflicts = read_object_mapping(mapping)
            self.info.metadata["object_mapping"] = str(mapping.name)
            if conflicts:
                self.summary.count("object_mapping_conflicts", conflicts)
        else:
            self.info.metadata["object_mapping"] = None
        image_ids, object_ids = [], []
        for image_id in ids:
            if _ID.match(image_id) is None:
                self.summary.skip(files[f"{image_id}cpos.txt"], "not a pcdXXXX name")
                continue
            try:
                ex = self._example(image_id, files, objects)
            except raw.DataFileError as e:
                self.summary.skip(e.path, e.reason)
                continue
            key = self.summary.written
            self.summary.written += 1
            self.summary.count("grasps", len(ex["grasps"]))
            if ex["object_id"] < 0:
                self.summary.count("no_object_id")
            image_ids.append(image_id)
            object_ids.append(int(ex["object_id"]))
            yield key, ex
        self._finish({"image_id": image_ids, "object_id": object_ids, "groups": object_ids})
