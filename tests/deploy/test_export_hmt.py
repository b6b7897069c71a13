"""The .hmt export's selective scan: portable by default, the C++ kernel on request."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest

from hmt_jax.deploy import export
from hmt_jax.ops import scan_native
from hmt_jax.testing import (
    assert_matches_live,
    needs_cxx,
    peak_images,
    tiny_export_model,
    two_cpu_devices_env,
)

K = 3
# The live model and the exports run the same network on the same CPU; the fused export
# differs from the native live model by the scan's exp (the kernel's polynomial vs XLA's,
# both ~1 ulp) and by summation order: rounding only (measured 1e-7 of scale), so 1e-5.
REL = 1e-5


def _export_cli(tmp_path, model, config, *extra):
    out = tmp_path / "model.hmt"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("hmt_jax.train.checkpoints.load_model", lambda path: (model, config))
        rc = export.main(["--checkpoint", "x", "--out", str(out), "--num-grasps", str(K), *extra])
    assert rc == 0
    return out


def _program_text(path) -> str:
    with zipfile.ZipFile(path) as z:
        return jax.export.deserialize(bytearray(z.read("model.jaxexport"))).mlir_module()


@pytest.fixture(scope="module")
def model():
    return tiny_export_model()


def _live(model, x):
    fn = jax.jit(export.inference_fn(model[0], K))
    return {k: np.asarray(v) for k, v in fn(x).items()}


def test_default_export_is_portable(model, tmp_path):
    """Without --scan-impl the artifact holds no custom call (fused in place of the live
    model's auto/native) and lowers for CPU and CUDA."""
    path = _export_cli(tmp_path, *model)
    _, meta = export.load_exported(path)
    assert meta["platforms"] == ["cpu", "cuda"]
    assert meta["scan_impl"] == export.exportable_scan_impl(model[0]) == "fused"
    assert "native_kernel_abi" not in meta
    assert "hmt_selective_scan" not in _program_text(path)


def test_rank_is_the_runs_unless_overridden_and_travels_in_the_export(model, tmp_path):
    net, config = model
    path = _export_cli(tmp_path, net, config.replace(rank="slack"), "--platforms", "cpu")
    call, meta = export.load_exported(path)
    assert meta["rank"] == "slack"
    x = peak_images(2)
    live = jax.jit(export.inference_fn(net, K, rank="slack"))(x)
    got = call(x)["grasps"]
    np.testing.assert_array_equal(np.isnan(got), np.isnan(np.asarray(live["grasps"])))
    np.testing.assert_allclose(got, np.asarray(live["grasps"]), rtol=REL, atol=1e-4)
    over = _export_cli(tmp_path / "q", net, config.replace(rank="slack"), "--rank", "quality")
    assert export.load_exported(over)[1]["rank"] == "quality"


@needs_cxx
def test_native_export_runs_in_a_fresh_process_like_the_live_model(model, tmp_path):
    """--scan-impl native: the kernel is a custom call in the program; a new process (where
    nothing registered the kernel before) loads it through load_exported and computes what
    the live model does."""
    path = _export_cli(tmp_path, *model, "--scan-impl", "native")
    with zipfile.ZipFile(path) as z:
        meta = json.loads(z.read("meta.json"))
    assert meta["platforms"] == ["cpu"] and meta["scan_impl"] == "native"
    assert meta["native_kernel_abi"] == scan_native.KERNEL_ABI
    assert "hmt_selective_scan_fwd" in _program_text(path)

    x = peak_images(2)
    np.save(tmp_path / "x.npy", x)
    script = f"""
import numpy as np
from hmt_jax.deploy.export import load_exported
call, meta = load_exported({str(path)!r})
np.savez({str(tmp_path / "out.npz")!r}, **call(np.load({str(tmp_path / "x.npy")!r})))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = dict(np.load(tmp_path / "out.npz"))
    assert_matches_live(got, _live(model, x), REL)


@needs_cxx
def test_fused_and_native_exports_agree(model, tmp_path):
    fused = export.export_model(*model, tmp_path / "f.hmt", K, platforms=("cpu",))
    native = export.export_model(*model, tmp_path / "n.hmt", K, ("cpu",), scan_impl="native")
    x = peak_images(2)
    assert_matches_live(export.load_exported(native)[0](x), export.load_exported(fused)[0](x), REL)


def test_native_export_errors(model, tmp_path, capsys):
    both = ("cpu", "cuda")
    with pytest.raises(ValueError, match=r"CPU kernel: export it with platforms=\('cpu',\)"):
        export.export_model(*model, tmp_path / "a.hmt", platforms=both, scan_impl="native")
    with pytest.raises(ValueError, match="scan_impl='bogus' is not one of"):
        export.export_model(*model, tmp_path / "b.hmt", scan_impl="bogus")
    with pytest.raises(SystemExit):  # the CLI names the argument problem and exits 2
        _export_cli(tmp_path, *model, "--scan-impl", "native", "--platforms", "cpu,cuda")
    assert "platforms=('cpu',)" in capsys.readouterr().err


@needs_cxx
def test_native_export_load_errors(model, tmp_path, monkeypatch):
    path = export.export_model(*model, tmp_path / "n.hmt", K, ("cpu",), scan_impl="native")
    with zipfile.ZipFile(path) as z:
        meta, blob = json.loads(z.read("meta.json")), z.read("model.jaxexport")
    old = tmp_path / "old.hmt"
    with zipfile.ZipFile(old, "w") as z:
        z.writestr("meta.json", json.dumps({**meta, "native_kernel_abi": 0}))
        z.writestr("model.jaxexport", blob)
    with pytest.raises(ValueError, match="old.hmt: holds the native scan kernel of interface 0"):
        export.load_exported(old)

    def no_compiler():
        raise scan_native.KernelBuildError("compiling failed: no c++")

    monkeypatch.setattr(scan_native, "register_kernel", no_compiler)
    with pytest.raises(ValueError, match="n.hmt: .*cannot be built here: compiling failed"):
        export.load_exported(path)


@needs_cxx
def test_native_export_made_on_two_devices_holds_the_plain_kernel(tmp_path):
    """On several devices the kernel's calls are wrapped in custom_partitioning (a Python
    callback no artifact can hold); an export made there must still hold the plain custom
    call, so that a one-device process loads it."""
    script = f"""
import sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
import jax
from hmt_jax.testing import tiny_export_model
from hmt_jax.deploy import export
assert jax.device_count() == 2
export.export_model(*tiny_export_model(), {str(tmp_path / "two.hmt")!r}, 3, ("cpu",), "native")
"""
    proc = subprocess.run(
        [sys.executable, "-c", script], env=two_cpu_devices_env(), capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = _program_text(tmp_path / "two.hmt")
    assert "hmt_selective_scan_fwd" in text and "CustomSPMDPartitioning" not in text
    model = tiny_export_model()
    x = peak_images(2)
    assert_matches_live(export.load_exported(tmp_path / "two.hmt")[0](x), _live(model, x), REL)


def test_damaged_or_interrupted_export_is_named_never_half_written(model, tmp_path, monkeypatch):
    import errno

    path = export.export_model(*model, tmp_path / "m.hmt", K, platforms=("cpu",))
    good = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        meta, blob = json.loads(z.read("meta.json")), z.read("model.jaxexport")
    # A valid zip around half a payload: the checksum in meta.json names it ...
    half = tmp_path / "half.hmt"
    with zipfile.ZipFile(half, "w") as z:
        z.writestr("meta.json", json.dumps(meta))
        z.writestr("model.jaxexport", blob[: len(blob) // 2])
    with pytest.raises(
        ValueError, match="half.hmt: damaged export: .* does not match the checksum"
    ):
        export.load_exported(half)
    # ... and without one (an export made before it) the bytes fail to deserialize by name,
    # not as a bare struct.error.
    del meta["payload_sha256"]
    with zipfile.ZipFile(half, "w") as z:
        z.writestr("meta.json", json.dumps(meta))
        z.writestr("model.jaxexport", blob[: len(blob) // 2])
    with pytest.raises(ValueError, match=r"half.hmt: damaged export: .* does not deserialize"):
        export.load_exported(half)

    # A full disk while writing over an existing export: the old file stays whole.
    real = zipfile.ZipFile.writestr

    def full_disk(self, name, data, *args, **kwargs):
        if name == "model.jaxexport":
            real(self, name, data[:1000], *args, **kwargs)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, name, data, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "writestr", full_disk)
    with pytest.raises(OSError, match="No space left on device"):
        export.export_model(*model, path, K, platforms=("cpu",))
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["half.hmt", "m.hmt"]  # no temp file


def test_meaningless_num_grasps_and_platforms_are_refused_before_loading(model, tmp_path, capsys):
    from hmt_jax import cli

    def never(path):
        raise AssertionError("the checkpoint was loaded before the arguments were checked")

    out = tmp_path / "m.hmt"
    for extra, needle in (
        # 0 made a detector that never returns a grasp, -3 one that returns 2.
        (["--num-grasps", "0"], "--num-grasps 0: must be a whole number >= 1"),
        (["--num-grasps", "-3"], "--num-grasps -3: must be a whole number >= 1"),
        (["--platforms", "cpu,tpuu"], "--platforms cpu,tpuu: 'tpuu' is not one of cpu, cuda"),
        (["--platforms", "gpu"], "'gpu' is not one of cpu, cuda, rocm, tpu (a GPU: cuda or rocm)"),
        (["--platforms", "cpu,cpu"], "--platforms cpu,cpu: a platform is named twice"),
        (["--batch", "0", "--out", str(tmp_path / "m.onnx")], "--batch 0: must be >= 1"),
    ):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("hmt_jax.train.checkpoints.load_model", never)
            argv = ["--checkpoint", "x", "--out", str(out), *extra]
            assert cli.run(export.main, argv, prog="export") == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err, err
    assert list(tmp_path.iterdir()) == []
    # The library refuses them too (the predictor and the ONNX export share inference_fn).
    with pytest.raises(ValueError, match="--num-grasps -3: must be"):
        export.inference_fn(model[0], -3)
    with pytest.raises(ValueError, match="'tpuu' is not one of"):
        export.export_model(*model, out, platforms=("cpu", "tpuu"))
    assert not out.exists()
