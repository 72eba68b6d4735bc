"""Tests of gym_nntrack.governor.level: the one xt*(r) / level evaluator (paper eq. RG)."""

from __future__ import annotations

import numpy as np
import pytest
from _governor_helpers import coupled_pendulums_certificate, pendulum_certificate
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gym_nntrack import default_network
from gym_nntrack.governor import ReferenceGovernor
from gym_nntrack.governor.level import LevelFunction

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def cert():
    return pendulum_certificate()


def test_certificate_level_is_the_level_function(cert):
    """Certificate.level and Certificate.xt_star delegate to the evaluator the governor uses."""
    fn = cert._level_function
    assert isinstance(fn, LevelFunction) and ReferenceGovernor(cert).fn is fn
    rng = np.random.default_rng(0)
    xt = rng.normal(0.0, 0.3, (50, cert.loop.n_xt))
    r = rng.uniform(-0.3, 0.3, (50, 1))
    assert np.array_equal(cert.level(xt, r), fn.level(xt, r))
    assert np.array_equal(cert.xt_star(r), fn.xt_star(r))


def test_steady_state_is_the_loops(cert):
    """One xt*(r) (issue 13 item 2): the loop's xt_star and steady_state for the certified network
    are bit for bit the level function's; the loop's black-box formula agrees up to rounding."""
    r = np.linspace(-0.5, 0.5, 101)[:, None]
    ours = cert._level_function.xt_star(r)
    assert np.array_equal(ours, cert.loop.xt_star(r, cert.network))
    assert np.allclose(ours, cert.loop.xt_star(r, cert.network.controller), rtol=1e-13, atol=1e-15)
    for ri in (-0.3, 0.0, 0.2):  # and the scalar steady state
        ss = cert.loop.steady_state(np.array([ri]), cert.network)
        assert np.array_equal(cert._level_function.xt_star(np.array([[ri]]))[0], ss.xt)


def test_level_matches_its_formula(cert):
    rng = np.random.default_rng(1)
    xt = rng.normal(0.0, 0.3, (20, cert.loop.n_xt))
    r = rng.uniform(-0.3, 0.3, (20, 1))
    e = xt - cert.loop.xt_star(r, cert.network)
    d = r - cert.r_nom
    want = np.einsum("ki,ij,kj->k", e, cert.P, e) + np.einsum("ki,ij,kj->k", d, cert.Q, d)
    assert np.allclose(cert.level(xt, r), want, rtol=1e-12)


def test_vector_reference_steady_state():
    cert = coupled_pendulums_certificate(linear=False)
    r = np.random.default_rng(2).uniform(-0.2, 0.2, (30, 2))
    assert np.array_equal(cert._level_function.xt_star(r), cert.loop.xt_star(r, cert.network))
    assert np.allclose(
        cert._level_function.xt_star(r), cert.loop.xt_star(r, cert.network.controller), rtol=1e-13, atol=1e-15
    )


def test_derivative_matches_finite_differences(cert):
    fn = cert._level_function
    r = np.linspace(-0.3, 0.3, 13)[:, None]
    _, ds = fn.xt_star_derivative(r)
    h = 1e-6
    fd = (fn.xt_star(r + h) - fn.xt_star(r - h)) / (2 * h)
    assert np.allclose(ds[:, :, 0], fd, rtol=1e-6, atol=1e-7)


@SETTINGS
@given(
    a=st.floats(-0.6, 0.6),
    width=st.floats(1e-6, 0.2),
    u=st.floats(0.0, 1.0),
    v=st.floats(0.0, 1.0),
    which=st.sampled_from(["test", "default"]),
)
def test_derivative_enclosure_contains_every_chord_slope(cert, a, width, u, v, which):
    """Sound: every difference quotient of kappa(x*(r), r) on [a, a + w] lies in the enclosure."""
    if which == "test":
        fn = cert._level_function
    else:
        from gym_nntrack import TrackingLoop, pendulum

        fn = LevelFunction(TrackingLoop(pendulum(), 1.0), default_network())
    lo, hi = np.array([[a]]), np.array([[a + width]])
    k_lo, k_hi = fn.derivative_enclosure(lo, hi)
    p, q = a + u * width, a + v * width
    if p == q:
        return
    kq, kp = fn.kappa(np.array([[q]]))[0, 0], fn.kappa(np.array([[p]]))[0, 0]
    slope = (kq - kp) / (q - p)
    # the rounding of the two network outputs, divided by the step
    tol = 1e-9 * max(1.0, abs(slope)) + 64 * np.finfo(float).eps * max(1.0, abs(kq), abs(kp)) / abs(q - p)
    assert k_lo[0, 0, 0] - tol <= slope <= k_hi[0, 0, 0] + tol


def test_level_is_the_quadratic_form_of_z_bit_for_bit(cert):
    """The evaluator forms -z in place; its value is bit for bit z' blkdiag(P, Q) z with
    z = [xt - xt*(r); r_nom - r] formed as xt E - (r A + w B + c), one row or a broadcast state."""
    fn = cert._level_function
    rng = np.random.default_rng(7)
    for m in (1, 9, 23, 300):
        r = rng.uniform(-0.3, 0.3, (m, 1))
        for xt in (fn.xt_star(r) + rng.normal(0.0, 1e-3, (m, fn.n_xt)), rng.normal(0.0, 0.3, (1, fn.n_xt))):
            zs = np.dot(r, fn._A) + np.dot(fn._hidden(r), fn._B) + fn._c
            z = np.dot(xt, fn._E) - zs
            want = np.dot(np.dot(z, fn._PQ) * z, fn._ones_z)
            assert np.array_equal(fn.level(xt, r), want)
