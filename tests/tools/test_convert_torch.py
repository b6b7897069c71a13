"""python -m hmt_jax.tools.convert_torch on the checkpoints users of the reference hold: a
pickled ``GenerativeResnet`` (as its train_network.py saves), a state_dict, a wrapped one.
Needs torch; the weights files it writes are then read with numpy only."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch not installed (pip install torch)")

from flax import nnx  # noqa: E402

from hmt_jax.models.weights import grconvnet_from_weights, read_weights  # noqa: E402
from hmt_jax.tools import convert_torch  # noqa: E402

HERE = Path(__file__).resolve().parent


def _torch_net(cin=4, c=8, prob=0.2, seed=0):
    from torch_grconvnet3 import GenerativeResnet

    torch.manual_seed(seed)
    net = GenerativeResnet(cin, 1, c, dropout=prob > 0, prob=prob)
    with torch.no_grad():  # non-default BatchNorm statistics, as a trained network has
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return net.eval()


def _same_function(net, path, cin):
    # float32 convolutions summed in another order: ~1e-6 of the scale (as the fixture).
    model, arch = grconvnet_from_weights(path)
    x = np.random.default_rng(0).normal(size=(2, 32, 32, cin)).astype(np.float32)
    with torch.no_grad():
        want = torch.cat(net(torch.from_numpy(x).permute(0, 3, 1, 2)), 1).permute(0, 2, 3, 1)
    got = np.asarray(nnx.jit(lambda m, x: m(x))(model, x))
    scale = float(np.abs(want.numpy()).max())
    assert np.abs(got - want.numpy()).max() <= 1e-5 * scale
    return arch


def test_pickled_module_converts_with_its_dropout(tmp_path, capsys):
    net = _torch_net(cin=4, c=8, prob=0.2)
    src = tmp_path / "epoch_30_iou_0.97"
    torch.save(net, src)
    # Unpickling runs code: refused unless asked for.
    assert convert_torch.main([str(src), "--out", str(tmp_path / "w.npz")]) == 2
    assert "--allow-pickle" in capsys.readouterr().out
    assert convert_torch.main([str(src), "--out", str(tmp_path / "w.npz"), "--allow-pickle"]) == 0
    assert "channel_size 8, dropout 0.2" in capsys.readouterr().out
    wf = read_weights(tmp_path / "w.npz")
    a = wf.meta["architecture"]
    assert a["class"] == "torch_grconvnet3.GenerativeResnet" and a["prob"] == 0.2
    assert len(wf.meta["source_sha256"]) == 64 and wf.meta["torch"] == torch.__version__
    assert set(wf.params) == set(net.state_dict())
    arch = _same_function(net, tmp_path / "w.npz", 4)
    assert (arch.in_channels, arch.channel_size, arch.dropout) == (4, 8, 0.2)


def test_state_dict_files_plain_wrapped_and_data_parallel(tmp_path):
    net = _torch_net(cin=1, c=4, prob=0.0)
    plain, wrapped = tmp_path / "sd.pt", tmp_path / "ckpt.pt"
    torch.save(net.state_dict(), plain)
    dp = {f"module.{k}": v for k, v in net.state_dict().items()}
    torch.save({"epoch": 3, "model_state_dict": dp}, wrapped)
    out, meta = convert_torch.convert(plain, tmp_path / "a.npz")
    assert meta["architecture"]["prob"] == 0.1  # unknown in a state_dict: the default
    _same_function(net, out, 1)
    out, meta = convert_torch.convert(wrapped, tmp_path / "b.npz", dropout=0.0)
    assert meta["architecture"]["dropout"] is False
    assert grconvnet_from_weights(out)[1].dropout == 0.0
    _same_function(net, out, 1)


def test_reference_class_found_through_code_dir(tmp_path):
    # A module pickled as inference.models.grconvnet3.GenerativeResnet, as the reference's.
    code = tmp_path / "robotic-grasping"
    (code / "inference" / "models").mkdir(parents=True)
    for init in ("inference", "inference/models"):
        (code / init / "__init__.py").write_text("")
    shutil.copy(HERE / "torch_grconvnet3.py", code / "inference" / "models" / "grconvnet3.py")
    sys.path.insert(0, str(code))
    try:
        from inference.models.grconvnet3 import GenerativeResnet

        torch.manual_seed(0)
        torch.save(GenerativeResnet(4, 1, 4, dropout=True, prob=0.1), tmp_path / "m.pt")
    finally:
        sys.path.remove(str(code))
        for name in [m for m in sys.modules if m.split(".")[0] == "inference"]:
            del sys.modules[name]
    with pytest.raises(convert_torch.ConvertError, match="cannot be imported.*--code-dir"):
        convert_torch.convert(tmp_path / "m.pt", tmp_path / "w.npz", allow_pickle=True)
    try:
        _, meta = convert_torch.convert(
            tmp_path / "m.pt", tmp_path / "w.npz", allow_pickle=True, code_dir=str(code)
        )
    finally:
        sys.path.remove(str(code.resolve()))
        for name in [m for m in sys.modules if m.split(".")[0] == "inference"]:
            del sys.modules[name]
    assert meta["architecture"]["class"] == "inference.models.grconvnet3.GenerativeResnet"


def test_other_networks_and_files_are_refused(tmp_path):
    other = torch.nn.Sequential(torch.nn.Conv2d(1, 16, 11), torch.nn.ReLU())
    torch.save(other.state_dict(), tmp_path / "ggcnn.pt")
    with pytest.raises(convert_torch.ConvertError, match="architecture differs.*0.weight"):
        convert_torch.convert(tmp_path / "ggcnn.pt", tmp_path / "x.npz")
    sd = _torch_net(c=4).state_dict()
    sd["conv2.weight"] = sd["conv2.weight"][:, :3]  # one layer of other channels
    torch.save(sd, tmp_path / "odd.pt")
    with pytest.raises(
        convert_torch.ConvertError, match=r"'conv2.weight' has shape \(8, 3, 4, 4\)"
    ):
        convert_torch.convert(tmp_path / "odd.pt", tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()  # nothing written for a refused checkpoint
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(convert_torch.ConvertError, match="junk.pt"):
        convert_torch.convert(tmp_path / "junk.pt", tmp_path / "x.npz")
    with pytest.raises(convert_torch.ConvertError, match="file not found"):
        convert_torch.convert(tmp_path / "none.pt", tmp_path / "x.npz")
