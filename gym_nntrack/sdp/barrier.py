"""The low-rank primal barrier method (``solve_lowrank(..., method="barrier")``, log-det objectives)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike

from gym_nntrack.sdp._threads import blas_limited
from gym_nntrack.sdp.factored import (
    _barrier_dimension,
    _block_derivative_data,
    _cholesky_logdet,
    _dense_groups,
    _Eval,
    _eval_block,
    _pair_traces,
)
from gym_nntrack.sdp.primal_dual import solve_primal_dual
from gym_nntrack.sdp.problem import FloatArray, LMIProblem, SDPResult


class _Barrier:
    """``f(x) = t * obj(x) - sum_k w_k log det S_k(x) - sum log(y_i - s)`` and its derivatives.

    ``x = y`` (phase 2) or ``x = [y; s]`` (phase 1, ``obj = -s``, ``S_k = F_k(y) - s I``),
    both with the ball barrier ``-log(R^2 - |y|^2)`` when ``radius`` is finite: the LMIs of
    the paper are homogeneous in ``(P, Lam)`` up to the margins, so without a bound the
    phase-1 barrier decreases without limit along a feasible ray, and multipliers of nearly
    linear neurons (``alpha ~ beta``) have barrier centres at huge values in phase 2.
    Small dense blocks (the region LMIs, ``P > 0``) are evaluated in batches.
    """

    def __init__(self, problem: LMIProblem, phase1: bool, radius: float = np.inf) -> None:
        self.pb = problem
        self.phase1 = phase1
        self.radius = radius
        self.n = n = problem.n_vars
        self.factored, self.groups = _dense_groups(problem)
        self.pairs = [
            (problem.blocks[k].var[:, None] * n + problem.blocks[k].var[None, :]).ravel()
            for k in self.factored
        ]

    def split(self, x: FloatArray) -> tuple[FloatArray, float | None]:
        return (x[:-1], float(x[-1])) if self.phase1 else (x, None)

    def evaluate(self, x: FloatArray) -> _Eval | None:
        y, s = self.split(x)
        nn = self.pb.nonneg
        if nn.size and np.any(y[nn] - (s or 0.0) <= 0):
            return None
        if float(y @ y) >= self.radius**2:
            return None
        fact = []
        for k in self.factored:
            e = _eval_block(self.pb.blocks[k], y, s)
            if e is None:
                return None
            fact.append(e)
        groups = []
        for gr in self.groups:
            S = gr.F0 + gr.A @ y[gr.act]
            if s is not None:
                S = S - s * np.eye(S.shape[1])
            group = _cholesky_logdet(S)
            if group is None:
                return None
            groups.append(group)
        return _Eval(fact, groups)

    def _weights(self, t: float, index: list[int]) -> FloatArray:
        ld = () if self.phase1 else self.pb.logdet_blocks
        return np.array([1.0 + (t if k in ld else 0.0) for k in index])

    def value(self, x: FloatArray, t: float, ev: _Eval) -> float:
        y, s = self.split(x)
        obj = -s if self.phase1 else float(self.pb.c @ y)
        f = t * obj
        wf = self._weights(t, self.factored)
        f -= float(sum(w * e.logdet for w, e in zip(wf, ev.fact, strict=True)))
        for gr, (_, ld) in zip(self.groups, ev.groups, strict=True):
            f -= float(self._weights(t, gr.index) @ ld)
        nn = self.pb.nonneg
        if nn.size:
            f -= float(np.sum(np.log(y[nn] - (s or 0.0))))
        if np.isfinite(self.radius):
            f -= float(np.log(self.radius**2 - y @ y))
        return f

    def derivatives(self, x: FloatArray, t: float, ev: _Eval) -> tuple[FloatArray, FloatArray]:
        y, s = self.split(x)
        n = self.n
        dim = n + (1 if self.phase1 else 0)
        g = np.zeros(dim)
        H = np.zeros((dim, dim))
        if self.phase1:
            g[-1] = -t
        else:
            g[:n] = t * self.pb.c
        wf = self._weights(t, self.factored)
        for w, k, e, pairs in zip(wf, self.factored, ev.fact, self.pairs, strict=True):
            b = self.pb.blocks[k]
            if b.var.size == 0 and not self.phase1:
                continue
            W, V, tr_inv, tr_inv2 = _block_derivative_data(b, e, self.phase1)
            if self.phase1:
                g[-1] += w * tr_inv
                H[-1, -1] += w * tr_inv2
            if b.var.size == 0:
                continue
            # gradient: -tr(S^-1 F_i) = -sum_e val_e W[p_e, q_e]
            g[:n] -= w * np.bincount(b.var, weights=b.val * W[b.p, b.q], minlength=n)
            H[:n, :n] += w * _pair_traces(b, W, pairs, n)
            if self.phase1:
                assert V is not None
                hs = -np.bincount(b.var, weights=b.val * V[b.p, b.q], minlength=n)
                H[:n, -1] += w * hs
                H[-1, :n] += w * hs
        for gr, (L, _) in zip(self.groups, ev.groups, strict=True):
            w = self._weights(t, gr.index)
            Li = np.linalg.inv(L)
            Sinv = np.swapaxes(Li, 1, 2) @ Li
            act = gr.act
            g[act] -= np.einsum("b,bkl,bkli->i", w, Sinv, gr.A)
            T = np.einsum("bkl,blmj,bmn->bknj", Sinv, gr.A, Sinv)
            H[np.ix_(act, act)] += np.einsum("b,bkli,bklj->ij", w, gr.A, T)
            if self.phase1:
                Sinv2 = Sinv @ Sinv
                g[-1] += float(w @ np.einsum("bkk->b", Sinv))
                H[-1, -1] += float(w @ np.einsum("bkl,bkl->b", Sinv, Sinv))
                hs = -np.einsum("b,bkl,bkli->i", w, Sinv2, gr.A)
                H[act, -1] += hs
                H[-1, act] += hs
        nn = self.pb.nonneg
        if nn.size:
            z = y[nn] - (s or 0.0)
            g[nn] -= 1.0 / z
            H[nn, nn] += 1.0 / z**2
            if self.phase1:
                g[-1] += float(np.sum(1.0 / z))
                H[nn, -1] -= 1.0 / z**2
                H[-1, nn] -= 1.0 / z**2
                H[-1, -1] += float(np.sum(1.0 / z**2))
        if np.isfinite(self.radius):
            gap = self.radius**2 - float(y @ y)
            g[:n] += 2.0 * y / gap
            H[:n, :n] += 2.0 * np.eye(n) / gap + 4.0 * np.outer(y, y) / gap**2
        return g, 0.5 * (H + H.T)


def _newton_direction(g: FloatArray, H: FloatArray) -> FloatArray:
    """Solve ``H dx = -g`` with Jacobi scaling (variables differ in scale by many orders:
    entries of ``P`` and multipliers of nearly linear neurons), Cholesky, then a tiny
    diagonal shift and least squares as fallbacks."""
    dg = np.sqrt(np.maximum(np.diag(H), 1e-300))
    Hs = H / dg[:, None] / dg[None, :]
    gs = g / dg
    for shift in (0.0, 1e-13, 1e-10):
        try:
            c = sla.cho_factor(Hs + shift * np.eye(H.shape[0]), check_finite=False)
            return -sla.cho_solve(c, gs, check_finite=False) / dg
        except (np.linalg.LinAlgError, ValueError):
            continue
    return -np.linalg.lstsq(Hs, gs, rcond=None)[0] / dg


def _center(
    bar: _Barrier,
    x: FloatArray,
    t: float,
    max_steps: int,
    tol: float,
    stop_when_positive_s: bool = False,
    s_cap: float | None = None,
    max_norm: float = np.inf,
) -> tuple[FloatArray, int, str]:
    """Newton's method with backtracking on the barrier at ``t``.

    Returns ``(x, steps, outcome)`` with outcome ``"centred"`` (Newton decrement below
    ``tol``), ``"positive_s"`` (phase 1 reached ``s > 0`` and ``stop_when_positive_s`` asked
    to stop there), ``"stalled"`` (line search found no decrease), ``"max_steps"`` or
    ``"diverged"`` (``|x| > max_norm``). ``s_cap`` limits phase-1 steps so that ``s`` does
    not overshoot far beyond ``0`` (homogeneous LMIs have unbounded ``max s``, and a point
    far out makes phase 2 slow).
    """
    ev = bar.evaluate(x)
    assert ev is not None
    f = bar.value(x, t, ev)
    for k in range(1, max_steps + 1):
        g, H = bar.derivatives(x, t, ev)
        dx = _newton_direction(g, H)
        dec2 = float(-g @ dx)
        if not np.isfinite(dec2) or dec2 < 0:  # Hessian numerically indefinite
            return x, k, "stalled"
        if dec2 / 2.0 <= max(tol, 1e-12 * abs(f)):  # below that, f's rounding dominates
            return x, k, "centred"
        a = 1.0
        if s_cap is not None and dx[-1] > 0 and x[-1] + dx[-1] > s_cap:
            # phase 1 of a problem with unbounded s: land at a moderate margin s = s_cap
            a = (s_cap - x[-1]) / dx[-1]
        for _ in range(60):
            xn = x + a * dx
            evn = bar.evaluate(xn)
            if evn is not None:
                fn = bar.value(xn, t, evn)
                if fn <= f - 0.25 * a * dec2:
                    break
            a *= 0.5
        else:
            return x, k, "stalled"
        x, ev, f = xn, evn, fn
        if stop_when_positive_s and bar.phase1 and x[-1] > 0:
            return x, k, "positive_s"
        if float(np.linalg.norm(x)) > max_norm:
            return x, k, "diverged"
    return x, max_steps, "max_steps"


def _phase1_dual_bound(problem: LMIProblem, x: FloatArray, rho: float) -> float:
    """Upper bound on ``s`` over all ``(y, s)`` with ``F_k(y) - s I >= 0``, ``y_i >= s``, ``|y| <= rho``.

    Weak duality: any ``Z_k >= 0``, ``z >= 0`` give, for such ``(y, s)``,
    ``0 <= sum_k tr((F_k(y) - s I) Z_k) + sum_i z_i (y_i - s) = c0 + y'r - s zeta`` with
    ``c0 = sum_k tr(F_k0 Z_k)``, ``r_i = sum_k tr(F_ki Z_k) + z_i``,
    ``zeta = sum_k tr Z_k + sum z``, hence ``s <= (c0 + rho |r|) / zeta``. The weights start
    from the phase-1 point ``x = [y; s]`` (``Z_k = (F_k(y) - s I)^-1``, ``z_i = 1/(y_i - s)``)
    and are corrected by ``Z_k += sum_i mu_i F_ki`` (least squares on the Gram matrix of the
    coefficients) so that ``r`` vanishes up to rounding; the correction is kept only if every
    ``Z_k`` stays PSD (checked by eigenvalues). Returns ``inf`` when no bound is obtained.
    """
    y, s = x[:-1], float(x[-1])
    n = problem.n_vars
    blocks = problem.blocks
    Zs = []
    for b in blocks:
        try:
            Z = np.linalg.inv(b.value(y) - s * np.eye(b.size))
        except np.linalg.LinAlgError:
            return np.inf
        Zs.append(0.5 * (Z + Z.T))
    nn = problem.nonneg
    z = 1.0 / (y[nn] - s) if nn.size else np.zeros(0)

    def residual(Zl: list[FloatArray]) -> FloatArray:
        r = np.zeros(n)
        for b, Z in zip(blocks, Zl, strict=True):
            if b.var.size:
                W = b.U.T @ Z @ b.U
                r += np.bincount(b.var, weights=b.val * W[b.p, b.q], minlength=n)
        if nn.size:
            r[nn] += z
        return r

    r = residual(Zs)
    gram = np.zeros((n, n))
    for b in blocks:
        if b.var.size:
            gram += _pair_traces(b, b.U.T @ b.U, (b.var[:, None] * n + b.var[None, :]).ravel(), n)
    mu = np.linalg.lstsq(gram, -r, rcond=None)[0]
    Zc = [Z + b.U @ b.coefficient_core(mu) @ b.U.T for b, Z in zip(blocks, Zs, strict=True)]
    if all(np.linalg.eigvalsh(0.5 * (Z + Z.T))[0] >= 0 for Z in Zc):
        Zs = [0.5 * (Z + Z.T) for Z in Zc]
        r = residual(Zs)
    c0 = sum(float(np.sum(b.F0 * Z)) for b, Z in zip(blocks, Zs, strict=True))
    zeta = sum(float(np.trace(Z)) for Z in Zs) + float(np.sum(z))
    return (c0 + rho * float(np.linalg.norm(r))) / zeta


@blas_limited
def solve_lowrank(  # noqa: C901 -- one interior-point loop; its safeguards read best in sequence
    problem: LMIProblem,
    y0: ArrayLike | None = None,
    tol_gap_abs: float = 1e-8,
    tol_gap_rel: float = 1e-6,
    tol_infeas: float = 1e-9,
    mu: float = 20.0,
    max_iter: int = 500,
    proof_radius: float = 1e8,
    method: str = "primal-dual",
    multiplier_penalty: float = 1e-8,
    margin_rule: Callable[[FloatArray], float] | None = None,
    keep_dual: bool = False,
) -> SDPResult:
    """Interior-point method exploiting factored coefficients ``F_ki = U_k D_ki U_k'``.

    ``method="primal-dual"`` (default): :func:`solve_primal_dual` with ``tol_feas =
    tol_gap_rel``, ``min(max_iter, 150)`` iterations and ``proof_radius`` (tens of iterations
    where the barrier method needs hundreds to thousands; ``y0``, ``tol_gap_abs``, ``mu`` and
    ``tol_infeas`` are the barrier method's; ``multiplier_penalty``, ``margin_rule`` and
    ``keep_dual`` are the primal-dual method's). Problems with a log-det objective, and
    ``method="barrier"``, use the barrier method below.

    Barrier method:

    Phase 1 maximises ``s`` subject to ``F_k(y) - s I >= 0``, ``y_i - s >= 0`` and
    ``|y| < R`` (a ball, enlarged 100-fold whenever it limits ``s``, up to ``proof_radius``);
    it stops as soon as ``s > 0`` (a strictly feasible point). ``"infeasible"`` is reported
    when the dual point of a centred phase-1 iterate proves ``max s < -tol_infeas`` for every
    ``y`` in the ball, after enlarging it to ``proof_radius (1 + |y0|)`` (or for every ``y``
    when the ball is inactive); weak duality, see :func:`_phase1_dual_bound`,
    ``info["phase1_max_s_bound"]`` and ``info["phase1_bound_radius"]``.
    ``"infeasible_inaccurate"``: phase 1 converged to a negative ``max s`` without that proof.
    Phase 2 keeps a ball ``|y| < R`` too (``R = 100 (1 + |y_1|)``, enlarged 100-fold while that
    lowers the objective, then kept: an optimal face that is unbounded in some multipliers
    has no analytic centre otherwise; ``info["phase2_ball_active"]``).
    Phase 2 follows the central path of
    ``t (c'y [- log det F_L]) - sum_k log det F_k - sum log y_i`` and stops when the bound
    ``nu / t`` on the duality gap is below ``tol_gap_abs + tol_gap_rel |objective|``.
    A feasibility-only problem (``c = 0``, no log-det) returns after phase 1.

    Each Newton step factors every block once (Cholesky, ``O(m^3)``), forms
    ``W = U' S^-1 U`` (``O(m^2 r)``) and the Hessian from the entries of ``W`` (``O(E^2)``,
    ``E`` = stored non-zeros, about ``3 n`` for the paper's LMI).

    Parameters
    ----------
    problem : LMIProblem
    y0 : array, optional
        Starting guess (need not be feasible).
    tol_gap_abs, tol_gap_rel : float
        Duality-gap tolerances of phase 2.
    tol_infeas : float
        Margin below 0 that the bound on ``max s`` must reach to report infeasibility.
    mu : float
        Factor by which ``t`` grows between centering steps.
    max_iter : int
        Total Newton steps (both phases).
    proof_radius : float
        Radius (times ``1 + |y0|``) within which ``"infeasible"`` is proved.

    Returns
    -------
    SDPResult
        Statuses: ``"optimal"``, ``"infeasible"``, ``"max_iterations"``,
        ``"numerical_error"`` (line search stalled before the gap tolerance),
        ``"not_strictly_feasible"`` (phase 1 converged to ``max s`` within tolerance of 0),
        ``"unbounded"`` (heuristic: the phase-2 ball, enlarged up to ``1e4 proof_radius``, stays
        active, or the objective fell a million-fold below its phase-2 start).
        The caller must verify ``y`` independently.
    """
    if method not in ("primal-dual", "barrier"):
        raise ValueError(f"unknown method {method!r}; use 'primal-dual' or 'barrier'")
    if method == "primal-dual" and not problem.logdet_blocks:
        return solve_primal_dual(
            problem,
            tol_gap_rel=tol_gap_rel,
            tol_feas=tol_gap_rel,
            max_iter=min(max_iter, 150),
            proof_radius=proof_radius,
            multiplier_penalty=multiplier_penalty,
            margin_rule=margin_rule,
            keep_dual=keep_dual,
        )
    if margin_rule is not None:
        raise ValueError("margin_rule needs the primal-dual method (no log-det objective)")
    t_start = time.perf_counter()
    n = problem.n_vars
    y = np.zeros(n) if y0 is None else np.asarray(y0, dtype=np.float64).copy()
    if y.shape != (n,) or not np.all(np.isfinite(y)):
        raise ValueError(f"y0 must be a finite vector of length {n}")
    nu = _barrier_dimension(problem)
    iters = 0
    info: dict[str, Any] = {"nu": nu}

    def result(status: str, yy: FloatArray | None) -> SDPResult:
        obj = problem.objective(yy) if yy is not None else np.nan
        elapsed = time.perf_counter() - t_start
        return SDPResult(yy, status, iters, elapsed, 0.0, obj, "lowrank", info)

    # ---------------------------------------------------------------- phase 1
    mins = [float(np.linalg.eigvalsh(b.value(y))[0]) for b in problem.blocks]
    if problem.nonneg.size:
        mins.append(float(np.min(y[problem.nonneg])))
    smin = min(mins) if mins else 1.0
    feasibility_only = not np.any(problem.c) and not problem.logdet_blocks
    if smin <= 0:
        scale = 1.0 + float(np.linalg.norm(y))
        proof_radius = proof_radius * scale
        bar1 = _Barrier(problem, phase1=True, radius=1e3 * scale)
        nu1 = nu + 1
        s0 = smin - max(1.0, abs(smin))
        x = np.concatenate([y, [s0]])
        t = 1.0
        while True:
            x, k, outcome = _center(bar1, x, t, max_iter - iters, 1e-9, True, s_cap=abs(s0))
            iters += k
            info["phase1_s"] = float(x[-1])
            info["phase1_radius"] = bar1.radius
            if outcome == "positive_s" or x[-1] > 0:
                break
            if outcome == "max_steps" or iters >= max_iter:
                return result("max_iterations", x[:-1])
            if outcome != "centred":
                return result("numerical_error", x[:-1])
            # centred: a dual point bounds max s for every y in the current ball
            bound = _phase1_dual_bound(problem, x, bar1.radius)
            info["phase1_max_s_bound"] = bound
            info["phase1_bound_radius"] = bar1.radius
            ball_active = float(np.linalg.norm(x[:-1])) > 0.5 * bar1.radius
            near_optimum = nu1 / t < 1e-7 * (1.0 + abs(x[-1]))
            if bound < -tol_infeas and (bar1.radius >= proof_radius or not ball_active):
                # proved: no strictly feasible y with |y| <= radius (all y if the ball is inactive)
                return result("infeasible", x[:-1])
            if (bound < -tol_infeas or near_optimum) and ball_active and bar1.radius < proof_radius:
                bar1.radius = min(100.0 * bar1.radius, proof_radius)  # enlarge the ball
                t = max(1.0, t / mu**2)  # and re-centre from a moderate t
                continue
            if near_optimum:
                status = "not_strictly_feasible" if abs(x[-1]) <= tol_infeas else "infeasible_inaccurate"
                return result(status, x[:-1])
            t *= mu
        y = x[:-1]
    info["phase1_iterations"] = iters
    if feasibility_only:
        return result("optimal", y)

    # ---------------------------------------------------------------- phase 2
    bar2 = _Barrier(problem, phase1=False, radius=100.0 * (1.0 + float(np.linalg.norm(y))))
    nu2 = nu + 1
    ev = bar2.evaluate(y)
    assert ev is not None
    g, H = bar2.derivatives(y, 0.0, ev)
    # initial t: the point closest to centrality, argmin_t |t c + g|_{H^-1}
    gobj = bar2.derivatives(y, 1.0, ev)[0] - g
    t = 1.0
    if np.linalg.norm(gobj) > 0:
        Hc = _newton_direction(gobj, H)
        Hg = _newton_direction(g, H)
        denom = float(gobj @ Hc)
        t = float(np.clip(-(gobj @ Hg) / denom if denom != 0 else 1.0, 1.0 / nu2, 1e6))
    obj0 = problem.objective(y)
    obj_at_enlarge: float | None = None
    ball_frozen = False
    while True:
        y, k, outcome = _center(bar2, y, t, min(max_iter - iters, 60), 1e-9)
        iters += k
        obj = problem.objective(y)
        gap = nu2 / t
        info["gap_bound"] = gap
        info["phase2_radius"] = bar2.radius
        if float(np.linalg.norm(y)) > 0.5 * bar2.radius and not ball_frozen:
            if obj_at_enlarge is not None and obj > obj_at_enlarge - 1e-3 * (1.0 + abs(obj_at_enlarge)):
                # enlarging did not lower the objective: the ball only bounds an unbounded
                # optimal face (e.g. multipliers of neurons with p_j ~ 0); keep it
                ball_frozen = True
            elif bar2.radius >= 1e4 * proof_radius:
                return result("unbounded", y)  # heuristic: the optimum lies beyond the largest ball
            else:
                obj_at_enlarge = obj
                bar2.radius *= 100.0  # the ball, not the LMIs, may limit the objective: enlarge it
                continue
        info["phase2_ball_active"] = float(np.linalg.norm(y)) > 0.5 * bar2.radius
        if iters >= max_iter and outcome != "centred":
            return result("max_iterations", y)
        if outcome in ("stalled", "max_steps"):
            # Newton stalled (numerical limit); y is strictly feasible but the gap is only nu / t
            if obj < obj0 - 1e6 * (1.0 + abs(obj0)):
                return result("unbounded", y)  # heuristic: the objective fell by orders of magnitude
            ok = gap <= 1e3 * (tol_gap_abs + tol_gap_rel * abs(obj))
            return result("optimal_inaccurate" if ok else "numerical_error", y)
        if gap <= tol_gap_abs + tol_gap_rel * abs(obj):
            return result("optimal", y)
        t *= mu
