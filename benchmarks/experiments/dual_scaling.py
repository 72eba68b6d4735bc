"""Experiment (issue 12, session 8): the dual-scaling interior-point method (Benson, Ye and Zhang
2000; the method of DSDP) on the factored data of :mod:`gym_nntrack.sdp`. Not part of the package
and not used by certify: measured slower than :func:`~gym_nntrack.sdp.primal_dual.solve_primal_dual`
on the paper's LMIs (docs/design.md section 6, benchmarks/results_scaling.md session 8; run by
``bench_scaling_generated.py --dual-scaling``). In the package with its tests at commit ab9d8d7.

The problem ``min c'y`` s.t. ``S(y) = F(y) >= 0`` is solved from ``S`` alone: no primal iterate,
no eigendecomposition of a primal matrix. Each iteration factors ``S`` (one Cholesky per block),
forms the Schur matrix ``M_ij = tr(S^-1 F_i S^-1 F_j)`` and ``A(S^-1)_i = tr(S^-1 F_i)`` with the
primal-dual method's kernels (:class:`~gym_nntrack.sdp.primal_dual._PDData`: the same
``U' W U`` products with ``W = S^-1`` instead of the NT scaling), and solves ``M dy_c = c``,
``M dy_s = A(S^-1)`` with one Cholesky of ``M``. The Newton step of the barrier
``c'y / mu - log det S`` is ``dy(mu) = dy_s - dy_c / mu``, and

    X(mu) = mu S^-1 (S - dS(mu)) S^-1,  dS(mu) = A*(dy(mu))

satisfies ``A(X) = c`` by construction; it is positive semidefinite iff ``S - dS(mu)`` is (one
Cholesky per block), and then ``-<F_0, X(mu)> = c'y - mu (nu - A(S^-1)'dy(mu))`` is a lower
bound ``lb`` on the optimum (weak duality). The barrier parameter follows DSDP:
``mu = (c'y - lb) / rho`` with ``rho = rho_factor * nu``; the step minimises the potential
``rho log(c'y - lb) - log det S`` (or the barrier while no bound is known) along ``dy``, exactly,
from all eigenvalues of ``L^-1 dS L^-T``.

Infeasible start (DSDP's): ``S = F(y) + r I`` with the extra variable ``r >= 0`` penalised by
``gamma = penalty * max|c|`` in the objective; ``r`` is dropped as soon as ``F(y) > 0`` (checked by
Cholesky), after which every iterate is strictly feasible. ``gamma`` grows 100-fold when the
penalised problem converges with ``r > 0``; at ``1e12 max|c|`` the run ends
``"infeasible_inaccurate"``: a hint, never a proof (no dual ray is returned).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike

from gym_nntrack import limits
from gym_nntrack.sdp._threads import blas_limited
from gym_nntrack.sdp.primal_dual import _MAX_MARGIN_UPDATES, _PDData, _raise_margin
from gym_nntrack.sdp.problem import FloatArray, LMIProblem, SDPResult

Blocks = list[FloatArray]

#: the line search stops short of the cone boundary by this fraction
_STEP = 0.95
#: the step along ``dy`` is at most this multiple of the Newton step (measured on the seeded
#: generated instances of tests/test_sdp.py (commit ab9d8d7): exact line searches up to 2x the Newton
#: step zig-zag and 2 of 8 runs stall; capped at 1, all 8 converge)
_MAX_ALPHA = 1.0
#: the barrier parameter shrinks by this factor while no bound is known and the iterate is centred
_MU_SHRINK = 0.3
#: iterations without halving the relative gap after which the run gives up
_STALL_WINDOW = 30
#: relative gap below which ``margin_rule`` is evaluated (as in the primal-dual method)
_MARGIN_RULE_GAP = 1e-5
_MARGIN_RULE_FACTOR = 1.5
#: the largest infeasibility penalty, relative to ``max|c|``
_MAX_PENALTY = 1e12


# ------------------------------------------------------------------- block helpers
def _chol(S: FloatArray) -> FloatArray | None:
    """Cholesky factor (lower) of a matrix or a stack, the square root of a positive vector; None
    unless numerically positive definite."""
    if S.ndim == 1:
        return np.sqrt(S) if np.all(S > 0) and np.all(np.isfinite(S)) else None
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    return L if np.all(np.isfinite(L)) else None


def _all_chol(Ss: Blocks) -> list[FloatArray] | None:
    """:func:`_chol` of every block, or None if one is not positive definite."""
    out = []
    for S in Ss:
        L = _chol(S)
        if L is None:
            return None
        out.append(L)
    return out


def _inverse(L: FloatArray) -> FloatArray:
    """``S^-1`` from the factor of :func:`_chol`."""
    if L.ndim == 1:
        return 1.0 / (L * L)
    if L.ndim == 2:
        Li = sla.solve_triangular(L, np.eye(L.shape[0]), lower=True, check_finite=False)
    else:
        Li = np.linalg.inv(L)
    out = np.swapaxes(Li, -1, -2) @ Li
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def _identity_like(S: FloatArray) -> FloatArray:
    """The identity of a block's shape (ones for the sign constraints)."""
    if S.ndim == 1:
        return np.ones_like(S)
    return np.broadcast_to(np.eye(S.shape[-1]), S.shape).copy()


