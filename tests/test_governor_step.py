"""Tests of the lean per-step scalar projection (gym_nntrack.governor.step.StepProjector)."""

from __future__ import annotations

import numpy as np
import pytest
from _governor_helpers import closeness, dense_closest, pendulum_certificate, state_in_set
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gym_nntrack.governor import ProjectionConfig, ReferenceGovernor

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
EPS = np.finfo(float).eps


def state(cert, seed: int, shrink: float = 0.98) -> np.ndarray:
    """A state inside the certified set: level <= shrink at a random certified reference."""
    return state_in_set(cert, np.random.default_rng(seed), shrink)[0]


def lane(gov, xt: np.ndarray, request: float):
    """The per-step projection as the governor calls it (None: the path could not settle)."""
    return gov.step.project(xt, request, float(xt @ gov.fn.P @ xt))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), request=st.floats(-2.0, 2.0))
def test_lane_is_sound_and_as_close_as_the_general_path(cert, gov, seed, request):
    """Admissible by the certificate's own level (1-D call and batch row), at the accepted level,
    and as close to the request as the general (refining) projection, to a few ulps."""
    xt = state(cert, seed)
    lev = float(cert.level(xt, np.array([request])))
    if lev <= gov.accepted_level:
        return
    got = lane(gov, xt, request)
    c, found, _ = gov.table.project(xt[None], np.array([request]), np.array([lev]))
    assert found[0]
    if got is None:  # allowed (the other paths decide), but it must be rare: counted below
        return
    r_hat, level = got
    assert level <= gov.accepted_level
    assert cert.level(xt, np.array([r_hat])) <= 1.0
    assert cert.level(xt[None], np.array([[r_hat]]))[0] <= 1.0
    tol = closeness(gov)
    assert abs(abs(r_hat - request) - abs(c[0] - request)) <= tol


@pytest.mark.parametrize("seed", range(10))
def test_lane_matches_a_dense_grid(cert, gov, seed):
    """No admissible grid point is closer than the lane's answer; it is within one spacing of the best."""
    xt = state(cert, seed)
    rng = np.random.default_rng(seed)
    for request in (-1.0, 1.0, float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.05, 0.05))):
        lev = float(cert.level(xt, np.array([request])))
        if lev <= gov.accepted_level:
            continue
        got = lane(gov, xt, request)
        assert got is not None
        best, h = dense_closest(cert, xt, request)
        d_hat, d_grid = abs(got[0] - request), abs(best - request)
        assert d_hat <= d_grid + 1e-15
        assert d_grid - d_hat <= h


@pytest.mark.parametrize("seed", range(3))
def test_lane_settles_the_paper_scenario_and_agrees_with_the_previous_fast_path(cert, gov, seed):
    """r = -1 along closed-loop trajectories: the lane settles every step; the answer equals the
    previous implementation's fast path (FineTable.project) to a few ulps, and is tight."""
    loop, net = cert.loop, cert.network
    n_x = loop.n_x
    xt, prev = state(cert, seed), None
    tol = closeness(gov)
    for _ in range(80):
        lev = float(cert.level(xt, np.array([-1.0])))
        got = lane(gov, xt, -1.0)
        assert got is not None
        old = gov.table.fine.project(xt, -1.0, lev)
        if old is not None:
            assert abs(got[0] - old[0]) <= tol
        assert cert.level(xt, np.array([got[0]])) <= 1.0
        beyond = np.array([got[0] - tol])  # a few ulps towards the request: not admissible
        assert got[0] == cert.reference_range[0][0] or cert.level(xt, beyond) > gov.accepted_level - 64 * EPS
        res = gov(xt, -1.0, prev)
        assert res.applied[0] == got[0] and res.certified
        prev = res.applied
        xt = loop.step(xt, net.controller(xt[:n_x], prev), prev)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), shrink=st.sampled_from([0.5, 0.98, 1.5, 4.0]))
def test_cells_the_lane_clears_hold_no_admissible_point(cert, gov, seed, shrink):
    """Soundness of the clearing: a range of fine cells _cleared accepts (outside the zone next
    to the bracket) holds no admissible point among 33 samples per cell (the certificate's level)."""
    sp = gov.step
    xt = state(cert, seed, shrink=min(shrink, 0.98)) * (shrink if shrink > 1 else 1.0)
    xPx = float(xt @ gov.fn.P @ xt)
    L = sp.C - sp.G2 @ xt
    rng = np.random.default_rng(seed)
    a = int(rng.integers(0, sp.K - 2))
    b = int(rng.integers(a + 1, min(a + 200, sp.K - 1) + 1))
    near = a - 1  # the bracket just left of the range: only cells beyond the zone count
    if not sp._cleared(L, xPx, a, b, near):
        return
    first = max(a, near + sp.F + 1)
    t = np.linspace(0.0, 1.0, 33)
    for c in range(first, b):
        rho = sp.phi[c] + (sp.phi[c + 1] - sp.phi[c]) * t
        assert np.all(cert.level(np.broadcast_to(xt, (t.size, xt.size)), rho[:, None]) > 1.0)


