"""Tests of gym_nntrack.sdp.dual_scaling (the experimental dual-scaling method)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from test_sdp import _CLARABEL_TIGHT, _generated_thm2, _lyapunov_problem

from gym_nntrack.sdp import LMIBlock, LMIProblem, solve_clarabel, unpack_symmetric
from gym_nntrack.sdp.dual_scaling import solve_dual_scaling
from gym_nntrack.sdp.primal_dual import _MAX_MARGIN_UPDATES


def test_max_eigenvalue_as_an_lmi() -> None:
    """min t  s.t.  t I - A >= 0  has the optimum lambda_max(A) (start infeasible: y = 0)."""
    rng = np.random.default_rng(1)
    A = rng.standard_normal((5, 5))
    A = A + A.T
    pb = LMIProblem(np.array([1.0]), [LMIBlock.dense(-A, {0: np.eye(5)})])
    res = solve_dual_scaling(pb)
    assert res.status == "optimal"
    assert res.y[0] == pytest.approx(np.linalg.eigvalsh(A)[-1], rel=1e-5)
    assert res.info["lower_bound"] <= res.objective


def test_lyapunov_lmi_matches_scipy() -> None:
    rng = np.random.default_rng(2)
    A = rng.standard_normal((4, 4))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    P0 = sla.solve_discrete_lyapunov(A.T, np.eye(4))
    pb = _lyapunov_problem(A)
    res = solve_dual_scaling(pb)
    assert res.status == "optimal"
    P = unpack_symmetric(res.y, slice(0, 10), 4)
    np.testing.assert_allclose(P, P0, rtol=1e-4, atol=1e-5 * np.abs(P0).max())
    assert pb.min_eigenvalues(res.y).min() > 0.0  # every iterate after the start is strictly feasible


@pytest.mark.parametrize("seed", range(8))
def test_agrees_with_clarabel_on_generated_instances(seed: int) -> None:
    """The seeded instances of the primal-dual method's test: wherever Clarabel ends ``optimal`` the
    dual-scaling method does too, with the same objective (1e-4 relative; lower only at a point that is
    feasible outright), its bound below its objective, at a strictly feasible point; never
    ``optimal`` where Clarabel proves infeasibility. (48-119 iterations, against the primal-dual
    method's 22-39: benchmarks/results_scaling.md, session 8.)"""
    rng = np.random.default_rng(1000 + seed)
    w = int(rng.integers(3, 9))
    d = float(rng.choice([0.02, 0.05, 0.1, 0.3, 1.0]))
    pb = _generated_thm2(seed, (w, w), d)
    res = solve_dual_scaling(pb)
    ref = solve_clarabel(pb, _CLARABEL_TIGHT)
    if ref.status == "optimal":
        assert res.status == "optimal", (res.status, res.info.get("error"))
        assert res.objective <= ref.objective + 1e-4 * abs(ref.objective)
    if res.status == "optimal":
        assert np.min(pb.min_eigenvalues(res.y)) > 0.0
        # the bound is on the penalised objective (solve_primal_dual's multiplier_penalty)
        assert res.info["lower_bound"] <= res.objective + res.info["penalty_term"] + 1e-9 * abs(res.objective)
        assert ref.status != "infeasible"
    if ref.status == "infeasible":
        assert res.status != "optimal"


@pytest.mark.parametrize(("seed", "d"), [(0, 2.0), (1, 5.0)])
def test_infeasible_instances_never_end_optimal(seed: int, d: float) -> None:
    """Large boxes (Clarabel: infeasible): the run ends without ``optimal`` and without a claim of
    infeasibility (this method returns no dual certificate)."""
    pb = _generated_thm2(seed, (5, 5), d)
    assert solve_clarabel(pb).status == "infeasible"
    res = solve_dual_scaling(pb)
    assert res.status not in ("optimal", "infeasible")


def test_unstable_lyapunov_problem_is_not_optimal() -> None:
    res = solve_dual_scaling(_lyapunov_problem(np.array([[1.05, 0.3], [0.0, 0.5]])))
    assert res.status not in ("optimal", "infeasible")


def test_margin_rule_is_met_at_the_end_and_blas_runs_on_one_thread() -> None:
    """A rule asking for 100 eps is followed (the returned point has that margin on the main block), and
    the rule -- called inside the solve -- sees BLAS limited to one thread."""
    from threadpoolctl import threadpool_info

    pb = _generated_thm2(3, (4, 4), 0.02)
    eps = float(pb.meta["eps"])
    threads: list[int] = []

    def rule(y: np.ndarray) -> float:
        threads.extend(int(p["num_threads"]) for p in threadpool_info() if p.get("user_api") == "blas")
        return 100.0 * eps

    res = solve_dual_scaling(pb, margin_rule=rule)
    assert res.status == "optimal" and res.info["margin"] >= 100.0 * eps
    assert res.info["margin_updates"] >= 1
    # block 0 is -eps I + A*(y) >= 0 in the caller's problem; with the raised margin it is >= margin - eps
    assert pb.min_eigenvalues(res.y)[0] >= res.info["margin"] - eps - 1e-9
    assert threads and set(threads) == {1}


def test_gives_up_when_the_margin_keeps_growing() -> None:
    """A rule that always asks for twice as much: the run ends ``numerical_error`` (the margin cap of
    the primal-dual method, or no progress after the raises) before ``max_iter``."""
    pb = _generated_thm2(0, (5, 5), 0.3)
    asked: list[float] = []

    def greedy(y: np.ndarray) -> float:
        asked.append(1e-4 * 2.0 ** len(asked))
        return asked[-1]

    res = solve_dual_scaling(pb, margin_rule=greedy)
    assert res.status == "numerical_error" and res.iterations < 200
    assert 1 <= res.info["margin_updates"] <= _MAX_MARGIN_UPDATES + 1


def test_rejects_logdet_objectives() -> None:
    pb = LMIProblem(np.zeros(1), [LMIBlock.dense(np.eye(2), {0: np.eye(2)})], logdet_blocks=(0,))
    with pytest.raises(ValueError, match="log-det"):
        solve_dual_scaling(pb)