def _scaled_eigenvalues(Ls: list[FloatArray], dS: Blocks) -> FloatArray:
    """All eigenvalues ``lam`` of ``L^-1 dS L^-T`` over the blocks (``S = L L'``):
    ``S + a dS > 0`` iff ``1 + a lam > 0``, and ``log det(S + a dS) = log det S + sum log(1 + a lam)``."""
    out = []
    for L, d in zip(Ls, dS, strict=True):
        if L.ndim == 1:
            out.append(d / (L * L))
            continue
        if L.ndim == 2:
            T = sla.solve_triangular(L, d, lower=True, check_finite=False)
            E = sla.solve_triangular(L, T.T, lower=True, check_finite=False)
        else:
            Li = np.linalg.inv(L)
            E = Li @ d @ np.swapaxes(Li, -1, -2)
        out.append(np.linalg.eigvalsh(0.5 * (E + np.swapaxes(E, -1, -2))).ravel())
    return np.concatenate(out)


def _line_search(slope: float, lam: FloatArray, gap: float, rho: float) -> float:
    """Minimiser over ``0 <= a <= min(_MAX_ALPHA, _STEP a_max)`` of the potential
    ``rho log(gap + a slope) - sum log(1 + a lam)`` (``gap`` finite) or of the barrier
    ``a slope - sum log(1 + a lam)`` (``gap = inf``; ``slope`` is then ``c'dy / mu``), by bisection
    on the derivative (both are unimodal on the interval: convex, resp. a concave plus a convex
    term whose derivative changes sign once there)."""
    amax = float(-1.0 / lam.min()) if lam.size and lam.min() < 0 else np.inf
    if np.isfinite(gap):
        dphi = lambda a: rho * slope / max(gap + a * slope, 1e-300) - float(np.sum(lam / (1.0 + a * lam)))  # noqa: E731
    else:
        dphi = lambda a: slope - float(np.sum(lam / (1.0 + a * lam)))  # noqa: E731
    if dphi(0.0) >= 0:
        return 0.0
    lo, hi = 0.0, min(_STEP * amax, _MAX_ALPHA)
    if dphi(hi) < 0:
        return hi
    while hi - lo > 1e-3 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if dphi(mid) < 0 else (lo, mid)
    return lo


def _smallest_psd_mu(base: Blocks, Q: Blocks, mu: float) -> float | None:
    """The smallest ``mu`` on a factor-2 grid with ``base + Q / mu >= 0`` (Cholesky per block),
    searched down from ``mu`` or, when ``mu`` fails, up (factor 4, at most 12 times); None if none
    passes. (The passing ``1 / mu`` form an interval: the condition is an LMI in ``1 / mu``.)"""

    def ok(m: float) -> bool:
        return _all_chol([b + q / m for b, q in zip(base, Q, strict=True)]) is not None

    if not ok(mu):
        for _ in range(12):
            mu *= 4.0
            if ok(mu):
                break
        else:
            return None
    for _ in range(12):
        if not ok(0.5 * mu):
            break
        mu *= 0.5
    return mu


