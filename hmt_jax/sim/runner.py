"""The benchmark loop: scenes cleared grasp by grasp, in one or several processes.

A scene is built (``scenes.build_scene``), then until the table is clear or
``max_failures`` attempts in a row have failed: the camera renders a frame, the policy
proposes a grasp, the gripper executes it, a lifted object leaves the scene, objects pushed
out of the workspace are removed (lost). ``isolated`` scenes get one attempt each (the
paper's protocol: N trials per object, success rate = successes / trials).

Every scene depends on ``(scenario, seed, index)`` only: it is built in a reset world, and
the camera noise and the random policy draw from the scene's own streams, so a worker
process computes exactly what the main process would; results are gathered in scene order.
Only the wall-clock timings differ between runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import multiprocessing
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from hmt_jax import cli
from hmt_jax.files import atomic_write_text
from hmt_jax.sim.camera import CameraConfig, render, side_view
from hmt_jax.sim.gripper import CAUSES, STROKE_M, Gripper, GripperConfig
from hmt_jax.sim.policies import PLANNERS, Observation, Policy, make_policy, policy_name
from hmt_jax.sim.scenes import (
    SCENARIOS,
    TIME_STEP,
    build_scene,
    moved,
    object_set,
    poses,
    remove_lost,
    scene_rng,
    settle,
)

# Stream numbers of a scene's random generators (scene layout is stream 0).
NOISE_STREAM, POLICY_STREAM = 1, 2
GIF_SIZE = (240, 180)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    scenario: str = "isolated"
    objects: str = "pybullet"  # an object set name (scenes.OBJECT_SETS) ...
    objects_dir: str | None = None  # ... or a folder of <name>/model.urdf (wins)
    policy: str = "analytic"
    planner: str = "antipodal"  # how a network's grasps are chosen (policies.NetworkPolicy)
    trials: int = 20  # isolated: scenes (one attempt each) per object
    scenes: int = 10  # the other scenarios: scenes to clear
    num_objects: int | None = None  # objects per scene (default: the scenario's)
    seed: int = 0
    max_failures: int = 4  # a scene ends after this many failed attempts in a row
    depth_noise: bool = False
    camera: CameraConfig = CameraConfig()
    gripper: GripperConfig = GripperConfig()

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise ValueError(f"--scenario {self.scenario!r}: choose from {tuple(SCENARIOS)}")
        if self.planner not in PLANNERS:
            raise ValueError(f"--planner {self.planner!r}: choose from {PLANNERS}")
        for name in ("trials", "scenes", "max_failures"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be >= 1")
        if self.num_objects is not None and self.num_objects < 1:
            raise ValueError(f"--num-objects {self.num_objects}: must be >= 1")
        if self.camera.noise != self.depth_noise:
            object.__setattr__(
                self, "camera", dataclasses.replace(self.camera, noise=self.depth_noise)
            )

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def sim_config_from_args(args, **fields) -> SimConfig:
    """A SimConfig from parsed command-line flags named as its fields, then ``fields``.

    Each tool (``python -m hmt_jax.sim``, ``python -m hmt_jax.experiments sim``,
    benchmarks/sim_bench.py) exposes the flags it needs; those it lacks keep SimConfig's
    defaults. ``--camera-height`` / ``--camera-crop``, where present, make the camera."""
    names = {f.name for f in dataclasses.fields(SimConfig)} - {"camera", "gripper"}
    values = {name: getattr(args, name) for name in names if hasattr(args, name)}
    if hasattr(args, "camera_height"):
        values["camera"] = CameraConfig(height_m=args.camera_height, crop_m=args.camera_crop)
    return SimConfig(**{**values, **fields})


# --------------------------------------------------------------------------- one process


class Worker:
    """One physics client, the gripper, the policy and the objects: runs whole scenes."""

    def __init__(self, config: SimConfig, policy: Policy | None = None):
        import pybullet as p

        self.config = config
        self.objects = object_set(config.objects, config.objects_dir)
        self.policy = (
            policy
            if policy is not None
            else make_policy(config.policy, gripper=config.gripper, planner=config.planner)
        )
        self.client = p.connect(p.DIRECT)
        self.gripper = Gripper(self.client, config.gripper)
        self.camera = config.camera.camera_model()

    def close(self) -> None:
        import pybullet as p

        p.disconnect(physicsClientId=self.client)

    def run_scene(self, index: int, figures: int = 0, gif: int = 0) -> dict:
        """Builds and clears scene ``index``; -> its record (attempts, counts, timings) and,
        for the first ``figures`` / ``gif`` attempts, images (popped by the caller)."""
        cfg = self.config
        t0 = time.perf_counter()
        state = build_scene(self.client, cfg.scenario, self.objects, cfg.seed, index,
                            cfg.num_objects)  # fmt: skip
        build_s = time.perf_counter() - t0
        self.gripper.load()
        self.gripper.park()
        noise_rng = scene_rng(cfg.scenario, cfg.seed, index, NOISE_STREAM)
        policy_rng = scene_rng(cfg.scenario, cfg.seed, index, POLICY_STREAM)
        attempts, images, frames = [], [], []
        failures, removed = 0, 0
        self.policy.reset()
        max_attempts = 1 if cfg.scenario == "isolated" else None
        while state.bodies and failures < cfg.max_failures:
            if max_attempts is not None and len(attempts) >= max_attempts:
                break
            k = len(attempts)
            frame, prop, timing = self._observe(state, noise_rng, policy_rng)
            isolated_name = state.placed[0] if cfg.scenario == "isolated" else None
            record = {"scene": index, "attempt": k, "object": isolated_name, "success": False}
            if prop is None:
                record.update(cause="no grasp", grasp_px=None, grasp_world=None)
                record.update(target=None, hit=None)
                record.update(sim_s=0.0, timing=timing)
                attempts.append(record)
                failures += 1
                continue
            gif_frames = None
            if gif and index < gif and k < gif:
                gif_frames = []
                frames.append(gif_frames)
            want_image = figures and index < figures and k < figures
            out = self._attempt(state, frame, prop, record, timing, gif_frames, want_image)
            removed += len(out.lifted)
            failures = 0 if out.success else failures + 1
            attempts.append(record)
            if want_image:
                images.append(dict(rgb=frame.rgb, depth=frame.depth, corners=prop.corners,
                                   side=out.side_view, record=record))  # fmt: skip
        if not state.bodies:
            ended = "clear"
        elif failures >= cfg.max_failures:
            ended = "failures"
        else:
            ended = "single attempt"
        return {
            "scene": index,
            "placed": state.placed,
            "removed": removed,
            "lost": state.lost,
            "skipped": state.skipped,
            "remaining": list(state.bodies.values()),
            "attempts": attempts,
            "ended": ended,
            "build_s": build_s,
            "settle_sim_s": state.settle_s,
            "_images": images,
            "_frames": [f for f in frames if f],
        }

    def _observe(self, state, noise_rng, policy_rng):
        """A frame of the scene and the policy's proposal for it (None: no grasp), timed."""
        t = _clock()
        frame = render(self.client, self.config.camera, noise_rng)
        render_s, render_cpu = _since(t)
        obs = Observation(frame.rgb, frame.depth, frame.seg, self.camera, list(state.bodies))
        t = _clock()
        prop = self.policy.propose(obs, policy_rng)
        policy_s, policy_cpu = _since(t)
        timing = dict(render_s=render_s, policy_s=policy_s, physics_s=0.0)
        timing.update(render_cpu_s=render_cpu, policy_cpu_s=policy_cpu, physics_cpu_s=0.0)
        return frame, prop, timing

    def _attempt(self, state, frame, prop, record, timing, gif_frames, want_image):
        """Executes ``prop`` on the scene (lifted objects leave it, the rest settle) and fills
        ``record`` and ``timing``; -> the gripper's outcome. ``gif_frames``: a list that gets
        the attempt's side views (None: no GIF of it)."""
        c = self.client
        r, col = (int(round(v)) for v in prop.center)
        h, w = frame.seg.shape
        target = int(frame.seg[min(max(r, 0), h - 1), min(max(col, 0), w - 1)])
        if gif_frames is not None:
            self.gripper.on_frame = lambda: gif_frames.append(side_view(c, size=GIF_SIZE))
        g = prop.grasp
        before = poses(c, state.bodies)
        t = _clock()
        out = self.gripper.execute(
            g.position,
            g.yaw,
            g.opening_m,
            list(state.bodies),
            side_view=(lambda: side_view(c)) if want_image else None,
        )
        self.gripper.on_frame = None
        lifted = [state.bodies[b] for b in out.lifted]
        # The object an attempt counts for: what it lifted, else what lay under its centre
        # (its target; a collision also names what the hand hit).
        under = state.bodies.get(target)
        name = record["object"] or (lifted[0] if lifted else under)
        contact = self._contact(out.contact, state)
        for b in out.lifted:
            self._remove(state, b)
        t_settle = time.perf_counter()
        settle_s = settle(c, state.bodies, max_s=1.0, min_s=0.1) if state.bodies else 0.0
        # Wall: the stepping alone; CPU: the whole execution and settling (with
        # --figures / --gif it includes their side-view renders).
        timing["physics_s"] = out.physics_s + time.perf_counter() - t_settle
        timing["physics_cpu_s"] = _since(t)[1]
        lost = remove_lost(c, state)
        scene_moved = moved(c, before, state.bodies)
        self.policy.outcome(prop, out.success)
        record.update(
            object=name,
            success=out.success,
            cause=out.cause,
            grasp_px=[*prop.center, prop.angle, prop.length_px],
            grasp_world=[*(float(v) for v in g.position), g.yaw, g.opening_m],
            quality=g.quality,
            policy_info=prop.info,
            target=under,
            hit=contact["body"] if contact else None,
            contact=contact,
            opening_m=out.opening_m,
            pad_z_m=out.pad_z_m,
            lifted=lifted,
            lost=lost,
            scene_moved_m=scene_moved if math.isfinite(scene_moved) else None,
            sim_s=out.sim_s + settle_s,
            timing=timing,
        )
        return out

    @staticmethod
    def _contact(contact, state) -> dict | None:
        """A collision's contact with the body named (an object, else "table")."""
        if contact is None:
            return None
        return {**contact, "body": state.bodies.get(contact["body"], "table")}

    def _remove(self, state, body) -> None:
        import pybullet as p

        state.bodies.pop(body, None)
        p.removeBody(body, physicsClientId=self.client)


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _since(start: tuple[float, float]) -> tuple[float, float]:
    """-> (wall s, CPU s of this process, all threads) since ``start``."""
    wall, cpu = _clock()
    return wall - start[0], cpu - start[1]


