"""``nntrack simulate``."""

import pytest

import gym_nntrack
from gym_nntrack.cli import main
from gym_nntrack.model.network import default_network


def test_simulate_plots(tmp_path, capsys):
    out = tmp_path / "sim.png"
    assert main(["simulate", "--reference", "0.1", "--steps", "400", "--plot", str(out)]) == 0
    text = capsys.readouterr().out
    assert "offset" in text
    assert out.stat().st_size > 5_000


def test_simulate_with_governor(tmp_path, capsys):
    cert = gym_nntrack.certify(default_network(), theorem="reference-set", d=0.345)
    if not cert.certified:
        pytest.fail(f"default network not Thm 3 certified: {cert.reason}")
    path = tmp_path / "cert.json"
    cert.save(path)
    assert main(["simulate", "--certificate", str(path), "--reference", "-1", "--steps", "300"]) == 0
    text = capsys.readouterr().out
    applied = float(text.split("applied r = ")[1].split(",")[0])
    lo, hi = cert.reference_range
    assert lo[0] <= applied <= hi[0] < 1.0  # the request -1 was projected into the certified range


def test_simulate_bad_input(tmp_path, capsys):
    assert main(["simulate", "--reference", "0", "--network", str(tmp_path / "none.npz")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["simulate", "--reference", "0", "--steps", "0"]) == 2
    assert main(["simulate", "--reference", "0", "--observation", "output_error"]) == 2
    assert "inputs" in capsys.readouterr().err


def test_simulate_refuses_the_certificate_of_another_network(tmp_path, capsys):
    """Issue 13: governing network B with the certificate of network A exits 2 with one line."""
    from gym_nntrack.model.network import Network

    net = default_network()
    cert = gym_nntrack.certify(net, theorem="reference-set", d=0.345)
    assert cert.certified, cert.reason
    cert_path = tmp_path / "cert.json"
    cert.save(cert_path)
    weights = [W.copy() for W in net.weights]
    weights[0][0, 0] += 1e-3  # another network, same shapes
    other = Network(weights, net.biases, net.activations, net.Hx, net.Hr)
    other_path = tmp_path / "other.npz"
    other.save(other_path)
    code = main(
        ["simulate", "--network", str(other_path), "--certificate", str(cert_path), "--reference", "-1"]
    )
    captured = capsys.readouterr()
    assert code == 2
    assert captured.out == ""  # nothing simulated
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "hash mismatch" in lines[0] and "does not match" in lines[0]
    # the same network file saved as is: accepted
    same_path = tmp_path / "same.npz"
    net.save(same_path)
    args = [
        "--network",
        str(same_path),
        "--certificate",
        str(cert_path),
        "--reference",
        "-1",
        "--steps",
        "50",
    ]
    code = main(["simulate", *args])
    assert code == 0