class _Phase:
    """The blocks ``S(x) = F(y)`` (``x = y``), or, with the infeasibility variable ``x = [y; r]``,
    ``F(y) + r I`` and the scalar block ``r >= 0`` (last)."""

    def __init__(self, D: _PDData, with_r: bool) -> None:
        self.D = D
        self.with_r = with_r
        self.F0 = self.constant()

    def constant(self) -> Blocks:
        """``S(0)`` (re-read after a margin raise)."""
        return self._with(self.D.astar(np.zeros(self.D.n), True), 0.0)

    def _with(self, F: Blocks, r: float) -> Blocks:
        if not self.with_r:
            return F
        return [*(f + r * _identity_like(f) for f in F), np.array([r])]

    def y(self, x: FloatArray) -> FloatArray:
        return x[:-1] if self.with_r else x

    def slack(self, x: FloatArray) -> Blocks:
        """``S(x)``."""
        return self._with(self.D.astar(self.y(x), True), float(x[-1]) if self.with_r else 0.0)

    def lin(self, dx: FloatArray) -> Blocks:
        """The linear part ``A*(dx)``."""
        return self._with(self.D.astar(self.y(dx), False), float(dx[-1]) if self.with_r else 0.0)

    def schur_grad(self, Sinv: Blocks) -> tuple[FloatArray, FloatArray]:
        """``M_ij = tr(S^-1 F_i S^-1 F_j)`` and ``A(S^-1)``; the coefficient of ``r`` is ``I`` in
        every block of ``F`` and 1 in its own: ``M_ir = tr(S^-2 F_i)``, ``M_rr = tr S^-2 + r^-2``."""
        D = self.D
        if not self.with_r:
            return D.schur(Sinv), D.a_op(Sinv)
        main, r_inv = Sinv[:-1], float(Sinv[-1][0])
        n = D.n + 1
        M = np.empty((n, n))
        M[:-1, :-1] = D.schur(main)
        M[:-1, -1] = M[-1, :-1] = D.a_op([s * s if s.ndim == 1 else s @ s for s in main])
        M[-1, -1] = sum(float(np.sum(s * s)) for s in main) + r_inv * r_inv
        tr = sum(
            float(np.sum(s)) if s.ndim == 1 else float(np.trace(s, axis1=-2, axis2=-1).sum()) for s in main
        )
        return M, np.append(D.a_op(main), tr + r_inv)


def _cholesky_solver(M: FloatArray) -> Callable[[FloatArray], FloatArray]:
    """``v -> M^-1 v`` by a Jacobi-scaled Cholesky factor (as the primal-dual method's)."""
    dg = np.sqrt(np.maximum(np.diag(M), 1e-300))
    cf = sla.cho_factor(M / dg[:, None] / dg[None, :] + 1e-14 * np.eye(M.shape[0]), check_finite=False)
    return lambda v: sla.cho_solve(cf, v / dg, check_finite=False) / dg


