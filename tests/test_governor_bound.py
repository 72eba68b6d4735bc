"""Tests of the rigorous level bound of the per-step projection (gym_nntrack.governor.bound)."""

from __future__ import annotations

import numpy as np
import pytest
from _governor_helpers import closeness, pendulum_certificate, state_in_set, table_certificate
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gym_nntrack.governor import ReferenceGovernor
from gym_nntrack.governor.bound import LevelBound, ProjectionConfig, derivative_bounds

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
EPS = np.finfo(float).eps
EXACT = ProjectionConfig(exact=True)


@pytest.fixture(scope="module")
def exact(cert):
    return ReferenceGovernor(cert, projection=EXACT)


def test_config_selects_the_path(cert, gov, exact):
    """The default governor carries the bound; ProjectionConfig(exact=True) has none."""
    assert gov.step.bound is not None and gov.step.bound.ok
    assert exact.step.bound is None
    with pytest.raises(ValueError, match="resolution"):
        ProjectionConfig(resolution=0.0)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), shrink=st.sampled_from([0.3, 0.98, 1.2, 2.0]), t=st.floats(0.0, 1.0))
def test_enclosure_holds_for_the_certificates_level(cert, gov, seed, shrink, t):
    """Lo <= level(xt, r) <= U by the certificate's own level (1-D call and rows of a batch)
    wherever U <= 2, on random fine cells and points of their nodes' span."""
    bound = gov.step.bound
    rng = np.random.default_rng(seed)
    xt = state_in_set(cert, rng, min(shrink, 0.98))[0]
    if shrink > 1.0:  # states outside the set too
        r0 = float(rng.uniform(*np.ravel(cert.reference_range)))
        xt = cert.xt_star(np.array([r0])) + (xt - cert.xt_star(np.array([r0]))) * shrink
    i = int(rng.integers(0, bound.K - 1))
    s0, s1 = float(bound._s0_a[i]), float(bound._s1_a[i])
    r = s0 + t * (s1 - s0)
    lo, up = bound.enclose(bound.offset(xt.tolist()), r, i)
    if up > 2.0:
        return
    v1 = float(cert.level(xt, np.array([r])))
    rows = cert.level(np.stack([xt] * 7), np.full((7, 1), r))
    assert lo <= v1 <= up
    assert np.all(lo <= rows) and np.all(rows <= up)
    assert up - lo <= 1e-10  # tight: the resolution comes from this width


def test_enclosure_outside_the_span_decides_nothing(gov):
    bound = gov.step.bound
    z0 = bound.offset([0.0] * bound.n_xt)
    assert bound.enclose(z0, float(bound._s1_a[5]) + 1e-3, 5) == (-np.inf, np.inf)


def test_fourth_derivative_bound_exceeds_divided_differences(cert):
    """M4 on wide spans is above |24 f[x0..x4]| (= |w''''(xi)| somewhere in the span)."""
    fn = cert._level_function
    lo, hi = (float(v[0]) for v in cert.reference_range)
    edges = np.linspace(lo, hi, 9)
    M4 = derivative_bounds(fn, edges[:-1], edges[1:])
    for k in range(8):
        x = np.linspace(edges[k], edges[k + 1], 5)
        f = fn._hidden(x[:, None])[:, 0]
        h = x[1] - x[0]
        dd = (f[4] - 4 * f[3] + 6 * f[2] - 4 * f[1] + f[0]) / h**4  # 24 f[x0..x4] * ... = w''''(xi)
        assert abs(dd) <= M4[k, 0] + 1e-6


