"""Tests of the scalar projection on the table (gym_nntrack.governor.scalar, .hermite)."""

from __future__ import annotations

import numpy as np
import pytest
from _governor_helpers import closeness, dense_closest, state_in_set
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gym_nntrack.governor import ReferenceGovernor

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
EPS = np.finfo(float).eps


def state(cert, seed: int, shrink: float = 0.98) -> np.ndarray:
    """A state inside the certified set: level <= shrink at a random certified reference."""
    return state_in_set(cert, np.random.default_rng(seed), shrink)[0]


@SETTINGS
@given(cell=st.integers(0, 10_000), u=st.floats(0.0, 1.0), v=st.floats(0.0, 1.0))
def test_cell_lipschitz_bound_is_sound(gov, cell, u, v):
    """|P^1/2 (xt*(a) - xt*(b))| <= L_j |a - b| for a, b in table cell j (the clearing bound)."""
    tab = gov.table
    j = cell % (tab.rho.size - 1)
    a0, a1 = tab.rho[j], tab.rho[j + 1]
    a, b = a0 + u * (a1 - a0), a0 + v * (a1 - a0)
    if a == b:
        return
    s = gov.fn.xt_star(np.array([[a], [b]]))
    d = s[0] - s[1]
    norm = np.sqrt(d @ gov.fn.P @ d)
    assert norm <= tab.lip[j] * abs(a - b) + 1e-12


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), request=st.floats(-2.0, 2.0))
def test_fast_and_general_paths_are_sound_and_agree(cert, gov, seed, request):
    """Both paths return a reference with the certificate's level <= 1 (1-D call), equally close."""
    xt = state(cert, seed)
    r = np.array([request])
    lev = float(cert.level(xt, r))
    if lev <= gov.accepted_level:
        assert gov(xt, r).applied[0] == request
        return
    fast = gov.table.fine.project(xt, request, lev)
    c, found, level = gov.table.project(xt[None], r, np.array([lev]))
    assert found[0]
    assert cert.level(xt, c) <= 1.0 and level[0] <= gov.accepted_level
    tol = closeness(gov)
    if fast is not None:
        assert cert.level(xt, np.array([fast[0]])) <= 1.0 and fast[1] <= gov.accepted_level
        assert abs(abs(fast[0] - request) - abs(c[0] - request)) <= tol
    res = gov(xt, r)
    assert res.certified and cert.level(xt, res.applied) <= 1.0
    assert cert.level(xt[None], res.applied[None])[0] <= 1.0  # any batch shape


@pytest.mark.parametrize("seed", range(12))
def test_projection_matches_a_dense_grid(cert, gov, seed):
    """No admissible grid point is closer than r_hat, and r_hat is within one spacing of the best."""
    xt = state(cert, seed)
    rng = np.random.default_rng(seed)
    for request in (-1.0, 1.0, float(rng.uniform(-0.3, 0.3))):
        res = gov(xt, request)
        assert res.certified and cert.level(xt, res.applied) <= 1.0
        best, h = dense_closest(cert, xt, request)
        d_hat, d_grid = abs(res.applied[0] - request), abs(best - request)
        assert d_hat <= d_grid + 1e-15
        assert d_grid - d_hat <= h


def test_fast_path_handles_the_paper_scenario(cert, gov):
    """r = -1 from states in the set: the fast path settles (almost) every step, each exact."""
    loop, net = cert.loop, cert.network
    n_x = loop.n_x
    before = gov.general_rows
    steps = 0
    for seed in range(5):
        xt, prev = state(cert, seed), None
        for _ in range(60):
            res = gov(xt, -1.0, prev)
            assert res.certified and cert.level(xt, res.applied) <= 1.0
            # tight: a few ulps towards the request the level exceeds the accepted level (1 - h)
            beyond = res.applied - closeness(gov)
            edge = res.applied[0] == cert.reference_range[0][0]
            assert edge or cert.level(xt, beyond) > gov.accepted_level - 64 * EPS
            prev = res.applied
            xt = loop.step(xt, net.controller(xt[:n_x], prev), prev)
            steps += 1
    # the rest (e.g. an admissible set narrower than one table cell) goes to the general path
    assert gov.general_rows - before <= steps // 4


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_batched_fast_path_is_sound_and_matches_the_general_path(cert, gov, seed):
    """30 states with requests in [-2, 2]: the batched fast path (governor.batch) is admissible
    by the certificate's 1-D level and as close as the general path (to a few ulps)."""
    from gym_nntrack.governor.batch import project_batch

    rng = np.random.default_rng(seed)
    xt = np.stack([state(cert, int(s)) for s in rng.integers(0, 2**31, 30)])
    r = rng.uniform(-2.0, 2.0, 30)
    lev = cert.level(xt, r[:, None])
    out = lev > gov.accepted_level
    if not out.any():
        return
    xt, r, lev = xt[out], r[out], lev[out]
    c, found, level = project_batch(gov.table.fine, xt, r)
    g, g_found, _ = gov.table.project(xt, r, lev)
    tol = closeness(gov)
    for i in np.flatnonzero(found):
        assert cert.level(xt[i], np.array([c[i]])) <= 1.0 and level[i] <= gov.accepted_level
        assert g_found[i] and abs(abs(c[i] - r[i]) - abs(g[i] - r[i])) <= tol
    res = gov.batch(xt, r)
    assert res.certified.all()
    assert all(cert.level(xt[i], res.applied[i]) <= 1.0 for i in range(r.size))


