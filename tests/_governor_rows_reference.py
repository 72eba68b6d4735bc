"""The batched lane as it was before the session-8 rewrite (commit ``bd898dd``), frozen as the
oracle of ``tests/test_governor_rows.py``: ``gym_nntrack/governor/rows.py`` and the functions of
``gym_nntrack/governor/batch.py`` it used, verbatim (imports and the class name aside). The
rewrite must return the same ``(r_hat, found, level)`` bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.governor.hermite import _OFFSETS
from gym_nntrack.governor.step import StepProjector

FloatArray = NDArray[np.float64]
Side = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]
_EPS = float(np.finfo(np.float64).eps)
_NEAR = np.arange(-4.0, 5.0)


def _piece_test(
    grid: FloatArray, lip: FloatArray, q: float, rn: float, e_a: FloatArray, e_b: FloatArray, cells: Any
) -> NDArray[np.bool_]:
    """The piece test of :meth:`FineTable._clearer` for cells of ``grid`` (ends' ``e`` given)."""
    from gym_nntrack.governor.hermite import _PIECES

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
    tab = ft.table
    t = np.arange(simple.shape[1])
    need = (t >= lo[:, None]) & (t < hi[:, None]) & ~simple
    rows, cells = np.nonzero(need)
    ok = np.ones(e.shape[0], bool)
    if rows.size == 0:
        return ok
    good = _piece_test(tab.rho, tab.lip, tab.q, tab.rn, e[rows, cells], e[rows, cells + 1], cells)
    rows, cells = rows[~good], cells[~good]
    if rows.size == 0:
        return ok
    F = ft.F
    idx = cells[:, None] * F + np.arange(F + 1)  # fine points of each remaining coarse cell
    Lf = ft.Cf[idx] - np.einsum("pkn,pn->pk", ft.G2f[idx], xt[rows]) + xPx[rows][:, None]
    ef = np.sqrt(np.maximum(Lf - ft.qf[idx], 0.0))
    fc = idx[:, :-1]  # fine cells
    bad = (ef[:, :-1] + ef[:, 1:] - ft.lipw_f[fc]) <= ft.thr2_f[fc]
    p, k = np.nonzero(bad)
    if p.size:
        fine_ok = _piece_test(ft.phi, ft.lip_f, tab.q, tab.rn, ef[p, k], ef[p, k + 1], fc[p, k])
        ok[rows[p[~fine_ok]]] = False
    return ok


def _newton(
    ft: Any,
    xt: FloatArray,
    i: NDArray[np.int64],
    adm_left: NDArray[np.bool_],
    t_r: FloatArray,
    target: float,
    good: NDArray[np.bool_],
) -> FloatArray:
    """Root of the Hermite polynomial ``p(t) = target`` per bracket (vectorised, safeguarded)."""
    P = ft.table.P
    d = xt - ft.Sf[i]
    pa = np.einsum("bkn,bn->bk", ft.Pa[i], d)
    c = ft.coef[i].copy()
    c[:, 0] += ((d @ P) * d).sum(1) - target
    c[:, 1:4] -= 2.0 * pa

    # the value and the slope in one Horner pass over (2, nb): p and p' (its degree-5 coefficients
    # padded with a zero) evaluated together
    H = np.empty((7, 2, c.shape[0]))
    H[:, 0] = c[:, ::-1].T  # c6 .. c0
    H[0, 1] = 0.0
    H[1:, 1] = (c[:, 1:] * np.arange(1.0, 7.0)).T[::-1]  # 6 c6 .. c1

    def p(t: FloatArray) -> FloatArray:
        v = H[0] * t
        v += H[1]
        for k in range(2, 7):
            v *= t
            v += H[k]
        return v  # v[0] = p(t), v[1] = p'(t)

    h = ft.phi[i + 1] - ft.phi[i]
    tol = 0.25 * _EPS * ft.table.scale / h  # a quarter ulp of rho on the reference's scale
    ta = np.where(adm_left, 0.0, 1.0)
    tb = np.where(np.isfinite(t_r), t_r, np.where(adm_left, 1.0, 0.0))
    fa, fb = p(ta)[0], p(tb)[0]
    ok = good & (fa <= 0.0) & (fb > 0.0)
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
            adm = v <= 0.0
            fa, fb = np.where(adm, v, 0.5 * fa), np.where(adm, 0.5 * fb, v)
            ta, tb = np.where(adm, t, ta), np.where(adm, tb, t)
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
    order = np.lexsort((dd, rr))
    rr, aa, ff, dd = rr[order], aa[order], ff[order], dd[order]
    first = np.ones(rr.size, bool)
    first[1:] = rr[1:] != rr[:-1]
    rr, aa, ff, dd = rr[first], aa[first], ff[first], dd[first]
    better = ~found[rr] | (dd < np.abs(out[rr] - r[rr]))
    rr, aa, ff = rr[better], aa[better], ff[better]
    out[rr], level[rr], found[rr] = aa, ff, True


def _cleared_sides(
    ft: Any,
    xt: FloatArray,
    xPx: FloatArray,
    e: FloatArray,
    simple: NDArray[np.bool_],
    bad: NDArray[np.int64],
    left: Side,
    right: Side,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """:func:`~gym_nntrack.governor.batch._cleared_rows` of both sides' cells ``(lo, hi, use)`` in
    one call of :func:`~gym_nntrack.governor.batch._cleared` (which treats each row on its own):
    per row, are the coarse cells ``lo..hi-1`` of the left / right bracket cleared?"""
    m, K = bad.shape
    rows = np.arange(m)
    need = []
    for lo, hi, use in (left, right):
        a = np.minimum(np.maximum(lo, 0), K - 1)
        b = np.maximum(np.minimum(np.maximum(hi, 0), K - 1), a)
        need.append(np.flatnonzero(use & (bad[rows, b] > bad[rows, a])))
    ok_l, ok_r = np.ones(m, bool), np.ones(m, bool)
    both = np.concatenate(need)
    if both.size:
        lo = np.concatenate([left[0][need[0]], right[0][need[1]]])
        hi = np.concatenate([left[1][need[0]], right[1][need[1]]])
        res = _cleared(ft, xt[both], xPx[both], e[both], simple[both], lo, hi)
        ok_l[need[0]], ok_r[need[1]] = res[: need[0].size], res[need[0].size :]
    return ok_l, ok_r


class FrozenRowsLane:
    """:meth:`project_rows`: the lane for many states (attributes set by ``StepProjector``)."""

    fine: Any
    fn: Any
    bound: Any
    P: FloatArray
    phi: FloatArray
    K: int
    F: int
    lo: float
    hi: float
    C: FloatArray
    G2: FloatArray
    g: FloatArray
    Kc: int
    Cc: FloatArray
    G2cT: FloatArray
    qc: FloatArray
    lipwc: FloatArray
    thr2c: FloatArray
    target: float
    u: float
    gap: float
    delta_max: float
    bound_rows: int
    _window: NDArray[np.int64]

    def project_rows(self, xt: FloatArray, r: FloatArray) -> tuple[FloatArray, NDArray[np.bool_], FloatArray]:
        """The lane for rows ``xt`` (m, n), requests ``r`` (m,) out of reach: ``(r_hat, found, level)``.

        The same rule as :meth:`project`, batched: the brackets on the coarse table (the nearest
        admissible table point on each side of ``r``), every coarse cell between them and ``r``
        cleared by the first bound test except the one next to the bracket, whose fine points
        (and the bracket cell's) are scanned; the Hermite root per bracket and one level call on
        the probes around the roots (a second, wider one for the brackets the first leaves).
        Rows it does not settle (``found`` False) go to :func:`~gym_nntrack.governor.batch.project_batch`.
        """
        m = r.size
        K, g, F = self.Kc, self.g, self.F
        rows = np.arange(m)
        xPx = (np.dot(xt, self.P) * xt).sum(1)
        L = np.dot(xt, self.G2cT)
        np.subtract(self.Cc, L, out=L)
        L += xPx[:, None]  # the level at every coarse point
        feas = L <= self.target
        rc = np.minimum(np.maximum(r, self.lo), self.hi)
        nl = np.searchsorted(g, rc, side="left")  # coarse points < rc
        cr = np.searchsorted(g, rc, side="right") - 1  # the last coarse point <= rc
        idx = np.arange(K)
        # the last admissible coarse point < rc (index < nl) and the first > rc (index > cr)
        left = feas & (idx < nl[:, None])
        il = np.where(left.any(1), K - 1 - np.argmax(left[:, ::-1], axis=1), -1)
        right = feas & (idx > cr[:, None])
        ir = np.where(right.any(1), np.argmax(right, axis=1), K)
        at = np.minimum(nl, K - 1)
        fail = (il < 0) & (ir >= K)  # no admissible coarse point
        fail |= (g[at] == rc) & feas[rows, at]  # the range's end itself: the batched path
        d_l = np.where(il >= 0, r - g[np.maximum(il, 0)], np.inf)
        d_r = np.where(ir < K, g[np.minimum(ir, K - 1)] - r, np.inf)
        b_l = np.where(il >= 0, np.minimum(g[np.minimum(il + 1, K - 1)], rc), np.nan)
        b_r = np.where(ir < K, np.maximum(g[np.maximum(ir - 1, 0)], rc), np.nan)
        use_l = ~fail & (il >= 0) & (r - b_l < d_r)
        use_r = ~fail & (ir < K) & (b_r - r < d_l)
        # the coarse cells between: il+2 .. nl-1 (left bracket), cr .. ir-3 (right bracket)
        e = L - self.qc
        np.maximum(e, 0.0, out=e)
        np.sqrt(e, out=e)
        s = e[:, :-1] + e[:, 1:]
        s -= self.lipwc
        simple = s > self.thr2c
        bad = np.zeros((m, K), np.int64)  # bad[:, k]: cells < k the first test leaves
        np.cumsum(~simple, axis=1, out=bad[:, 1:])
        fine = self.fine
        ok_l, ok_r = _cleared_sides(
            fine, xt, xPx, e, simple, bad, (il + 2, nl, use_l), (np.maximum(cr, 0), ir - 2, use_r)
        )
        fail |= (use_l & ~ok_l) | (use_r & ~ok_r)
        use_l &= ~fail
        use_r &= ~fail
        br = np.concatenate([np.flatnonzero(use_l), np.flatnonzero(use_r)])
        direction = np.concatenate(
            [np.ones(int(use_l.sum()), np.int64), -np.ones(int(use_r.sum()), np.int64)]
        )
        # the fine window: the bracket's coarse cell and the one next to it, from r's side
        start = np.concatenate([(il[use_l] + 2) * F, (ir[use_r] - 2) * F])
        out, level, found = np.full(m, np.nan), np.full(m, np.nan), np.zeros(m, bool)
        if br.size == 0:
            return out, found, level
        rho_m, ok, cell, slope = self._window_roots(xt[br], xPx[br], r[br], start, direction)
        fail[br[~ok]] = True
        br, rho_m, direction, cell, slope = br[ok], rho_m[ok], direction[ok], cell[ok], slope[ok]
        if self.bound is not None and br.size:
            keep = ~self._decide_rows(xt, r, br, rho_m, direction, cell, slope, out, level, found)
            br, rho_m, direction = br[keep], rho_m[keep], direction[keep]
        self._check_rows(xt, r, br, rho_m, direction, out, level, found, fail)
        found &= ~fail
        return out, found, level

    def _window_roots(
        self,
        xt: FloatArray,
        xPx: FloatArray,
        r: FloatArray,
        start: NDArray[np.int64],
        direction: NDArray[np.int64],
    ) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.int64], FloatArray]:
        """Per bracket: the first admissible fine point of its window seen from ``r``, the crossing
        fine cell next to it, and the Hermite root there; ``ok`` False where that fails. Also the
        crossing cell and the level's slope across it (the fine points' levels, for the bound)."""
        phi, K = self.phi, self.K
        nb = r.size
        # window positions in the order seen from r: +1 brackets (r to the right) walk left
        pos = np.where(direction[:, None] > 0, start[:, None] - self._window, start[:, None] + self._window)
        valid = (pos >= 0) & (pos < K)
        pos = np.minimum(np.maximum(pos, 0), K - 1)
        at = phi[pos]
        side = valid & np.where(direction[:, None] > 0, at < r[:, None], at > r[:, None])
        Lw = self.C[pos] - np.einsum("pkn,pn->pk", self.G2[pos], xt)
        adm = side & (Lw <= (self.target - xPx)[:, None])
        k = np.argmax(adm, axis=1)
        rows = np.arange(nb)
        ok = adm[rows, k]
        a_f = pos[rows, k]
        # the predecessor towards r: an inadmissible fine point, or r itself (then r bounds the cell)
        kp = np.maximum(k - 1, 0)
        at_r = (k == 0) | ~side[rows, kp]
        i = np.where(direction > 0, a_f, a_f - 1)
        ok &= (i >= 0) & (i < K - 1)
        i = np.minimum(np.maximum(i, 0), K - 2)
        h = phi[i + 1] - phi[i]
        inside = (phi[i] < r) & (r < phi[i + 1])
        ok &= ~at_r | inside  # r bounds the crossing only from inside that cell
        t_r = np.where(at_r, (r - phi[i]) / h, np.nan)
        t = _newton(self.fine, xt, i, direction > 0, t_r, self.target, ok)
        ok &= np.isfinite(t)
        d_lev = (self.C[i + 1] - self.C[i]) - np.einsum("pn,pn->p", self.G2[i + 1] - self.G2[i], xt)
        return phi[i] + np.where(ok, t, 0.0) * h, ok, i, d_lev / h

    def _decide_rows(
        self,
        xt: FloatArray,
        r: FloatArray,
        br: NDArray[np.int64],
        rho_m: FloatArray,
        direction: NDArray[np.int64],
        cell: NDArray[np.int64],
        slope: FloatArray,
        out: FloatArray,
        level: FloatArray,
        found: NDArray[np.bool_],
    ) -> NDArray[np.bool_]:
        """:meth:`_decide` of the brackets ``br`` at once (one try each, no widening); returns
        which brackets the bound settled (their answers enter ``out`` / ``level`` / ``found``)."""
        bound = self.bound
        assert bound is not None
        s = np.abs(slope)
        with np.errstate(divide="ignore"):
            d = np.where(s > 0.0, 4.0 * bound.mu / s + self.gap, np.inf)
        r_a = rho_m - direction * d
        r_b = rho_m + direction * d
        rows = xt[br]
        nb = br.size  # both points of every bracket in one call
        both = np.concatenate([r_a, r_b])
        lo, up = bound.enclose_rows(np.concatenate([rows, rows]), both, np.tile(cell, 2))
        up_a, lo_b, up_b = up[:nb], lo[nb:], up[nb:]
        dec = (up_a <= self.target) & (lo_b > self.target) & (up_b <= 2.0) & (2.0 * d <= self.delta_max)
        if dec.any():
            _keep_closest(br[dec], r_a[dec], up_a[dec], r, out, level, found)
            self.bound_rows += int(dec.sum())
        return dec

    def _check_rows(
        self,
        xt: FloatArray,
        r: FloatArray,
        br: NDArray[np.int64],
        rho_m: FloatArray,
        direction: NDArray[np.int64],
        out: FloatArray,
        level: FloatArray,
        found: NDArray[np.bool_],
        fail: NDArray[np.bool_],
    ) -> None:
        """The level calls on the probes around the roots (near ones, then wide ones for the rest)."""
        if br.size == 0:
            return
        lo, hi = self.lo, self.hi
        step = direction[:, None] * self.u
        pr = np.minimum(np.maximum(rho_m[:, None] + step * _NEAR, lo), hi)
        f = self.fn.level(xt[np.repeat(br, _NEAR.size)], pr.reshape(-1, 1)) - self.target
        done = _select(self.fine, pr, f.reshape(pr.shape), br, r, self.target, out, level, found)
        rest = np.flatnonzero(~done)
        if rest.size:
            pw = np.minimum(np.maximum(rho_m[rest, None] + step[rest] * _OFFSETS, lo), hi)
            fw = self.fn.level(xt[np.repeat(br[rest], _OFFSETS.size)], pw.reshape(-1, 1)) - self.target
            done_w = _select(self.fine, pw, fw.reshape(pw.shape), br[rest], r, self.target, out, level, found)
            fail[br[rest[~done_w]]] = True


class FrozenLane(FrozenRowsLane, StepProjector):
    """:class:`StepProjector` with the frozen ``project_rows`` (and its helpers)."""
