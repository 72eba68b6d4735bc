"""A small LMI description and two fast solvers for it, independent of cvxpy.

Problem form (one sign convention throughout: every block is **positive semidefinite**)::

    minimize    c'y  [ - log det F_L(y) ]
    subject to  F_k(y) = F_k0 + sum_i y_i F_ki  >= 0      (k = 1..K)
                y_i >= 0                                   (i in ``nonneg``)

A strict LMI such as the main LMI of Thm 1/2/3 (``M(P, Lam) < 0``) is posed with a margin,
``-M(P, Lam) - eps I >= 0``; ``P > 0`` becomes ``P - eps I >= 0`` (docs/design.md section 3,
"Strictness").

Every block stores its coefficients in a factored, shared-basis form: a basis ``U_k``
(``m_k x r_k``) and, for each variable, a small sparse symmetric matrix ``D_ki`` with
``F_ki = U_k D_ki U_k'``. For the layered LMI of the paper this is the natural form: each
multiplier term ``lambda_j R_phi' [[-2ab, a+b], [a+b, -2]]_j R_phi`` has rank 2 and each
entry of ``P`` enters through ``[At, Bt N_l]' E_ab [At, Bt N_l] - [I, 0]' E_ab [I, 0]`` (rank
<= 4), so ``D_ki`` has at most 3 non-zeros in the basis ``U = [I | [At, Bt N_l]' | [N0, N]']``.
Small blocks use ``U = I`` (dense coefficients).

Backends
--------
:func:`solve_clarabel`
    Assembles the conic form ``A y + s = b`` with scipy.sparse and calls the Clarabel
    Python API directly (no cvxpy compilation). Clarabel's ``PSDTriangleConeT(m)`` takes
    the upper triangle in column-major order with off-diagonal entries scaled by
    ``sqrt(2)``. Fast for small blocks; Clarabel forms a dense ``(m(m+1)/2)^2`` scaling
    block per PSD cone, which is what makes large LMIs slow (docs/design.md section 6).
:func:`solve_primal_dual` (the default of :func:`solve_lowrank`)
    An infeasible-start primal-dual interior-point method (Nesterov-Todd direction,
    Mehrotra predictor-corrector) whose Schur complement is formed from the same factored
    data as the barrier method's Hessian; tens of iterations on the paper's LMIs.
:func:`solve_lowrank` with ``method="barrier"``
    A primal barrier (interior-point) method that exploits the factored data: Newton
    steps on ``t c'y - sum_k log det F_k(y) - sum log y_i`` with the Hessian
    ``H_ij = tr(S^-1 F_i S^-1 F_j)`` formed from ``W = U' S^-1 U`` (one Cholesky of each
    block per evaluation), a phase 1 (maximise ``s`` with ``F_k(y) - s I >= 0``), and
    honest statuses.

Both return an :class:`SDPResult`. **A solver status is not a certificate**: every caller
verifies the returned ``y`` independently (:meth:`LMIProblem.min_eigenvalues`, i.e. the
eigenvalues of the assembled blocks), which is what makes a fast or alternative solver safe
to use.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from gym_nntrack import limits

__all__ = [
    "LMIBlock",
    "LMIProblem",
    "SDPResult",
    "solve_clarabel",
    "solve_lowrank",
    "solve_primal_dual",
    "StructureSDP",
    "lmi_problem_thm2",
    "svec_upper_colmajor",
    "unpack_symmetric",
    "lmi_problem_from_structure",
    "BLAS_THREADS",
    "blas_limited",
    "farkas_dual",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_SQRT2 = float(np.sqrt(2.0))

#: BLAS threads inside the solvers and the checks (issue 12). The factorisations here are of
#: matrices with at most a few hundred rows: a second thread gains little even on an idle machine,
#: and on a loaded one the threads wait for each other (measured: 29 iterations of a 67-row LMI took
#: 8 s on the shared 2-core machine with OpenBLAS's default of 2 threads)
BLAS_THREADS = 1
_F = Callable[..., Any]


@functools.cache
def _threadpools() -> Any:
    """One :class:`threadpoolctl.ThreadpoolController` (its construction scans the loaded
    libraries, ~6 ms; a limit on it afterwards costs ~10 us)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def blas_limited(fn: _F) -> _F:
    """Run ``fn`` with BLAS limited to :data:`BLAS_THREADS` threads (threadpoolctl), restored after."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with _threadpools().limit(limits=BLAS_THREADS, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class LMIBlock:
    """One block ``F(y) = F0 + sum_i y_i U D_i U' >= 0``.

    The coefficient of variable ``i`` is given by entries ``(var[e], p[e], q[e], val[e])``:
    ``D_i = sum_{e: var[e] = i} val[e] * (e_p e_q' + e_q e_p') / 2``, i.e. each entry adds
    ``val * sym(u_p u_q')`` to ``F_i`` (``val * u_p u_p'`` when ``p == q``).

    Parameters
    ----------
    F0 : (m, m) symmetric array
    U : (m, r) array
        Shared basis of the block (``np.eye(m)`` for a dense block).
    var, p, q : (E,) int arrays
    val : (E,) float array
    name : str
        Label used in messages.
    """

    F0: FloatArray
    U: FloatArray
    var: IntArray
    p: IntArray
    q: IntArray
    val: FloatArray
    name: str = ""

    def __post_init__(self) -> None:
        F0 = np.asarray(self.F0, dtype=np.float64)
        U = np.asarray(self.U, dtype=np.float64)
        if F0.ndim != 2 or F0.shape[0] != F0.shape[1]:
            raise ValueError(f"block {self.name!r}: F0 must be square, got shape {F0.shape}")
        if U.ndim != 2 or U.shape[0] != F0.shape[0]:
            raise ValueError(f"block {self.name!r}: U must have {F0.shape[0]} rows, got shape {U.shape}")
        if not (np.all(np.isfinite(F0)) and np.all(np.isfinite(U))):
            raise ValueError(f"block {self.name!r}: F0 and U must be finite")
        arrs = [np.asarray(a).ravel() for a in (self.var, self.p, self.q, self.val)]
        if len({a.shape for a in arrs}) != 1:
            raise ValueError(f"block {self.name!r}: var, p, q, val must have equal lengths")
        var, p, q = (a.astype(np.int64) for a in arrs[:3])
        val = arrs[3].astype(np.float64)
        r = U.shape[1]
        if var.size and (p.min() < 0 or q.min() < 0 or p.max() >= r or q.max() >= r or var.min() < 0):
            raise ValueError(f"block {self.name!r}: basis index out of range (basis has {r} columns)")
        if not np.all(np.isfinite(val)):
            raise ValueError(f"block {self.name!r}: coefficient values must be finite")
        object.__setattr__(self, "F0", 0.5 * (F0 + F0.T))
        object.__setattr__(self, "U", U)
        for k, a in zip(("var", "p", "q", "val"), (var, p, q, val), strict=True):
            object.__setattr__(self, k, a)

    @property
    def size(self) -> int:
        """Dimension ``m`` of the block."""
        return self.F0.shape[0]

    @classmethod
    def dense(cls, F0: ArrayLike, coeffs: dict[int, ArrayLike], name: str = "") -> LMIBlock:
        """A block with dense coefficients ``{i: F_i}`` (basis ``U = I``)."""
        F0 = np.asarray(F0, dtype=np.float64)
        m = F0.shape[0]
        rows, cols = np.triu_indices(m)
        var, p, q, val = [], [], [], []
        for i, Fi in coeffs.items():
            Fi = np.asarray(Fi, dtype=np.float64)
            if Fi.shape != (m, m):
                raise ValueError(f"block {name!r}: coefficient {i} has shape {Fi.shape}, expected {(m, m)}")
            Fs = 0.5 * (Fi + Fi.T)
            v = Fs[rows, cols] * np.where(rows == cols, 1.0, 2.0)
            nz = v != 0
            var.append(np.full(int(nz.sum()), i))
            p.append(rows[nz])
            q.append(cols[nz])
            val.append(v[nz])
        cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
        return cls(
            F0, np.eye(m), cat(var, np.int64), cat(p, np.int64), cat(q, np.int64), cat(val, float), name
        )

    def coefficient_core(self, y: ArrayLike) -> FloatArray:
        """``D(y) = sum_i y_i D_i`` (``r x r``), so that ``F(y) = F0 + U D(y) U'``."""
        y = np.asarray(y, dtype=np.float64)
        r = self.U.shape[1]
        w = y[self.var] * self.val * 0.5
        D = np.zeros((r, r))
        np.add.at(D, (self.p, self.q), w)
        np.add.at(D, (self.q, self.p), w)
        return D

    def value(self, y: ArrayLike) -> FloatArray:
        """Dense ``F(y)`` (for verification)."""
        D = self.coefficient_core(y)
        F = self.F0 + self.U @ D @ self.U.T
        return 0.5 * (F + F.T)

    def coefficient(self, i: int) -> FloatArray:
        """Dense coefficient matrix ``F_i``."""
        sel = self.var == i
        r = self.U.shape[1]
        D = np.zeros((r, r))
        np.add.at(D, (self.p[sel], self.q[sel]), 0.5 * self.val[sel])
        np.add.at(D, (self.q[sel], self.p[sel]), 0.5 * self.val[sel])
        return self.U @ D @ self.U.T


