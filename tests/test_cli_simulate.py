"""``nntrack simulate``."""

import pytest

import gym_nntrack
from gym_nntrack.cli import main
from gym_nntrack.network import default_network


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
