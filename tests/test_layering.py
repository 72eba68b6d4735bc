"""Layering: the core package ``gym_nntrack`` imports neither ``agents`` nor torch, SB3 or Ray.

Every module of the package is imported in a fresh interpreter, one after the other; after each
import ``sys.modules`` is searched for the forbidden top-level packages, so a failure names the
module that pulled them in. (A user who only certifies weights or runs the governor must not pay
for torch; ``agents`` sits above ``gym_nntrack``, never below it.)
"""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import gym_nntrack

FORBIDDEN = ("agents", "torch", "stable_baselines3", "ray")

_PROBE = """
import importlib, json, sys
forbidden = set(json.loads(sys.argv[1]))
found = {}
for name in json.loads(sys.argv[2]):
    importlib.import_module(name)
    hit = sorted({m.split(".")[0] for m in sys.modules} & forbidden)
    if hit:
        found[name] = hit
        break
print(json.dumps(found))
"""


def _modules() -> list[str]:
    names = [info.name for info in pkgutil.walk_packages(gym_nntrack.__path__, prefix="gym_nntrack.")]
    return ["gym_nntrack", *sorted(n for n in names if not n.endswith("__main__"))]


def _probe(modules: list[str]) -> dict[str, list[str]]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(FORBIDDEN), json.dumps(modules)],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return json.loads(out.stdout)


def test_every_submodule_is_found() -> None:
    mods = _modules()
    for name in ("gym_nntrack.certify", "gym_nntrack.governor", "gym_nntrack.cli.info", "gym_nntrack.envs"):
        assert name in mods


def test_core_imports_no_agents_and_no_torch() -> None:
    found = _probe(_modules())
    assert found == {}, f"importing these modules pulled in forbidden packages: {found}"


def test_the_probe_detects_a_forbidden_import() -> None:
    """The probe itself: a module that imports ``agents`` is reported (so the test can fail)."""
    found = _probe(["gym_nntrack", "agents.default_network"])
    assert found == {"agents.default_network": ["agents"]}


def _imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` statement of ``path`` names, lazy imports inside functions too."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def test_the_generic_solver_imports_no_certification_module() -> None:
    """``gym_nntrack.sdp`` is the generic solver: the certification modules build on it, not the reverse."""
    sdp_dir = Path(gym_nntrack.__file__).parent / "sdp"
    files = sorted(sdp_dir.glob("*.py"))
    assert len(files) >= 5
    upward = ("gym_nntrack.certify", "gym_nntrack.governor", "gym_nntrack.envs", "gym_nntrack.cli")
    bad = {f.name: sorted(m for m in _imported_modules(f) if m.startswith(upward)) for f in files}
    assert {k: v for k, v in bad.items() if v} == {}
