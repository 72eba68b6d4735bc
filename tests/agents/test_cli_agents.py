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


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_train_rl_contract(algo: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``nntrack train rl --algo X --timesteps N --seed S -o MODEL.zip`` with no other flag,
    then ``evaluate MODEL.zip --json`` with the contract's keys."""
    import json

    out = tmp_path / f"{algo}.zip"
    steps = "512" if algo == "ppo" else "300"
    assert (
        main(
            [
                "train",
                "rl",
                "--algo",
                algo,
                "--timesteps",
                steps,
                "--seed",
                "1",
                "-o",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    assert out.exists() and f"saved {out}" in capsys.readouterr().out
    assert main(["evaluate", str(out), "--episodes", "2", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert {"converged_fraction", "mean_offset", "mean_return"} <= set(rec)
    assert rec["env"] == "gym_nntrack/PendulumTracking-v1"


def test_train_rl_logs_and_overrides(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, logs = tmp_path / "m.zip", tmp_path / "logs"
    argv = ["train", "rl", "-o", str(out), "--timesteps", "256", "--n-envs", "2", "--log-dir", str(logs),
            "--eval-freq", "128", "--eval-episodes", "1", "--checkpoint-freq", "256", "--no-progress",
            "--hp", "n_steps=64", "batch_size=64", "--env-kwargs", "x0_range=0.05"]  # fmt: skip
    assert main(argv) == 0
    assert (logs / "monitor.csv").exists() and (logs / "best_model.zip").exists()
    assert list((logs / "checkpoints").glob("*.zip"))
    import json

    rec = json.loads((logs / "config.json").read_text())
    assert rec["env_kwargs"] == {"x0_range": 0.05} and rec["resolved_hyperparams"]["n_steps"] == 64


@pytest.mark.parametrize(
    ("extra", "msg"),
    [
        (["--hp", "n_stepz=64"], "unknown hyperparameter 'n_stepz'"),
        (["--env-kwargs", "x0_rang=0.1"], "unknown env kwarg 'x0_rang'"),
        (["--hp", "gamma"], "KEY=VALUE"),
        (["--hyperparams", "missing.yml"], "cannot read hyperparameter file"),
    ],
)
def test_train_rl_bad_input_one_line(
    extra: list[str], msg: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.zip"
    assert main(["train", "rl", "-o", str(out), "--timesteps", "64", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1 and not out.exists()


def test_evaluate_baselines_json(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    assert main(["evaluate", "lqr", "--episodes", "2", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["converged_fraction"] == 1.0 and rec["mean_offset"] < 1e-3


def test_train_rl_certified_writes_verified_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``train rl --certified`` warm-started from a certified BC policy (Thm 2, certified BC
    started at the shipped network): the final model comes with its network and a
    certificate that verifies for it, and so does every certified checkpoint."""
    from gym_nntrack import Network
    from gym_nntrack.certify.certificate import Certificate

    bc = tmp_path / "bc.zip"
    bc_argv = ["train", "imitation", "--certified", "--theorem", "local", "--init-network", "default",
               "-o", str(bc), "--trajectories", "10", "--steps", "50", "--epochs", "5"]  # fmt: skip
    assert main([*bc_argv, "--no-progress"]) == 0
    out, logs = tmp_path / "ppo.zip", tmp_path / "logs"
    argv = ["train", "rl", "--certified", "--theorem", "local", "--bc", str(bc), "-o", str(out),
            "--timesteps", "256", "--n-envs", "2", "--hp", "n_steps=64", "batch_size=64", "--no-progress",
            "--log-dir", str(logs), "--checkpoint-freq", "128"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    cert = Certificate.load(tmp_path / "ppo.cert.json")
    net = Network.load(tmp_path / "ppo.npz")
    assert cert.certified and cert.network_sha256 == net.sha256()
    cert.verify()
    for c in (logs / "certified").glob("*.cert.json"):
        assert Certificate.load(c).certified
