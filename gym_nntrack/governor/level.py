"""The steady state ``xt*(r)`` and the certified level of eq. (RG): one evaluator for all.

:class:`LevelFunction` is the single implementation of

    xt*(r) = [x*; xi*],  x* = M r,  xi* = k_xi^{-1} (M_u r - kappa(x*, r))       (eq. steady_state)
    level(xt, r) = (xt - xt*(r))' P (xt - xt*(r)) + (r - r_nom)' Q (r - r_nom)      (eq. RG, Thm 3)

used by :meth:`gym_nntrack.Certificate.level` / :meth:`~gym_nntrack.Certificate.xt_star` and by
the reference governor (its table, its refinement and its acceptance check), so that "accepted
by the governor" and "level <= 1 by the certificate" are the same arithmetic.

``kappa(x*(r), r) = net((Hx M + Hr) r)``: the network input at the steady state is linear in
``r``, so the first layer is folded to ``W^0 (Hx M + Hr)`` (``n_r`` columns).

It also gives the derivative ``d xt*/dr`` (forward mode through the layers) and, on an interval
of references, a sound enclosure of that derivative (interval arithmetic through the layers with
the activations' slope ranges), which the governor's table uses to bound the level between grid
points.

This module imports numpy only (no env, no certificate), so that ``certificate.py`` can use it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["LevelFunction"]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)


def _relu(v: FloatArray) -> FloatArray:
    return np.maximum(v, 0.0)


def _hardtanh(v: FloatArray, lo: float, hi: float) -> FloatArray:
    return np.minimum(np.maximum(v, lo), hi)


def _identity(v: FloatArray) -> FloatArray:
    return v


def _act(act: Any) -> Any:
    """A bare (picklable) numpy function for an :class:`~gym_nntrack.model.activations.Activation`."""
    k, p = act.kind, act.params
    if k == "tanh":
        return np.tanh
    if k == "relu":
        return _relu
    if k == "hardtanh":
        return functools.partial(_hardtanh, lo=float(p[0]), hi=float(p[1]))
    if k == "identity":
        return _identity
    return act  # sigmoid, leaky_relu: the Activation itself


@dataclass(frozen=True)
class _Layer:
    W: FloatArray
    b: FloatArray
    act: Any  # numpy function
    spec: Any  # the Activation (derivative, slope_range)


class LevelFunction:
    """``xt*(r)`` and ``level(xt, r)`` of a tracking loop with integrator (paper eq. RG).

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
        n_x, n_r = loop.n_x, loop.n_r
        self.n_r, self.n_xt = n_r, loop.n_xt
        kinv = np.linalg.inv(loop.k_xi)
        #: xt*(r) = r S0' + kappa(r) T'
        self.S0 = np.vstack([loop.M, kinv @ loop.M_u])  # (n_xt, n_r)
        self.T = np.vstack([np.zeros((n_x, n_r)), -kinv])  # (n_xt, n_u)
        self.Hs = loop.steady_input_map(network)  # (n_in, n_r)
        acts = network.activations
        hidden = list(zip(network.weights[:-1], network.biases[:-1], acts, strict=True))
        W0, b0, a0 = hidden[0] if hidden else (network.weights[0], network.biases[0], None)
        self._layers: list[_Layer] = []
        if hidden:
            self._layers.append(_Layer(W0 @ self.Hs, b0, _act(a0), a0))
            self._layers += [_Layer(W, b, _act(a), a) for W, b, a in hidden[1:]]
            self._out = (network.weights[-1], network.biases[-1])
        else:  # a single affine layer
            self._out = (network.weights[-1] @ self.Hs, network.biases[-1])
        self.P = None if P is None else np.asarray(P, dtype=np.float64)
        self.Q = None if Q is None else np.asarray(Q, dtype=np.float64)
        self.r_nom = None if r_nom is None else np.asarray(r_nom, dtype=np.float64).reshape(n_r)
        self._setup_fast()

    def _setup_fast(self) -> None:
        """Contiguous transposes and the output layer folded into ``T`` (fewer array operations).

        ``xt*(r) = r S0' + w (T W_out)' + T b_out`` with ``w`` the last hidden layer's output:
        the same map as ``r S0' + kappa(r) T'``, evaluated in one product less.
        """
        #: (W', b, activation or None, hardtanh bounds): hardtanh is applied inline
        self._fast = [
            (np.ascontiguousarray(L.W.T), L.b, None, (float(L.spec.params[0]), float(L.spec.params[1])))
            if L.spec.kind == "hardtanh"
            else (np.ascontiguousarray(L.W.T), L.b, L.act, None)
            for L in self._layers
        ]
        W, b = self._out
        self._S0T = np.ascontiguousarray(self.S0.T)
        self._TWT = np.ascontiguousarray((self.T @ W).T)  # (n_last, n_xt)
        self._Tb = self.T @ b  # (n_xt,)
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

    # ------------------------------------------------------------ steady state
    def kappa(self, r: FloatArray) -> FloatArray:
        """``kappa(x*(r), r)`` for ``r`` of shape ``(m, n_r)`` (2-D)."""
        w = r
        for L in self._layers:
            w = L.act(w @ L.W.T + L.b)
        W, b = self._out
        return w @ W.T + b

    def xt_star(self, r: FloatArray) -> FloatArray:
        """``xt*(r)`` for ``r`` of shape ``(..., n_r)`` -> ``(..., n_xt)``."""
        if r.ndim == 2:
            return self._xt_star2(r)
        return self._xt_star2(r.reshape(-1, self.n_r)).reshape(*r.shape[:-1], self.n_xt)

    def _xt_star2(self, r: FloatArray) -> FloatArray:
        """``xt*(r)`` for 2-D ``r`` (m, n_r): the one evaluation behind :meth:`xt_star` and :meth:`level`."""
        out = np.dot(r, self._S0T)
        out += np.dot(self._hidden(r), self._TWT)
        out += self._Tb
        return out

    def _hidden(self, r: FloatArray) -> FloatArray:
        """The last hidden layer's output at the steady-state inputs of ``r`` (m, n_r)."""
        w = r
        for WT, b, act, clip in self._fast:
            w = np.dot(w, WT)
            w += b
            if clip is None:
                w = act(w)
            else:
                np.maximum(w, clip[0], out=w)
                np.minimum(w, clip[1], out=w)
        return w

    def xt_star_derivative(self, r: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``xt*(r)`` and ``d xt*/dr`` for ``r`` (m, n_r): shapes (m, n_xt), (m, n_xt, n_r).

        Forward mode through the layers with :meth:`Activation.derivative` (at a kink of a
        piecewise-linear activation the smaller one-sided slope: the table only uses it for
        interpolation, never for a bound).
        """
        m = r.shape[0]
        w, dw = r, np.broadcast_to(np.eye(self.n_r), (m, self.n_r, self.n_r))
        for L in self._layers:
            v = w @ L.W.T + L.b
            dv = np.einsum("ij,mjk->mik", L.W, dw)
            w, dw = L.act(v), L.spec.derivative(v)[..., None] * dv
        W, b = self._out
        kap, dk = w @ W.T + b, np.einsum("ij,mjk->mik", W, dw)
        s = r @ self.S0.T + kap @ self.T.T
        ds = self.S0[None] + np.einsum("ij,mjk->mik", self.T, dk)
        return s, ds

    def derivative_enclosure(self, lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Sound elementwise bounds on ``d kappa(x*(r), r) / dr`` for ``r`` in the box ``[lo, hi]``.

        ``lo``, ``hi`` (m, n_r): m boxes. Interval arithmetic: pre-activation boxes of every
        layer (``W`` split into its positive and negative parts), the activation's
        :meth:`~gym_nntrack.model.activations.Activation.slope_range` on each box (rounded outwards),
        and the interval products of the chain rule. Returns ``(dk_lo, dk_hi)`` of shape
        (m, n_u, n_r), widened by a relative ``1e-9`` plus ``1e-12`` for the rounding of these
        interval operations themselves.
        """
        w_lo, w_hi = lo, hi
        m = lo.shape[0]
        d_lo = np.broadcast_to(np.eye(self.n_r), (m, self.n_r, self.n_r)).copy()
        d_hi = d_lo.copy()
        for L in self._layers:
            Wp, Wn = np.maximum(L.W, 0.0), np.minimum(L.W, 0.0)
            v_lo = w_lo @ Wp.T + w_hi @ Wn.T + L.b
            v_hi = w_hi @ Wp.T + w_lo @ Wn.T + L.b
            dv_lo = np.einsum("ij,mjk->mik", Wp, d_lo) + np.einsum("ij,mjk->mik", Wn, d_hi)
            dv_hi = np.einsum("ij,mjk->mik", Wp, d_hi) + np.einsum("ij,mjk->mik", Wn, d_lo)
            g_lo, g_hi = L.spec.slope_range(v_lo, v_hi)  # slopes >= 0 (monotone activations)
            g_lo, g_hi = g_lo[..., None], g_hi[..., None]
            cands = np.stack([g_lo * dv_lo, g_lo * dv_hi, g_hi * dv_lo, g_hi * dv_hi])
            d_lo, d_hi = cands.min(axis=0), cands.max(axis=0)
            w_lo, w_hi = L.act(v_lo), L.act(v_hi)  # monotone
        W, _ = self._out
        Wp, Wn = np.maximum(W, 0.0), np.minimum(W, 0.0)
        k_lo = np.einsum("ij,mjk->mik", Wp, d_lo) + np.einsum("ij,mjk->mik", Wn, d_hi)
        k_hi = np.einsum("ij,mjk->mik", Wp, d_hi) + np.einsum("ij,mjk->mik", Wn, d_lo)
        pad = 1e-9 * np.maximum(np.abs(k_lo), np.abs(k_hi)) + 1e-12
        return k_lo - pad, k_hi + pad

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
        zs = np.dot(r, self._A)
        zs += np.dot(self._hidden(r), self._B)
        zs += self._c
        z = np.dot(xt, self._E) - zs
        y = np.dot(z, self._PQ)
        y *= z
        return np.dot(y, self._ones_z)
