"""Smoke test of ``benchmarks/audit_soundness.py`` (the independent soundness campaign).

A small campaign must find no violation for the sound rules; the audit's own simulator agrees
with the library's loop, and it does see the violations of the paper's (unsound) rule on the
shipped network, so a zero is a measurement, not a blind spot.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

_PATH = Path(__file__).parents[1] / "benchmarks" / "audit_soundness.py"
_spec = importlib.util.spec_from_file_location("audit_soundness", _PATH)
assert _spec is not None and _spec.loader is not None
audit_soundness = importlib.util.module_from_spec(_spec)
sys.modules["audit_soundness"] = audit_soundness
_spec.loader.exec_module(audit_soundness)


def test_small_campaign_sound_rules_have_no_violation() -> None:
    res = audit_soundness.run(n_networks=3, samples=100, steps=60, seed=1, tight_every=3)
    sound = {k: v for k, v in res["totals"].items() if "paper" not in k}
    assert sum(t["certificates"] for t in sound.values()) >= 3
    assert sum(t["trajectories"] for t in sound.values()) >= 300
    for name, tot in sound.items():
        assert tot["violating_trajectories"] == 0, name
        assert tot["max_level"] <= 1.0, name


def test_own_simulator_matches_the_library_loop() -> None:
    """The audit's closed loop (its own code) agrees with gym_nntrack's on a generated network."""
    from gym_nntrack import Plant, TrackingLoop

    rng = np.random.default_rng(3)
    A, B, C = audit_soundness.random_plant(rng, mimo=True)
    Kx, k_xi = audit_soundness.lqr(A, B, C)
    M, Mu = audit_soundness.steady_map(A, B, C)
    own = audit_soundness.random_network(rng, Kx, M)
    net = audit_soundness.to_library(own, A.shape[0], C.shape[0])
    loop = audit_soundness.Loop(A, B, C, k_xi, own, M, Mu)
    lib = TrackingLoop(Plant(A, B, C, 0.02), k_xi)
    r = rng.uniform(-0.2, 0.2, (50, 2))
    xt = loop.xt_star(r) + 0.05 * rng.standard_normal((50, 6))
    np.testing.assert_allclose(loop.xt_star(r), lib.xt_star(r, net), atol=1e-9)
    np.testing.assert_allclose(loop.step(xt, r), lib.step(xt, net.controller(xt[:, :4], r), r), atol=1e-12)


def test_audit_detects_the_paper_rule_violation_on_the_shipped_network() -> None:
    from gym_nntrack import certify, default_network, pendulum

    net, p = default_network(), pendulum()
    own = audit_soundness.OwnNet(list(net.weights), list(net.biases), [a.spec for a in net.activations])
    M, Mu = audit_soundness.steady_map(p.A, p.B, p.C)
    loop = audit_soundness.Loop(p.A, p.B, p.C, np.eye(1), own, M, Mu)
    cert = certify(net, theorem="reference-set", sectors="paper", objective="range")
    assert cert.status == "certified_paper_rule"
    res = audit_soundness.audit(cert, loop, 2000, 100, np.random.default_rng(0))
    assert res["confirmed_rises"] > 0 and res["max_level"] > 1.0
