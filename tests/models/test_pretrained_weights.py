"""Weights files (hmt_jax.models.weights) and the GR-ConvNet torch import: the authors' Cornell
network against the reference's recorded outputs, any channel size, the reference's per-head
dropout, and every bad file named with what differs."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmt_jax.models.grconvnet import (
    GRConvNet,
    grconvnet_torch_state_dict,
    load_torch_grconvnet,
    xavier,
)
from hmt_jax.models.weights import (
    WeightsFileError,
    grconvnet_from_weights,
    read_weights,
    write_weights,
)
from hmt_jax.testing import FIXTURES, SHARED
from hmt_jax.tools import parity

FIXTURE = FIXTURES / "grconvnet_pretrained_0.npz"
# One compiled program per model and mode instead of op-by-op dispatch (3x faster here).
forward = nnx.jit(lambda m, x: m(x))
SHARED_WEIGHTS = SHARED / "models" / "grconvnet3_cornell_rgbd_ch16.npz"


def _fixture_weights(tmp_path, name="w.npz", drop=(), **changes):
    """The fixture's weights (and architecture meta) as a weights file, with edits."""
    fx = parity.load_fixture(FIXTURE)
    params = {k: v for k, v in fx.group("param").items() if k not in drop}
    meta = {"architecture": dict(fx.meta["architecture"])}
    for k, v in changes.items():
        if k == "architecture":
            meta["architecture"].update(v)
        else:
            params[k] = v
    return write_weights(tmp_path / name, params, meta)


