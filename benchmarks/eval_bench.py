"""Speed of the batched grasp evaluator against a plain per-pair loop over skimage.draw.polygon.

    python benchmarks/eval_bench.py              # 1000 cases + the Cornell-sized pipeline
    python benchmarks/eval_bench.py --quick      # 200 cases, for a smoke test
    python benchmarks/eval_bench.py --modes      # raster vs polygon IoU on the fixtures only
    python benchmarks/eval_bench.py --pipeline   # only the 885-image pipeline
    python benchmarks/eval_bench.py --agreement  # in-graph (decode_jax) peaks vs the evaluator's

Cases are Cornell-like at the 224 px evaluation frame: an object with 5-13 (mean 9) ground-
truth rectangles with integer corners (Cornell's are rounded), and one top-1 detection
perturbed from one of them, with jaw = opening / 2 as ``detect_grasps`` gives. Both sides
compute GR-ConvNet's ``Grasp.max_iou`` over the image's ground truth and the success rule
(``max_iou > 0.25``); the run checks that they agree exactly before printing any timing.

The loop is our own code of the reference algorithm (``GraspRectangle.iou``: angle gate,
two ``skimage.draw.polygon`` calls, a canvas sized by the larger maxima). Timings are medians
of repeated runs after a warm-up, in one process, so the ratio is what to compare; numpy and
skimage are single-threaded here.

The pipeline part times a whole Cornell-sized evaluation, raw network maps to success flags:
post-processing, top-1 peaks and matching for 885 synthetic 224 x 224 output maps (1-4
gaussian grasp blobs of 5-25 px on a 0.03-noise background, as a trained network's; in
batches of 32 as an evaluation loop gets them), three ways that must agree bit for bit
(checked before timing): the reference's algorithm (``post_process`` + ``detect_grasps``:
three scipy gaussians and a 41 x 41 maximum filter per map), ``grasp.fast.detect_grasps_raw``
(scipy's q, numpy), and ``decode_jax.detect_grasps_exact`` (float32 XLA q, certified). Wall
and CPU (process) seconds are both printed: the machine is shared, and CPU time is what a
quiet machine would take. ``--noise`` uses white-noise maps (an untrained network) instead.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from skimage.draw import polygon
from tqdm import tqdm

from hmt_jax.grasp.decode_reference import detect_grasps, post_process
from hmt_jax.grasp.geometry import grasp_to_points, rect_angle
from hmt_jax.grasp.iou import rect_iou
from hmt_jax.grasp.match import detection_points, match_grasps
from hmt_jax.tools.bench import time_calls
from hmt_jax.tools.machine import cpu_model

CHUNK = 32  # maps per evaluation batch


def make_cases(n: int, seed: int, size: int = 224, m_max: int = 13):
    """n images: det (n, 1, 5), gt (n, m_max, 4, 2) int-valued, gt_count (n,)."""
    rng = np.random.default_rng(seed)
    count = np.clip(rng.poisson(9, n), 5, m_max)
    obj = size / 2 + rng.normal(0, 20, (n, 1, 2))
    center = obj + rng.normal(0, 15, (n, m_max, 2))
    orient = rng.uniform(-np.pi / 2, np.pi / 2, (n, 1))
    spread = np.where(rng.random((n, m_max)) < 0.5, 0.3, 1.5)  # half aligned with the object
    angle = orient + rng.normal(0, 1, (n, m_max)) * spread
    length = rng.uniform(20, 60, (n, m_max))
    jaw = rng.uniform(10, 25, (n, m_max))
    gt = np.rint(grasp_to_points(center, angle, length, jaw))
    gt[np.arange(m_max)[None, :] >= count[:, None]] = 0.0
    pick = rng.integers(0, count)
    i = np.arange(n)
    d_len = length[i, pick] * rng.uniform(0.7, 1.3, n)
    det = np.stack(
        [
            np.rint(center[i, pick, 0] + rng.normal(0, 4, n)),  # peaks are integer pixels
            np.rint(center[i, pick, 1] + rng.normal(0, 4, n)),
            angle[i, pick] + rng.normal(0, 0.25, n),
            d_len,
            d_len / 2,
        ],
        axis=-1,
    )[:, None, :]
    return det, gt, count


def loop_iou(p, g, angle_threshold=np.pi / 6):
    """GraspRectangle(p).iou(GraspRectangle(g)), the reference's algorithm, one pair."""
    d = (rect_angle(p) - rect_angle(g) + np.pi / 2) % np.pi - np.pi / 2
    if abs(d) > angle_threshold:
        return 0.0
    rr1, cc1 = polygon(p[:, 0], p[:, 1])
    rr2, cc2 = polygon(g[:, 0], g[:, 1])
    if rr1.size == 0 or rr2.size == 0:
        return 0.0
    canvas = np.zeros((max(rr1.max(), rr2.max()) + 1, max(cc1.max(), cc2.max()) + 1))
    canvas[rr1, cc1] += 1
    canvas[rr2, cc2] += 1
    return float(np.sum(canvas == 2) / np.sum(canvas > 0))


