"""The certified level of eq. (RG) on the one steady state ``xt*(r)``: one evaluator for all.

:class:`LevelFunction` extends :class:`gym_nntrack.model.steady_state.SteadyStateMap` (the single
evaluation of ``xt*(r)`` of a network controller, which :meth:`TrackingLoop.xt_star` runs too)
with

    level(xt, r) = (xt - xt*(r))' P (xt - xt*(r)) + (r - r_nom)' Q (r - r_nom)      (eq. RG, Thm 3)

used by :meth:`gym_nntrack.Certificate.level` / :meth:`~gym_nntrack.Certificate.xt_star` and by
the reference governor (its table, its refinement and its acceptance check), so that "accepted
by the governor" and "level <= 1 by the certificate" are the same arithmetic.

This module imports numpy and the model only (no env, no certificate), so that
``certificate.py`` can use it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.model.steady_state import SteadyStateMap

__all__ = ["LevelFunction"]

FloatArray = NDArray[np.float64]


class LevelFunction(SteadyStateMap):
    """``level(xt, r)`` of a tracking loop with integrator (paper eq. RG) on :class:`SteadyStateMap`.

    Parameters
    ----------
    loop : gym_nntrack.TrackingLoop
        The loop (with integrator: ``M``, ``M_u``, ``k_xi``).
    network : gym_nntrack.Network
        The certified network, with its input maps.
    P : (n_xt, n_xt) array, optional
        Lyapunov matrix (None: only ``xt*`` is available).
    Q, r_nom : arrays, optional
        Thm 3 reference weight and nominal reference (None: no reference term, Thm 1 / Thm 2).

    Notes
    -----
    No input validation: the callers (:meth:`Certificate.level`, the governor) validate shapes
    and finiteness. Every method broadcasts over leading dimensions and evaluates one 2-D batch.
    """

    def __init__(
        self,
        loop: Any,
        network: Any,
        P: Any = None,
        Q: Any = None,
        r_nom: Any = None,
    ) -> None:
        super().__init__(loop, network)
        self.P = None if P is None else np.asarray(P, dtype=np.float64)
        self.Q = None if Q is None else np.asarray(Q, dtype=np.float64)
        self.r_nom = None if r_nom is None else np.asarray(r_nom, dtype=np.float64).reshape(self.n_r)
        self._ones = np.ones(self.n_xt)
        if self.P is not None and self.Q is not None and self.r_nom is not None:
            # the level as one quadratic form in z = [xt - xt*(r); r_nom - r] (eq. RG):
            # z = xt E - (r A + w B + c), V = z' blkdiag(P, Q) z
            n, n_r = self.n_xt, self.n_r
            self._E = np.hstack([np.eye(n), np.zeros((n, n_r))])
            self._A = np.hstack([self._S0T, np.eye(n_r)])
            self._B = np.hstack([self._TWT, np.zeros((self._TWT.shape[0], n_r))])
            self._c = np.concatenate([self._Tb, -self.r_nom])
            self._PQ = np.block([[self.P, np.zeros((n, n_r))], [np.zeros((n_r, n)), self.Q]])
            self._ones_z = np.ones(n + n_r)

    # ------------------------------------------------------------------ level
    def level(self, xt: FloatArray, r: FloatArray) -> FloatArray:
        """``level(xt, r)`` for ``xt`` (..., n_xt), ``r`` (..., n_r) of equal leading shape.

        ``(xt - xt*(r))' P (xt - xt*(r))`` plus, when ``Q`` is set, ``(r - r_nom)' Q (r - r_nom)``.
        """
        assert self.P is not None
        if self.Q is None:
            e = xt - (self._xt_star2(r) if r.ndim == 2 else self.xt_star(r))
            y = np.dot(e, self.P)
            y *= e
            return np.dot(y, self._ones)
        if r.ndim != 2:
            lead = r.shape[:-1]
            V = self.level(xt.reshape(-1, self.n_xt), r.reshape(-1, self.n_r))
            return V.reshape(lead) if lead else V[0]
        # -z = [xt*(r) - xt; r - r_nom]: xt E = [xt, 0] exactly, and fl(a - b) = -fl(b - a), so
        # the quadratic form of -z is bit for bit that of z, in one array operation less
        zs = np.dot(r, self._A)
        zs += np.dot(self._hidden(r), self._B)
        zs += self._c
        zs[:, : self.n_xt] -= xt
        y = np.dot(zs, self._PQ)
        y *= zs
        return np.dot(y, self._ones_z)
