"""Parity checker of the pretrained GR-ConvNet (kind ``grconvnet_pretrained``), registered in
``hmt_jax.tools.parity.CHECKERS``.

The fixture records the reference's whole evaluation of the authors' Cornell GR-ConvNet on
real Jacquard views: the ``JacquardDataset`` input ``input/J/image`` (4, H, W) NCHW, the raw
network maps, the post-processed maps, the top-1 grasp, its ``max_iou`` against
``input/J/gt_points`` and the success flag; ``param/*`` are the weights and ``meta`` their
architecture. We import the weights exactly as a weights file is imported
(``hmt_jax.models.weights``), run our network on the recorded input and our evaluator on our maps:

- raw maps to 1e-5 of each map's scale (float32 convolutions in another order: measured
  ~1e-6);
- the post-processed maps of our raw maps, to the same 1e-5; and of the reference's raw maps
  to float32 precision (1e-6), which isolates the post-processing;
- the top-1 grasp: its pixel exactly, angle, opening and jaw each to 1e-5 relative;
- ``max_iou`` and the success flag exactly (raster IoU, as the reference).
"""

from __future__ import annotations

import re

import numpy as np

from hmt_jax.tools.parity import Comparison, Fixture, FixtureError, close, exact

TOL = 1e-5
F32_TOL = 1e-6
HEADS = ("pos", "cos", "sin", "width")
POST = ("q", "angle", "width")


def _views(fx: Fixture) -> list[str]:
    views = sorted(
        {m.group(1) for k in fx.arrays if (m := re.fullmatch(r"input/(\d+)/image", k))}, key=int
    )
    if not views:
        raise FixtureError(f"{fx.path}: no input/<j>/image entries for kind {fx.kind!r}")
    return views


def check_grconvnet_pretrained(fx: Fixture) -> list[Comparison]:
    from flax import nnx

    from hmt_jax.grasp.decode_reference import detect_grasps, post_process
    from hmt_jax.grasp.match import match_grasps
    from hmt_jax.models.weights import WeightsFile, WeightsFileError, grconvnet_from_weights

    try:
        model, _ = grconvnet_from_weights(WeightsFile(str(fx.path), fx.group("param"), fx.meta))
    except WeightsFileError as e:
        raise FixtureError(str(e)) from None
    views = _views(fx)
    x = np.stack([fx[f"input/{j}/image"] for j in views]).transpose(0, 2, 3, 1)  # NCHW -> NHWC
    raw = np.asarray(nnx.jit(lambda m, x: m(x))(model, x)).transpose(0, 3, 1, 2)  # (N, 4, H, W)
    want_raw = np.stack(
        [np.stack([fx[f"output/{j}/raw/{h}"] for h in HEADS]) for j in views]
    ).astype(np.float32)
    q, angle, width = post_process(raw)
    ours = dict(zip(POST, (q, angle, width), strict=True))
    theirs_raw = dict(zip(POST, post_process(want_raw), strict=True))
    det = detect_grasps(q, angle, width, num_peaks=1)  # (N, 1, 5)
    comps = []
    for i, j in enumerate(views):
        for k, h in enumerate(HEADS):
            comps.append(close(f"{j}/raw/{h}", raw[i, k], want_raw[i, k], TOL))
        for name in POST:
            want = fx[f"output/{j}/post/{name}"]
            comps.append(close(f"{j}/post/{name}", ours[name][i], want, TOL))
            comps.append(
                close(
                    f"{j}/post/{name} (of the reference's raw)", theirs_raw[name][i], want, F32_TOL
                )
            )
        want_g = fx[f"output/{j}/grasp"]  # (5,) row, col, angle, length, width; NaN: none
        comps.append(exact(f"{j}/grasp/position", det[i, 0, :2], want_g[:2]))
        for c, name in ((2, "angle"), (3, "length"), (4, "width")):
            comps.append(close(f"{j}/grasp/{name}", det[i, 0, c], want_g[c], TOL))
        gt = fx[f"input/{j}/gt_points"]
        count = np.array([int(np.sum(~np.isnan(det[i, :, 0])))])
        max_iou, success = match_grasps(det[i : i + 1], count, gt[None], np.array([len(gt)]))
        got_iou = max_iou[0, 0] if count[0] else np.nan
        want_iou = fx[f"output/{j}/max_iou"]
        comps.append(exact(f"{j}/max_iou", np.float64(got_iou), want_iou))
        comps.append(exact(f"{j}/success", success[0], fx[f"output/{j}/success"]))
    return comps
