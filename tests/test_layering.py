"""Layering: the core package ``gym_nntrack`` imports neither ``agents`` nor torch, SB3 or Ray.

Every module of the package is imported in a fresh interpreter, one after the other; after each
import ``sys.modules`` is searched for the forbidden top-level packages, so a failure names the
module that pulled them in. (A user who only certifies weights or runs the governor must not pay
for torch; ``agents`` sits above ``gym_nntrack``, never below it.)
"""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys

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
