"""A rigorous enclosure of the certificate's level near a boundary crossing (``n_r = 1``).

The per-step projection (:class:`~gym_nntrack.governor.step.StepProjector`) locates the
crossing ``level(xt, rho) = target`` on a fine cell with a polynomial model and then has to
*prove* that its answer is admissible by the certificate's own ``level()``. The exact way is
one call of the level function on probes around the model root; this module gives a bound that
decides without any network evaluation (docs/design.md section 4, "relaxed exactness"), and
the exact probes run whenever it cannot decide. On that path the reported level of the answer
is its upper bound ``U(r_a)`` (within about ``1e-12`` of the certificate's value).

The proof (every step is a sound inequality; ``u = 2^-53``, ``gamma_k = k u / (1 - k u)``)
-----------------------------------------------------------------------------------------

*What is bounded.* The certificate's level (:meth:`LevelFunction.level`) evaluates, for a
scalar ``r``, ``V(r) = z' M z`` with ``z = r A + w(r) B + c - [xt; 0]``, ``M = blkdiag(P, Q)``,
``w(r)`` the last hidden layer of the (folded) network at the steady-state input of ``r``.
``A, B, c, M`` and the layer weights are the evaluator's own float64 constants; ``V`` below
means the exact real value of this formula with those constants, ``V_fl`` the value
``level()`` returns.

1. **Interpolation (Lemma 1).** On a fine cell ``c`` the nodes ``phi_{c-1} .. phi_{c+2}`` carry
   the tabulated ``w_k``; ``w3(r) = sum_k l_k(r) w_k`` is their cubic Lagrange interpolant. For
   ``r`` in ``[phi_{c-1}, phi_{c+2}]``, componentwise
   ``|w(r) - sum_k l_k(r) w(phi_k)| <= |omega(r)| / 24 * M4_c``, ``omega(r) = prod_k (r - phi_k)``
   (the Lagrange remainder, ``w`` being C^4 there), with ``M4_c >= sup |w''''|`` on that span.
   ``M4_c`` (:func:`derivative_bounds`): Faa di Bruno through the layers with absolute values,
   ``|v^(k)| <= |W| |w_in^(k)|`` and, for ``w = sigma(v)``,
   ``|w'| <= S1 V1``, ``|w''| <= S2 V1^2 + S1 V2``, ``|w'''| <= S3 V1^3 + 3 S2 V1 V2 + S1 V3``,
   ``|w''''| <= S4 V1^4 + 6 S3 V1^2 V2 + S2 (3 V2^2 + 4 V1 V3) + S1 V4``, where ``S_k`` is the
   supremum of ``|sigma^(k)|`` over the reals (tanh: with ``t = tanh``, ``tanh' = 1 - t^2``,
   ``tanh'' = -2 t (1 - t^2)``, ``tanh''' = -2 (1 - t^2)(1 - 3 t^2)``,
   ``tanh'''' = 8 t (1 - t^2)(2 - 3 t^2)``, polynomials in ``t`` in ``[-1, 1]`` whose maxima are
   ``1, 4/(3 sqrt 3), 2, 4.0859...``; sigmoid ``(1 + tanh(v/2))/2``: ``S_k = 2^-(k+1)`` times
   those). A piecewise-linear activation is C^4 on the cell only when no kink lies in the
   pre-activation interval of the span (interval arithmetic, widened outwards); then its slope
   is constant and ``S1`` is that slope, ``S2 = S3 = S4 = 0``; otherwise ``M4_c = inf`` and the
   bound does not decide (the exact probes run).
2. **Tabulated nodes and the evaluation of ``w3`` (Lemma 2).** The stored ``w_k`` are the
   float outputs of the same layers, ``|w_k - w(phi_k)| <= dw`` (Lemma 4). ``w3`` is evaluated
   in Python floats: each ``l_k`` carries at most 14 roundings (the differences ``r - phi_j``,
   the products, the tabulated ``1 / prod (phi_k - phi_j)``), the sum 4 more, so
   ``|fl(w3(r)) - w(r)| <= E(r) := |omega(r)|/24 M4_c + Lambda(r) (dw + gamma_20 w_max)``
   with ``Lambda(r) = sum_k |l_k(r)|`` (the Lebesgue function at ``r``) and ``w_max >= |w|`` on
   the range; ``omega`` and ``Lambda`` are computed with a factor ``1 + 1e-9`` (above their
   own 8 roundings).
3. **The level as a quadratic in ``w`` (Lemma 3).** For fixed ``r``, ``V`` is a convex quadratic
   in ``w``: with ``w = w3 + D``, ``V = V(w3) + g' D + D' H D``, ``g = 2 B M z(w3)``,
   ``H = B M B'`` (psd). Hence for ``|D| <= E``: ``V <= V(w3) + |g|' E + E' |H| E`` and
   ``V >= V(w3) - |g|' E``.
4. **Floating point (Lemma 4).** Standard forward error bounds, which hold for any order of
   summation (BLAS) and with or without fused multiply-adds: ``|fl(x'y) - x'y| <= gamma_n |x|'|y|``.
   The activation ``tanh`` is assumed accurate to 4 ulps (numpy's and glibc's documented
   accuracy; an absolute error ``<= 8u`` since ``|tanh| <= 1``); ``max`` / ``min`` are exact.
   Layer by layer: ``|v_fl - v| <= |W| d_in + gamma_{n+1} (|W| a_in + |b|)`` and
   ``d_out <= s_max |v_fl - v| + err_act``, with ``a_in >= |w_in|`` from interval arithmetic
   over the whole range (plus ``d_in``): this is ``dw``. ``z`` takes at most ``m + 4``
   roundings per component, so ``|z_fl - z| <= dz := |B|' dw + gamma_{m+4} (|r| |A| + w_max |B|
   + |c| + |xt|)``; the quadratic form adds ``|fl(z_fl' M z_fl) - z_fl' M z_fl| <= gamma_{2N}
   |z_fl|' |M| |z_fl|``, and ``|z_fl' M z_fl - z' M z| <= 2 |M z|' dz + dz' |M| dz``. On the
   region ``V <= 4``, ``|z_i| <= sqrt(4 (M^-1)_ii)`` and ``|(M z)_i| <= sqrt(4 M_ii)``
   (Cauchy-Schwarz) and ``|xt_i| <= |xt*_i| + sqrt(4 (P^-1)_ii)``. So one constant
   ``mu = mu_level + mu_py`` bounds the error of the certificate's ``level()``
   (``|V_fl - V| <= mu_level``) plus that of this module's own Python evaluation of ``V(w3)``
   (the same formula with ``dw = 0``: ``mu_py``), plus ``16 u`` for the final sums of ``U`` and
   ``Lo`` below (at most three roundings of terms of total size ``<= 2.1`` once ``U <= 2``).
   ``g`` is used as ``|g_py| + 1e-6 g_max``, the pad far above its rounding.
5. **Decision.** At a point ``r`` of the span, ``U(r) = V_py(w3) + (|g| + pad)' E + E'|H|E + mu``
   and ``Lo(r) = V_py(w3) - (|g| + pad)' E - mu``. If ``U(r) <= 2``, then ``V(w3) <= 4`` (the
   relative rounding of a positive definite form is at most ``gamma_{2N} N cond(M)``, that of
   ``z`` at most ``gamma_{m+4} (1 + (|r| |A| + w_max |B| + |c| + |xt*|) sqrt(lambda_max(M)))``
   once ``z' M z >= 4``; their sum is checked below ``0.01`` when the bound is built, else the
   bound is off) and
   ``V(r) <= 2.01``, so both ``mu`` terms apply and ``Lo(r) <= V_fl(r) <= U(r)``. The caller
   accepts ``r_a`` when ``U(r_a) <= target`` (``level(xt, r_a) <= target < 1`` by the
   certificate's own arithmetic, in any batch shape: the bounds of Lemma 4 do not depend on the
   order of summation) and needs ``Lo(r_b) > target`` with ``U(r_b) <= 2`` at a point
   ``r_b`` towards the request: the boundary of ``{V_fl <= target}`` is crossed within
   ``delta = |r_b - r_a|`` of the answer (the resolution; at most ``resolution`` times the
   range width, else the exact probes run).

Everything here is computed once per governor except :meth:`LevelBound.enclose` (one state,
Python floats, no numpy call) and :meth:`LevelBound.enclose_rows` (the same for many rows, in
numpy: the same roundings per term).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import mul, sub
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.governor.floats import level_form

__all__ = ["LevelBound", "ProjectionConfig", "derivative_bounds"]

FloatArray = NDArray[np.float64]
_U = 2.0**-53


def _gamma(k: int) -> float:
    return k * _U / (1.0 - k * _U)


#: sup |d^k tanh / dv^k|, k = 1..4, rounded up (module notes, Lemma 1)
_TANH_SUP = (1.0, 0.76981, 2.0, 4.0860)
#: activation kinds with a C^4 piece between kinks: (kink points, slopes) read from the params
_PIECEWISE = ("relu", "leaky_relu", "hardtanh", "identity")


@dataclass(frozen=True)
class ProjectionConfig:
    """How the per-step projection proves its answer (docs/design.md, "relaxed exactness").

    Attributes
    ----------
    exact : bool
        True: always the exact probes (one call of the certificate's level function per
        intervening step, the answer a few ulps from the boundary). False (default): the
        rigorous bound of :class:`LevelBound` first, the exact probes when it cannot decide.
    resolution : float
        Largest accepted distance ``delta`` between the answer and the boundary, as a fraction
        of the certified range's width (bound path only).
    """

    exact: bool = False
    resolution: float = 1e-9

    def __post_init__(self) -> None:
        if not (isinstance(self.resolution, float | int) and 0.0 < float(self.resolution) < 1.0):
            raise ValueError(f"resolution must lie in (0, 1), got {self.resolution!r}")


def _act_sups(act: Any, lo: FloatArray, hi: FloatArray) -> tuple[Any, ...]:
    """``(S1, S2, S3, S4)`` per unit and cell (Lemma 1): global sups (scalars), or a constant
    slope / inf per unit and cell."""
    k = act.kind
    if k in ("tanh", "sigmoid"):  # sigmoid^(k)(v) = 2^-(k+1) tanh^(k)(v / 2); the same on every cell
        scale = [1.0 if k == "tanh" else 0.5 ** (j + 2) for j in range(4)]
        return tuple(np.float64(s * f) for s, f in zip(_TANH_SUP, scale, strict=True))
    if k not in _PIECEWISE:
        inf = np.full(lo.shape, np.inf)
        return inf, inf, inf, inf
    if k == "identity":
        s1 = np.ones(lo.shape)
        kinks: tuple[float, ...] = ()
    elif k == "hardtanh":
        a, b = act.params
        kinks = (a, b)
        s1 = np.where((lo > a) & (hi < b), 1.0, 0.0)
    else:
        kinks = (0.0,)
        slope_neg = 0.0 if k == "relu" else act.params[0]
        s1 = np.where(lo > 0.0, 1.0, slope_neg)
    smooth = np.ones(lo.shape, bool)
    for x in kinks:
        smooth &= (hi < x) | (lo > x)
    s1 = np.where(smooth, s1, np.inf)
    zero = np.where(smooth, 0.0, np.inf)
    return s1, zero, zero, zero


def _interval_layers(fn: Any, lo: FloatArray, hi: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
    """Pre-activation intervals ``(v_lo, v_hi)`` (m, n_l) of every hidden layer on boxes ``[lo, hi]``."""
    out = []
    w_lo, w_hi = lo, hi
    for L in fn._layers:
        Wp, Wn = np.maximum(L.W, 0.0), np.minimum(L.W, 0.0)
        v_lo = w_lo @ Wp.T + w_hi @ Wn.T + L.b
        v_hi = w_hi @ Wp.T + w_lo @ Wn.T + L.b
        # the rounding of these sums: gamma_{n+2} (|W| max|w| + |b|) for any summation order
        # (review: a pad relative to |v| alone can miss a kink under cancellation), plus slack
        a_w = np.maximum(np.abs(w_lo), np.abs(w_hi))
        pad = _gamma(L.W.shape[1] + 2) * (a_w @ np.abs(L.W).T + np.abs(L.b))
        pad += 1e-9 * np.maximum(np.abs(v_lo), np.abs(v_hi)) + 1e-12
        v_lo, v_hi = v_lo - pad, v_hi + pad
        out.append((v_lo, v_hi))
        # monotone activations; widened by the activation's own rounding (Lemma 4)
        w_lo, w_hi = L.spec(v_lo) - 16 * _U, L.spec(v_hi) + 16 * _U
    return out


def derivative_bounds(fn: Any, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """``M4 >= sup |d^4 w / dr^4|`` of the last hidden layer on each span ``[lo, hi]`` (m, n_w).

    Lemma 1 of the module notes; ``inf`` where a piecewise-linear activation has a kink in the
    span's pre-activation interval or the activation kind has no bound.
    """
    boxes = _interval_layers(fn, lo[:, None], hi[:, None])
    m = lo.size
    D = [np.ones((m, 1)), np.zeros((m, 1)), np.zeros((m, 1)), np.zeros((m, 1))]  # |r^(k)|
    off = np.zeros(m, bool)  # spans where some unit has no bound (a kink): M4 = inf there
    for L, (v_lo, v_hi) in zip(fn._layers, boxes, strict=True):
        aW = np.abs(L.W)
        V1, V2, V3, V4 = (d @ aW.T for d in D)
        S = _act_sups(L.spec, v_lo, v_hi)
        bad = ~np.isfinite(S[0])
        if bad.any():
            off |= bad.any(axis=1)
            S = tuple(np.where(bad, 0.0, Sk) for Sk in S)
        S1, S2, S3, S4 = S
        D = [
            S1 * V1,
            S2 * V1**2 + S1 * V2,
            S3 * V1**3 + 3 * S2 * V1 * V2 + S1 * V3,
            S4 * V1**4 + 6 * S3 * V1**2 * V2 + S2 * (3 * V2**2 + 4 * V1 * V3) + S1 * V4,
        ]
    return np.where(off[:, None], np.inf, D[3] * (1.0 + 1e-9))


def _act_error(act: Any, a_v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(s_max, err)``: Lipschitz constant and absolute evaluation error bound (Lemma 4)."""
    k = act.kind
    if k == "tanh":
        return np.ones_like(a_v), np.full_like(a_v, 8 * _U)
    if k == "sigmoid":  # 0.5 * (1 + tanh(0.5 v)): the tanh error halved, plus two roundings
        return np.full_like(a_v, 0.25), np.full_like(a_v, 4 * _U + 2 * _U)
    if k == "leaky_relu":
        return np.full_like(a_v, max(1.0, act.params[0])), _U * max(1.0, act.params[0]) * a_v
    return np.ones_like(a_v), np.zeros_like(a_v)  # relu, hardtanh, identity: exact


