"""Reference-tracking MPC: the expert the paper's NN controller imitates (section 5).

The paper trains its NN by imitating "an MPC trained on the discretized and linearized
dynamics of the inverted pendulum with input constraint |u| <= 1". This module builds that
MPC for any :class:`gym_nntrack.Plant`: it steers ``x`` to ``x*(r) = M r`` and ``u`` to
``u*(r) = M_u r`` (the steady state of docs/design.md section 2, ``[x*; u*] = A_a^{-1} [0; r]``)
with the finite-horizon problem

    min  sum_{k<N} |x_k - x*|_Q^2 + |u_k - u*|_R^2 + |x_N - x*|_P^2
    s.t. x_{k+1} = A x_k + B u_k,  x_0 = x,  |u_k| <= u_max,

where ``P`` solves the DARE of ``(A, B, Q, R)`` (``control.dare``), so the MPC equals the
LQR wherever its constraint is inactive. The problem is built once with cvxpy
``Parameter`` s ``x0`` and ``r`` (DPP); its compiled QP data, affine in ``(x0, r)``, is
handed once to a Clarabel solver that every solve updates and re-solves (cvxpy's per-solve
overhead was several times the solve itself). A solve that Clarabel does not report as
``Solved`` raises :class:`MPCSolveError`; batch rollouts record it in a status array
instead of replacing the input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.model.loop import TrackingLoop
from gym_nntrack.model.plant import Plant, as_matrix

__all__ = ["TrackingMPC", "MPCSolveError", "MPCRollouts", "sample_initial_states"]

FloatArray = NDArray[np.float64]


class MPCSolveError(RuntimeError):
    """The MPC's QP was not solved to optimality (status other than ``optimal``)."""


@dataclass(frozen=True)
class MPCRollouts:
    """Closed-loop MPC trajectories (batched).

    Attributes
    ----------
    x : (steps + 1, batch, n_x) plant states
    u : (steps, batch, n_u) applied inputs (NaN where the solve failed)
    r : (batch, n_r) references (constant per trajectory)
    status : (steps, batch) array of str, the cvxpy status of every solve
    """

    x: FloatArray
    u: FloatArray
    r: FloatArray
    status: NDArray[np.str_]

    @property
    def ok(self) -> NDArray[np.bool_]:
        """(steps, batch) mask of solves that were optimal."""
        return self.status == "optimal"

    @property
    def n_failed(self) -> int:
        """Number of solves that failed."""
        return int(np.count_nonzero(~self.ok))


def sample_initial_states(
    rng: np.random.Generator, batch: int, n_x: int, low: float = -0.5, high: float = 0.5
) -> FloatArray:
    """``x0 ~ U(low, high)^{n_x}`` (the paper's training distribution ``U(-0.5, 0.5)``)."""
    return rng.uniform(low, high, size=(batch, n_x))