_WORKER: Worker | None = None


def _init_worker(config: SimConfig) -> None:
    global _WORKER
    _WORKER = Worker(config)


def _run_in_worker(args) -> dict:
    return _WORKER.run_scene(*args)


# --------------------------------------------------------------------------- many scenes


def num_scenes(config: SimConfig, num_objects_in_set: int) -> int:
    if config.scenario == "isolated":
        return config.trials * num_objects_in_set
    return config.scenes


def _scene_records(config: SimConfig, policy, jobs, workers: int, describe: dict):
    """Yields each job's scene record: in this process (``workers`` 1; ``describe`` becomes
    the policy's own description) or from a pool of ``workers`` spawned processes."""
    if workers == 1:
        worker = Worker(config, policy)
        describe.clear()
        describe.update(worker.policy.describe())
        try:
            for job in jobs:
                yield worker.run_scene(*job)
        finally:
            worker.close()
        return
    if config.policy not in ("random", "analytic") and not Path(config.policy).exists():
        raise FileNotFoundError(f"--policy {config.policy}: no such file or folder")
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold JAX
    pool = ctx.Pool(workers, initializer=_init_worker, initargs=(config,))
    try:
        yield from pool.imap(_run_in_worker, jobs)
        pool.close()
    except BaseException:  # an interrupt, or the caller closing this generator
        pool.terminate()
        raise
    finally:
        pool.join()  # reaped workers' CPU time shows in RUSAGE_CHILDREN


