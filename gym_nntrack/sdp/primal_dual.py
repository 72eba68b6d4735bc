"""The primal-dual interior-point method on the factored data."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from scipy.linalg import lapack

from gym_nntrack import limits
from gym_nntrack.sdp._threads import blas_limited
from gym_nntrack.sdp.factored import (
    SparseBasis,
    _barrier_dimension,
    _dense_groups,
    _pair_traces,
)
from gym_nntrack.sdp.problem import FloatArray, LMIProblem, SDPResult


# ------------------------------------------------- primal-dual (NT, Mehrotra-like) method
def _t(A: FloatArray) -> FloatArray:
    return np.swapaxes(A, -1, -2)


@dataclass
class _Scaling:
    """Nesterov-Todd scaling of one cone: ``W = G G'`` with ``W S W = X`` and
    ``G^-1 X G^-T = G' S G = diag(sig)`` (Todd, Toh and Tutuncu 1998, section 4). For the sign
    constraints (vectors) ``G = (x / s)^1/4``, ``W = G^2``, ``sig = sqrt(x s)``."""

    W: FloatArray
    G: FloatArray
    sig: FloatArray

    def unscale(self, Z: FloatArray) -> FloatArray:
        """``G Z G'``."""
        if Z.ndim == 1:
            return self.W * Z
        out = self.G @ Z @ _t(self.G)
        return 0.5 * (out + _t(out))

    def max_step(self, dZ: FloatArray) -> float:
        """Largest ``a`` with ``diag(sig) + a dZ >= 0`` (``inf`` if every ``a >= 0`` is)."""
        if dZ.ndim == 1:
            lo = float(np.min(dZ / self.sig, initial=np.inf))
        else:
            r = 1.0 / np.sqrt(self.sig)
            E = r[..., :, None] * dZ * r[..., None, :]
            lo = _min_eigenvalue(0.5 * (E + _t(E)))
        return np.inf if lo >= 0 else -1.0 / lo


def _min_eigenvalue(E: FloatArray) -> float:
    """Smallest eigenvalue of a symmetric matrix (LAPACK ``syevr``, one eigenvalue) or stack."""
    if E.ndim == 2 and E.shape[0] > 8:
        w, _, info = lapack.dsyevr(E, compute_v=0, range="I", il=1, iu=1, overwrite_a=1)[::2]
        if info != 0 or not np.isfinite(w[0]):
            raise np.linalg.LinAlgError(f"LAPACK dsyevr failed (info {info})")
        return float(w[0])
    return float(np.min(np.linalg.eigvalsh(E)))


def _nt_scaling(X: FloatArray, S: FloatArray) -> _Scaling:
    """NT scaling of (batches of) PD matrices or of positive vectors.

    ``S = Ls Ls'`` (Cholesky), ``Ls' X Ls = V diag(e) V'`` (symmetric eigendecomposition):
    ``G = Ls^-T V diag(e)^1/4``, so that ``W = G G' = Ls^-T (Ls' X Ls)^1/2 Ls^-1`` is the NT
    point and ``G' S G = G^-1 X G^-T = diag(e)^1/2``. Raises ``LinAlgError`` unless both are
    numerically positive definite.
    """
    if X.ndim == 1:
        if not (np.all(X > 0) and np.all(S > 0)):
            raise np.linalg.LinAlgError("sign iterate left the orthant")
        w = np.sqrt(X / S)
        return _Scaling(w, np.sqrt(w), np.sqrt(X * S))
    Ls = np.linalg.cholesky(S)
    T = _t(Ls) @ X @ Ls
    e, V = np.linalg.eigh(0.5 * (T + _t(T)))
    if not (np.all(e > 0) and np.all(np.isfinite(e))):
        raise np.linalg.LinAlgError("X is not positive definite")
    q = e**0.25
    if Ls.ndim == 2:
        Lsi, info = lapack.dtrtri(Ls, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"LAPACK dtrtri failed (info {info})")
    else:
        Lsi = np.linalg.inv(Ls)
    G = (_t(Lsi) @ V) * q[..., None, :]
    W = G @ _t(G)
    return _Scaling(0.5 * (W + _t(W)), G, np.sqrt(e))