@dataclass
class LMIProblem:
    """``minimize c'y [- sum_L log det F_L(y)]`` s.t. ``F_k(y) >= 0`` and ``y_i >= 0`` for ``i in nonneg``.

    Parameters
    ----------
    c : (n,) array
        Linear objective (zero for a feasibility problem).
    blocks : list of LMIBlock
    nonneg : int array
        Indices of variables constrained ``y_i >= 0``.
    logdet_blocks : tuple of int
        Indices of blocks whose ``-log det`` is added to the objective (e.g. a block that
        is just ``P``, for ``minimise -log det P``).
    slices : dict of name -> slice
        Where named unknowns live in ``y`` (e.g. ``"P"``, ``"lambda"``), for unpacking.
    meta : dict
        Free-form data of the builder (e.g. how to unpack ``P``).
    """

    c: FloatArray
    blocks: list[LMIBlock]
    nonneg: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    logdet_blocks: tuple[int, ...] = ()
    slices: dict[str, slice] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.c = np.asarray(self.c, dtype=np.float64).ravel()
        self.nonneg = np.asarray(self.nonneg, dtype=np.int64).ravel()
        n = self.c.size
        if not np.all(np.isfinite(self.c)):
            raise ValueError("objective c must be finite")
        for b in self.blocks:
            if b.var.size and b.var.max() >= n:
                raise ValueError(f"block {b.name!r} refers to variable {b.var.max()} but c has {n} entries")
        if self.nonneg.size and (self.nonneg.min() < 0 or self.nonneg.max() >= n):
            raise ValueError("nonneg index out of range")
        self.logdet_blocks = tuple(int(k) for k in self.logdet_blocks)
        if any(not 0 <= k < len(self.blocks) for k in self.logdet_blocks):
            raise ValueError(f"logdet_blocks {self.logdet_blocks} out of range")

    @property
    def n_vars(self) -> int:
        """Number of scalar unknowns."""
        return self.c.size

    def evaluate(self, y: ArrayLike) -> list[FloatArray]:
        """Dense ``F_k(y)`` for every block (independent of any solver)."""
        return [b.value(y) for b in self.blocks]

    def min_eigenvalues(self, y: ArrayLike) -> FloatArray:
        """Smallest eigenvalue of each assembled block ``F_k(y)`` (all ``>= 0`` when feasible)."""
        return np.array([np.linalg.eigvalsh(F)[0] for F in self.evaluate(y)])

    def objective(self, y: ArrayLike) -> float:
        """``c'y [- log det F_L(y)]`` (``inf`` when the log-det block is not positive definite)."""
        y = np.asarray(y, dtype=np.float64)
        val = float(self.c @ y)
        for k in self.logdet_blocks:
            sign, ld = np.linalg.slogdet(self.blocks[k].value(y))
            val = val - ld if sign > 0 else np.inf
        return val


@dataclass
class SDPResult:
    """Outcome of a solve.

    Attributes
    ----------
    y : unknowns (``None`` when the solver returned nothing usable); status : ``"optimal"``,
    ``"optimal_inaccurate"``, ``"infeasible"``, ``"max_iterations"``, ``"numerical_error"``
    or a backend-specific string; iterations : Newton / interior-point iterations;
    solve_time : seconds inside the solver proper; setup_time : seconds assembling its
    input; objective : ``c'y [- log det]``; backend : name; info : extra data.
    """

    y: FloatArray | None
    status: str
    iterations: int
    solve_time: float
    setup_time: float
    objective: float
    backend: str
    info: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------- Clarabel
def svec_upper_colmajor(m: int) -> tuple[IntArray, IntArray, FloatArray]:
    """Row/column indices and scaling of Clarabel's ``PSDTriangleConeT(m)`` vectorisation.

    Upper triangle, column by column: ``(0,0), (0,1), (1,1), (0,2), ...``; off-diagonal
    entries scaled by ``sqrt(2)`` so that the inner product is the trace inner product.
    """
    lc, lr = np.tril_indices(m)  # row-major lower = column-major upper (transposed)
    rows, cols = lr.astype(np.int64), lc.astype(np.int64)
    scale = np.where(rows == cols, 1.0, _SQRT2)
    return rows, cols, scale


def _block_svec_columns(block: LMIBlock, n: int) -> tuple[sp.csc_matrix, FloatArray]:
    """``(A_k, b_k)`` with ``svec(F_k(y)) = b_k + A_k y`` (Clarabel's svec)."""
    rows, cols, scale = svec_upper_colmajor(block.size)
    b = scale * block.F0[rows, cols]
    if block.var.size == 0:
        return sp.csc_matrix((rows.size, n)), b
    U = block.U
    Ur, Uc = U[rows], U[cols]  # (T, r)
    # entry e contributes val_e * (u_p[r] u_q[c] + u_q[r] u_p[c]) / 2 at svec row (r, c)
    X = 0.5 * (Ur[:, block.p] * Uc[:, block.q] + Ur[:, block.q] * Uc[:, block.p])
    X *= block.val[None, :] * scale[:, None]
    sel = sp.csc_matrix(
        (np.ones(block.var.size), (np.arange(block.var.size), block.var)), shape=(block.var.size, n)
    )
    A = sp.csc_matrix(X) @ sel
    A.eliminate_zeros()
    return sp.csc_matrix(A), b


_CLARABEL_STATUS = {
    "Solved": "optimal",
    "AlmostSolved": "optimal_inaccurate",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "DualInfeasible": "unbounded",
    "AlmostDualInfeasible": "unbounded_inaccurate",
    "MaxIterations": "max_iterations",
    "MaxTime": "max_time",
    "NumericalError": "numerical_error",
    "InsufficientProgress": "insufficient_progress",
}