class _Run:
    """The state of one :func:`solve_dual_scaling` run."""

    def __init__(
        self, problem: LMIProblem, multiplier_penalty: float, rho_factor: float, penalty: float
    ) -> None:
        self.D = D = _PDData(problem)
        c = problem.c.copy()
        self.cmax = float(np.max(np.abs(c), initial=0.0))
        self.free = problem.nonneg[c[problem.nonneg] == 0]
        c[self.free] = float(multiplier_penalty) * self.cmax
        self.c = c
        self.rho = rho_factor * D.nu
        self.gamma = penalty * max(1.0, self.cmax)
        self.lb, self.mu, self.delta = -np.inf, np.inf, np.inf
        self.best, self.since = np.inf, 0
        self.info: dict[str, Any] = {
            "nu": D.nu,
            "method": "dual-scaling",
            "multiplier_penalty": multiplier_penalty,
        }
        self.history: list[tuple[float, ...]] = []
        self.info["history"] = self.history
        self.ph = _Phase(D, False)
        self.x = np.zeros(D.n)
        self.b = c

    def start(self, y0: FloatArray | None) -> None:
        """From ``y0`` when ``F(y0) > 0``, else from ``y = 0`` with ``r`` making ``S`` positive definite."""
        if y0 is not None and _all_chol(self.D.astar(y0, True)) is not None:
            self.x = y0.copy()
            return
        lo = min(
            float(np.min(f)) if f.ndim == 1 else float(np.min(np.linalg.eigvalsh(f)))
            for f in self.ph.F0
            if f.size
        )
        if lo <= 0:
            self.with_r(np.zeros(self.D.n), 1.0 - 2.0 * lo)

    def with_r(self, y: FloatArray, r: float) -> None:
        self.ph = _Phase(self.D, True)
        self.x = np.append(y, r)
        self.b = np.append(self.c, self.gamma)

    def drop_r(self, it: int) -> None:
        """Leave the infeasible start once ``F(y) > 0``; ``lb`` stays a lower bound (the penalised
        optimum is at most the original one) and ``mu`` is chosen afresh."""
        y = self.x[:-1]
        if _all_chol(self.D.astar(y, True)) is not None:
            self.ph, self.x, self.b, self.mu = _Phase(self.D, False), y, self.c, np.inf
            self.info.setdefault("feasible_at", it)

    def raise_penalty(self, it: int) -> str | None:
        """The penalised problem converged with ``r > 0``: a larger ``gamma`` (``lb`` stays valid:
        the objective only grew), or the end of the run."""
        if self.gamma >= _MAX_PENALTY * max(1.0, self.cmax):
            self.info["error"] = (
                f"iteration {it}: converged with r = {self.x[-1]:.3g} > 0 at the largest penalty"
            )
            return "infeasible_inaccurate"
        self.gamma *= 100.0
        self.b = np.append(self.c, self.gamma)
        self.info["penalty_raises"] = self.info.get("penalty_raises", 0) + 1
        return None

    def raise_margin(self, rule: Callable[[FloatArray], float], k: int) -> bool:
        """:func:`solve_primal_dual`'s ``margin_rule`` on the main block (``k``); True when raised.
        ``lb`` stays a lower bound (the feasible set shrank); if ``F(y)`` is no longer positive
        definite, ``r`` takes up the raise."""
        need = float(rule(self.x))
        margin = float(self.info["margin"])
        if need <= margin:
            return False
        new = _MARGIN_RULE_FACTOR * need
        _raise_margin(self.D, k, margin, new, self.info)
        if _all_chol(self.D.astar(self.x, True)) is None:
            self.with_r(self.x, new - margin)
        else:
            self.ph.F0 = self.ph.constant()
        self.best, self.since = np.inf, 0
        return True

    def bound(self, S: Blocks, g: FloatArray, dxs: FloatArray, dxb: FloatArray, pobj: float) -> float:
        """Update ``lb`` from the smallest ``mu`` (grid) with ``X(mu) >= 0``; that ``mu`` (0: none)."""
        Ps, Qb = self.ph.lin(dxs), self.ph.lin(dxb)
        base = [s - p for s, p in zip(S, Ps, strict=True)]  # S - dS(mu) = base + Qb / mu
        start = (
            min(self.mu, (pobj - self.lb) / self.rho) if np.isfinite(self.lb) and pobj > self.lb else self.mu
        )
        found = _smallest_psd_mu(base, Qb, start)
        if found is None:
            return 0.0
        nu = self.D.nu + (1 if self.ph.with_r else 0)
        # -<F0, X> = b'x - <S, X>,  <S, X(mu)> = mu tr(S^-1 (S - dS)) = mu (nu - g'dx(mu))
        self.lb = max(self.lb, pobj - found * (nu - float(g @ (dxs - dxb / found))))
        return found

    def set_mu(self, g: FloatArray, dxs: FloatArray, dxb: FloatArray, pobj: float) -> None:
        """DSDP's ``mu = (b'x - lb) / rho`` (never increased); before the first bound, the ``mu``
        closest to centrality (``argmin |dx(mu)|_M``), shrunk by :data:`_MU_SHRINK` whenever the
        last iterate was centred (Newton decrement below 1)."""
        if not np.isfinite(self.mu):
            gb, bb = float(g @ dxb), float(self.b @ dxb)
            self.mu = bb / gb if gb > 0 and bb > 0 else max(1.0, abs(pobj)) / self.rho
        if np.isfinite(self.lb) and pobj > self.lb:
            self.mu = min(self.mu, (pobj - self.lb) / self.rho)
        elif self.delta < 1.0:
            self.mu *= _MU_SHRINK

    def iterate(self, S: Blocks, L: list[FloatArray], pobj: float) -> None:
        """One dual-scaling step; raises ``LinAlgError`` when the Schur matrix is not positive definite."""
        Sinv = [_inverse(f) for f in L]
        M, g = self.ph.schur_grad(Sinv)
        solve = _cholesky_solver(M)
        dxb, dxs = solve(self.b), solve(g)
        if not np.isfinite(self.mu):
            self.set_mu(g, dxs, dxb, pobj)
        found = self.bound(S, g, dxs, dxb, pobj)
        self.set_mu(g, dxs, dxb, pobj)
        dx = dxs - dxb / self.mu
        lam = _scaled_eigenvalues(L, self.ph.lin(dx))
        slope = float(self.b @ dx)
        if np.isfinite(self.lb) and pobj > self.lb:
            alpha = _line_search(slope, lam, pobj - self.lb, self.rho)
        else:
            alpha = _line_search(slope / self.mu, lam, np.inf, 0.0)
        self.delta = float(np.sqrt(max(float(dx @ (M @ dx)), 0.0)))
        self.history.append((pobj, self.lb, self.mu, alpha, self.delta, found))
        self.x = self.x + alpha * dx

    def stalled(self, relgap: float) -> bool:
        """True once the relative gap was not halved in :data:`_STALL_WINDOW` iterations."""
        if relgap <= 0.5 * self.best:
            self.best, self.since = relgap, 0
            return False
        self.since += 1
        return self.since >= _STALL_WINDOW


