"""The fast scalar projection of :mod:`gym_nntrack.governor.hermite`, batched over states.

The same steps for ``m`` rows at once (the vector env's sub-envs whose request is out of
reach): the coarse scan ``(m, K)``, the bracket cells facing each request and the clearing of
the cells between (with the piece test for the cells the first test leaves), the fine scan of
each bracket cell and its neighbour, a vectorised Newton solve of the Hermite polynomial, and
**one** level-function call for the probes of all brackets. Rows it cannot settle (no
admissible coarse point, a cell not cleared, probes that do not bracket the boundary tightly)
are returned as not found, for the general path.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.governor.hermite import _OFFSETS, _PIECES

__all__ = ["project_batch"]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)
#: the first probes around a model root, in units of u = 2 eps s
_NEAR = np.arange(-4.0, 5.0)
#: the exponents of the Hermite polynomial's slope, ``k c_k t^(k-1)``
_DEGREES = np.arange(1.0, 7.0)


def _piece_test(
    grid: FloatArray, lip: FloatArray, q: float, rn: float, e_a: FloatArray, e_b: FloatArray, cells: Any
) -> NDArray[np.bool_]:
    """The piece test of :meth:`FineTable._clearer` for cells of ``grid`` (ends' ``e`` given)."""
    a, b = grid[cells][:, None], grid[cells + 1][:, None]
    c0, c1 = a + (b - a) * _PIECES[:-1], a + (b - a) * _PIECES[1:]
    Lc = lip[cells][:, None]
    m = np.maximum(e_a[:, None] - Lc * (c1 - a), e_b[:, None] - Lc * (b - c0))
    dq = np.maximum(0.0, np.maximum(c0 - rn, rn - c1))
    return np.all(np.maximum(m, 0.0) ** 2 + q * dq**2 > 1.0 + 1e-9, axis=1)


def _cleared(
    ft: Any,
    xt: FloatArray,
    xPx: FloatArray,
    e: FloatArray,
    simple: NDArray[np.bool_],
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
) -> NDArray[np.bool_]:
    """Per row: are the coarse cells ``lo..hi-1`` cleared? (first test, piece test, then both
    tests on the cell's fine cells, as :meth:`FineTable._clearer`)"""
    t = np.arange(simple.shape[1])
    need = (t >= lo[:, None]) & (t < hi[:, None]) & ~simple
    rows, cells = np.nonzero(need)
    ok = np.ones(e.shape[0], bool)
    if rows.size:
        ok[rows[~_cells_cleared(ft, xt, xPx, rows, cells, e[rows, cells], e[rows, cells + 1])]] = False
    return ok


def _cells_cleared(
    ft: Any,
    xt: FloatArray,
    xPx: FloatArray,
    rows: NDArray[np.int64],
    cells: NDArray[np.int64],
    e_a: FloatArray,
    e_b: FloatArray,
) -> NDArray[np.bool_]:
    """Per pair (row, coarse cell) that the first test leaves: is the cell cleared for that row's
    state? Cleared if the piece test clears the coarse cell or if each of its fine cells passes the
    first or the piece test (:meth:`FineTable._clearer`); ``e_a``, ``e_b``: ``||xt - xt*||_P`` of
    the row's state at the cell's ends (as the lane computes them from the tabulated level).

    The fine cells' first test runs first (next to the admissible set it clears nearly every such
    cell, where the coarse piece test mostly fails), the coarse piece test on the pairs it leaves,
    and the fine piece test on the fine cells still left: the same disjunction, so the same
    answer per pair as in the order of :meth:`FineTable._clearer`.
    """
    tab = ft.table
    F = ft.F
    idx = cells[:, None] * F + np.arange(F + 1)  # the coarse cells' fine points
    Lf = np.take(ft.Cf, idx) - np.einsum("pkn,pn->pk", np.take(ft.G2f, idx, axis=0), xt[rows])
    Lf += xPx[rows][:, None]
    ef = np.sqrt(np.maximum(Lf - np.take(ft.qf, idx), 0.0))
    fc = idx[:, :-1]  # fine cells
    bad = (ef[:, :-1] + ef[:, 1:] - np.take(ft.lipw_f, fc)) <= np.take(ft.thr2_f, fc)
    clear = ~bad.any(1)
    rest = np.flatnonzero(~clear)
    if rest.size == 0:
        return clear
    piece = _piece_test(tab.rho, tab.lip, tab.q, tab.rn, e_a[rest], e_b[rest], cells[rest])
    clear[rest[piece]] = True
    still = rest[~piece]
    if still.size:
        p, k = np.nonzero(bad[still])
        es, fs = ef[still], fc[still]
        fine_ok = _piece_test(ft.phi, ft.lip_f, tab.q, tab.rn, es[p, k], es[p, k + 1], fs[p, k])
        ok = np.ones(still.size, bool)
        ok[p[~fine_ok]] = False
        clear[still] = ok
    return clear


def _cleared_rows(
    ft: Any,
    xt: FloatArray,
    xPx: FloatArray,
    e: FloatArray,
    simple: NDArray[np.bool_],
    bad: NDArray[np.int64],
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    use: NDArray[np.bool_],
) -> NDArray[np.bool_]:
    """:func:`_cleared` for the rows in ``use``, run only where the first test leaves a cell of
    ``lo..hi-1`` (``bad``: the running count of such cells per row)."""
    m, K = bad.shape
    rows = np.arange(m)
    a = np.minimum(np.maximum(lo, 0), K - 1)
    b = np.maximum(np.minimum(np.maximum(hi, 0), K - 1), a)
    ok = np.ones(m, bool)
    need = np.flatnonzero(use & (bad[rows, b] > bad[rows, a]))
    if need.size:
        ok[need] = _cleared(ft, xt[need], xPx[need], e[need], simple[need], lo[need], hi[need])
    return ok


def project_batch(ft: Any, xt: FloatArray, r: FloatArray) -> tuple[FloatArray, NDArray[np.bool_], FloatArray]:
    """``(r_hat, found, level)`` for rows ``xt`` (m, n) whose requests ``r`` (m,) are not admissible."""
    tab = ft.table
    target = tab.gov._target
    m = xt.shape[0]
    g, K = tab.rho, tab.rho.size
    rc = np.minimum(np.maximum(r, tab.lo), tab.hi)
    xPx = ((xt @ tab.P) * xt).sum(1)
    L = ft.C[None] - xt @ ft.G2.T + xPx[:, None]
    feas = L <= target
    e = np.sqrt(np.maximum(L - tab.qterm, 0.0))
    simple = (e[:, :-1] + e[:, 1:] - tab.lip * np.diff(g)) > ft.thr2
    out = np.full(m, np.nan)
    level = np.full(m, np.nan)
    found = np.zeros(m, bool)
    fail = ~feas.any(1)
    rows = np.arange(m)
    nl = np.searchsorted(g, rc, side="left")  # table points < rc
    cr = np.searchsorted(g, rc, side="right") - 1  # the last table point <= rc
    # the clipped request itself, a table point admissible on the table: the range's ends
    at = np.minimum(nl, K - 1)
    exact = (g[at] == rc) & feas[rows, at] & ~fail
    # nearest admissible table point left of rc (index < nl) and right of it (index > cr)
    idx = np.arange(K)
    last = np.maximum.accumulate(np.where(feas, idx, -1), axis=1)
    il = np.where(nl > 0, last[rows, np.maximum(nl - 1, 0)], -1)
    first = np.minimum.accumulate(np.where(feas, idx, K)[:, ::-1], axis=1)[:, ::-1]
    ir = np.where(cr + 1 < K, first[rows, np.minimum(cr + 1, K - 1)], K)
    d_l = np.where(il >= 0, r - g[np.maximum(il, 0)], np.inf)
    d_r = np.where(ir < K, g[np.minimum(ir, K - 1)] - r, np.inf)
    b_l = np.where(il >= 0, np.minimum(g[np.minimum(il + 1, K - 1)], rc), np.nan)
    b_r = np.where(ir < K, np.maximum(g[np.maximum(ir - 1, 0)], rc), np.nan)
    use_l = ~exact & ~fail & (il >= 0) & (r - b_l < d_r)
    use_r = ~exact & ~fail & (ir < K) & (b_r - r < d_l)
    bad = np.zeros((m, K), np.int64)  # bad[:, k]: cells < k the first test leaves
    np.cumsum(~simple, axis=1, out=bad[:, 1:])
    fail |= use_l & ~_cleared_rows(ft, xt, xPx, e, simple, bad, il + 2, nl, use_l)
    fail |= use_r & ~_cleared_rows(ft, xt, xPx, e, simple, bad, np.maximum(cr, 0), ir - 2, use_r)
    use_l &= ~fail
    use_r &= ~fail
    # brackets: (row, coarse cell, direction +1: r right of the admissible end)
    br_rows = np.concatenate([np.flatnonzero(use_l), np.flatnonzero(use_r)])
    br_cell = np.concatenate([il[use_l], ir[use_r] - 1])
    br_dir = np.concatenate([np.ones(int(use_l.sum()), np.int64), -np.ones(int(use_r.sum()), np.int64)])
    ex_rows = np.flatnonzero(exact)
    rho_m, b_row, b_dir, dropped = _brackets_to_roots(ft, xt, r, rc, br_rows, br_cell, br_dir, target)
    fail[dropped] = True  # a bracket without a root: its side is undecided, so is the row
    # one level-function call: the exact end points and every bracket's first probes (the model
    # root -+ 4 u); the brackets these do not settle get the wide probe set in a second call
    u = 2.0 * _EPS * tab.scale
    pr = np.clip(rho_m[:, None] + b_dir[:, None] * u * _NEAR, tab.lo, tab.hi)
    n_ex = ex_rows.size
    pts = np.concatenate([rc[ex_rows], pr.ravel()])
    if pts.size:
        f = tab.fn.level(xt[np.concatenate([ex_rows, np.repeat(b_row, _NEAR.size)])], pts[:, None]) - target
        fe = f[:n_ex]
        ok = fe <= 0.0
        out[ex_rows[ok]], level[ex_rows[ok]], found[ex_rows[ok]] = rc[ex_rows[ok]], fe[ok] + target, True
        fail[ex_rows[~ok]] = True
        if b_row.size:
            done = _select(ft, pr, f[n_ex:].reshape(pr.shape), b_row, r, target, out, level, found)
            rest = np.flatnonzero(~done)
            if rest.size:
                pw = np.clip(rho_m[rest, None] + b_dir[rest, None] * u * _OFFSETS, tab.lo, tab.hi)
                fw = tab.fn.level(xt[np.repeat(b_row[rest], _OFFSETS.size)], pw.reshape(-1, 1)) - target
                done_w = _select(ft, pw, fw.reshape(pw.shape), b_row[rest], r, target, out, level, found)
                fail[b_row[rest[~done_w]]] = True
    found &= ~fail
    return out, found, level


def _brackets_to_roots(
    ft: Any,
    xt: FloatArray,
    r: FloatArray,
    rc: FloatArray,
    rows: NDArray[np.int64],
    cell: NDArray[np.int64],
    direction: NDArray[np.int64],
    target: float,
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Fine scan and model root per bracket; returns the model roots of the brackets it could
    solve, their rows and directions, and the rows of the brackets it could not."""
    tab = ft.table
    F, phi = ft.F, ft.phi
    nb = rows.size
    if nb == 0:
        return np.zeros(0), rows, direction, rows
    # fine window: 2F + 1 points covering the bracket cell and its neighbour towards r
    start = np.where(direction > 0, cell * F, np.maximum(cell - 1, 0) * F)
    idx = np.minimum(start[:, None] + np.arange(2 * F + 1), phi.size - 1)  # (nb, 2F+1)
    # the expanded form of the table's level (only to locate the crossing fine cell)
    xr = xt[rows]
    lev = ft.Cf[idx] - np.einsum("pkn,pn->pk", ft.G2f[idx], xr) + ((xr @ tab.P) * xr).sum(1)[:, None]
    pos = phi[idx]
    rr = r[rows][:, None]
    side = np.where(direction[:, None] > 0, pos < rr, pos > rr)  # the admissible side of r
    inside = (tab.lo < r[rows]) & (r[rows] < tab.hi)
    side |= ~inside[:, None]
    a_end = np.where(direction > 0, tab.rho[cell], tab.rho[np.minimum(cell + 1, tab.rho.size - 1)])
    side &= np.where(direction[:, None] > 0, pos >= a_end[:, None], pos <= a_end[:, None])
    ok = (lev <= target) & side
    # scan from the request's side: +1 scans from the high end
    order = np.where(direction[:, None] > 0, np.arange(2 * F, -1, -1), np.arange(2 * F + 1))
    ok_o = np.take_along_axis(ok, order, 1)
    side_o = np.take_along_axis(side, order, 1)
    k = np.argmax(ok_o, axis=1)
    first_side = np.argmax(side_o, axis=1)  # the first point on the admissible side
    good = ok_o[np.arange(nb), k]
    a_pos = order[np.arange(nb), k]
    a_f = idx[np.arange(nb), a_pos]
    # a_f is the first admissible fine point; its predecessor (towards r) is inadmissible unless
    # a_f is the first point on the admissible side (then r itself bounds the crossing)
    at_r = k == first_side
    good &= ~(at_r & ~inside)
    i = np.where(direction > 0, a_f, a_f - 1)
    good &= (i >= 0) & (i < phi.size - 1)
    i = np.minimum(np.maximum(i, 0), phi.size - 2)
    h = phi[i + 1] - phi[i]
    t_r = np.where(at_r, (r[rows] - phi[i]) / h, np.nan)
    t = _newton(ft, xt[rows], i, direction > 0, t_r, target, good)
    good &= np.isfinite(t)
    rho_m = phi[i] + np.where(good, t, 0.0) * h
    return rho_m[good], rows[good], direction[good], rows[~good]


def _newton(
    ft: Any,
    xt: FloatArray,
    i: NDArray[np.int64],
    adm_left: NDArray[np.bool_],
    t_r: FloatArray,
    target: float,
    good: NDArray[np.bool_],
) -> FloatArray:
    """Root of the Hermite polynomial ``p(t) = target`` per bracket (vectorised, safeguarded).

    The bracket ends ``(ta, tb)`` and their values ``(fa, fb)`` are kept as rows of ``(2, nb)``
    arrays and updated together (masked copies); every element sees the same floating-point
    operations, in the same order, as in the two-array form (``tests/test_governor_batch.py``).
    """
    P = ft.table.P
    d = xt - np.take(ft.Sf, i, axis=0)
    pa = np.einsum("bkn,bn->bk", np.take(ft.Pa, i, axis=0), d)
    c = np.take(ft.coef, i, axis=0)
    c[:, 0] += ((d @ P) * d).sum(1) - target
    c[:, 1:4] -= 2.0 * pa
    nb = c.shape[0]

    # the value and the slope in one Horner pass over (2, nb): p and p' (its degree-5 coefficients
    # padded with a zero) evaluated together
    H = np.empty((7, 2, nb))
    H[:, 0] = c[:, ::-1].T  # c6 .. c0
    H[0, 1] = 0.0
    H[1:, 1] = (c[:, 1:] * _DEGREES).T[::-1]  # 6 c6 .. c1
    Hv = H[:, 0]

    def p(t: FloatArray, G: FloatArray = H) -> FloatArray:
        v = G[0] * t
        v += G[1]
        for k in range(2, 7):
            v *= t
            v += G[k]
        return v  # with H: v[0] = p(t), v[1] = p'(t); with Hv and t (2, nb): p at both rows of t

    h = np.take(ft.phi, i + 1) - np.take(ft.phi, i)
    tol = 0.25 * _EPS * ft.table.scale / h  # a quarter ulp of rho on the reference's scale
    T = np.empty((2, nb))  # the bracket (ta, tb)
    T[0] = np.where(adm_left, 0.0, 1.0)
    T[1] = np.where(np.isfinite(t_r), t_r, np.where(adm_left, 1.0, 0.0))
    FB = p(T, Hv)  # (fa, fb)
    ok = good & (FB[0] <= 0.0) & (FB[1] > 0.0)
    ta, tb, fa, fb = T[0], T[1], FB[0], FB[1]  # views: they follow T and FB
    M = np.empty((2, nb), bool)  # (adm, ~adm)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ok, ta + (tb - ta) * fa / (fa - fb), 0.5)
        done = ~ok
        # safeguarded Newton on a shrinking bracket (Illinois for the secant fallback) until the
        # step is below a quarter ulp of rho: on most fine cells the model is nearly linear and
        # this stops after 2-3 steps; a plain fixed number of clamped steps left a bracket
        # unconverged on an adversarial certificate (session-7 review) and lost the closest answer
        for _ in range(12):
            v, dv = p(t)
            done |= v == 0.0  # the root itself (in floating point)
            np.less_equal(v, 0.0, out=M[0])  # the admissible end moves to t
            np.logical_not(M[0], out=M[1])
            FB *= 0.5  # fa = v if adm else fa / 2; fb = fb / 2 if adm else v (Illinois)
            np.copyto(FB, v, where=M)
            np.copyto(T, t, where=M)  # ta = t if adm; tb = t if not
            lo_t, hi_t = np.minimum(ta, tb), np.maximum(ta, tb)
            tn = t - v / dv
            sec = ta + (tb - ta) * fa / (fa - fb)
            tn = np.where((tn > lo_t) & (tn < hi_t), tn, sec)
            tn = np.where(done, t, np.where((tn > lo_t) & (tn < hi_t), tn, 0.5 * (ta + tb)))
            done |= np.abs(tn - t) <= tol
            t = tn
            if done.all():
                break
    return np.where(ok, t, np.nan)


def _select(
    ft: Any,
    probes: FloatArray,
    f: FloatArray,
    rows: NDArray[np.int64],
    r: FloatArray,
    target: float,
    out: FloatArray,
    level: FloatArray,
    found: NDArray[np.bool_],
) -> NDArray[np.bool_]:
    """Per bracket the admissible probe closest to r next to an inadmissible one (ulps apart);
    the closer of a row's brackets wins. Returns which brackets were settled."""
    scale = ft.table.scale
    nb, n = probes.shape
    adm = f <= 0.0
    k = np.where(adm.any(1), n - 1 - np.argmax(adm[:, ::-1], axis=1), -1)
    kk = np.clip(k, 0, n - 2)
    a = probes[np.arange(nb), kk]
    b = probes[np.arange(nb), kk + 1]
    tight = np.abs(b - a) <= 4 * _EPS * np.maximum(np.maximum(np.abs(a), np.abs(b)), scale)
    ok = (k >= 0) & (k < n - 1) & tight
    j = np.flatnonzero(ok)
    if j.size:
        _keep_closest(rows[j], a[j], f[j, kk[j]] + target, r, out, level, found)
    return ok


def _keep_closest(
    rr: NDArray[np.int64],
    aa: FloatArray,
    ff: FloatArray,
    r: FloatArray,
    out: FloatArray,
    level: FloatArray,
    found: NDArray[np.bool_],
) -> None:
    """Settled brackets ``(row rr, answer aa, level ff)``: per row the closest to ``r`` is kept
    when it is closer than what the row already has."""
    dd = np.abs(aa - r[rr])
    if rr.size < 2 or np.bincount(rr).max() <= 1:  # one bracket per row: no choice to make
        better = ~found[rr] | (dd < np.abs(out[rr] - r[rr]))
        rr, aa, ff = rr[better], aa[better], ff[better]
        out[rr], level[rr], found[rr] = aa, ff, True
        return
    order = np.lexsort((dd, rr))
    rr, aa, ff, dd = rr[order], aa[order], ff[order], dd[order]
    first = np.ones(rr.size, bool)
    first[1:] = rr[1:] != rr[:-1]
    rr, aa, ff, dd = rr[first], aa[first], ff[first], dd[first]
    better = ~found[rr] | (dd < np.abs(out[rr] - r[rr]))
    rr, aa, ff = rr[better], aa[better], ff[better]
    out[rr], level[rr], found[rr] = aa, ff, True