class _PDData:
    """The blocks of an :class:`LMIProblem` as the primal-dual method uses them: factored blocks
    (one dense ``m x m`` matrix each, coefficients through ``U``), batched groups of small dense
    blocks and the sign constraints (as a diagonal block)."""

    def __init__(self, problem: LMIProblem) -> None:
        self.pb = problem
        self.n = n = problem.n_vars
        self.factored, self.groups = _dense_groups(problem)
        # a basis with sparse columns (the main LMI's) in group order, for W U and U' W U
        self.sparse = [SparseBasis.of(problem.blocks[k].U) for k in self.factored]
        self.fblocks = [
            sb.permuted(problem.blocks[k]) if sb is not None else problem.blocks[k]
            for k, sb in zip(self.factored, self.sparse, strict=True)
        ]
        self.pairs = [(b.var[:, None] * n + b.var[None, :]).ravel() for b in self.fblocks]
        # the basis vectors of every stored entry, gathered once: ``u_p`` and ``u_q`` per entry
        # (the evaluations below multiply by them instead of by ``U`` and then gathering)
        self.up = [np.ascontiguousarray(b.U[:, b.p]) for b in self.fblocks]
        self.uq = [np.ascontiguousarray(b.U[:, b.q]) for b in self.fblocks]
        self.nn = problem.nonneg
        self.nu = _barrier_dimension(problem)

    def astar(self, y: FloatArray, with_f0: bool) -> list[FloatArray]:
        """``F_k(y)`` (``with_f0``) or ``sum_i y_i F_ki`` for every block (groups batched; sign
        constraints last)."""
        out: list[FloatArray] = []
        for b, up, uq in zip(self.fblocks, self.up, self.uq, strict=True):
            # sum_e y_var val sym(u_p u_q') without forming the r x r core
            V = (up * (0.5 * b.val * y[b.var])) @ uq.T
            out.append(V + V.T + (b.F0 if with_f0 else 0.0))
        for gr in self.groups:
            out.append(gr.A @ y[gr.act] + (gr.F0 if with_f0 else 0.0))
        out.append(y[self.nn].copy())
        return out

    def a_op(self, Xs: list[FloatArray]) -> FloatArray:
        """``(<F_i, X>)_i`` summed over the blocks."""
        n = self.n
        r = np.zeros(n)
        for b, sb, up, uq, X in zip(self.fblocks, self.sparse, self.up, self.uq, Xs, strict=False):
            if b.var.size:  # u_p' X u_q for the stored entries only
                w = np.einsum("ie,ie->e", up, X @ uq if sb is None else sb.times(X)[:, b.q])
                r += np.bincount(b.var, weights=b.val * w, minlength=n)
        k = len(self.fblocks)
        for gr, X in zip(self.groups, Xs[k:], strict=False):
            r[gr.act] += np.einsum("bkl,bkli->i", X, gr.A)
        if self.nn.size:
            r[self.nn] += Xs[-1]
        return r

    def schur(self, Ws: list[FloatArray]) -> FloatArray:
        """``M_ij = sum_k tr(W_k F_ki W_k F_kj)`` (NT scaling ``W_k``) from the factored data."""
        n = self.n
        M = np.zeros((n, n))
        for b, sb, W, pairs in zip(self.fblocks, self.sparse, Ws, self.pairs, strict=False):
            if b.var.size:
                M += _pair_traces(b, b.U.T @ W @ b.U if sb is None else sb.gram(W), pairs, n)
        k = len(self.fblocks)
        for gr, W in zip(self.groups, Ws[k:], strict=False):
            T = np.einsum("bkl,blmj,bmn->bknj", W, gr.A, W)
            M[np.ix_(gr.act, gr.act)] += np.einsum("bkli,bklj->ij", gr.A, T)
        if self.nn.size:
            M[self.nn, self.nn] += Ws[-1] ** 2
        return 0.5 * (M + M.T)


