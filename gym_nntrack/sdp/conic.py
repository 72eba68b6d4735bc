"""Clarabel on the factored LMI data: the conic form ``A y + s = b`` assembled with scipy.sparse."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from gym_nntrack.sdp._threads import blas_limited
from gym_nntrack.sdp.problem import FloatArray, IntArray, LMIBlock, LMIProblem, SDPResult

_SQRT2 = float(np.sqrt(2.0))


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
