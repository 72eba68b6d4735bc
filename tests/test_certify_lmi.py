"""The LMI assembly against the closed loop it is meant to describe, and the compiled problem."""

from __future__ import annotations

import dataclasses
from fractions import Fraction

import numpy as np
import pytest
from _certify_nets import lqr_gains, saturated_net
from hypothesis import given, settings
from hypothesis import strategies as st

from gym_nntrack import TrackingLoop, pendulum
from gym_nntrack.certify.backends.cvxpy import CvxpyProblem
from gym_nntrack.certify.lmi import (
    MAIN_LMI_TERMS,
    MainLMI,
    Part,
    Term,
    _adjoint_lambda,
    _adjoint_P,
    lmi_structure,
    main_lmi,
    main_lmi_error_bound,
    region_block,
    region_error_bound,
    region_slack,
)
from gym_nntrack.certify.sectors import chord_sectors, global_sectors


def _random_spd(n: int, rng: np.random.Generator) -> np.ndarray:
    X = rng.standard_normal((n, n))
    return X @ X.T + n * np.eye(n)


@pytest.mark.parametrize("integrator", [True, False])
@pytest.mark.parametrize("clip", [False, True])
def test_main_lmi_is_the_lyapunov_difference_plus_multiplier_terms(integrator: bool, clip: bool) -> None:
    """z' F z = V(xt+) - V(xt) + sum_j lam_j QC_j for z = [xt - xt*; w - w*] (paper proof of Thm 1)."""
    rng = np.random.default_rng(3)
    _, kxi = lqr_gains()
    net = saturated_net(gamma=0.7)
    if clip:
        net = net.with_output_clip(-0.8, 0.8)  # the env's action clip as a hardtanh layer
    loop = TrackingLoop(pendulum(), kxi, integrator=integrator)
    r = np.array([0.1])
    ss = loop.steady_state(r, net)
    s = lmi_structure(net, loop, "local")
    P = _random_spd(loop.n_xt, rng)
    lam = rng.uniform(0.1, 2.0, s.n)
    alpha, beta = rng.uniform(0, 0.5, s.n), rng.uniform(0.5, 1.0, s.n)
    F = main_lmi(s, P, lam, alpha, beta)
    for _ in range(20):
        xt = ss.xt + 0.3 * rng.standard_normal(loop.n_xt)
        x = xt[: loop.n_x]
        vs, ws = net.forward_layers(net.input(x, r))
        v, w = np.concatenate(vs), np.concatenate(ws[:-1])
        xt_next = loop.step(xt, ws[-1], r)
        xs_next = loop.step(ss.xt, ss.kappa, r)
        np.testing.assert_allclose(xs_next, ss.xt, atol=1e-12)  # steady state is a fixed point
        dV = (xt_next - ss.xt) @ P @ (xt_next - ss.xt) - (xt - ss.xt) @ P @ (xt - ss.xt)
        dv, dw = v - ss.v, w - ss.w
        qc = np.sum(lam * (-2 * alpha * beta * dv**2 + 2 * (alpha + beta) * dv * dw - 2 * dw**2))
        z = np.concatenate([xt - ss.xt, dw])
        assert z @ F @ z == pytest.approx(dV + qc, rel=1e-9, abs=1e-9)
        # R_phi maps z to [v - v*; w - w*]
        np.testing.assert_allclose(s.Rv @ z, dv, atol=1e-10)