def run(
    config: SimConfig,
    *,
    workers: int = 1,
    figures: int = 0,
    gif: int = 0,
    out: str | Path | None = None,
    progress: bool = True,
    policy: Policy | None = None,
) -> dict:
    """Runs every scene of ``config``; -> the results dict (see ``results``); with ``out``
    also writes ``out/results.json``, ``out/figures/*.png`` and ``out/attempts.gif``.

    ``policy`` replaces ``config.policy`` (in-process only: ``workers`` must be 1).
    """
    if workers < 1:
        raise ValueError(f"--workers {workers}: must be >= 1")
    if policy is not None and workers != 1:
        raise ValueError("a policy object runs in this process only: use workers=1")
    objects = object_set(config.objects, config.objects_dir)
    n = num_scenes(config, len(objects))
    done = resume_scenes(out, config) if out is not None else {}
    jobs = [(i, figures, gif) for i in range(n) if i not in done]
    t0, cpu0, child0 = time.perf_counter(), time.process_time(), _children_cpu()
    scene_records = list(done.values())
    bar = tqdm(total=n, initial=len(done), desc=f"sim {config.scenario}", unit="scene",
               disable=not progress)  # fmt: skip
    attempts = sum(len(r["attempts"]) for r in scene_records)
    successes = sum(a["success"] for r in scene_records for a in r["attempts"])
    images, frames = [], []
    # Every object of a folder gets a row (a named set's: those drawn into a scene).
    names = [o.name for o in objects] if config.objects_dir else []
    describe = {"policy": policy_name(config.policy), "source": config.policy}

    def finish(partial: bool) -> dict:
        wall_s = time.perf_counter() - t0
        records = sorted(scene_records, key=lambda r: r["scene"])
        res = results(config, records, describe, wall_s, workers, names)
        res["timing"]["cpu_s"] = time.process_time() - cpu0 + _children_cpu() - child0
        res["partial"] = partial
        if out is not None:
            write_outputs(res, out, images[:figures], frames[:gif])
        return res

    def collect(rec):
        nonlocal attempts, successes
        images.extend(rec.pop("_images"))
        frames.extend(rec.pop("_frames"))
        scene_records.append(rec)
        attempts += len(rec["attempts"])
        successes += sum(a["success"] for a in rec["attempts"])
        bar.update(1)
        bar.set_postfix(attempts=attempts, success=f"{successes}/{attempts}")
        if out is not None and len(scene_records) < n:
            finish(partial=True)  # what finished survives an interrupt or a crash

    try:
        with contextlib.closing(_scene_records(config, policy, jobs, workers, describe)) as recs:
            for rec in recs:
                collect(rec)
    except KeyboardInterrupt:
        bar.close()
        if out is not None and scene_records:
            finish(partial=True)
            tqdm.write(
                f"interrupted: {len(scene_records)} of {n} scenes kept in "
                f"{Path(out) / 'results.json'} (partial); the same command continues them",
                file=sys.stderr,
            )
        raise
    bar.close()
    return finish(partial=False)


