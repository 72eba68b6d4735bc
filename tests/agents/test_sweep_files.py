"""agents.sweep.files: the sweep's atomic writes, without importing the gym_nntrack package."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.sweep import files


def test_the_driver_modules_write_without_importing_gym_nntrack(tmp_path: Path) -> None:
    code = f"""
import json, sys
import agents.sweep.runner, agents.sweep.results, agents.sweep.trial
from agents.sweep.files import atomic, write_json, write_text
write_json({str(tmp_path / "a.json")!r}, {{"x": 1}})
write_text({str(tmp_path / "b.txt")!r}, "table")
heavy = sorted(m for m in ("gym_nntrack", "cvxpy", "torch", "scipy") if m in sys.modules)
print(json.dumps({{"heavy": heavy, "file": atomic().__file__}}))
"""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["heavy"] == []
    import gym_nntrack._atomic

    assert os.path.samefile(report["file"], gym_nntrack._atomic.__file__)  # the library's one write
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}
    assert (tmp_path / "b.txt").read_text() == "table"


def test_atomic_is_the_package_module_once_imported() -> None:
    import gym_nntrack._atomic

    assert files.atomic() is gym_nntrack._atomic


def test_write_json_numpy_and_a_failure_leaves_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    files.write_json(str(path), {"a": np.arange(3), "b": np.float64(0.5)})
    assert json.loads(path.read_text()) == {"a": [0, 1, 2], "b": 0.5}
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        files.write_json(str(path), {"bad": object()})
    assert json.loads(path.read_text()) == {"a": [0, 1, 2], "b": 0.5}
    assert sorted(os.listdir(tmp_path)) == ["m.json"]
