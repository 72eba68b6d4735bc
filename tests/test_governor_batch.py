"""The batched projection (gym_nntrack.governor.batch): a regression case of the session-7 review."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
from _governor_helpers import pendulum_certificate

from gym_nntrack import Network, input_maps
from gym_nntrack.governor import ReferenceGovernor

CASE = Path(__file__).parent / "data" / "governor_newton_case.npz"


def _review_certificate():
    """The review's adversarial level function: the test certificate with a 3-6-6-1 ReLU network
    and another ``P``, ``Q``, ``r_nom`` (tests/data/README.md). Its LMIs are not the point, only
    the governor's answers for the certificate's own ``level()``, so its verification is off."""
    z = np.load(CASE)
    base = pendulum_certificate()
    Hx, Hr = input_maps(base.plant, "state_reference")
    net = Network((z["W0"], z["W1"], z["W2"]), (z["b0"], z["b1"], z["b2"]), ("relu", "relu"), Hx, Hr)
    cert = copy.copy(base)
    for k in ("_level_function", "loop"):
        cert.__dict__.pop(k, None)
    nh = 12
    cert.network, cert.P, cert.Q, cert.r_nom = net, z["P"], z["Q"], z["r_nom"]
    cert.lam, cert.alpha, cert.beta = np.ones(nh), np.zeros(nh), np.ones(nh)
    cert.v_lo, cert.v_hi, cert.d = -np.ones(nh), np.ones(nh), np.ones(2)
    cert.fingerprint = cert._compute_fingerprint()
    cert.verify = lambda: None
    return cert, z["x"], z["r"]


def test_rows_find_the_closest_island_like_the_single_state_path():
    """Two admissible intervals, the nearer one wider than a fine cell: three fixed clamped Newton
    steps left its bracket unconverged and the rows took the far island (0.043 away, 1.5 % of the
    range); the batched answer must be the single-state one, within the resolution."""
    cert, x, r = _review_certificate()
    gov = ReferenceGovernor(cert)
    single = float(gov(x, r).applied[0])
    lo, hi = (float(v[0]) for v in cert.reference_range)
    tol = 1e-9 * (hi - lo)
    for n in (1, 2, 5):
        res = gov.batch(np.stack([x] * n), np.full((n, 1), r[0]))
        assert np.all(np.abs(res.applied[:, 0] - single) <= tol), (n, res.applied[:, 0], single)
        assert np.all(cert.level(np.stack([x] * n), res.applied) <= 1.0)