def test_corrected_thm3_region_row() -> None:
    """v1 - v1*(r_nom) = [W0 Hx, 0 | W0 (Hx M + Hr)] [xt - xt*(r); r - r_nom] (docs/design.md 3)."""
    rng = np.random.default_rng(5)
    _, kxi = lqr_gains()
    net = saturated_net(gamma=0.7)
    loop = TrackingLoop(pendulum(), kxi)
    s = lmi_structure(net, loop, "reference-set")
    r_nom = np.array([0.05])
    v1_nom = loop.steady_state(r_nom, net).v[: s.n1]
    n_x = loop.n_x
    printed = np.hstack([s.H[:, : loop.n_xt], s.H[:, :n_x] @ loop.M])  # the paper's [N0^1, N0^1 M]
    worst_printed = 0.0
    for _ in range(10):
        r = r_nom + 0.2 * rng.standard_normal(1)
        xt = loop.steady_state(r, net).xt + 0.2 * rng.standard_normal(loop.n_xt)
        v1 = net.forward_layers(net.input(xt[:n_x], r))[0][0]
        z = np.concatenate([xt - loop.steady_state(r, net).xt, r - r_nom])
        np.testing.assert_allclose(s.H @ z, v1 - v1_nom, atol=1e-10)
        worst_printed = max(worst_printed, float(np.max(np.abs(printed @ z - (v1 - v1_nom)))))
    assert worst_printed > 1e-3  # the printed row is wrong when the network sees r


def test_region_slack_is_the_schur_complement_of_the_block() -> None:
    rng = np.random.default_rng(2)
    net = saturated_net()
    loop = TrackingLoop(pendulum(), 1.0)
    s = lmi_structure(net, loop, "local")
    P = _random_spd(loop.n_xt, rng)
    d = np.full(s.n1, 0.4)
    ratio = region_slack(s, P, None, d)
    for j in range(s.n1):
        eig_min = np.linalg.eigvalsh(region_block(s, P, None, d, j)).min()
        assert (ratio[j] <= 1.0) == (eig_min >= -1e-12)
    # scaling P by the worst ratio puts the ellipsoid exactly on the box edge
    ratio2 = region_slack(s, P * ratio.max(), None, d)
    assert ratio2.max() == pytest.approx(1.0)


def _exact_quadratic(Z: np.ndarray, h: np.ndarray) -> Fraction:
    """``h Z^-1 h'`` in exact rational arithmetic from the float entries (Gaussian elimination)."""
    m = Z.shape[0]
    a = [[Fraction(float(Z[i, j])) for j in range(m)] + [Fraction(float(h[i]))] for i in range(m)]
    for k in range(m):
        for i in range(k + 1, m):
            f = a[i][k] / a[k][k]
            a[i] = [x - f * y for x, y in zip(a[i], a[k], strict=True)]
    y = [Fraction(0)] * m
    for i in reversed(range(m)):
        y[i] = (a[i][m] - sum(a[i][j] * y[j] for j in range(i + 1, m))) / a[i][i]
    return sum(Fraction(float(h[i])) * y[i] for i in range(m))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    log_cond=st.floats(0.0, 9.0),
    log_scale=st.floats(-3.0, 6.0),
)
def test_region_error_bound_covers_the_rounding_of_the_ratio(
    seed: int, log_cond: float, log_scale: float
) -> None:
    """Exact (rational) ``h P^-1 h' / d^2`` <= computed ratio * (1 + bound), for P of condition
    number up to 1e9 and any scale; the bound grows with the condition number."""
    rng = np.random.default_rng(seed)
    net = saturated_net()
    s = lmi_structure(net, TrackingLoop(pendulum(), 1.0), "local")
    U, _ = np.linalg.qr(rng.standard_normal((s.n_xt, s.n_xt)))
    ev = 10.0 ** (log_scale + np.linspace(0.0, log_cond, s.n_xt))
    P = (U * ev) @ U.T
    P = 0.5 * (P + P.T)
    d = np.full(s.n1, 0.3)
    ratio = region_slack(s, P, None, d)
    bound = region_error_bound(s, P, None)
    assert 0 < bound < 1e-4
    for j in range(s.n1):
        exact = _exact_quadratic(P, s.H[j]) / Fraction(float(d[j] ** 2))
        assert abs(exact - Fraction(float(ratio[j]))) <= Fraction(float(ratio[j])) * Fraction(bound)