def resume_scenes(out: str | Path, config: SimConfig) -> dict[int, dict]:
    """The finished scenes of an interrupted run in ``out`` (its ``results.json`` marked
    partial, of the same configuration) -> {scene: record}; {} if there is none. Raises
    ValueError if ``out`` holds a run of another configuration or a finished one."""
    path = Path(out) / "results.json"
    if not path.exists():
        return {}
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"--out {out}: {path} is unreadable ({e}); move it aside") from None
    if not res.get("partial"):
        return {}  # a finished run is rerun (and overwritten) as before
    saved = {k: v for k, v in res["config"].items() if k in config.to_dict()}
    if saved != config.to_dict():
        diff = sorted(k for k in saved if saved[k] != config.to_dict()[k])
        raise ValueError(
            f"--out {out}: holds an interrupted run of another configuration ({', '.join(diff)}"
            "); use another --out or delete it"
        )
    by_scene: dict[int, dict] = {}
    for scene in res["scenes"]:
        rec = dict(scene)
        rec["attempts"] = [a for a in res["attempts"] if a["scene"] == scene["scene"]]
        by_scene[scene["scene"]] = rec
    return by_scene


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def binomial_se(successes: int, n: int) -> float | None:
    """Standard error of a success rate, sqrt(p (1 - p) / n); None without trials."""
    if n == 0:
        return None
    p = successes / n
    return math.sqrt(p * (1 - p) / n)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float] | None:
    """Wilson's score interval of a success rate (95% with the default z): unlike p +- SE it
    has a width at 0 and at 100%; None without trials."""
    if n == 0:
        return None
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