@blas_limited
def solve_dual_scaling(
    problem: LMIProblem,
    tol_gap_rel: float = 1e-6,
    max_iter: int = 200,
    multiplier_penalty: float = 1e-8,
    margin_rule: Callable[[FloatArray], float] | None = None,
    rho_factor: float = 3.0,
    penalty: float = 1e4,
    y0: ArrayLike | None = None,
) -> SDPResult:
    """Dual-scaling interior-point method (module docstring; experimental, not used by certify).

    Parameters
    ----------
    problem : LMIProblem
        Without log-det objectives.
    tol_gap_rel : float
        ``"optimal"`` once ``r`` is dropped and ``(c'y - lb) / (1 + |c'y| + |lb|) <= tol_gap_rel``.
    max_iter : int
    multiplier_penalty, margin_rule
        As :func:`~gym_nntrack.sdp.primal_dual.solve_primal_dual`'s (``margin_rule``: block 0 is the
        main LMI, ``F0 = -eps I``).
    rho_factor : float
        ``rho = rho_factor * nu`` (DSDP: 3-5 times the barrier dimension ``nu``).
    penalty : float
        Initial weight of ``r`` relative to ``max|c|``.
    y0 : array, optional
        A starting point; used when ``F(y0) > 0``.

    Returns
    -------
    SDPResult
        ``"optimal"``, ``"infeasible_inaccurate"`` (a hint only), ``"numerical_error"``,
        ``"max_iterations"`` or ``"max_time"``; ``info["lower_bound"]``, ``info["history"]``
        (``(c'y, lb, mu, step, Newton decrement, mu of the bound)`` per iteration). ``y`` is never
        certified here: the caller verifies it, as for every backend.
    """
    if problem.logdet_blocks:
        raise ValueError("the dual-scaling method does not handle log-det objectives")
    t_start = time.perf_counter()
    run = _Run(problem, multiplier_penalty, rho_factor, penalty)
    run.start(None if y0 is None else np.asarray(y0, dtype=np.float64))
    k_margin = -1
    if margin_rule is not None:
        if 0 not in run.D.factored:
            raise ValueError("margin_rule: block 0 of the problem must be a factored (main LMI) block")
        k_margin = run.D.factored.index(0)
        run.info.update(margin=float(problem.meta.get("eps", 0.0)), margin_updates=0)
    status, it = "max_iterations", 0
    for it in range(1, max_iter + 1):
        status = _one_iteration(run, it, tol_gap_rel, margin_rule, k_margin)
        if status:
            break
        status = "max_iterations"
    y = run.ph.y(run.x)
    run.info["lower_bound"] = run.lb
    run.info["penalty_term"] = float(run.c[run.free] @ y[run.free])
    return SDPResult(
        y, status, it, time.perf_counter() - t_start, 0.0, problem.objective(y), "dual-scaling", run.info
    )


def _one_iteration(
    run: _Run, it: int, tol: float, margin_rule: Callable[[FloatArray], float] | None, k_margin: int
) -> str:
    """One iteration of :func:`solve_dual_scaling`: the final status, or ``""`` to continue."""
    if limits.expired():
        return "max_time"
    if run.ph.with_r:
        run.drop_r(it)
    L = _all_chol(run.ph.slack(run.x))
    if L is None:
        run.info["error"] = f"iteration {it}: S is not positive definite"
        return "numerical_error"
    pobj = float(run.b @ run.x)
    lb = run.lb
    relgap = (pobj - lb) / (1.0 + abs(pobj) + abs(lb)) if np.isfinite(lb) else np.inf
    if relgap <= tol and run.ph.with_r:
        return run.raise_penalty(it) or ""
    margin_due = margin_rule is not None and not run.ph.with_r and relgap <= _MARGIN_RULE_GAP
    if margin_due and run.raise_margin(margin_rule, k_margin):  # type: ignore[arg-type]
        if run.info["margin_updates"] > _MAX_MARGIN_UPDATES:
            raises = run.info["margin_updates"]
            run.info["error"] = f"iteration {it}: the margin grew with the multipliers {raises} times"
            return "numerical_error"
        return ""
    if relgap <= tol:
        return "optimal"
    try:
        run.iterate(run.ph.slack(run.x), L, pobj)
    except (np.linalg.LinAlgError, ValueError) as exc:
        run.info["error"] = f"iteration {it}: {exc}"
        return "numerical_error"
    if run.stalled(relgap):
        run.info["error"] = f"iteration {it}: no progress in {_STALL_WINDOW} iterations"
        return "numerical_error"
    return ""
