"""sim_grasp generation: trials per second with 1 and 2 workers, and label quality.

    python benchmarks/sim_grasp_bench.py speed --config isolated --scenes 8 --workers 1,2
    python benchmarks/sim_grasp_bench.py quality --data-dir runs/sim_grasp_quality \\
        --config isolated-24 --samples 40 --seeds 1

``speed`` generates scenes ``--start``.. of a config with ``hmt_jax.data.sim_grasp``
(the builder's own per-scene function) in 1, then 2, spawned worker processes, and
reports trials / s, scenes / s (wall clock, worker start-up included), checks that both
runs gave the same trials, and what a Jacquard-sized set (``--jacquard-scenes``, 50k)
would take at that rate. ``quality`` builds the config into ``--data-dir`` if needed, then
re-tries a random sample of its stored positives and negatives in new physics episodes:
the scene is rebuilt from scratch and each grasp executed once per ``--seeds`` with its
pose jittered by that seed's draw (``--jitter-mm`` position, ``--jitter-deg`` yaw: the
scatter of a real arm), plus once exactly as stored (seed 0: a replay that checks the
rebuilt scene behaves as the generated one). It reports the fraction of positives that
still succeed and of negatives that still fail (with binomial standard errors), and the
label density per object (positives and trials per object instance, per object name).
Both write JSON under ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import statistics
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from hmt_jax.data import sim_grasp as sg
from hmt_jax.tools.machine import cpu_model

HERE = Path(__file__).resolve().parent


def _se(k: int, n: int) -> float | None:
    return math.sqrt(k / n * (1 - k / n) / n) if n else None


_W = None


def _cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + r.ru_utime + r.ru_stime


def _init(cfg, objects_dir):
    global _W
    _W = sg.SceneWorker(cfg, objects_dir)


def _gen(i):
    r = _W.generate(i)
    return i, r["counts"], len(r["example"]["grasps"]), len(r["example"]["negatives"])


def speed(args) -> dict:
    cfg = sg.config_for(args.config)
    scenes = list(range(args.start, args.start + args.scenes))
    rows, reference = [], None
    for w in (int(v) for v in args.workers.split(",")):
        load = os.getloadavg()[0]
        t0, cpu0 = time.perf_counter(), _cpu()
        if w == 1:
            worker = sg.SceneWorker(cfg, args.objects_dir)
            out = []
            for i in scenes:
                r = worker.generate(i)
                out.append(
                    (i, r["counts"], len(r["example"]["grasps"]), len(r["example"]["negatives"]))
                )
            worker.close()
        else:
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(w, initializer=_init, initargs=(cfg, args.objects_dir)) as pool:
                out = sorted(pool.imap_unordered(_gen, scenes))
        wall, cpu = time.perf_counter() - t0, _cpu() - cpu0
        outcome = [(i, c["trials"], c["successes"]) for i, c, _, _ in out]
        if reference is None:
            reference = outcome
        elif outcome != reference:
            raise SystemExit(f"{w} workers gave other trials than the first run")
        trials = sum(c["trials"] for _, c, _, _ in out)
        cands = sum(c["candidates"] for _, c, _, _ in out)
        ok = sum(c["successes"] for _, c, _, _ in out)
        row = {
            "workers": w,
            "scenes": len(scenes),
            "candidates": cands,
            "trials": trials,
            "successes": ok,
            "wall_s": round(wall, 1),
            "trials_per_s": round(trials / wall, 2),
            "scenes_per_s": round(len(scenes) / wall, 3),
            # CPU of this process and its reaped workers: what a quiet machine's cores take.
            "cpu_s": round(cpu, 1),
            "trials_per_cpu_s": round(trials / cpu, 2),
            "load_1min": round(load, 2),
        }
        row["jacquard_hours"] = round(args.jacquard_scenes / row["scenes_per_s"] / 3600, 1)
        rows.append(row)
        print(json.dumps(row))
    return {"config": cfg.name, "cpu": cpu_model(), "cores": os.cpu_count(), "rows": rows}


def quality(args) -> dict:
    import pybullet as p

    from hmt_jax.data import build_summary, prepare
    from hmt_jax.deploy.predictor import RobotGrasp

    builder = prepare(
        "sim_grasp", args.data_dir, manual_dir=args.objects_dir, config=args.config,
        workers=args.build_workers,
    )  # fmt: skip
    cfg = sg.config_for(args.config)
    src = builder.as_data_source("train")
    meta = builder.info.metadata
    rng = np.random.default_rng(args.sample_seed)
    # Label density per object instance (one object in one scene) and per object name.
    density = defaultdict(lambda: {"instances": 0, "positives": 0, "trials": 0})
    pool = {"positive": [], "negative": []}
    for j in range(len(src)):
        ex = src[j]
        names = [n.decode() for n in ex["object_name"]]
        for k, name in enumerate(names):
            d = density[name]
            d["instances"] += 1
            npos = int((ex["grasp_object"] == k).sum())
            d["positives"] += npos
            d["trials"] += npos + int((ex["negative_object"] == k).sum())
        for kind, key, obj in (("positive", "grasp_world", "grasp_object"),
                               ("negative", "negative_world", "negative_object")):  # fmt: skip
            for m in range(len(ex[key])):
                pool[kind].append((int(meta["scene_index"][j]), int(ex[obj][m]), ex[key][m]))
    picked = {
        kind: [rows[i] for i in rng.permutation(len(rows))[: args.samples]]
        for kind, rows in pool.items()
    }
    seeds = [0] + list(range(1, args.seeds + 1))
    worker = sg.SceneWorker(cfg, args.objects_dir)
    by_scene = defaultdict(list)
    for kind, rows in picked.items():
        for scene, obj, world in rows:
            by_scene[scene].append((kind, obj, world))
    outcome = {(kind, s): [0, 0] for kind in pool for s in seeds}  # [held, trials]
    t0 = time.perf_counter()
    for scene, rows in sorted(by_scene.items()):
        _, _, bodies, _ = worker.build(scene)  # a new episode: the world reset and rebuilt
        state = p.saveState(physicsClientId=worker.client)
        for kind, obj, world in rows:
            for s in seeds:
                jr = np.random.default_rng((args.sample_seed, scene, s, obj))
                dxy = jr.normal(0, args.jitter_mm / 1000, 2) if s else np.zeros(2)
                dyaw = math.radians(jr.normal(0, args.jitter_deg)) if s else 0.0
                g = RobotGrasp(
                    position=np.array([world[0] + dxy[0], world[1] + dxy[1], world[2]]),
                    yaw=float(world[3] + dyaw), opening_m=float(world[4]), quality=1.0,
                    depth_m=0.0, pixel=(0.0, 0.0),
                )  # fmt: skip
                p.restoreState(state, physicsClientId=worker.client)
                out = worker.try_grasp(g, bodies[obj])
                o = outcome[(kind, s)]
                o[0] += int(out.success)
                o[1] += 1
        p.removeState(state, physicsClientId=worker.client)
    worker.close()
    agree = {}
    for (kind, s), (held, n) in outcome.items():
        keep = held if kind == "positive" else n - held  # the label still holds
        label = "replay" if s == 0 else f"seed {s}"
        agree.setdefault(kind, {})[label] = {
            "agree": keep, "trials": n, "rate": keep / n if n else None, "se": _se(keep, n)
        }  # fmt: skip
    pos_per = [d["positives"] / d["instances"] for d in density.values()]
    trials_per = [d["trials"] / d["instances"] for d in density.values()]
    inst_with = sum(1 for d in density.values() if d["positives"] > 0)
    res = {
        "config": args.config,
        "records": len(src),
        "build_summary": {
            k: v for k, v in build_summary(builder).items() if not isinstance(v, list)
        },
        "jitter": {"mm": args.jitter_mm, "deg": args.jitter_deg, "seeds": args.seeds},
        "agreement": agree,
        "retry_wall_s": round(time.perf_counter() - t0, 1),
        "density": {
            "objects": len(density),
            "objects_with_a_positive": inst_with,
            "positives_per_instance_median": statistics.median(pos_per),
            "positives_per_instance_mean": float(np.mean(pos_per)),
            "trials_per_instance_mean": float(np.mean(trials_per)),
            "per_object": dict(sorted(density.items())),
        },
    }
    print(json.dumps({k: v for k, v in res.items() if k not in ("density",)}, indent=1))
    print(json.dumps({k: v for k, v in res["density"].items() if k != "per_object"}))
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("mode", choices=("speed", "quality"))
    p.add_argument("--config", default="isolated")
    p.add_argument("--objects-dir", help="a folder of <name>/model.urdf (default pybullet-train)")
    p.add_argument("--scenes", type=int, default=8, help="speed: scenes per worker count")
    p.add_argument("--start", type=int, default=0, help="speed: first scene")
    p.add_argument("--workers", default="1,2", help="speed: comma list of worker counts")
    p.add_argument("--jacquard-scenes", type=int, default=50_000)
    p.add_argument("--data-dir", default="runs/sim_grasp_quality", help="quality: TFDS dir")
    p.add_argument("--build-workers", type=int, default=2)
    p.add_argument("--samples", type=int, default=40, help="quality: positives and negatives")
    p.add_argument("--seeds", type=int, default=1, help="quality: jittered re-tries per grasp")
    p.add_argument("--sample-seed", type=int, default=0)
    p.add_argument("--jitter-mm", type=float, default=2.0)
    p.add_argument("--jitter-deg", type=float, default=3.0)
    p.add_argument(
        "--out", help="JSON path (default benchmarks/results/sim_grasp_<mode>_<config>.json)"
    )
    args = p.parse_args(argv)
    res = speed(args) if args.mode == "speed" else quality(args)
    out = Path(args.out or HERE / "results" / f"sim_grasp_{args.mode}_{args.config}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