# Two failed grasps on a scene that did not change in between are the same grasp if they are
# this close (position m, yaw rad, opening m); a scene changed if an object moved this far.
SAME_GRASP = (0.005, math.radians(5), 0.005)
SCENE_CHANGED_M = 0.005


def _same_grasp(a, b) -> bool:
    if a is None or b is None:  # "no grasp" repeats "no grasp"
        return a is b
    d_yaw = abs((a[3] - b[3] + math.pi / 2) % math.pi - math.pi / 2)
    d_pos = math.dist(a[:3], b[:3])
    return d_pos <= SAME_GRASP[0] and d_yaw <= SAME_GRASP[1] and abs(a[4] - b[4]) <= SAME_GRASP[2]


def mark_repeats(attempts: list[dict]) -> int:
    """Sets ``repeat`` on each attempt of one scene (in order): True for a failure identical
    to an earlier failure on the unchanged scene (nothing lifted, lost or moved more than
    ``SCENE_CHANGED_M`` since). -> the number of repeats."""
    failed: list = []
    count = 0
    for a in attempts:
        a["repeat"] = not a["success"] and any(_same_grasp(a["grasp_world"], f) for f in failed)
        count += a["repeat"]
        moved_m = a.get("scene_moved_m", 0.0 if a["grasp_world"] is None else None)
        if a["success"] or moved_m is None or moved_m > SCENE_CHANGED_M:
            failed = []
        elif not a["repeat"]:
            failed.append(a["grasp_world"])
    return count


NO_OBJECT = {"no grasp": "(no grasp)"}  # per_object keys of attempts that count for none
TABLE = "(table)"  # an attempt whose centre lay on the table


def per_object_rates(attempts: list[dict], scenes: list[dict], names: list[str]) -> dict:
    """Every object of the set (``names``) and every attempt's: attempts, successes, rate,
    and how often it was placed, lost from the workspace or failed to load (with why)."""
    out: dict[str, dict] = {}

    def row(name):
        return out.setdefault(
            name,
            {"attempts": 0, "successes": 0, "rate": None, "placed": 0, "lost": 0,
             "skipped": 0, "reasons": []},
        )  # fmt: skip

    for name in names:
        row(name)
    for a in attempts:
        key = a["object"] if a["object"] is not None else NO_OBJECT.get(a["cause"], TABLE)
        d = row(key)
        d["attempts"] += 1
        d["successes"] += int(a["success"])
    for s in scenes:
        for name in s["placed"]:
            row(name)["placed"] += 1
        for name in s["lost"]:
            row(name)["lost"] += 1
        for skip in s["skipped"]:
            d = row(skip["object"])
            d["skipped"] += 1
            if skip["reason"] not in d["reasons"]:
                d["reasons"].append(skip["reason"])
    for d in out.values():
        d["rate"] = d["successes"] / d["attempts"] if d["attempts"] else None
    return dict(sorted(out.items()))