def _inner(As: list[FloatArray], Bs: list[FloatArray]) -> float:
    return float(sum(np.sum(a * b) for a, b in zip(As, Bs, strict=True)))


#: fraction of the step to the boundary of the cones (primal and dual separately)
_PD_STEP = 0.9


def _pd_mul(W: FloatArray, A: FloatArray) -> FloatArray:
    """``W A W`` for a matrix block, ``W^2 A`` (elementwise) for the sign constraints."""
    return W * A * W if W.ndim == 1 else W @ A @ W


def _pd_direction(
    D: _PDData,
    scal: list[_Scaling],
    chol: tuple[Any, FloatArray],
    rp: FloatArray,
    WrdW: list[FloatArray],
    rd: list[FloatArray],
    Rt: list[FloatArray],
    Rc: list[FloatArray] | None = None,
) -> tuple[FloatArray, list[FloatArray] | None, list[FloatArray], list[tuple[FloatArray, FloatArray]]]:
    """Solve ``A(dX) = rp``, ``dS - A*(dy) = rd`` and, in the NT-scaled space,
    ``dX~ + dS~ = Rt`` (``dX~ = G^-1 dX G^-T``, ``dS~ = G' dS G``) through the Schur complement
    ``M dy = A(G Rt G' - W rd W) - rp`` (``chol``: Jacobi-scaled Cholesky of ``M``;
    ``WrdW``: ``W rd W`` per block). ``Rc``: ``G Rt G'`` when the caller knows it (the predictor's
    is ``-X``); then ``dX`` is not formed (``None``: the predictor needs only the scaled steps).
    Returns ``dy, dX, dS`` and the scaled ``(dX~, dS~)``."""
    cf, dg = chol
    want_dx = Rc is None
    if Rc is None:
        Rc = [sc.unscale(r) for sc, r in zip(scal, Rt, strict=True)]
    rhs = D.a_op([r - w for r, w in zip(Rc, WrdW, strict=True)]) - rp
    dy = sla.cho_solve(cf, rhs / dg, check_finite=False) / dg
    dS = [r + a for r, a in zip(rd, D.astar(dy, False), strict=True)]
    dX: list[FloatArray] = []
    tilde = []
    for sc, r, ds in zip(scal, Rt, dS, strict=True):
        dst = ds * sc.W if ds.ndim == 1 else _t(sc.G) @ ds @ sc.G
        dxt = r - dst
        if want_dx:
            dX.append(sc.unscale(dxt))
        tilde.append((dxt, dst))
    return dy, dX if want_dx else None, dS, tilde


def _scaled_gap(
    scal: list[_Scaling], tilde: list[tuple[FloatArray, FloatArray]], ap: float, ad: float
) -> float:
    """``<X + ap dX, S + ad dS>`` from the scaled quantities:
    ``<diag(sig) + ap dX~, diag(sig) + ad dS~>``."""
    total = 0.0
    for sc, (dxt, dst) in zip(scal, tilde, strict=True):
        if dxt.ndim == 1:
            total += float(np.sum((sc.sig + ap * dxt) * (sc.sig + ad * dst)))
            continue
        idx = np.arange(sc.sig.shape[-1])
        A = ap * dxt
        B = ad * dst
        A[..., idx, idx] += sc.sig
        B[..., idx, idx] += sc.sig
        total += float(np.sum(A * B))
    return total


def _pd_step(scal: list[_Scaling], tilde: list[tuple[FloatArray, FloatArray]]) -> tuple[float, float]:
    """Primal and dual step lengths: :data:`_PD_STEP` of the way to the cone boundary, at most 1,
    measured in the scaled space (``X + a dX >= 0`` iff ``diag(sig) + a dX~ >= 0``)."""
    ap = min(sc.max_step(dxt) for sc, (dxt, _) in zip(scal, tilde, strict=True))
    ad = min(sc.max_step(dst) for sc, (_, dst) in zip(scal, tilde, strict=True))
    return min(1.0, _PD_STEP * ap), min(1.0, _PD_STEP * ad)


