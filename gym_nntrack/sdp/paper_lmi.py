"""The paper's LMIs (Thm 1/2/3) in factored form (:func:`lmi_problem_thm2` and friends)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from gym_nntrack.sdp.problem import FloatArray, IntArray, LMIBlock, LMIProblem, _sym_index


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
    """``s`` if it has ``E = [I, 0]`` and ``Rw = [0, I]`` (as :func:`gym_nntrack.certify.lmi.lmi_structure`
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
    """:func:`lmi_problem_thm2` for a :class:`gym_nntrack.certify.lmi.LMIStructure` (Thm 1/2/3).

    Uses its ``G = [At, Bt N_l]``, ``Rv = [N0, N_{1:l-1}]`` and region rows ``H``; requires
    ``E = [I, 0]`` and ``Rw = [0, I]`` (as :func:`gym_nntrack.certify.lmi.lmi_structure` builds them).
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