def results(
    config: SimConfig,
    scenes: list[dict],
    policy: dict,
    wall_s: float,
    workers: int,
    object_names: list[str] = (),
):
    """The results.json content: summary, per_object, attempts, config, scenes, timing.

    Beside the rate per attempt, the summary's ``distinct_success_rate`` counts a failure
    repeated on an unchanged scene once (``mark_repeats``): a deterministic policy's repeated
    collision then weighs as one trial, not as the stopping rule's four."""
    repeats = sum(mark_repeats(s["attempts"]) for s in scenes)
    attempts = [a for s in scenes for a in s["attempts"]]
    n, ok = len(attempts), sum(a["success"] for a in attempts)
    placed = sum(len(s["placed"]) for s in scenes)
    removed = sum(s["removed"] for s in scenes)
    per_object = per_object_rates(attempts, scenes, list(object_names))
    skipped = sum(len(s["skipped"]) for s in scenes)
    lost = sum(len(s["lost"]) for s in scenes)
    timing_keys = ("render_s", "policy_s", "physics_s", "render_cpu_s", "policy_cpu_s")
    timing_keys += ("physics_cpu_s",)
    totals = {k: sum(a["timing"][k] for a in attempts) for k in timing_keys}
    build = sum(s["build_s"] for s in scenes)
    cfg = config.to_dict()
    cam = config.camera
    cfg.update(
        policy_info=policy,
        camera_intrinsics={**dataclasses.asdict(config.camera.camera_model()), "cam_to_base": None},
        camera_fov_deg=cam.fov_deg,
        camera_metres_per_px=cam.metres_per_px,
        gripper_stroke_m=STROKE_M,
        time_step_s=TIME_STEP,
        scenes_run=len(scenes),
    )
    cfg["camera_intrinsics"]["cam_to_base"] = config.camera.camera_model().cam_to_base.tolist()
    return {
        "summary": {
            "attempts": n,
            "successes": ok,
            "grasp_success_rate": ok / n if n else None,
            "grasp_success_ci95": wilson_interval(ok, n),
            "repeats": repeats,
            "distinct_success_rate": ok / (n - repeats) if n > repeats else None,
            "distinct_success_ci95": wilson_interval(ok, n - repeats),
            "objects": placed,
            "removed": removed,
            "removed_rate": removed / placed if placed else None,
            "skipped": skipped,  # objects that failed to load, over all scenes
            "lost": lost,  # objects that left the workspace, while built or cleared
        },
        "per_object": per_object,
        "attempts": attempts,
        "config": cfg,
        "scenes": [
            {k: v for k, v in s.items() if k != "attempts"} | {"attempts": len(s["attempts"])}
            for s in scenes
        ],
        "causes": dict(Counter(a["cause"] for a in attempts if not a["success"])),
        "timing": {
            "wall_s": wall_s,
            "workers": workers,
            "attempts_per_minute": 60 * n / wall_s if wall_s > 0 else None,
            "scene_build_s": build,
            **{f"{k[:-2]}_s_per_attempt": (v / n if n else None) for k, v in totals.items()},
            "sim_s_per_attempt": (sum(a["sim_s"] for a in attempts) / n if n else None),
        },
    }


# --------------------------------------------------------------------------- outputs