def test_a_kink_in_the_span_switches_the_bound_off():
    """The shipped network's output hardtanh saturates for |r| of a few units: on a wide grid the
    spans with nodes on both sides of a kink get M4 = inf (the bound decides nothing there), the
    spans away from it stay finite."""
    fn = table_certificate("shipped")._level_function
    assert fn._layers[-1].spec.kind == "hardtanh"
    phi = np.linspace(-20.0, 20.0, 2001)
    c = np.clip(np.arange(phi.size - 1), 1, phi.size - 3)
    M4 = derivative_bounds(fn, phi[c - 1], phi[c + 2])[:, 0]
    lo, hi = fn._layers[-1].spec.params
    v = fn._hidden(phi[:, None])[:, 0]
    clipped = (v <= lo) | (v >= hi)
    both = np.array([clipped[j - 1 : j + 3].any() and (~clipped[j - 1 : j + 3]).any() for j in c])
    assert both.any() and np.all(~np.isfinite(M4[both]))
    assert np.isfinite(M4).any()
    lb = LevelBound(fn, phi)
    z0 = lb.offset([0.0] * lb.n_xt)
    k = int(np.flatnonzero(both)[0])
    assert lb.enclose(z0, float(phi[k]), k) == (-np.inf, np.inf)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), request=st.floats(-2.0, 2.0))
def test_bound_answers_are_admissible_and_close_to_the_exact_ones(cert, gov, exact, seed, request):
    """The default governor (bound first) against ProjectionConfig(exact=True): both certified,
    the bound's answer admissible by the certificate's level in any batch shape, and the two
    answers at most ``closeness`` apart (in practice about 1e-13 of the range)."""
    xt = state_in_set(cert, np.random.default_rng(seed))[0]
    n = gov.step.bound_steps
    a, b = gov(xt, request), exact(xt, request)
    assert a.certified and b.certified
    assert cert.level(xt, a.applied) <= 1.0 and a.level <= gov.accepted_level
    if gov.step.bound_steps > n:  # decided by the bound: its level is U >= the certificate's
        assert a.level >= cert.level(xt, a.applied)
    assert cert.level(np.stack([xt] * 3), np.stack([a.applied] * 3)).max() <= 1.0
    assert abs(a.applied[0] - b.applied[0]) <= closeness(gov)


def test_resolution_achieved_along_the_paper_scenario(cert, gov, exact):
    """r = -1 from states in the set, 5 x 40 steps: the bound decides every step, its answer is
    never farther from the request than the exact one by more than 1e-12 of the range (the
    documented resolution is 1e-9), and never closer than the exact one minus a few ulps."""
    loop, net = cert.loop, cert.network
    lo, hi = (float(v[0]) for v in cert.reference_range)
    before = (gov.step.bound_steps, gov.step.exact_steps)
    gaps = []
    for seed in range(5):
        xt, prev = state_in_set(cert, np.random.default_rng(seed))[0], None
        for _ in range(40):
            a, b = gov(xt, -1.0, prev), exact(xt, -1.0, prev)
            assert a.certified and cert.level(xt, a.applied) <= 1.0
            gaps.append(a.applied[0] - b.applied[0])  # > 0: the bound's answer lies inwards
            prev = a.applied
            xt = loop.step(xt, net.controller(xt[: loop.n_x], prev), prev)
    gaps = np.array(gaps) / (hi - lo)
    assert np.all(gaps >= -256 * EPS) and np.all(gaps <= 1e-12)
    decided = gov.step.bound_steps - before[0]
    assert decided >= 0.9 * len(gaps) and gov.step.exact_steps - before[1] <= 0.1 * len(gaps)


def test_undecided_steps_take_the_exact_probes(cert, exact):
    """A resolution below what the bound can reach: every step goes to the exact probes, with the
    exact path's answers bit for bit."""
    tight = ReferenceGovernor(cert, projection=ProjectionConfig(resolution=1e-300))
    rng = np.random.default_rng(3)
    for _ in range(20):
        xt = state_in_set(cert, rng)[0]
        a, b = tight(xt, -1.0), exact(xt, -1.0)
        assert a.applied[0] == b.applied[0] and a.level == b.level
    assert tight.step.bound_steps == 0 and tight.step.exact_steps > 0