def test_region_error_bound_grows_with_conditioning_and_is_inf_when_singular() -> None:
    s = lmi_structure(saturated_net(), TrackingLoop(pendulum(), 1.0), "local")
    well = region_error_bound(s, np.eye(s.n_xt), None)
    ill = region_error_bound(s, np.diag([1.0, 1.0, 1e-8]), None)
    assert well < 1e-13 and ill > 1e6 * well
    assert region_error_bound(s, np.diag([1.0, 1.0, 1e-17]), None) == np.inf


def test_structure_errors() -> None:
    net = saturated_net()
    with pytest.raises(ValueError, match="unknown theorem"):
        lmi_structure(net, TrackingLoop(pendulum(), 1.0), "thm4")
    with pytest.raises(ValueError, match="integrator"):
        lmi_structure(net, TrackingLoop(pendulum(), 1.0, integrator=False), "reference-set")
    with pytest.raises(ValueError, match="input maps"):
        lmi_structure(
            net.with_input_maps(np.eye(3), np.zeros((3, 2))), TrackingLoop(pendulum(), 1.0), "local"
        )


def test_compiled_problem_resolves_like_a_fresh_one() -> None:
    """Changing parameters (sectors, d) of one compiled problem = building it anew."""
    _, kxi = lqr_gains()
    net = saturated_net()
    loop = TrackingLoop(pendulum(), kxi)
    ss = loop.steady_state(np.zeros(1), net)
    s = lmi_structure(net, loop, "local")
    shared = CvxpyProblem(s)
    compiled = shared.problem
    for d in (0.3, 0.6, 1.0):
        sec = chord_sectors(net, ss.v, d)
        a = shared.solve(sec, d)
        b = CvxpyProblem(s).solve(sec, d)
        assert a.status == b.status == "optimal"
        assert np.trace(a.P) == pytest.approx(np.trace(b.P), rel=1e-5)
        F = main_lmi(s, a.P, np.maximum(a.lam, 0), sec.alpha, sec.beta)
        assert np.linalg.eigvalsh(F).max() < 0
    assert shared.problem is compiled and shared.n_solves == 3
    # global sectors: Thm 1 fails for this saturating controller of an unstable plant
    g = CvxpyProblem(lmi_structure(net, loop, "global")).solve(global_sectors(net))
    assert g.status == "infeasible"


def test_logdet_majorisation_never_worse_than_trace() -> None:
    _, kxi = lqr_gains()
    net = saturated_net()
    loop = TrackingLoop(pendulum(), kxi)
    ss = loop.steady_state(np.zeros(1), net)
    prob = CvxpyProblem(lmi_structure(net, loop, "local"))
    sec = chord_sectors(net, ss.v, 0.5)
    tr = prob.solve(sec, 0.5, objective="trace")
    ld = prob.solve(sec, 0.5, objective="logdet")
    assert ld.status == "optimal" and ld.solver["mm_steps"] >= 2
    assert np.linalg.slogdet(ld.P)[1] <= np.linalg.slogdet(tr.P)[1] + 1e-6
    with pytest.raises(ValueError, match="range"):
        prob.solve(sec, 0.5, objective="range")


def test_recentring_and_scaling_and_history_independence() -> None:
    _, kxi = lqr_gains()
    net = saturated_net()
    loop = TrackingLoop(pendulum(), kxi)
    ss = loop.steady_state(np.zeros(1), net)
    s = lmi_structure(net, loop, "local")
    prob = CvxpyProblem(s)
    sec = chord_sectors(net, ss.v, 0.4)
    first = prob.solve(sec, 0.4)
    prob.solve(chord_sectors(net, ss.v, 0.8), 0.8)  # another solve in between
    again = prob.solve(sec, 0.4)
    np.testing.assert_array_equal(first.P, again.P)  # no hidden warm start
    unscaled = prob.solve(sec, 0.4, scale=False)
    assert np.trace(unscaled.P) == pytest.approx(np.trace(first.P), rel=1e-5)
    rec = prob.solve(sec, 0.4, recenter=1e-3)
    assert rec.solver["recentred"] and rec.status == "optimal"
    assert np.trace(rec.P) <= np.trace(first.P) * (1 + 1e-3) + 1e-9

    def margin(sol):
        return np.linalg.eigvalsh(main_lmi(s, sol.P, np.maximum(sol.lam, 0), sec.alpha, sec.beta)).max()  # noqa: E731

    assert margin(rec) < margin(first) < 0  # the re-centred point is further inside