def loop_eval(det, gt, count, progress=False):
    """Per image, per detection, per ground truth: max IoU and success."""
    n, k = det.shape[:2]
    max_iou = np.zeros((n, k))
    it = tqdm(range(n), desc="per-pair loop", leave=False) if progress else range(n)
    for i in it:
        for j in range(k):
            r = det[i, j]
            p = grasp_to_points(r[:2], r[2], r[3], r[4])
            best = 0.0
            for g in gt[i, : count[i]]:
                best = max(best, loop_iou(p, g))
            max_iou[i, j] = best
    return max_iou, (max_iou > 0.25).any(1)


FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures"


def _mode_stats(label, raster, poly, nonneg):
    """raster/poly IoU of the pairs where either is nonzero; nonneg: both rectangles at >= 0."""
    d = poly - raster
    a = np.abs(d)
    print(
        f"{label}: {d.size} pairs with IoU > 0 in either mode; |polygon - raster| > 0.01 in "
        f"{np.mean(a > 0.01):.1%}, > 0.05 in {np.mean(a > 0.05):.1%}; median {np.median(a):.4f}, "
        f"95th pct {np.percentile(a, 95):.4f}, max {a.max():.4f}; mean signed {d.mean():+.4f}; "
        f"'IoU > 0.25' flips {np.count_nonzero((poly > 0.25) != (raster > 0.25))}"
    )
    a = a[nonneg]
    print(
        f"  of them {nonneg.sum()} with both rectangles at non-negative coordinates: "
        f"> 0.01 in {np.mean(a > 0.01):.1%}, max {a.max():.4f}, flips "
        f"{np.count_nonzero(((poly > 0.25) != (raster > 0.25))[nonneg])}"
    )


def compare_modes(fixtures=FIXTURES):
    """How far the exact polygon IoU is from the reference's raster IoU on the fixtures."""
    with np.load(fixtures / "grasp_iou_pairs.npz") as z:
        pred, gt = z["pred"], z["gt"]
    r, p = rect_iou(pred, gt), rect_iou(pred, gt, mode="polygon")
    keep = (r > 0) | (p > 0)
    nonneg = (pred.min((1, 2)) >= 0) & (gt.min((1, 2)) >= 0)
    _mode_stats("grasp_iou_pairs", r[keep], p[keep], nonneg[keep])
    with np.load(fixtures / "grasp_match.npz") as z:
        det, dc, gt, gc = z["det"], z["det_count"], z["gt"], z["gt_count"]
    pts = detection_points(det)[:, :, None]  # (N, K, 1, 4, 2)
    r, p = rect_iou(pts, gt[:, None]), rect_iou(pts, gt[:, None], mode="polygon")
    k, m = det.shape[1], gt.shape[1]
    valid = (np.arange(k)[None, :, None] < dc[:, None, None]) & (
        np.arange(m)[None, None, :] < gc[:, None, None]
    )
    nonneg = (pts.min((-1, -2)) >= 0) & (gt.min((-1, -2)) >= 0)[:, None]
    keep = valid & ((r > 0) | (p > 0))
    _mode_stats("grasp_match (all det x gt)", r[keep], p[keep], nonneg[keep])
    s_r = match_grasps(det, dc, gt, gc)[1]
    s_p = match_grasps(det, dc, gt, gc, mode="polygon")[1]
    print(
        f"  success per image: raster {s_r.mean():.3f}, polygon {s_p.mean():.3f}, "
        f"{np.count_nonzero(s_r != s_p)} of {len(s_r)} images differ"
    )


def timed(fn, repeats):
    """Median wall seconds of ``repeats`` calls after a warm-up call (numpy: no blocking)."""
    return time_calls(fn, repeats=repeats, block=False).median


def timed_cpu(fn, repeats):
    """-> (median wall s, median process CPU s) after a warm-up call. The XLA path returns
    numpy arrays, so every call has finished when it returns."""
    t = time_calls(fn, repeats=repeats, block=False)
    return t.median, t.cpu_median


