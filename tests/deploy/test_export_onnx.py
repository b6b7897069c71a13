"""ONNX export (jax2onnx) run by onnxruntime against the live JAX model, on the tiny preset."""

from __future__ import annotations

import subprocess
import sys

import jax
import numpy as np
import pytest

from hmt_jax.testing import assert_matches_live, peak_images, tiny_export_model

pytest.importorskip("jax2onnx", reason="ONNX export needs jax2onnx (the test extra)")
pytest.importorskip("onnxruntime", reason="ONNX export needs onnxruntime (the test extra)")

from hmt_jax.deploy import (
    export,
    export_onnx,  # noqa: E402
)
from hmt_jax.deploy.predictor import GraspPredictor  # noqa: E402

K = 3
# Float32 parity: onnxruntime and XLA sum the convolutions, matmuls and smoothing taps in
# different orders, so the maps differ by rounding only (measured: 2.7e-7 of each map's
# largest magnitude on this model); 1e-5 of scale leaves room for another CPU's kernels.
REL = 1e-5


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(model, config, path): the CLI's .onnx export of the tiny model, batch 1, top-3."""
    model, config = tiny_export_model()
    out = tmp_path_factory.mktemp("onnx") / "model.onnx"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("hmt_jax.train.checkpoints.load_model", lambda path: (model, config))
        rc = export.main(["--checkpoint", "unused", "--out", str(out), "--num-grasps", str(K)])
    assert rc == 0
    return model, config, out


def test_cli_export_runs_in_onnxruntime_like_the_live_model(exported):
    model, config, path = exported
    call, meta = export_onnx.load_onnx(path)
    assert (meta["image_size"], meta["in_channels"], meta["batch"]) == (64, 4, 1)
    assert meta["num_grasps"] == K and meta["scan_impl"] == "reference"
    live_fn = jax.jit(export.inference_fn(model, K))
    for x in peak_images(2):
        live = {k: np.asarray(v) for k, v in live_fn(x[None]).items()}
        assert_matches_live(call(x[None]), live, REL)
    with pytest.raises(ValueError, match=r"image must be \(1, 64, 64, 4\)"):
        call(np.zeros((2, 64, 64, 4), np.float32))


def test_fused_scan_and_batch_two(tmp_path):
    model, config = tiny_export_model()
    path = export_onnx.export_onnx(
        model, config, tmp_path / "b2.onnx", num_grasps=K, batch=2, scan_impl="fused"
    )
    call, meta = export_onnx.load_onnx(path)
    x = peak_images(2)
    live = {k: np.asarray(v) for k, v in jax.jit(export.inference_fn(model, K))(x).items()}
    assert_matches_live(call(x), live, REL)
    with pytest.raises(ValueError, match="does not convert to ONNX"):
        export_onnx.convert(model, config, scan_impl="associative")


def test_predictor_from_onnx_needs_no_jax(exported, tmp_path):
    model, config, path = exported
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (90, 120, 3), dtype=np.uint8)
    depth = (0.7 + 0.05 * rng.standard_normal((90, 120))).astype(np.float32)
    np.save(tmp_path / "rgb.npy", rgb)
    np.save(tmp_path / "depth.npy", depth)
    # A robot without jax: the import of jax fails, and the ONNX predictor still runs.
    script = f"""
import sys
sys.modules["jax"] = None
import numpy as np
from hmt_jax.deploy.predictor import GraspPredictor
g = GraspPredictor.from_onnx({str(path)!r}).predict(
    rgb=np.load({str(tmp_path / "rgb.npy")!r}), depth=np.load({str(tmp_path / "depth.npy")!r}))
np.save({str(tmp_path / "center.npy")!r}, g.center)
np.save({str(tmp_path / "q.npy")!r}, g.maps["q"])
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    live_fn = jax.jit(export.inference_fn(model, K))
    meta = export_onnx.load_onnx(path)[1]
    live = GraspPredictor(lambda x: {k: np.asarray(v) for k, v in live_fn(x).items()}, meta)
    want = live.predict(rgb=rgb, depth=depth)
    q = np.load(tmp_path / "q.npy")
    np.testing.assert_allclose(q, want.maps["q"], rtol=0, atol=REL * np.abs(want.maps["q"]).max())
    np.testing.assert_array_equal(np.load(tmp_path / "center.npy"), want.center)


def test_bad_paths_give_clear_errors(exported, tmp_path):
    with pytest.raises(ValueError, match="missing.onnx: no such ONNX file"):
        export_onnx.load_onnx(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a protobuf")
    with pytest.raises(ValueError, match="junk.onnx: not an ONNX model onnxruntime can load"):
        export_onnx.load_onnx(junk)
    import onnx

    plain = onnx.load(exported[2])
    del plain.metadata_props[:]
    other = tmp_path / "other.onnx"
    onnx.save(plain, other)
    with pytest.raises(ValueError, match="other.onnx: an ONNX model, but not an hmt export"):
        GraspPredictor.from_onnx(other)


def test_edge_pad_equals_jnp_pad():
    x = jax.random.normal(jax.random.key(0), (2, 5, 7))
    for widths in (((0, 0), (3, 3), (0, 0)), ((1, 0), (0, 0), (2, 4)), ((0, 0),) * 3):
        want = jax.numpy.pad(x, widths, mode="edge")
        np.testing.assert_array_equal(export_onnx.edge_pad(x, widths), want)
