"""Tests of gym_nntrack.governor.ReferenceGovernor (paper eq. RG) on real certificates."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _governor_helpers import (
    closeness,
    coupled_pendulums_certificate,
    pendulum_certificate,
    pendulum_network,
    state_in_set,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gym_nntrack import certify, pendulum
from gym_nntrack.governor import ReferenceGovernor
from gym_nntrack.governor.vector import _is_affine

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def cert():
    return pendulum_certificate()


@pytest.fixture(scope="module")
def gov(cert):
    return ReferenceGovernor(cert)


def admissible_grid(cert, xt: np.ndarray, n: int = 40001) -> np.ndarray:
    lo, hi = cert.reference_range
    g = np.linspace(lo[0], hi[0], n)
    lev = cert.level(np.broadcast_to(xt, (n, xt.size)), g[:, None])
    return g[lev <= 1.0]


def test_certificate_is_nonlinear_in_r(cert, gov):
    """The test certificate exercises the non-convex case (xt*(r) nonlinear in r)."""
    assert cert.certified and cert.theorem == "reference-set"
    assert not _is_affine(gov)
    r = np.array([[0.0], [0.15], [0.3]])
    xs = cert.xt_star(r)
    assert abs((xs[2, 2] - xs[1, 2]) - (xs[1, 2] - xs[0, 2])) > 1e-4


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), request=st.floats(-1.5, 1.5))
def test_projection_is_admissible_and_closest(cert, gov, seed, request):
    rng = np.random.default_rng(seed)
    xt, r0 = state_in_set(cert, rng)
    res = gov(xt, request, previous=r0)
    assert res.certified
    assert cert.level(xt, res.applied) <= 1.0  # the certificate's own level, no tolerance
    r = np.array([request])
    if cert.level(xt, r) <= 1.0:
        assert res.applied[0] == request and not res.intervened
    else:
        assert res.intervened
    adm = admissible_grid(cert, xt)
    assert adm.size > 0
    # no admissible reference (on a fine grid) is closer to the request than r_hat
    assert np.min(np.abs(adm - request)) >= abs(res.applied[0] - request) - 1e-12


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), request=st.floats(-1.5, 1.5))
def test_recursive_feasibility(cert, gov, seed, request):
    """The previous r_hat is admissible after one closed-loop step with the certified network."""
    rng = np.random.default_rng(seed)
    xt, r0 = state_in_set(cert, rng)
    res = gov(xt, request, previous=r0)
    r_hat = res.applied
    lev0 = float(cert.level(xt, r_hat))
    loop, net = cert.loop, cert.network
    xt1 = loop.step(xt, net.controller(xt[: loop.n_x], r_hat), r_hat)
    lev1 = float(cert.level(xt1, r_hat))
    assert lev1 <= 1.0
    assert lev1 <= lev0 + 1e-12  # V does not increase (Thm 3)
    nxt = gov(xt1, request, previous=r_hat)
    assert nxt.certified
    assert abs(nxt.applied[0] - request) <= abs(r_hat[0] - request) + 1e-12


def test_cached_request_level_agrees_with_certificate(cert, gov):
    """The fast path's level (xt*(r) of the request cached) is the certificate's up to rounding."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        xt, _ = state_in_set(cert, rng)
        r = rng.uniform(-0.4, 0.4, 1)
        a, b = gov._request_level(xt, r), float(cert.level(xt, r))
        assert abs(a - b) <= 1e-12 * max(1.0, abs(b))
        xt2 = xt + rng.normal(0.0, 0.01, xt.shape)  # new state, same r: the cached branch
        a2, b2 = gov._request_level(xt2, r), float(cert.level(xt2, r))
        assert abs(a2 - b2) <= 1e-12 * max(1.0, abs(b2))


def test_governor_uses_the_certificates_level_function(cert, gov):
    """One evaluator: the governor's level function is the object behind Certificate.level."""
    assert gov.fn is cert._level_function
    rng = np.random.default_rng(3)
    xt = np.stack([state_in_set(cert, rng)[0] for _ in range(20)])
    r = rng.uniform(-0.3, 0.3, (20, 1))
    assert np.array_equal(gov._levels(xt, r), cert.level(xt, r))


