"""The paper's LMIs (Thm 1/2/3) in factored form (:func:`lmi_problem_thm2` and friends).

Derived from the one description of :mod:`gym_nntrack.certify.lmi`: :func:`main_block` turns
the terms ``scale * sym(L' X R)`` of :class:`~gym_nntrack.certify.lmi.MainLMI` into one
:class:`~gym_nntrack.sdp.problem.LMIBlock` (basis ``U = [L_1', R_1', L_2', R_2', ...]``), and
:func:`region_block` the blocks of :class:`~gym_nntrack.certify.lmi.RegionLMI`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from gym_nntrack.certify.lmi import MAIN_LMI_TERMS, MainLMI, RegionLMI, Term, region_lmi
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
    return _factored_problem(s.G, s.Rv, alpha, beta, s.H, d, eps, p_min, p_weight, q_weight, q_min, s.terms)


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
    terms: tuple[Term, ...] = MAIN_LMI_TERMS,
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
    jP = np.arange(nP)
    jL = nP + np.arange(n)
    E = np.hstack([np.eye(nxt), np.zeros((nxt, n))])
    Rw = np.hstack([np.zeros((n, nxt)), np.eye(n)])
    lmi = MainLMI({"G": G, "E": E, "Rv": Rv, "Rw": Rw}, terms)
    main = main_block(lmi, alpha, beta, eps, {"P": jP, "lambda": jL})
    nvars = nP + n
    region: RegionLMI | None = None
    dd = np.zeros(0)
    if region_rows is not None:
        rows = np.asarray(region_rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] < nxt:
            raise ValueError(f"region_rows must have at least {nxt} columns, got shape {rows.shape}")
        region = region_lmi(_check("region_rows", rows, rows.shape), nxt)
        if d is None:
            raise ValueError("region_rows need the box half-widths d")
        dd = _check("d", np.broadcast_to(np.asarray(d, dtype=np.float64), (rows.shape[0],)), (rows.shape[0],))
        if np.any(dd <= 0):
            raise ValueError("box half-widths d must be positive")
    elif d is not None:
        raise ValueError("d given without region_rows")
    n_q = dict(region.variables).get("Q", 0) if region is not None else 0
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
    if region is not None:
        entries = region_entries(region, {"P": jP, "Q": jQ})
        for j, dj in enumerate(dd):
            region_blocks.append(len(blocks))
            blocks.append(region_block(region, j, float(dj), entries))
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


def main_block(
    lmi: MainLMI, alpha: FloatArray, beta: FloatArray, eps: float, jvars: Mapping[str, IntArray]
) -> LMIBlock:
    """``-F(P, Lambda) - eps I >= 0`` in factored form, from the terms of ``lmi``.

    Each term ``scale * sym(L' X R)`` contributes its factors ``L'``, ``R'`` (at the given
    sectors) to the basis ``U`` and, for ``X = P`` (svec variables ``jvars["P"]``), the entries
    ``-scale sym(l_a r_b')`` and ``-scale sym(r_a l_b')`` per pair ``a <= b`` (halved on the
    diagonal), for ``X = diag(lambda)`` (``jvars["lambda"]``) ``-scale sym(l_j r_j')``: with the
    basis of :data:`gym_nntrack.certify.lmi.MAIN_LMI_TERMS`, the coefficient of ``P_ab`` is
    ``-(sym(d_a s_b') + sym(s_a d_b')) / 2`` (times 2 off the diagonal; ``d = g - e``,
    ``s = g + e``) and that of ``lambda_j`` is ``2 sym((e_j - a_j p_j)(e_j - b_j p_j)')``, one
    rank-2 term each and no cancellation for nearly linear neurons.
    """
    cols: list[FloatArray] = []
    var: list[IntArray] = []
    p: list[IntArray] = []
    q: list[IntArray] = []
    val: list[FloatArray] = []
    k = 0
    for t in lmi.terms:
        L, R = lmi.factor(t.left, alpha, beta), lmi.factor(t.right, alpha, beta)
        cols += [L.T, R.T]
        offL, offR, k = k, k + L.shape[0], k + L.shape[0] + R.shape[0]
        j = np.asarray(jvars[t.variable])
        if t.variable == "P":
            a_idx, b_idx = _sym_index(L.shape[0])
            v = -0.5 * t.scale * np.where(a_idx == b_idx, 1.0, 2.0)
            var += [j, j]
            p += [offL + a_idx, offR + a_idx]
            q += [offR + b_idx, offL + b_idx]
            val += [v, v]
        else:
            idx = np.arange(L.shape[0])
            var.append(j)
            p.append(offL + idx)
            q.append(offR + idx)
            val.append(-t.scale * np.ones(idx.size))
    cat = np.concatenate
    return LMIBlock(-eps * np.eye(lmi.size), np.hstack(cols), cat(var), cat(p), cat(q), cat(val), "main")


def region_entries(
    region: RegionLMI, jvars: Mapping[str, IntArray]
) -> tuple[IntArray, IntArray, IntArray, FloatArray]:
    """``(var, p, q, val)`` of ``Z`` in a region block (the same for every row): each variable
    of ``Z`` (svec variables ``jvars[name]``) at its offset in the block (``U = I``)."""
    offsets = region.offsets()
    var, p, q, val = [], [], [], []
    for name, size in region.variables:
        a, b = _sym_index(size)
        var.append(np.asarray(jvars[name]))
        p.append(offsets[name] + a)
        q.append(offsets[name] + b)
        val.append(np.where(a == b, 1.0, 2.0))
    cat = np.concatenate
    return cat(var), cat(p), cat(q), cat(val)


def region_block(
    region: RegionLMI, j: int, d: float, entries: tuple[IntArray, IntArray, IntArray, FloatArray]
) -> LMIBlock:
    """The region block ``[[d^2, h_j], [h_j', Z]] >= 0`` of row ``j``, ``Z`` from
    :func:`region_entries`."""
    m = region.size
    F0 = np.zeros((m, m))
    F0[0, 0] = d**2
    F0[0, 1:] = F0[1:, 0] = region.H[j]
    return LMIBlock(F0, np.eye(m), *entries, f"region {j}")
