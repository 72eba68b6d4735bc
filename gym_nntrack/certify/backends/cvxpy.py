"""The ``"cvxpy"`` backend: the SDP of Thm 1/2/3 as a cvxpy problem, compiled once (DPP).

The sectors, ``d^2``, the margin and the objective weights are :class:`cvxpy.Parameter` s, so
a search over ``d`` re-solves the compiled problem without rebuilding it. The matrices are the
ones of :class:`gym_nntrack.certify.lmi.LMIStructure` (docs/design.md section 3); the result is
an :class:`~gym_nntrack.certify.lmi.LMISolution`, checked by the same independent verification
as every backend's.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from gym_nntrack.certify.backends.base import Backend
from gym_nntrack.certify.backends.clarabel import clarabel_options
from gym_nntrack.certify.lmi import (
    DEFAULT_EPS,
    OBJECTIVES,
    Congruence,
    FloatArray,
    LMISolution,
    LMIStructure,
    assemble_main_lmi,
)
from gym_nntrack.certify.sectors import Sectors

__all__ = ["CvxpyProblem"]


class CvxpyProblem:
    """The SDP of Thm 1/2/3 for one network and loop, compiled once and re-solved.

    Every objective is a weighted trace ``trace(W_P P) + trace(W_Q Q)`` with the weights as
    parameters, so one compiled problem serves them all:

    * ``"trace"``: ``W_P = I``, ``W_Q = q_weight I`` -- the paper's ``min trace P``
      (``+ trace Q`` for Thm 3 with ``q_weight = 1``);
    * ``"logdet"``: maximum volume of the certified ellipsoid, i.e. ``min log det P``
      (``log det blkdiag(P, Q)`` for Thm 3). That objective is concave, so it is minimised by
      majorisation-minimisation: each step minimises its linearisation
      ``trace(P_k^-1 P)`` (``W_P = P_k^-1``), which never increases ``log det P``;
    * ``"range"`` (Thm 3): ``W_Q = I``, ``W_P = p_weight I`` -- favour the reference range
      over the ellipse (docs/design.md section 5: ``trace P + trace Q`` is dominated by ``P``).

    Thm 1 is a feasibility problem normalised by ``P >= I``; its objective is ``trace P``.

    Parameters
    ----------
    structure : LMIStructure

    Notes
    -----
    The local problems are solved in the scaled variables ``c (P, Q, Lambda)`` with
    ``c = min(d)^2`` (the main LMI is homogeneous; the region rows take ``d^2 / c``), so the
    margin ``eps`` acts relative to that scale: in the returned, unscaled matrices the main LMI
    holds with ``<= -(eps / c) I``.

    Parameters (changed without recompiling, cvxpy DPP): ``ab = alpha * beta`` and
    ``apb = alpha + beta`` per neuron, ``d2 = d^2`` per first-layer neuron, ``eps`` (the margin:
    main LMI ``<= -eps I``, ``P >= eps I``), ``W_P``, ``W_Q``, ``q_min`` (``Q >= q_min I``).
    """

    def __init__(self, structure: LMIStructure) -> None:
        import cvxpy as cp

        s = structure
        self.structure = s
        t0 = time.perf_counter()
        self.P = cp.Variable((s.n_xt, s.n_xt), symmetric=True, name="P")
        self.lam = cp.Variable(s.n, nonneg=True, name="lam")
        self.ab = cp.Parameter(s.n, name="alpha_beta")
        self.apb = cp.Parameter(s.n, name="alpha_plus_beta")
        self.eps = cp.Parameter(nonneg=True, name="eps", value=DEFAULT_EPS)
        self.W_P = cp.Parameter((s.n_xt, s.n_xt), name="W_P", value=np.eye(s.n_xt))
        P = self.P
        N = s.size
        F = assemble_main_lmi(s.main, P, self._multiplier, _scale_rows)
        self._F = F
        self._main_con = F << -self.eps * np.eye(N)
        cons = [self._main_con]
        self.C_P = cp.Parameter((s.n_xt, s.n_xt), name="C_P", value=np.eye(s.n_xt))
        self.C_Q = None
        self.Q = None
        self.W_Q = None
        self.q_min = None
        self.d2 = None
        if s.theorem == "global":
            cons.append(P >> np.eye(s.n_xt))
            obj = cp.sum(cp.multiply(self.W_P, P))
            capped = cp.sum(cp.multiply(self.C_P, P))
        else:
            cons.append(P >> self.eps * np.eye(s.n_xt))
            assert s.H is not None
            self.d2 = cp.Parameter(s.n1, pos=True, name="d_squared")
            obj = cp.sum(cp.multiply(self.W_P, P))
            capped = cp.sum(cp.multiply(self.C_P, P))
            region = s.region
            assert region is not None
            values = {"P": P}
            if "Q" in dict(region.variables):
                self.Q = cp.Variable((s.n_r, s.n_r), symmetric=True, name="Q")
                self.W_Q = cp.Parameter((s.n_r, s.n_r), name="W_Q", value=np.eye(s.n_r))
                self.q_min = cp.Parameter(nonneg=True, name="q_min", value=DEFAULT_EPS)
                cons.append(self.Q >> self.q_min * np.eye(s.n_r))
                values["Q"] = self.Q
                obj = obj + cp.sum(cp.multiply(self.W_Q, self.Q))
                self.C_Q = cp.Parameter((s.n_r, s.n_r), name="C_Q", value=np.eye(s.n_r))
                capped = capped + cp.sum(cp.multiply(self.C_Q, self.Q))
            Z = region.z_matrix(values, cp.bmat)
            for j in range(s.n1):
                h = region.H[j : j + 1]
                cons.append(cp.bmat([[cp.reshape(self.d2[j], (1, 1), order="C"), h], [h.T, Z]]) >> 0)
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self._capped = capped
        self._recentre_problem: Any = None
        self.build_time_s = time.perf_counter() - t0
        self.n_solves = 0
        self._scale = 1.0

    def _multiplier(self, t: Congruence) -> Any:
        """``t.coef * mono * lambda`` of a multiplier congruence, ``mono`` as a parameter."""
        import cvxpy as cp

        params = {"alpha+beta": self.apb, "alpha*beta": self.ab}
        c = self.lam if t.monomial == "1" else cp.multiply(params[t.monomial], self.lam)
        return c if t.coef == 1.0 else t.coef * c

    def _solve_raw(
        self, solver: str, options: dict[str, Any], problem: Any = None
    ) -> tuple[str, dict[str, Any]]:
        import cvxpy as cp

        prob = self.problem if problem is None else problem

        t0 = time.perf_counter()
        info: dict[str, Any] = {}
        try:
            with warnings.catch_warnings():  # inaccuracy is reported by the status, not a warning
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                # warm_start=False: cvxpy would otherwise update the previous Clarabel object in
                # place, which made results depend on the solve history
                prob.solve(solver=solver, **{"warm_start": False, **options})
            status = str(prob.status)
        except cp.error.SolverError as exc:
            status = "solver_error"
            info["error"] = str(exc)
        self.n_solves += 1
        stats = prob.solver_stats if status != "solver_error" else None
        info.update(
            status=status,
            solve_time_s=float(stats.solve_time) if stats and stats.solve_time is not None else 0.0,
            iterations=int(stats.num_iters) if stats and stats.num_iters is not None else 0,
            wall_time_s=time.perf_counter() - t0,
        )
        return status, info

    def _result(self, status: str, info: dict[str, Any]) -> LMISolution:
        ok = status in ("optimal", "optimal_inaccurate") and self.P.value is not None
        c = self._scale
        P = np.array(self.P.value) / c if ok else None
        Q = np.array(self.Q.value) / c if ok and self.Q is not None else None
        lam = np.array(self.lam.value) / c if ok else None
        value = float(self.problem.value) if ok and self.problem.value is not None else float("nan")
        return LMISolution(status, P, Q, lam, value, info)

    def solve(
        self,
        sectors: Sectors,
        d: ArrayLike | None = None,
        *,
        objective: str = "trace",
        eps: float = DEFAULT_EPS,
        q_weight: float = 1.0,
        p_weight: float = 1e-4,
        logdet_steps: int = 8,
        q_min: float | None = None,
        scale: bool = True,
        recenter: float | None = None,
        solver: str = "CLARABEL",
        **solver_options: Any,
    ) -> LMISolution:
        """Set the parameters and solve; never raises on solver failure (the status says it).

        For ``objective="logdet"`` up to ``logdet_steps`` majorisation steps are taken (stops
        when ``log det`` improves by less than 1e-4); the solver info sums their times and
        iterations and records ``mm_steps``. ``recenter`` (e.g. ``1e-3``): follow the solve by
        the re-centring step of :meth:`_recentred`. ``q_min`` (Thm 3) imposes ``Q >= q_min I``, i.e.
        the certified references within a ball of radius ``q_min^-1/2`` about ``r_nom``.
        """
        s = self.structure
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; use one of {', '.join(OBJECTIVES)}")
        if objective == "range" and s.theorem != "reference-set":
            raise ValueError("objective 'range' is for the reference-set theorem (Thm 3)")
        a, b = np.asarray(sectors.alpha, dtype=np.float64), np.asarray(sectors.beta, dtype=np.float64)
        if a.shape != (s.n,) or b.shape != (s.n,):
            raise ValueError(f"sectors must have {s.n} entries")
        self.ab.value = a * b
        self.apb.value = a + b
        self.eps.value = float(eps)
        self._scale = 1.0
        if self.d2 is not None:
            if d is None:
                raise ValueError("local theorems need d")
            dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
            # scaling (P, Q, Lam) = (P^, Q^, Lam^) / c with c = min(d)^2 keeps the variables
            # O(1) (P grows like 1/d^2); the region blocks become h P^-1 h' <= d^2 / c
            self._scale = float(np.min(dd) ** 2) if scale else 1.0
            self.d2.value = dd**2 / self._scale
        eye_p, eye_q = np.eye(s.n_xt), np.eye(s.n_r)
        if objective == "range":
            self.W_P.value = p_weight * eye_p
        else:
            self.W_P.value = eye_p
        if self.q_min is not None:
            self.q_min.value = float(eps if q_min is None else max(q_min * self._scale, eps))
        if self.W_Q is not None:
            self.W_Q.value = eye_q * (1.0 if objective in ("range", "logdet") else q_weight)
        status, info = self._solve_raw(solver, solver_options)
        info["name"] = solver
        info["scale"] = self._scale
        sol = self._result(status, info)
        if objective != "logdet" or s.theorem == "global" or status != "optimal":
            return self._recentred(sol, recenter, solver, solver_options)
        best = sol
        best_ld = _logdet(sol.P, sol.Q)
        steps = 1
        for _ in range(logdet_steps - 1):
            assert best.P is not None
            self.W_P.value = _sym_inv(best.P)
            if self.W_Q is not None and best.Q is not None:
                self.W_Q.value = _sym_inv(best.Q)
            status, step_info = self._solve_raw(solver, solver_options)
            steps += 1
            info["solve_time_s"] += step_info["solve_time_s"]
            info["iterations"] += step_info["iterations"]
            info["wall_time_s"] += step_info["wall_time_s"]
            if status != "optimal":
                break
            cand = self._result(status, dict(info))
            ld = _logdet(cand.P, cand.Q)
            improved = best_ld - ld
            if ld < best_ld:
                best, best_ld = cand, ld
            if improved < 1e-4:
                break
        best.solver = dict(info, status=best.status, mm_steps=steps)
        return self._recentred(best, recenter, solver, solver_options)

    def _recentred(
        self, sol: LMISolution, recenter: float | None, solver: str, options: dict[str, Any]
    ) -> LMISolution:
        """Re-centring: keep the objective within ``(1 + recenter)`` of the optimum and
        maximise an extra margin ``t`` of the main LMI (``<= -(eps + t) I``).

        The optimum of ``min trace P`` sits where the main LMI is tight, so the solver's
        ~1e-8 relative error can leave it slightly indefinite; the re-centred point gives up a
        fraction ``recenter`` of the objective for a margin far above that error.
        """
        if recenter is None or sol.status not in ("optimal", "optimal_inaccurate") or sol.P is None:
            return sol
        import cvxpy as cp

        if self._recentre_problem is None:  # compiled once, on first use
            N = self.structure.size
            self.t = cp.Variable(nonneg=True, name="t")
            self.cap = cp.Parameter(name="objective_cap", value=1.0)
            cons = [c for c in self.problem.constraints if c is not self._main_con]
            cons += [self._F << -(self.eps + self.t) * np.eye(N), self._capped <= self.cap, self.t <= 1e6]
            self._recentre_problem = cp.Problem(cp.Maximize(self.t), cons)
        c = self._scale
        value = float(np.sum(self.W_P.value * (sol.P * c)))
        self.C_P.value = np.array(self.W_P.value)
        if self.Q is not None and self.W_Q is not None and self.C_Q is not None and sol.Q is not None:
            value += float(np.sum(self.W_Q.value * (sol.Q * c)))
            self.C_Q.value = np.array(self.W_Q.value)
        self.cap.value = value * (1.0 + recenter) + 1e-12
        status, info = self._solve_raw(solver, options, self._recentre_problem)
        merged = dict(sol.solver)
        for k in ("solve_time_s", "iterations", "wall_time_s"):
            merged[k] = merged.get(k, 0) + info[k]
        merged.update(status=status, recentred=True, primary_status=sol.status, recenter=recenter)
        out = self._result(status, merged)
        if out.P is None:
            return sol
        return out


def _sym_inv(M: FloatArray) -> FloatArray:
    inv = np.linalg.inv(0.5 * (M + M.T))
    return 0.5 * (inv + inv.T)


def _logdet(P: FloatArray | None, Q: FloatArray | None) -> float:
    total = 0.0
    for M in (P, Q):
        if M is not None:
            sign, val = np.linalg.slogdet(M)
            total += val if sign > 0 else np.inf
    return float(total)


def _scale_rows(c: Any, R: FloatArray) -> Any:
    """``diag(c) R`` for a cvxpy vector expression ``c``."""
    import cvxpy as cp

    return cp.diag(c) @ R


def build(structure: LMIStructure) -> CvxpyProblem:
    """The cvxpy problem of ``structure`` (compiled on construction)."""
    return CvxpyProblem(structure)


BACKEND = Backend("cvxpy", "cvxpy+clarabel", build, clarabel_options)