def _pd_corrector(
    scal: list[_Scaling], tilde: list[tuple[FloatArray, FloatArray]], sm: float
) -> list[FloatArray]:
    """Scaled right-hand side ``sigma mu diag(sig)^-1 - diag(sig) - H`` of the corrector: centring
    and Mehrotra's second-order term ``H_ij = 2 sym(dX~ dS~)_ij / (sig_i + sig_j)`` of the predictor
    (the Jordan-product form of ``X S = sigma mu I`` linearised in the NT-scaled space)."""
    Rt = []
    for sc, (dxt, dst) in zip(scal, tilde, strict=True):
        sg = sc.sig
        if dxt.ndim == 1:
            Rt.append(sm / sg - sg - dxt * dst / sg)
            continue
        T = dxt @ dst
        H = -(T + _t(T)) / (sg[..., :, None] + sg[..., None, :])
        idx = np.arange(sg.shape[-1])
        H[..., idx, idx] += sm / sg - sg
        Rt.append(H)
    return Rt


def _predictor_rhs(scal: list[_Scaling]) -> list[FloatArray]:
    """Scaled right-hand side ``-diag(sig)`` of the affine (predictor) direction."""
    out = []
    for sc in scal:
        if sc.sig.ndim == 1 and sc.W.ndim == 1:
            out.append(-sc.sig)
        else:
            Z = np.zeros(sc.W.shape)
            idx = np.arange(sc.sig.shape[-1])
            Z[..., idx, idx] = -sc.sig
            out.append(Z)
    return out


#: iterations without halving the worst of ``pinf / tol_feas``, ``dinf / tol_feas`` and
#: ``relgap / tol_gap_rel`` after which :func:`solve_primal_dual` gives up (``numerical_error``):
#: a failing run ends in tens of iterations instead of running to ``max_iter`` (issue 12: on
#: failure the retry ladder spent minutes at 2x128 and above)
_STALL_WINDOW = 20
#: the same after a margin raise, which leaves the iterate outside the new cone by more than ``mu``
_STALL_AFTER_RAISE = 50
#: margin raises of ``margin_rule`` after which :func:`solve_primal_dual` gives up: each raise
#: follows multipliers that keep growing (issue 12: margins of 1-800 at 2x256 instead of giving up)
_MAX_MARGIN_UPDATES = 4


class _Progress:
    """Progress of a run towards optimality and towards a proof of infeasibility: the merits
    when each was last halved, and the iterations since (:data:`_STALL_WINDOW`)."""

    def __init__(self, window: int = 0) -> None:
        self.ref = [np.inf, np.inf]  # the merits when they were last halved
        self.since = [0, 0]
        self.window = window or _STALL_WINDOW

    def stalled(self, merit: float, ray: float = np.inf) -> bool:
        """Record one iteration's ``merit`` (optimality) and ``ray`` (``R |A(X)| / <F_0, X>``, below
        1 a proof of infeasibility); True once neither was halved in :data:`_STALL_WINDOW`
        iterations (measured: without ``ray``, lqr-pendulum 2x128 and random-tanh 4x64 at
        d = 0.03 gave up at iteration ~40 on every rung, where main proves infeasibility at 48)."""
        for k, value in enumerate((merit, ray)):
            if np.isfinite(value) and value <= 0.5 * self.ref[k]:
                self.ref[k], self.since[k] = value, 0
            else:
                self.since[k] += 1
        return min(self.since) >= self.window

    def give_up(self, merit: float, info: dict[str, Any], ray: float = np.inf) -> str | None:
        """Why the run should stop (:data:`_STALL_WINDOW`, :data:`_MAX_MARGIN_UPDATES`), or None."""
        if self.stalled(merit, ray):
            return f"no progress in {self.window} iterations"
        raises = int(info.get("margin_updates", 0))
        if raises > _MAX_MARGIN_UPDATES:
            return f"the check's margin grew with the multipliers {raises} times (now {info['margin']:.3g})"
        return None


