"""Regenerate the ``dummy_data/`` folders of the cornell, jacquard and ocid_grasp builders.

    python data/make_dummy_data.py

Each holds a few tiny examples in the dataset's real on-disk format (file names, folder
layout, text formats, bit depths), with images smaller than the real ones to keep the
repository small: Cornell 80x60 (real 640x480), Jacquard 128x128 (real 1024x1024),
OCID-Grasp 160x120 (real 640x480). The pixels and grasps come from procedural scenes
(``hmt_jax.data.synthetic``), so the rectangles sit on objects. Some files carry the quirks
the builders must handle: a Cornell rectangle with NaN corners, a Cornell image whose depth
comes from its point cloud and one from a ``d.tiff``, Jacquard CRLF line ends and stereo
holes (-1), OCID zero-depth holes and OCID's corner order (jaw edge first).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np

from hmt_jax.data import raw
from hmt_jax.data.synthetic import SceneConfig, SceneGenerator
from hmt_jax.grasp.geometry import points_to_grasp

HERE = Path(__file__).resolve().parent
LZW = [cv2.IMWRITE_TIFF_COMPRESSION, 5]  # Jacquard's TIFFs are LZW-compressed


def _scene(seed: int, n_obj: int, size: int, size_px, index: int):
    gen = SceneGenerator(SceneConfig("dummy", n_obj, 1, size_px, image_size=size, seed=seed))
    return gen.scene(index)


def _cropped_scene(seed, n_obj, size, size_px, index, rows, cols, min_rects=3):
    """The first scene from ``index`` on whose (rows, cols) crop keeps ``min_rects`` rectangles."""
    for i in range(index, index + 100):
        s = _crop(_scene(seed, n_obj, size, size_px, i), rows, cols)
        if len(s.points) >= min_rects:
            return s
    raise RuntimeError("no scene with enough rectangles in the crop")


def _crop(scene, rows: int, cols: int):
    """Top-left (rows, cols) of a scene, keeping the rectangles wholly inside."""
    keep = (scene.points[..., 0].max(-1) < rows - 1) & (scene.points[..., 1].max(-1) < cols - 1)
    return dataclasses.replace(
        scene,
        rgb=scene.rgb[:rows, :cols],
        depth=scene.depth[:rows, :cols],
        labels=scene.labels[:rows, :cols],
        points=scene.points[keep],
        grasp_object=scene.grasp_object[keep],
    )


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _cornell_rects(points: np.ndarray) -> str:
    # Cornell files list the 4 corners as "x y" (column, row), one per line.
    return "".join(f"{c:.2f} {r:.2f}\n" for rect in points for r, c in rect)


def cornell(out: Path) -> None:
    # (image number, depth source); z.txt below maps 100 and 101 to object 0, 102 to object 1.
    examples = [(100, "pcd"), (101, "tiff"), (102, "pcd")]
    for number, depth_kind in examples:
        s = _cropped_scene(7, 1, 96, (30, 45), 10 * number, 60, 80)
        d = out / "01"
        stem = d / f"pcd{number:04d}"
        _write_rgb(Path(f"{stem}r.png"), s.rgb)
        text = _cornell_rects(s.points[:6])
        if number == 102:
            text += "nan nan\n10.0 10.0\n12.0 12.0\n10.0 12.0\n"  # skipped by the reader
        Path(f"{stem}cpos.txt").write_text(text)
        Path(f"{stem}cneg.txt").write_text(_cornell_rects(s.points[6:8][:, [1, 2, 3, 0]]))
        if depth_kind == "tiff":
            depth, _ = raw.prepare_depth(s.depth, "dummy")
            cv2.imwrite(f"{stem}d.tiff", depth.astype(np.float32), LZW)
        else:
            # PCD v.7 ASCII: x y z (mm) rgb index; pixels without a point are simply absent.
            h, w = s.depth.shape
            rows, cols = np.nonzero(s.depth > 0)
            rng = np.random.default_rng(number)
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            lines = [
                "# .PCD v.7 - Point Cloud Data file format",
                "FIELDS x y z rgb index",
                "SIZE 4 4 4 4 4",
                "TYPE F F F F U",
                "COUNT 1 1 1 1 1",
                f"WIDTH {len(rows)}",
                "HEIGHT 1",
                "VIEWPOINT 0 0 0 1 0 0 0",
                f"POINTS {len(rows)}",
                "DATA ascii",
            ]
            for r, c in zip(rows, cols, strict=True):
                xyz = direction * s.depth[r, c] * 1000.0  # range = |xyz|
                lines.append(f"{xyz[0]:.1f} {xyz[1]:.1f} {xyz[2]:.1f} 0 {r * w + c}")
            Path(f"{stem}.txt").write_text("\n".join(lines) + "\n")
    # As the release's processedData/z.txt: 4-digit image number, object id, category; the
    # release repeats lines.
    (out / "processedData").mkdir()
    (out / "processedData" / "z.txt").write_text(
        "0100 0 mug blue\n0100 0 mug blue\n0101 0 mug blue\n0102 1 box red\n"
    )


def jacquard(out: Path) -> None:
    for obj_i, obj in enumerate(
        ("1a2b3c4d5e6f70819a2b3c4d5e6f7081", "fedcba98765432100123456789abcdef")
    ):
        for k in range(2):
            s = _scene(11 + obj_i, 1, 128, (50, 80), k)
            d = out / "Samples" / obj
            base = d / f"{k}_{obj}"
            _write_rgb(Path(f"{base}_RGB.png"), s.rgb)
            perfect, _ = raw.prepare_depth(s.depth, "dummy")
            stereo = np.where(s.depth > 0, s.depth + 0.8, -1.0).astype(np.float32)
            cv2.imwrite(f"{base}_perfect_depth.tiff", perfect + 0.8, LZW)
            cv2.imwrite(f"{base}_stereo_depth.tiff", stereo, LZW)
            cv2.imwrite(f"{base}_mask.png", np.where(s.labels > 0, 255, 0).astype(np.uint8))
            centre, angle, length, width = points_to_grasp(s.points, integer_center=False)
            # Jacquard: x;y;theta in degrees (flipped sign); opening; jaw, CRLF line ends.
            lines = [
                f"{c[1]:.4f};{c[0]:.4f};{-a * 180 / np.pi:.4f};{length_:.4f};{w_:.4f}"
                for c, a, length_, w_ in zip(centre, angle, length, width, strict=True)
            ]
            Path(f"{base}_grasps.txt").write_bytes(("\r\n".join(lines) + "\r\n").encode())


def ocid(out: Path) -> None:
    seqs = ["ARID20/table/top/seq01", "YCB10/floor/bottom/seq02"]
    split = {"training_0": [], "validation_0": []}
    for si, seq in enumerate(seqs):
        for k in range(2):
            s = _cropped_scene(21 + si, 3, 224, (40, 70), 10 * k, 120, 160)
            name = f"result_2018-08-2{si}-10-0{k}-00.png"
            stem = name[:-4]
            d = out / seq
            _write_rgb(d / "rgb" / name, s.rgb)
            mm = np.round(s.depth * 1000).astype(np.uint16)  # zeros are the sensor's holes
            (d / "depth").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / "depth" / name), mm)
            classes = np.array([0, 1 + 7 * si, 8, 26], np.uint8)  # label k -> an OCID class id
            (d / "seg_mask_labeled_combi").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / "seg_mask_labeled_combi" / name), classes[s.labels])
            (d / "Annotations").mkdir(parents=True, exist_ok=True)
            # OCID-Grasp lists the jaw edge first (opening along p1->p2): start at p3.
            ocid_pts = s.points[:, [3, 0, 1, 2]]
            (d / "Annotations" / f"{stem}.txt").write_text(_cornell_rects(ocid_pts))
            for obj in np.unique(s.grasp_object):
                cdir = d / "Annotations_per_class" / stem / str(int(classes[obj + 1]))
                cdir.mkdir(parents=True, exist_ok=True)
                rects = ocid_pts[s.grasp_object == obj]
                with open(cdir / f"{stem}.txt", "a") as f:
                    f.write(_cornell_rects(rects))
            split["training_0" if k == 0 or si == 0 else "validation_0"].append(f"{seq},{name}")
    (out / "data_split").mkdir(parents=True, exist_ok=True)
    for name, lines in split.items():
        (out / "data_split" / f"{name}.txt").write_text("\n".join(lines) + "\n")


def main() -> None:
    for name, fn in (("cornell", cornell), ("jacquard", jacquard), ("ocid_grasp", ocid)):
        out = HERE / name / "dummy_data"
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        fn(out)
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        print(f"{out}: {sum(1 for p in out.rglob('*') if p.is_file())} files, {size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