def test_lane_fails_over_to_the_other_paths():
    """A state outside every certified ellipse: the lane gives up (None) and the governor holds the
    previous reference, uncertified."""
    cert = pendulum_certificate()
    gov = ReferenceGovernor(cert)
    xt = 50.0 * state(cert, 0)
    assert lane(gov, xt, -1.0) is None
    res = gov(xt, -1.0, np.array([0.05]))
    assert not res.certified and res.applied[0] == 0.05


def test_governor_uses_the_lane_along_the_paper_scenario(cert):
    """ReferenceGovernor.__call__ settles the r = -1 steps in the lane (no general-path rows)."""
    gov = ReferenceGovernor(cert)
    loop, net = cert.loop, cert.network
    xt, prev = state(cert, 7), None
    calls = {"n": 0}
    project = gov.step.project

    def counted(*args):
        calls["n"] += 1
        return project(*args)

    gov.step.project = counted
    for _ in range(40):
        res = gov(xt, -1.0, prev)
        prev = res.applied
        xt = loop.step(xt, net.controller(xt[: loop.n_x], prev), prev)
    assert calls["n"] == 40 and gov.general_rows == 0


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_batched_lane_is_sound_and_matches_the_other_paths(cert, gov, seed):
    """40 states, requests in [-2, 2]: every row the batched lane settles is admissible by the
    certificate's 1-D level, equals the batched fast path of batch.py where that settles it too,
    and is as close to the request as the general projection (to a few ulps)."""
    from gym_nntrack.governor.batch import project_batch

    rng = np.random.default_rng(seed)
    xt = np.stack([state(cert, int(s)) for s in rng.integers(0, 2**31, 40)])
    r = np.where(rng.random(40) < 0.5, rng.uniform(-2.0, 2.0, 40), rng.uniform(-0.25, 0.25, 40))
    lev = cert.level(xt, r[:, None])
    out = lev > gov.accepted_level
    if not out.any():
        return
    xt, r, lev = xt[out], r[out], lev[out]
    c, found, level = gov.step.project_rows(xt, r)
    b, b_found, _ = project_batch(gov.table.fine, xt, r)
    g, g_found, _ = gov.table.project(xt, r, lev)
    tol = closeness(gov)
    for i in np.flatnonzero(found):
        assert level[i] <= gov.accepted_level
        assert cert.level(xt[i], np.array([c[i]])) <= 1.0
        assert g_found[i] and abs(abs(c[i] - r[i]) - abs(g[i] - r[i])) <= tol
        if b_found[i]:
            assert abs(c[i] - b[i]) <= tol
    assert found.mean() >= 0.8  # the lane settles most rows (the rest: the batched fast path)
    res = gov.batch(xt, r)
    assert res.certified.all()
    assert all(cert.level(xt[i], res.applied[i]) <= 1.0 for i in range(r.size))


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_requests_and_states_are_refused_on_the_lane(cert, gov, bad):
    """The lane's shortcuts never answer a non-finite request or state: one-line ValueError."""
    xt = state(cert, 3)
    with pytest.raises(ValueError, match="NaN or inf"):
        gov(xt, np.array([bad]))
    broken = xt.copy()
    broken[0] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        gov(broken, np.array([-1.0]))
    with pytest.raises(ValueError, match="NaN or inf"):
        gov(xt, np.array([-1.0]), previous=np.array([bad]))


@SETTINGS
@given(cell=st.integers(0, 10**6), u=st.floats(0.0, 1.0), v=st.floats(0.0, 1.0))
def test_fine_cell_lipschitz_bound_is_sound(gov, cell, u, v):
    """|P^1/2 (xt*(a) - xt*(b))| <= L_j |a - b| for a, b in fine cell j (the lane's clearing bound)."""
    sp = gov.step
    j = cell % (sp.K - 1)
    a0, a1 = sp.phi[j], sp.phi[j + 1]
    a, b = a0 + u * (a1 - a0), a0 + v * (a1 - a0)
    if a == b:
        return
    s = gov.fn.xt_star(np.array([[a], [b]]))
    d = s[0] - s[1]
    assert np.sqrt(d @ gov.fn.P @ d) <= sp.lip[j] * abs(a - b) + 1e-12


@pytest.mark.parametrize("request_", [-1.0, 1.0])
def test_float_lane_with_exact_probes_matches_the_array_call(cert, request_):
    """``step_floats`` (the state as floats; its array built only for the exact probes) gives the
    answer of ``__call__`` under ``ProjectionConfig(exact=True)``, admissible by the certificate."""
    gov_f = ReferenceGovernor(cert, projection=ProjectionConfig(exact=True))
    gov_a = ReferenceGovernor(cert, projection=ProjectionConfig(exact=True))
    loop, net = cert.loop, cert.network
    xt, prev = state(cert, 5), None
    for _ in range(60):
        got = gov_f.step_floats(xt.tolist(), request_)
        res = gov_a(xt, np.array([request_]), prev)
        assert got is not None and got[0] == res.applied[0] and got[1] == res.level
        assert cert.level(xt, np.array([got[0]])) <= 1.0
        prev = res.applied
        xt = loop.step(xt, net.controller(xt[: loop.n_x], prev), prev)
    assert gov_f.step.exact_steps >= 60 and gov_f.step.bound_steps == 0