def test_governor_pickles(cert, gov):
    import pickle

    copy = pickle.loads(pickle.dumps(gov))
    rng = np.random.default_rng(2)
    xt, r0 = state_in_set(cert, rng)
    a, b = gov(xt, -1.0, previous=r0), copy(xt, -1.0, previous=r0)
    assert a.applied[0] == b.applied[0] and a.certified and b.certified
    # the per-cell floats of the bound are rebuilt on load, the lane's refilled on use, equal
    used = [i for i, c in enumerate(copy.step._cell_l) if c is not None]
    assert used and all(copy.step._cell_l[i] == gov.step._cell_at(i) for i in used)
    assert copy.step.bound._cells == gov.step.bound._cells
    assert gov.step.__getstate__()["_cell_l"] is None and gov.step.bound.__getstate__()["_cells"] is None
    # the vector lane's per-cell table is built on first use and not pickled (it adds ~25 %)
    rows = np.stack([xt, xt]), np.array([[-1.0], [0.5]])
    first = gov.batch(*rows)
    assert "_rows_tab" in gov.step.bound.__dict__ and "_rows_tab" not in gov.step.bound.__getstate__()
    assert np.array_equal(pickle.loads(pickle.dumps(gov)).batch(*rows).applied, first.applied)


def test_projection_is_tight_to_a_few_ulps(cert, gov):
    """Projected answers (request r = 0) are admissible and within ``closeness`` of the boundary.

    (4 eps from the root search, plus a few ulps inwards when the certificate's rounding of the
    level differs from the governor's at the boundary: 256 eps of the range's scale; plus the
    bound's resolution when the per-step bound decides, see tests/test_governor_bound.py.)
    """
    rng = np.random.default_rng(5)
    lo, hi = cert.reference_range
    tol = closeness(gov)
    checked = 0
    for _ in range(300):
        xt, r0 = state_in_set(cert, rng, shrink=0.999)
        res = gov(xt, 0.0, previous=r0)
        if not res.intervened:
            continue
        checked += 1
        assert cert.level(xt, res.applied) <= 1.0
        # one step of the tolerance towards the request leaves the admissible set or passes r
        step = np.sign(0.0 - res.applied[0]) * tol
        beyond = res.applied + step
        assert (
            cert.level(xt, beyond) > 1.0
            or abs(beyond[0]) <= tol
            or np.sign(beyond[0]) != np.sign(res.applied[0])
        )
    assert checked > 5


def test_long_random_episodes_stay_certified(cert, gov):
    """10,000 steps with random setpoint jumps from random admissible starts never leave the set."""
    rng = np.random.default_rng(7)
    loop, net = cert.loop, cert.network
    n_x = loop.n_x
    xt, prev = state_in_set(cert, rng)
    request = rng.uniform(-1.0, 1.0, 1)
    interventions = 0
    for k in range(10_000):
        if k % 2500 == 0 and k:  # a new random admissible start
            xt, prev = state_in_set(cert, rng)
        if rng.uniform() < 0.02:
            request = rng.uniform(-1.0, 1.0, 1)
        res = gov(xt, request, previous=prev)
        assert res.certified, f"step {k}"
        assert cert.level(xt, res.applied) <= 1.0, f"step {k}"
        interventions += int(res.intervened)
        prev = res.applied
        xt = loop.step(xt, net.controller(xt[:n_x], prev), prev)
    assert interventions > 100  # the requests really were outside the certified range


def test_batch_matches_single(cert, gov):
    rng = np.random.default_rng(3)
    states, prevs = zip(*(state_in_set(cert, rng) for _ in range(16)), strict=True)
    xt, prev = np.array(states), np.array(prevs)
    req = rng.uniform(-1.0, 1.0, (16, 1))
    prev[::4] = np.nan  # no previous reference (after a reset)
    res = gov.batch(xt, req, prev)
    for i in range(16):
        single = gov(xt[i], req[i], None if np.isnan(prev[i, 0]) else prev[i])
        assert res.certified[i] == single.certified
        assert res.applied[i, 0] == pytest.approx(single.applied[0], abs=1e-12)
        assert cert.level(xt[i], res.applied[i]) <= 1.0


