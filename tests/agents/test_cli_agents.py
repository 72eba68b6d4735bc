"""``nntrack train imitation``, ``export``, ``evaluate`` end to end (small budgets)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gym_nntrack import Network
from gym_nntrack.cli import main


def test_train_imitation_export_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model, net_path, exported = tmp_path / "bc.zip", tmp_path / "bc.npz", tmp_path / "exp.npz"
    rc = main(["train", "imitation", "-o", str(model), "--network", str(net_path), "--trajectories", "4",
               "--steps", "20", "--epochs", "5", "--no-progress"])  # fmt: skip
    assert rc == 0 and model.exists() and net_path.exists()
    assert "MSE" in capsys.readouterr().out
    assert main(["export", str(model), "-o", str(exported)]) == 0
    a, b = Network.load(net_path), Network.load(exported)
    assert a == b  # same weights, maps and clip whichever way it was exported
    from agents.export import load_model

    obs = np.random.default_rng(0).normal(size=(1000, 3)).astype(np.float32)
    np.testing.assert_allclose(
        b.forward(obs), load_model(model).predict(obs, deterministic=True)[0], atol=1e-6
    )
    assert main(["evaluate", str(exported), "--episodes", "1"]) == 0
    assert "episodes" in capsys.readouterr().out


def test_evaluate_default(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "default", "--episodes", "2"]) == 0
    assert "converged" in capsys.readouterr().out


def test_bad_input_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(tmp_path / "missing.zip"), "-o", str(tmp_path / "n.npz")]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "m.zip").write_text("x")
    assert main(["export", str(tmp_path / "m.zip"), "-o", str(tmp_path / "n.txt")]) == 2
    assert ".npz" in capsys.readouterr().err


def test_no_torch_at_import() -> None:
    """gym_nntrack, its CLI parser and the agents modules import without torch / SB3."""
    import subprocess
    import sys

    code = (
        "import sys, gym_nntrack, gym_nntrack.cli as c; c.build_parser()\n"
        "import agents, agents.mpc, agents.export, agents.imitation, agents.rl\n"
        "import agents.default_network, agents.cli\n"
        "bad = [m for m in ('torch', 'stable_baselines3') if m in sys.modules]\n"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
