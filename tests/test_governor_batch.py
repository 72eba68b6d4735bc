"""The batched projection (gym_nntrack.governor.batch): a regression case of the session-7 review."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
from _governor_helpers import pendulum_certificate
from _governor_rows_reference import _newton as frozen_newton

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


def _brackets(gov, xt, r, monkeypatch):
    """The arguments of every ``_newton`` call the lane makes for rows ``xt``, requests ``r``."""
    import gym_nntrack.governor.rows as rows

    calls = []
    real = rows._newton

    def spy(*args):
        calls.append(args)
        return real(*args)

    with monkeypatch.context() as mp:
        mp.setattr(rows, "_newton", spy)
        gov.step.project_rows(xt, r)
    return calls


def test_newton_equals_the_four_array_form_bit_for_bit(monkeypatch):
    """The stacked bracket of ``_newton`` returns the earlier form's roots exactly, on the lane's
    own brackets: the review's adversarial certificate and the pendulum's, random states and
    requests in and beyond the range; plus random cells, ends and request positions."""
    from gym_nntrack.governor.batch import _newton

    rng = np.random.default_rng(7)
    cert, x, r = _review_certificate()
    cases = [(ReferenceGovernor(cert), np.stack([x] * 3), np.full(3, r[0]))]
    pend = pendulum_certificate()
    gov = ReferenceGovernor(pend)
    xs = pend.xt_star(rng.uniform(-0.3, 0.3, (200, 1))) + 0.05 * rng.standard_normal((200, 3))
    cases.append((gov, xs, rng.uniform(-1.5, 1.5, 200)))
    n = 0
    for g, xt, req in cases:
        for args in _brackets(g, xt, req, monkeypatch):
            got, want = _newton(*args), frozen_newton(*args)
            assert np.array_equal(got, want, equal_nan=True)
            n += int(np.isfinite(got).sum())
    # random fine cells, each with a state on the level set target through a random point of it
    ft, target = gov.table.fine, gov.step.target
    i = rng.integers(0, ft.phi.size - 1, 500)
    rho = ft.phi[i] + rng.random(500) * (ft.phi[i + 1] - ft.phi[i])
    d = rng.standard_normal((500, 3))
    d /= np.sqrt(np.einsum("ij,jk,ik->i", d, pend.P, d))[:, None]
    q = pend.Q[0, 0] * (rho - pend.r_nom[0]) ** 2
    xt = pend.xt_star(rho[:, None]) + np.sqrt(np.maximum(target - q, 0.0))[:, None] * d
    adm_left = pend.level(xt, ft.phi[i, None]) <= target
    t_r = np.where(rng.random(500) < 0.3, rng.random(500), np.nan)
    args = (ft, xt, i, adm_left, t_r, target, rng.random(500) < 0.9)
    got = _newton(*args)
    assert np.array_equal(got, frozen_newton(*args), equal_nan=True)
    assert n > 50 and np.isfinite(got).sum() > 100
    # strongly nonlinear random sextics (Newton leaves the bracket: the Illinois secant and the
    # bisection fallback run), with a state on the cell's node so that p is the table's polynomial
    from types import SimpleNamespace

    K = 401
    coef = rng.standard_normal((K - 1, 7)) * 10.0 ** rng.uniform(-3, 3, (K - 1, 7))
    fake = SimpleNamespace(
        table=SimpleNamespace(P=np.eye(3), scale=1.0),
        Sf=np.zeros((K, 3)),
        Pa=np.zeros((K - 1, 3, 3)),
        coef=coef,
        phi=np.linspace(0.0, 1.0, K),
    )
    i = np.arange(K - 1)
    adm_left = coef[:, 0] <= 0.0
    args = (fake, np.zeros((K - 1, 3)), i, adm_left, np.full(K - 1, np.nan), 0.0, np.ones(K - 1, bool))
    got = _newton(*args)
    assert np.array_equal(got, frozen_newton(*args), equal_nan=True)
    assert np.isfinite(got).sum() > 100


def _cells_oracle(ft, xt, xPx, rows, cells, e_a, e_b):
    """The order of ``FineTable._clearer``: the coarse piece test, then the fine cells' first
    test and the fine piece test on the coarse cells it leaves."""
    from gym_nntrack.governor.batch import _piece_test

    tab, F = ft.table, ft.F
    clear = _piece_test(tab.rho, tab.lip, tab.q, tab.rn, e_a, e_b, cells)
    for j in np.flatnonzero(~clear):
        idx = cells[j] * F + np.arange(F + 1)
        Lf = ft.Cf[idx] - np.einsum("kn,n->k", ft.G2f[idx], xt[rows[j]]) + xPx[rows[j]]
        ef = np.sqrt(np.maximum(Lf - ft.qf[idx], 0.0))
        fc = idx[:-1]
        bad = np.flatnonzero((ef[:-1] + ef[1:] - ft.lipw_f[fc]) <= ft.thr2_f[fc])
        ok = _piece_test(ft.phi, ft.lip_f, tab.q, tab.rn, ef[bad], ef[bad + 1], fc[bad])
        clear[j] = bool(ok.all())
    return clear


def test_cells_cleared_equals_the_clearer_order():
    """Fine first test before the coarse piece test: the same answer per (row, cell) pair as the
    coarse piece test first, on every pair the first test leaves for states in and out of the
    set (pairs cleared by each test alone, by both and by neither all occur)."""
    from gym_nntrack.governor.batch import _cells_cleared, _piece_test

    rng = np.random.default_rng(3)
    pend = pendulum_certificate()
    gov = ReferenceGovernor(pend)
    sp, ft = gov.step, gov.table.fine
    xt = pend.xt_star(rng.uniform(-0.3, 0.3, (300, 1)))
    d = rng.standard_normal(xt.shape)
    d /= np.sqrt(np.einsum("ij,jk,ik->i", d, pend.P, d))[:, None]
    xt += rng.uniform(0.0, 1.6, (300, 1)) * d
    xPx = (np.dot(xt, sp.P) * xt).sum(1)
    e = np.sqrt(np.maximum(sp.Cc - np.dot(xt, sp.G2cT) + xPx[:, None] - sp.qc, 0.0))
    rows, cells = np.nonzero((e[:, :-1] + e[:, 1:] - sp.lipwc) <= sp.thr2c)
    e_a, e_b = e[rows, cells], e[rows, cells + 1]
    got = _cells_cleared(ft, xt, xPx, rows, cells, e_a, e_b)
    assert np.array_equal(got, _cells_oracle(ft, xt, xPx, rows, cells, e_a, e_b))
    assert got.any() and (~got).any()
    # the fine first test made weaker at random (a copy of the table): the coarse piece test and
    # the fine piece test then decide pairs too, and the orders must still agree
    hits = np.zeros(2, int)
    for scale in (1.5, 3.0, 10.0):
        weak = copy.copy(ft)
        weak.thr2_f = ft.thr2_f * rng.uniform(1.0, scale, ft.thr2_f.size)
        got = _cells_cleared(weak, xt, xPx, rows, cells, e_a, e_b)
        assert np.array_equal(got, _cells_oracle(weak, xt, xPx, rows, cells, e_a, e_b))
        piece = _piece_test(sp.g, ft.table.lip, ft.table.q, ft.table.rn, e_a, e_b, cells)
        idx = cells[:, None] * ft.F + np.arange(ft.F + 1)
        Lf = ft.Cf[idx] - np.einsum("pkn,pn->pk", ft.G2f[idx], xt[rows]) + xPx[rows][:, None]
        ef = np.sqrt(np.maximum(Lf - ft.qf[idx], 0.0))
        first = ((ef[:, :-1] + ef[:, 1:] - ft.lipw_f[idx[:, :-1]]) > weak.thr2_f[idx[:, :-1]]).all(1)
        hits += [int((piece & ~first).sum()), int((got & ~piece & ~first).sum())]
    assert hits.min() > 0, hits  # pairs cleared only by the coarse piece test / the fine one