#: relative duality gap below which :func:`solve_primal_dual` evaluates its ``margin_rule``
_MARGIN_RULE_GAP = 1e-5
#: the margin is raised to this multiple of the rule's value (head-room for the last iterations)
_MARGIN_RULE_FACTOR = 1.5


@blas_limited
def solve_primal_dual(
    problem: LMIProblem,
    tol_gap_rel: float = 1e-6,
    tol_feas: float = 1e-6,
    max_iter: int = 100,
    proof_radius: float = 1e8,
    multiplier_penalty: float = 1e-8,
    margin_rule: Callable[[FloatArray], float] | None = None,
    keep_dual: bool = False,
) -> SDPResult:
    """Infeasible-start primal-dual interior-point method on the factored data (Nesterov-Todd
    direction, Mehrotra predictor-corrector).

    Pairs ``min c'y`` s.t. ``S_k = F_k(y) >= 0`` (the sign constraints as one diagonal block)
    with its dual ``max -sum_k <F_k0, X_k>`` s.t. ``sum_k <F_ki, X_k> = c_i``, ``X_k >= 0``,
    from ``X = S = s0 I``, ``y = 0``. Each iteration forms the Schur complement
    ``M_ij = sum_k tr(W_k F_ki W_k F_kj)`` (``W_k`` the NT scaling, ``W S W = X``) from
    ``U_k' W_k U_k`` with :func:`_pair_traces`, as the barrier method forms its Hessian
    (``U_k' W_k U_k`` and ``X U_k`` by column groups when ``U_k`` is sparse,
    :class:`~gym_nntrack.sdp.factored.SparseBasis`, from 4x64 and 2x128 up; measured on the
    shared machine, benchmarks/results_scaling.md session 6: 1.1-1.9x less time on captured 2x64
    to 4x64 first solves at load 3-5, no difference measurable at load 9-10), factors
    it once, and solves it for the predictor (affine) and the corrector (centring
    ``sigma = (mu_aff / mu)^3`` and the second-order term, :func:`_pd_corrector`); primal and
    dual steps go :data:`_PD_STEP` of the way to the cone boundary. The NT scaling comes from one
    Cholesky factor of ``S`` and one symmetric eigendecomposition of ``Ls' X Ls`` per block
    (:func:`_nt_scaling`; no factor of ``X``, no SVD), and the directions, the corrector and the
    step lengths are formed in the scaled space where ``X`` and ``S`` are both ``diag(sig)``
    (step lengths: one extreme eigenvalue, LAPACK ``syevr``). Measured on the generated 2x64
    Thm 2 instances (benchmarks/results_scaling.md): the same iterates as the earlier
    SVD/Cholesky-of-``X`` form where both converge, 1.2-1.5x less time per iteration, and
    ``numerical_error`` on fewer instances (e.g. lqr-pendulum 2x64 seed 0, d = 0.01: 8
    failed attempts before, certified at attempt 1 now). ``info["history"]`` holds
    ``(pinf, dinf, relgap, mu, step_p, step_d, sigma)`` per iteration.

    Statuses: ``"optimal"`` when the relative residuals ``|c - A(X)| / (1 + |c|)`` and
    ``|F(y) - S| / (1 + |F_0|)`` are below ``tol_feas`` and the relative gap
    ``|c'y + <F_0, X>| / (1 + |c'y| + |<F_0, X>|)`` below ``tol_gap_rel``; ``"infeasible"``
    when the dual iterate ``X^ = X / tr X`` proves ``<F_0, X^> + R |A(X^)| < 0`` for
    ``R = proof_radius``, i.e. no feasible ``y`` with ``|y| <= R`` (weak duality:
    ``0 <= <F(y), X^> = <F_0, X^> + y'A(X^)``; ``info["infeasibility_radius"]``);
    ``"max_iterations"``, ``"numerical_error"`` otherwise. ``y`` is not forced to be strictly
    feasible (``F(y) = S`` up to ``tol_feas``): the caller verifies it, as for every backend.
    No log-det objectives (:func:`solve_lowrank` uses the barrier method for those).

    ``multiplier_penalty``: the sign-constrained variables without an objective weight (the
    multipliers ``lambda`` of the paper's LMIs) get the weight ``multiplier_penalty * max|c|``.
    Multipliers of nearly linear or nearly dead neurons have huge or unbounded optimal values,
    so the dual has no strictly feasible point and the primal residual stalls (measured: the
    2x128 Thm 2 instance stops at ``|c - A(X)| ~ 5e-6`` after 108 iterations without it, and
    converges in 55 with it). The point returned is then optimal for ``c'y + penalty``; the
    penalty's value is ``info["penalty_term"]`` (``c'y`` is larger than the unpenalised optimum
    by at most that). ``0`` disables it.

    ``margin_rule`` (optional): ``y -> m``, the margin that block 0 (``F0 = -eps I``, the main
    LMI of :func:`lmi_problem_from_structure`) needs at ``y`` -- e.g. the floating-point error
    bound of the caller's independent check. Once the relative gap is below
    :data:`_MARGIN_RULE_GAP` (the multipliers near their final values), whenever ``m`` exceeds
    the block's current margin ``eps`` it is raised to ``f m`` (``F0 = -f m I``,
    ``f =`` :data:`_MARGIN_RULE_FACTOR`; the caller's problem is not modified) and the
    infeasible-start iteration continues on the new data, so one run gives a point optimal for
    the final margin, reported as ``info["margin"]`` (``info["margin_updates"]`` the number of
    raises). The margin only grows: a solution is still feasible for every smaller one.

    Once the relative gap is below ``tol_gap_rel`` while a residual is not, the corrector is
    pure centring (``sigma = 1``): ``mu`` is held and the steps only reduce the residuals.
    Pushing the gap further (Mehrotra's ``sigma ~ 0``) drives the small eigenvalues of ``X``
    below what double precision resolves: measured on the generated 2x64 Thm 2 instances
    (benchmarks/results_scaling.md), 3 of 4 first solves ended ``numerical_error`` ("X is not
    positive definite" at relative gaps of 1e-8-1e-9, ``|c - A(X)|`` stuck at 1e-6-2e-5) and
    paid a second solve; with centring all 4 end ``optimal``.

    A failing run gives up (``"numerical_error"``, ``info["error"]`` says why, as for every
    ``numerical_error``) when neither ``max(pinf / tol_feas, dinf / tol_feas, relgap /
    tol_gap_rel)`` nor the infeasibility ratio ``R |A(X)| / <F_0, X>`` was halved in
    :data:`_STALL_WINDOW` iterations (:data:`_STALL_AFTER_RAISE` after a margin raise), or at the
    margin raise after :data:`_MAX_MARGIN_UPDATES` (:class:`_Progress`).

    ``keep_dual``: on ``"infeasible"``, ``info["dual"]`` holds the dual iterate ``X / tr X`` per
    block of the problem (a list in block order; the sign constraints as ``info["dual_sign"]``),
    the raw material of a Farkas certificate (:func:`farkas_dual`); on ``"optimal"``, the dual
    iterate ``X`` itself (the largest-margin Farkas point of :func:`farkas.margin_dual`).
    """
    if problem.logdet_blocks:
        raise ValueError("the primal-dual method does not handle log-det objectives")
    t_start = time.perf_counter()
    D = _PDData(problem)
    n, nu = D.n, D.nu
    c = problem.c.copy()
    free = problem.nonneg[c[problem.nonneg] == 0]
    weight = float(multiplier_penalty) * float(np.max(np.abs(c), initial=0.0))
    c[free] = weight
    F0 = D.astar(np.zeros(n), True)
    norm_c = 1.0 + float(np.linalg.norm(c))
    norm_f0 = 1.0 + float(np.sqrt(_inner(F0, F0)))
    m_max = max(F.shape[-1] if F.ndim > 1 else 1 for F in F0)
    s0 = 10.0 * max(1.0, np.sqrt(m_max), norm_f0 / np.sqrt(nu), norm_c / np.sqrt(nu))
    X = [
        s0 * (np.ones_like(F) if F.ndim == 1 else np.broadcast_to(np.eye(F.shape[-1]), F.shape).copy())
        for F in F0
    ]
    S = [x.copy() for x in X]
    y = np.zeros(n)
    info: dict[str, Any] = {
        "nu": nu,
        "method": "primal-dual",
        "multiplier_penalty": float(multiplier_penalty),
    }
    margin_k = -1
    if margin_rule is not None:
        if 0 not in D.factored:
            raise ValueError("margin_rule: block 0 of the problem must be a factored (main LMI) block")
        margin_k = D.factored.index(0)
        margin = float(problem.meta.get("eps", 0.0))
        info.update(margin=margin, margin_updates=0)
    status, iters = "max_iterations", 0
    Fy = D.astar(y, True)  # F(y), updated along the steps
    progress = _Progress()
    history: list[tuple[float, ...]] = []
    info["history"] = history
    for it in range(1, max_iter + 1):
        if limits.expired():  # certify(..., time_limit=...)
            status = "max_time"
            break
        iters = it
        AX = D.a_op(X)
        rp = c - AX
        rd = [f - s for f, s in zip(Fy, S, strict=True)]
        mu = _inner(X, S) / nu
        pobj, dobj = float(c @ y), -_inner(F0, X)
        pinf = float(np.linalg.norm(rp)) / norm_c
        dinf = float(np.sqrt(_inner(rd, rd))) / norm_f0
        relgap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
        info.update(pinf=pinf, dinf=dinf, relgap=relgap, mu=mu)
        if margin_rule is not None and relgap <= _MARGIN_RULE_GAP:
            need = float(margin_rule(y))
            if need > margin:
                margin = _raise_margin(D, margin_k, margin, _MARGIN_RULE_FACTOR * need, info)
                F0 = D.astar(np.zeros(n), True)
                Fy = D.astar(y, True)
                # the data changed: progress is measured afresh, with time to recover (measured:
                # random-tanh 2x128, d = 0.03: ~20 iterations of short steps re-centring after the
                # raise at iteration 39, optimal at 73)
                progress = _Progress(_STALL_AFTER_RAISE)
                continue
        if pinf <= tol_feas and dinf <= tol_feas and relgap <= tol_gap_rel:
            status = "optimal"
            break
        trX = sum(float(np.trace(x, axis1=-2, axis2=-1).sum()) if x.ndim > 1 else float(x.sum()) for x in X)
        if -dobj < 0 and -dobj + proof_radius * float(np.linalg.norm(AX)) < 0:
            status = "infeasible"  # X / tr X proves it for every |y| <= proof_radius
            info["infeasibility_radius"] = proof_radius
            info["infeasibility_bound"] = (-dobj + proof_radius * float(np.linalg.norm(AX))) / trX
            if keep_dual:
                info["dual"], info["dual_sign"] = _dual_blocks(D, [x / trX for x in X])
                info["pd_data"] = D
            break
        ray = proof_radius * float(np.linalg.norm(AX)) / dobj if dobj > 0 else np.inf
        error = progress.give_up(max(pinf / tol_feas, dinf / tol_feas, relgap / tol_gap_rel), info, ray)
        if error:
            status = "numerical_error"
            info["error"] = f"iteration {it}: {error}"
            break
        try:
            scal = [_nt_scaling(x, s) for x, s in zip(X, S, strict=True)]
            W = [sc.W for sc in scal]
            M = D.schur(W)
            dg = np.sqrt(np.maximum(np.diag(M), 1e-300))
            cf = sla.cho_factor(M / dg[:, None] / dg[None, :] + 1e-14 * np.eye(n), check_finite=False)
            WrdW = [_pd_mul(w, r) for w, r in zip(W, rd, strict=True)]
            args = (D, scal, (cf, dg), rp, WrdW, rd)
            _, _, _, tilde = _pd_direction(*args, _predictor_rhs(scal), [-x for x in X])  # predictor
            ap, ad = _pd_step(scal, tilde)
            sigma = float(np.clip((_scaled_gap(scal, tilde, ap, ad) / nu / mu) ** 3, 0.0, 1.0))
            if relgap <= tol_gap_rel:
                sigma = 1.0  # the gap is met: centre, reduce only the residuals
            dy, dXc, dS, tilde = _pd_direction(*args, _pd_corrector(scal, tilde, sigma * mu))
            assert dXc is not None
            dX = dXc
            ap, ad = _pd_step(scal, tilde)
        except (np.linalg.LinAlgError, ValueError) as exc:
            status = "numerical_error"
            info["error"] = f"iteration {it}: {exc}"
            break
        history.append((pinf, dinf, relgap, mu, ap, ad, sigma))
        X = [x + ap * d for x, d in zip(X, dX, strict=True)]
        # F(y + ad dy) = F(y) + ad A*(dy), and A*(dy) = dS - rd (no third evaluation of A*)
        Fy = [f + ad * (ds - r) for f, ds, r in zip(Fy, dS, rd, strict=True)]
        S = [s + ad * d for s, d in zip(S, dS, strict=True)]
        y = y + ad * dy
        if max(ap, ad) < 1e-10:
            status = "numerical_error"
            info["error"] = f"iteration {it}: step lengths {ap:.1e}, {ad:.1e}"
            break
    info["penalty_term"] = weight * float(np.sum(y[free]))
    _keep_optimal_dual(info, D, X, keep_dual and status == "optimal")
    return SDPResult(
        y, status, iters, time.perf_counter() - t_start, 0.0, problem.objective(y), "primal-dual", info
    )


