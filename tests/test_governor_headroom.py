"""Tests of the head-room's rounding size (gym_nntrack.governor.headroom)."""

from __future__ import annotations

import numpy as np
import pytest
from _governor_helpers import state_in_set, table_certificate

from gym_nntrack.governor import ReferenceGovernor
from gym_nntrack.governor.headroom import rounding_size

EPS = np.finfo(float).eps


@pytest.mark.parametrize("kind", ["test", "shipped"])
def test_two_evaluation_orders_differ_by_less_than_S_eps(kind):
    """The certificate's level of the same points in one batch and one by one (two summation
    orders) differ by at most ``S eps``, which the accepted level ``1 - h`` keeps 16 times."""
    cert = table_certificate(kind)
    gov = ReferenceGovernor(cert)
    S = rounding_size(gov.fn, cert.P, cert.Q, gov._r_nom, None)
    assert S > 0 and gov.accepted_level == 1.0 - max(16 * EPS, 16 * EPS * S)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(200):
        xt, r0 = state_in_set(cert, rng, 1.0)
        r0 = np.atleast_1d(r0)
        batch = cert.level(np.stack([xt, xt * (1 + 1e-3)]), np.stack([r0, r0]))[0]
        single = float(cert.level(xt, r0))
        worst = max(worst, abs(float(batch) - single))
    assert worst <= S * EPS
