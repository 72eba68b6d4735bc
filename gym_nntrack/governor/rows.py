"""The per-step lane of :mod:`gym_nntrack.governor.step`, batched over states (the vector governor).

:class:`RowsLane` holds :meth:`~RowsLane.project_rows` and its helpers; it is a base of
:class:`~gym_nntrack.governor.step.StepProjector`, whose tables it reads (the coarse and fine
grids, the bound). The rule and its proof are those of the single-state lane (module notes of
``step`` and ``bound``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.governor.batch import _NEAR, _cells_cleared, _keep_closest, _newton, _select
from gym_nntrack.governor.hermite import _OFFSETS

__all__ = ["RowsLane"]

FloatArray = NDArray[np.float64]
Side = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]


def _cleared_sides(
    lane: Any,
    xt: FloatArray,
    xPx: FloatArray,
    L: FloatArray,
    left: Side,
    right: Side,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Per row, are the coarse cells ``lo..hi-1`` of the left / right bracket ``(lo, hi, use)``
    cleared? ``L`` (m, K): the rows' levels at the coarse points.

    The cells of the used spans are listed as (row, cell) pairs; per pair the first test of
    :func:`~gym_nntrack.governor.batch._cleared` (``e_a + e_b - L_c w > thr2_c`` with
    ``e = sqrt(max(L - q, 0))`` at the cell's ends, the same operations per element as on the whole
    table), and the pairs it leaves go through :func:`~gym_nntrack.governor.batch._cells_cleared`;
    a side fails if one of its cells does. Only the spans' cells are computed, not the table's.
    """
    m = L.shape[0]
    K = L.shape[1]
    lo = np.maximum(np.concatenate([left[0], right[0]]), 0)
    hi = np.minimum(np.concatenate([left[1], right[1]]), K - 1)
    n = np.where(np.concatenate([left[2], right[2]]), np.maximum(hi - lo, 0), 0)
    ok = np.ones(2 * m, bool)  # left sides, then right sides
    total = int(n.sum())
    if total:
        side = np.repeat(np.arange(2 * m), n)  # the pair's (side, row): side // m, side % m
        first = np.cumsum(n) - n
        cells = np.arange(total) - np.repeat(first - lo, n)
        rows = side - m * (side >= m)
        at = rows * K + cells  # the cell's left end in L flattened (np.take reads C order)
        qc = lane.qc
        e_a = np.sqrt(np.maximum(np.take(L, at) - np.take(qc, cells), 0.0))
        e_b = np.sqrt(np.maximum(np.take(L, at + 1) - np.take(qc, cells + 1), 0.0))
        s = e_a + e_b
        s -= np.take(lane.lipwc, cells)
        p = np.flatnonzero(~(s > np.take(lane.thr2c, cells)))  # the pairs the first test leaves
        if p.size:
            clear = _cells_cleared(lane.fine, xt, xPx, rows[p], cells[p], e_a[p], e_b[p])
            ok[side[p[~clear]]] = False
    return ok[:m], ok[m:]