def _keep_optimal_dual(info: dict[str, Any], D: _PDData, X: list[FloatArray], keep: bool) -> None:
    """``keep_dual`` on ``"optimal"``: the dual point itself per block (``info["dual"]``,
    ``info["dual_sign"]``; the largest-margin Farkas point of :func:`farkas.margin_dual`)."""
    if keep:
        info["dual"], info["dual_sign"] = _dual_blocks(D, X)


def _raise_margin(D: _PDData, k: int, margin: float, new: float, info: dict[str, Any]) -> float:
    """Raise the margin of factored block ``k`` (the main LMI, ``F0 = -margin I``) to ``new`` in
    ``D``'s copy of the data (the caller's problem is untouched); returns ``new``."""
    blk = D.fblocks[k]
    D.fblocks[k] = dataclasses.replace(blk, F0=blk.F0 - (new - margin) * np.eye(blk.F0.shape[0]))
    info.update(margin=new, margin_updates=info["margin_updates"] + 1)
    return new


def _dual_blocks(D: _PDData, Xs: list[FloatArray]) -> tuple[list[FloatArray], FloatArray]:
    """The dual iterate per block of the problem (undo the factored/grouped order of ``_PDData``)."""
    out: list[FloatArray | None] = [None] * len(D.pb.blocks)
    for k, x in zip(D.factored, Xs, strict=False):
        out[k] = x
    for gr, x in zip(D.groups, Xs[len(D.factored) :], strict=False):
        for j, k in enumerate(gr.index):
            out[k] = x[j]
    return [np.asarray(x) for x in out], np.asarray(Xs[-1])
