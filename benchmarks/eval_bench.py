"""Speed of the batched grasp evaluator against a plain per-pair loop over skimage.draw.polygon.

    python benchmarks/eval_bench.py            # 1000 cases, Cornell-sized run, ~30 s
    python benchmarks/eval_bench.py --quick    # 200 cases, for a smoke test
    python benchmarks/eval_bench.py --modes    # raster vs polygon IoU on the fixtures only

Cases are Cornell-like at the 224 px evaluation frame: an object with 5-13 (mean 9) ground-
truth rectangles with integer corners (Cornell's are rounded), and one top-1 detection
perturbed from one of them, with jaw = opening / 2 as ``detect_grasps`` gives. Both sides
compute GR-ConvNet's ``Grasp.max_iou`` over the image's ground truth and the success rule
(``max_iou > 0.25``); the run checks that they agree exactly before printing any timing.

The loop is our own code of the reference algorithm (``GraspRectangle.iou``: angle gate,
two ``skimage.draw.polygon`` calls, a canvas sized by the larger maxima). Timings are medians
of repeated runs after a warm-up, in one process, so the ratio is what to compare; numpy and
skimage are single-threaded here.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from skimage.draw import polygon
from tqdm import tqdm

from hmt_jax.grasp.geometry import grasp_to_points, rect_angle
from hmt_jax.grasp.iou import rect_iou
from hmt_jax.grasp.match import detection_points, match_grasps
from hmt_jax.grasp.postprocess import detect_grasps, post_process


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
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--images", type=int, default=885, help="Cornell-sized evaluation")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of the batched side")
    ap.add_argument("--loop-repeats", type=int, default=3, help="timed runs of the loop")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="200 cases, 1 loop run")
    ap.add_argument("--modes", action="store_true", help="only compare raster/polygon IoU")
    args = ap.parse_args(argv)
    if args.modes:
        compare_modes()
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
    # Post-processing the network's maps for the same number of images (random maps), in
    # batches of 32 as an evaluation loop would get them.
    rng = np.random.default_rng(args.seed)
    batch = 32
    raw = rng.normal(0, 1, (batch, 4, 224, 224)).astype(np.float32)
    q, a, w = post_process(raw)
    n_batches = -(-args.images // batch)
    t_pp = timed(lambda: post_process(raw), 3) * n_batches
    t_peaks = timed(lambda: detect_grasps(q, a, w, num_peaks=1), 3) * n_batches
    print(
        f"  + post_process of {n_batches * batch} 224x224 maps {t_pp * 1e3:.0f} ms, "
        f"detect_grasps {t_peaks * 1e3:.0f} ms"
    )


if __name__ == "__main__":
    main()
