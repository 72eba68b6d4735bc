"""Exact scalar projection (``n_r = 1``) of eq. (RG) on a table of ``xt*(r)`` built once.

This module holds the table and the *general* projection, which settles every row; the
per-step fast paths (:mod:`gym_nntrack.governor.hermite` for one state,
:mod:`gym_nntrack.governor.batch` for many) run first and leave to it only what they cannot
settle (:attr:`ReferenceGovernor.general_rows` counts those rows).

``xt*(r)`` depends on ``r`` only, so over the certified reference range ``[lo, hi]`` it is
tabulated once, when the governor is built: grid points ``rho_j`` (plus ``r_nom``), ``xt*(rho_j)``
and, per cell ``[rho_j, rho_{j+1}]``, a *sound* Lipschitz constant ``L_j`` of
``rho -> P^{1/2} xt*(rho)`` from an interval enclosure of ``d kappa / d rho`` on the cell
(:meth:`LevelFunction.derivative_enclosure`). A step is then

1. the level at every table point: one ``(K, n_xt)`` product with the state (no network);
2. the bracket facing the request: the admissible table point closest to ``r`` and its
   inadmissible neighbour towards ``r``; every cell between ``r`` and that bracket must be
   *cleared* by the bound: with ``e = ||xt - xt*||_P`` at its ends, a cell of width ``w``
   holds no admissible point when ``(e_a + e_b - L_j w) / 2 > sqrt(1 - Q dist(r_nom, cell)^2)``
   (admissible needs ``||xt - xt*(rho)||_P <= sqrt(1 - Q (rho - r_nom)^2)``). Cells the bound
   cannot clear are subdivided with exact levels (``max_refine`` rounds of 8 pieces, closest to
   ``r`` first); what remains is counted in :attr:`ScalarTable.unresolved_cells`;
3. the refinement inside the one bracket cell: rounds of exact levels at the secant estimate
   and at geometrically spaced points around it (``x -+ 4^k eps s``), keeping the admissible
   end, until the bracket is ``<= 4 eps max(|rho|, s)`` wide (``s`` = the largest ``|r|`` of
   the range: a few ulps on the reference's scale).

The answer is the admissible end of the bracket, whose level was computed by the
certificate's level function and is ``<= 1 - h`` (the governor's accepted level).

*What is not excluded:* the cell touching the bracket's inadmissible end is not tested (next
to a boundary crossing no zeroth-order bound clears a cell), and a second crossing inside the
bracket cell itself; both are narrower than one table cell (the comparison with a dense grid in
the tests finds none on the test certificates).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ScalarTable"]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)
#: cells subdivided per refinement round (closest to r first), pieces each
_REFINE_CELLS = 32
_REFINE_PIECES = 8
_FRAC = np.linspace(0.0, 1.0, _REFINE_PIECES + 1)[1:-1]
#: probe offsets of one root round: x -+ 4^k eps s
_PROBE = 4.0 ** np.arange(28)
_ROOT_ROUNDS = 12


class ScalarTable:
    """Table of ``xt*(rho)`` over the certified range, and the projection that runs on it.

    Parameters
    ----------
    gov : ReferenceGovernor
        The governor (its level function, range, ``r_nom`` and accepted level).
    grid : int
        Table points over ``[lo, hi]`` (``r_nom`` is added).
    max_refine : int
        Refinement rounds of uncleared cells.
    """

    def __init__(self, gov: Any, grid: int, max_refine: int) -> None:
        fn = gov.fn
        self.gov, self.fn = gov, fn
        self.max_refine = int(max_refine)
        lo, hi, rn = float(gov._lo[0]), float(gov._hi[0]), float(gov._r_nom[0])
        self.lo, self.hi, self.rn = lo, hi, rn
        g = np.linspace(lo, hi, grid)
        if lo < rn < hi:  # r_nom a grid point; an interior point within a quarter cell gives way
            # (review: a midpoint 1.4e-17 from r_nom left a zero-width cell whose fine points coincide)
            near = (np.abs(g - rn) < 0.25 * (g[1] - g[0])) & (g > lo) & (g < hi)
            g = np.unique(np.append(g[~near], rn))
        self.rho = g
        self.S = fn.xt_star(g[:, None])  # (K, n_xt)
        self.P = fn.P
        self.q = float(fn.Q[0, 0])
        self.qterm = self.q * (g - rn) ** 2
        self.lip = self._cell_lipschitz(g)
        dq = np.maximum(0.0, np.maximum(g[:-1] - rn, rn - g[1:]))
        #: per cell: an admissible rho needs ||xt - xt*(rho)||_P <= thr
        self.thr = np.sqrt(np.minimum(np.maximum(1.0 - self.q * dq**2, 0.0), 1.0))
        self.scale = max(abs(lo), abs(hi), 1e-300)
        from gym_nntrack.governor.hermite import FineTable

        #: the fine Hermite table of the per-step fast path
        self.fine = FineTable(self)
        #: cells the bound could not clear at the finest refinement (cumulative)
        self.unresolved_cells = 0

    def _cell_lipschitz(self, g: FloatArray) -> FloatArray:
        """Sound ``L_j >= |P^{1/2}(xt*(a) - xt*(b))| / |a - b|`` for ``a, b`` in cell ``j``.

        ``d xt*/d rho = S0 + T dkappa/drho`` with ``dkappa/drho`` in the cell's enclosure
        ``[k_lo, k_hi]``; the norm is convex in ``dkappa``, so its maximum is at an end.
        """
        fn = self.fn
        k_lo, k_hi = fn.derivative_enclosure(g[:-1, None], g[1:, None])  # (K-1, n_u, 1)
        w, V = np.linalg.eigh(self.P)
        Ph = V @ np.diag(np.sqrt(np.maximum(w, 0.0))) @ V.T
        a = Ph @ fn.S0[:, 0]
        t = Ph @ fn.T  # (n_xt, n_u)
        if t.shape[1] == 1:
            lo_n = np.linalg.norm(a[None] + k_lo[:, 0, :] * t[:, 0][None], axis=1)
            hi_n = np.linalg.norm(a[None] + k_hi[:, 0, :] * t[:, 0][None], axis=1)
            L = np.maximum(lo_n, hi_n)
        else:  # n_u > n_r = 1 does not occur (n_u = n_r); a cruder bound keeps it sound
            kmax = np.maximum(np.abs(k_lo), np.abs(k_hi))[:, :, 0]
            L = np.linalg.norm(a) + np.linalg.norm(t, 2) * np.linalg.norm(kmax, axis=1)
        return L * (1.0 + 1e-9) + 1e-12

    # ------------------------------------------------------------- levels
    def _exact(self, xt: FloatArray, rho: FloatArray) -> FloatArray:
        """Level function minus the search target at ``rho`` (m, k) for rows ``xt`` (m, n)."""
        m, k = rho.shape
        rows = np.repeat(xt, k, axis=0)
        return self.fn.level(rows, rho.reshape(-1, 1)).reshape(m, k) - self.gov._target

    def _e2(self, xt: FloatArray, rho: FloatArray) -> FloatArray:
        """``||xt - xt*(rho)||_P^2`` at ``rho`` (m, k) (exact xt*, for refinement points)."""
        m, k = rho.shape
        e = np.repeat(xt, k, axis=0) - self.fn.xt_star(rho.reshape(-1, 1))
        return ((e @ self.P) * e).sum(-1).reshape(m, k)

    # ----------------------------------------------------------- projection
    def project(
        self, xt: FloatArray, r: FloatArray, lev_r: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Closest admissible references for rows ``xt`` (m, n), requests ``r`` (m,) not admissible.

        ``lev_r`` (m,) are the requests' levels. Returns ``(r_hat, found, level)``; where found,
        ``level`` is the level function's value at ``r_hat`` (``<= 1 - h``).
        """
        m = xt.shape[0]
        rc = np.minimum(np.maximum(r, self.lo), self.hi)
        K = self.rho.size
        D = xt[:, None, :] - self.S[None]
        e2g = ((D @ self.P) * D).sum(-1)  # (m, K)
        inside = rc == r
        e2r = np.where(inside, lev_r - self.q * (rc - self.rn) ** 2, 0.0)
        e2r = np.where(inside, e2r, e2g[np.arange(m), np.where(rc <= self.lo, 0, K - 1)])
        c = np.concatenate([np.broadcast_to(self.rho, (m, K)), rc[:, None]], axis=1)
        e2 = np.concatenate([e2g, e2r[:, None]], axis=1)
        order = np.argsort(c, axis=1, kind="stable")
        c, e2 = np.take_along_axis(c, order, 1), np.take_along_axis(e2, order, 1)
        rows = np.arange(m)
        exact, has_l, has_r = np.zeros(m, bool), np.zeros(m, bool), np.zeros(m, bool)
        ends = np.full((8, m), np.nan)  # la, lb, ra, rb and their table values level - target
        cur, r_cur, rc_cur = rows, r, rc
        for rnd in range(self.max_refine + 1):
            sel = self._select(c, e2, r_cur, rc_cur)
            cells, valid = sel["refine"]
            more = valid.any(axis=1) if rnd < self.max_refine else np.zeros(cur.size, bool)
            done = np.flatnonzero(~more)
            if done.size:
                self._settle(done, cur, c, e2, sel, exact, has_l, has_r, ends)
            if not more.any():
                break
            sub = np.flatnonzero(more)
            c, e2 = self._refine(xt[cur[sub]], c[sub], e2[sub], cells[sub], valid[sub])
            cur, r_cur, rc_cur = cur[sub], r_cur[sub], rc_cur[sub]
        return self._finish(xt, r, rc, exact, has_l, has_r, ends)

    def _settle(
        self,
        done: NDArray[np.int64],
        cur: NDArray[np.int64],
        c: FloatArray,
        e2: FloatArray,
        sel: dict[str, Any],
        exact: NDArray[np.bool_],
        has_l: NDArray[np.bool_],
        has_r: NDArray[np.bool_],
        ends: FloatArray,
    ) -> None:
        """Store the brackets of the rows whose search is settled."""
        k = c.shape[1]
        dr = cur[done]
        i_l, i_r, ex = sel["i_l"][done], sel["i_r"][done], sel["exact"][done]
        exact[dr], has_l[dr], has_r[dr] = ex, ~ex & (i_l >= 0), ~ex & (i_r < k)
        il, ir = np.minimum(np.maximum(i_l, 0), k - 2), np.minimum(np.maximum(i_r, 1), k - 1)
        cd, loc = c[done], np.arange(done.size)
        fd = e2[done] + self.q * (cd - self.rn) ** 2 - self.gov._target
        for n_, col in enumerate((il, il + 1, ir, ir - 1)):
            ends[n_, dr], ends[4 + n_, dr] = cd[loc, col], fd[loc, col]
        self.unresolved_cells += int(sel["n_uncleared"][done].sum())

    def _select(self, c: FloatArray, e2: FloatArray, r: FloatArray, rc: FloatArray) -> dict[str, Any]:
        """Brackets facing ``r`` on sorted candidate rows ``c`` (m, k), and the uncleared cells.

        Returns ``exact`` (``rc`` admissible on the table), ``j`` (index of ``rc``), ``i_l`` /
        ``i_r`` (nearest admissible candidate left / right of ``rc``; ``-1`` / ``k`` when none),
        ``n_uncleared`` and ``refine = (cells, valid)``: per row the (at most
        ``_REFINE_CELLS``) uncleared cells closest to ``r``, padded where ``valid`` is False.
        """
        m, k = c.shape
        q = self.q * (c - self.rn) ** 2
        feas = (e2 + q) <= self.gov._target
        idx = np.arange(k)
        rows = np.arange(m)
        j = np.count_nonzero(c < rc[:, None], axis=1)  # c[j] == rc (rc is a candidate)
        exact = feas[rows, j]
        left = feas & (idx < j[:, None])
        right = feas & (idx > j[:, None])
        i_l = np.where(left.any(1), k - 1 - np.argmax(left[:, ::-1], axis=1), -1)
        i_r = np.where(right.any(1), np.argmax(right, axis=1), k)
        best = np.minimum(
            np.where(i_l >= 0, r - c[rows, np.maximum(i_l, 0)], np.inf),
            np.where(i_r < k, c[rows, np.minimum(i_r, k - 1)] - r, np.inf),
        )
        lo_cell = np.where(i_l >= 0, i_l + 2, 0)  # cells (t, t+1) for lo_cell <= t < hi_cell
        hi_cell = np.where(i_r < k, i_r - 2, k - 1)
        t = idx[:-1]
        en = np.sqrt(np.maximum(e2, 0.0))
        c0, c1 = c[:, :-1], c[:, 1:]
        width = c1 - c0
        cell = np.clip(np.searchsorted(self.rho, 0.5 * (c0 + c1), side="right") - 1, 0, self.rho.size - 2)
        dq = np.maximum(0.0, np.maximum(c0 - self.rn, self.rn - c1))
        thr = np.sqrt(np.minimum(np.maximum(1.0 - self.q * dq**2, 0.0), 1.0))
        cleared = (en[:, :-1] + en[:, 1:] - self.lip[cell] * width) > 2.0 * thr * (1.0 + 1e-9) + 1e-12
        dist = np.maximum(0.0, np.maximum(c0 - r[:, None], r[:, None] - c1))
        relevant = (
            (~exact[:, None])
            & (t >= lo_cell[:, None])
            & (t < hi_cell[:, None])
            & ~cleared
            & (dist < best[:, None])
            & (width > 0)
        )
        n_unc = relevant.sum(1)
        if n_unc.any():
            key = np.where(relevant, dist, np.inf)
            cells = np.argsort(key, axis=1, kind="stable")[:, : min(_REFINE_CELLS, k - 1)]
            valid = np.take_along_axis(relevant, cells, axis=1)
        else:
            cells, valid = np.zeros((m, 0), np.int64), np.zeros((m, 0), bool)
        return {
            "exact": exact,
            "j": j,
            "i_l": i_l,
            "i_r": i_r,
            "n_uncleared": n_unc,
            "refine": (cells, valid),
        }

    def _refine(
        self, xt: FloatArray, c: FloatArray, e2: FloatArray, cells: FloatArray, valid: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Subdivide the selected cells of every row into ``_REFINE_PIECES`` (exact levels).

        Where ``valid`` is False (a row with fewer cells) the new points are copies of the
        row's first candidate with its value (no evaluation).
        """
        m = c.shape[0]
        n = int(valid.sum(axis=1).max())
        cells, valid = cells[:, :n], valid[:, :n]
        c0 = np.take_along_axis(c, cells, axis=1)
        c1 = np.take_along_axis(c, cells + 1, axis=1)
        new = (c0[..., None] + (c1 - c0)[..., None] * _FRAC).reshape(m, -1)
        vs = np.repeat(valid, _REFINE_PIECES - 1, axis=1)
        new = np.where(vs, new, c[:, :1])
        ne2 = np.where(vs, self._e2(xt, new), e2[:, :1])
        c2 = np.concatenate([c, new], axis=1)
        order = np.argsort(c2, axis=1, kind="stable")
        return np.take_along_axis(c2, order, 1), np.take_along_axis(np.concatenate([e2, ne2], 1), order, 1)

    # ----------------------------------------------------------------- root
    def _finish(
        self,
        xt: FloatArray,
        r: FloatArray,
        rc: FloatArray,
        exact: NDArray[np.bool_],
        has_l: NDArray[np.bool_],
        has_r: NDArray[np.bool_],
        ends: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Refine the brackets, keep the closest admissible end per row (exact levels only)."""
        m = xt.shape[0]
        la, lb, ra, rb, fla, flb, fra, frb = ends
        out = np.full(m, np.nan)
        level = np.full(m, np.nan)
        found = np.zeros(m, bool)
        ex = np.flatnonzero(exact)
        if ex.size:  # the clipped request itself is admissible on the table: check it
            f = self._exact(xt[ex], rc[ex, None])[:, 0]
            ok = f <= 0.0
            out[ex[ok]], level[ex[ok]], found[ex[ok]] = rc[ex[ok]], f[ok] + self.gov._target, True
            # a table point that the level function rejects: search from the next admissible one
            has_l[ex[~ok]] = has_r[ex[~ok]] = False
        upper = np.minimum(np.where(has_l, np.abs(la - r), np.inf), np.where(has_r, np.abs(ra - r), np.inf))
        keep_l = has_l & ~found & ((np.abs(lb - r) < upper) | (np.abs(la - r) == upper))
        keep_r = has_r & ~found & ((np.abs(rb - r) < upper) | (np.abs(ra - r) == upper))
        br = np.concatenate([np.flatnonzero(keep_l), np.flatnonzero(keep_r)])
        if br.size:
            a0 = np.concatenate([la[keep_l], ra[keep_r]])
            b0 = np.concatenate([lb[keep_l], rb[keep_r]])
            fa0 = np.concatenate([fla[keep_l], fra[keep_r]])
            fb0 = np.concatenate([flb[keep_l], frb[keep_r]])
            a, fa = self._root(xt[br], a0, b0, fa0, fb0)
            for i, ai, fi in zip(br.tolist(), a.tolist(), fa.tolist(), strict=True):
                if np.isfinite(fi) and (not found[i] or abs(ai - r[i]) < abs(out[i] - r[i])):
                    out[i], level[i], found[i] = ai, fi + self.gov._target, True
        return out, found, level

    def _root(
        self, xt: FloatArray, a: FloatArray, b: FloatArray, ta: FloatArray, tb: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Boundary in brackets ``[a, b]`` (``a`` admissible on the table, ``b`` not), batched.

        Rounds of exact levels at the secant estimate ``x`` (the bisection point when the
        secant is not available; the first round uses the table values ``ta``, ``tb`` of the
        ends) and at ``x -+ 4^k eps s`` inside the bracket, plus ``a`` itself in the first
        round. The new bracket is the admissible probe closest to ``b``
        and the inadmissible one next to it (towards ``b``). Returns the admissible ends and
        their values ``level - target`` (NaN when ``a`` itself failed the exact check and no
        probe was admissible).
        """
        nb = a.shape[0]
        fa = np.full(nb, np.nan)  # exact values; NaN: not checked yet
        fb = np.full(nb, np.nan)
        s = self.scale
        for _ in range(_ROOT_ROUNDS):
            width = np.abs(b - a)
            open_ = np.flatnonzero(
                (width > 4 * _EPS * np.maximum(np.maximum(np.abs(a), np.abs(b)), s)) | np.isnan(fa)
            )
            if open_.size == 0:
                break
            A, B, FA, FB = a[open_], b[open_], fa[open_], fb[open_]
            SA = np.where(np.isnan(FA), ta[open_], FA)
            SB = np.where(np.isnan(FB), tb[open_], FB)
            with np.errstate(divide="ignore", invalid="ignore"):
                sec = B - SB * (B - A) / (SB - SA)
            mid = 0.5 * (A + B)
            x = np.where(np.isfinite(sec) & (SB != SA), sec, mid)
            lo_e, hi_e = np.minimum(A, B), np.maximum(A, B)
            d = _PROBE * (_EPS * s)
            probes = np.concatenate([x[:, None] - d, x[:, None] + d, mid[:, None], A[:, None]], axis=1)
            inner = (probes > lo_e[:, None]) & (probes < hi_e[:, None])
            inner[:, -1] = np.isnan(FA)  # a itself: only until checked
            probes = np.where(inner, probes, A[:, None])
            f = self._exact(xt[open_], probes)
            f = np.where(inner, f, np.nan)
            # distance from b along the bracket: admissible probes closest to b win
            toward = np.sign(B - A)[:, None]
            pos = (probes - A[:, None]) * toward  # 0 at a, |b - a| at b
            adm = inner & (f <= 0.0)
            bad = inner & (f > 0.0)
            a_chk = np.isnan(FA) & (f[:, -1] <= 0.0)  # a passed its exact check
            FA = np.where(a_chk, f[:, -1], FA)
            a_fail = np.isnan(FA) & ~adm.any(axis=1)
            best_a = np.where(adm, pos, -np.inf).max(axis=1)
            has_a = np.isfinite(best_a)
            ia = np.argmax(np.where(adm, pos, -np.inf), axis=1)
            rows = np.arange(open_.size)
            A_new = np.where(has_a & (best_a > 0), probes[rows, ia], A)
            FA_new = np.where(has_a & (best_a > 0), f[rows, ia], FA)
            beyond = bad & (pos > np.maximum(best_a, 0.0)[:, None])
            pb = np.where(beyond, pos, np.inf)
            ib = np.argmin(pb, axis=1)
            has_b = np.isfinite(pb[rows, ib])
            B_new = np.where(has_b, probes[rows, ib], B)
            FB_new = np.where(has_b, f[rows, ib], FB)
            a[open_], fa[open_], b[open_], fb[open_] = A_new, FA_new, B_new, FB_new
            if a_fail.any():  # a is not admissible by the exact level: give up this bracket
                gone = open_[a_fail]
                fa[gone] = np.nan
                b[gone] = a[gone]  # closed (width 0), reported NaN
                fa[gone] = -np.inf  # sentinel: stop iterating
        fa = np.where(np.isneginf(fa), np.nan, fa)
        return a, fa

    # --------------------------------------------------------------- inwards
    def inwards(self, xt: FloatArray, rho: float) -> tuple[float, float] | None:
        """The closest of ``rho -+ 2^k ulps`` (k < 64, in range) whose level passes the target.

        For a point admissible but within the rounding head-room of the boundary (one call).
        Returns ``(reference, level)`` or None.
        """
        steps = np.spacing(max(abs(rho), self.scale)) * 2.0 ** np.arange(64)
        probe = np.clip(np.concatenate([rho - steps, rho + steps]), self.lo, self.hi)
        f = self._exact(xt[None], probe[None])[0]
        ok = np.flatnonzero(f <= 0.0)
        if not ok.size:
            return None
        k = ok[np.argmin(np.abs(probe[ok] - rho))]
        return float(probe[k]), float(f[k] + self.gov._target)
