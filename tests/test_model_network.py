"""Tests of gym_nntrack.model.network: forward pass, .npz format, hashing, output clip, from_torch."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from gym_nntrack import Network, NetworkFormatError, input_maps, pendulum

AUTHORS = Path("/work/shared/reference/authors_2x5_tanh_biasfree.npz")


def _net(seed: int = 0, maps: bool = True, acts: tuple[str, ...] = ("tanh", "tanh")) -> Network:
    rng = np.random.default_rng(seed)
    Ws = (rng.standard_normal((5, 3)), rng.standard_normal((4, 5)), rng.standard_normal((1, 4)))
    bs = (rng.standard_normal(5), rng.standard_normal(4), rng.standard_normal(1))
    Hx, Hr = input_maps(pendulum(), "state_reference") if maps else (None, None)
    return Network(Ws, bs, acts, Hx, Hr)


def test_forward_is_the_layer_recursion() -> None:
    net = _net()
    W0, W1, W2 = net.weights
    b0, b1, b2 = net.biases
    w0 = np.random.default_rng(1).standard_normal((7, 3))
    expected = np.tanh(np.tanh(w0 @ W0.T + b0) @ W1.T + b1) @ W2.T + b2
    assert np.allclose(net.forward(w0), expected, rtol=1e-13, atol=1e-14)
    assert np.allclose(net(w0[0]), expected[0], rtol=1e-13, atol=1e-14)
    x, r = w0[:, :2], w0[:, 2:]
    assert np.allclose(net.controller(x, r), expected, rtol=1e-13, atol=1e-14)  # [x; r] input map
    assert net.layer_sizes == (5, 4) and net.n_neurons == 9 and (net.n_in, net.n_out) == (3, 1)
    with pytest.raises(ValueError, match="last dimension 3"):
        net.forward(np.zeros(2))


def test_npz_round_trip_and_hash(tmp_path: Path) -> None:
    for net in (_net(), _net(maps=False, acts=("relu", "leaky_relu(0.1)"))):
        path = tmp_path / "net.npz"
        net.save(path)
        back = Network.load(path)
        assert back == net and back.sha256() == net.sha256()
        assert all(np.array_equal(a, b) for a, b in zip(back.weights, net.weights, strict=True))
        assert [a.spec for a in back.activations] == [a.spec for a in net.activations]
        assert Network.from_dict(json.loads(json.dumps(net.to_dict()))).sha256() == net.sha256()


def test_hash_follows_the_documented_recipe_and_detects_one_ulp() -> None:
    net = _net()
    h = hashlib.sha256()
    header = {
        "shapes": [list(W.shape) for W in net.weights],
        "activations": [a.spec for a in net.activations],
        "input_maps": [list(net.Hx.shape), list(net.Hr.shape)],
    }
    h.update(json.dumps(header, sort_keys=True).encode())
    for arr in (*net.weights, *net.biases, net.Hx, net.Hr):
        h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
    assert net.sha256() == h.hexdigest()
    assert net.sha256() == _net().sha256()  # stable across constructions
    W0 = net.weights[0].copy()
    W0[2, 1] = np.nextafter(W0[2, 1], np.inf)
    assert (
        Network((W0, *net.weights[1:]), net.biases, net.activations, net.Hx, net.Hr).sha256() != net.sha256()
    )
    assert _net(acts=("tanh", "sigmoid")).sha256() != net.sha256()
    assert _net(maps=False).sha256() != net.sha256()


@pytest.mark.parametrize(
    "weights, biases, acts, match",
    [
        ((np.ones((5, 3)), np.ones((1, 4))), (np.ones(5), np.ones(1)), ("tanh",), "columns"),
        ((np.ones((5, 3)), np.ones((1, 5))), (np.ones(4), np.ones(1)), ("tanh",), "b0"),
        ((np.ones((5, 3)), np.ones((1, 5))), (np.ones(5),), ("tanh",), "bias"),
        ((np.full((5, 3), np.nan), np.ones((1, 5))), (np.ones(5), np.ones(1)), ("tanh",), "NaN"),
        ((np.ones((5, 3)), np.ones((1, 5))), (np.ones(5), np.ones(1)), ("swish",), "unknown activation"),
        ((np.ones((5, 3)), np.ones((1, 5))), (np.ones(5), np.ones(1)), ("tanh", "tanh"), "activations"),
        ((), (), (), "at least one layer"),
    ],
)
def test_validation_errors(weights: tuple, biases: tuple, acts: tuple, match: str) -> None:
    with pytest.raises(NetworkFormatError, match=match):
        Network(weights, biases, acts)


def test_input_map_errors() -> None:
    net = _net(maps=False)
    with pytest.raises(NetworkFormatError, match="both"):
        Network(net.weights, net.biases, net.activations, Hx=np.eye(3))
    with pytest.raises(NetworkFormatError, match="rows"):
        Network(net.weights, net.biases, net.activations, np.eye(2), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="input maps"):
        net.input(np.zeros(2), np.zeros(1))


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(NetworkFormatError, match="not found"):
        Network.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "nolayer.npz", A=np.eye(2))
    with pytest.raises(NetworkFormatError, match="no W0"):
        Network.load(tmp_path / "nolayer.npz")
    np.savez(tmp_path / "nobias.npz", W0=np.ones((2, 2)), b0=np.ones(2), W1=np.ones((1, 2)))
    with pytest.raises(NetworkFormatError, match="missing b1"):
        Network.load(tmp_path / "nobias.npz")
    np.savez(tmp_path / "extra.npz", W0=np.ones((1, 2)), b0=np.ones(1), W2=np.ones((1, 1)))
    with pytest.raises(NetworkFormatError, match="unexpected"):
        Network.load(tmp_path / "extra.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(NetworkFormatError, match="cannot read"):
        Network.load(tmp_path / "junk.npz")


@pytest.mark.skipif(not AUTHORS.exists(), reason="authors' reference network not present")
def test_authors_reference_network_loads() -> None:
    net = Network.load(AUTHORS)
    assert net.layer_sizes == (5, 5) and net.n_in == 2 and net.n_out == 1
    assert all(a.spec == "tanh" for a in net.activations)
    assert all(np.all(b == 0) for b in net.biases)  # bias-free, as the file name says


def test_with_output_clip_is_the_clip() -> None:
    net = _net()
    w0 = 3.0 * np.random.default_rng(4).standard_normal((500, 3))
    kappa = net.forward(w0)
    sym = net.with_output_clip(-1.0, 1.0)
    assert sym.n_hidden_layers == net.n_hidden_layers + 1 and sym.activations[-1].spec.startswith("hardtanh")
    assert np.array_equal(sym.forward(w0), np.clip(kappa, -1.0, 1.0))  # symmetric: exact
    assert np.mean(np.abs(kappa) > 1.0) > 0.1  # the clip is active on part of the data
    asym = net.with_output_clip(-0.5, 2.0)
    assert np.allclose(asym.forward(w0), np.clip(kappa, -0.5, 2.0), rtol=1e-13, atol=1e-14)
    assert sym.Hx is net.Hx or np.array_equal(sym.Hx, net.Hx)
    for lo, hi in ((1.0, -1.0), (-np.inf, 1.0), (0.0, 0.0)):
        with pytest.raises(ValueError, match="low < high"):
            net.with_output_clip(lo, hi)


def test_from_torch_reproduces_the_module() -> None:
    torch = pytest.importorskip("torch")
    nn = torch.nn
    torch.manual_seed(0)
    seq = nn.Sequential(nn.Linear(3, 6), nn.Tanh(), nn.Linear(6, 4), nn.ReLU(), nn.Linear(4, 1)).double()
    net = Network.from_torch(seq)
    w0 = np.random.default_rng(5).standard_normal((100, 3))
    with torch.no_grad():
        ref = seq(torch.from_numpy(w0)).numpy()
    assert net.layer_sizes == (6, 4)
    assert np.allclose(net.forward(w0), ref, rtol=1e-12, atol=1e-13)
    # consecutive Linear layers are multiplied out; a final activation becomes a hidden layer
    seq2 = nn.Sequential(nn.Linear(3, 5), nn.Linear(5, 2), nn.Hardtanh(-0.5, 0.5)).double()
    net2 = Network.from_torch(seq2)
    with torch.no_grad():
        ref2 = seq2(torch.from_numpy(w0)).numpy()
    assert net2.layer_sizes == (2,) and np.allclose(net2.forward(w0), ref2, rtol=1e-12, atol=1e-13)
    with pytest.raises(NetworkFormatError, match="unsupported"):
        Network.from_torch(nn.Sequential(nn.Linear(3, 2), nn.GELU(), nn.Linear(2, 1)))
    with pytest.raises(NetworkFormatError, match="must follow"):
        Network.from_torch(nn.Sequential(nn.Tanh(), nn.Linear(2, 1)))