def _nearest_admissible(
    feas: NDArray[np.bool_],
    nl: NDArray[np.int64],
    cr: NDArray[np.int64],
    ranks: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.integer]],
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Per row of ``feas`` (m, K): the last admissible index ``< nl`` (-1 if none) and the first
    ``> cr`` (K if none), as the largest of ``k + 1`` and of ``K - k`` over the admissible ``k`` on
    each side (0: none); ``ranks`` = ``(k, k + 1, K - k)`` (:meth:`RowsLane._coarse_ranks`)."""
    k, up, down = ranks
    left = k < nl.astype(k.dtype)[:, None]  # (the indices fit k's type: nl, cr in -1 .. K)
    left &= feas
    right = k > cr.astype(k.dtype)[:, None]
    right &= feas
    il = (left * up).max(1).astype(np.int64) - 1
    ir = feas.shape[1] - (right * down).max(1).astype(np.int64)
    return il, ir


class RowsLane:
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
    _ranks: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.integer]]
    _gpad: FloatArray
    _steps: tuple[FloatArray, FloatArray]
    _padded: tuple[int, FloatArray, FloatArray, FloatArray]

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
        at = np.minimum(nl, K - 1)
        on = g[at] == rc  # rc is a coarse point
        cr = nl - 1 + on  # the last coarse point <= rc (g is strictly increasing)
        il, ir = _nearest_admissible(feas, nl, cr, self._coarse_ranks())
        fail = (il < 0) & (ir >= K)  # no admissible coarse point
        fail |= on & feas[rows, at]  # the range's end itself: the batched path
        gpad = self._coarse_padded()  # -inf, g, +inf: no bracket is infinitely far
        d_l = r - gpad[il + 1]
        d_r = gpad[ir + 1] - r
        # the bracket's nearest possible point (its values where there is no bracket are unused)
        b_l = np.minimum(g[np.minimum(il + 1, K - 1)], rc)
        b_r = np.maximum(g[np.maximum(ir - 1, 0)], rc)
        use_l = ~fail & (il >= 0) & (r - b_l < d_r)
        use_r = ~fail & (ir < K) & (b_r - r < d_l)
        # the coarse cells between: il+2 .. nl-1 (left bracket), cr .. ir-3 (right bracket)
        ok_l, ok_r = _cleared_sides(self, xt, xPx, L, (il + 2, nl, use_l), (np.maximum(cr, 0), ir - 2, use_r))
        fail |= (use_l & ~ok_l) | (use_r & ~ok_r)
        use_l &= ~fail
        use_r &= ~fail
        br = np.concatenate([np.flatnonzero(use_l), np.flatnonzero(use_r)])
        direction = np.ones(br.size, np.int64)
        direction[int(np.count_nonzero(use_l)) :] = -1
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

    def _coarse_ranks(self) -> tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.integer]]:
        """The coarse indices ``k``, ``k + 1`` and ``K - k`` (int16 when they fit: the products
        with the admissibility mask are the scan's widest arrays), built on first use."""
        got: Any = getattr(self, "_ranks", None)
        if got is None:
            k = np.arange(self.Kc, dtype=np.int16 if self.Kc < 2**15 - 1 else np.int64)
            got = self._ranks = (k, k + 1, self.Kc - k)
        return got

    def _coarse_padded(self) -> FloatArray:
        """The coarse grid between ``-inf`` and ``+inf`` (built on first use)."""
        got: Any = getattr(self, "_gpad", None)
        if got is None:
            got = self._gpad = np.concatenate([[-np.inf], self.g, [np.inf]])
        return got

    def _fine_steps(self) -> tuple[FloatArray, FloatArray]:
        """``C[i + 1] - C[i]`` and ``G2[i + 1] - G2[i]`` per fine cell (the same subtractions as
        per bracket, tabulated on first use)."""
        got: Any = getattr(self, "_steps", None)
        if got is None:
            got = self._steps = (self.C[1:] - self.C[:-1], self.G2[1:] - self.G2[:-1])
        return got

    def _fine_padded(self) -> tuple[int, FloatArray, FloatArray, FloatArray]:
        """``(pad, phi, C, G2)`` with ``pad = 2 F + 1`` NaN entries before and after the fine grid
        (a window starts at most ``2 F`` points off it), built on first use."""
        got: Any = getattr(self, "_padded", None)
        if got is None:
            pad = 2 * self.F + 1
            nan = np.full(pad, np.nan)
            G2n = np.full((pad, self.G2.shape[1]), np.nan)
            got = self._padded = (
                pad,
                np.concatenate([nan, self.phi, nan]),
                np.concatenate([nan, self.C, nan]),
                np.concatenate([G2n, self.G2, G2n]),
            )
        return got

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
        sgn = direction[:, None]
        pad, phi_p, C_p, G2_p = self._fine_padded()
        # window positions in the order seen from r (+1 brackets, r to the right, walk left), in
        # the padded tables: a position off the grid reads NaN, so it is neither on r's side nor
        # admissible (np.take raises for one off the padding, which the brackets never reach)
        pos = (start + pad)[:, None] - sgn * self._window
        at = np.take(phi_p, pos)
        # r's side of each point: at < r for +1, -at < -r (at > r) for -1 (the negations are exact)
        side = at * sgn < (r * direction)[:, None]
        # row gathers by np.take (the same values as fancy indexing, several times faster)
        Lw = np.take(C_p, pos) - np.einsum("pkn,pn->pk", np.take(G2_p, pos, axis=0), xt)
        adm = side & (Lw <= (self.target - xPx)[:, None])
        k = np.argmax(adm, axis=1)
        rows = np.arange(nb)
        ok = adm[rows, k]
        a_f = pos[rows, k] - pad
        # the predecessor towards r: an inadmissible fine point, or r itself (then r bounds the cell)
        kp = np.maximum(k - 1, 0)
        at_r = (k == 0) | ~side[rows, kp]
        i = a_f - (direction < 0)  # the crossing fine cell: a_f (+1) or a_f - 1 (-1)
        ok &= (i >= 0) & (i < K - 1)
        i = np.minimum(np.maximum(i, 0), K - 2)
        p0, p1 = np.take(phi, i), np.take(phi, i + 1)
        h = p1 - p0
        inside = (p0 < r) & (r < p1)
        ok &= ~at_r | inside  # r bounds the crossing only from inside that cell
        t_r = np.where(at_r, (r - p0) / h, np.nan)
        t = _newton(self.fine, xt, i, direction > 0, t_r, self.target, ok)
        ok &= np.isfinite(t)
        dC, dG2 = self._fine_steps()
        d_lev = np.take(dC, i) - np.einsum("pn,pn->p", np.take(dG2, i, axis=0), xt)
        return p0 + np.where(ok, t, 0.0) * h, ok, i, d_lev / h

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
        d = np.full(s.shape, np.inf)  # 4 mu / |slope| + gap where the slope is not zero
        np.divide(4.0 * bound.mu, s, out=d, where=s > 0.0)
        d += self.gap
        r_a = rho_m - direction * d
        r_b = rho_m + direction * d
        rows = xt[br]
        nb = br.size  # both points of every bracket in one call
        both = np.concatenate([r_a, r_b])
        lo, up = bound.enclose_rows(np.concatenate([rows, rows]), both, np.concatenate([cell, cell]))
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