# ------------------------------------------------ Farkas certificates of infeasibility (issue 12)
def _thm1_infeasible():
    from gym_nntrack import certify

    cert = certify(saturated_net(), theorem="global", k_xi=lqr_gains()[1])
    assert cert.status == "infeasible", cert.reason
    return cert


def test_farkas_check_accepts_the_stored_dual_and_rejects_edits() -> None:
    from gym_nntrack.certify.lmi import farkas_check

    cert = _thm1_infeasible()
    ev = cert.solver["farkas"]
    s = lmi_structure(cert.network, cert.loop, "global")
    sec = global_sectors(cert.network)
    margins = farkas_check(s, sec.alpha, sec.beta, None, ev["eps"], ev["p_min"], ev["X"], None)
    assert margins["farkas_value"] < 0 and margins["farkas_C_P_max_eig"] < 0
    X = np.asarray(ev["X"])
    with pytest.raises(ValueError, match="positive semidefinite"):
        farkas_check(s, sec.alpha, sec.beta, None, ev["eps"], ev["p_min"], -X, None)
    with pytest.raises(ValueError, match="symmetric"):
        bad = X.copy()
        bad[0, 1] += 1e-3
        farkas_check(s, sec.alpha, sec.beta, None, ev["eps"], ev["p_min"], bad, None)
    # tighter sectors make the LMIs easier: this dual need not (and does not) prove anything then
    with pytest.raises(ValueError, match="does not"):
        farkas_check(s, sec.alpha + 0.4, sec.beta - 0.4, None, ev["eps"], ev["p_min"], X, None)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 1.0))
def test_farkas_check_never_accepts_a_dual_of_a_feasible_problem(seed: int, mix: float) -> None:
    """A certified Thm 2 instance is feasible, so no dual point may pass: random PSD duals, and a
    mix with the dual of the infeasible Thm 1 instance, are all rejected."""
    from gym_nntrack import certify
    from gym_nntrack.certify.lmi import farkas_check

    _, kxi = lqr_gains()
    cert = certify(saturated_net(), theorem="local", d=0.4, k_xi=kxi)
    assert cert.certified
    s = lmi_structure(cert.network, cert.loop, "local")
    rng = np.random.default_rng(seed)
    N, m = s.n_xt + s.n, 1 + s.n_xt
    A = rng.standard_normal((N, N)) * rng.uniform(0, 1, N)
    X = A @ A.T
    X = (1 - mix) * X / np.trace(X) + mix * np.asarray(_thm1_infeasible().solver["farkas"]["X"])
    X = 0.5 * (X + X.T)
    B = rng.standard_normal((s.n1, m, m))
    T = B @ B.transpose(0, 2, 1) * rng.uniform(0, 2)
    T = 0.5 * (T + T.transpose(0, 2, 1))
    with pytest.raises(ValueError):
        farkas_check(s, cert.alpha, cert.beta, cert.d, 1e-6, 1e-6, X, T)


# ----------------------------------------------------------------------------- the one description
def _direct_main_lmi(s, terms, P, lam, a, b) -> np.ndarray:
    """``sum scale sym(L' X R)`` of ``terms`` straight from their definition (the reference)."""
    mats = {"G": s.G, "E": s.E, "Rv": s.Rv, "Rw": s.Rw}

    def factor(parts):
        sec = {"alpha": a, "beta": b, None: np.ones(s.n)}
        return sum(p.coef * (sec[p.sector][:, None] if p.sector else 1.0) * mats[p.name] for p in parts)

    F = np.zeros((s.size, s.size))
    for t in terms:
        L, R = factor(t.left), factor(t.right)
        X = P if t.variable == "P" else np.diag(lam)
        Y = L.T @ X @ R
        F += t.scale * 0.5 * (Y + Y.T)
    return F


