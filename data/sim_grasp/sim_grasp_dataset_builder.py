"""sim_grasp: tabletop scenes of the PyBullet benchmark with physically tried grasp labels.

Every rectangle was executed by the benchmark's simulated Panda hand in a copy of the
settled scene: successes are ``grasps``, failures ``negatives`` (with their cause). The
generation is ``hmt_jax.data.sim_grasp`` (see its docstring); README.md lists the features.

Configs: ``isolated`` (one object per scene), ``light`` (5, default), ``moderate`` (10),
``heavy`` (20), ``smoke`` (3 small scenes, tests); ``<config>-<N>`` builds the first N
scenes of a config (a quick look, or a smoke run of training). Objects: the benchmark's
``pybullet-train`` set, or ``<name>/model.urdf`` folders in the manual dir. Build::

    from hmt_jax.data import prepare
    prepare("sim_grasp", data_dir="~/tensorflow_datasets", config="light", workers=2)
    prepare("sim_grasp", data_dir="~/tfds_ycb", manual_dir="../shared/data/ycb_objects")

Generation runs in ``workers`` processes (default: every core) and is resumable: each scene
is written to ``<data_dir>/downloads/sim_grasp_work/...`` as soon as it is done, and a
rerun after an interruption only generates the scenes that are missing there.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import multiprocessing
import os
import pickle
import time
import zlib
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from hmt_jax.cli import RunError, UserError
from hmt_jax.data import features
from hmt_jax.data import sim_grasp as sg
from hmt_jax.data.builders import GraspBuilder

log = logging.getLogger(__name__)


@dataclasses.dataclass
class SimGraspConfig(tfds.core.BuilderConfig):
    gen: sg.GenConfig | None = None


def _config(name: str, description: str) -> SimGraspConfig:
    return SimGraspConfig(name=name, description=description, gen=sg.config_for(name))


_WORKER: sg.SceneWorker | None = None  # one per generating process


def _init_worker(cfg: sg.GenConfig, objects_dir: str | None) -> None:
    global _WORKER
    _WORKER = sg.SceneWorker(cfg, objects_dir)


def _generate_chunk(indices: list[int]) -> list[dict]:
    return [_WORKER.generate(i) for i in indices]


def _check_spawnable(workers: int) -> None:
    """Raises if spawned workers cannot start: each re-runs the main script from its file,
    and a script read from stdin (``python - <<EOF``) has none ('<stdin>')."""
    import sys

    main = getattr(sys.modules.get("__main__"), "__file__", None)
    if main is not None and not Path(main).is_file():
        raise UserError(
            f"sim_grasp: cannot start {workers} generation workers: each re-runs the main "
            f"script, and {main!r} is no file (a script from stdin?): save the script to a "
            "file, or build with workers=1"
        )


def _scene_path(work: Path, index: int, suffix: str) -> Path:
    return Path(work) / f"scene_{index:06d}.{suffix}"


def _save(work: Path, result: dict) -> None:
    """Writes a scene's example (``.pkl``) and then its counts (``.json``, the marker that
    the scene is done); each write is atomic, so an interruption leaves no half scene."""
    i, ex = result["index"], result["example"]
    side = {
        "index": i,
        "counts": result["counts"],
        "image_id": ex["image_id"],
        "object_id": int(ex["object_id"]),
        "objects": len(ex["object_name"]),
        "grasps": len(ex["grasps"]),
        "negatives": len(ex["negatives"]),
    }
    for suffix, data in (
        # zlib level 1: a raw 480 x 480 depth map is 0.9 MB, compressed ~30 kB.
        ("pkl", zlib.compress(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL), 1)),
        ("json", json.dumps(side).encode()),
    ):
        path = _scene_path(work, i, suffix)
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)


def _load(work, index: int) -> dict:
    return pickle.loads(zlib.decompress(_scene_path(work, index, "pkl").read_bytes()))


def _kept(side: dict) -> bool:
    """Is a scene written? Not without an object on the table or a successful grasp."""
    return side["objects"] > 0 and side["grasps"] > 0


def _beam_scene(index: int, cfg: sg.GenConfig, objects_dir: str | None, work: str):
    """Beam: scene ``index`` from the work folder, generated there first if missing
    (one physics client per Beam worker process) -> [(index, example)] or [] if skipped."""
    if not _scene_path(work, index, "json").is_file():
        if _WORKER is None or _WORKER.cfg != cfg:
            _init_worker(cfg, objects_dir)
        _save(Path(work), _WORKER.generate(index))
    result = _load(work, index)
    side = json.loads(_scene_path(work, index, "json").read_text())
    return [(index, result["example"])] if _kept(side) else []


class Builder(GraspBuilder, tfds.core.GeneratorBasedBuilder):
    """Benchmark scenes (RGB, depth in metres, segmentation) with physics-tried rectangles."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}
    BUILDER_CONFIGS = [
        _config("light", "Light clutter: 5 objects per scene, 1000 scenes."),
        _config("isolated", "One object per scene, 2 scenes per training object."),
        _config("moderate", "Moderate clutter: 10 objects per scene, 500 scenes."),
        _config("heavy", "Heavy clutter: 20 objects per scene, 300 scenes."),
        _config("smoke", "3 scenes of 2 objects, a few trials each (tests)."),
        _config(
            "geometric",
            "2000 frames of light, packed and pile scenes cleared one object at a time, "
            "labelled where the planner's fit and the hand's clearance pass (no trials).",
        ),
        _config("geometric_smoke", "4 frames of 3-object scenes, geometric labels (tests)."),
    ]
    DEFAULT_CONFIG_NAME = "light"
    MANUAL_DOWNLOAD_INSTRUCTIONS = (
        "Optional. Without a manual dir the scenes use the benchmark's pybullet-train objects "
        "(pybullet_data). To build on other objects, pass a folder of <name>/model.urdf "
        "object folders (the YCB layout of ../shared/data/ycb_objects) as the manual dir, "
        "and a data dir of its own (the configs have the same names)."
    )

    def __init__(self, *args, config=None, workers: int | None = None, **kwargs):
        if isinstance(config, str) and config not in {c.name for c in self.BUILDER_CONFIGS}:
            gen = sg.config_for(config)  # "<config>-<N>": the first N scenes (or ValueError)
            config = SimGraspConfig(
                name=gen.name, description=f"The first {gen.num_scenes} scenes of {gen.base}.",
                gen=gen,
            )  # fmt: skip
        self.workers = workers if workers is not None else (os.cpu_count() or 1)
        if self.workers < 1:
            raise ValueError(f"sim_grasp: workers {self.workers}: must be >= 1")
        super().__init__(*args, config=config, **kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        from hmt_jax.sim.gripper import CAUSES

        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict(
                {
                    "image_id": tfds.features.Text(),
                    "scene_index": np.int32,
                    # The scene's object (isolated) or object pool (clutter): see README.md.
                    "object_id": np.int32,
                    "rgb": tfds.features.Image(shape=(None, None, 3)),
                    "depth": features.depth_feature(),
                    "depth_valid": features.valid_feature(),
                    "mask": tfds.features.Image(shape=(None, None, 1)),
                    "grasps": tfds.features.Tensor(shape=(None, 4, 2), dtype=np.float32),
                    "grasp_object": tfds.features.Tensor(shape=(None,), dtype=np.int32),
                    "grasp_world": tfds.features.Tensor(shape=(None, 5), dtype=np.float32),
                    "negatives": tfds.features.Tensor(shape=(None, 4, 2), dtype=np.float32),
                    "negative_object": tfds.features.Tensor(shape=(None,), dtype=np.int32),
                    "negative_world": tfds.features.Tensor(shape=(None, 5), dtype=np.float32),
                    "negative_cause": tfds.features.Tensor(shape=(None,), dtype=np.int32),
                    "object_name": tfds.features.Sequence(tfds.features.Text()),
                    "object_number": tfds.features.Tensor(shape=(None,), dtype=np.int32),
                }
            ),
            metadata=tfds.core.MetadataDict(
                causes=list(CAUSES), jaw_sizes_m=list(sg.JAW_SIZES_M), image_size=sg.IMAGE_SIZE
            ),
            disable_shuffling=True,  # record order = scene order (see hmt_jax.data.builders)
        )

    def _objects_dir(self, dl_manager) -> str | None:
        """The manual dir when one was given (tfds' default ``downloads/manual`` only when it
        holds something), else None: the pybullet-train objects."""
        manual = getattr(dl_manager, "_manual_dir", None)
        default = Path(dl_manager.download_dir) / "manual"
        if manual is None:
            return None
        manual = Path(manual)
        if manual == default and not (manual.is_dir() and any(manual.iterdir())):
            return None
        return str(manual)

    def _download_and_prepare(self, dl_manager, download_config):
        # Under Beam (a beam_runner or beam_options in the download config) the scenes are
        # generated by the pipeline's workers; the summary is read back from the work folder.
        self._beam = bool(download_config.beam_runner or download_config.beam_options)
        super()._download_and_prepare(dl_manager, download_config)
        if self._beam:  # the pipeline has run: every scene's counts are in the work folder
            self._summarise(self._work)

    def _split_generators(self, dl_manager):
        objects_dir = self._objects_dir(dl_manager)
        gen = self.builder_config.gen
        specs = sg.train_objects(objects_dir)  # raises naming a bad manual dir
        work = (
            Path(dl_manager.download_dir)
            / "sim_grasp_work"
            / f"{gen.family}_seed{gen.seed}_{sg.objects_digest(specs)}_v{self.VERSION}"
        )
        work.mkdir(parents=True, exist_ok=True)
        self._objects, self._work = (objects_dir, specs), work
        if getattr(self, "_beam", False):
            beam = tfds.core.lazy_imports.apache_beam
            self._generation = {"runner": "beam"}
            pending = self._pending(work)
            self.summary.notes["resumed_scenes"] = gen.num_scenes - len(pending)
            examples = beam.Create(list(range(gen.num_scenes))) | "scenes" >> beam.FlatMap(
                _beam_scene, cfg=gen, objects_dir=objects_dir, work=str(work)
            )
            return {"train": examples}
        return {"train": self._generate_examples(work)}

    def _pending(self, work: Path) -> list[int]:
        n = self.builder_config.gen.num_scenes
        return [i for i in range(n) if not _scene_path(work, i, "json").is_file()]

    def _run_pending(self, work: Path, pending: list[int]) -> None:
        gen = self.builder_config.gen
        objects_dir = self._objects[0]
        workers = min(self.workers, len(pending))
        t0 = time.perf_counter()
        pool = worker = None
        if workers <= 1:
            worker = sg.SceneWorker(gen, objects_dir)
            results = map(worker.generate, pending)
        else:
            _check_spawnable(workers)
            # Not fork: a forked physics client or OpenCV thread pool can hang in the child.
            # An executor, not multiprocessing.Pool: a Pool replaces a worker that dies while
            # starting with another that dies alike, forever; an executor reports it.
            pool = concurrent.futures.ProcessPoolExecutor(
                workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(gen, objects_dir),
            )
            # Whole builds per worker: the frames of one build reuse its settled scene.
            step = max(1, gen.frames)
            chunks = [pending[i : i + step] for i in range(0, len(pending), step)]
            futures = [pool.submit(_generate_chunk, c) for c in chunks]
            results = (r for f in concurrent.futures.as_completed(futures) for r in f.result())
        try:
            try:
                for done, r in enumerate(results, 1):
                    _save(work, r)
                    if done % 10 == 0 or done == len(pending):
                        log.info(
                            "sim_grasp/%s: %d of %d scenes generated (%.1f s)",
                            gen.name, done, len(pending), time.perf_counter() - t0,
                        )  # fmt: skip
            except concurrent.futures.BrokenExecutor as e:
                kept = len(pending) - len(self._pending(work))
                raise RunError(
                    f"sim_grasp: a generation worker process died ({e}); {kept} scene(s) "
                    f"generated before are kept in {work}: rerun to continue, or build with "
                    "workers=1 to see the worker's error in this process"
                ) from None
        finally:
            if pool is not None:
                # Kills what still runs (an interrupted build): nothing of a scene is saved
                # until it is whole.
                for p in list(getattr(pool, "_processes", {}).values()):
                    p.terminate()
                pool.shutdown(wait=True, cancel_futures=True)
            if worker is not None:
                worker.close()
        self._generation = {"workers": workers, "scenes": len(pending)}
        self._generation["wall_s"] = time.perf_counter() - t0

    def _generate_examples(self, work: Path):
        gen = self.builder_config.gen
        pending = self._pending(work)
        self._generation = {"workers": 0, "scenes": 0, "wall_s": 0.0}
        if pending:
            self._run_pending(work, pending)
        self.summary.notes["resumed_scenes"] = gen.num_scenes - len(pending)
        for i in range(gen.num_scenes):
            side = json.loads(_scene_path(work, i, "json").read_text())
            if _kept(side):
                yield i, _load(work, i)["example"]
        self._summarise(work)

    def _summarise(self, work: Path) -> None:
        """The build summary and per-record metadata, from the scenes' counts in ``work``."""
        gen = self.builder_config.gen
        self.summary.notes["generation"] = self._generation
        self.summary.notes["objects"] = self._objects[0] or "pybullet-train"
        for key in ("negatives_in_skipped_scenes", "scenes_without_object"):
            self.summary.count(key, 0)
        records = {"image_id": [], "object_id": [], "groups": [], "scene_index": []}
        for i in range(gen.num_scenes):
            side = json.loads(_scene_path(work, i, "json").read_text())
            for k, v in side["counts"].items():
                self.summary.count(k, v)
            if not side["objects"]:
                self.summary.count("scenes_without_object")
                self.summary.skip(side["image_id"], "no object on the table")
            elif not side["grasps"]:
                self.summary.count("negatives_in_skipped_scenes", side["negatives"])
                if gen.labels == "geometric":
                    n = side["counts"]["candidates"]
                    self.summary.skip(side["image_id"], f"no clear grasp among {n} candidates")
                else:
                    trials = side["counts"]["trials"]
                    self.summary.skip(side["image_id"], f"no successful grasp in {trials} trials")
            else:
                records["image_id"].append(side["image_id"])
                records["object_id"].append(side["object_id"])
                records["groups"].append(side["object_id"])
                records["scene_index"].append(i)
                self.summary.written += 1
        self.info.metadata["object_names"] = [s.name for s in self._objects[1]]
        self.info.metadata["pools"] = len(sg.pools(self._objects[1], gen))
        self._finish(records)
