"""Tests of agents.mpc: the tracking MPC respects |u| <= u_max and reaches references."""

from __future__ import annotations

import numpy as np
import pytest

from agents.mpc import MPCSolveError, TrackingMPC, sample_initial_states
from gym_nntrack import pendulum


@pytest.fixture(scope="module")
def mpc() -> TrackingMPC:
    return TrackingMPC(pendulum())


def test_constraint_and_references_reached(mpc: TrackingMPC) -> None:
    rng = np.random.default_rng(3)
    r = rng.uniform(-0.4, 0.4, size=(6, 1))
    x0 = sample_initial_states(rng, 6, 2) + r @ mpc.M.T
    ro = mpc.rollout(x0, r, 250, progress=False)
    assert ro.n_failed == 0
    assert np.all(np.abs(ro.u) <= mpc.u_max + 1e-9)
    # the constraint is active somewhere (otherwise the test says nothing about it)
    assert np.max(np.abs(ro.u)) > 0.99 * mpc.u_max
    x_star = r @ mpc.M.T
    np.testing.assert_allclose(ro.x[-1], x_star, atol=1e-3)
    np.testing.assert_allclose(ro.u[-1], r @ mpc.M_u.T, atol=1e-3)


def test_unconstrained_region_equals_lqr(mpc: TrackingMPC) -> None:
    r = np.array([0.1])
    x = mpc.M @ r + np.array([0.01, -0.02])
    u = mpc.solve(x, r)
    xs, us = mpc.steady_state(r)
    np.testing.assert_allclose(u, us - mpc.K @ (x - xs), atol=1e-5)


def test_bad_input_and_failed_solve_reported(mpc: TrackingMPC) -> None:
    with pytest.raises(ValueError, match="shape"):
        mpc.solve(np.zeros(3), [0.0])
    with pytest.raises(ValueError, match="NaN"):
        mpc.solve([np.nan, 0.0], [0.0])
    with pytest.raises(ValueError, match="horizon"):
        TrackingMPC(pendulum(), horizon=0)
    # a state so large that Clarabel's default iteration limit may or may not suffice: either it
    # is solved (and feasible, |u| <= u_max) or the failure is reported, never a silent value
    tiny = TrackingMPC(pendulum(), horizon=5)
    try:
        u = tiny.solve([1e6, 1e6], [0.0])
    except MPCSolveError:
        return
    assert np.all(np.abs(u) <= tiny.u_max + 1e-9)


def test_rollout_records_failure(mpc: TrackingMPC, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    real = mpc._solve

    def flaky(x, r):  # noqa: ANN001, ANN202
        calls["n"] += 1
        if calls["n"] == 3:
            return np.full(1, np.nan), "infeasible"
        return real(x, r)

    monkeypatch.setattr(mpc, "_solve", flaky)
    ro = mpc.rollout(np.zeros((1, 2)), [0.0], 5, progress=False)
    assert ro.n_failed == 3  # the failed solve and the two steps not run after it
    assert list(ro.status[:, 0]) == ["optimal", "optimal", "infeasible", "not_run", "not_run"]
    assert np.all(np.isnan(ro.u[2:]))
    with pytest.raises(MPCSolveError, match="infeasible"):
        monkeypatch.setattr(mpc, "_solve", lambda x, r: (np.full(1, np.nan), "infeasible"))
        mpc.solve([0.0, 0.0], [0.0])


def test_direct_clarabel_path_equals_cvxpy(mpc: TrackingMPC) -> None:
    """The once-extracted QP data (affine in x0, r) solves the same problem as cvxpy."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        x, r = rng.uniform(-0.8, 0.8, size=2), rng.uniform(-0.5, 0.5, size=1)
        u_cvx, status = mpc.solve_cvxpy(x, r)
        assert status == "optimal"
        np.testing.assert_allclose(mpc.solve(x, r), u_cvx, atol=1e-7)
