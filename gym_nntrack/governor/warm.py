"""The warm start of the per-step projection: cells proven free at an earlier state, and by how much.

The lean lane of :class:`~gym_nntrack.governor.step.StepProjector` proves, for a request out
of reach beyond an end of the range, that no reference between that end and the bracket is
admissible: every fine cell there passes the first clearing test of
:meth:`~gym_nntrack.governor.hermite.FineTable._clearer`,

    e_a + e_b - L_c w > thr2_c,   e = ||xt - xt*(rho)||_P at the cell's ends,

which shows ``||xt - xt*(rho)||_P >= (e_a + e_b - L_c w) / 2 > thr2_c / 2`` on the cell, i.e.
``level(xt, rho) > 1`` there (the cell's Lipschitz constant ``L_c`` of ``P^{1/2} xt*``). In the
paper's scenario the state moves little between steps, and so does the bracket: re-running
this test over the whole range every step is the cost this module removes.

**The argument.** ``e(rho) = ||xt - xt*(rho)||_P`` is 1-Lipschitz in ``xt`` for the ``P``-norm
(triangle inequality, for the true ``xt*(rho)``, whatever it is). A cell that passed the test at
an anchor state ``xt0`` with slack ``s_c = (e_a + e_b - L_c w - thr2_c) / 2 > 0`` therefore
passes it at every state with ``||xt - xt0||_P < s_c``: ``e_xt(rho) >= e_xt0(rho) - ||xt -
xt0||_P >= (e_a + e_b - L_c w) / 2 - ||xt - xt0||_P > thr2_c / 2``. :class:`ClearedPrefix`
keeps the running minimum ``m_k = min(s_0 .. s_k)`` of the cells in order from the range's
end, so the leading cells still cleared at ``xt`` are those with ``m_k > delta``,
``delta >= ||xt - xt0||_P`` (one binary search). ``delta`` is an upper bound of the exact
distance: the float ``d2 = fl((xt - xt0)' P (xt - xt0))`` plus its rounding bound
``gamma_{2n+3} |e|' |P| |e|`` (``e`` the float difference; the nested dot products of the form
round within ``gamma_{2n}``, and the differences' own roundings ``|e_i| u`` add
``2 u (1 + u)^2 |e|'|P||e|``; the float ``|e|'|P||e|`` is low by at most ``gamma_{2n}``
relative, covered by the 2 % raise of :func:`_gamma`), then ``sqrt`` raised by ``1e-9``
relative and ``1e-12`` absolute (the square root's and the pad's own roundings are below
``3 u``). A relative pad of ``d2`` alone is not enough when ``P`` is ill-conditioned:
``|e|'|P||e|`` can exceed ``e'Pe`` by ``cond(P)`` (the session-7 review measured shortfalls
of 1.8e-5 relative at cond 1e12). The slacks themselves come from the same float ``e`` values
and pads as the test they extend; cells that pass only the piece test get no slack and end the prefix.

Nothing here decides an answer: the lane still locates the bracket on the fine points after the
prefix, clears the cells between directly, finds the root and proves it with the bound or the
exact probes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.governor.floats import Kernel

__all__ = ["ClearedPrefix"]

FloatArray = NDArray[np.float64]
_EMPTY = np.zeros(0)
_U = 2.0**-53  # unit roundoff of float64


def _gamma(k: int) -> float:
    """``gamma_k = k u / (1 - k u)`` (Higham), raised by 2 % for its own roundings."""
    return 1.02 * k * _U / (1.0 - k * _U)


class ClearedPrefix:
    """Leading fine cells (from one end of the range) cleared at an anchor state, with slacks.

    Parameters
    ----------
    quad : Kernel
        ``quad.fn(x, s) = (x - s)' P (x - s)`` on lists of floats
        (:func:`~gym_nntrack.governor.floats.quadratic_form`).
    """

    def __init__(self, quad: Kernel, abs_quad: Kernel) -> None:
        self._quad = quad
        self._abs_quad = abs_quad
        self._anchor: list[float] | None = None
        self._neg: FloatArray = _EMPTY  # -min(s_0 .. s_k), non-decreasing

    def covered(self, x: list[float]) -> int:
        """How many leading cells are proven free of admissible references at state ``x``."""
        anchor = self._anchor
        if anchor is None:
            return 0
        d2 = self._quad.fn(x, anchor)
        if not d2 < math.inf:  # NaN or inf: nothing is known
            return 0
        n = len(x)
        err = _gamma(2 * n + 3) * self._abs_quad.fn([abs(a - b) for a, b in zip(x, anchor, strict=True)])
        delta = math.sqrt(max(d2, 0.0) + err) * (1.0 + 1e-9) + 1e-12
        return int(self._neg.searchsorted(-delta, side="left"))  # bisect_left

    def set(self, x: list[float], slack: FloatArray) -> None:
        """Anchor at state ``x`` with ``slack[k]`` (cell ``k`` from the range's end; ``<= 0`` or
        NaN where the first test failed)."""
        s = np.where(slack > 0.0, slack, 0.0)  # NaN -> 0: the prefix ends there
        self._neg = -np.minimum.accumulate(s) if s.size else _EMPTY
        self._anchor = x

    def clear(self) -> None:
        """Forget the anchor."""
        self._anchor = None
        self._neg = _EMPTY
