"""The one steady state ``xt*(r)`` of a network controller (paper eq. steady_state).

:class:`SteadyStateMap` is the single evaluation of ``xt*(r)`` of a tracking loop with a
network controller: :meth:`gym_nntrack.model.loop.TrackingLoop.steady_state` /
:meth:`~gym_nntrack.model.loop.TrackingLoop.xt_star`, the certificate's level
(:class:`gym_nntrack.governor.level.LevelFunction` extends it) and the reference governor all
run it (issue 13 item 2). :class:`SteadyState` is the record of one steady state. Both are
re-exported by :mod:`gym_nntrack.model.loop`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from gym_nntrack.model.loop import TrackingLoop
    from gym_nntrack.model.network import Network

__all__ = ["SteadyState", "SteadyStateMap"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SteadyState:
    """Steady state of the loop for a constant reference ``r``.

    Attributes
    ----------
    r : reference; x : plant state ``x*``; xi : integrator ``xi*`` (empty without
    integrator); xt : augmented ``[x*; xi*]``; u : total plant input ``u*``;
    kappa : network output ``kappa(x*, r)``; v : pre-activations ``[v^1*; ...; v^l*]``;
    w : activations ``[w^1*; ...; w^l*]``.
    """

    r: FloatArray
    x: FloatArray
    xi: FloatArray
    xt: FloatArray
    u: FloatArray
    kappa: FloatArray
    v: FloatArray
    w: FloatArray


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


class SteadyStateMap:
    """``xt*(r)`` of a tracking loop with integrator and a network controller (paper eq. steady_state).

    ``xt*(r) = [x*; xi*]``, ``x* = M r``, ``xi* = k_xi^{-1} (M_u r - kappa(x*, r))``, evaluated as
    ``r S0' + kappa(r) T'`` with ``kappa(x*(r), r) = net((Hx M + Hr) r)``: the network input at
    the steady state is linear in ``r``, so the first layer is folded to ``W^0 (Hx M + Hr)``
    (``n_r`` columns). This is the single evaluation of the steady state of a network: the
    loop's :meth:`TrackingLoop.xt_star` / :meth:`TrackingLoop.steady_state`, and through
    :class:`gym_nntrack.governor.level.LevelFunction` (a subclass) :meth:`Certificate.level`
    and the reference governor.

    It also gives ``d xt*/dr`` (forward mode) and a sound interval enclosure of
    ``d kappa(x*(r), r)/dr`` on a box of references, which the governor's table uses.

    Parameters
    ----------
    loop : TrackingLoop
        With integrator (``M``, ``M_u``, ``k_xi``).
    network : Network
        With its input maps.

    Raises
    ------
    ValueError
        Without the integrator or without input maps (:meth:`TrackingLoop.steady_input_map`).

    Notes
    -----
    No input validation: the callers validate shapes and finiteness.
    """

    def __init__(self, loop: TrackingLoop, network: Network) -> None:
        self.Hs = loop.steady_input_map(network)  # (n_in, n_r); raises without integrator
        n_x, n_r = loop.n_x, loop.n_r
        self.n_r, self.n_xt = n_r, loop.n_xt
        assert loop.M is not None and loop.M_u is not None
        kinv = np.linalg.inv(loop.k_xi)
        self.M_u = loop.M_u
        #: xt*(r) = r S0' + kappa(r) T'
        self.S0 = np.vstack([loop.M, kinv @ loop.M_u])  # (n_xt, n_r)
        self.T = np.vstack([np.zeros((n_x, n_r)), -kinv])  # (n_xt, n_u)
        acts = network.activations
        hidden = list(zip(network.weights[:-1], network.biases[:-1], acts, strict=True))
        self._layers: list[_Layer] = []
        if hidden:
            W0, b0, a0 = hidden[0]
            self._layers.append(_Layer(W0 @ self.Hs, b0, _act(a0), a0))
            self._layers += [_Layer(W, b, _act(a), a) for W, b, a in hidden[1:]]
            self._out = (network.weights[-1], network.biases[-1])
        else:  # a single affine layer
            self._out = (network.weights[-1] @ self.Hs, network.biases[-1])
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

    def kappa(self, r: FloatArray) -> FloatArray:
        """``kappa(x*(r), r)`` for ``r`` of shape ``(m, n_r)`` (2-D), on the layers of :meth:`xt_star`."""
        W, b = self._out
        return self._hidden(r) @ W.T + b

    def xt_star(self, r: FloatArray) -> FloatArray:
        """``xt*(r)`` for ``r`` of shape ``(..., n_r)`` -> ``(..., n_xt)``."""
        if r.ndim == 2:
            return self._xt_star2(r)
        return self._xt_star2(r.reshape(-1, self.n_r)).reshape(*r.shape[:-1], self.n_xt)

    def _xt_star2(self, r: FloatArray) -> FloatArray:
        """``xt*(r)`` for 2-D ``r`` (m, n_r): the one evaluation behind :meth:`xt_star` and the level."""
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

    def steady_state(self, r: FloatArray) -> SteadyState:
        """The :class:`SteadyState` of one reference ``r`` (n_r,), every field from one pass.

        ``xt`` is bit for bit :meth:`xt_star`; ``v``, ``w`` are the pre-activations and
        activations of the hidden layers at the folded steady-state input, ``kappa`` the
        network output, ``u = M_u r``.
        """
        rr = r.reshape(1, self.n_r)
        vs, ws = [], []
        w = rr
        for WT, b, act, clip in self._fast:
            v = np.dot(w, WT)
            v += b
            vs.append(v[0].copy())
            w = act(v) if clip is None else np.minimum(np.maximum(v, clip[0]), clip[1])
            ws.append(w[0])
        xt = np.dot(rr, self._S0T)
        xt += np.dot(w, self._TWT)
        xt += self._Tb
        W, b = self._out
        k = (w @ W.T + b)[0]
        n_x = self.n_xt - self.n_r
        x, xi = xt[0, :n_x], xt[0, n_x:]
        v_all = np.concatenate(vs) if vs else np.zeros(0)
        w_all = np.concatenate(ws) if ws else np.zeros(0)
        return SteadyState(r, x.copy(), xi.copy(), xt[0], r @ self.M_u.T, k, v_all, w_all)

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
