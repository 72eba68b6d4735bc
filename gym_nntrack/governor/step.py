"""The per-step projection of one state (``n_r = 1``) on the flat fine table: the lean fast path.

:class:`StepProjector` runs the scalar projection of eq. (RG) for one state whose request is
not admissible, directly on the fine grid ``phi`` of :class:`~gym_nntrack.governor.hermite.FineTable`
(``F`` points per coarse cell), with as few array operations as the problem allows:

1. the level at every fine point, ``xt' P xt - (2 P xt*_j)' xt + c_j`` (one matrix-vector
   product with the tabulated coefficients; no network): ``xt*(r)`` depends on ``r`` only, so
   ``2 P xt*_j`` and ``c_j = xt*_j' P xt*_j + Q (phi_j - r_nom)^2`` are tabulated once;
2. the bracket facing the request: the admissible fine point closest to ``r`` and its
   inadmissible neighbour towards ``r``; every fine cell between them and ``r`` farther than
   ``F`` fine cells (one coarse cell) from the bracket is *cleared* by the sound bound of
   :meth:`FineTable._clearer` (the Lipschitz constant of ``P^{1/2} xt*`` on the fine cell, from
   an interval enclosure of ``d kappa / dr`` on it; the cells the first test leaves get the
   piece test); the ``F`` cells next to the bracket are checked at their fine points only (by
   the table: all inadmissible), since next to a boundary crossing no zeroth-order bound clears
   a cell;
3. the root of the Hermite model of the level on the bracket cell (a polynomial of degree 6 in
   the cell's coordinate, Newton on Python floats);
4. the proof of the answer: by default the rigorous enclosure of
   :class:`~gym_nntrack.governor.bound.LevelBound` (no network evaluation; module notes there):
   ``r_a`` inwards of the root with ``U(r_a) <= target`` and ``r_b`` towards the request with
   ``Lo(r_b) > target``, ``|r_b - r_a| <= delta`` (about ``1e-13`` of the range; at most
   ``ProjectionConfig.resolution`` of it); when the bound cannot decide (or with
   ``ProjectionConfig(exact=True)``), **one** call of the certificate's level function on probes
   ``rho_m -+ k u`` (``u = 2 eps s``) around that root: the answer is the admissible probe next
   to an inadmissible one at most ``4 eps max(|rho|, s)`` away, the acceptance rule of the
   other paths.

The answer's level by the certificate's own ``level()`` is therefore ``<= 1 - h`` (on the bound
path the reported level is ``U(r_a)``, an upper bound of it). What is not excluded is
what the earlier fast path of :mod:`gym_nntrack.governor.hermite` left too: an admissible
island narrower than a fine cell (2e-4 on the shipped range) between the fine points of the
coarse cell next to the bracket, or inside the bracket cell beyond the model's root (the tests
compare with a dense grid of the certificate's level and find none). Anything the path cannot
settle returns None and goes to the other paths.

A request beyond an end of the range (the paper's ``r = -1``) is warm-started
(:meth:`StepProjector._side`, :mod:`~gym_nntrack.governor.warm`): the cells proven free at an
earlier state that are still free by their ``P``-norm slack are not tested again, the fine points
after them are scanned in a window (after a bracket within ``4 F`` points of the end, the points
from the end itself first), and the bracket (hence the answer) is the full scan's.

:meth:`StepProjector.project_rows` (:class:`~gym_nntrack.governor.rows.RowsLane`) is the same lane
batched over states (the vector governor), with the brackets located on the coarse table and the
fine points of the bracket's coarse cell and of the one next to it scanned (the semantics of
:mod:`gym_nntrack.governor.batch`).
"""

from __future__ import annotations

import math
from operator import mul, sub
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.governor.batch import _piece_test
from gym_nntrack.governor.bound import LevelBound, ProjectionConfig
from gym_nntrack.governor.floats import matvec, offset_rows, quadratic_form
from gym_nntrack.governor.hermite import _OFFSETS
from gym_nntrack.governor.rows import RowsLane
from gym_nntrack.governor.warm import ClearedPrefix

__all__ = ["StepProjector"]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)
#: a clearing over at most this many fine cells runs in Python floats
_FEW = 24
#: fine points after the warm prefix checked in Python floats before the numpy window
_NEAR_POINTS = 6