def _rate(successes: int, n: int) -> str:
    """ "85.0 [80.0, 89.0]": the rate and its Wilson 95% interval, in percent."""
    if n == 0:
        return "-"
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def render_table(res: dict) -> str:
    """Markdown: the summary, the failure causes and the per-object rates (Wilson 95%)."""
    s, cfg = res["summary"], res["config"]
    objects = cfg["objects_dir"] or cfg["objects"]
    planner = cfg["policy_info"].get("planner")
    distinct = s["attempts"] - s["repeats"]
    lines = [
        f"policy {cfg['policy_info']['policy']}"
        + (f" (planner {planner})" if planner else "")
        + f", scenario {cfg['scenario']}, objects {objects}, seed {cfg['seed']}: "
        f"{cfg['scenes_run']} scenes; rates (%) with their Wilson 95% intervals",
        "",
        "| attempts | successes | grasp success | repeats | success, repeats once "
        "| objects | removed | removed (%) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        f"| {s['attempts']} | {s['successes']} | {_rate(s['successes'], s['attempts'])} "
        f"| {s['repeats']} | {_rate(s['successes'], distinct)} "
        f"| {s['objects']} | {s['removed']} | {_rate(s['removed'], s['objects'])} |",
        "",
        "failures: "
        + (", ".join(f"{c} {res['causes'].get(c, 0)}" for c in CAUSES) if res["causes"] else "none")
        + f"; attempts per scene {s['attempts'] / max(len(res['scenes']), 1):.1f}",
        "",
        "| object | attempts | successes | rate (%) | placed | lost | failed to load |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, d in res["per_object"].items():
        rate = _rate(d["successes"], d["attempts"])
        lines.append(
            f"| {name} | {d['attempts']} | {d['successes']} | {rate} | {d.get('placed', '')} "
            f"| {d.get('lost', '')} | {d.get('skipped', '')} |"
        )
    dropped = [
        f"{name}: failed to load {d['skipped']}x ({'; '.join(d['reasons'])})"
        for name, d in res["per_object"].items()
        if d.get("skipped")
    ]
    if s.get("lost"):
        dropped.append(f"{s['lost']} object placements left the workspace (column 'lost')")
    if dropped:
        lines += ["", "dropped: " + "; ".join(dropped)]
    t = res["timing"]
    if t["attempts_per_minute"] is not None and s["attempts"]:
        lines += [
            "",
            f"{t['attempts_per_minute']:.1f} attempts / min with {t['workers']} worker(s); per "
            f"attempt: render {1e3 * t['render_s_per_attempt']:.0f} ms, policy "
            f"{1e3 * t['policy_s_per_attempt']:.0f} ms, physics "
            f"{1e3 * t['physics_s_per_attempt']:.0f} ms (simulated {t['sim_s_per_attempt']:.2f} s)",
        ]
    return "\n".join(lines) + "\n"


def attempt_figure(image: dict, camera: CameraConfig) -> np.ndarray:
    """RGB and depth with the executed grasp drawn, and the side view after the lift."""
    import cv2

    from hmt_jax.figures import PRED_COLOUR, PRED_JAW_COLOUR, colourise, polylines

    rgb = np.ascontiguousarray(image["rgb"]).copy()
    height = np.where(image["depth"] > 0, camera.height_m - image["depth"], np.nan)
    depth = colourise(height, 0.0, 0.25)  # height above the table, 0-25 cm
    corners = np.asarray(image["corners"])[None]
    for panel in (rgb, depth):
        polylines(panel, corners, PRED_COLOUR, 2)
        for a, b in ((1, 2), (3, 0)):
            pa = tuple(int(v) for v in np.round(corners[0, a, ::-1]))
            pb = tuple(int(v) for v in np.round(corners[0, b, ::-1]))
            cv2.line(panel, pa, pb, PRED_JAW_COLOUR, 3, lineType=cv2.LINE_AA)
    h = rgb.shape[0]
    panels = [rgb, depth]
    if image["side"] is not None:
        side = image["side"]
        panels.append(cv2.resize(side, (round(side.shape[1] * h / side.shape[0]), h)))
    rec = image["record"]
    verdict = "success" if rec["success"] else f"failed: {rec['cause']}"
    title = f"scene {rec['scene']} attempt {rec['attempt']}: {rec['object']} - {verdict}"
    body = np.concatenate(panels, axis=1)
    head = np.full((24, body.shape[1], 3), 255, np.uint8)
    cv2.putText(head, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head, body], axis=0)


