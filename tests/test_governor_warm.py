"""Tests of the warm start of the per-step projection (gym_nntrack.governor.warm)."""

from __future__ import annotations

import numpy as np
import pytest
from _governor_helpers import state_in_set

from gym_nntrack.governor import ReferenceGovernor


def _xPx(gov, xt):
    return float(xt @ gov.fn.P @ xt)


@pytest.mark.parametrize("left", [True, False])
@pytest.mark.parametrize("seed", range(6))
def test_cells_the_prefix_covers_hold_no_admissible_reference(cert, gov, left, seed):
    """After anchoring (one projection of a request beyond an end), every cell ``covered`` says
    is free at a moved state is free there by the certificate's own level (dense check), for
    moves from tiny to larger than the slacks."""
    rng = np.random.default_rng(seed)
    sp = gov.step
    request = -5.0 if left else 5.0
    seen = 0
    for _ in range(20):
        xt0 = state_in_set(cert, rng, 0.9)[0]
        sp._prefix[left].clear()
        if sp.project(xt0, request, _xPx(gov, xt0)) is None:
            continue
        for scale in (1e-6, 1e-4, 1e-3, 1e-2, 1e-1):
            d = rng.standard_normal(xt0.size)
            xt = xt0 + scale * d / np.sqrt(d @ cert.P @ d)
            n = sp._prefix[left].covered(xt.tolist())
            if n == 0:
                continue
            seen += 1
            phi = sp.phi
            cells = np.arange(n) if left else sp.K - 2 - np.arange(n)
            t = np.linspace(0.0, 1.0, 33)
            pts = (phi[cells][:, None] + (phi[cells + 1] - phi[cells])[:, None] * t).ravel()
            lev = cert.level(np.broadcast_to(xt, (pts.size, xt.size)), pts[:, None])
            assert np.all(lev > 1.0), (scale, n, float(lev.min()))
    assert seen > 0  # the prefix is used at all (else this test checks nothing)


@pytest.mark.parametrize("request_", [-1.0, 1.0])
def test_warm_answers_are_those_of_the_full_scan(cert, gov, request_):
    """Along closed-loop trajectories of the certified network (the paper scenario), the warm
    lane (prefix, and the check from the end after a bracket next to it) gives bit for bit the
    answer of the lane without memory (which scans the whole grid)."""
    cold = ReferenceGovernor(cert)
    rng = np.random.default_rng(3)
    warm_used = at_end = 0
    for _ in range(3):
        xt = state_in_set(cert, rng, 0.9)[0]
        r_hat = None
        for _ in range(400):  # long enough for the answer to settle next to the end
            got = gov.step.project(xt, request_, _xPx(gov, xt))
            cold.step.forget()  # no prefix, no last bracket: the full scan
            ref = cold.step.project(xt, request_, _xPx(cold, xt))
            assert got == ref
            warm_used += gov.step._prefix[request_ < 0].covered(xt.tolist()) > 0
            at_end += 0 <= gov.step._last[request_ < 0] < 4 * gov.step.F
            if got is None:
                break
            r_hat = got[0]
            u = cert.network.controller(xt[: cert.loop.n_x], np.array([r_hat]))
            xt = cert.loop.step(xt, u, np.array([r_hat]))
    assert warm_used > 0 and at_end > 0