@blas_limited
def solve_clarabel(problem: LMIProblem, settings: dict[str, Any] | None = None) -> SDPResult:
    """Solve with Clarabel's Python API, assembling ``A y + s = b, s in K`` directly.

    Each block becomes a ``PSDTriangleConeT`` (``s = svec(F_k(y))``, so ``b = svec(F_k0)``,
    ``A = -[svec(F_k1) ...]``), the sign constraints one ``NonnegativeConeT``. A log-det
    objective uses the standard exact reformulation ``[[X, Z], [Z', diag(Z)]] >= 0``, ``Z``
    lower triangular, ``t_i <= log Z_ii`` (exponential cones), ``maximise sum t_i``.

    Parameters
    ----------
    problem : LMIProblem
    settings : dict, optional
        Clarabel settings to override (e.g. ``{"max_iter": 100}``); ``verbose`` is off.

    Returns
    -------
    SDPResult
        ``solve_time`` is Clarabel's own timer; ``setup_time`` covers the assembly here.
        The caller must still verify ``y`` (eigenvalues of :meth:`LMIProblem.evaluate`).
    """
    import clarabel

    t0 = time.perf_counter()
    n = problem.n_vars
    A_parts: list[sp.csc_matrix] = []
    b_parts: list[FloatArray] = []
    cones: list[Any] = []
    q = problem.c.copy()
    # log-det blocks: extra variables Z (lower triangle) and t per block, after y
    ld_sizes = [problem.blocks[k].size for k in problem.logdet_blocks]
    n_extra = sum(m * (m + 1) // 2 + m for m in ld_sizes)
    ntot = n + n_extra
    for block in problem.blocks:
        A_k, b_k = _block_svec_columns(block, n)
        A_parts.append(sp.hstack([-A_k, sp.csc_matrix((A_k.shape[0], n_extra))], format="csc"))
        b_parts.append(b_k)
        cones.append(clarabel.PSDTriangleConeT(block.size))
    if problem.nonneg.size:
        k = problem.nonneg.size
        A_parts.append(sp.csc_matrix((-np.ones(k), (np.arange(k), problem.nonneg)), shape=(k, ntot)))
        b_parts.append(np.zeros(k))
        cones.append(clarabel.NonnegativeConeT(k))
    offset = n
    q_extra = np.zeros(n_extra)
    for k in problem.logdet_blocks:
        A_ld, b_ld, q_ld, cones_ld = _logdet_rows(problem.blocks[k], n, offset, ntot, clarabel)
        A_parts.extend(A_ld)
        b_parts.extend(b_ld)
        cones.extend(cones_ld)
        q_extra[offset - n : offset - n + q_ld.size] = q_ld
        offset += q_ld.size
    q = np.concatenate([q, q_extra])
    A = sp.vstack(A_parts, format="csc")
    b = np.concatenate(b_parts)
    setup = time.perf_counter() - t0
    status, x, iters, solve_time, raw = _run_clarabel(q, A, b, cones, settings)
    y = x[:n] if x.size >= n and np.all(np.isfinite(x[:n])) else None
    obj = problem.objective(y) if y is not None else np.nan
    return SDPResult(
        y=y,
        status=status,
        iterations=iters,
        solve_time=solve_time,
        setup_time=setup,
        objective=obj,
        backend="clarabel",
        info={"clarabel_status": raw, "cone_sizes": [b.size for b in problem.blocks]},
    )


def _run_clarabel(
    q: FloatArray, A: sp.csc_matrix, b: FloatArray, cones: list[Any], settings: dict[str, Any] | None
) -> tuple[str, FloatArray, int, float, str]:
    """One Clarabel solve of ``min q'x`` s.t. ``b - A x in cones`` (Clarabel's default settings,
    ``verbose`` off, then ``settings``). Returns ``(status, x, iterations, solve_time, raw status)``."""
    import clarabel

    s = clarabel.DefaultSettings()
    s.verbose = False
    for key, value in (settings or {}).items():
        if not hasattr(s, key):
            raise ValueError(f"unknown Clarabel setting {key!r} in solver_options")
        setattr(s, key, value)
    ntot = q.size
    solver = clarabel.DefaultSolver(sp.csc_matrix((ntot, ntot)), q, A, b, cones, s)
    sol = solver.solve()
    raw = str(sol.status)
    status = _CLARABEL_STATUS.get(raw.split(".")[-1], raw)
    return status, np.asarray(sol.x, dtype=np.float64), int(sol.iterations), float(sol.solve_time), raw


def _logdet_rows(
    block: LMIBlock, n: int, offset: int, ntot: int, clarabel: Any
) -> tuple[list[sp.csc_matrix], list[FloatArray], FloatArray, list[Any]]:
    """Cone rows for ``maximise log det F(y)`` (exact reformulation with exp cones).

    ``[[F(y), Z], [Z', diag(Z)]] >= 0`` with ``Z`` lower triangular (``Z`` stored at
    ``x[offset:]``, column by column) and ``(t_i, 1, Z_ii)`` in the exponential cone
    (``t_i <= log Z_ii``); the objective gets ``- sum t_i``. At the optimum
    ``sum log Z_ii = log det F(y)``.
    """
    m = block.size
    nZ = m * (m + 1) // 2
    zj, zi = np.triu_indices(m)  # column-major lower triangle: column j, rows i >= j
    zidx = {(int(i), int(j)): offset + k for k, (i, j) in enumerate(zip(zi, zj, strict=True))}
    rows, cols, _ = svec_upper_colmajor(2 * m)
    T = rows.size
    pos = {(int(r), int(c)): k for k, (r, c) in enumerate(zip(rows, cols, strict=True))}
    A_y, b_y = _block_svec_columns(block, n)
    rows_m, cols_m, _ = svec_upper_colmajor(m)
    map_rows = np.array([pos[(int(r), int(c))] for r, c in zip(rows_m, cols_m, strict=True)])
    b = np.zeros(T)
    b[map_rows] = b_y
    coo = A_y.tocoo()
    A_top = sp.csc_matrix((coo.data, (map_rows[coo.row], coo.col)), shape=(T, ntot))
    r_list, c_list, v_list = [], [], []
    for (i, j), col in zidx.items():
        r_list.append(pos[(i, m + j)])  # top-right block (i, m + j) holds Z[i, j]
        c_list.append(col)
        v_list.append(_SQRT2)
        if i == j:  # bottom-right diagonal holds Z[i, i]
            r_list.append(pos[(m + i, m + i)])
            c_list.append(col)
            v_list.append(1.0)
    A_z = sp.csc_matrix((v_list, (r_list, c_list)), shape=(T, ntot))
    parts_A: list[sp.csc_matrix] = [sp.csc_matrix(-(A_top + A_z))]
    parts_b: list[FloatArray] = [b]
    cones: list[Any] = [clarabel.PSDTriangleConeT(2 * m)]
    for i in range(m):  # s = b - A x = (t_i, 1, Z_ii)
        cc = [offset + nZ + i, zidx[(i, i)]]
        parts_A.append(sp.csc_matrix(([-1.0, -1.0], ([0, 2], cc)), shape=(3, ntot)))
        parts_b.append(np.array([0.0, 1.0, 0.0]))
        cones.append(clarabel.ExponentialConeT())
    q_ld = np.concatenate([np.zeros(nZ), -np.ones(m)])
    return parts_A, parts_b, q_ld, cones


# ---------------------------------------------------------- low-rank barrier
@dataclass
class _BlockEval:
    L: FloatArray  # Cholesky factor (lower) of S = F(y) [- s I]
    logdet: float


def _eval_block(block: LMIBlock, y: FloatArray, s: float | None) -> _BlockEval | None:
    """Factor ``S = F(y) - s I``; ``None`` when ``S`` is not positive definite."""
    S = block.value(y)
    if s is not None:
        S = S - s * np.eye(block.size)
    fact = _cholesky_logdet(S)
    return None if fact is None else _BlockEval(fact[0], float(fact[1]))


def _cholesky_logdet(S: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Cholesky factor(s) and ``log det`` of a (stack of) matrices; ``None`` unless all are
    numerically positive definite."""
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(L)):
        return None
    return L, 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def _block_derivative_data(
    block: LMIBlock, e: _BlockEval, phase1: bool
) -> tuple[FloatArray, FloatArray | None, float, float]:
    """``W = U' S^-1 U`` and, in phase 1, ``V = U' S^-2 U``, ``tr S^-1``, ``tr S^-2``."""
    Z = sla.solve_triangular(e.L, block.U, lower=True, check_finite=False)
    W = Z.T @ Z
    if not phase1:
        return W, None, 0.0, 0.0
    Li = sla.solve_triangular(e.L, np.eye(block.size), lower=True, check_finite=False)
    Sinv = Li.T @ Li
    SU = Li.T @ Z
    return W, SU.T @ SU, float(np.sum(Li * Li)), float(np.sum(Sinv * Sinv))


def _pair_traces(b: LMIBlock, W: FloatArray, pair_index: IntArray, n: int) -> FloatArray:
    """``T_ij = tr(X F_i X F_j)`` for the block's coefficients, given ``W = U' X U`` (``X`` symmetric).

    ``tr(X sym(u_p u_q') X sym(u_r u_s')) = (W_pr W_qs + W_ps W_qr) / 2``; with ``X = S^-1``
    this is the barrier Hessian, with ``X = I`` the Gram matrix of the coefficients.
    ``pair_index`` is ``(var[:, None] * n + var[None, :]).ravel()``.
    """
    Wpp = W[np.ix_(b.p, b.p)]
    Wqq = W[np.ix_(b.q, b.q)]
    Wpq = W[np.ix_(b.p, b.q)]
    h = 0.5 * (Wpp * Wqq + Wpq * Wpq.T) * np.outer(b.val, b.val)
    return np.bincount(pair_index, weights=h.ravel(), minlength=n * n).reshape(n, n)


_DENSE_GROUP_MAX = 16  # blocks with U = I up to this size are evaluated in batches


@dataclass
class _DenseGroup:
    """Blocks of one size ``m`` with ``U = I``, evaluated together (batched Cholesky)."""

    index: list[int]  # block indices
    F0: FloatArray  # (B, m, m)
    act: IntArray  # variables appearing in the group
    A: FloatArray  # (B, m, m, len(act)) dense coefficients


def _dense_groups(problem: LMIProblem) -> tuple[list[int], list[_DenseGroup]]:
    """Split the blocks into factored ones (returned by index) and batched dense groups."""
    by_size: dict[int, list[int]] = {}
    factored: list[int] = []
    for k, b in enumerate(problem.blocks):
        if (
            b.size <= _DENSE_GROUP_MAX
            and b.U.shape == (b.size, b.size)
            and np.array_equal(b.U, np.eye(b.size))
        ):
            by_size.setdefault(b.size, []).append(k)
        else:
            factored.append(k)
    groups = []
    for m, idx in by_size.items():
        blocks = [problem.blocks[k] for k in idx]
        act = np.unique(np.concatenate([b.var for b in blocks] + [np.zeros(0, np.int64)])).astype(np.int64)
        pos = {int(v): j for j, v in enumerate(act)}
        A = np.zeros((len(idx), m, m, act.size))
        for bi, b in enumerate(blocks):
            cols = np.array([pos[int(v)] for v in b.var], dtype=np.int64)
            np.add.at(A, (bi, b.p, b.q, cols), 0.5 * b.val)
            np.add.at(A, (bi, b.q, b.p, cols), 0.5 * b.val)
        groups.append(_DenseGroup(idx, np.stack([b.F0 for b in blocks]), act, A))
    return factored, groups


@dataclass
class _Eval:
    """Factorisations at one point: factored blocks and dense groups."""

    fact: list[_BlockEval]
    groups: list[tuple[FloatArray, FloatArray]]  # (L (B, m, m), logdet (B,)) per group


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


def _barrier_dimension(problem: LMIProblem) -> int:
    """Barrier parameter ``nu = sum_k m_k + |nonneg|`` (bounds the duality gap by ``nu / t``)."""
    return int(sum(b.size for b in problem.blocks) + problem.nonneg.size)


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
) -> SDPResult:
    """Interior-point method exploiting factored coefficients ``F_ki = U_k D_ki U_k'``.

    ``method="primal-dual"`` (default): :func:`solve_primal_dual` with ``tol_feas =
    tol_gap_rel``, ``min(max_iter, 150)`` iterations and ``proof_radius`` (tens of iterations
    where the barrier method needs hundreds to thousands; ``y0``, ``tol_gap_abs``, ``mu`` and
    ``tol_infeas`` are the barrier method's; ``multiplier_penalty`` and ``margin_rule`` are
    the primal-dual method's). Problems with a log-det objective, and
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


# ------------------------------------------------- primal-dual (NT, Mehrotra-like) method
def _nt_scaling(X: FloatArray, S: FloatArray) -> tuple[FloatArray, ...]:
    """Nesterov-Todd scaling of (batches of) PD matrices ``X``, ``S`` (shape ``(..., m, m)``).

    With ``Ls' Lx = U diag(sig) V'`` (Cholesky factors, SVD): ``G = Ls^-T U diag(sig)^1/2``,
    ``W = G G'`` (``W S W = X``), and ``G^-1 X G^-T = G' S G = diag(sig)``. Returns
    ``(W, S^-1, G, G^-1, sig, Lx, Ls)``.
    """
    Lx = np.linalg.cholesky(X)
    Ls = np.linalg.cholesky(S)
    Ui, sig, _ = np.linalg.svd(np.swapaxes(Ls, -1, -2) @ Lx)
    Lsi = np.linalg.inv(Ls)
    LsiT = np.swapaxes(Lsi, -1, -2)
    rt = np.sqrt(sig)
    G = (LsiT @ Ui) * rt[..., None, :]
    Ginv = (np.swapaxes(Ui, -1, -2) / rt[..., :, None]) @ np.swapaxes(Ls, -1, -2)
    W = G @ np.swapaxes(G, -1, -2)
    Sinv = LsiT @ Lsi
    return 0.5 * (W + np.swapaxes(W, -1, -2)), 0.5 * (Sinv + np.swapaxes(Sinv, -1, -2)), G, Ginv, sig, Lx, Ls


def _max_step(L: FloatArray, D: FloatArray) -> float:
    """Largest ``a`` with ``L L' + a D >= 0`` (``inf`` if every ``a >= 0`` is), batched."""
    if L.ndim == 2:
        T = sla.solve_triangular(L, D, lower=True, check_finite=False)
        E = sla.solve_triangular(L, T.T, lower=True, check_finite=False)
    else:
        Li = np.linalg.inv(L)
        E = Li @ D @ np.swapaxes(Li, -1, -2)
    lo = float(np.min(np.linalg.eigvalsh(0.5 * (E + np.swapaxes(E, -1, -2)))))
    return np.inf if lo >= 0 else -1.0 / lo


class _PDData:
    """The blocks of an :class:`LMIProblem` as the primal-dual method uses them: factored blocks
    (one dense ``m x m`` matrix each, coefficients through ``U``), batched groups of small dense
    blocks and the sign constraints (as a diagonal block)."""

    def __init__(self, problem: LMIProblem) -> None:
        self.pb = problem
        self.n = n = problem.n_vars
        self.factored, self.groups = _dense_groups(problem)
        self.fblocks = [problem.blocks[k] for k in self.factored]
        self.pairs = [(b.var[:, None] * n + b.var[None, :]).ravel() for b in self.fblocks]
        self.nn = problem.nonneg
        self.nu = _barrier_dimension(problem)

    def astar(self, y: FloatArray, with_f0: bool) -> list[FloatArray]:
        """``F_k(y)`` (``with_f0``) or ``sum_i y_i F_ki`` for every block (groups batched; sign
        constraints last)."""
        out: list[FloatArray] = []
        for b in self.fblocks:
            # sum_e y_var val sym(u_p u_q') without forming the r x r core
            V = (b.U[:, b.p] * (0.5 * b.val * y[b.var])) @ b.U[:, b.q].T
            out.append(V + V.T + (b.F0 if with_f0 else 0.0))
        for gr in self.groups:
            out.append(gr.A @ y[gr.act] + (gr.F0 if with_f0 else 0.0))
        out.append(y[self.nn].copy())
        return out

    def _xu(self, Xs: list[FloatArray]) -> list[FloatArray]:
        return [X @ b.U for b, X in zip(self.fblocks, Xs, strict=False)]

    def a_op(self, Xs: list[FloatArray]) -> FloatArray:
        """``(<F_i, X>)_i`` summed over the blocks."""
        n = self.n
        r = np.zeros(n)
        for b, XU in zip(self.fblocks, self._xu(Xs), strict=False):
            if b.var.size:  # u_p' X u_q for the stored entries only
                w = np.einsum("ie,ie->e", b.U[:, b.p], XU[:, b.q])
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
        for b, W, pairs in zip(self.fblocks, Ws, self.pairs, strict=False):
            if b.var.size:
                M += _pair_traces(b, b.U.T @ W @ b.U, pairs, n)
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


def _pd_step(
    X: list[FloatArray],
    S: list[FloatArray],
    dX: list[FloatArray],
    dS: list[FloatArray],
    scal: list[tuple[Any, ...]],
) -> tuple[float, float]:
    """Primal and dual step lengths: ``_PD_STEP`` of the way to the cone boundary, at most 1
    (``scal``: :func:`_nt_scaling` of ``X``, ``S``, which holds their Cholesky factors)."""
    ap, ad = np.inf, np.inf
    for x, s, dx, ds, sc in zip(X, S, dX, dS, scal, strict=True):
        if x.ndim == 1:
            neg = dx < 0
            ap = min(ap, float(np.min(-x[neg] / dx[neg])) if neg.any() else np.inf)
            neg = ds < 0
            ad = min(ad, float(np.min(-s[neg] / ds[neg])) if neg.any() else np.inf)
        else:
            ap = min(ap, _max_step(sc[5], dx))
            ad = min(ad, _max_step(sc[6], ds))
    return min(1.0, _PD_STEP * ap), min(1.0, _PD_STEP * ad)


def _pd_direction(
    D: _PDData,
    W: list[FloatArray],
    chol: tuple[Any, FloatArray],
    rp: FloatArray,
    rd: list[FloatArray],
    Rc: list[FloatArray],
) -> tuple[FloatArray, list[FloatArray], list[FloatArray]]:
    """Solve ``A(dX) = rp``, ``dS - A*(dy) = rd``, ``dX + W dS W = Rc`` through the Schur
    complement ``M dy = A(Rc - W rd W) - rp`` (``chol``: Jacobi-scaled Cholesky of ``M``)."""
    cf, dg = chol
    rhs = D.a_op([r - _pd_mul(w, d) for r, w, d in zip(Rc, W, rd, strict=True)]) - rp
    dy = sla.cho_solve(cf, rhs / dg, check_finite=False) / dg
    dS = [r + a for r, a in zip(rd, D.astar(dy, False), strict=True)]
    dX = [r - _pd_mul(w, d) for r, w, d in zip(Rc, W, dS, strict=True)]
    dX = [0.5 * (x + np.swapaxes(x, -1, -2)) if x.ndim > 1 else x for x in dX]
    return dy, dX, dS


def _pd_corrector(
    X: list[FloatArray], scal: list[tuple[Any, ...]], dX: list[FloatArray], dS: list[FloatArray], sm: float
) -> list[FloatArray]:
    """Right-hand side ``sigma mu S^-1 - X - G H G'`` of the corrector: centring and Mehrotra's
    second-order term, formed in the NT-scaled space where ``X`` and ``S`` are both
    ``diag(sig)``: ``H_ij = 2 sym(dX~ dS~)_ij / (sig_i + sig_j)``, ``dX~ = G^-1 dX G^-T``,
    ``dS~ = G' dS G`` (``dX``, ``dS``: the predictor)."""
    Rc = []
    for x, sc, dx, ds in zip(X, scal, dX, dS, strict=True):
        si = sc[1]
        if x.ndim == 1:
            Rc.append(sm * si - x - dx * ds * si)
            continue
        G, Gi, sg = sc[2], sc[3], sc[4]
        T = (Gi @ dx @ np.swapaxes(Gi, -1, -2)) @ (np.swapaxes(G, -1, -2) @ ds @ G)
        H = (T + np.swapaxes(T, -1, -2)) / (sg[..., :, None] + sg[..., None, :])
        Rc.append(sm * si - x - G @ H @ np.swapaxes(G, -1, -2))
    return Rc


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
    ``U_k' W_k U_k`` with :func:`_pair_traces`, as the barrier method forms its Hessian, factors
    it once, and solves it for the predictor (affine) and the corrector (centring
    ``sigma = (mu_aff / mu)^3`` and the second-order term, :func:`_pd_corrector`); primal and
    dual steps go :data:`_PD_STEP` of the way to the cone boundary.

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

    ``keep_dual``: on ``"infeasible"``, ``info["dual"]`` holds the dual iterate ``X / tr X`` per
    block of the problem (a list in block order; the sign constraints as ``info["dual_sign"]``),
    the raw material of a Farkas certificate (:func:`farkas_dual`).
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
    for it in range(1, max_iter + 1):
        if limits.expired():  # certify(..., time_limit=...)
            status = "max_time"
            break
        iters = it
        AX = D.a_op(X)
        rp = c - AX
        rd = [f - s for f, s in zip(D.astar(y, True), S, strict=True)]
        mu = _inner(X, S) / nu
        pobj, dobj = float(c @ y), -_inner(F0, X)
        pinf = float(np.linalg.norm(rp)) / norm_c
        dinf = float(np.sqrt(_inner(rd, rd))) / norm_f0
        relgap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
        info.update(pinf=pinf, dinf=dinf, relgap=relgap, mu=mu)
        if margin_rule is not None and relgap <= _MARGIN_RULE_GAP:
            need = float(margin_rule(y))
            if need > margin:
                # raise the main block's margin above need and go on from the current iterate
                new = _MARGIN_RULE_FACTOR * need
                blk = D.fblocks[margin_k]
                D.fblocks[margin_k] = dataclasses.replace(
                    blk, F0=blk.F0 - (new - margin) * np.eye(blk.F0.shape[0])
                )
                margin = new
                info.update(margin=margin, margin_updates=info["margin_updates"] + 1)
                F0 = D.astar(np.zeros(n), True)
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
        try:
            scal = [
                _nt_scaling(x, s)
                if x.ndim > 1
                else (np.sqrt(x / s), 1.0 / s, None, None, np.sqrt(x * s), None, None)
                for x, s in zip(X, S, strict=True)
            ]
            W = [sc[0] for sc in scal]
            M = D.schur(W)
            dg = np.sqrt(np.maximum(np.diag(M), 1e-300))
            cf = sla.cho_factor(M / dg[:, None] / dg[None, :] + 1e-14 * np.eye(n), check_finite=False)
            dy, dX, dS = _pd_direction(D, W, (cf, dg), rp, rd, [-x for x in X])  # predictor
            ap, ad = _pd_step(X, S, dX, dS, scal)
            Xa = [x + ap * d for x, d in zip(X, dX, strict=True)]
            Sa = [s + ad * d for s, d in zip(S, dS, strict=True)]
            sigma = float(np.clip((_inner(Xa, Sa) / nu / mu) ** 3, 0.0, 1.0))
            Rc = _pd_corrector(X, scal, dX, dS, sigma * mu)
            dy, dX, dS = _pd_direction(D, W, (cf, dg), rp, rd, Rc)
            ap, ad = _pd_step(X, S, dX, dS, scal)
        except (np.linalg.LinAlgError, ValueError):
            status = "numerical_error"
            break
        X = [x + ap * d for x, d in zip(X, dX, strict=True)]
        S = [s + ad * d for s, d in zip(S, dS, strict=True)]
        y = y + ad * dy
        if max(ap, ad) < 1e-10:
            status = "numerical_error"
            break
    info["penalty_term"] = weight * float(np.sum(y[free]))
    return SDPResult(
        y, status, iters, time.perf_counter() - t_start, 0.0, problem.objective(y), "primal-dual", info
    )


def _project_ray(
    D: _PDData, Xs: list[FloatArray], target: FloatArray | None = None, rounds: int = 30
) -> list[FloatArray]:
    """A point near the dual iterate ``Xs`` in the PSD cones with ``A(X)`` close to ``target``.

    Alternating projections: onto the affine set ``A(X) = target`` (``X - A*(z)``,
    ``A A* z = A(X) - target``: the Schur complement with identity scaling) and onto the cones
    (negative eigenvalues clipped), ending in the cones. Nothing here is trusted: the independent
    check decides whether the point proves infeasibility.
    """
    t = np.zeros(D.n) if target is None else target
    ident = [
        np.ones_like(x) if x.ndim == 1 else np.broadcast_to(np.eye(x.shape[-1]), x.shape).copy() for x in Xs
    ]
    try:
        cf = sla.cho_factor(D.schur(ident), check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return Xs
    out = Xs
    for _ in range(rounds):
        z = sla.cho_solve(cf, D.a_op(out) - t, check_finite=False)
        out = [_clip_psd(x - c) for x, c in zip(out, D.astar(z, False), strict=True)]
    return out


def _clip_psd(x: FloatArray) -> FloatArray:
    """Nearest point of the PSD cone (batched matrices) or of the non-negative orthant (vectors)."""
    if x.ndim == 1:
        return np.maximum(x, 0.0)
    S = 0.5 * (x + np.swapaxes(x, -1, -2))
    w, V = np.linalg.eigh(S)
    return (V * np.maximum(w, 0.0)[..., None, :]) @ np.swapaxes(V, -1, -2)


def _dual_blocks(D: _PDData, Xs: list[FloatArray]) -> tuple[list[FloatArray], FloatArray]:
    """The dual iterate per block of the problem (undo the factored/grouped order of ``_PDData``)."""
    out: list[FloatArray | None] = [None] * len(D.pb.blocks)
    for k, x in zip(D.factored, Xs, strict=False):
        out[k] = x
    for gr, x in zip(D.groups, Xs[len(D.factored) :], strict=False):
        for j, k in enumerate(gr.index):
            out[k] = x[j]
    return [np.asarray(x) for x in out], np.asarray(Xs[-1])


def farkas_dual(
    problem: LMIProblem, max_iter: int = 100, proof_radius: float = 1e10, delta: float = 1e-11
) -> tuple[list[FloatArray], dict[str, Any]] | None:
    """A candidate Farkas certificate of infeasibility of ``problem``'s constraints.

    Runs :func:`solve_primal_dual` on the feasibility problem (objective dropped, no multiplier
    penalty); when it detects infeasibility, returns the normalised dual iterate per block
    (interior, so strictly positive definite) and the run's info, else ``None``. A candidate
    only: the caller checks it independently (:func:`gym_nntrack.lmi.farkas_check`).
    """
    feas = dataclasses.replace(problem, c=np.zeros_like(problem.c))
    res = solve_primal_dual(
        feas, max_iter=max_iter, multiplier_penalty=0.0, keep_dual=True, proof_radius=proof_radius
    )
    if res.status != "infeasible" or "dual" not in res.info:
        return None
    D: _PDData = res.info.pop("pd_data")
    # the ray's residual A(X) pushed to zero (the signs the Farkas argument needs then come from
    # the interior duals of ``P >= p_min I`` and ``lambda >= 0``, where they are not too small)
    Xs = _order_blocks(D, res.info["dual"], res.info["dual_sign"])
    # target -delta (not 0) at the diagonal of P and at every multiplier: C_P <= -delta I and
    # c_lam <= -delta even where those duals vanish, so rounding cannot flip the signs
    target = np.zeros(D.n)
    a_idx, b_idx = _sym_index(int(problem.meta["n_xt"]))
    jP = np.arange(problem.slices["P"].start, problem.slices["P"].stop)
    target[jP] = np.where(a_idx == b_idx, -delta, 0.0)
    target[problem.nonneg] = -delta
    duals, _ = _dual_blocks(D, _project_ray(D, Xs, target))
    info = {k: v for k, v in res.info.items() if isinstance(v, (int, float, str, bool))}
    info.update(iterations=res.iterations, solve_time_s=res.solve_time)
    return duals, info


def _order_blocks(D: _PDData, per_block: list[FloatArray], sign: FloatArray) -> list[FloatArray]:
    """Inverse of :func:`_dual_blocks`: per-block matrices to ``_PDData``'s order."""
    Xs: list[FloatArray] = [per_block[k] for k in D.factored]
    for gr in D.groups:
        Xs.append(np.stack([per_block[k] for k in gr.index]))
    Xs.append(sign)
    return Xs


# ------------------------------------------------------- the paper's LMI (Thm 1/2/3)
def _sym_index(m: int) -> tuple[IntArray, IntArray]:
    """Upper-triangle index pairs ``(a, b)``, ``a <= b``, of an ``m x m`` symmetric unknown."""
    a, b = np.triu_indices(m)
    return a.astype(np.int64), b.astype(np.int64)


def unpack_symmetric(y: ArrayLike, sl: slice, m: int) -> FloatArray:
    """The symmetric ``m x m`` matrix stored (upper triangle, row-major) in ``y[sl]``."""
    a, b = _sym_index(m)
    X = np.zeros((m, m))
    X[a, b] = np.asarray(y, dtype=np.float64)[sl]
    X[b, a] = X[a, b]
    return X


def _check(name: str, arr: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    out = np.asarray(arr, dtype=np.float64)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains NaN or inf")
    return out


def lmi_problem_thm2(
    At: ArrayLike,
    Bt: ArrayLike,
    N0: ArrayLike,
    N: ArrayLike,
    N_l: ArrayLike,
    alpha: ArrayLike,
    beta: ArrayLike,
    region_rows: ArrayLike | None = None,
    d: ArrayLike | None = None,
    eps: float = 1e-6,
    p_min: float | None = None,
    p_weight: float = 1.0,
    q_weight: float = 1.0,
) -> LMIProblem:
    """The LMIs of Thm 1/2 (and Thm 3) in factored form, objective ``min trace P [+ w trace Q]``.

    Main LMI (paper eq. LMI / LMI_local, docs/design.md section 3), posed as
    ``-M(P, Lam) - eps I >= 0`` with::

        M = G' P G - E' P E + R_phi' [[-2 diag(ab) Lam, diag(a+b) Lam], [., -2 Lam]] R_phi
        G = [At, Bt N_l],  E = [I, 0],  R_phi = [[N0, N], [0, I]]

    in the basis ``U = [(G - E)' | (G + E)' | e_j - a_j p_j | e_j - b_j p_j]``: the coefficient
    of ``P_ab`` is ``-sym(g_a g_b' - e_a e_b') = -(sym(d_a s_b') + sym(s_a d_b')) / 2`` (times
    2 off the diagonal; ``d = g - e``, ``s = g + e``) and that of ``lambda_j`` is
    ``2 a_j b_j p_j p_j' - 2 (a_j + b_j) sym(p_j e_j') + 2 e_j e_j'
    = 2 sym((e_j - a_j p_j)(e_j - b_j p_j)')`` with ``p_j`` row ``j`` of ``[N0, N]`` and
    ``e_j`` the unit vector of neuron ``j`` (one rank-2 term each, and no cancellation for
    nearly linear neurons, ``a_j ~ b_j``). Further blocks: ``P - p_min I >= 0``
    and, for each region row ``h_j``, ``[[d_j^2, h_j], [h_j', blkdiag(P, Q)]] >= 0``
    (eq. LMI_RoA; with rows wider than ``n_xt`` the extra columns belong to ``Q``, Thm 3's
    eq. LMI_RoA_2 with the corrected row of docs/design.md section 3, and ``Q - eps I >= 0`` is
    added). Without ``region_rows`` this is Thm 1 (use global sectors and ``p_min = 1``,
    the normalisation of the homogeneous problem).

    Parameters
    ----------
    At, Bt : (n_xt, n_xt), (n_xt, n_u) arrays
        Augmented loop matrices.
    N0 : (n, n_xt) array
        ``[W^0 Hx, 0]`` in the rows of layer 1, zero below.
    N : (n, n) array
        ``N_{1:l-1}`` (block sub-diagonal ``W^1 .. W^{l-1}``).
    N_l : (n_u, n) array
        ``[0 .. 0, W^l]``.
    alpha, beta : (n,) arrays
        Sector bounds per neuron.
    region_rows : (n_1, n_xt [+ n_q]) array, optional
        Rows ``h_j`` of the region LMIs.
    d : (n_1,) array or float, optional
        Box half-widths (``d_j > 0``), required with ``region_rows``.
    eps : float
        Strictness margin of the main LMI (and of ``Q``).
    p_min : float, optional
        Lower bound ``P >= p_min I`` (default ``eps``).
    p_weight, q_weight : float
        Objective ``p_weight trace P + q_weight trace Q`` (``q_weight`` for Thm 3 only).

    Returns
    -------
    LMIProblem
        Variables ``y = [svec P, lambda (, svec Q)]`` with slices ``"P"``, ``"lambda"``
        (``"Q"``); unpack with :func:`unpack_symmetric`. Block 0 is the main LMI, block 1
        ``P - p_min I``, then ``Q - eps I`` (Thm 3) and the region blocks
        (``meta["region_blocks"]``).
    """
    At = np.asarray(At, dtype=np.float64)
    nxt = At.shape[0] if At.ndim == 2 else -1
    At = _check("At", At, (nxt, nxt))
    Bt = np.asarray(Bt, dtype=np.float64)
    nu = Bt.shape[1] if Bt.ndim == 2 else -1
    Bt = _check("Bt", Bt, (nxt, nu))
    N0 = np.asarray(N0, dtype=np.float64)
    n = N0.shape[0] if N0.ndim == 2 else -1
    N0 = _check("N0", N0, (n, nxt))
    N = _check("N", N, (n, n))
    N_l = _check("N_l", N_l, (nu, n))
    G = np.hstack([At, Bt @ N_l])
    Rv = np.hstack([N0, N])
    return _factored_problem(G, Rv, alpha, beta, region_rows, d, eps, p_min, p_weight, q_weight)


def _standard_structure(s: Any) -> Any:
    """``s`` if it has ``E = [I, 0]`` and ``Rw = [0, I]`` (as :func:`gym_nntrack.lmi.lmi_structure`
    builds them), which the factored and the direct forms assume; else ValueError."""
    nxt, n = int(s.n_xt), int(s.n)
    E = np.hstack([np.eye(nxt), np.zeros((nxt, n))])
    Rw = np.hstack([np.zeros((n, nxt)), np.eye(n)])
    if not (np.array_equal(s.E, E) and np.array_equal(s.Rw, Rw)):
        raise ValueError("structure must have E = [I, 0] and Rw = [0, I]")
    return s


def lmi_problem_from_structure(
    structure: Any,
    alpha: ArrayLike,
    beta: ArrayLike,
    d: ArrayLike | None = None,
    eps: float = 1e-6,
    p_min: float | None = None,
    p_weight: float = 1.0,
    q_weight: float = 1.0,
    q_min: float | None = None,
) -> LMIProblem:
    """:func:`lmi_problem_thm2` for a :class:`gym_nntrack.lmi.LMIStructure` (Thm 1/2/3).

    Uses its ``G = [At, Bt N_l]``, ``Rv = [N0, N_{1:l-1}]`` and region rows ``H``; requires
    ``E = [I, 0]`` and ``Rw = [0, I]`` (as :func:`gym_nntrack.lmi.lmi_structure` builds them).
    ``q_min`` (Thm 3): ``Q - q_min I >= 0`` instead of ``Q - eps I >= 0``.
    """
    s = _standard_structure(structure)
    return _factored_problem(s.G, s.Rv, alpha, beta, s.H, d, eps, p_min, p_weight, q_weight, q_min)


def _factored_problem(
    G: FloatArray,
    Rv: FloatArray,
    alpha: ArrayLike,
    beta: ArrayLike,
    region_rows: ArrayLike | None,
    d: ArrayLike | None,
    eps: float,
    p_min: float | None,
    p_weight: float,
    q_weight: float,
    q_min: float | None = None,
) -> LMIProblem:
    G = np.asarray(G, dtype=np.float64)
    Rv = np.asarray(Rv, dtype=np.float64)
    nxt, Nm = G.shape
    n = Nm - nxt
    if Rv.shape != (n, Nm):
        raise ValueError(f"Rv must have shape {(n, Nm)}, got {Rv.shape}")
    alpha = _check("alpha", np.ravel(alpha), (n,))
    beta = _check("beta", np.ravel(beta), (n,))
    if np.any(alpha > beta):
        raise ValueError("sector bounds need alpha <= beta for every neuron")
    if not eps > 0:
        raise ValueError("eps must be positive")
    p_min = eps if p_min is None else float(p_min)
    if not p_min > 0:
        raise ValueError("p_min must be positive")
    nP = nxt * (nxt + 1) // 2
    a_idx, b_idx = _sym_index(nxt)
    offdiag = np.where(a_idx == b_idx, 1.0, 2.0)
    # Basis chosen so that no coefficient is a difference of nearly equal terms:
    #   g_a g_b' - e_a e_b' = (d_a s_b' + s_a d_b') / 2,  d = g - e, s = g + e
    #   lambda_j: 2ab p p' - 2(a+b) sym(p e') + 2 e e' = 2 sym((e - a p)(e - b p)')
    # (the at-integrator row of At is close to e, and nearly linear neurons have a ~ b).
    E = np.hstack([np.eye(nxt), np.zeros((nxt, n))])
    Ew = np.vstack([np.zeros((nxt, n)), np.eye(n)])
    U = np.hstack([(G - E).T, (G + E).T, Ew - Rv.T * alpha[None, :], Ew - Rv.T * beta[None, :]])
    colS, colU, colV = nxt, 2 * nxt, 2 * nxt + n
    jP = np.arange(nP)
    jL = nP + np.arange(n)
    # P_ab enters -M with -(g_a g_b' - e_a e_b') (times 2 off the diagonal)
    var = np.concatenate([jP, jP, jL])
    p = np.concatenate([a_idx, colS + a_idx, colU + np.arange(n)])
    q = np.concatenate([colS + b_idx, b_idx, colV + np.arange(n)])
    val = np.concatenate([-0.5 * offdiag, -0.5 * offdiag, 2.0 * np.ones(n)])
    main = LMIBlock(-eps * np.eye(Nm), U, var, p, q, val, "main")
    nvars = nP + n
    n_q = 0
    rows: FloatArray | None = None
    dd = np.zeros(0)
    if region_rows is not None:
        rows = np.asarray(region_rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] < nxt:
            raise ValueError(f"region_rows must have at least {nxt} columns, got shape {rows.shape}")
        rows = _check("region_rows", rows, rows.shape)
        n_q = rows.shape[1] - nxt
        if d is None:
            raise ValueError("region_rows need the box half-widths d")
        dd = _check("d", np.broadcast_to(np.asarray(d, dtype=np.float64), (rows.shape[0],)), (rows.shape[0],))
        if np.any(dd <= 0):
            raise ValueError("box half-widths d must be positive")
    elif d is not None:
        raise ValueError("d given without region_rows")
    nQ = n_q * (n_q + 1) // 2
    jQ = nvars + np.arange(nQ)
    nvars += nQ
    c = np.zeros(nvars)
    c[jP[a_idx == b_idx]] = p_weight
    blocks = [main, _sym_block(nxt, jP, 0, -p_min * np.eye(nxt), "P > 0")]
    slices = {"P": slice(0, nP), "lambda": slice(nP, nP + n)}
    aq, bq = _sym_index(n_q)
    if n_q:
        c[jQ[aq == bq]] = q_weight
        q_lo = eps if q_min is None else float(q_min)
        blocks.append(_sym_block(n_q, jQ, 0, -q_lo * np.eye(n_q), "Q > 0"))
        slices["Q"] = slice(nP + n, nvars)
    region_blocks = []
    if rows is not None:
        m = 1 + rows.shape[1]
        oq = np.where(aq == bq, 1.0, 2.0)
        for j, (h, dj) in enumerate(zip(rows, dd, strict=True)):
            F0 = np.zeros((m, m))
            F0[0, 0] = dj**2
            F0[0, 1:] = F0[1:, 0] = h
            region_blocks.append(len(blocks))
            blocks.append(
                LMIBlock(
                    F0,
                    np.eye(m),
                    np.concatenate([jP, jQ]),
                    np.concatenate([1 + a_idx, 1 + nxt + aq]),
                    np.concatenate([1 + b_idx, 1 + nxt + bq]),
                    np.concatenate([offdiag, oq]),
                    f"region {j}",
                )
            )
    return LMIProblem(
        c=c,
        blocks=blocks,
        nonneg=jL,
        slices=slices,
        meta={"n_xt": nxt, "n": n, "n_q": n_q, "eps": eps, "p_min": p_min, "region_blocks": region_blocks},
    )


def _sym_block(m: int, jvars: IntArray, offset: int, F0: FloatArray, name: str) -> LMIBlock:
    """Dense block ``F0 + [0 at offset; X]`` where ``X`` is the symmetric unknown ``jvars``."""
    a, b = _sym_index(m)
    val = np.where(a == b, 1.0, 2.0)
    return LMIBlock(F0, np.eye(F0.shape[0]), jvars, offset + a, offset + b, val, name)


# -------------------------------------- the parametrised SDP of Thm 1/2/3 (certify's backends)
#: backends of :class:`StructureSDP`
STRUCTURE_BACKENDS: tuple[str, ...] = ("clarabel", "lowrank")


@dataclass
class _ConicForm:
    """Clarabel's ``b - A x in K`` for one structure, with a fixed sparsity pattern.

    ``A.data = data0 + apb[lam_of] * data_apb + ab[lam_of] * data_ab`` (entries of multiplier
    columns; ``lam_of`` indexes the multiplier of each such entry in ``lam_pos``), the
    objective-cap row (re-centring form) at ``cap_pos`` holds the objective weights of the
    variables ``cap_var``. ``b`` is ``b0`` with the margins and ``d^2`` written at the
    recorded rows.
    """

    indptr: IntArray
    indices: IntArray
    data0: FloatArray
    lam_pos: IntArray
    lam_of: IntArray
    data_apb: FloatArray
    data_ab: FloatArray
    cap_pos: IntArray
    cap_var: IntArray
    b0: FloatArray
    rows_main_diag: IntArray
    rows_p_diag: IntArray
    rows_q_diag: IntArray
    rows_d2: IntArray
    row_cap: int
    cones: list[Any]
    shape: tuple[int, int]


class StructureSDP:
    """The SDP of Thm 1/2/3 for one :class:`gym_nntrack.lmi.LMIStructure`, without cvxpy.

    The same problem as :class:`gym_nntrack.lmi.LMIProblem` (docs/design.md section 3; variables
    ``P``, ``Lambda`` (, ``Q``), main LMI ``<= -eps I``, ``P >= eps I`` (Thm 1: ``>= I``),
    ``Q >= q_min I``, region blocks ``[[d_j^2 / c, h_j], [h_j', blkdiag(P, Q)]] >= 0`` in the
    scaled variables ``c (P, Q, Lambda)``, ``c = min(d)^2``), with the same :meth:`solve`
    signature and :class:`gym_nntrack.lmi.LMISolution` result, and two backends:

    * ``"clarabel"``: the conic form ``b - A x in K`` is assembled **once** (at construction)
      with a fixed sparsity pattern; a solve writes only the numbers that change -- the
      multiplier columns (linear in ``alpha beta`` and ``alpha + beta``), the margins and
      ``d^2`` in ``b``, the objective -- and calls Clarabel (:func:`_run_clarabel`). The
      re-centring problem (maximise an extra margin ``t`` with the objective capped, as
      :meth:`gym_nntrack.lmi.LMIProblem._recentred`) is a second form, built on first use.
    * ``"lowrank"``: :func:`solve_lowrank` on :func:`lmi_problem_from_structure` (factored
      data; its basis depends on the sectors, so the block list is rebuilt per solve). Its
      status is ``"optimal"`` only when it converged to its tolerances; it takes no
      re-centring step (the certificate's independent verification decides, as always).

    The ``"logdet"`` objective (majorisation-minimisation) is not implemented here:
    :func:`gym_nntrack.certify.certify` routes it to the cvxpy problem.

    Parameters
    ----------
    structure : gym_nntrack.lmi.LMIStructure
    backend : {"clarabel", "lowrank"}
    """

    def __init__(self, structure: Any, backend: str = "clarabel") -> None:
        if backend not in STRUCTURE_BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; use one of {', '.join(STRUCTURE_BACKENDS)}")
        t0 = time.perf_counter()
        s = _standard_structure(structure)
        nxt, n = int(s.n_xt), int(s.n)
        self.structure = s
        self.backend = backend
        self.n_r = int(s.n_r) if s.theorem == "reference-set" else 0
        self.nP = nxt * (nxt + 1) // 2
        self.nQ = self.n_r * (self.n_r + 1) // 2
        self.n_vars = self.nP + n + self.nQ
        self._forms: dict[bool, _ConicForm] = {}
        self.n_assemblies = 0
        if backend == "clarabel":
            self._form(False)
        self.build_time_s = time.perf_counter() - t0
        self.n_solves = 0

    @property
    def recentres(self) -> bool:
        """Whether ``solve(..., recenter=...)`` takes a re-centring step (Clarabel backend only)."""
        return self.backend == "clarabel"

    # ------------------------------------------------------------------ assembly
    def _form(self, recentre: bool) -> _ConicForm:
        form = self._forms.get(recentre)
        if form is None:
            form = self._forms[recentre] = self._assemble(recentre)
            self.n_assemblies += 1
        return form

    def _assemble(self, recentre: bool) -> _ConicForm:
        import clarabel

        s = self.structure
        nxt, n, nr, nP, nQ = int(s.n_xt), int(s.n), self.n_r, self.nP, self.nQ
        N = nxt + n
        nv = self.n_vars + (1 if recentre else 0)
        aP, bP = _sym_index(nxt)
        aQ, bQ = _sym_index(nr)
        jL = nP + np.arange(n)
        blocks_A0: list[FloatArray] = []
        blocks_apb: list[FloatArray] = []
        blocks_ab: list[FloatArray] = []
        b_parts: list[FloatArray] = []
        cones: list[Any] = []
        row = 0
        rec: dict[str, list[int]] = {"main": [], "p": [], "q": [], "d2": []}

        def sym_coeffs(m: int, offset: int, a: IntArray, b: IntArray) -> FloatArray:
            # svec rows of -E_ab embedded at ``offset`` (s = svec(X) needs A = -svec)
            r, c, sc = svec_upper_colmajor(m)
            out = np.zeros((r.size, a.size))
            pos = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(r, c, strict=True))}
            for k, (i, j) in enumerate(zip(a + offset, b + offset, strict=True)):
                t = pos[(int(min(i, j)), int(max(i, j)))]
                out[t, k] = -sc[t]
            return out

        # main LMI: s = svec(-F(P, Lam) - (eps [+ t]) I), so A = svec(coefficients of F)
        r, c, sc = svec_upper_colmajor(N)
        T = r.size
        A0 = np.zeros((T, nv))
        GR, GC, ER, EC = s.G[:, r], s.G[:, c], s.E[:, r], s.E[:, c]
        half = np.where(aP == bP, 0.5, 1.0)
        A0[:, :nP] = (
            sc[:, None]
            * half[None, :]
            * (GR[aP].T * GC[bP].T + GR[bP].T * GC[aP].T - ER[aP].T * EC[bP].T - ER[bP].T * EC[aP].T)
        )
        VR, VC = s.Rv[:, r], s.Rv[:, c]
        WR, WC = s.Rw[:, r], s.Rw[:, c]
        A0[:, jL] = sc[:, None] * (-2.0 * WR.T * WC.T)
        Aapb = np.zeros((T, nv))
        Aab = np.zeros((T, nv))
        Aapb[:, jL] = sc[:, None] * (VR.T * WC.T + WR.T * VC.T)
        Aab[:, jL] = sc[:, None] * (-2.0 * VR.T * VC.T)
        diag = np.flatnonzero(r == c)
        if recentre:
            A0[diag, nv - 1] = 1.0
        blocks_A0.append(A0)
        blocks_apb.append(Aapb)
        blocks_ab.append(Aab)
        b_parts.append(np.zeros(T))
        rec["main"] = list(row + diag)
        cones.append(clarabel.PSDTriangleConeT(N))
        row += T
        # P - p_min I >= 0 and Q - q_min I >= 0
        for m, off, a, b, key in ((nxt, 0, aP, bP, "p"), (nr, nP + n, aQ, bQ, "q")):
            if m == 0:
                continue
            rr, cc, _ = svec_upper_colmajor(m)
            blk = np.zeros((rr.size, nv))
            blk[:, off : off + a.size] = sym_coeffs(m, 0, a, b)
            blocks_A0.append(blk)
            b_parts.append(np.zeros(rr.size))
            rec[key] = list(row + np.flatnonzero(rr == cc))
            cones.append(clarabel.PSDTriangleConeT(m))
            row += rr.size
        # region blocks [[d_j^2, h_j], [h_j', blkdiag(P, Q)]] >= 0
        if s.H is not None:
            m = 1 + nxt + nr
            rr, cc, sc_r = svec_upper_colmajor(m)
            blk = np.zeros((rr.size, nv))
            blk[:, :nP] = sym_coeffs(m, 1, aP, bP)
            if nr:
                blk[:, nP + n : nP + n + nQ] = sym_coeffs(m, 1 + nxt, aQ, bQ)
            hrow = np.flatnonzero((rr == 0) & (cc > 0))
            for h in s.H:
                bj = np.zeros(rr.size)
                bj[hrow] = sc_r[hrow] * h[cc[hrow] - 1]
                blocks_A0.append(blk)
                b_parts.append(bj)
                rec["d2"].append(row)  # svec position 0 is (0, 0)
                cones.append(clarabel.PSDTriangleConeT(m))
                row += rr.size
        # Lambda >= 0 [, t >= 0, 1e6 - t >= 0, cap - w'x >= 0]
        k = n + (3 if recentre else 0)
        blk = np.zeros((k, nv))
        blk[np.arange(n), jL] = -1.0
        bk = np.zeros(k)
        if recentre:
            blk[n, nv - 1] = -1.0
            blk[n + 1, nv - 1] = 1.0
            bk[n + 1] = 1e6
        row_cap = row + n + 2 if recentre else -1
        blocks_A0.append(blk)
        b_parts.append(bk)
        cones.append(clarabel.NonnegativeConeT(k))
        A0 = np.vstack(blocks_A0)
        pad = A0.shape[0] - T
        Aapb = np.vstack([blocks_apb[0], np.zeros((pad, nv))])
        Aab = np.vstack([blocks_ab[0], np.zeros((pad, nv))])
        b0 = np.concatenate(b_parts)
        # the sign cone first, as cvxpy orders Clarabel's cones: the same order gives the same
        # iterates (and statuses) as cvxpy+Clarabel on the borderline instances of the tests
        nrow = A0.shape[0]
        perm = np.concatenate([np.arange(nrow - k, nrow), np.arange(nrow - k)])
        inv = np.empty(nrow, np.int64)
        inv[perm] = np.arange(nrow)
        A0, Aapb, Aab, b0 = A0[perm], Aapb[perm], Aab[perm], b0[perm]
        cones = cones[-1:] + cones[:-1]
        rec = {key: [int(inv[i]) for i in val] for key, val in rec.items()}
        row_cap = int(inv[row_cap]) if recentre else -1
        mask = (A0 != 0) | (Aapb != 0) | (Aab != 0)
        cap_var = np.concatenate([np.flatnonzero(aP == bP), nP + n + np.flatnonzero(aQ == bQ)]).astype(
            np.int64
        )
        if recentre:
            mask[row_cap, cap_var] = True
        cols, rows = np.nonzero(mask.T)  # column-major order (CSC)
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=nv))]).astype(np.int64)
        lam_pos = np.flatnonzero((cols >= nP) & (cols < nP + n))
        cap_pos = np.flatnonzero(rows == row_cap) if recentre else np.zeros(0, np.int64)
        return _ConicForm(
            indptr=indptr,
            indices=rows.astype(np.int64),
            data0=A0[rows, cols],
            lam_pos=lam_pos,
            lam_of=(cols[lam_pos] - nP).astype(np.int64),
            data_apb=Aapb[rows[lam_pos], cols[lam_pos]],
            data_ab=Aab[rows[lam_pos], cols[lam_pos]],
            cap_pos=cap_pos,
            cap_var=cols[cap_pos].astype(np.int64),
            b0=b0,
            rows_main_diag=np.asarray(rec["main"], np.int64),
            rows_p_diag=np.asarray(rec["p"], np.int64),
            rows_q_diag=np.asarray(rec["q"], np.int64),
            rows_d2=np.asarray(rec["d2"], np.int64),
            row_cap=row_cap,
            cones=cones,
            shape=(A0.shape[0], nv),
        )

    # ------------------------------------------------------------------ solve
    @blas_limited
    def solve(
        self,
        sectors: Any,
        d: ArrayLike | None = None,
        *,
        objective: str = "trace",
        eps: float = 1e-6,
        q_weight: float = 1.0,
        p_weight: float = 1e-4,
        q_min: float | None = None,
        scale: bool = True,
        recenter: float | None = None,
        **options: Any,
    ) -> Any:
        """Set the numbers and solve; never raises on solver failure (the status says it).

        Arguments as :meth:`gym_nntrack.lmi.LMIProblem.solve` (objectives ``"trace"`` and
        ``"range"``); ``options`` are Clarabel settings or :func:`solve_lowrank` keywords.
        """

        s = self.structure
        if objective not in ("trace", "range"):
            raise ValueError(f"objective {objective!r} is not supported here (use 'trace' or 'range')")
        if objective == "range" and s.theorem != "reference-set":
            raise ValueError("objective 'range' is for the reference-set theorem (Thm 3)")
        a = np.asarray(sectors.alpha, dtype=np.float64)
        b = np.asarray(sectors.beta, dtype=np.float64)
        if a.shape != (s.n,) or b.shape != (s.n,):
            raise ValueError(f"sectors must have {s.n} entries")
        c = 1.0
        d2 = None
        if s.H is not None:
            if d is None:
                raise ValueError("local theorems need d")
            dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
            c = float(np.min(dd) ** 2) if scale else 1.0
            d2 = dd**2 / c
        p_min = 1.0 if s.theorem == "global" else float(eps)
        q_lo = float(eps if q_min is None else max(q_min * c, eps))
        w_p, w_q = (p_weight, 1.0) if objective == "range" else (1.0, q_weight)
        t0 = time.perf_counter()
        if self.backend == "lowrank":
            status, x, info = self._solve_lowrank(a, b, d2, eps, p_min, q_lo, w_p, w_q, options)
        else:
            q = self._weights(w_p, w_q, self.n_vars)
            status, x, info = self._solve_clarabel(False, a, b, d2, eps, p_min, q_lo, q, 0.0, options)
        info.update(name=self.backend, scale=c)
        sol = self._solution(status, x, c, info, t0, w_p, w_q)
        if recenter is None or self.backend != "clarabel" or sol.P is None:
            return sol
        # re-centring: objective within (1 + recenter) of the optimum, maximise the margin t
        q = np.zeros(self.n_vars + 1)
        q[-1] = -1.0
        cap = sol.value * (1.0 + recenter) + 1e-12
        t1 = time.perf_counter()
        status2, x2, info2 = self._solve_clarabel(
            True, a, b, d2, eps, p_min, q_lo, q, cap, options, self._weights(w_p, w_q, self.n_vars)
        )
        merged = dict(sol.solver)
        for key in ("solve_time_s", "iterations"):
            merged[key] = merged.get(key, 0) + info2[key]
        merged.update(status=status2, recentred=True, primary_status=sol.status, recenter=recenter)
        merged["wall_time_s"] = sol.solver["wall_time_s"]
        out = self._solution(status2, None if x2 is None else x2[:-1], c, merged, t1, w_p, w_q)
        out.solver["wall_time_s"] += sol.solver["wall_time_s"]
        return out if out.P is not None else sol

    def _weights(self, w_p: float, w_q: float, size: int) -> FloatArray:
        q = np.zeros(size)
        aP, bP = _sym_index(int(self.structure.n_xt))
        q[np.flatnonzero(aP == bP)] = w_p
        if self.nQ:
            aQ, bQ = _sym_index(self.n_r)
            q[self.nP + int(self.structure.n) + np.flatnonzero(aQ == bQ)] = w_q
        return q

    def _solve_clarabel(
        self,
        recentre: bool,
        a: FloatArray,
        b: FloatArray,
        d2: FloatArray | None,
        eps: float,
        p_min: float,
        q_lo: float,
        q: FloatArray,
        cap: float,
        options: dict[str, Any],
        cap_weights: FloatArray | None = None,
    ) -> tuple[str, FloatArray | None, dict[str, Any]]:
        f = self._form(recentre)
        data = f.data0.copy()
        ab, apb = (a * b)[f.lam_of], (a + b)[f.lam_of]
        data[f.lam_pos] += apb * f.data_apb + ab * f.data_ab
        if recentre:
            assert cap_weights is not None
            data[f.cap_pos] = cap_weights[f.cap_var]
        bb = f.b0.copy()
        bb[f.rows_main_diag] = -eps
        bb[f.rows_p_diag] = -p_min
        bb[f.rows_q_diag] = -q_lo
        if d2 is not None:
            bb[f.rows_d2] = d2
        if recentre:
            bb[f.row_cap] = cap
        A = sp.csc_matrix((data, f.indices, f.indptr), shape=f.shape)
        status, x, iters, solve_time, raw = _run_clarabel(q, A, bb, f.cones, options)
        self.n_solves += 1
        ok = x.size == f.shape[1] and np.all(np.isfinite(x))
        info = {"status": status, "solve_time_s": solve_time, "iterations": iters, "clarabel_status": raw}
        return status, x if ok else None, info

    def _solve_lowrank(
        self,
        a: FloatArray,
        b: FloatArray,
        d2: FloatArray | None,
        eps: float,
        p_min: float,
        q_lo: float,
        w_p: float,
        w_q: float,
        options: dict[str, Any],
    ) -> tuple[str, FloatArray | None, dict[str, Any]]:
        s = self.structure
        pb = lmi_problem_from_structure(
            s,
            a,
            b,
            None if d2 is None else np.sqrt(d2),
            eps=eps,
            p_min=p_min,
            p_weight=w_p,
            q_weight=w_q,
            q_min=q_lo if self.nQ else None,
        )
        options = dict(options)
        if options.pop("adaptive_margin", True) and options.get("method", "primal-dual") == "primal-dual":
            options.setdefault("margin_rule", self._margin_rule(a, b))
        res = solve_lowrank(pb, **options)
        self.n_solves += 1
        penalty = options.get("multiplier_penalty", 1e-8)
        if res.status in ("numerical_error", "max_iterations") and penalty < 1e-6 and "method" not in options:
            # the dual residual stalled (huge multipliers): once more with a 100x larger penalty
            # on the multipliers (primal-dual method, solve_primal_dual's multiplier_penalty)
            first = res
            res = solve_lowrank(pb, **dict(options, multiplier_penalty=1e-6))
            res.solve_time += first.solve_time
            res.iterations += first.iterations
            res.info["first_status"] = first.status
            self.n_solves += 1
        info = {"status": res.status, "solve_time_s": res.solve_time, "iterations": res.iterations}
        info.update({k: v for k, v in res.info.items() if isinstance(v, (int, float, bool, str))})
        return res.status, res.y, info

    def _margin_rule(self, a: FloatArray, b: FloatArray) -> Callable[[FloatArray], float]:
        """``y -> `` the floating-point error bound of the check of the main LMI at ``y``.

        :meth:`gym_nntrack.certificate.Certificate.verify` accepts the main LMI when its largest
        eigenvalue plus :func:`gym_nntrack.lmi.main_lmi_error_bound` is below zero. Both are
        homogeneous of degree one in ``(P, Lambda)``, so the bound at the solver's (scaled)
        variables is the margin the scaled main LMI needs; :func:`solve_primal_dual` raises the
        margin above it before converging. The check itself is unchanged.
        """
        from gym_nntrack.certify.lmi import main_lmi_error_bound

        s = self.structure
        nxt, n, nP = int(s.n_xt), int(s.n), self.nP

        def rule(y: FloatArray) -> float:
            P = unpack_symmetric(y, slice(0, nP), nxt)
            return main_lmi_error_bound(s, P, np.maximum(y[nP : nP + n], 0.0), a, b)

        return rule

    def _solution(
        self,
        status: str,
        x: FloatArray | None,
        c: float,
        info: dict[str, Any],
        t0: float,
        w_p: float,
        w_q: float,
    ) -> Any:
        from gym_nntrack.certify.lmi import LMISolution

        info["wall_time_s"] = time.perf_counter() - t0
        ok = status in ("optimal", "optimal_inaccurate") and x is not None
        if not ok:
            return LMISolution(status, None, None, None, float("nan"), info)
        assert x is not None
        nxt, n = int(self.structure.n_xt), int(self.structure.n)
        P = unpack_symmetric(x, slice(0, self.nP), nxt) / c
        lam = x[self.nP : self.nP + n] / c
        Q = unpack_symmetric(x, slice(self.nP + n, self.n_vars), self.n_r) / c if self.nQ else None
        value = float(self._weights(w_p, w_q, self.n_vars) @ x[: self.n_vars])
        return LMISolution(status, P, Q, lam, value, info)