def _floats(xt: FloatArray | None, x: list[float] | None) -> list[float]:
    """The state as Python floats: ``x`` when the caller has it, else ``xt.tolist()``."""
    if x is not None:
        return x
    assert xt is not None
    return xt.tolist()


class StepProjector(RowsLane):
    """The lean single-state scalar projection on the fine grid of a :class:`FineTable`.

    Parameters
    ----------
    fine : FineTable
        The fine Hermite table (grid, tabulated level coefficients, cell bounds).
    config : ProjectionConfig, optional
        Exact probes only, or the rigorous bound of :mod:`~gym_nntrack.governor.bound` first
        (the default).
    """

    def __init__(self, fine: Any, config: ProjectionConfig | None = None) -> None:
        tab = fine.table
        self.config = ProjectionConfig() if config is None else config
        #: the rigorous enclosure of the level near a crossing (None: exact probes only)
        self.bound: LevelBound | None = None
        if not self.config.exact:
            bound = LevelBound(tab.fn, fine.phi)
            self.bound = bound if bound.ok else None
        #: largest accepted distance between the bound path's answer and the boundary
        self.delta_max = float(self.config.resolution) * float(fine.phi[-1] - fine.phi[0])
        #: steps the bound decided / left to the exact probes (cumulative); brackets of
        #: :meth:`project_rows` the bound decided
        self.bound_steps = self.exact_steps = self.bound_rows = 0
        self.fine, self.fn = fine, tab.fn
        self.P = tab.P
        self.phi = fine.phi
        self.K = int(fine.phi.size)
        self.lo, self.hi = float(fine.phi[0]), float(fine.phi[-1])
        self.G2, self.C = fine.G2f, fine.Cf
        self.qf, self.lip, self.lipw, self.thr2 = fine.qf, fine.lip_f, fine.lipw_f, fine.thr2_f
        self.q, self.rn = tab.q, tab.rn
        self.Sf, self.Pa, self.coef = fine.Sf, fine.Pa, fine.coef
        self.h = np.diff(fine.phi)
        #: the warm start of :meth:`_side`: cells proven free since an anchor state, per end
        #: (``True``: from ``lo``, for requests ``r <= lo``)
        self._quad = quad = quadratic_form(tab.P.tolist())  # (x - s)' P (x - s)
        self._pa = matvec(3, tab.P.shape[0])  # the model's a_k' P d
        absq = quadratic_form(np.abs(tab.P).tolist(), shifted=False)  # |e|' |P| |e|: the rounding term
        self._prefix = {True: ClearedPrefix(quad, absq), False: ClearedPrefix(quad, absq)}
        #: per end (``True``: ``lo``): where the last bracket lay, in fine points from that end
        #: (-1: unknown), and whether the check of the points after the prefix missed it
        self._last = {True: -1, False: -1}
        self._missed = {True: False, False: False}
        self._phi_l = fine.phi.tolist()
        self._C_l, self._G2_l = self.C.tolist(), self.G2.tolist()  # the table as floats (_side_near)
        #: the level minus xt' P xt at the first ``F + 1`` fine points from each end (within them
        #: no cell needs clearing), as two kernels: the first ``_NEAR_POINTS``, then the rest
        m0, m1 = min(_NEAR_POINTS, int(fine.F) + 1, self.K), min(int(fine.F) + 1, self.K)
        self._ends: dict[bool, list[tuple[Any, int]]] = {}
        for left, C, G2 in ((True, self.C, self.G2), (False, self.C[::-1], self.G2[::-1])):
            parts = [(a, b) for a, b in ((0, m0), (m0, m1)) if a < b]
            self._ends[left] = [(offset_rows(C[a:b].tolist(), G2[a:b].tolist()), a) for a, b in parts]
        #: per fine cell: (xt*_i, the rows a_k' P, the model's coefficients) as Python floats,
        #: built at a cell's first use (:meth:`_cell_at`)
        self._cell_l = self._cell_floats()
        self._P_l = tab.P.tolist()
        self._qf_l, self._lipw_l, self._thr2_l = self.qf.tolist(), self.lipw.tolist(), self.thr2.tolist()
        self.F = int(fine.F)
        self.scale = tab.scale
        self.u = 2.0 * _EPS * tab.scale
        self.gap = 4.0 * _EPS * tab.scale
        self.target = float(tab.gov._target)
        # the coarse table (the batched lane locates the brackets on it first)
        self.g = tab.rho
        self.Kc = int(tab.rho.size)
        self.Cc, self.G2cT = fine.C, np.ascontiguousarray(fine.G2.T)
        self.qc = tab.qterm
        self.lipwc, self.thr2c = fine.lipw, fine.thr2
        self._window = np.arange(2 * self.F + 1)
        self._up = (self.u * _OFFSETS)[:, None]  # probe offsets, as a column of references
        self._down = -self._up
        self._span = float(self.u * np.max(np.abs(_OFFSETS)))

    def _cell_floats(self) -> list[tuple[list[float], list[list[float]], list[float]] | None]:
        """Per fine cell, for :meth:`_root`, None until :meth:`_cell_at` fills it. Built for
        every cell at once, the ~14,000 lists made the collections the garbage collector runs
        during construction frequent (a full one costs ~70 ms in a process with scipy loaded)."""
        return [None] * (len(self.fine.Sf) - 1)

    def _cell_at(self, i: int) -> tuple[list[float], list[list[float]], list[float]]:
        """Fine cell ``i``'s ``xt*`` at its left end, rows ``a_k' P`` and model coefficients, as
        Python floats (the values ``tolist`` gives, kept for the next visit)."""
        fine = self.fine
        cell = self._cell_l[i] = (fine.Sf[i].tolist(), fine.Pa[i].tolist(), fine.coef[i].tolist())
        return cell

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cell_l"] = None  # refilled on use after loading (it would double the pickle)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._cell_l = self._cell_floats()

    # ------------------------------------------------------------------ step
    def forget(self) -> None:
        """Drop what earlier steps left (the warm prefixes, the last brackets' places): the next
        call then runs as on a fresh projector (the tests' cold reference)."""
        for prefix in self._prefix.values():
            prefix.clear()
        self._last = {True: -1, False: -1}
        self._missed = {True: False, False: False}

    def project(self, xt: FloatArray, r: float, xPx: float) -> tuple[float, float] | None:
        """``(r_hat, level)`` for state ``xt`` (``xPx = xt' P xt``) and a request ``r`` out of reach.

        None when this path cannot settle the state (the caller's other paths then decide).
        """
        if r <= self.lo or r >= self.hi:
            return self._side(xt, xt.tolist(), r, xPx, r <= self.lo)
        L = self.C - self.G2 @ xt  # level - xPx at every fine point
        return self._inside(xt, r, xPx, L, L <= self.target - xPx)

    def project_floats(self, x: list[float], r: float, xPx: float) -> tuple[float, float] | None:
        """:meth:`project` of a state given as a list of Python floats (the wrappers' per-step
        path, :meth:`ReferenceGovernor.step_floats`): the same answer, bit for bit (the same
        scans on the same values)."""
        if r <= self.lo or r >= self.hi:
            return self._side(None, x, r, xPx, r <= self.lo)  # the array only where numpy needs it
        return self.project(np.array(x), r, xPx)

    def _side(
        self, xt: FloatArray | None, x: list[float], r: float, xPx: float, left: bool
    ) -> tuple[float, float] | None:
        """A request beyond an end of the range (``left``: ``r <= lo``): the bracket nearest that end
        (``x``: the state as Python floats; ``xt``: as an array, or None to build it when needed).

        Every scan below returns the bracket of the full scan (the first admissible fine point
        from the end, on the table) with the cells before its zone proven free; they differ in
        what they skip. One exception, in rounding only: a fine point whose table level lies
        within a rounding of the target can be read differently by the Python kernels (left to
        right) and by the BLAS product of the window and full scans (which may fuse); either
        bracket is then proven as usual (answers 2.2e-13 of the range width apart in the cases found).
        When the last bracket on this side lay within ``4 F`` fine points of the
        end (the paper's scenario once the applied reference has settled), the points from the
        end itself are scanned first (:meth:`_side_near` within ``F + 1`` points, else
        :meth:`_side_window`). Then the warm start (:mod:`~gym_nntrack.governor.warm`): the
        leading cells still proven free since the anchor state need no test; the few fine points
        after them are checked (skipped when that check missed at the last step), then a window
        of at least ``4 F`` points reaching past the last bracket, the cells between the prefix
        and the bracket's zone cleared directly; when those were more than ``2 F`` and the
        bracket moved by at most ``F`` points since the last step, the prefix is anchored at this
        state (a bracket on the move, as in a transient, would leave the new anchor behind at the
        next step as well). When the window holds no admissible point, the whole fine grid is
        scanned and the prefix anchored at this state (:meth:`_side_full`).
        """
        k = self._last[left]
        done_from_end = 0  # scans run from the end itself: 1 the near points, 2 the window too
        if 0 <= k < 4 * self.F:
            near = k <= self.F
            done_from_end = 1 if near else 2
            if not near and xt is None:
                xt = np.array(x)
            scan = self._side_near if near else self._side_window
            done, got = scan(xt, x, r, xPx, left, 0)
            if done:
                return got
        n = self._prefix[left].covered(x)
        if not (n == 0 and done_from_end) and not self._missed[left]:
            done, got = self._side_near(xt, x, r, xPx, left, n)
            self._missed[left] = not done
            if done:
                return got
        if xt is None:
            xt = np.array(x)
        if not (n == 0 and done_from_end == 2):
            done, got = self._side_window(xt, x, r, xPx, left, n)
            if done:
                return got
        return self._side_full(xt, x, r, xPx, left)

    def _found(self, left: bool, i: int, n: int) -> None:
        """Note where this step's bracket lies: fine point ``i``, after a prefix of ``n`` cells."""
        k = i if left else self.K - 1 - i
        self._last[left] = k
        if k - n <= _NEAR_POINTS:  # the near check would have found it: try it again next step
            self._missed[left] = False

    def _side_full(
        self, xt: FloatArray, x: list[float], r: float, xPx: float, left: bool
    ) -> tuple[float, float] | None:
        """:meth:`_side` by the whole fine grid; the prefix is anchored at this state."""
        K = self.K
        prefix = self._prefix[left]
        L = self.C - self.G2 @ xt  # level - xPx at every fine point
        feas = L <= self.target - xPx
        prefix.clear()
        self._last[left] = -1
        if left:
            i = int(feas.argmax())
            if not feas[i]:
                return None
            self._found(left, i, 0)
            if i == 0:
                return self._point(xt, self.lo, x)
            if i > 1 and not self._cleared(L, xPx, 0, i - 1, i - 1):
                return None
            prefix.set(x, self._slack(L, xPx, 0, i - 1))
            return self._solve(xt, i - 1, -1, r, x)
        i = K - 1 - int(feas[::-1].argmax())
        if not feas[i]:
            return None
        self._found(left, i, 0)
        if i == K - 1:
            return self._point(xt, self.hi, x)
        if i < K - 2 and not self._cleared(L, xPx, i + 1, K - 1, i):
            return None
        prefix.set(x, self._slack(L, xPx, i + 1, K - 1)[::-1])
        return self._solve(xt, i, 1, r, x)

    def _side_near(
        self, xt: FloatArray | None, x: list[float], r: float, xPx: float, left: bool, n: int
    ) -> tuple[bool, tuple[float, float] | None]:
        """:meth:`_side_window` for the few fine points right after the prefix of ``n`` cells
        (``n = 0``: the first ``F + 1`` from the end itself), in Python floats: ``(True, answer)``
        when one of them is admissible on the table (every fine point before it is not, and every
        cell to clear lies in the prefix or in the bracket's zone), else ``(False, None)``."""
        K, thr = self.K, self.target - xPx
        if not n:  # from the end itself, F + 1 points by kernels (the operations of the loop below)
            for kernel, k0 in self._ends[left]:
                for k, v in enumerate(kernel.fn(x), k0):
                    if v <= thr:
                        return True, self._near_found(xt, x, r, left, k if left else K - 1 - k, n)
            return False, None
        C, G2 = self._C_l, self._G2_l
        j0 = n + 1 if left else K - 2 - n
        m = min(_NEAR_POINTS, self.F + 1)  # within F + 1 points every cell to clear is in the prefix
        for j in range(j0, j0 + m) if left else range(j0, j0 - m, -1):
            if not 0 <= j < K:
                return False, None
            if C[j] - sum(map(mul, G2[j], x)) <= thr:
                return True, self._near_found(xt, x, r, left, j, n)
        return False, None

    def _near_found(
        self, xt: FloatArray | None, x: list[float], r: float, left: bool, j: int, n: int
    ) -> tuple[float, float] | None:
        """:meth:`_side_near`'s answer: fine point ``j`` is the first admissible one from the end."""
        self._found(left, j, n)
        if j == (0 if left else self.K - 1):
            return self._point(xt, self.lo if left else self.hi, x)
        return self._solve(xt, j - 1, -1, r, x) if left else self._solve(xt, j, 1, r, x)

    def _side_window(
        self, xt: FloatArray, x: list[float], r: float, xPx: float, left: bool, n: int
    ) -> tuple[bool, tuple[float, float] | None]:
        """:meth:`_side` after a prefix of ``n`` cells proven free (``n = 0``: none): ``(True,
        answer)`` when the window of fine points after the prefix (``4 F`` of them, more to reach
        ``F`` points past the last bracket) holds an admissible one (the answer then is what the
        full scan gives), ``(False, None)`` for the full scan."""
        K, F = self.K, self.F
        k_last = self._last[left]
        W = max(4 * F, k_last + F + 1 - n)
        if left:  # cells 0 .. n-1 free: fine points 0 .. n inadmissible; scan n .. n+W-1
            a, b = n, min(n + W, K)
        else:  # cells K-1-n .. K-2 free: scan down to K-1-n
            a, b = max(K - n - W, 0), K - n
        Lw = self.C[a:b] - self.G2[a:b] @ xt
        feas = Lw <= self.target - xPx
        if left:
            k = int(feas.argmax())
            if not feas[k]:
                return False, None
            i = a + k  # fine point i - 1 is inadmissible (scanned, or in the prefix)
            self._found(left, i, n)
            if i == 0:
                return True, self._point(xt, self.lo, x)
            lo_c, hi_c = n, i - 1 - F  # the cells left to clear directly
            if lo_c < hi_c and not self._cleared(Lw, xPx, n, i - 1, i - 1, off=a):
                return False, None
            if hi_c - lo_c > 2 * F and abs(i - k_last) <= F:  # fell far behind a bracket at rest
                L = self.C[: i + 1] - self.G2[: i + 1] @ xt
                self._prefix[left].set(x, self._slack(L, xPx, 0, i - 1))
            return True, self._solve(xt, i - 1, -1, r, x)
        k = b - a - 1 - int(feas[::-1].argmax())
        if not feas[k]:
            return False, None
        i = a + k
        self._found(left, i, n)
        if i == K - 1:
            return True, self._point(xt, self.hi, x)
        lo_c, hi_c = i + F + 1, K - 1 - n
        if lo_c < hi_c and not self._cleared(Lw, xPx, i + 1, K - 1 - n, i, off=a):
            return False, None
        if hi_c - lo_c > 2 * F and abs(K - 1 - i - k_last) <= F:
            L = self.C[i:] - self.G2[i:] @ xt
            self._prefix[left].set(x, self._slack(L, xPx, i + 1, K - 1, off=i)[::-1])
        return True, self._solve(xt, i, 1, r, x)

    def _slack(self, L: FloatArray, xPx: float, a: int, b: int, off: int = 0) -> FloatArray:
        """Per fine cell ``a .. b-1``: the slack of the first clearing test (see :meth:`_cleared`),
        ``(e_a + e_b - L_c w - thr2_c) / 2``, lowered by ``1e-12`` for its own roundings; the
        :class:`~gym_nntrack.governor.warm.ClearedPrefix` of the warm start."""
        e = np.sqrt(np.maximum(L[a - off : b + 1 - off] + (xPx - self.qf[a : b + 1]), 0.0))
        return 0.5 * (e[:-1] + e[1:] - self.lipw[a:b] - self.thr2[a:b]) - 1e-12

    def _inside(
        self, xt: FloatArray, r: float, xPx: float, L: FloatArray, feas: NDArray[np.bool_]
    ) -> tuple[float, float] | None:
        """A request inside the range: the closer of the brackets on both sides of ``r``."""
        phi, K = self.phi, self.K
        j = int(np.searchsorted(phi, r))  # phi[j-1] < r <= phi[j]
        fl, fr = feas[:j], feas[j:]
        il = j - 1 - int(fl[::-1].argmax()) if fl.any() else -1
        ir = j + int(fr.argmax()) if fr.any() else K
        if il < 0 and ir >= K:
            return None
        d_l = r - phi[il] if il >= 0 else np.inf
        d_r = phi[ir] - r if ir < K else np.inf
        roots: list[tuple[float, int, int, float]] = []  # (root, direction, fine cell, slope)
        if il >= 0 and r - (phi[il + 1] if il + 1 <= j - 1 else r) < d_r:  # the left side can win
            if il + 1 < j and not self._cleared(L, xPx, il + 1, j, il):
                return None
            got = self._root(xt, il, 1, r)
            if got is None:
                return None
            roots.append((got[0], 1, il, got[1]))
        if ir < K and (phi[ir - 1] if ir - 1 >= j else r) - r < d_l:
            if j - 1 < ir - 1 and not self._cleared(L, xPx, j - 1, ir - 1, ir - 1):
                return None
            got = self._root(xt, ir - 1, -1, r)
            if got is None:
                return None
            roots.append((got[0], -1, ir - 1, got[1]))
        if not roots:
            return None
        if len(roots) == 1:
            return self._probe(xt, *roots[0])
        return self._probe_two(xt, r, roots)

    # -------------------------------------------------------------- bounds
    def _cleared(self, L: FloatArray, xPx: float, a: int, b: int, near: int, off: int = 0) -> bool:
        """Fine cells ``a .. b-1`` hold no admissible reference, except possibly within ``F``
        cells of cell ``near`` (the bracket cell), which the table checks at the fine points only.
        ``L[k - off]`` is the level minus ``xt' P xt`` at fine point ``k`` (a window of the grid).

        First test per cell: ``e_a + e_b - L_c w > 2 sqrt(1 - Q dist(r_nom, cell)^2)``
        (``e = ||xt - xt*||_P`` at the cell's ends, ``L_c`` the cell's sound Lipschitz constant);
        the cells it leaves outside that zone get the piece test of :meth:`FineTable._clearer`.
        """
        if near < a:  # only the cells outside the zone are tested
            a = max(a, near + self.F + 1)
        else:
            b = min(b, near - self.F)
        if a >= b:
            return True
        if b - a <= _FEW:  # a few cells: the same test in Python floats (sqrt correctly rounded)
            Ls = L[a - off : b + 1 - off].tolist()
            lq = [max(lk + (xPx - qk), 0.0) for lk, qk in zip(Ls, self._qf_l[a : b + 1], strict=True)]
            ev = [math.sqrt(v) for v in lq]
            if all(
                (e0 + e1 - lw) > t2
                for e0, e1, lw, t2 in zip(ev, ev[1:], self._lipw_l[a:b], self._thr2_l[a:b], strict=False)
            ):
                return True
        e = np.sqrt(np.maximum(L[a - off : b + 1 - off] + (xPx - self.qf[a : b + 1]), 0.0))
        ok = (e[:-1] + e[1:] - self.lipw[a:b]) > self.thr2[a:b]
        if ok.all():
            return True
        bad = np.flatnonzero(~ok)
        good = _piece_test(self.phi, self.lip, self.q, self.rn, e[bad], e[bad + 1], bad + a)
        return bool(good.all())

    # ---------------------------------------------------------------- root
    def _solve(
        self, xt: FloatArray | None, i: int, direction: int, r: float, x: list[float] | None = None
    ) -> tuple[float, float] | None:
        """Crossing in fine cell ``i``; ``direction`` +1: the request lies right of its admissible end
        (``x``: ``xt`` as Python floats, when the caller has them; ``xt`` None: given by ``x``)."""
        x = _floats(xt, x)
        got = self._root(xt, i, direction, r, x)
        return None if got is None else self._probe(xt, got[0], direction, i, got[1], x)

    def _root(
        self, xt: FloatArray | None, i: int, direction: int, r: float, x: list[float] | None = None
    ) -> tuple[float, float] | None:
        """Root of the Hermite model ``p(t) = target`` on fine cell ``i`` (safeguarded Newton)
        and the model's slope ``dp/drho`` there.

        ``p(t) = d' P d - 2 sum_k t^k d' P a_k + sum_k c_k t^k`` with ``d = xt - xt*_i`` (the
        tabulated coefficients ``c_k`` of :class:`FineTable`); ``direction`` +1: the admissible
        end is ``t = 0``; a request inside the cell is its inadmissible end.
        """
        a_i, b_i = self._phi_l[i], self._phi_l[i + 1]
        t_r = (r - a_i) / (b_i - a_i) if a_i < r < b_i else None
        adm_left = direction > 0
        cell = self._cell_l[i] or self._cell_at(i)
        x = _floats(xt, x)  # Python floats: no small numpy calls
        pa = self._pa.fn(cell[1], list(map(sub, x, cell[0])))  # a_k' P d
        dPd = self._quad.fn(x, cell[0])
        c0, c1, c2, c3, c4, c5, c6 = cell[2]
        c0 += dPd - self.target
        c1 -= 2.0 * pa[0]
        c2 -= 2.0 * pa[1]
        c3 -= 2.0 * pa[2]
        ta, tb = (0.0, 1.0) if adm_left else (1.0, 0.0)
        if t_r is not None:
            tb = t_r
        # Horner at t = 0 is c0 exactly (finite coefficients)
        fa = c0 if ta == 0.0 else ((((((c6 * ta + c5) * ta + c4) * ta + c3) * ta + c2) * ta + c1) * ta) + c0
        fb = c0 if tb == 0.0 else ((((((c6 * tb + c5) * tb + c4) * tb + c3) * tb + c2) * tb + c1) * tb) + c0
        if not (fa <= 0.0 < fb):
            return None
        h = b_i - a_i
        # a Newton step below 1e-6 of the cell leaves an error of about its square times the
        # model's relative curvature (quadratic convergence): ~1e-12 of the cell, ~1e-16 of rho,
        # far inside the bound's d (about 1e-13 of rho; the bound widens d if ever needed)
        tol = max(0.25 * _EPS * self.scale / h, 1e-6)
        t = ta + (tb - ta) * fa / (fa - fb)
        dv = 0.0
        d6, d5, d4, d3, d2 = 6.0 * c6, 5.0 * c5, 4.0 * c4, 3.0 * c3, 2.0 * c2
        for _ in range(30):
            v = ((((((c6 * t + c5) * t + c4) * t + c3) * t + c2) * t + c1) * t) + c0
            if v == 0.0:
                break
            if v < 0.0:  # Illinois: halve the value kept at the end that did not move
                ta, fa, fb = t, v, 0.5 * fb
            else:
                tb, fb, fa = t, v, 0.5 * fa
            dv = (((((d6 * t + d5) * t + d4) * t + d3) * t + d2) * t) + c1
            lo_t, hi_t = (ta, tb) if ta < tb else (tb, ta)
            tn = t - v / dv if dv != 0.0 else ta
            if not (lo_t < tn < hi_t):
                tn = ta + (tb - ta) * fa / (fa - fb) if fa != fb else 0.5 * (ta + tb)
                if not (lo_t < tn < hi_t):
                    tn = 0.5 * (ta + tb)
            done = abs(tn - t) <= tol
            t = tn
            if done:
                break
        return a_i + t * h, dv / h

    # --------------------------------------------------------------- check
    def _probe(
        self,
        xt: FloatArray | None,
        rho_m: float,
        direction: int,
        i: int = -1,
        slope: float = 0.0,
        x: list[float] | None = None,
    ) -> tuple[float, float] | None:
        """The answer next to the model root ``rho_m`` of fine cell ``i``: the bound when it
        decides (:meth:`_decide`), else one call of the level function on ``rho_m -+ k u``."""
        if self.bound is not None and i >= 0:
            got = self._decide(xt, rho_m, direction, i, slope, x)
            if got is not None:
                self.bound_steps += 1
                return got
        self.exact_steps += 1
        if xt is None:
            xt = np.array(x)
        off = self._up if direction > 0 else self._down  # increasing towards r
        probes = rho_m + off
        if not (self.lo <= rho_m - self._span and rho_m + self._span <= self.hi):
            probes = np.minimum(np.maximum(probes, self.lo), self.hi)
        lev = self.fn.level(xt[None], probes).tolist()  # the certificate's level function
        return self._select(probes[:, 0].tolist(), lev)

    def _decide(
        self,
        xt: FloatArray | None,
        rho_m: float,
        direction: int,
        i: int,
        slope: float,
        x: list[float] | None = None,
    ) -> tuple[float, float] | None:
        """``(r_a, U(r_a))`` proven by :class:`LevelBound` (module notes of ``bound``, step 5).

        ``r_a = rho_m - direction d``, ``r_b = rho_m + direction d`` with ``d`` from the bound's
        width and the model's slope: ``U(r_a) <= target`` (admissible by the certificate's
        ``level()``) and ``Lo(r_b) > target`` (not admissible), ``|r_b - r_a| <= delta_max``.
        None when the bound does not decide (then the exact probes run).
        """
        bound = self.bound
        assert bound is not None
        s = abs(slope)
        if not s > 0.0:
            return None
        z0 = bound.offset(_floats(xt, x))
        target = self.target
        d = 4.0 * bound.mu / s + self.gap
        while 2.0 * d <= self.delta_max:
            r_a, r_b = rho_m - direction * d, rho_m + direction * d
            lo_a, up_a = bound.enclose(z0, r_a, i)
            if up_a <= target:
                lo_b, up_b = bound.enclose(z0, r_b, i)
                if lo_b > target and up_b <= 2.0:
                    return r_a, up_a
            elif lo_a > target:  # the root lies farther inwards than the model says
                return None
            d *= 16.0
        return None

    def _probe_two(
        self, xt: FloatArray, r: float, roots: list[tuple[float, int, int, float]]
    ) -> tuple[float, float] | None:
        """:meth:`_probe` of two brackets (one call of the level function when the bound does
        not decide both); the closer answer."""
        if self.bound is not None:
            got = [self._decide(xt, rho, d, i, sl) for rho, d, i, sl in roots]
            if got[0] is not None and got[1] is not None:
                self.bound_steps += 1
                return min(got, key=lambda g: abs(g[0] - r))  # type: ignore[union-attr]
        self.exact_steps += 1
        (ra, da, _, _), (rb, db, _, _) = roots
        probes = np.concatenate(
            [ra + (self._up if da > 0 else self._down), rb + (self._up if db > 0 else self._down)]
        )
        probes = np.minimum(np.maximum(probes, self.lo), self.hi)
        lev = self.fn.level(xt[None], probes).tolist()  # the certificate's level function
        n = _OFFSETS.size
        best: tuple[float, float] | None = None
        for part in (0, 1):
            got1 = self._select(probes[part * n : (part + 1) * n, 0].tolist(), lev[part * n : (part + 1) * n])
            if got1 is None:
                return None
            if best is None or abs(got1[0] - r) < abs(best[0] - r):
                best = got1
        return best

    def _select(self, probes: list[float], lev: list[float]) -> tuple[float, float] | None:
        """The admissible probe closest to the request next to an inadmissible one (ulps apart)."""
        target = self.target
        k = len(lev) - 1
        while k >= 0 and not lev[k] <= target:
            k -= 1
        if k < 0 or k + 1 >= len(lev):
            return None
        a, b = probes[k], probes[k + 1]
        if abs(b - a) > 4 * _EPS * max(abs(a), abs(b), self.scale):
            return None
        return a, lev[k]

    def _point(
        self, xt: FloatArray | None, rho: float, x: list[float] | None = None
    ) -> tuple[float, float] | None:
        """An end of the range admissible on the table: proven by the bound (a tabulated node:
        no interpolation error) or checked by the level function."""
        if self.bound is not None:
            i = 0 if rho == self.lo else self.K - 2
            z0 = self.bound.offset(_floats(xt, x))
            up = self.bound.enclose(z0, rho, i)[1]
            if up <= self.target:
                self.bound_steps += 1
                return rho, up
        self.exact_steps += 1
        if xt is None:
            xt = np.array(x)
        lev = float(self.fn.level(xt[None], np.array([[rho]]))[0])
        return (rho, lev) if lev <= self.target else None