def write_outputs(res: dict, out: str | Path, images=(), frames=()) -> Path:
    from hmt_jax.figures import save_png

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    camera = CameraConfig(**res["config"]["camera"])
    paths = []
    for i, image in enumerate(images):
        paths.append(
            str(save_png(out / "figures" / f"attempt_{i:03d}.png", attempt_figure(image, camera)))
        )
    if frames:
        import imageio.v2 as imageio

        flat = [f for attempt in frames for f in attempt]
        imageio.mimsave(out / "attempts.gif", flat, duration=1000 * 8 * TIME_STEP, loop=0)
        paths.append(str(out / "attempts.gif"))
    res["figures"] = paths
    path = atomic_write_text(out / "results.json", json.dumps(res, indent=1))
    atomic_write_text(out / "results.md", render_table(res))
    return path


# --------------------------------------------------------------------------- CLI


def parse_args(argv=None):
    import argparse

    from hmt_jax.sim import __doc__ as doc

    p = argparse.ArgumentParser(
        prog="python -m hmt_jax.sim",
        description=doc,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scenario", default="isolated", choices=tuple(SCENARIOS))
    p.add_argument("--objects", default="pybullet", help="object set: pybullet | pybullet-train")
    p.add_argument("--objects-dir", help="a folder of <name>/model.urdf objects (wins)")
    p.add_argument(
        "--policy",
        default="analytic",
        help="random | analytic | run folder | checkpoint | model.hmt | model.onnx | weights.npz",
    )
    p.add_argument(
        "--planner",
        default=SimConfig.planner,
        choices=PLANNERS,
        help="a network's grasp: 'antipodal' (peaks fitted to the depth and checked for the "
        "hand's clearance and for the pads closing on faces within 30 degrees of parallel, "
        "failed grasps not repeated), 'clearance' (the same without the faces' check), "
        "'middle' (clearance, grasps moved to the middle of long objects first) or 'top1' "
        "(its best grasp as it is)",
    )
    p.add_argument("--trials", type=int, default=20, help="isolated: trials per object")
    p.add_argument("--scenes", type=int, default=10, help="other scenarios: scenes to clear")
    p.add_argument("--num-objects", type=int, help="objects per scene (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--max-failures", type=int, default=4, help="failed attempts in a row that end a scene"
    )
    p.add_argument("--depth-noise", action="store_true", help="the synthetic set's sensor noise")
    p.add_argument(
        "--camera-crop",
        type=float,
        default=CameraConfig.crop_m,
        help="metres the network's square input spans at the table (default: the synthetic "
        "set's 0.448)",
    )
    p.add_argument("--camera-height", type=float, default=CameraConfig.height_m)
    p.add_argument("--workers", type=int, default=1, help="processes, one physics client each")
    p.add_argument("--figures", type=int, default=0, help="PNGs of the first N attempts")
    p.add_argument("--gif", type=int, default=0, help="an animation of the first N attempts")
    p.add_argument("--out", help="write OUT/results.json (and figures)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_debug_flag(p)
    return p.parse_args(argv)


def main(argv=None) -> int:
    """``python -m hmt_jax.sim``: raises FileNotFoundError / ValueError on bad input."""
    args = parse_args(argv)
    for name in ("workers", "figures", "gif"):
        if getattr(args, name) < (1 if name == "workers" else 0):
            raise ValueError(f"--{name} {getattr(args, name)}: out of range")
    config = sim_config_from_args(args)
    if (args.figures or args.gif) and not args.out:
        raise ValueError("--figures / --gif need --out DIR")
    res = run(
        config,
        workers=args.workers,
        figures=args.figures,
        gif=args.gif,
        out=args.out,
        progress=not args.quiet,
    )
    print(render_table(res))
    if args.out:
        print(f"results: {Path(args.out) / 'results.json'}", file=sys.stderr)
    return 0
