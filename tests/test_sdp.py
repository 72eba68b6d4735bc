"""Tests of gym_nntrack.sdp: the factored LMI form, the direct Clarabel and the low-rank backends."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg as sla
from _certify_nets import lqr_gains
from hypothesis import given, settings
from hypothesis import strategies as st

from gym_nntrack import Network, TrackingLoop, input_maps, pendulum
from gym_nntrack.certify.backends.cvxpy import CvxpyProblem
from gym_nntrack.certify.backends.factored_lmi import lmi_problem_from_structure, lmi_problem_thm2
from gym_nntrack.certify.lmi import lmi_structure, main_lmi, region_slack
from gym_nntrack.certify.sectors import chord_sectors
from gym_nntrack.sdp import (
    LMIBlock,
    LMIProblem,
    solve_clarabel,
    solve_lowrank,
    solve_primal_dual,
    svec_upper_colmajor,
    unpack_symmetric,
)


def solve_barrier(problem: LMIProblem) -> object:
    """The low-rank barrier method (``solve_lowrank`` defaults to the primal-dual method)."""
    return solve_lowrank(problem, method="barrier")


BACKENDS = [solve_clarabel, solve_lowrank, solve_barrier]


def _sym_basis(m: int) -> list[np.ndarray]:
    out = []
    for a, b in zip(*np.triu_indices(m), strict=True):
        E = np.zeros((m, m))
        E[a, b] = E[b, a] = 1.0
        out.append(E)
    return out


def _lyapunov_problem(A: np.ndarray, p_min: float = 0.0) -> LMIProblem:
    """min trace P  s.t.  -(A'PA - P) - I >= 0,  P - p_min I >= 0."""
    m = A.shape[0]
    basis = _sym_basis(m)
    main = LMIBlock.dense(-np.eye(m), {i: -(A.T @ E @ A - E) for i, E in enumerate(basis)}, "lyap")
    pos = LMIBlock.dense(-p_min * np.eye(m), dict(enumerate(basis)), "P")
    c = np.array([np.trace(E) for E in basis])
    return LMIProblem(c, [main, pos])


# ------------------------------------------------------------------------- data layer
def test_svec_order_is_clarabel_upper_triangle_by_columns() -> None:
    rows, cols, scale = svec_upper_colmajor(3)
    pairs = list(zip(rows.tolist(), cols.tolist(), strict=True))
    assert pairs == [(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)]
    np.testing.assert_allclose(scale, [1, np.sqrt(2), 1, np.sqrt(2), np.sqrt(2), 1])


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 5), st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_dense_block_reproduces_its_coefficients(m: int, k: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    F0 = rng.standard_normal((m, m))
    coeffs = {i: rng.standard_normal((m, m)) for i in range(k)}
    blk = LMIBlock.dense(F0, coeffs)
    y = rng.standard_normal(k)
    expect = 0.5 * (F0 + F0.T) + sum(y[i] * 0.5 * (C + C.T) for i, C in coeffs.items())
    np.testing.assert_allclose(blk.value(y), expect, atol=1e-12)
    for i, C in coeffs.items():
        np.testing.assert_allclose(blk.coefficient(i), 0.5 * (C + C.T), atol=1e-12)


def test_block_rejects_bad_shapes_and_indices() -> None:
    with pytest.raises(ValueError, match="square"):
        LMIBlock(np.zeros((2, 3)), np.eye(2), [0], [0], [0], [1.0])
    with pytest.raises(ValueError, match="out of range"):
        LMIBlock(np.zeros((2, 2)), np.eye(2), [0], [0], [5], [1.0])
    with pytest.raises(ValueError, match="refers to variable"):
        LMIProblem(np.zeros(1), [LMIBlock(np.zeros((2, 2)), np.eye(2), [3], [0], [0], [1.0])])


# ------------------------------------------------------------------- known answers
@pytest.mark.parametrize("solve", BACKENDS)
def test_max_eigenvalue_as_an_lmi(solve) -> None:
    """min t  s.t.  t I - A >= 0  has the optimum lambda_max(A) (checks the svec scaling)."""
    rng = np.random.default_rng(1)
    A = rng.standard_normal((5, 5))
    A = A + A.T
    pb = LMIProblem(np.array([1.0]), [LMIBlock.dense(-A, {0: np.eye(5)})])
    res = solve(pb)
    assert res.status == "optimal"
    assert res.y[0] == pytest.approx(np.linalg.eigvalsh(A)[-1], rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("solve", BACKENDS)
def test_lyapunov_lmi_matches_scipy(solve) -> None:
    """The smallest-trace P with A'PA - P <= -I is the Lyapunov solution of A'PA - P = -I."""
    rng = np.random.default_rng(2)
    A = rng.standard_normal((4, 4))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    P0 = sla.solve_discrete_lyapunov(A.T, np.eye(4))
    pb = _lyapunov_problem(A)
    res = solve(pb)
    assert res.status == "optimal"
    P = unpack_symmetric(res.y, slice(0, 10), 4)
    np.testing.assert_allclose(P, P0, rtol=1e-5, atol=1e-6 * np.abs(P0).max())
    assert pb.min_eigenvalues(res.y).min() > -1e-7


@pytest.mark.parametrize("solve", BACKENDS)
def test_unstable_system_is_infeasible(solve) -> None:
    A = np.array([[1.05, 0.3], [0.0, 0.5]])
    res = solve(_lyapunov_problem(A))
    assert res.status == "infeasible"


def test_lowrank_infeasibility_bound_is_reported() -> None:
    A = np.array([[1.2, 0.0], [0.0, 0.5]])
    res = solve_lowrank(_lyapunov_problem(A), method="barrier")
    assert res.status == "infeasible"
    assert res.info["phase1_max_s_bound"] < 0
    res = solve_lowrank(_lyapunov_problem(A))  # primal-dual: the dual ray X / tr X
    assert res.status == "infeasible" and res.info["infeasibility_bound"] < 0


def test_primal_dual_converges_in_tens_of_iterations_and_rejects_logdet() -> None:
    """The NT predictor-corrector method on the factored Schur complement (Thm 2, tanh net)."""
    net, loop, s, sec, pb = _thm2()
    res = solve_primal_dual(pb)
    assert res.status == "optimal" and res.iterations <= 40
    assert res.info["pinf"] <= 1e-6 and res.info["dinf"] <= 1e-6 and res.info["relgap"] <= 1e-6
    with pytest.raises(ValueError, match="log-det"):
        solve_primal_dual(dataclasses.replace(pb, logdet_blocks=(1,)))
    with pytest.raises(ValueError, match="method"):
        solve_lowrank(pb, method="newton")


@pytest.mark.parametrize("solve", BACKENDS)
def test_logdet_objective(solve) -> None:
    """min tr(C X) - log det X over X > 0 has the optimum X = C^-1."""
    rng = np.random.default_rng(3)
    C = rng.standard_normal((3, 3))
    C = C @ C.T + np.eye(3)
    basis = _sym_basis(3)
    pb = LMIProblem(
        np.array([np.sum(C * E) for E in basis]),
        [LMIBlock.dense(np.zeros((3, 3)), dict(enumerate(basis)))],
        logdet_blocks=(0,),
    )
    res = solve(pb)
    assert res.status == "optimal"
    # optimum value 3 + log det C; the minimiser is only determined to about sqrt(gap)
    assert res.objective == pytest.approx(3.0 + np.linalg.slogdet(C)[1], rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(unpack_symmetric(res.y, slice(0, 6), 3), np.linalg.inv(C), atol=1e-3)


def test_lowrank_feasibility_problem_stops_at_a_strictly_feasible_point() -> None:
    A = np.array([[0.9, 0.5], [0.0, 0.8]])
    pb = _lyapunov_problem(A)
    pb.c = np.zeros_like(pb.c)
    res = solve_lowrank(pb)
    assert res.status == "optimal"
    assert pb.min_eigenvalues(res.y).min() > 0


# --------------------------------------------------------------- the paper's Thm 2
def _saturated_lqr_net() -> tuple[Network, TrackingLoop]:
    """A hand-built 2x5 tanh controller ~ saturated LQR (state feedback), its loop with k_xi."""
    p = pendulum()
    Kx, k_xi = lqr_gains()
    s1 = np.array([0.5, 0.8, 1.0, 1.3, 1.6])
    s2 = np.array([0.7, 0.9, 1.1, 1.3, 1.5])
    W0 = -Kx / s1[:, None]
    W1 = np.outer(1.0 / s2, s1 / 5.0)
    W2 = (s2 / 5.0)[None, :]
    Hx, Hr = input_maps(p, "state")
    net = Network((W0, W1, W2), (np.zeros(5), np.zeros(5), np.zeros(1)), ("tanh", "tanh"), Hx, Hr)
    return net, TrackingLoop(p, k_xi)


def _thm2(d: float = 0.3):
    net, loop = _saturated_lqr_net()
    ss = loop.steady_state(np.zeros(1), net)
    sec = chord_sectors(net, ss.v, d)
    s = lmi_structure(net, loop, "local")
    return net, loop, s, sec, lmi_problem_from_structure(s, sec.alpha, sec.beta, d=d, eps=1e-6)


def test_factored_main_lmi_equals_dense_assembly() -> None:
    _, _, s, sec, pb = _thm2()
    rng = np.random.default_rng(4)
    y = rng.standard_normal(pb.n_vars)
    P = unpack_symmetric(y, pb.slices["P"], s.n_xt)
    lam = y[pb.slices["lambda"]]
    dense = -main_lmi(s, P, lam, sec.alpha, sec.beta) - 1e-6 * np.eye(s.size)
    np.testing.assert_allclose(pb.blocks[0].value(y), dense, atol=1e-10 * np.abs(dense).max())
    # the region blocks are [[d^2, h], [h', P]]
    for k, j in zip(pb.meta["region_blocks"], range(s.n1), strict=True):
        expect = np.block([[np.array([[0.09]]), s.H[j][None, :]], [s.H[j][:, None], P]])
        np.testing.assert_allclose(pb.blocks[k].value(y), expect, atol=1e-12)


def test_builder_from_matrices_equals_builder_from_structure() -> None:
    net, loop, s, sec, pb = _thm2()
    n, nxt = s.n, s.n_xt
    N0 = s.Rv[:, :nxt]
    N = s.Rv[:, nxt:]
    N_l = np.linalg.lstsq(loop.Bt, s.G[:, nxt:], rcond=None)[0]
    pb2 = lmi_problem_thm2(loop.At, loop.Bt, N0, N, N_l, sec.alpha, sec.beta, s.H, 0.3)
    y = np.random.default_rng(5).standard_normal(pb.n_vars)
    for b1, b2 in zip(pb.blocks, pb2.blocks, strict=True):
        np.testing.assert_allclose(b1.value(y), b2.value(y), atol=1e-9)
    assert n == pb.meta["n"]


def test_thm2_backends_agree_with_cvxpy() -> None:
    """Both backends reach the cvxpy + Clarabel optimum of Thm 2 and pass the dense checks."""
    net, loop, s, sec, pb = _thm2()
    ref = CvxpyProblem(s).solve(sec, 0.3, eps=1e-6)
    assert ref.status == "optimal"
    for solve in BACKENDS:
        res = solve(pb)
        assert res.status == "optimal", solve.__name__
        P = unpack_symmetric(res.y, pb.slices["P"], s.n_xt)
        lam = res.y[pb.slices["lambda"]]
        assert np.trace(P) == pytest.approx(np.trace(ref.P), rel=1e-5), solve.__name__
        np.testing.assert_allclose(P, ref.P, rtol=1e-3, atol=1e-3 * np.abs(ref.P).max())
        assert np.linalg.eigvalsh(main_lmi(s, P, lam, sec.alpha, sec.beta))[-1] < 0
        assert np.linalg.eigvalsh(P)[0] > 0
        assert np.max(region_slack(s, P, None, 0.3)) <= 1.0 + 1e-6


def test_thm2_builder_validates_input() -> None:
    _, loop, s, sec, _ = _thm2()
    with pytest.raises(ValueError, match="alpha <= beta"):
        lmi_problem_from_structure(s, sec.beta, sec.alpha, d=0.3)
    with pytest.raises(ValueError, match="positive"):
        lmi_problem_from_structure(s, sec.alpha, sec.beta, d=-0.3)
    with pytest.raises(ValueError, match="need the box"):
        lmi_problem_from_structure(s, sec.alpha, sec.beta)
    with pytest.raises(ValueError, match="shape"):
        z = np.zeros
        lmi_problem_thm2(loop.At, loop.Bt, z((3, 3)), z((10, 10)), z((1, 10)), [0] * 10, [1] * 10)


# ------------------------------------------------- generated instances (issue 12)
def random_tanh_net(seed: int, widths: tuple[int, ...]) -> tuple[Network, TrackingLoop]:
    """A random tanh state-feedback network of the pendulum whose linearisation at x = 0 is the LQR
    gain (minimum-norm output layer), random input scale and biases: no constant tuned on it."""
    rng = np.random.default_rng(seed)
    plant = pendulum()
    Kx, k_xi = lqr_gains()
    Ws, bs, fan = [], [], plant.n_x
    for i, w in enumerate(widths):
        scale = rng.uniform(0.5, 2.0) if i == 0 else rng.uniform(0.5, 1.0) / np.sqrt(fan)
        Ws.append(scale * rng.standard_normal((w, fan)))
        bs.append(0.3 * rng.standard_normal(w))
        fan = w
    h, J = np.zeros(plant.n_x), np.eye(plant.n_x)
    for W, b in zip(Ws, bs, strict=True):
        v = W @ h + b
        J = (1.0 - np.tanh(v) ** 2)[:, None] * (W @ J)
        h = np.tanh(v)
    W_out = -Kx @ np.linalg.pinv(J)
    Hx, Hr = input_maps(plant, "state")
    net = Network((*Ws, W_out), (*bs, np.atleast_1d(-W_out @ h)), ("tanh",) * len(widths), Hx, Hr)
    return net, TrackingLoop(plant, k_xi)


def _generated_thm2(seed: int, widths: tuple[int, ...], d: float) -> LMIProblem:
    """Thm 2 at r = 0 in the scaled variables certify solves first (region rows ``d_s = 1``)."""
    net, loop = random_tanh_net(seed, widths)
    sec = chord_sectors(net, loop.steady_state(np.zeros(1), net).v, d)
    s = lmi_structure(net, loop, "local")
    return lmi_problem_from_structure(s, sec.alpha, sec.beta, d=1.0, eps=1e-6)


_CLARABEL_TIGHT = {"tol_feas": 1e-8, "tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8}


@pytest.mark.parametrize("seed", range(8))
def test_primal_dual_agrees_with_clarabel_on_generated_instances(seed: int) -> None:
    """Seeded random tanh networks (widths 3-8, d from 0.02 to 1): wherever Clarabel ends
    ``optimal`` the primal-dual method does too, in tens of iterations, with the same objective
    (1e-4 relative; a lower one only at a point that is feasible outright, where the reference
    stopped short) at a point whose blocks are PSD; it never claims ``optimal`` where Clarabel
    proves infeasibility (and vice versa)."""
    rng = np.random.default_rng(1000 + seed)
    w = int(rng.integers(3, 9))
    d = float(rng.choice([0.02, 0.05, 0.1, 0.3, 1.0]))
    pb = _generated_thm2(seed, (w, w), d)
    res = solve_primal_dual(pb)
    ref = solve_clarabel(pb, _CLARABEL_TIGHT)
    if ref.status == "optimal":
        assert res.status == "optimal", (res.status, res.info.get("relgap"))
        # Not worse than the reference (1e-4 relative). Lower only at a point that is feasible
        # outright: then the reference, not this method, stopped short (seed 7 on some CPUs:
        # 44.0415 at min eigenvalue +1.9e-9 against Clarabel's 44.0465 at -7.2e-10).
        assert res.objective <= ref.objective + 1e-4 * abs(ref.objective)
        if res.objective < ref.objective - 1e-4 * abs(ref.objective):
            assert np.min(pb.min_eigenvalues(res.y)) >= 0.0
    if res.status == "optimal":
        assert res.iterations <= 60
        assert np.min(pb.min_eigenvalues(res.y)) >= -1e-7
        assert ref.status != "infeasible"
    if ref.status == "infeasible":
        assert res.status != "optimal"


def test_primal_dual_proves_infeasibility_of_generated_instances_quickly() -> None:
    """Large boxes (d = 2, 5): Clarabel and the primal-dual method both say infeasible, the latter
    in under 30 iterations with a dual ray ``X / tr X`` whose bound is negative."""
    for seed, d in ((0, 2.0), (1, 5.0), (2, 2.0)):
        pb = _generated_thm2(seed, (5, 5), d)
        res = solve_primal_dual(pb)
        assert solve_clarabel(pb).status == "infeasible"
        assert res.status == "infeasible" and res.iterations <= 30
        assert res.info["infeasibility_bound"] < 0


@pytest.mark.parametrize(("seed", "d"), [(1, 0.05), (4, 0.05)])
def test_primal_dual_centres_once_the_gap_is_met(seed: int, d: float) -> None:
    """Instances whose run meets the gap tolerance before ``|c - A(X)|`` does (seed 4 ended
    ``numerical_error``, "X is not positive definite", when the gap was pushed further): with
    pure centring (``sigma = 1``) from there on they end ``optimal``, at Clarabel's objective.
    (Seed 3, the other original case, no longer meets the gap first since the rounding of the
    session-6 kernels changed its path; seed 1 does.)"""
    pb = _generated_thm2(seed, (8, 8), d)
    res = solve_primal_dual(pb)
    assert res.status == "optimal", res.info.get("error")
    assert all(h[6] == 1.0 for h in res.info["history"] if h[2] <= 1e-6)
    assert any(h[2] <= 1e-6 for h in res.info["history"])  # the centring steps were taken
    ref = solve_clarabel(pb, _CLARABEL_TIGHT)
    if ref.status == "optimal":
        assert res.objective == pytest.approx(ref.objective, rel=1e-4)


def test_primal_dual_gives_up_when_the_margin_keeps_growing() -> None:
    """A margin rule that always asks for twice as much (as the float-error bound does when the
    multipliers run away) is followed a few times, then the run ends ``numerical_error`` with the
    reason instead of running to ``max_iter``."""
    from gym_nntrack.sdp.primal_dual import _MAX_MARGIN_UPDATES

    pb = _generated_thm2(0, (5, 5), 0.3)
    asked: list[float] = []

    def greedy(y: np.ndarray) -> float:
        asked.append(1e-4 * 2.0 ** len(asked))
        return asked[-1]

    res = solve_primal_dual(pb, margin_rule=greedy)
    assert res.status == "numerical_error" and "margin grew" in res.info["error"]
    assert res.info["margin_updates"] == _MAX_MARGIN_UPDATES + 1 and res.iterations < 100


def test_progress_gives_up_only_without_progress() -> None:
    from gym_nntrack.sdp.primal_dual import _STALL_WINDOW, _Progress

    slow = _Progress()
    assert not any(slow.stalled(0.9**k) for k in range(500))  # halves every 7 iterations
    flat = _Progress()
    flags = [flat.stalled(1.0) for _ in range(_STALL_WINDOW + 1)]
    assert not any(flags[:_STALL_WINDOW]) and flags[_STALL_WINDOW]
    assert flat.give_up(1.0, {}) == f"no progress in {_STALL_WINDOW} iterations"


@pytest.mark.parametrize("widths", [(6, 6), (5, 4, 3)])
def test_sparse_basis_products_equal_the_dense_ones(widths: tuple[int, ...]) -> None:
    """The grouped basis of the main LMI (columns by their support without its last row): ``W U``
    and ``U' W U`` equal the dense products to rounding, the permuted block is the same block
    (same coefficient matrices), and a dense basis is not grouped."""
    from gym_nntrack.sdp.factored import SparseBasis

    block = _generated_thm2(0, widths, 0.1).blocks[0]
    assert SparseBasis.of(block.U) is None  # too small to pay off
    sb = SparseBasis.of(block.U, min_saving=0)
    assert sb is not None and len(sb.groups) <= 2 * len(widths) + 4
    perm = sb.permuted(block)
    y = np.random.default_rng(0).standard_normal(int(block.var.max()) + 1)
    np.testing.assert_allclose(perm.value(y), block.value(y), rtol=1e-13, atol=1e-13)
    A = np.random.default_rng(1).standard_normal((block.size, block.size))
    W = A @ A.T
    U = perm.U
    np.testing.assert_allclose(sb.times(W), W @ U, rtol=1e-12, atol=1e-12 * np.abs(W @ U).max())
    G = sb.gram(W)
    np.testing.assert_allclose(G, U.T @ W @ U, rtol=1e-12, atol=1e-12 * np.abs(G).max())
    assert np.array_equal(G, G.T)
    assert SparseBasis.of(np.random.default_rng(2).standard_normal((8, 12)), min_saving=0) is None


def test_polished_farkas_dual_passes_the_check_where_the_projected_ray_fails(monkeypatch) -> None:
    """Random tanh 8x8 seed 5 at d = 0.3: the primal-dual method's ray, projected onto
    ``A(X) = target``, leaves a multiplier coefficient at +1e-12 (the check rejects it); the polished
    dual (:func:`gym_nntrack.sdp.farkas.polish_dual`, largest margin near the ray) passes
    :func:`gym_nntrack.certify.lmi.farkas_check`, with its margins negative."""
    import gym_nntrack.sdp.farkas as farkas_module
    from gym_nntrack.certify.verify import farkas_evidence

    net, loop = random_tanh_net(5, (8, 8))
    sec = chord_sectors(net, loop.steady_state(np.zeros(1), net).v, 0.3)
    s = lmi_structure(net, loop, "local")
    d = np.full(s.n1, 0.3)
    ev = farkas_evidence(s, sec, d, 1e-6)
    assert isinstance(ev, dict), ev
    assert ev["margins"]["farkas_value"] < 0 and ev["margins"]["farkas_lambda_max"] < 0
    assert ev["margins"]["farkas_C_P_max_eig"] < 0
    monkeypatch.setattr(farkas_module, "polish_dual", lambda *args: None)
    assert isinstance(farkas_evidence(s, sec, d, 1e-6), dict)  # the largest-margin point passes too
    monkeypatch.setattr(farkas_module, "margin_dual", lambda *args, **kw: None)
    assert "does not bound multiplier" in farkas_evidence(s, sec, d, 1e-6)


def test_polish_runs_only_when_the_projected_ray_fails_its_check(monkeypatch) -> None:
    """The saturated network's Thm 1 infeasibility is proved by the projected ray itself: the
    largest-margin solve and the polish (one conic solve, seconds at 2x64 and above) are then
    not run at all."""
    from _certify_nets import saturated_net

    import gym_nntrack.sdp.farkas as farkas_module
    from gym_nntrack import certify

    calls: list[int] = []

    def counted(*args):
        calls.append(1)
        return None

    monkeypatch.setattr(farkas_module, "polish_dual", counted)
    monkeypatch.setattr(farkas_module, "margin_dual", counted)  # nor the largest-margin solve
    _, kxi = lqr_gains()
    cert = certify(saturated_net(), theorem="global", k_xi=kxi)
    assert cert.status == "infeasible" and "dual certificate verified" in cert.reason
    assert calls == []


def test_farkas_search_starts_from_the_claiming_solve_ray(monkeypatch) -> None:
    """Random tanh 8x8 seed 5 at d = 0.3, lowrank: the solve that claims infeasibility keeps its
    dual ray (``LMISolution.dual_ray``) and the Farkas search starts from it, without a second
    feasibility solve (the ray fails its check here: the largest-margin point proves it); the
    stored evidence re-verifies. A ray that does not fit the problem's
    blocks is not used (the search solves as before)."""
    import gym_nntrack.sdp.farkas as farkas_module
    from gym_nntrack import certify

    solves: list[int] = []
    solve = farkas_module.solve_primal_dual

    def counted(problem, *args, **kwargs):  # type: ignore[no-untyped-def]
        if not np.any(problem.c):  # the feasibility solve (not the largest-margin one)
            solves.append(1)
        return solve(problem, *args, **kwargs)

    monkeypatch.setattr(farkas_module, "solve_primal_dual", counted)
    net, loop = random_tanh_net(5, (8, 8))
    cert = certify(net, theorem="local", d=0.3, k_xi=float(loop.k_xi[0, 0]), solver="lowrank")
    assert cert.status == "infeasible", cert.reason
    assert solves == []
    assert cert.verify_infeasibility()["farkas_value"] < 0
    # a ray of the wrong shapes: the feasibility solve runs
    sec = chord_sectors(net, loop.steady_state(np.zeros(1), net).v, 0.3)
    pb = lmi_problem_from_structure(lmi_structure(net, loop, "local"), sec.alpha, sec.beta, np.full(8, 0.3))
    bad = ([np.eye(2) for _ in pb.blocks], np.ones(pb.nonneg.size))
    found = farkas_module.farkas_dual(pb, ray=bad)
    assert solves == [1] and found is not None
    assert "warm_start" not in next(found)[1]