def make_maps(n: int, seed: int, size: int = 224, noise: bool = False) -> np.ndarray:
    """n synthetic network outputs (n, 4, size, size) float32 [pos, cos 2a, sin 2a, width/150].

    pos: 1-4 gaussian blobs (peak 0.4-1.2, sigma 5-25 px) plus N(0, 0.03) pixel noise, like a
    trained network's (the reference fixture's maps: 12-25% of pixels above 0.2, 0-11 local
    maxima); angle and width follow the blobs. ``noise``: N(0, 1) everywhere (untrained).
    """
    rng = np.random.default_rng(seed)
    if noise:
        return rng.standard_normal((n, 4, size, size), np.float32)
    ax = np.arange(size, dtype=np.float32)
    raw = np.empty((n, 4, size, size), np.float32)
    for i in range(n):
        k = int(rng.integers(1, 5))
        cy, cx = rng.uniform(30, size - 30, (2, k, 1)).astype(np.float32)
        sy, sx = rng.uniform(5, 25, (2, k, 1)).astype(np.float32)
        gy = np.exp(-0.5 * ((ax - cy) / sy) ** 2)  # (k, size): separable blobs
        gx = np.exp(-0.5 * ((ax - cx) / sx) ** 2)
        amp, theta, wid = (
            rng.uniform(lo, hi, k).astype(np.float32)
            for lo, hi in ((0.4, 1.2), (-np.pi / 2, np.pi / 2), (0.1, 0.4))
        )
        total = gy.T @ gx  # (S, S) sum of the blobs
        raw[i, 0] = (gy.T * amp) @ gx + 0.03 * rng.standard_normal((size, size), np.float32)
        ang = ((gy.T * theta) @ gx) / (total + 1e-3)
        raw[i, 1], raw[i, 2] = np.cos(2 * ang), np.sin(2 * ang)
        raw[i, 3] = (gy.T * wid) @ gx
    return raw


def _batches(n):
    return [slice(i, min(i + CHUNK, n)) for i in range(0, n, CHUNK)]


def pipeline(args):
    """Raw maps -> detections -> success for a Cornell-sized evaluation, three ways."""
    from hmt_jax.grasp import decode_jax
    from hmt_jax.grasp.decode_fast import detect_grasps_raw

    n = args.images
    raw = make_maps(n, args.seed + 2, noise=args.noise)
    _, gt, count = make_cases(n, args.seed + 1)
    ways = {
        "reference (post_process + detect_grasps)": lambda r: detect_grasps(*post_process(r), 1),
        "grasp.fast.detect_grasps_raw (numpy)": lambda r: detect_grasps_raw(r, 1),
        "decode_jax.detect_grasps_exact (XLA q)": lambda r: decode_jax.detect_grasps_exact(r, 1),
    }

    def run(detect):
        succ = []
        for sl in _batches(n):
            det = detect(raw[sl])
            succ.append(match_grasps(det, None, gt[sl], count[sl])[1])
        return np.concatenate(succ)

    outs = {name: np.concatenate([d(raw[sl]) for sl in _batches(n)]) for name, d in ways.items()}
    ref = next(iter(outs.values()))
    same = {name: np.array_equal(o, ref, equal_nan=True) for name, o in outs.items()}
    why = _recomputed(raw, 1)
    kind = "white-noise" if args.noise else "synthetic"
    print(
        f"pipeline: {n} {kind} 224x224 maps in batches of {CHUNK}, {count.mean():.1f} ground "
        f"truths each, top-1; detections bit-identical to the reference: {same}; images "
        f"with a peak {np.mean(~np.isnan(ref[:, 0, 0])):.3f}; maps recomputed with scipy by "
        f"the certified path: {why}"
    )
    if not all(same.values()):
        raise SystemExit("a fast path disagrees with the reference; timings not reported")
    base = None
    for name, detect in ways.items():
        reps = 1 if name.startswith("reference") else args.repeats
        wall, cpu = timed_cpu(lambda d=detect: run(d), reps)
        base = base or wall
        print(f"  {name:42s} wall {wall:6.2f} s  cpu {cpu:6.2f} s  {base / wall:5.1f}x")


def _recomputed(raw, k):
    """Why decode_jax.detect_grasps_exact recomputed maps densely: counts over all batches."""
    from hmt_jax.grasp import decode_jax

    why = {"close": 0, "crowded": 0, "nonfinite": 0}
    for sl in _batches(len(raw)):
        st = {}
        decode_jax.detect_grasps_exact(raw[sl], k, stats=st)
        for key in why:
            why[key] += st[key]
    return why