def test_batched_rows_use_the_bound_and_agree_with_the_exact_path(cert, gov, exact):
    """governor.batch (the vector governor's path): 40 states asking for r = -1 and r = +1, the
    brackets mostly decided by the vectorised bound, every row certified by the certificate's
    level and within ``closeness`` of the exact path's rows and of the single-state answers."""
    rng = np.random.default_rng(9)
    xt = np.stack([state_in_set(cert, rng)[0] for _ in range(40)])
    r = np.where(np.arange(40) % 2 == 0, -1.0, 1.0)[:, None]
    before = gov.step.bound_rows
    a, b = gov.batch(xt, r), exact.batch(xt, r)
    assert a.certified.all() and b.certified.all()
    assert np.all(cert.level(xt, a.applied) <= 1.0) and np.all(a.level <= gov.accepted_level)
    assert np.all(np.abs(a.applied - b.applied) <= closeness(gov))
    single = np.array([gov(xt[k], r[k]).applied[0] for k in range(40)])
    assert np.all(np.abs(a.applied[:, 0] - single) <= closeness(gov))
    assert gov.step.bound_rows - before >= 20


@pytest.mark.parametrize("kind", ["wide", "shipped"])
def test_enclosure_of_rows_and_of_several_output_units(kind):
    """enclose (Python floats) and enclose_rows (numpy) agree to rounding and both hold, also for a
    last hidden layer of two units (the test controller without its output clip)."""
    cert = pendulum_certificate(a_max=None) if kind == "wide" else table_certificate("shipped")
    gov = ReferenceGovernor(cert)
    bound = gov.step.bound
    assert bound.m == (2 if kind == "wide" else 1)
    rng = np.random.default_rng(4)
    xt = np.stack([state_in_set(cert, rng)[0] for _ in range(50)])
    i = rng.integers(0, bound.K - 1, 50)
    r = bound.phi[i] + rng.uniform(0.0, 1.0, 50) * (bound.phi[i + 1] - bound.phi[i])
    lo_rows, up_rows = bound.enclose_rows(xt, r, i)
    for k in range(50):
        lo, up = bound.enclose(bound.offset(xt[k].tolist()), float(r[k]), int(i[k]))
        # two evaluation orders of the same enclosure: equal to a few ulps of the value
        assert lo == pytest.approx(lo_rows[k], rel=1e-14, abs=1e-13)
        assert up == pytest.approx(up_rows[k], rel=1e-14, abs=1e-13)
        if up <= 2.0:
            v = float(cert.level(xt[k], np.array([r[k]])))
            assert lo <= v <= up and lo_rows[k] <= v <= up_rows[k]


@pytest.mark.parametrize("kind", ["sigmoid", "leaky_relu", "relu", "tanh", "identity"])
def test_enclosure_for_every_activation_kind(kind):
    """A one-layer controller of each activation kind (a level function with P, Q, r_nom of its
    own): Lo <= level <= U at random points, and the spans holding a kink switched off."""
    from _governor_helpers import K_STATE

    from gym_nntrack import Activation, Network, TrackingLoop, input_maps, pendulum
    from gym_nntrack.governor.level import LevelFunction

    plant = pendulum()
    loop = TrackingLoop(plant, 1.0)
    Hx, Hr = input_maps(plant, "state_reference")
    row = np.hstack([-K_STATE, K_STATE @ loop.M + 0.4])
    rng = np.random.default_rng(0)
    W0 = np.vstack([row / 0.8, row / 1.6, rng.standard_normal((1, 3))])
    act = Activation(kind, (0.1,) if kind == "leaky_relu" else ())
    b0 = np.array([0.1, -0.2, 0.05])
    net = Network((W0, np.array([[0.5, 0.5, 0.2]])), (b0, np.zeros(1)), (act,), Hx, Hr)
    fn = LevelFunction(loop, net, np.diag([50.0, 5.0, 2.0]), np.array([[4.0]]), np.zeros(1))
    phi = np.linspace(-0.45, 0.45, 1025)
    lb = LevelBound(fn, phi)
    assert lb.ok
    smooth = np.isfinite(lb.M4).all(axis=1)
    if kind in ("sigmoid", "tanh", "identity"):
        assert smooth.all()
    else:  # a kink inside the range: the spans around it are off, the others on
        assert (~smooth).any() and smooth.mean() > 0.9
    checked = 0
    for _ in range(600):
        i = int(rng.integers(0, phi.size - 1))
        r = float(rng.uniform(phi[i], phi[i + 1]))
        xt = fn.xt_star(np.array([[rng.uniform(-0.4, 0.4)]]))[0] + 0.1 * rng.standard_normal(3)
        lo, up = lb.enclose(lb.offset(xt.tolist()), r, i)
        if up <= 2.0:
            checked += 1
            assert lo <= float(fn.level(xt[None], np.array([[r]]))[0]) <= up
    assert checked > 100