#: a changed LMI: an extra cross term in P (the pair G, E) and an extra multiplier term
_EXTRA_TERMS = (
    Term("P", (Part("G", 1.0),), (Part("E", 1.0),), 0.3),
    Term(
        "lambda",
        (Part("Rv", 1.0, "alpha"), Part("Rw", 0.5)),
        (Part("Rv", 1.0, "beta"), Part("Rw", 0.5)),
        0.25,
    ),
)


def _structures():
    _, kxi = lqr_gains()
    s = lmi_structure(saturated_net(gamma=0.8), TrackingLoop(pendulum(), kxi), "reference-set")
    return [s, dataclasses.replace(s, terms=MAIN_LMI_TERMS + _EXTRA_TERMS)]


def test_main_lmi_description_expands_to_the_paper_terms() -> None:
    """MAIN_LMI_TERMS expands to G'PG - E'PE - 2 ab Rv'Lam Rv + (a+b)(Rv'Lam Rw + Rw'Lam Rv) - 2 Rw'Lam Rw."""
    s = _structures()[0]
    got = [(t.variable, t.left, t.right, t.monomial, t.coef) for t in s.main.expanded]
    assert got == [
        ("P", "G", "G", "1", 1.0),
        ("P", "E", "E", "1", -1.0),
        ("lambda", "Rv", "Rv", "alpha*beta", -2.0),
        ("lambda", "Rv", "Rw", "alpha+beta", 1.0),
        ("lambda", "Rw", "Rw", "1", -2.0),
    ]
    bad = MainLMI(s.main.matrices, (Term("lambda", (Part("Rv", 1.0, "alpha"),), (Part("Rw", 1.0),), 1.0),))
    with pytest.raises(ValueError, match="not symmetric in alpha, beta"):
        _ = bad.expanded


@pytest.mark.parametrize("changed", [False, True])
def test_every_converter_follows_the_description(changed: bool) -> None:
    """The numpy check, the cvxpy expression, the factored block (lowrank) and Clarabel's svec
    data all equal the terms' definition, for today's LMI and for a changed one (extra terms
    written only in the description)."""
    from gym_nntrack.certify.backends.factored_lmi import main_block
    from gym_nntrack.certify.backends.structure import _main_svec
    from gym_nntrack.sdp.conic import svec_upper_colmajor
    from gym_nntrack.sdp.problem import _sym_index

    s = _structures()[int(changed)]
    rng = np.random.default_rng(7)
    P, lam = _random_spd(s.n_xt, rng), rng.uniform(0.1, 2.0, s.n)
    a, b = rng.uniform(-0.2, 0.5, s.n), rng.uniform(0.5, 1.0, s.n)
    ref = _direct_main_lmi(s, s.terms, P, lam, a, b)
    other = MAIN_LMI_TERMS if changed else MAIN_LMI_TERMS + _EXTRA_TERMS
    assert not np.allclose(ref, _direct_main_lmi(s, other, P, lam, a, b))  # the change matters
    np.testing.assert_allclose(main_lmi(s, P, lam, a, b), ref, rtol=1e-12, atol=1e-12)
    prob = CvxpyProblem(s)
    prob.P.value, prob.lam.value, prob.ab.value, prob.apb.value = P, lam, a * b, a + b
    np.testing.assert_allclose(prob._F.value, ref, rtol=1e-12, atol=1e-12)
    aP, bP = _sym_index(s.n_xt)
    nP = aP.size
    y = np.concatenate([P[aP, bP], lam])
    blk = main_block(s.main, a, b, 1e-6, {"P": np.arange(nP), "lambda": nP + np.arange(s.n)})
    np.testing.assert_allclose(blk.value(y), -ref - 1e-6 * np.eye(s.size), rtol=1e-12, atol=1e-10)
    r, c, sc = svec_upper_colmajor(s.size)
    A0, Aapb, Aab = _main_svec(s.main, r, c, sc, nP + s.n, {"P": 0, "lambda": nP})
    coeffs = A0.copy()
    coeffs[:, nP:] += (a + b) * Aapb[:, nP:] + (a * b) * Aab[:, nP:]
    np.testing.assert_allclose(coeffs @ y, sc * ref[r, c], rtol=1e-12, atol=1e-10)
    # the Farkas check's adjoint: <-F(P, Lam), X> = <P, C_P> + c_lam' lambda
    L = rng.standard_normal((s.size, s.size))
    X = L @ L.T
    C_P, _ = _adjoint_P(s.main, X)
    c_lam, _ = _adjoint_lambda(s.main, X, a, b)
    assert np.sum(-ref * X) == pytest.approx(np.sum(P * C_P) + c_lam @ lam, rel=1e-10)