def test_outside_every_ellipse_is_flagged(cert, gov):
    xt = np.array([3.0, 0.0, 0.0])
    assert np.all(admissible_grid(cert, xt, 2001).size == 0)
    res = gov(xt, -1.0, previous=np.array([0.1]))
    assert not res.certified and res.level > 1.0 and res.margin < 0
    assert res.applied[0] == 0.1  # holds the previous reference
    res = gov(xt, -1.0)
    assert not res.certified and res.applied[0] == -1.0  # no previous: holds the request


@pytest.mark.parametrize(
    ("xt", "r", "prev", "match"),
    [
        ([0.0, 0.0, 0.0], np.nan, None, "NaN or inf"),
        ([0.0, 0.0, 0.0], np.inf, None, "NaN or inf"),
        ([0.0, 0.0, 0.0], [0.1, 0.2], None, "shape"),
        ([0.0, 0.0], 0.1, None, "shape"),
        ([0.0, np.nan, 0.0], 0.1, None, "NaN or inf"),
        ([0.0, 0.0, 0.0], 0.1, [np.inf], "NaN or inf"),
    ],
)
def test_bad_input_raises(gov, xt, r, prev, match):
    with pytest.raises(ValueError, match=match):
        gov(np.array(xt), r, prev)


def test_batch_bad_input(gov):
    with pytest.raises(ValueError, match="shape"):
        gov.batch(np.zeros((2, 3)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="NaN or inf"):
        gov.batch(np.zeros((2, 3)), np.array([[0.0], [np.nan]]))


def test_uncertified_certificate_refused(cert):
    with pytest.raises(ValueError, match="not certified"):
        ReferenceGovernor(dataclasses.replace(cert, status="infeasible"))


def test_local_certificate_admits_only_its_reference():
    net = pendulum_network()
    c2 = certify(net, theorem="local", d=0.3, reference=0.1, plant=pendulum())
    assert c2.certified
    gov2 = ReferenceGovernor(c2)
    xt = c2.xt_star(np.array([0.1]))
    res = gov2(xt, 0.25)
    assert res.certified and res.applied[0] == 0.1 and res.intervened
    res = gov2(xt, 0.1)
    assert res.applied[0] == 0.1 and not res.intervened
    far = gov2(np.array([3.0, 0.0, 0.0]), 0.1)
    assert not far.certified


def vector_state_in_set(cert, rng):
    lo, hi = cert.reference_range
    # a reference well inside the r-extent, then a state inside its (shrunken) ellipse
    while True:
        r0 = rng.uniform(0.7 * lo, 0.7 * hi)
        rho = 1.0 - float((r0 - cert.r_nom) @ cert.Q @ (r0 - cert.r_nom))
        if rho > 0.05:
            break
    direction = rng.standard_normal(cert.P.shape[0])
    direction /= np.sqrt(direction @ cert.P @ direction)
    return cert.xt_star(r0) + np.sqrt(0.9 * rho * rng.uniform()) * direction, r0


def admissible_grid_2d(cert, xt, n=301):
    lo, hi = cert.reference_range
    g0, g1 = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    pts = np.stack([g0.ravel(), g1.ravel()], axis=1)
    lev = cert.level(np.broadcast_to(xt, (pts.shape[0], xt.size)), pts)
    return pts[lev <= 1.0]


@pytest.mark.parametrize("seed", range(6))
def test_vector_affine_case_is_exact_projection(seed):
    """n_r = 2, linear controller: xt*(r) affine, the admissible set an ellipse; exact projection."""
    cert = coupled_pendulums_certificate(linear=True)
    gov = ReferenceGovernor(cert)
    assert _is_affine(gov)
    rng = np.random.default_rng(seed)
    xt, r0 = vector_state_in_set(cert, rng)
    request = rng.uniform(-0.2, 0.2, 2)
    res = gov(xt, request, previous=r0)
    assert res.certified and cert.level(xt, res.applied) <= 1.0
    adm = admissible_grid_2d(cert, xt)
    assert adm.size > 0
    dist = np.linalg.norm(res.applied - request)
    assert np.min(np.linalg.norm(adm - request, axis=1)) >= dist - 1e-9
    assert cert.level(xt, res.applied) > 1.0 - 1e-9  # on the boundary (the request is outside)


@pytest.mark.parametrize("seed", range(4))
def test_vector_nonlinear_case_is_admissible_and_no_worse_than_previous(seed):
    """n_r = 2, tanh controller: projected search; admissible and at least as close as r_hat_{k-1}."""
    cert = coupled_pendulums_certificate(linear=False)
    gov = ReferenceGovernor(cert)
    assert not _is_affine(gov)
    rng = np.random.default_rng(seed)
    xt, r0 = vector_state_in_set(cert, rng)
    request = rng.uniform(-0.2, 0.2, 2)
    res = gov(xt, request, previous=r0)
    assert res.certified and cert.level(xt, res.applied) <= 1.0
    assert np.linalg.norm(res.applied - request) <= np.linalg.norm(r0 - request) + 1e-12
    # locally optimal: no admissible grid point much closer (the guarantee is local only; a
    # coarse tolerance documents how close it is on this example)
    adm = admissible_grid_2d(cert, xt, 201)
    gap = np.linalg.norm(res.applied - request) - np.min(np.linalg.norm(adm - request, axis=1))
    assert gap <= 1e-3
    # recursive feasibility with a vector reference
    loop, net = cert.loop, cert.network
    xt1 = loop.step(xt, net.controller(xt[: loop.n_x], res.applied), res.applied)
    assert cert.level(xt1, res.applied) <= 1.0
    assert gov(xt1, request, previous=res.applied).certified


def _state_at_level_just_below_one(cert, r: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A state whose certificate level at ``r`` lies in ``(1 - 16 eps, 1]``: bisection along a
    random direction from ``xt*(r)``, then ulp steps."""
    accept = 1.0 - 16 * np.finfo(float).eps  # the smallest head-room of the governor

    star, v = cert.xt_star(r), rng.standard_normal(cert.P.shape[0])
    a, b = 0.0, 1.0
    while cert.level(star + b * v, r) <= 1:
        b *= 2
    for _ in range(200):
        mid = 0.5 * (a + b)
        a, b = (mid, b) if cert.level(star + mid * v, r) <= 1 - 8 * np.finfo(float).eps else (a, mid)
    t = a
    for _ in range(400):
        xt = star + t * v
        if accept < float(cert.level(xt, r)) <= 1.0:
            return xt
        t = np.nextafter(t, np.inf)
    raise AssertionError("no state at level in (1 - 16 eps, 1] found")


def test_requests_and_previous_references_at_the_rounding_boundary(cert, gov):
    """A request whose level is within 16 ulps of 1 is moved a few ulps inwards (not dropped as
    uncertified); a previous r_hat there is kept, certified; both read <= 1 in any batch shape."""
    lo, hi = cert.reference_range
    rng = np.random.default_rng(11)
    for _ in range(4):
        r = np.array([rng.uniform(lo[0] + 0.1 * (hi[0] - lo[0]), hi[0] - 0.1 * (hi[0] - lo[0]))])
        xt = _state_at_level_just_below_one(cert, r, rng)
        for res in (gov(xt, r), gov(xt, r, previous=r)):
            assert res.certified
            assert abs(res.applied[0] - r[0]) <= 1e3 * np.spacing(max(abs(lo[0]), abs(hi[0])))
            assert cert.level(xt, res.applied) <= 1.0 and cert.level(xt[None], res.applied[None])[0] <= 1.0
        batch = gov.batch(np.stack([xt, xt]), np.stack([r, r]))
        assert batch.certified.all() and np.all(cert.level(np.stack([xt, xt]), batch.applied) <= 1.0)
        far = gov(xt, np.array([hi[0] + 1.0]), previous=r)  # nothing closer admissible than r itself
        assert far.certified and cert.level(xt, far.applied) <= 1.0
        rows = gov.batch(np.stack([xt] * 3), np.full((3, 1), hi[0] + 1.0), np.stack([r] * 3))
        # single == batch, to the per-step bound's resolution (the batch rows take the exact probes)
        assert rows.certified.all() and np.all(np.abs(rows.applied - far.applied) <= closeness(gov))
        assert np.all(cert.level(np.stack([xt] * 3), rows.applied) <= 1.0)


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_a_non_finite_previous_reference_is_refused_on_every_path(cert, gov, bad: float) -> None:
    """The fast admissible-request screen validates ``previous`` too (float64 arrays and lists alike)."""
    xt = cert.xt_star(np.array([0.0]))
    for r in (np.array([0.0]), np.array([-1.0])):  # admissible; out of reach (the lean lane)
        for previous in (np.array([bad]), [bad]):
            with pytest.raises(ValueError, match="previous reference"):
                gov(xt, r, previous)


def test_screen_respects_the_headroom_with_an_ill_conditioned_P(cert, monkeypatch) -> None:
    """Review finding (session 6): the request screen accepted a Python-float level <= 1 - 1e-9
    without the certificate's level, whatever ``h``; with cond(P) = 1e10 its rounding exceeds
    1e-9 and requests were applied with certificate level > 1. The screen now also needs
    ``<= 1 - 2 h``. The contract of ``level()`` does not depend on the LMIs, so P is replaced
    (the LMI check stubbed out) to reach that conditioning."""
    from gym_nntrack.certify.certificate import Certificate

    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    P = (U * np.array([1.0, 1e5, 1e10])) @ U.T
    bad = dataclasses.replace(cert, P=0.5 * (P + P.T), fingerprint="")
    monkeypatch.setattr(Certificate, "verify", lambda self: {})
    gov = ReferenceGovernor(bad)
    lo, hi = (float(v[0]) for v in bad.reference_range)
    worst = -np.inf
    for _ in range(1500):
        r = float(rng.uniform(0.9 * lo, 0.9 * hi))
        rho = 1.0 - float(bad.Q[0, 0] * r * r)
        e = U[:, 0] * np.sqrt(rho) * (1 - 10 ** rng.uniform(-9.5, -8))
        e = e + rng.standard_normal(3) * 10 ** -rng.uniform(9, 14)
        xt = bad.xt_star(np.array([r])) + e
        res = gov(xt, np.array([r]))
        if res.certified:
            worst = max(worst, float(bad.level(xt, res.applied)))
    assert worst <= gov.accepted_level


def test_batch_levels_cache_is_bit_identical_to_an_uncached_evaluation(cert):
    """``_batch_levels`` keeps ``xt*(r)`` and the Q terms of the last batch and updates the rows
    whose request changed in place: over a sequence of batches (a few requests changed each time,
    ``r_nom`` and signed zeros among them) its levels are, bit for bit, those of the form without
    a cache, ``((e @ P) * e).sum(-1) + ((d @ Q) * d).sum(-1)`` on the whole batch (the boundary
    layer aside, which the level function decides)."""
    gov = ReferenceGovernor(cert)
    fn, rng = gov.fn, np.random.default_rng(5)
    lo, hi = float(cert.reference_range[0][0]), float(cert.reference_range[1][0])
    n = 300
    r = rng.uniform(1.2 * lo, 1.2 * hi, (n, 1))
    r[::9], r[1::9] = gov._r_nom, -0.0
    for k in range(6):
        if k:
            idx = rng.choice(n, 1 + 20 * (k % 3), replace=False)
            r = r.copy()
            r[idx] = rng.uniform(1.2 * lo, 1.2 * hi, (idx.size, 1))
        xt = np.stack([state_in_set(cert, rng, 1.0)[0] for _ in range(n)])
        xt[::4] *= 1.3
        lev = gov._batch_levels(xt, r)
        e, d = xt - fn.xt_star(r), r - gov._r_nom
        want = ((e @ fn.P) * e).sum(-1) + ((d @ fn.Q) * d).sum(-1)
        near = (want > gov._screen_level) & ~(want > 1.0 + 1e-9)
        assert not near.any() or np.all(lev[near] == gov._levels(xt[near], r[near]))
        assert lev[~near].tobytes() == want[~near].tobytes()


def test_lane_cell_floats_are_the_tables_values(gov):
    """The lane's per-cell floats, built at a cell's first use, are the table's rows as
    ``tolist`` gives them (the values the eager form held)."""
    fine = gov.step.fine
    eager = list(zip(fine.Sf[:-1].tolist(), fine.Pa.tolist(), fine.coef.tolist(), strict=True))
    assert len(gov.step._cell_l) == len(eager)
    assert all(gov.step._cell_at(i) == eager[i] for i in range(len(eager)))