def _per_term_enclose_rows(bound, xt, r, i):
    """``LevelBound.enclose_rows`` as it was before its constants came from one table (``abf58ad``,
    per-term gathers), verbatim: the oracle of the test below."""
    K, ph = bound.K, bound.phi
    c = np.clip(i, 1, K - 3)
    a = r[:, None] - ph[c[:, None] + np.arange(-1, 3)]
    iv = bound._inv_den_a[i]
    l0 = a[:, 1] * a[:, 2] * a[:, 3] * iv[:, 0]
    l1 = a[:, 0] * a[:, 2] * a[:, 3] * iv[:, 1]
    l2 = a[:, 0] * a[:, 1] * a[:, 3] * iv[:, 2]
    l3 = a[:, 0] * a[:, 1] * a[:, 2] * iv[:, 3]
    om = np.abs(a[:, 0] * a[:, 1] * a[:, 2] * a[:, 3]) * (1.0 + 1e-9)
    lam = (np.abs(l0) + np.abs(l1) + np.abs(l2) + np.abs(l3)) * (1.0 + 1e-9)
    Wn = bound.W
    w3 = l0[:, None] * Wn[c - 1] + l1[:, None] * Wn[c] + l2[:, None] * Wn[c + 1] + l3[:, None] * Wn[c + 2]
    E = om[:, None] * bound._M4_a[i] + lam[:, None] * bound._lam_err_a
    fn = bound.fn
    z = r[:, None] * fn._A[0] + fn._c
    z += w3 @ fn._B
    z[:, : bound.n_xt] -= xt
    Mz = z @ fn._PQ
    V = (z * Mz).sum(1)
    g = 2.0 * (Mz @ fn._B.T)
    gE = ((np.abs(g) + bound.g_pad) * E).sum(1)
    EHE = ((E @ bound.absH) * E).sum(1)
    inside = (bound._s0_a[i] <= r) & (r <= bound._s1_a[i])
    return np.where(inside, V - gE - bound.mu, -np.inf), np.where(inside, V + gE + EHE + bound.mu, np.inf)


@pytest.mark.parametrize("kind", ["wide", "shipped"])
def test_enclose_rows_is_bit_identical_to_the_per_term_form(kind):
    """The one-table ``enclose_rows`` returns the floats of the per-term form, bit for bit, on
    random cells, points inside and outside their spans (every cell, both ends), one and two
    output units."""
    cert = pendulum_certificate(a_max=None) if kind == "wide" else table_certificate("shipped")
    bound = ReferenceGovernor(cert).step.bound
    rng = np.random.default_rng(11)
    n = 4 * (bound.K - 1)
    xt = np.stack([state_in_set(cert, rng)[0] for _ in range(n)])
    xt[::3] *= 1.5  # states outside the set too
    i = np.concatenate([np.arange(bound.K - 1), rng.integers(0, bound.K - 1, n - (bound.K - 1))])
    span = bound.phi[np.minimum(i + 2, bound.K - 1)] - bound.phi[np.maximum(i - 1, 0)]
    r = bound.phi[i] + rng.uniform(-1.5, 2.5, n) * span
    r[:4] = bound.phi[np.maximum(i[:4] - 1, 0)]  # span ends, exactly
    new, old = bound.enclose_rows(xt, r, i), _per_term_enclose_rows(bound, xt, r, i)
    for a, b in zip(new, old, strict=True):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    assert np.isfinite(new[0]).sum() > n // 8 and np.isinf(new[0]).sum() > 0  # both cases seen
