"""The largest-margin Farkas candidate (:func:`gym_nntrack.sdp.farkas.margin_dual`): a hair-thin
infeasibility claim gets its verified certificate, feasible problems never get one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_sdp import random_tanh_net

import gym_nntrack.sdp.farkas as farkas_module
from gym_nntrack import Certificate, Network, certify
from gym_nntrack.certify.backends.factored_lmi import _factored_problem
from gym_nntrack.certify.lmi import lmi_structure
from gym_nntrack.certify.sectors import chord_sectors
from gym_nntrack.certify.verify import farkas_evidence
from gym_nntrack.sdp.problem import _sym_index

#: ``generate("random-tanh", (16, 16), 3)`` of benchmarks/generated.py (tests/data/README.md)
_CASE = Path(__file__).parent / "data" / "random_tanh_16x16_seed3.npz"
_CASE_K_XI = 1.0084796503433933


def test_margin_dual_verifies_a_claim_the_ray_cannot(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Thm 2 at d = 0.1: the solver claims infeasibility; the projected ray fails the check on
    ``C_P`` (+1e-10) and its polish finds no margin, so without the largest-margin point the
    status is ``not_certified``; with it, ``infeasible`` with ``C_P <= -1e-7 I`` and every
    multiplier coefficient negative, re-verified from the stored evidence after a save/load."""
    net = Network.load(_CASE)
    cert = certify(net, theorem="local", d=0.1, k_xi=_CASE_K_XI)
    assert cert.status == "infeasible", cert.reason
    m = cert.verify_infeasibility()
    assert m["farkas_C_P_max_eig"] < -1e-8 and m["farkas_lambda_max"] < 0 and m["farkas_value"] < 0
    assert not np.any(cert.solver["farkas"]["T"])  # zero region duals (homogeneity)
    path = tmp_path / "infeasible.json"
    cert.save(path)
    assert Certificate.load(path).verify_infeasibility() == pytest.approx(m)
    monkeypatch.setattr(farkas_module, "margin_dual", lambda *args, **kw: None)
    without = certify(net, theorem="local", d=0.1, k_xi=_CASE_K_XI)
    assert without.status == "not_certified" and "does not bound P" in without.reason


@pytest.mark.parametrize("seed", range(6))
def test_margin_dual_never_proposes_a_point_for_a_feasible_problem(seed: int) -> None:
    """Seeded random tanh networks at small d, certified by ``certify``: the margin problem is
    unbounded (a strictly feasible point scales up), so no candidate comes out, and the Farkas
    search as a whole finds no verified certificate."""
    rng = np.random.default_rng(2000 + seed)
    widths = (int(rng.integers(3, 9)),) * 2
    d = float(rng.choice([0.01, 0.02, 0.05]))
    net, loop = random_tanh_net(seed, widths)
    cert = certify(net, theorem="local", d=d)
    if not cert.certified:
        pytest.skip(f"seed {seed} is not certified at d = {d}: {cert.reason}")
    sec = chord_sectors(net, loop.steady_state(np.zeros(1), net).v, d)
    s = lmi_structure(net, loop, "local")
    hom = _factored_problem(s.G, s.Rv, sec.alpha, sec.beta, None, None, 1e-6, 1e-6, 1.0, 1.0)
    assert farkas_module.margin_dual(hom) is None
    assert isinstance(farkas_evidence(s, sec, np.full(s.n1, d), 1e-6), str)


def test_margin_problem_is_the_homogeneous_search() -> None:
    """Block 0 gains ``tau I`` and loses ``F_0``; the other blocks lose ``F_0``; one
    normalisation row ``tr P + sum lambda >= 1``; the objective is ``tau`` alone."""
    net, loop = random_tanh_net(0, (4, 4))
    sec = chord_sectors(net, loop.steady_state(np.zeros(1), net).v, 0.1)
    s = lmi_structure(net, loop, "local")
    hom = _factored_problem(s.G, s.Rv, sec.alpha, sec.beta, None, None, 1e-6, 1e-6, 1.0, 1.0)
    mp = farkas_module.margin_problem(hom)
    y = np.random.default_rng(0).standard_normal(hom.n_vars)
    tau = 0.7
    yt = np.append(y, tau)
    main = hom.blocks[0].value(y) - hom.blocks[0].F0
    np.testing.assert_allclose(mp.blocks[0].value(yt), main + tau * np.eye(main.shape[0]), atol=1e-12)
    np.testing.assert_allclose(mp.blocks[1].value(yt), hom.blocks[1].value(y) - hom.blocks[1].F0, atol=1e-12)
    a, b = _sym_index(int(hom.meta["n_xt"]))
    expected = y[hom.slices["P"]][a == b].sum() + y[hom.nonneg].sum() - 1.0
    assert mp.blocks[-1].value(yt)[0, 0] == pytest.approx(expected)
    assert mp.c[-1] == 1.0 and not np.any(mp.c[:-1])
