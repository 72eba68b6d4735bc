"""The per-step fast projection of one state (``n_r = 1``): coarse table, fine table, one check.

Built once per governor (:class:`FineTable`), over the coarse cells of
:class:`~gym_nntrack.governor.scalar.ScalarTable`:

- the coarse table's level at every point as ``xt' P xt - 2 (P xt*_j)' xt + c_j`` (one
  matrix-vector product per step, no network) and the per-cell bound that clears cells;
- a fine table, ``F`` points per coarse cell, of ``xt*`` and ``d xt*/dr``; on each fine cell the
  cubic Hermite interpolant ``xt~(t) = xt*_i + t a_1 + t^2 a_2 + t^3 a_3`` turns the level into
  a polynomial of degree 6 in ``t``,
  ``p(t) = d' P d - 2 sum_k t^k d' P a_k + (xt~ - xt*_i)' P (xt~ - xt*_i) + Q (rho(t) - r_nom)^2``
  (``d = xt - xt*_i``), whose coefficients are tabulated except for the ``d`` terms.

A step with a request out of reach then costs: the coarse scan, a fine scan of the bracket cell
(and its neighbour towards the request), a Newton solve of ``p(t) = target`` on the crossing fine
cell (Python floats: a polynomial, not the network), and **one** call of the certificate's level
function on probes ``rho_m -+ k u`` (``u = 2 eps s``) around the model root. The answer is the
admissible probe next to an inadmissible one at most ``4 eps max(|rho|, s)`` away, so it is exact
to the same few ulps as the general path; everything the fast path cannot settle (a cell the
bound does not clear, probes that do not bracket the boundary tightly) goes to the general path.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["FineTable"]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)
#: probe offsets around the model root, in units of u = 2 eps s
_STEPS = np.array([0.0, 1, 2, 3, 4, 6, 8, 12, 32, 1024, 2.0**14, 2.0**18])
_OFFSETS = np.concatenate([-_STEPS[:0:-1], _STEPS])
#: pieces of a cell in the second clearing test
_PIECES = np.linspace(0.0, 1.0, 9)


class FineTable:
    """Coarse-scan data and the fine Hermite table of a :class:`ScalarTable`.

    Parameters
    ----------
    table : ScalarTable
        The coarse table (points, bound per cell).
    fine : int
        Fine points per coarse cell.
    """

    def __init__(self, table: Any, fine: int = 16) -> None:
        fn, P = table.fn, table.P
        self.table = table
        rho, S = table.rho, table.S
        self.G2 = 2.0 * (S @ P)  # (K, n): 2 P xt*_j
        self.C = (S @ P * S).sum(1) + table.qterm  # xt*_j' P xt*_j + Q term
        w = np.diff(rho)
        self.lipw = table.lip * w
        self.thr2 = 2.0 * table.thr * (1.0 + 1e-9) + 1e-10
        self.F = int(fine)
        t = np.linspace(0.0, 1.0, self.F + 1)[:-1]
        phi = np.append((rho[:-1, None] + w[:, None] * t).ravel(), rho[-1])
        s, ds = fn.xt_star_derivative(phi[:, None])
        ds = ds[:, :, 0]
        self.phi, self.Sf = phi, s
        self.qf = table.q * (phi - table.rn) ** 2
        h = np.diff(phi)[:, None]
        dS = s[1:] - s[:-1]
        a1 = h * ds[:-1]
        a2 = 3.0 * dS - h * (2.0 * ds[:-1] + ds[1:])
        a3 = -2.0 * dS + h * (ds[:-1] + ds[1:])
        self.Pa = np.stack([a1 @ P, a2 @ P, a3 @ P], axis=1)  # (Kf-1, 3, n)
        # the fine grid as a scan grid (the per-step path of one state, and the fallback when
        # no coarse point is admissible)
        self.G2f = 2.0 * (s @ P)
        self.Cf = (s @ P * s).sum(1) + self.qf
        # the bound of a fine cell: the Lipschitz constant from the enclosure on the fine cell
        # itself (sound, and tighter than its coarse cell's, which also holds)
        coarse_of = np.minimum(np.arange(phi.size - 1) // self.F, rho.size - 2)
        self.lip_f = np.minimum(table._cell_lipschitz(phi), table.lip[coarse_of])
        # a coarse cell's constant: the largest of its fine cells' (a path across the cell
        # crosses them in turn), when that is tighter
        table.lip = np.minimum(table.lip, self.lip_f.reshape(rho.size - 1, self.F).max(axis=1))
        self.lipw = table.lip * w
        self.lipw_f = self.lip_f * np.diff(phi)
        dq = np.maximum(0.0, np.maximum(phi[:-1] - table.rn, table.rn - phi[1:]))
        self.thr2_f = (
            2.0 * np.sqrt(np.minimum(np.maximum(1.0 - table.q * dq**2, 0.0), 1.0)) * (1.0 + 1e-9) + 1e-10
        )

        def qf(x: FloatArray, y: FloatArray) -> FloatArray:
            return (x @ P * y).sum(1)

        q, h1 = table.q, h[:, 0]
        d0 = phi[:-1] - table.rn
        # coefficients t^0..t^6 of (xt~ - xt*_i)' P (xt~ - xt*_i) + Q (rho(t) - r_nom)^2
        coef = np.zeros((phi.size - 1, 7))
        coef[:, 0] = q * d0**2
        coef[:, 1] = 2.0 * q * d0 * h1
        coef[:, 2] = qf(a1, a1) + q * h1**2
        coef[:, 3] = 2.0 * qf(a1, a2)
        coef[:, 4] = qf(a2, a2) + 2.0 * qf(a1, a3)
        coef[:, 5] = 2.0 * qf(a2, a3)
        coef[:, 6] = qf(a3, a3)
        self.coef = coef

    # ----------------------------------------------------------------- step
    def project(self, xt: FloatArray, r: float, lev_r: float) -> tuple[float, float] | None:
        """``(r_hat, level)`` for one state whose request ``r`` (level ``lev_r``) is not admissible.

        None when the fast path cannot settle the row (the general path then decides).
        """
        tab = self.table
        target = tab.gov._target
        xPx = xt @ tab.P @ xt
        L = self.C - self.G2 @ xt
        L += xPx  # the level at every coarse point
        coarse = self._brackets(
            tab.rho,
            L <= target,
            self._clearer(tab.rho, L, tab.qterm, tab.lip, self.lipw, self.thr2, xt, xPx),
            r,
        )
        if coarse is not None:
            if isinstance(coarse, float):
                return self._point(xt, coarse)
            best: tuple[float, float] | None = None
            for direction, cell in coarse:
                got = self._crossing(xt, xPx, cell, direction, r if tab.lo < r < tab.hi else None, target)
                if got is None:
                    return None
                if best is None or abs(got[0] - r) < abs(best[0] - r):
                    best = got
            return best
        # no admissible coarse point (an admissible set narrower than a coarse cell): the fine grid
        Lf = self.Cf - self.G2f @ xt
        Lf += xPx
        feas = Lf <= target
        if not feas.any():
            return None
        fine = self._brackets(
            self.phi, feas, self._clearer(self.phi, Lf, self.qf, self.lip_f, self.lipw_f, self.thr2_f), r
        )
        if fine is None:
            return None
        if isinstance(fine, float):
            return self._point(xt, fine)
        best = None
        for direction, cell in fine:
            got = self._fine_crossing(xt, cell, direction, r, target)
            if got is None:
                return None
            if best is None or abs(got[0] - r) < abs(best[0] - r):
                best = got
        return best

    def _clearer(
        self,
        grid: FloatArray,
        L: FloatArray,
        qterm: FloatArray,
        lip: FloatArray,
        lipw: FloatArray,
        thr2: FloatArray,
        xt: FloatArray | None = None,
        xPx: float = 0.0,
    ) -> Any:
        """``cleared(i, j)``: do cells ``i..j-1`` of ``grid`` provably hold no admissible point?

        First test per cell: ``e_a + e_b - L_c w > 2 sqrt(1 - Q dist(r_nom, cell)^2)``. A cell
        that fails it is split into 8 pieces: on a piece ``[c0, c1]``,
        ``e >= max(e_a - L_c (c1 - a), e_b - L_c (b - c0))`` and the Q term is at least
        ``Q dist(r_nom, piece)^2``; the cell is cleared when every piece's bound exceeds 1.
        With ``xt`` (the coarse grid), a cell still not cleared is tested again on its fine
        points (the same two tests on its ``F`` fine cells, with the coarse cell's ``L_c``).
        """
        e = np.sqrt(np.maximum(L - qterm, 0.0))
        simple = (e[:-1] + e[1:] - lipw) > thr2

        def cleared(i: int, j: int) -> bool:
            if j <= i:
                return True
            bad = np.flatnonzero(~simple[i:j]) + i
            if bad.size == 0:
                return True
            bad = bad[~self._pieces(grid, e, lip, bad)]
            if bad.size == 0:
                return True
            if xt is None:
                return False
            return all(self._fine_cleared(int(c), xt, xPx) for c in bad)

        return cleared

    def _pieces(
        self, grid: FloatArray, e: FloatArray, lip: FloatArray, cells: NDArray[np.int64]
    ) -> NDArray[np.bool_]:
        """The piece test (see :meth:`_clearer`) of ``cells``: True where cleared."""
        a, b = grid[cells][:, None], grid[cells + 1][:, None]
        c0 = a + (b - a) * _PIECES[:-1]
        c1 = a + (b - a) * _PIECES[1:]
        Lc = lip[cells][:, None]
        m = np.maximum(e[cells][:, None] - Lc * (c1 - a), e[cells + 1][:, None] - Lc * (b - c0))
        dq = np.maximum(0.0, np.maximum(c0 - self.table.rn, self.table.rn - c1))
        return np.all(np.maximum(m, 0.0) ** 2 + self.table.q * dq**2 > 1.0 + 1e-9, axis=1)

    def _fine_cleared(self, c: int, xt: FloatArray, xPx: float) -> bool:
        """Coarse cell ``c`` cleared on its fine cells (first test, then the piece test)."""
        lo, hi = c * self.F, (c + 1) * self.F + 1
        Lf = self.Cf[lo:hi] - self.G2f[lo:hi] @ xt + xPx
        ef = np.sqrt(np.maximum(Lf - self.qf[lo:hi], 0.0))
        bad = np.flatnonzero((ef[:-1] + ef[1:] - self.lipw_f[lo : hi - 1]) <= self.thr2_f[lo : hi - 1])
        if bad.size == 0:
            return True
        e = np.zeros(self.phi.size)
        e[lo:hi] = ef
        return bool(self._pieces(self.phi, e, self.lip_f, bad + lo).all())

    @staticmethod
    def _brackets(
        grid: FloatArray, feas: NDArray[np.bool_], cleared: Any, r: float
    ) -> list[tuple[int, int]] | float | None:
        """The bracket cells facing ``r`` on a grid, as ``(direction, cell)``; a float for an
        admissible end point of the range; None when a cell between cannot be cleared.

        ``direction`` is +1 when ``r`` lies to the right of the cell's admissible end. The cell
        next to a bracket's inadmissible end is not tested (see the module notes).
        """
        K = grid.size
        if not feas.any():
            return None
        if r <= grid[0] or r >= grid[-1]:
            if r <= grid[0]:
                i = int(feas.argmax())
                if i == 0:
                    return float(grid[0])
                ok = cleared(0, i - 2)
                return [(-1, i - 1)] if ok else None
            i = K - 1 - int(feas[::-1].argmax())
            if i == K - 1:
                return float(grid[-1])
            ok = cleared(i + 2, K - 1)
            return [(1, i)] if ok else None
        j = int(np.searchsorted(grid, r))  # grid[j-1] < r <= grid[j]
        fl, fr = feas[:j], feas[j:]
        il = j - 1 - int(fl[::-1].argmax()) if fl.any() else -1
        ir = j + int(fr.argmax()) if fr.any() else K
        out: list[tuple[int, int]] = []
        d_l = r - grid[il] if il >= 0 else np.inf
        d_r = grid[ir] - r if ir < K else np.inf
        if il >= 0:
            b_l = grid[il + 1] if il + 1 <= j - 1 else r
            if r - b_l < d_r:  # the left side can win
                if not cleared(il + 2, j):
                    return None
                out.append((1, il))
        if ir < K:
            b_r = grid[ir - 1] if ir - 1 >= j else r
            if b_r - r < d_l:
                if not cleared(j - 1, ir - 2):
                    return None
                out.append((-1, ir - 1))
        return out

    def _fine_crossing(
        self, xt: FloatArray, i: int, direction: int, r: float, target: float
    ) -> tuple[float, float] | None:
        """Crossing in fine cell ``i`` (admissible end at ``-direction``): model root and probes."""
        phi = self.phi
        t_r = None
        if phi[i] < r < phi[i + 1]:
            t_r = (r - phi[i]) / (phi[i + 1] - phi[i])
        rho_m = self._model_root(xt, i, direction > 0, t_r, target)
        return None if rho_m is None else self._probe(xt, rho_m, direction)

    def _point(self, xt: FloatArray, rho: float) -> tuple[float, float] | None:
        """An end of the range admissible on the table: checked by the level function."""
        f = float(self.table._exact(xt[None], np.array([[rho]]))[0, 0])
        return (rho, f + self.table.gov._target) if f <= 0.0 else None

    def _crossing(
        self, xt: FloatArray, xPx: float, cell: int, direction: int, r: float | None, target: float
    ) -> tuple[float, float] | None:
        """Crossing in coarse cell ``cell`` whose admissible end lies at ``-direction``.

        ``direction`` +1: the request lies to the right of the admissible end (``r`` inside the
        cell or beyond), -1: to the left. The fine points of the cell and of its neighbour
        towards the request (up to ``r``) are scanned; the first admissible one seen from the
        request's side and its predecessor bound the crossing fine cell.
        """
        F, phi = self.F, self.phi
        lo_f = cell * F if direction > 0 else max(cell - 1, 0) * F
        hi_f = min((cell + 2) * F if direction > 0 else (cell + 1) * F, phi.size - 1) + 1
        if r is not None:  # only the fine points on the admissible side of r
            cut = int(np.searchsorted(phi, r))  # phi[cut - 1] < r <= phi[cut]
            if direction > 0:
                hi_f = min(hi_f, cut)
            else:
                lo_f = max(lo_f, cut + 1 if phi[cut] == r else cut)
        if hi_f <= lo_f:
            return None
        # the expanded form, like the coarse scan (only to locate the crossing)
        ok = self.Cf[lo_f:hi_f] - self.G2f[lo_f:hi_f] @ xt <= target - xPx
        # scanning from the request's side towards the admissible end
        okk = ok[::-1] if direction > 0 else ok
        k = int(okk.argmax())
        if not okk[k]:
            return None
        a_f = hi_f - 1 - k if direction > 0 else lo_f + k
        if k == 0:  # the fine point next to the request (or r's neighbour) is admissible
            if r is None:
                return None  # the coarse scan saw an inadmissible point there: rounding, give up
            b_f = None
        else:
            b_f = a_f + 1 if direction > 0 else a_f - 1
        i = min(a_f, b_f) if b_f is not None else (a_f if direction > 0 else a_f - 1)
        if i < 0 or i >= phi.size - 1:
            return None
        t_r = None
        if b_f is None:  # the crossing lies between a_f and r, inside fine cell i
            t_r = (r - phi[i]) / (phi[i + 1] - phi[i])
        rho_m = self._model_root(xt, i, a_f == i, t_r, target)
        if rho_m is None:
            return None
        return self._probe(xt, rho_m, direction)

    def _model_root(
        self, xt: FloatArray, i: int, adm_left: bool, t_r: float | None, target: float
    ) -> float | None:
        """Root of ``p(t) = target`` on fine cell ``i`` (safeguarded Newton on Python floats).

        ``adm_left``: the admissible end is ``t = 0``. ``t_r``: the request's position when it
        lies inside the cell (the inadmissible end is then ``t_r``).
        """
        d = xt - self.Sf[i]
        pa = self.Pa[i] @ d  # d' P a_k
        c = self.coef[i].tolist()
        c[0] += float(d @ self.table.P @ d)
        c[1] -= 2.0 * float(pa[0])
        c[2] -= 2.0 * float(pa[1])
        c[3] -= 2.0 * float(pa[2])
        c[0] -= target
        c6, c5, c4, c3, c2, c1, c0 = c[::-1]

        def p(t: float) -> tuple[float, float]:
            v = ((((((c6 * t + c5) * t + c4) * t + c3) * t + c2) * t + c1) * t) + c0
            dv = (((((6 * c6 * t + 5 * c5) * t + 4 * c4) * t + 3 * c3) * t + 2 * c2) * t) + c1
            return v, dv

        ta, tb = (0.0, 1.0) if adm_left else (1.0, 0.0)
        if t_r is not None:
            tb = t_r
        fa, fb = p(ta)[0], p(tb)[0]
        if not (fa <= 0.0 < fb):
            return None
        h = float(self.phi[i + 1] - self.phi[i])
        tol = 0.25 * _EPS * self.table.scale / h  # a quarter ulp of rho on the reference's scale
        t = ta + (tb - ta) * fa / (fa - fb)
        for _ in range(30):
            v, dv = p(t)
            if v == 0.0:  # the root itself (in floating point)
                break
            if v <= 0.0:  # Illinois: halve the value kept at the end that did not move
                ta, fa, fb = t, v, 0.5 * fb
            else:
                tb, fb, fa = t, v, 0.5 * fa
            lo_t, hi_t = min(ta, tb), max(ta, tb)
            tn = t - v / dv if dv != 0.0 else ta
            if not (lo_t < tn < hi_t):
                tn = ta + (tb - ta) * fa / (fa - fb) if fa != fb else ta
            if not (lo_t < tn < hi_t):
                tn = 0.5 * (ta + tb)
            done = abs(tn - t) <= tol
            t = tn
            if done:
                break
        return float(self.phi[i]) + t * h

    def _probe(self, xt: FloatArray, rho_m: float, direction: int) -> tuple[float, float] | None:
        """One level-function call on ``rho_m -+ k u``: the admissible probe next to the boundary."""
        tab = self.table
        u = 2.0 * _EPS * tab.scale
        probes = rho_m + direction * u * _OFFSETS  # increasing towards r
        if not (tab.lo <= probes[0] <= tab.hi and tab.lo <= probes[-1] <= tab.hi):
            probes = np.minimum(np.maximum(probes, tab.lo), tab.hi)
        lev = tab.fn.level(xt[None], probes[:, None])  # the certificate's level function
        adm = np.flatnonzero(lev <= tab.gov._target)
        if adm.size == 0:
            return None
        k = int(adm[-1])  # the admissible probe closest to the request
        if k + 1 >= probes.size:
            return None
        a, b = float(probes[k]), float(probes[k + 1])
        if abs(b - a) > 4 * _EPS * max(abs(a), abs(b), tab.scale):
            return None
        return a, float(lev[k])