#: the single-file governor before issue 13 (for the comparison test)
OLD_COMMIT = "379de46"


@pytest.fixture(scope="module")
def old_governor(tmp_path_factory):
    """The pre-issue-13 implementation, from the repository's history (skipped without git)."""
    import importlib.util
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(
            ["git", "show", f"{OLD_COMMIT}:gym_nntrack/governor.py"],
            cwd=root, capture_output=True, check=True, text=True, timeout=30,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        pytest.skip("the old implementation is not available (no git history)")
    path = tmp_path_factory.mktemp("old") / "old_governor.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("old_governor", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["old_governor"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), request=st.floats(-2.0, 2.0))
def test_matches_the_old_implementation(cert, gov, old_governor, seed, request):
    """Same certificate, same state: the new answer is admissible and at least as close as the old."""
    old = old_governor.ReferenceGovernor(cert)
    xt = state(cert, seed)
    new_res, old_res = gov(xt, request), old(xt, request)
    assert new_res.certified and cert.level(xt, new_res.applied) <= 1.0
    if old_res.certified:
        tol = closeness(gov)
        assert abs(new_res.applied[0] - request) <= abs(old_res.applied[0] - request) + tol
        assert abs(new_res.applied[0] - old_res.applied[0]) <= tol


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), shrink=st.sampled_from([0.5, 0.98, 1.5, 4.0]))
def test_a_cleared_cell_holds_no_admissible_point(cert, gov, seed, shrink):
    """Soundness of the clearing (all three tests): no sampled point of a cleared cell is admissible."""
    from gym_nntrack.governor.batch import _cleared

    ft, tab = gov.table.fine, gov.table
    xt = state(cert, seed, shrink=min(shrink, 0.98)) * (shrink if shrink > 1 else 1.0)
    xPx = xt @ tab.P @ xt
    L = ft.C - ft.G2 @ xt + xPx
    clear = ft._clearer(tab.rho, L, tab.qterm, tab.lip, ft.lipw, ft.thr2, xt, xPx)
    e = np.sqrt(np.maximum(L - tab.qterm, 0.0))
    simple = (e[:-1] + e[1:] - ft.lipw) > ft.thr2
    K = tab.rho.size
    cells = np.arange(K - 1)
    batch = _cleared(ft, xt[None].repeat(K - 1, 0), np.full(K - 1, xPx), e[None].repeat(K - 1, 0),
                     simple[None].repeat(K - 1, 0), cells, cells + 1)  # fmt: skip
    t = np.linspace(0.0, 1.0, 65)
    for c in cells:
        if not (clear(int(c), int(c) + 1) or batch[c]):
            continue
        rho = tab.rho[c] + (tab.rho[c + 1] - tab.rho[c]) * t
        assert np.all(cert.level(np.broadcast_to(xt, (t.size, xt.size)), rho[:, None]) > 1.0)


def test_r_nom_next_to_a_grid_point_leaves_no_degenerate_cell() -> None:
    """Review finding (session 6): with ``r_nom = 0.05`` the coarse grid's midpoint lay 1.4e-17
    from ``r_nom``, ``np.unique`` kept both, and the zero-width cell's coinciding fine points
    made the bound divide by zero (an exception under ``-W error``). An interior grid point
    within a quarter cell of ``r_nom`` now gives way to it."""
    import warnings

    from _governor_helpers import pendulum_network

    from gym_nntrack import certify, pendulum

    cert = certify(
        pendulum_network(), theorem="reference-set", d=0.3, r_nom=0.05, plant=pendulum(), k_xi=1.0,
        q_weight=100.0,
    )
    assert cert.certified, cert.reason
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gov = ReferenceGovernor(cert)
    rho = gov.table.rho
    assert 0.05 in rho
    assert np.diff(rho).min() >= 0.25 * (rho[-1] - rho[0]) / (rho.size - 1) * 0.99
    if gov.step is not None:
        assert np.diff(gov.step.phi).min() > 0
