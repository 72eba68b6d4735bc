"""Tests of gym_nntrack.model.steady_state: the one evaluation of xt*(r), its derivative and its
derivative enclosure (the import path through gym_nntrack.model.loop is kept)."""

from __future__ import annotations

import numpy as np
from _governor_helpers import table_certificate

from gym_nntrack.model import loop as loop_module
from gym_nntrack.model import steady_state


def test_loop_re_exports_the_steady_state_classes() -> None:
    assert loop_module.SteadyStateMap is steady_state.SteadyStateMap
    assert loop_module.SteadyState is steady_state.SteadyState


def test_derivative_matches_central_differences_and_lies_in_the_enclosure() -> None:
    cert = table_certificate("shipped")
    fn = steady_state.SteadyStateMap(cert.loop, cert.network)
    lo, hi = (float(v[0]) for v in cert.reference_range)
    r = np.linspace(lo, hi, 41)[:, None]
    s, ds = fn.xt_star_derivative(r)
    np.testing.assert_allclose(s, fn.xt_star(r), rtol=1e-13, atol=1e-15)  # another evaluation order
    h = 1e-6
    fd = (fn.xt_star(r + h) - fn.xt_star(r - h)) / (2 * h)
    np.testing.assert_allclose(ds[:, :, 0], fd, rtol=1e-6, atol=1e-8)
    # the enclosure of d kappa / dr on boxes around each point holds the derivative there
    k_lo, k_hi = fn.derivative_enclosure(r - 1e-3, r + 1e-3)
    dk = np.linalg.lstsq(fn.T, (ds - fn.S0[None])[..., 0].T, rcond=None)[0].T  # (m, n_u)
    assert np.all(k_lo[:, :, 0] <= dk + 1e-12) and np.all(dk <= k_hi[:, :, 0] + 1e-12)