def _moved(got, want):
    """Images whose peak positions (NaN rows included) differ: got, want (N, k, 5)."""
    a, b = got[..., :2], want[..., :2]
    return int(np.sum(~np.all((a == b) | (np.isnan(a) & np.isnan(b)), axis=(1, 2))))


def agreement(args):
    """How often the in-graph float32 path (exports) picks other peaks than the evaluator."""
    import jax

    from hmt_jax.grasp import decode_jax

    @jax.jit
    def in_graph(pred):
        q, a, w = decode_jax.post_process(pred)
        return decode_jax.detect_grasps(q, a, w, 1), decode_jax.detect_grasps(q, a, w, 5)

    raw = make_maps(args.images, args.seed + 2, noise=args.noise)
    diff1 = diff5 = 0
    for sl in tqdm(_batches(len(raw)), desc="agreement", leave=False):
        q, a, w = post_process(raw[sl])
        g1, g5 = (np.asarray(g) for g in in_graph(np.moveaxis(raw[sl], 1, -1)))
        r1, r5 = detect_grasps(q, a, w, 1), detect_grasps(q, a, w, 5)
        diff1 += _moved(g1, r1)
        diff5 += _moved(g5, r5)
    print(
        f"in-graph decode_jax vs numpy evaluator on {len(raw)} maps: top-1 positions differ in "
        f"{diff1}, top-5 in {diff5}; maps the float32 bound cannot decide (top-5; 'close': a "
        f"comparison within the bound, 'crowded': > 32 possible maxima): {_recomputed(raw, 5)}"
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--images", type=int, default=885, help="Cornell-sized evaluation")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of the batched side")
    ap.add_argument("--loop-repeats", type=int, default=3, help="timed runs of the loop")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="200 cases, 1 loop run")
    ap.add_argument("--modes", action="store_true", help="only compare raster/polygon IoU")
    ap.add_argument("--pipeline", action="store_true", help="only the 885-image pipeline")
    ap.add_argument("--agreement", action="store_true", help="only in-graph vs numpy peaks")
    ap.add_argument("--noise", action="store_true", help="white-noise maps in the pipeline")
    args = ap.parse_args(argv)
    if args.modes:
        compare_modes()
        return
    if args.agreement:
        agreement(args)
        return
    if args.pipeline:
        print(f"CPU: {cpu_model()}; numpy {np.__version__}")
        pipeline(args)
        return
    if args.quick:
        args.cases, args.loop_repeats = 200, 1

    print(f"CPU: {cpu_model()}; numpy {np.__version__}")
    det, gt, count = make_cases(args.cases, args.seed)
    pairs = int(count.sum())
    ours = match_grasps(det, None, gt, count)
    ref = loop_eval(det, gt, count, progress=True)
    same_iou = np.array_equal(ours[0], ref[0])
    same_success = np.array_equal(ours[1], ref[1])
    print(
        f"{args.cases} cases, {pairs} detection/ground-truth pairs; success rate "
        f"{ours[1].mean():.3f}; batched == loop: max_iou {same_iou}, success {same_success}"
    )
    if not (same_iou and same_success):
        raise SystemExit("batched evaluator disagrees with the loop; timings not reported")

    t_loop = timed(lambda: loop_eval(det, gt, count), args.loop_repeats)
    t_ours = timed(lambda: match_grasps(det, None, gt, count), args.repeats)
    t_poly = timed(lambda: match_grasps(det, None, gt, count, mode="polygon"), args.repeats)
    print(f"per-pair loop (skimage.draw.polygon): {t_loop * 1e3:9.1f} ms")
    print(f"batched raster (hmt_jax.grasp):       {t_ours * 1e3:9.1f} ms   {t_loop / t_ours:6.1f}x")
    print(f"batched polygon (exact area):         {t_poly * 1e3:9.1f} ms   {t_loop / t_poly:6.1f}x")

    det, gt, count = make_cases(args.images, args.seed + 1)
    t_match = timed(lambda: match_grasps(det, None, gt, count), args.repeats)
    print(
        f"Cornell-sized evaluation ({args.images} images, {count.mean():.1f} ground-truth "
        f"rectangles each, top-1): matching {t_match * 1e3:.1f} ms"
    )
    pipeline(args)


if __name__ == "__main__":
    main()