def test_parity_kind_grconvnet_pretrained(capsys):
    # Raw maps within 1e-5 of each map's scale (float32 convolutions summed in another order
    # than torch's: measured ~1e-6), post-processed maps the same, the top-1 grasp's pixel,
    # max_iou and success exactly: a transposed kernel or swapped head is off by O(1).
    assert parity.main(["-v", str(FIXTURE)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("PASS  grconvnet_pretrained")
    for j in range(3):
        for name in ("raw/pos", "raw/width", "post/q", "grasp/position", "max_iou", "success"):
            assert f"ok  {j}/{name}" in out


def test_parity_catches_swapped_heads(tmp_path, capsys):
    # cos and sin heads exchanged: the layout slip a wrong import would make.
    with np.load(FIXTURE) as z:
        arrays = {k: z[k] for k in z.files}
    for part in ("weight", "bias"):
        a, b = f"param/cos_output.{part}", f"param/sin_output.{part}"
        arrays[a], arrays[b] = arrays[b], arrays[a]
    np.savez(tmp_path / "bad.npz", **arrays)
    assert parity.main([str(tmp_path / "bad.npz")]) == 1
    out = capsys.readouterr().out
    assert out.startswith("FAIL") and "BAD 0/raw/cos" in out


def test_shared_weights_file_is_the_fixtures_network():
    if not SHARED_WEIGHTS.is_file():
        pytest.skip(f"{SHARED_WEIGHTS} absent (../shared/models)")
    wf = read_weights(SHARED_WEIGHTS)
    model, arch = grconvnet_from_weights(wf)
    assert (arch.in_channels, arch.channel_size, arch.dropout) == (4, 16, 0.1)
    assert model.dropout.rate == 0.1 and model.channel_size == 16
    fx = parity.load_fixture(FIXTURE)
    np.testing.assert_array_equal(
        np.asarray(model.res[2].conv1.kernel[...]),
        fx["param/res3.conv1.weight"].transpose(2, 3, 1, 0),
    )


@pytest.mark.parametrize("cin, c, rate", [(1, 8, 0.0), (3, 4, 0.25)])
def test_round_trip_any_channel_size(tmp_path, cin, c, rate):
    src = GRConvNet(cin, c, rate, rngs=nnx.Rngs(1))
    src.bn3.mean[...] = jnp.linspace(-1, 1, 4 * c)  # non-default statistics travel too
    src.eval()
    sd = grconvnet_torch_state_dict(src)
    assert sd["conv1.weight"].shape == (c, cin, 9, 9)
    assert sd["conv4.weight"].shape == (4 * c, 2 * c, 4, 4)  # ConvTranspose2d (in, out, k, k)
    assert sd["width_output.weight"].shape == (1, c, 2, 2)
    arch_meta = {"input_channels": cin, "channel_size": c, "dropout": rate > 0, "prob": rate}
    path = write_weights(tmp_path / "w.npz", sd, {"architecture": arch_meta})
    model, arch = grconvnet_from_weights(path)
    assert (arch.in_channels, arch.channel_size, arch.dropout) == (cin, c, rate)
    x = jax.random.normal(jax.random.key(0), (2, 32, 32, cin))
    np.testing.assert_array_equal(np.asarray(forward(model, x)), np.asarray(forward(src, x)))


def test_dropout_is_per_head_in_train_mode():
    # The reference has one nn.Dropout per head: four independent masks. With four identical
    # heads, a shared mask would give four identical maps.
    model = GRConvNet(2, 4, 0.5, rngs=nnx.Rngs(0))
    model.heads.kernel[...] = jnp.repeat(model.heads.kernel[..., :1], 4, axis=-1)
    model.heads.bias[...] = jnp.zeros(4)
    x = jax.random.normal(jax.random.key(1), (1, 8, 8, 2))
    model.eval()
    y = np.asarray(model(x))
    assert np.all(y == y[..., :1])
    model.train()
    y = np.asarray(model(x))
    assert not np.allclose(y[..., 0], y[..., 1]) and not np.allclose(y[..., 2], y[..., 3])
    model.dropout.rate = 0.0  # no dropout: train mode takes the one-convolution path again
    y = np.asarray(model(x))
    assert np.all(y == y[..., :1])


def test_xavier_bound():
    k = np.asarray(xavier(jax.random.key(0), (9, 9, 16, 32)))
    bound = np.sqrt(6 / (81 * (16 + 32)))
    assert np.abs(k).max() <= bound and np.abs(k).max() > 0.99 * bound
    assert abs(k.std() / (bound / np.sqrt(3)) - 1) < 0.02


def test_import_is_strict_and_names_the_key():
    fx = parity.load_fixture(FIXTURE)
    sd = fx.group("param")
    model = GRConvNet(4, 16, rngs=nnx.Rngs(0))
    load_torch_grconvnet(model, sd)
    with pytest.raises(KeyError, match=r"unexpected keys \['extra.weight'\]"):
        load_torch_grconvnet(model, {**sd, "extra.weight": np.zeros(3)})
    with pytest.raises(KeyError, match="missing key 'res3.bn1.running_mean'"):
        load_torch_grconvnet(model, {k: v for k, v in sd.items() if k != "res3.bn1.running_mean"})
    wrong = {**sd, "conv5.weight": sd["conv5.weight"][:, :-1]}
    with pytest.raises(ValueError, match=r"'conv5.weight' has shape \(32, 15, 4, 4\)"):
        load_torch_grconvnet(model, wrong)


def test_weights_file_errors_say_what_differs(tmp_path):
    good = _fixture_weights(tmp_path)
    with pytest.raises(WeightsFileError, match=r"input channels: the file has 4 \(rgbd\), the "):
        grconvnet_from_weights(good, in_channels=1)
    with pytest.raises(WeightsFileError, match="channel size: the file has 16, the network 32"):
        grconvnet_from_weights(good, channel_size=32)
    with pytest.raises(WeightsFileError, match="input channels.*; channel size"):
        grconvnet_from_weights(good, in_channels=3, channel_size=32)
    # An existing model of other channels.
    from hmt_jax.models.weights import load_grconvnet_weights

    with pytest.raises(WeightsFileError, match="channel size: the file has 16, the network 32"):
        load_grconvnet_weights(GRConvNet(4, 32, rngs=nnx.Rngs(0)), good)
    # Another architecture, by meta or by keys.
    other = _fixture_weights(tmp_path, "o.npz", architecture={"class": "models/ggcnn2.py: GGCNN2"})
    with pytest.raises(WeightsFileError, match="architecture differs.*GGCNN2"):
        grconvnet_from_weights(other)
    ggcnn = write_weights(tmp_path / "g.npz", {"features.0.weight": np.zeros((16, 1, 11, 11))}, {})
    with pytest.raises(WeightsFileError, match="not a grconvnet3 state_dict.*features.0.weight"):
        grconvnet_from_weights(ggcnn)
    # Meta contradicting the arrays, a missing key, a key of the wrong shape.
    lying = _fixture_weights(tmp_path, "l.npz", architecture={"channel_size": 32})
    with pytest.raises(WeightsFileError, match="meta says channel_size 32.*channel_size 16"):
        grconvnet_from_weights(lying)
    missing = _fixture_weights(tmp_path, "m.npz", drop=("res2.bn2.bias",))
    with pytest.raises(WeightsFileError, match=r"m.npz: missing key 'res2.bn2.bias'"):
        grconvnet_from_weights(missing)
    short = _fixture_weights(tmp_path, "s.npz", **{"pos_output.bias": np.zeros(2, np.float32)})
    with pytest.raises(WeightsFileError, match=r"'pos_output.bias' has shape \(2,\)"):
        grconvnet_from_weights(short)


def test_unreadable_weights_files(tmp_path):
    with pytest.raises(WeightsFileError, match="weights file not found"):
        read_weights(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(WeightsFileError, match="junk.npz: cannot read as .npz"):
        read_weights(tmp_path / "junk.npz")
    np.savez(tmp_path / "plain.npz", w=np.zeros(3))
    with pytest.raises(WeightsFileError, match="no 'param/KEY' entries.*convert_torch"):
        read_weights(tmp_path / "plain.npz")
    np.savez(tmp_path / "meta.npz", meta=np.array("{oops"), **{"param/a": np.zeros(1)})
    with pytest.raises(WeightsFileError, match="'meta' is not valid JSON"):
        read_weights(tmp_path / "meta.npz")


def test_weights_without_meta_use_shapes_and_default_dropout(tmp_path):
    fx = parity.load_fixture(FIXTURE)
    path = tmp_path / "bare.npz"
    np.savez(path, **{f"param/{k}": v for k, v in fx.group("param").items()})
    _, arch = grconvnet_from_weights(path)
    assert (arch.in_channels, arch.channel_size, arch.dropout) == (4, 16, 0.1)
    assert json.loads(json.dumps(arch.to_dict())) == arch.to_dict()