class TrackingMPC:
    """Reference-tracking MPC with DARE terminal cost, solved by Clarabel through cvxpy.

    Parameters
    ----------
    plant : Plant
    horizon : int
        Prediction horizon ``N`` (default 20 steps, 0.4 s for the pendulum).
    Q, R : arrays, optional
        Stage weights (default ``Q = diag(10, 1)`` for two states, else ``I``, and
        ``R = 0.1 I``). For the pendulum this default LQR gain, ``K = [5.84, 1.27]``, is close
        to the linearisation of the authors' released network (``[5.82, 1.43]``) and keeps the
        loop with integrator ``k_xi = 1`` stable (spectral radius 0.980); ``Q = I`` does not
        (1.0003): the integrator outruns the slow LQR loop.
    u_max : float
        Input bound ``|u| <= u_max`` (the paper: 1).

    Raises
    ------
    ValueError
        For a non-positive horizon or bound, wrongly shaped or indefinite weights.
    gym_nntrack.model.loop.SingularSteadyStateError
        When the plant has no offset-free steady state (``A_a`` singular).
    """

    def __init__(
        self,
        plant: Plant,
        horizon: int = 20,
        Q: ArrayLike | None = None,
        R: ArrayLike | None = None,
        u_max: float = 1.0,
    ) -> None:
        import control
        import cvxpy as cp

        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if not (np.isfinite(u_max) and u_max > 0):
            raise ValueError(f"u_max must be positive and finite, got {u_max!r}")
        n_x, n_u = plant.n_x, plant.n_r
        if Q is None:
            Qm = np.diag([10.0, 1.0]) if n_x == 2 else np.eye(n_x)
        else:
            Qm = as_matrix(Q, "Q")
        Rm = 0.1 * np.eye(n_u) if R is None else as_matrix(R, "R")
        if Qm.shape != (n_x, n_x) or Rm.shape != (n_u, n_u):
            raise ValueError(f"Q must be {n_x}x{n_x} and R {n_u}x{n_u}, got {Qm.shape} and {Rm.shape}")

        def min_eig(W: FloatArray) -> float:
            return float(np.min(np.linalg.eigvalsh((W + W.T) / 2)))

        if min_eig(Qm) < 0 or min_eig(Rm) <= 0:
            raise ValueError("Q must be positive semidefinite and R positive definite")
        self.plant = plant
        self.horizon = int(horizon)
        self.u_max = float(u_max)
        self.Q, self.R = Qm, Rm
        loop = TrackingLoop(plant, integrator=True)
        self.M: FloatArray = loop.M
        self.M_u: FloatArray = loop.M_u
        P, _, K = control.dare(plant.A, plant.B, Qm, Rm)
        self.P: FloatArray = np.asarray(P)
        #: LQR gain, ``u = u* - K (x - x*)`` (what the MPC does where |u| < u_max)
        self.K: FloatArray = np.asarray(K)

        self._x0 = cp.Parameter(n_x, name="x0")
        self._r = cp.Parameter(n_u, name="r")
        X = cp.Variable((self.horizon + 1, n_x), name="x")
        U = cp.Variable((self.horizon, n_u), name="u")
        xs = self.M @ self._r
        us = self.M_u @ self._r
        Lq, Lr, Lp = (np.linalg.cholesky(W + 1e-12 * np.eye(W.shape[0])).T for W in (Qm, Rm, self.P))
        N = self.horizon
        dX = X - cp.reshape(xs, (1, n_x), order="C")
        dU = U - cp.reshape(us, (1, n_u), order="C")
        cost = cp.sum_squares(dX[:N] @ Lq.T) + cp.sum_squares(dU @ Lr.T) + cp.sum_squares(Lp @ dX[N])
        cons = [
            X[0] == self._x0,
            X[1:] == X[:N] @ plant.A.T + U @ plant.B.T,
            cp.abs(U) <= self.u_max,
        ]
        self._U = U
        self._problem = cp.Problem(cp.Minimize(cost), cons)
        if not self._problem.is_dpp():  # pragma: no cover - construction above is DPP
            raise RuntimeError("MPC problem is not DPP; parameters would be re-canonicalised every solve")
        self._compile_direct()

    def _compile_direct(self) -> None:
        """Extract the QP ``min x'Px/2 + q(theta)'x s.t. A x + s = b(theta), s in K`` once.

        The problem is DPP with ``theta = (x0, r)`` entering only ``q`` and ``b``, affinely; the
        affine maps are read off cvxpy's own compiled data at ``theta = 0`` and the unit vectors
        (exact for affine maps, checked: ``P`` and ``A`` must not change), and a Clarabel solver
        is built once and re-solved with ``update(q=..., b=...)``. This skips cvxpy's per-solve
        parameter application and result unpacking, which cost several times the solve itself.
        """
        import clarabel
        import cvxpy as cp
        import scipy.sparse as sp

        n_th = self.plant.n_x + self.plant.n_r

        def data_at(theta: FloatArray) -> dict:
            self._x0.value = theta[: self.plant.n_x]
            self._r.value = theta[self.plant.n_x :]
            return self._problem.get_problem_data(cp.CLARABEL)[0]

        d0 = data_at(np.zeros(n_th))
        dims = d0["dims"]
        if dims.soc or dims.psd or dims.exp or dims.p3d or d0.get("lower_bounds") is not None:
            raise RuntimeError(f"unexpected cones in the MPC QP: {dims}")  # pragma: no cover
        qs, bs = [], []
        for i in range(n_th):
            di = data_at(np.eye(n_th)[i])
            if (di["P"] != d0["P"]).nnz or (di["A"] != d0["A"]).nnz:  # pragma: no cover
                raise RuntimeError("MPC parameters enter P or A; the direct Clarabel path needs q, b only")
            qs.append(di["c"] - d0["c"])
            bs.append(di["b"] - d0["b"])
        self._q0, self._Q = np.asarray(d0["c"], dtype=np.float64), np.array(qs).T
        self._b0, self._B = np.asarray(d0["b"], dtype=np.float64), np.array(bs).T
        col = d0[cp.settings.PARAM_PROB].var_id_to_col[self._U.id]
        # U is (N, n_u), stored column-major: U[0, j] is at col + j N
        self._u0_idx = col + self.horizon * np.arange(self.plant.n_r)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        cones = [clarabel.ZeroConeT(dims.zero), clarabel.NonnegativeConeT(dims.nonneg)]
        self._solver = clarabel.DefaultSolver(
            sp.triu(d0["P"]).tocsc(), self._q0, d0["A"].tocsc(), self._b0, cones, settings
        )
        self._solved_ok = clarabel.SolverStatus.Solved

    def __repr__(self) -> str:
        return f"TrackingMPC(N={self.horizon}, u_max={self.u_max})"

    def steady_state(self, r: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(x*(r), u*(r)) = (M r, M_u r)``."""
        r = np.atleast_1d(np.asarray(r, dtype=np.float64))
        return self.M @ r, self.M_u @ r

    def solve(self, x: ArrayLike, r: ArrayLike) -> FloatArray:
        """First input ``u_0`` of the optimal sequence for state ``x`` and reference ``r``.

        Raises
        ------
        ValueError
            For wrongly shaped or non-finite ``x`` or ``r``.
        MPCSolveError
            When Clarabel does not report ``Solved``.
        """
        u, status = self._solve(x, r)
        if status != "optimal":
            raise MPCSolveError(f"MPC solve failed with status {status!r} at x={x!r}, r={r!r}")
        return u

    def _solve(self, x: ArrayLike, r: ArrayLike) -> tuple[FloatArray, str]:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        r = np.atleast_1d(np.asarray(r, dtype=np.float64)).reshape(-1)
        if x.shape != (self.plant.n_x,) or r.shape != (self.plant.n_r,):
            raise ValueError(
                f"MPC needs x of shape ({self.plant.n_x},) and r of shape ({self.plant.n_r},), "
                f"got {x.shape} and {r.shape}"
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r))):
            raise ValueError("MPC state or reference contains NaN or inf")
        theta = np.concatenate([x, r])
        self._solver.update(q=self._q0 + self._Q @ theta, b=self._b0 + self._B @ theta)
        sol = self._solver.solve()
        if sol.status != self._solved_ok:
            return np.full(self.plant.n_r, np.nan), f"clarabel: {sol.status}"
        u = np.asarray(sol.x, dtype=np.float64)[self._u0_idx]
        return np.clip(u, -self.u_max, self.u_max), "optimal"

    def solve_cvxpy(self, x: ArrayLike, r: ArrayLike) -> tuple[FloatArray, str]:
        """The same problem solved through cvxpy (reference for the direct path; slower)."""
        import cvxpy as cp

        self._x0.value = np.asarray(x, dtype=np.float64).reshape(-1)
        self._r.value = np.atleast_1d(np.asarray(r, dtype=np.float64)).reshape(-1)
        try:
            self._problem.solve(solver=cp.CLARABEL)
        except cp.SolverError as exc:
            return np.full(self.plant.n_r, np.nan), f"solver_error: {exc}"
        status = str(self._problem.status)
        if status != "optimal" or self._U.value is None:
            return np.full(self.plant.n_r, np.nan), status
        return np.asarray(self._U.value[0], dtype=np.float64), status

    __call__ = solve

    def rollout(
        self,
        x0: ArrayLike,
        r: ArrayLike,
        steps: int,
        progress: bool = True,
    ) -> MPCRollouts:
        """Batched closed-loop MPC rollouts ``x+ = A x + B u_mpc(x, r)``.

        Parameters
        ----------
        x0 : (batch, n_x) initial states (see :func:`sample_initial_states`)
        r : (batch, n_r) or (n_r,) references, constant per trajectory
        steps : int
        progress : bool
            Show a tqdm bar over the ``batch * steps`` solves.

        Returns
        -------
        MPCRollouts
            A trajectory whose solve fails stops there: its remaining inputs and states are
            NaN and its status entries say ``"not_run"`` after the failing one.
        """
        from tqdm.auto import tqdm

        x0 = np.atleast_2d(np.asarray(x0, dtype=np.float64))
        batch, n_x = x0.shape
        if n_x != self.plant.n_x:
            raise ValueError(f"x0 must have last dimension {self.plant.n_x}, got {x0.shape}")
        rr = np.broadcast_to(np.atleast_1d(np.asarray(r, dtype=np.float64)), (batch, self.plant.n_r)).copy()
        xs = np.full((steps + 1, batch, n_x), np.nan)
        us = np.full((steps, batch, self.plant.n_r), np.nan)
        status = np.full((steps, batch), "not_run", dtype=object)
        xs[0] = x0
        A, B = self.plant.A, self.plant.B
        with tqdm(total=batch * steps, desc="MPC rollouts", disable=not progress, leave=False) as bar:
            for b in range(batch):
                x = x0[b]
                for k in range(steps):
                    u, st = self._solve(x, rr[b])
                    status[k, b] = st
                    if st != "optimal":
                        bar.update(steps - k)
                        break
                    us[k, b] = u
                    x = A @ x + B @ u
                    xs[k + 1, b] = x
                    bar.update(1)
        return MPCRollouts(xs, us, rr, status.astype(str))
