"""The scripts in examples/ run as-is (small budgets) and print what they claim."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(script: str, *args: str, cwd: Path) -> str:
    env = {**os.environ, "MPLBACKEND": "Agg", "TQDM_DISABLE": "1"}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_reproduce_paper(tmp_path):
    out = run("reproduce_paper.py", str(tmp_path / "out"), "150", cwd=tmp_path)
    assert "Thm 3" in out and "governor:" in out
    assert (tmp_path / "out" / "results.json").is_file()
    assert (tmp_path / "out" / "figure.png").is_file()


def test_governor_demo(tmp_path):
    out = run("governor_demo.py", "--steps", "200", cwd=tmp_path)
    assert "with governor" in out and "(<= 1: True)" in out


@pytest.mark.filterwarnings("ignore")
def test_train_ppo_and_certify(tmp_path):
    pytest.importorskip("stable_baselines3", reason="the example trains with the [rl] extra")
    out = run("train_ppo_and_certify.py", "256", str(tmp_path / "ppo"), "15", cwd=tmp_path)
    assert "export: max |network - model.predict|" in out
    gap = float(out.split("over 1000 observations = ")[1].split()[0])
    assert gap < 1e-5
    for theorem in ("global", "local", "reference-set"):
        assert f"{theorem}:" in out
    assert (tmp_path / "ppo" / "ppo_network.npz").is_file()