class LevelBound:
    """Tabulated last-layer values, per-cell ``M4`` and the constants of the module's proof.

    Parameters
    ----------
    fn : LevelFunction
        The certificate's level function (Thm 3, ``n_r = 1``).
    phi : (K,) array
        The fine grid (strictly increasing, ``K >= 4``).
    """

    def __init__(self, fn: Any, phi: FloatArray) -> None:
        self.fn = fn
        self.phi = phi
        K = phi.size
        self.K = K
        lo, hi = float(phi[0]), float(phi[-1])
        self.width = hi - lo
        self.W = fn._hidden(phi[:, None])  # (K, m) the tabulated nodes, by the evaluator's layers
        self.m = self.W.shape[1]
        c = np.clip(np.arange(K - 1), 1, K - 3)  # the span of cell i: nodes c-1 .. c+2
        self.M4 = derivative_bounds(fn, phi[c - 1], phi[c + 2])  # (K-1, m)
        self._setup_fp(lo, hi)
        self._setup_runtime()

    # ------------------------------------------------------------ constants
    def _setup_fp(self, lo: float, hi: float) -> None:
        """``dw``, ``w_max`` and ``mu`` of Lemma 4 (one constant for the whole range)."""
        fn = self.fn
        boxes = _interval_layers(fn, np.array([[lo]]), np.array([[hi]]))
        a_in = np.array([max(abs(lo), abs(hi))])
        d = np.zeros(1)
        for L, (v_lo, v_hi) in zip(fn._layers, boxes, strict=True):
            aW = np.abs(L.W)
            n = L.W.shape[1]
            dv = aW @ d + _gamma(n + 1) * (aW @ a_in + np.abs(L.b))
            a_v = np.maximum(np.abs(v_lo[0]), np.abs(v_hi[0])) + dv
            s, err = _act_error(L.spec, a_v)
            d = s * dv + err
            a_w = np.maximum(np.abs(L.spec(v_lo[0])), np.abs(L.spec(v_hi[0])))
            a_in = a_w + d
        self.dw = d * (1.0 + 1e-9)  # (m,)
        self.w_max = np.maximum(np.abs(self.W).max(axis=0), a_in)
        M = fn._PQ
        N = M.shape[0]
        Minv = np.linalg.inv(M)
        sig = np.sqrt(4.0 * np.abs(np.diag(Minv))) * (1.0 + 1e-6)  # |z_i| on V <= 4
        mz = np.sqrt(4.0 * np.abs(np.diag(M))) * (1.0 + 1e-6)  # |(M z)_i| on V <= 4
        n_xt = fn.n_xt
        star_max = np.abs(self.fn._xt_star2(np.array([[lo], [hi]]))).max(axis=0)
        star_max = np.maximum(
            star_max,
            np.abs(fn._S0T[0]) * max(abs(lo), abs(hi)) + np.abs(fn._TWT).T @ self.w_max + np.abs(fn._Tb),
        )
        xt_max = star_max + sig[:n_xt]
        aB = np.abs(fn._B)  # (m, N)
        x_pad = np.concatenate([xt_max, np.zeros(N - n_xt)])
        base = np.abs(fn._A[0]) * max(abs(lo), abs(hi)) + self.w_max @ aB + np.abs(fn._c) + x_pad
        dz = aB.T @ self.dw + _gamma(self.m + 4) * base
        aM = np.abs(M)
        zf = sig + dz
        mu_level = _gamma(2 * N) * zf @ aM @ zf + 2 * mz @ dz + dz @ aM @ dz
        dz0 = _gamma(self.m + 4) * base
        zf0 = sig + dz0
        mu_py = _gamma(2 * N) * zf0 @ aM @ zf0 + 2 * mz @ dz0 + dz0 @ aM @ dz0
        # + 16 u: the final sums of U and Lo (three roundings of terms of size <= 2.1 once U <= 2;
        # review of session 6: they were covered only by the slack of mu, not by the argument)
        self.mu = float(mu_level + mu_py) * (1.0 + 1e-6) + 16 * _U
        H = fn._B @ M @ fn._B.T  # (m, m)
        self.absH = np.abs(H) * (1.0 + 1e-9)
        self.g_pad = 1e-6 * 2.0 * (aB @ mz)  # (m,)
        # step 5: the relative rounding of the positive definite form (and of z) stays small
        ev = np.linalg.eigvalsh(M)
        if ev[0] > 0:
            # the form's rounding relative to z' M z, and z's own rounding relative to |z| when
            # z' M z >= 4 (then |z| >= 2 / sqrt(lambda_max); the xt part of z's terms is |z| + |xt*|)
            rel = _gamma(2 * N + self.m + 4) * N * float(ev[-1] / ev[0])
            rel += _gamma(self.m + 4) * (
                1.0 + float(np.sum(base - x_pad + np.pad(star_max, (0, N - n_xt)))) * float(np.sqrt(ev[-1]))
            )
        else:
            rel = np.inf
        #: False: the bound is off (every step takes the exact probes)
        self.ok = bool(rel < 0.01 and np.isfinite(self.mu))

    def _setup_runtime(self) -> None:
        """Python-float copies for :meth:`enclose`."""
        fn = self.fn
        K, phi = self.K, self.phi
        c = np.clip(np.arange(K - 1), 1, K - 3)
        nodes = np.stack([phi[c - 1], phi[c], phi[c + 1], phi[c + 2]], axis=1)  # (K-1, 4)
        den = np.ones((K - 1, 4))
        for k in range(4):
            for j in range(4):
                if j != k:
                    den[:, k] *= nodes[:, k] - nodes[:, j]
        smooth = np.all(np.isfinite(self.M4), axis=1) & self.ok
        #: per cell (arrays, for :meth:`enclose_rows`): its span's ends (empty where the bound
        #: does not hold), 1 / prod (phi_k - phi_j), M4 / 24
        self._s0_a = np.where(smooth, nodes[:, 0], np.inf)
        self._s1_a = np.where(smooth, nodes[:, 3], -np.inf)
        self._inv_den_a = 1.0 / den
        self._M4_a = np.where(smooth[:, None], self.M4 / 24.0 * (1.0 + 1e-9), 0.0)
        if self.m > 1:  # the same as Python floats for :meth:`enclose` (several output units)
            self._phi = phi.tolist()
            self._inv_den = self._inv_den_a.tolist()
            self._Wl = self.W.T.tolist()  # m lists of K node values
            self._s0, self._s1 = self._s0_a.tolist(), self._s1_a.tolist()
            self._M4 = self._M4_a.tolist()
        self._lam_err = (self.dw + _gamma(20) * self.w_max).tolist()
        self._A = fn._A[0].tolist()
        self._B = fn._B.tolist()
        self._c = fn._c.tolist()
        self._M = fn._PQ.tolist()
        self._absH = self.absH.tolist()
        self._gpad = self.g_pad.tolist()
        self.n_xt = fn.n_xt
        self._c_x, self._c_r = self._c[: self.n_xt], self._c[self.n_xt :]
        #: per fine cell (one output unit): span, nodes, 1 / denominators, M4/24, w at the nodes
        self._cells = self._cell_floats()
        if self.m == 1:
            self._le0, self._gp0 = self._lam_err[0], self._gpad[0]
            self._H0 = self._absH[0][0]
            #: ``z' M z`` and ``B' M z`` of ``z = r A + w B + z0``: the loops of the several-unit
            #: branch of :meth:`enclose` as one straight-line kernel (the same operations)
            self._form = level_form(self._A, self._B[0], self._M)
        self._lam_err_a = np.asarray(self._lam_err)

    def _cell_floats(self) -> list[list[float]]:
        """The per-cell floats of :meth:`enclose` (one output unit; empty otherwise), one list
        per fine cell: the span's ends, the four nodes, ``1 / prod (phi_k - phi_j)``, ``M4 / 24``
        and ``w`` at the nodes (gathered from the arrays, no arithmetic)."""
        if self.m != 1:
            return []
        K, phi = self.K, self.phi
        c = np.clip(np.arange(K - 1), 1, K - 3)
        idx = np.stack([c - 1, c, c + 1, c + 2], axis=1)
        return np.column_stack(
            [self._s0_a, self._s1_a, phi[idx], self._inv_den_a, self._M4_a[:, 0], self.W[:, 0][idx]]
        ).tolist()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cells"] = None  # rebuilt on load (a few ms; it would double the pickle)
        state.pop("_rows_tab", None)  # rebuilt on first use (:meth:`_rows_table`)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._cells = self._cell_floats()

    # --------------------------------------------------------------- runtime
    def offset(self, x: list[float]) -> list[float]:
        """``c - [x; 0]``, the state's part of ``z`` (once per step, for :meth:`enclose`)."""
        return [*map(sub, self._c_x, x), *self._c_r]  # c_k - x_k (x has n_xt entries)

    def enclose(self, z0: list[float], r: float, i: int) -> tuple[float, float]:
        """``(Lo, U)`` of the module notes (step 5) at ``r``; ``z0 = offset(x)`` of the state.

        ``r`` must lie in the span of fine cell ``i``'s nodes; ``(-inf, inf)`` outside it and on
        a cell where the bound does not hold. When ``U <= 2``: ``Lo <= level_fl(xt, r) <= U``.
        """
        if self.m == 1:  # the common case (one output unit): one tuple per cell, no loops over w
            s0, s1, n0, n1, n2, n3, i0, i1, i2, i3, m4, q0, q1, q2, q3 = self._cells[i]
            if not (s0 <= r <= s1):
                return -math.inf, math.inf
            a0, a1, a2, a3 = r - n0, r - n1, r - n2, r - n3
            l0 = a1 * a2 * a3 * i0
            l1 = a0 * a2 * a3 * i1
            l2 = a0 * a1 * a3 * i2
            l3 = a0 * a1 * a2 * i3
            om = abs(a0 * a1 * a2 * a3) * (1.0 + 1e-9)
            lam = (abs(l0) + abs(l1) + abs(l2) + abs(l3)) * (1.0 + 1e-9)
            w = l0 * q0 + l1 * q1 + l2 * q2 + l3 * q3
            E = om * m4 + lam * self._le0
            V, BMz = self._form.fn(r, w, z0)  # z = r A + w B + z0: z' M z and B' M z
            gE = (abs(2.0 * BMz) + self._gp0) * E
            mu = self.mu
            return V - gE - mu, V + gE + self._H0 * E * E + mu
        if not (self._s0[i] <= r <= self._s1[i]):
            return -math.inf, math.inf
        c = min(max(i, 1), self.K - 3)
        ph = self._phi
        a0, a1, a2, a3 = r - ph[c - 1], r - ph[c], r - ph[c + 1], r - ph[c + 2]
        iv = self._inv_den[i]
        l0 = a1 * a2 * a3 * iv[0]
        l1 = a0 * a2 * a3 * iv[1]
        l2 = a0 * a1 * a3 * iv[2]
        l3 = a0 * a1 * a2 * iv[3]
        om = abs(a0 * a1 * a2 * a3) * (1.0 + 1e-9)
        lam = (abs(l0) + abs(l1) + abs(l2) + abs(l3)) * (1.0 + 1e-9)
        M4 = self._M4[i]
        # several output units
        ws, Es = [], []
        for j, q in enumerate(self._Wl):
            ws.append(l0 * q[c - 1] + l1 * q[c] + l2 * q[c + 1] + l3 * q[c + 2])
            Es.append(om * M4[j] + lam * self._lam_err[j])
        z = [r * a + q0 for a, q0 in zip(self._A, z0, strict=True)]
        for wj, Bj in zip(ws, self._B, strict=True):
            z = [zk + wj * bk for zk, bk in zip(z, Bj, strict=True)]
        Mz = [sum(map(mul, row, z)) for row in self._M]
        gE = sum(
            (abs(2.0 * sum(map(mul, Bj, Mz))) + pj) * Ej
            for Bj, pj, Ej in zip(self._B, self._gpad, Es, strict=True)
        )
        EHE = sum(Ej * sum(map(mul, row, Es)) for Ej, row in zip(Es, self._absH, strict=True))
        V = sum(map(mul, z, Mz))
        mu = self.mu
        return V - gE - mu, V + gE + EHE + mu

    def enclose_rows(
        self, xt: FloatArray, r: FloatArray, i: NDArray[np.int64]
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`enclose` of rows ``xt`` (p, n_xt) at ``r`` (p,) in fine cells ``i`` (p,), in numpy.

        The same formula with the same roundings per term (Lemma 4 does not depend on the order
        of summation), so the same ``mu`` holds; ``(-inf, inf)`` where ``r`` is outside the span.
        The cells' constants come from one gather of :meth:`_rows_table` (the values the per-term
        gathers read, so the floats are those of the per-term form).
        """
        m = self.m
        t = np.take(self._rows_table(), i, axis=0)  # (p, 10 + 5 m)
        a = r[:, None] - t[:, 2:6]  # (p, 4): r - phi_{c-1..c+2}
        a0, a1, a2, a3 = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
        l0 = a1 * a2 * a3 * t[:, 6]
        l1 = a0 * a2 * a3 * t[:, 7]
        l2 = a0 * a1 * a3 * t[:, 8]
        l3 = a0 * a1 * a2 * t[:, 9]
        om = np.abs(a0 * a1 * a2 * a3) * (1.0 + 1e-9)
        lam = (np.abs(l0) + np.abs(l1) + np.abs(l2) + np.abs(l3)) * (1.0 + 1e-9)
        w = 10 + m  # the nodes' w: columns w + k m .. w + (k + 1) m for node k
        w3 = l0[:, None] * t[:, w : w + m]
        w3 += l1[:, None] * t[:, w + m : w + 2 * m]
        w3 += l2[:, None] * t[:, w + 2 * m : w + 3 * m]
        w3 += l3[:, None] * t[:, w + 3 * m : w + 4 * m]
        E = om[:, None] * t[:, 10:w]  # (p, m)
        E += lam[:, None] * self._lam_err_a
        fn = self.fn
        z = r[:, None] * fn._A[0] + fn._c
        z += w3 @ fn._B
        z[:, : self.n_xt] -= xt
        Mz = z @ fn._PQ
        V = (z * Mz).sum(1)
        g = 2.0 * (Mz @ fn._B.T)  # (p, m)
        gE = ((np.abs(g) + self.g_pad) * E).sum(1)
        EHE = ((E @ self.absH) * E).sum(1)
        outside = ~((t[:, 0] <= r) & (r <= t[:, 1]))
        lo = V - gE
        lo -= self.mu
        up = V + gE
        up += EHE
        up += self.mu
        lo[outside] = -np.inf
        up[outside] = np.inf
        return lo, up

    def _rows_table(self) -> FloatArray:
        """Per fine cell, the constants of :meth:`enclose_rows` in one row (built on first use):
        the span's ends, the four nodes ``phi_{c-1..c+2}``, ``1 / prod (phi_k - phi_j)``,
        ``M4 / 24`` (m columns) and ``w`` at the four nodes (4 m columns, node by node)."""
        got: Any = getattr(self, "_rows_tab", None)
        if got is None:
            K, phi = self.K, self.phi
            c = np.clip(np.arange(K - 1), 1, K - 3)
            idx = np.stack([c - 1, c, c + 1, c + 2], axis=1)
            Wn = self.W[idx].reshape(K - 1, 4 * self.m)  # (cell, node, unit) flattened
            got = self._rows_tab = np.ascontiguousarray(
                np.column_stack([self._s0_a, self._s1_a, phi[idx], self._inv_den_a, self._M4_a, Wn])
            )
        return got