def test_region_description_places_p_and_q() -> None:
    """Thm 3's region blocks: Z = blkdiag(P, Q), P after the d^2 entry, Q after P."""
    s = _structures()[0]
    assert s.region is not None and s.region.variables == (("P", s.n_xt), ("Q", s.n_r))
    assert s.region.offsets() == {"P": 1, "Q": 1 + s.n_xt} and s.region.size == 1 + s.n_xt + s.n_r
    rng = np.random.default_rng(1)
    P, Q = _random_spd(s.n_xt, rng), _random_spd(s.n_r, rng)
    blk = region_block(s, P, Q, 0.4, 1)
    np.testing.assert_array_equal(blk[1 : 1 + s.n_xt, 1 : 1 + s.n_xt], P)
    np.testing.assert_array_equal(blk[1 + s.n_xt :, 1 + s.n_xt :], Q)
    np.testing.assert_array_equal(blk[0, 1:], s.H[1])
    assert blk[0, 0] == pytest.approx(0.16)


def _exact_main_lmi(s, terms, P, lam, a, b) -> list[list[Fraction]]:
    """The main LMI of ``terms`` in rational arithmetic (the floats taken as exact)."""
    fr = np.vectorize(lambda x: Fraction(float(x)), otypes=[object])
    mats = {k: fr(v) for k, v in (("G", s.G), ("E", s.E), ("Rv", s.Rv), ("Rw", s.Rw))}
    sec = {"alpha": fr(a), "beta": fr(b)}

    def factor(parts):
        return sum(
            Fraction(p.coef) * (sec[p.sector][:, None] * mats[p.name] if p.sector else mats[p.name])
            for p in parts
        )

    F = np.zeros((s.size, s.size), dtype=object) + Fraction(0)
    for t in terms:
        L, R = factor(t.left), factor(t.right)
        X = fr(P) if t.variable == "P" else np.diag(fr(lam))
        Y = L.T.dot(X).dot(R)
        F = F + Fraction(t.scale) * (Y + Y.T) / 2
    return F


@pytest.mark.parametrize("changed", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_main_lmi_error_bound_covers_the_rounding_of_the_matrix(changed: bool, seed: int) -> None:
    """Exact (rational) main LMI minus the computed one: its Frobenius norm is at most
    :func:`main_lmi_error_bound`, for multipliers up to 1e5, nearly linear neurons (alpha ~ beta)
    and for a changed description (the bound follows the terms)."""
    rng = np.random.default_rng(seed)
    s = _structures()[int(changed)]
    P = _random_spd(s.n_xt, rng) * 10.0 ** rng.uniform(-2, 3)
    lam = 10.0 ** rng.uniform(-3, 5, s.n)
    a = rng.uniform(-0.2, 0.9, s.n)
    b = a + 10.0 ** rng.uniform(-8, 0, s.n)
    F = main_lmi(s, P, lam, a, b)
    exact = _exact_main_lmi(s, s.terms, P, lam, a, b)
    err2 = sum((exact[i, j] - Fraction(float(F[i, j]))) ** 2 for i in range(s.size) for j in range(s.size))
    bound = main_lmi_error_bound(s, P, lam, a, b)
    assert float(err2) > 0  # the rounding is real
    assert err2 <= Fraction(bound) ** 2
