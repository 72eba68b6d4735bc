"""Certified reference governor (paper section 3.4, eq. RG) and its Gymnasium wrappers.

Given a Theorem 3 certificate ``(P, Q, r_nom)`` of the tracking loop, the governor replaces a
requested reference ``r`` by

    r_hat_k = argmin ||r - r_hat||^2  s.t.  level(xt_k, r_hat) <= 1,
    level(xt, r) = (xt - xt*(r))' P (xt - xt*(r)) + (r - r_nom)' Q (r - r_nom)     (eq. RG)

so that ``(xt_k, r_hat_k)`` always lies in the certified set ``E_{P,Q}(r_nom)``. Because
``E_{P,Q}`` is positively invariant for a constant reference (Thm 3: ``V`` does not increase),
``r_hat_{k-1}`` is admissible again at step ``k`` (recursive feasibility, DESIGN.md section 4),
so once the loop is certified it stays certified and ``y`` converges with zero offset to the
last ``r_hat``.

``xt*(r)`` is cheap: ``x* = M r``, ``u* = M_u r`` and ``xi* = k_xi^{-1} (u* - kappa(x*, r))``,
one network forward per candidate reference, batched over all candidates.

Classes
-------
ReferenceGovernor
    The projection, for one state (``__call__``) or a batch of states (``batch``).
ReferenceGovernorWrapper
    ``gymnasium.Wrapper`` applying it to a :class:`~gym_nntrack.envs.LinearTrackingEnv`.
VectorReferenceGovernorWrapper
    ``gymnasium.vector.VectorWrapper`` for the native
    :class:`~gym_nntrack.envs.LinearTrackingVectorEnv` (one batched projection per step).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from operator import mul
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "GovernorResult",
    "ReferenceGovernor",
    "ReferenceGovernorWrapper",
    "VectorReferenceGovernorWrapper",
    "CertificateMismatchError",
]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)
#: fast-path screen: a level computed by the governor's own arithmetic at most this value is
#: accepted without calling the certificate's level(); above it (the boundary layer, and every
#: projected answer) the certificate's level() decides. The two evaluations of the same formula
#: differ by rounding only (~1e-15 relative; tested), 10^6 times below the screen's margin.
_SCREEN = 1.0 - 1e-9
#: Lipschitz-guard budget: cells subdivided per refinement round (closest to r first), pieces each
_REFINE_CELLS = 32
_REFINE_PIECES = 8
#: inward offsets (in ulps) tried, in one certificate call, when the certificate's level rounds a
#: refined boundary point to just above 1
_INWARD = 2.0 ** np.arange(20)
#: a new reference is accepted only at a certificate level ``<= 1 - h``, the head-room
#: ``h = max(_HEADROOM, 16 eps S)`` with ``S`` the magnitude of the level's floating-point
#: terms sampled over the certified set (:meth:`ReferenceGovernor._setup_headroom`): the same
#: level evaluated in another batch shape (a user's ``certificate.level(xt, r)``) rounds up to
#: ~``S eps`` differently, and an accepted point must read ``<= 1`` there too. The scalar
#: projection's grid, brackets and root search aim 8 eps further inside, so that its answer
#: usually passes the acceptance in one certificate call
_HEADROOM = 16 * _EPS
#: interior points of one refined cell
_FRAC = np.linspace(0.0, 1.0, _REFINE_PIECES + 1)[1:-1]


def _relu(v: FloatArray) -> FloatArray:
    return np.maximum(v, 0.0)


def _hardtanh(v: FloatArray, lo: float, hi: float) -> FloatArray:
    return np.minimum(np.maximum(v, lo), hi)


def _identity(v: FloatArray) -> FloatArray:
    return v


def _raw_activation(act: Any) -> Any:
    """The activation as a bare (picklable) numpy function, without validation (per-step speed)."""
    k, p = act.kind, act.params
    if k == "tanh":
        return np.tanh
    if k == "relu":
        return _relu
    if k == "hardtanh":
        return functools.partial(_hardtanh, lo=p[0], hi=p[1])
    if k == "identity":
        return _identity
    return act  # sigmoid, leaky_relu: the Activation itself


#: largest network (number of weights) whose level is evaluated on Python floats for n_r = 1
_PY_MAX_WEIGHTS = 400


def _py_act(kind: str, params: tuple[float, ...]) -> Any:
    """The activation of one Python float (NaN propagates: ``max(nan, 0.0)`` is nan), or None."""
    if kind == "tanh":
        return math.tanh
    if kind == "relu":
        return lambda v: max(v, 0.0)
    if kind == "hardtanh":
        lo, hi = params
        return lambda v: min(max(v, lo), hi)
    if kind == "identity":
        return lambda v: v
    return None


class _ScalarLevel:
    """``level(xt, rho)`` of eq. (RG) on Python floats, for ``n_r = 1`` and a small network.

    The same formula as :meth:`ReferenceGovernor._level1` (first layer folded with
    ``Hs = Hx M + Hr``): for a handful of neurons plain float arithmetic is several times
    cheaper than numpy's per-call overhead. The terms that depend on ``rho`` only
    (``xt*(rho)`` and the ``Q`` term) are kept for the last ``rho``: while the request stays
    the same, a step costs one 3x3 quadratic form, with the same arithmetic as a full call.
    Results agree with the certificate's level up to rounding (~1e-15 relative; tested).
    Picklable (the closure is rebuilt on unpickling).
    """

    def __init__(self, gov: ReferenceGovernor) -> None:
        (W0Hs, b0, _), rest = gov._first, gov._layers[1:]
        acts = gov.network.activations
        self._spec = (
            W0Hs[:, 0].tolist(),
            b0.tolist(),
            [(W.tolist(), b.tolist()) for W, b, _ in rest],
            [(a.kind, tuple(float(v) for v in a.params)) for a in acts],
            gov._out[0][0].tolist(),
            float(gov._out[1][0]),
            gov._S0[:, 0].tolist(),
            gov._T[:, 0].tolist(),
            gov._P.tolist(),
            float(gov._Q[0, 0]),
            float(gov._r_nom[0]),
        )
        self._build()

    @staticmethod
    def supports(gov: ReferenceGovernor) -> bool:
        net = gov.network
        return (
            gov.n_r == 1
            and net.n_out == 1
            and sum(W.size for W in net.weights) <= _PY_MAX_WEIGHTS
            and all(_py_act(a.kind, tuple(a.params)) is not None for a in net.activations)
        )

    def _build(self) -> None:
        col, b0, rest, acts, w_out, b_out, s0, t, P, q, rn = self._spec
        tanh = math.tanh
        # (W rows, b, kind, activation, lo, hi); tanh and hardtanh inlined (the common layers)
        layers = [
            (W, b, k, _py_act(k, p), *(p if k == "hardtanh" else (0.0, 0.0)))
            for (W, b), (k, p) in zip([([[c] for c in col], b0), *rest], acts, strict=True)
        ]
        k0, act0, lo0, hi0 = layers[0][2:]
        rest_l = layers[1:]
        # the zips below pair lists whose lengths match by construction; zip(strict=...) would
        # cost ~1 us per level in keyword handling, hence plain zip (noqa B905)

        cache: list[Any] = [None, None, None, None]  # rho, [s rho], [t kappa], Q term

        def level(xl: list[float], rho: float) -> float:
            if rho == cache[0]:  # the same reference as last call: xt*(rho) and Q term cached
                _, sr, tk, qd = cache
                e = [x - a - b for x, a, b in zip(xl, sr, tk)]  # noqa: B905
                return sum(map(mul, e, [sum(map(mul, row, e)) for row in P])) + qd
            if k0 == "tanh":  # first layer folded: W^0 Hs rho + b^0
                w = [tanh(c * rho + b) for c, b in zip(col, b0)]  # noqa: B905
            elif k0 == "hardtanh":
                w = [min(max(c * rho + b, lo0), hi0) for c, b in zip(col, b0)]  # noqa: B905
            else:
                w = [act0(c * rho + b) for c, b in zip(col, b0)]  # noqa: B905
            for W, b, k, f, lo, hi in rest_l:
                if k == "tanh":
                    w = [tanh(sum(map(mul, row, w)) + bi) for row, bi in zip(W, b)]  # noqa: B905
                elif k == "hardtanh":
                    w = [min(max(sum(map(mul, row, w)) + bi, lo), hi) for row, bi in zip(W, b)]  # noqa: B905
                else:
                    w = [f(sum(map(mul, row, w)) + bi) for row, bi in zip(W, b)]  # noqa: B905
            kap = sum(map(mul, w_out, w)) + b_out
            sr = [s * rho for s in s0]
            tk = [ti * kap for ti in t]
            e = [x - a - b for x, a, b in zip(xl, sr, tk)]  # noqa: B905
            d = rho - rn
            qd = q * d * d
            cache[:] = rho, sr, tk, qd
            return sum(map(mul, e, [sum(map(mul, row, e)) for row in P])) + qd

        self.level = level

    def __getstate__(self) -> tuple[Any, ...]:
        return self._spec

    def __setstate__(self, spec: tuple[Any, ...]) -> None:
        self._spec = spec
        self._build()


class CertificateMismatchError(ValueError):
    """The certificate does not describe the loop it is asked to govern."""


@dataclass(frozen=True)
class GovernorResult:
    """Outcome of one governor evaluation (single state, or a batch along axis 0).

    Attributes
    ----------
    requested : (n_r,) or (N, n_r)
        The reference asked for.
    applied : (n_r,) or (N, n_r)
        ``r_hat``, the reference to apply.
    intervened : bool or (N,) bool
        ``applied != requested``.
    level : float or (N,)
        ``level(xt, r_hat)`` (``<= 1`` when certified): the certificate's own :meth:`level`,
        or, on the fast path clear of the boundary (``<= 1 - 1e-9``), the governor's evaluation
        of the same formula. Thm 1: the Lyapunov value.
    margin : float or (N,)
        ``1 - level`` (``inf`` for a Thm 1 certificate: every reference is admissible).
    certified : bool or (N,) bool
        ``True`` when ``(xt, r_hat)`` lies in the certified set. ``False`` means no admissible
        reference was found (the state is outside every certified ellipse): ``applied`` then
        holds the previous applied reference (or the request when there is none) and nothing is
        guaranteed.
    """

    requested: FloatArray
    applied: FloatArray
    intervened: Any
    level: Any
    margin: Any
    certified: Any

    def info(self) -> dict[str, Any]:
        """The ``info["governor"]`` dictionary of the wrappers."""
        return {
            "requested": self.requested,
            "applied": self.applied,
            "intervened": self.intervened,
            "level": self.level,
            "margin": self.margin,
            "certified": self.certified,
        }


class ReferenceGovernor:
    """Reference governor of the paper's eq. (RG) for a certificate.

    Parameters
    ----------
    certificate : gym_nntrack.Certificate
        A *certified* certificate. Theorem 3 (``"reference-set"``): the projection (RG).
        Theorem 2 (``"local"``): its single reference is the only admissible one.
        Theorem 1 (``"global"``): every reference is admissible (``r_hat = r``).
    grid : int
        Grid points over the certificate's reference range for scalar references (>= 3).
    max_refine : int
        Refinement rounds of the Lipschitz guard (see Notes).

    Raises
    ------
    ValueError
        If the certificate is not certified or has no integrator.

    Notes
    -----
    **Fast path.** When ``level(xt, r) <= 1`` the answer is ``r`` after one level evaluation
    (one network forward, a few small products). Values ``<= 1 - 1e-9`` from the governor's
    own evaluation are accepted directly; values in the boundary layer above that are decided
    by the certificate's :meth:`level` (the two evaluations differ by rounding, ~1e-15).
    For ``n_r = 1`` and a network of at most a few hundred weights (tanh, relu, hardtanh,
    identity layers) that evaluation runs on Python floats and keeps ``xt*(r)`` of the last
    ``r``, so a step with an unchanged request costs one small quadratic form;
    :class:`ReferenceGovernorWrapper` feeds it the env's own float copy of the state.

    **Scalar references (``n_r = 1``), exact.** The admissible set
    ``S(xt) = {rho : level(xt, rho) <= 1}`` lies inside the certificate's reference range
    ``[lo, hi]`` (the ``Q`` term alone must be ``<= 1``) but need not be an interval, because
    ``xt*(rho)`` is nonlinear in ``rho``. The governor evaluates ``level`` on a grid over
    ``[lo, hi]`` plus the candidates ``clip(r, lo, hi)``, the previous ``r_hat`` and ``r_nom``
    (all in one batched call). The closest admissible point is the end of an admissible run
    facing ``r``: on each side of ``r`` the nearest admissible candidate and its inadmissible
    neighbour towards ``r`` bracket a boundary, which a safeguarded regula falsi (Illinois
    steps, a bisection after three one-sided rounds) refines until the bracket is at most
    ``4 eps max(|rho|, max|r| of the range)`` wide (a few ulps on the reference's scale),
    always keeping the admissible end. The answer is the closer of the two refined ends.
    With an admissible previous ``r_hat`` at distance ``D`` from ``r`` (recursive
    feasibility), only ``[r - D, r + D]`` can hold a closer point: the grid then covers that
    window (at least as densely as ``grid`` points over ``[lo, hi]``, at least 17 points).
    All rows of a batch run these steps together (batched grid evaluation, selection, guard
    and refinement; one level evaluation per regula-falsi round for all open brackets).

    *What a grid can miss* is an admissible island narrower than the spacing between two
    inadmissible candidates that lie between ``r`` and the bracket. The guard: with the
    Lipschitz bound ``||P^{1/2} (xt*(a) - xt*(b))|| <= L |a - b|`` (``L`` from the spectral
    norms of ``P^{1/2}[M; k_xi^{-1} M_u]``, ``P^{1/2}[0; k_xi^{-1}]``, the weights, the global
    activation slopes and ``Hx M + Hr``), an admissible ``rho`` needs
    ``||xt - xt*(rho)||_P <= 1``, so a cell ``[a, b]`` with both ends inadmissible contains no
    admissible point when ``(e_a + e_b - L (b - a)) / 2 > 1`` (``e`` the P-norm error at the
    ends). Cells closer to ``r`` than the best bracket that this test cannot clear are
    subdivided (``max_refine`` rounds of 16 points); if some still cannot be cleared, an
    island narrower than that resolution is not excluded (counted in
    :attr:`unresolved_cells`). Inside one bracket (a width of one grid cell) the refinement
    finds *a* boundary point; a second crossing inside that same cell is not excluded.

    **Vector references (``n_r > 1``).** When ``xt*(r)`` is affine in ``r`` (output-error
    feedback, where ``Hx M + Hr = 0``, or a network of identity layers) ``S(xt)`` is an
    ellipsoid ``(rho - c)' H (rho - c) <= gamma``; the governor projects onto it exactly
    through its secular equation (eigendecomposition of ``H``, Newton on the Lagrange
    multiplier) and, if rounding puts the point outside, bisects the multiplier towards the
    admissible side with the certificate's level. Otherwise (nonlinear ``xt*``) it runs a
    projected search: bisection along the segments from the admissible anchors (previous
    ``r_hat``, ``r_nom``) towards ``r``, then a local SLSQP polish that is accepted only if
    admissible and closer. It returns an admissible point at least as close as those segment
    points, *locally* optimal; global optimality is not guaranteed in this case.

    **Numerical safety.** Every projected ``r_hat`` (``intervened=True``, ``certified=True``)
    has been checked with the certificate's own ``level(xt, r_hat) <= 1 - h``. The head-room
    ``h = max(16 eps, 16 eps S)`` comes from the size ``S`` of the level's floating-point terms,
    sampled over the certified set (:meth:`_setup_headroom`; ``h`` is about 180 eps for the
    shipped network), because the same level evaluated in another batch shape, as a user's
    ``certificate.level(xt, r_hat)``, may round up to ~``S`` eps higher. A request passed
    through unchanged was either checked the same way or has a level at least ``1e-9`` below
    1. That check is one certificate call for all projected rows (a single state is checked in
    the 1-D form ``level(xt, r_hat)``); the projection aims 8 eps further inside, so it
    normally passes. If it fails for a refined point, points 1, 2, 4, ... ulps inwards are
    tried (one more call), then the closest admissible grid candidate that passes it. A
    request, or a previous ``r_hat`` kept as fallback, that is admissible but within the
    head-room of the boundary is moved the few ulps inwards that pass the check (scalar
    references); the previous ``r_hat`` is otherwise reported certified only if it passes the
    same check.

    **Outside every certified ellipse.** When no admissible reference exists, the result has
    ``certified=False`` and ``applied`` holds the previous ``r_hat`` (or the request when there
    is none); nothing is guaranteed and nothing pretends otherwise.
    """

    def __init__(self, certificate: Any, grid: int = 129, max_refine: int = 3) -> None:
        if not bool(getattr(certificate, "certified", False)):
            raise ValueError(
                f"the certificate is not certified (status {getattr(certificate, 'status', '?')!r}); "
                "a governor needs a verified certificate"
            )
        theorem = str(certificate.theorem)
        if theorem not in ("global", "local", "reference-set"):
            raise ValueError(f"unknown certificate theorem {theorem!r}")
        if theorem == "reference-set" and getattr(certificate, "sectors", None) == "paper":
            raise ValueError(
                "the certificate uses the paper's Thm 3 sectors (chords about v*(r_nom) only), which "
                "are not sound for references r != r_nom; the governor needs sectors='sound' or "
                "'sound-tight' (see DESIGN.md section 3)"
            )
        certificate.verify()  # never trust a status string: re-check from network and plant
        loop = certificate.loop
        if not loop.integrator:
            raise ValueError("the governor needs the tracking loop with integrator (offset-free tracking)")
        if int(grid) < 3:
            raise ValueError(f"grid must be >= 3, got {grid}")
        self.certificate = certificate
        self.theorem = theorem
        self.loop = loop
        self.network = certificate.network
        self.n_r = loop.n_r
        self.n_xt = loop.n_xt
        self.grid = int(grid)
        self.max_refine = int(max_refine)
        #: cells the Lipschitz guard could not clear at the finest refinement (cumulative)
        self.unresolved_cells = 0
        self._py = None
        if theorem == "reference-set":
            self._setup_reference_set()
        elif theorem == "local":
            self._ref = loop.reference(certificate.reference).copy()
        if theorem != "global":
            self._setup_headroom()

    # ------------------------------------------------------------------ setup
    def _setup_reference_set(self) -> None:
        cert, loop, net = self.certificate, self.loop, self.network
        n_x, n_r = loop.n_x, loop.n_r
        self._P = np.array(cert.P, dtype=np.float64)
        self._Q = np.array(cert.Q, dtype=np.float64)
        self._r_nom = loop.reference(cert.r_nom).astype(np.float64)
        kinv = np.linalg.inv(loop.k_xi)
        # xt*(rho) = rho S0' + kappa(rho) T'  with kappa(rho) = net(rho Hs')
        self._S0 = np.vstack([loop.M, kinv @ loop.M_u])  # (n_xt, n_r)
        self._T = np.vstack([np.zeros((n_x, n_r)), -kinv])  # (n_xt, n_r)
        self._Hs = loop.steady_input_map(net)  # (n_in, n_r)
        lo, hi = cert.reference_range
        self._lo = np.asarray(lo, dtype=np.float64).reshape(n_r)
        self._hi = np.asarray(hi, dtype=np.float64).reshape(n_r)
        # Lipschitz bound of rho -> P^{1/2} xt*(rho)
        w, V = np.linalg.eigh(self._P)
        Ph = V @ np.diag(np.sqrt(np.maximum(w, 0.0))) @ V.T
        l_net = 1.0
        for W in net.weights:
            l_net *= np.linalg.norm(W, 2)
        for act in net.activations:
            a, b = act.global_slope
            l_net *= max(abs(a), abs(b))
        self._lip = float(
            np.linalg.norm(Ph @ self._S0, 2)
            + np.linalg.norm(Ph @ self._T, 2) * l_net * np.linalg.norm(self._Hs, 2)
        )
        self._affine = bool(
            np.max(np.abs(self._Hs), initial=0.0) <= 1e-12 * max(1.0, np.max(np.abs(net.Hr), initial=1.0))
            or all(a.kind == "identity" for a in net.activations)
        )
        if n_r == 1:
            self._grid = np.linspace(self._lo[0], self._hi[0], self.grid)
        self._unit_grids: dict[int, FloatArray] = {}  # linspace(0, 1, g) of the search windows
        #: the scale of "machine precision" of a reference: roots stop at 4 eps max(|r|, this)
        self._ref_scale = float(max(np.max(np.abs(self._lo)), np.max(np.abs(self._hi)), 1e-300))
        self._layers = [
            (W, b, _raw_activation(a))
            for W, b, a in zip(net.weights[:-1], net.biases[:-1], net.activations, strict=True)
        ]
        self._out = (net.weights[-1], net.biases[-1])
        W0, b0, act0 = self._layers[0]
        self._first = (W0 @ self._Hs, b0, act0)
        self._py: _ScalarLevel | None = _ScalarLevel(self) if _ScalarLevel.supports(self) else None

    def _level1(self, xt: FloatArray, r: FloatArray) -> float:
        """Level of one ``(xt, r)`` with as few numpy calls as possible (the per-step fast path)."""
        (W0Hs, b0, act0), rest = self._first, self._layers[1:]
        w = act0(W0Hs @ r + b0)  # first layer folded: W^0 (Hx M + Hr) r + b^0
        for W, b, act in rest:
            w = act(W @ w + b)
        e = xt - self._S0 @ r - self._T @ (self._out[0] @ w + self._out[1])
        d = r - self._r_nom
        return float(e @ self._P @ e + d @ self._Q @ d)

    # ------------------------------------------------------------- internals
    def _xt_star(self, rho: FloatArray) -> FloatArray:
        """``xt*(rho)`` for ``rho`` of shape ``(..., n_r)`` (evaluated as one 2-D batch)."""
        (W0Hs, b0, act0), rest = self._first, self._layers[1:]
        r2 = rho.reshape(-1, rho.shape[-1])  # 2-D products: much faster than stacked matmuls
        w = act0(r2 @ W0Hs.T + b0)
        for W, b, act in rest:
            w = act(w @ W.T + b)
        kappa = w @ self._out[0].T + self._out[1]
        return (r2 @ self._S0.T + kappa @ self._T.T).reshape(*rho.shape[:-1], self.n_xt)

    def _terms(self, xt: FloatArray, rho: FloatArray) -> tuple[FloatArray, FloatArray]:
        """P-norm squared of ``xt - xt*(rho)`` and the Q term; ``xt`` (m, n_xt), ``rho`` (m, K, n_r)."""
        m, k = rho.shape[:2]
        e = (xt[:, None, :] - self._xt_star(rho)).reshape(m * k, self.n_xt)
        d = (rho - self._r_nom).reshape(m * k, self.n_r)
        return ((e @ self._P) * e).sum(-1).reshape(m, k), ((d @ self._Q) * d).sum(-1).reshape(m, k)

    def _fast_level(self, xt: FloatArray, rho: FloatArray) -> FloatArray:
        ep, qq = self._terms(xt, rho)
        return ep + qq

    def _cert_level(self, xt: FloatArray, r: FloatArray) -> FloatArray:
        """The certificate's own level for rows ``xt`` (m, n_xt), ``r`` (m, n_r) -> (m,).

        One row is checked in the 1-D form ``level(xt_i, r_i)`` - the call a user makes for one
        state (a batched evaluation may round differently in the last bits).
        """
        if xt.shape[0] == 1:
            return np.asarray(self.certificate.level(xt[0], r[0]), dtype=np.float64).reshape(1)
        lev = np.asarray(self.certificate.level(xt, r), dtype=np.float64)
        return np.broadcast_to(lev, xt.shape[:1]).copy() if lev.ndim == 0 else lev.reshape(xt.shape[0])

    def _setup_headroom(self) -> None:
        """The accepted level ``1 - max(16 eps, 16 eps S)`` and the search target 8 eps inside.

        ``S`` is the largest value of ``|e|'|P||e| + 2 |P e|'(|xt| + |xt*|) + |d|'|Q||d| +
        2 |Q d|'(|r| + |r_nom|)`` (``e = xt - xt*(r)``, ``d = r - r_nom``) on the boundary of the
        certified set, sampled at 257 references (Thm 2: its one) times the ``P`` axes and 16
        fixed random directions: the size of the rounding of ``e`` and of the quadratic forms,
        which is what two evaluation orders of the same level can differ by (measured: up to
        about ``S`` eps; the head-room is 16 times that).
        """
        cert = self.certificate
        P = np.asarray(cert.P, dtype=np.float64)
        n = P.shape[0]
        rng = np.random.default_rng(0)
        w, V = np.linalg.eigh(P)
        dirs = np.vstack([V.T, -V.T, rng.standard_normal((16, n))])
        dirs /= np.sqrt(np.einsum("ki,ij,kj->k", dirs, P, dirs))[:, None]  # unit P-norm
        if self.theorem == "reference-set":
            n_r = self.n_r
            if n_r == 1:
                u = np.linspace(-1.0, 1.0, 257)[:, None]
            else:
                g = rng.standard_normal((257, n_r))
                u = g / np.linalg.norm(g, axis=1, keepdims=True) * rng.random((257, 1)) ** (1 / n_r)
            refs = self._r_nom + np.linalg.solve(np.linalg.cholesky(self._Q).T, u.T).T
            rad = np.sqrt(np.maximum(1.0 - np.sum(u * u, axis=1), 0.0))
            stars, Q = self._xt_star(refs), self._Q
        else:
            refs = self._ref[None]
            rad, stars, Q = np.ones(1), cert.xt_star(self._ref)[None], np.zeros((self.n_r, self.n_r))
        e = (rad[:, None, None] * dirs[None]).reshape(-1, n)  # (refs x dirs, n)
        star = np.repeat(stars, dirs.shape[0], axis=0)
        r = np.repeat(refs, dirs.shape[0], axis=0)
        d = r - (self._r_nom if self.theorem == "reference-set" else r)
        xt = star + e
        terms = (
            (np.abs(e) @ np.abs(P) * np.abs(e)).sum(-1)
            + 2 * (np.abs(e @ P) * (np.abs(xt) + np.abs(star))).sum(-1)
            + (np.abs(d) @ np.abs(Q) * np.abs(d)).sum(-1)
            + 2 * (np.abs(d @ Q) * (np.abs(r) + np.abs(r - d))).sum(-1)
        )
        self._accept = 1.0 - max(_HEADROOM, 16.0 * _EPS * float(np.max(terms)))
        self._target = self._accept - 8 * _EPS

    # ------------------------------------------------------------ validation
    def _check_xt(self, xt: ArrayLike, batch: bool) -> FloatArray:
        arr = np.asarray(xt, dtype=np.float64)
        want = f"(N, {self.n_xt})" if batch else f"({self.n_xt},)"
        if (batch and (arr.ndim != 2 or arr.shape[1] != self.n_xt)) or (
            not batch and arr.shape != (self.n_xt,)
        ):
            raise ValueError(f"augmented state xt must have shape {want}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("augmented state xt contains NaN or inf")
        return arr

    def _check_r(self, r: ArrayLike, name: str, batch: bool, n: int = 0) -> FloatArray:
        arr = np.asarray(r, dtype=np.float64)
        if not batch and arr.ndim == 0 and self.n_r == 1:
            arr = arr.reshape(1)
        if batch and arr.ndim == 1 and self.n_r == 1 and arr.shape[0] == n:
            arr = arr.reshape(n, 1)
        want = (n, self.n_r) if batch else (self.n_r,)
        if arr.shape != want:
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or inf")
        return arr

    # ------------------------------------------------------------------- API
    def level(self, xt: ArrayLike, r: ArrayLike) -> FloatArray:
        """The certificate's ``level(xt, r)`` (eq. RG's constraint function), batched."""
        return np.asarray(self.certificate.level(np.asarray(xt, float), np.asarray(r, float)))

    def __call__(self, xt: ArrayLike, r: ArrayLike, previous: ArrayLike | None = None) -> GovernorResult:
        """``r_hat`` for one augmented state.

        Parameters
        ----------
        xt : (n_xt,) array
            Current augmented state ``[x; xi]``.
        r : (n_r,) array (or a scalar when ``n_r = 1``)
            Requested reference.
        previous : (n_r,) array, optional
            Previous ``r_hat`` (a candidate, and the hold value when nothing is admissible).

        Raises
        ------
        ValueError
            On wrong shapes or NaN/inf in ``xt``, ``r`` or ``previous``.
        """
        lev = np.inf
        if self.theorem == "reference-set":
            # fast path: shapes checked here, NaN/inf propagate into the level (never <= screen)
            # and are rejected by the full validation below
            xt_a = np.asarray(xt, dtype=np.float64)
            r_a = np.asarray(r, dtype=np.float64)
            if r_a.ndim == 0:
                r_a = r_a.reshape(1)
            if xt_a.shape == (self.n_xt,) and r_a.shape == (self.n_r,):
                if self._py is not None:
                    lev = self._py.level(xt_a.tolist(), float(r_a[0]))
                else:
                    with np.errstate(invalid="ignore", over="ignore"):
                        lev = self._level1(xt_a, r_a)
                if lev <= _SCREEN:  # one level evaluation, clear of the boundary
                    return GovernorResult(r_a, r_a.copy(), False, lev, 1.0 - lev, True)
        return self._decide(xt, r, previous, lev)

    def _decide(self, xt: ArrayLike, r: ArrayLike, previous: ArrayLike | None, lev: float) -> GovernorResult:
        """:meth:`__call__` after the fast-path screen (``lev``: the governor's level of ``r``)."""
        xt_a = self._check_xt(xt, batch=False)
        r_a = self._check_r(r, "reference r", batch=False)
        prev = None if previous is None else self._check_r(previous, "previous reference", batch=False)
        if self.theorem == "global":
            lev = float(self._cert_level(xt_a[None], r_a[None])[0])
            return GovernorResult(r_a, r_a.copy(), False, lev, np.inf, True)
        if self.theorem == "local" or lev <= 1.0 + 1e-9:  # boundary layer: the certificate decides
            lev = float(self._cert_level(xt_a[None], r_a[None])[0])
            if lev <= self._accept:
                return GovernorResult(r_a, r_a.copy(), False, lev, 1.0 - lev, True)
        res = self._slow(xt_a[None], r_a[None], None if prev is None else prev[None])
        return GovernorResult(
            r_a.copy(),
            res.applied[0],
            bool(res.intervened[0]),
            float(res.level[0]),
            float(res.margin[0]),
            bool(res.certified[0]),
        )

    def batch(self, xt: ArrayLike, r: ArrayLike, previous: ArrayLike | None = None) -> GovernorResult:
        """``r_hat`` for a batch of states (rows); all fields are arrays along axis 0.

        ``previous`` may hold NaN rows for "no previous reference" (e.g. right after a reset).
        """
        xt_a = self._check_xt(xt, batch=True)
        n = xt_a.shape[0]
        r_a = self._check_r(r, "reference r", batch=True, n=n)
        prev = None
        if previous is not None:
            prev = np.asarray(previous, dtype=np.float64)
            if prev.ndim == 1 and self.n_r == 1:
                prev = prev.reshape(-1, 1)
            if prev.shape != (n, self.n_r):
                raise ValueError(f"previous reference must have shape {(n, self.n_r)}, got {prev.shape}")
            if np.any(np.isinf(prev)):
                raise ValueError("previous reference contains inf")
        if self.theorem == "global":
            lev = self._cert_level(xt_a, r_a)
            return GovernorResult(
                r_a, r_a.copy(), np.zeros(n, bool), lev, np.full(n, np.inf), np.ones(n, bool)
            )
        if self.theorem == "reference-set":
            lev = self._fast_level(xt_a, r_a[:, None, :])[:, 0]
            near = (lev > _SCREEN) & (lev <= 1.0 + 1e-9)
            if np.any(near):
                lev[near] = self._cert_level(xt_a[near], r_a[near])
        else:
            lev = self._cert_level(xt_a, r_a)
        ok = lev <= _SCREEN
        edge = np.flatnonzero(~ok & (lev <= 1.0))
        if edge.size:  # the boundary layer: accepted with the rounding head-room
            ok[edge] = lev[edge] <= self._accept
        applied = r_a.copy()
        certified = ok.copy()
        level = lev.copy()
        bad = np.flatnonzero(~ok)
        if bad.size:
            res = self._slow(xt_a[bad], r_a[bad], None if prev is None else prev[bad])
            applied[bad] = res.applied
            certified[bad] = res.certified
            level[bad] = res.level
        intervened = np.any(applied != r_a, axis=1)
        return GovernorResult(r_a, applied, intervened, level, 1.0 - level, certified)

    # -------------------------------------------------------------- slow path
    def _slow(self, xt: FloatArray, r: FloatArray, prev: FloatArray | None) -> GovernorResult:
        """Rows whose request is not admissible."""
        m = xt.shape[0]
        if prev is None:
            prev = np.full_like(r, np.nan)
        if self.theorem == "local":
            cand = np.broadcast_to(self._ref, r.shape).copy()
            lev = self._cert_level(xt, cand)
            found = lev <= self._accept
        elif self.n_r == 1:
            cand, found, checked = self._project_scalar(xt, r[:, 0], prev[:, 0])
            cand = cand[:, None]
        else:
            cand = np.empty_like(r)
            found = np.zeros(m, bool)
            for i in range(m):
                c = self._project_vector(xt[i], r[i], prev[i])
                if c is not None:
                    cand[i], found[i] = c, True
        has_prev = ~np.isnan(prev).any(axis=1)
        applied = np.where(found[:, None], cand, np.where(has_prev[:, None], prev, r))
        if self.theorem == "reference-set" and self.n_r == 1:
            # found rows: the certificate's level from the final check; unfound rows: the level
            # is only reported (every candidate was already rejected)
            level = checked.copy()
            if not found.all():
                level[~found] = self._fast_level(xt[~found], applied[~found][:, None, :])[:, 0]
        else:
            level = self._cert_level(xt, applied)
        certified = found & (level <= 1.0)
        fallback = np.flatnonzero(~found & has_prev)
        if fallback.size:  # the previous r_hat (recursive feasibility), with the same head-room
            xf, pf = xt[fallback], applied[fallback]
            level[fallback] = self._cert_level(xf, pf)
            certified[fallback] = level[fallback] <= self._accept
            if self.theorem == "reference-set" and self.n_r == 1:  # within the head-room: inwards
                for j in np.flatnonzero(~certified[fallback]):
                    hit = self._inwards(xt[fallback[j]], float(pf[j, 0]))
                    if hit is not None:
                        i = fallback[j]
                        applied[i, 0], level[i], certified[i] = hit[0], hit[1], True
        intervened = np.any(applied != r, axis=1)
        return GovernorResult(r, applied, intervened, level, 1.0 - level, certified)

    # ----------------------------------------------------- scalar projection
    def _project_scalar(  # noqa: C901 -- the exact projection's steps, batched; see class Notes
        self, xt: FloatArray, r: FloatArray, prev: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Exact scalar projection for rows ``xt`` (m, n_xt), ``r`` (m,), ``prev`` (m,) (NaN = none).

        All rows at once: one batched level evaluation of the candidate grid, batched bracket
        selection and Lipschitz guard, batched refinement rounds and one batched root search.
        Returns ``(r_hat, found, level)``; where found, ``r_hat`` has passed the certificate's
        level check (one call for all rows) and ``level`` is that check's value.
        """
        m = xt.shape[0]
        lo, hi = self._lo[0], self._hi[0]
        rc = np.minimum(np.maximum(r, lo), hi)  # (np.clip's wrapper costs more than the work)
        prev_c = np.where(np.isnan(prev), rc, prev)
        # search window: with an admissible previous r_hat at distance D from r, no admissible
        # point outside [r - D, r + D] is closer than it; the window's grid is at least as
        # dense as the global one (``grid`` points over the whole range)
        with np.errstate(invalid="ignore", over="ignore"):
            if m == 1 and self._py is not None:
                lev_p = np.array([self._py.level(xt[0].tolist(), float(prev_c[0]))])
            else:
                lev_p = self._fast_level(xt, prev_c[:, None, None])[:, 0]
        win = lev_p <= self._target
        dist = np.abs(prev_c - r)
        wl = np.where(win, np.maximum(lo, r - dist), lo)
        wh = np.where(win, np.minimum(hi, r + dist), hi)
        g = self.grid
        if hi > lo:
            g = int(min(g, max(17, np.ceil((g - 1) * np.max(wh - wl) / (hi - lo)) + 1)))
        c = np.empty((m, g + 3))
        unit = self._unit_grids.get(g)
        if unit is None:
            unit = self._unit_grids[g] = np.linspace(0.0, 1.0, g)
        c[:, :g] = wl[:, None] + (wh - wl)[:, None] * unit
        c[:, g - 1] = wh
        c[:, g] = rc
        c[:, g + 1] = prev_c
        c[:, g + 2] = self._r_nom[0]
        c.sort(axis=1)
        e2, q = self._terms(xt, c[..., None])
        rows = np.arange(m)
        # per row: rc admissible, and the brackets facing r with level - self._target at the ends:
        # left (la admissible, lb not), right (ra admissible, rb not)
        exact, has_l, has_r = np.zeros(m, bool), np.zeros(m, bool), np.zeros(m, bool)
        ends = np.full((8, m), np.nan)  # la, lb, ra, rb, fla, flb, fra, frb
        groups: list[tuple[FloatArray, FloatArray, FloatArray]] = []  # (rows, c, level - self._target)
        cur, r_cur, rc_cur = rows, r, rc
        for rnd in range(self.max_refine + 1):
            sel = self._select(c, e2, q, r_cur, rc_cur)
            cells, valid = sel["refine"]
            more = valid.any(axis=1) if rnd < self.max_refine else np.zeros(cur.size, bool)
            done = np.flatnonzero(~more)
            if done.size:  # rows whose search is settled: keep their brackets
                k = c.shape[1]
                dr = cur[done]
                i_l, i_r, ex = sel["i_l"][done], sel["i_r"][done], sel["exact"][done]
                exact[dr], has_l[dr], has_r[dr] = ex, ~ex & (i_l >= 0), ~ex & (i_r < k)
                il, ir = np.minimum(np.maximum(i_l, 0), k - 2), np.minimum(np.maximum(i_r, 1), k - 1)
                cd, fd = c[done], e2[done] + q[done] - self._target
                loc = np.arange(done.size)
                for n_, (arr, col) in enumerate(
                    [
                        (cd, il),
                        (cd, il + 1),
                        (cd, ir),
                        (cd, ir - 1),
                        (fd, il),
                        (fd, il + 1),
                        (fd, ir),
                        (fd, ir - 1),
                    ]
                ):
                    ends[n_, dr] = arr[loc, col]
                self.unresolved_cells += int(sel["n_uncleared"][done].sum())
                groups.append((dr, cd, fd))
            if not more.any():
                break
            sub = np.flatnonzero(more)
            c, e2, q = self._refine(
                xt[cur[sub]], c[sub], e2[sub], q[sub], rc_cur[sub], sel["j"][sub], cells[sub], valid[sub]
            )
            cur, r_cur, rc_cur = cur[sub], r_cur[sub], rc_cur[sub]
        la, lb, ra, rb, fla, flb, fra, frb = ends
        out = np.where(exact, rc, np.nan)
        found = exact.copy()
        inner = np.full(m, np.nan)  # admissible bracket end behind each refined answer
        upper = np.minimum(np.where(has_l, np.abs(la - r), np.inf), np.where(has_r, np.abs(ra - r), np.inf))
        # prune brackets that cannot win: their far (inadmissible) end is no closer than the other's
        keep_l = has_l & ((np.abs(lb - r) < upper) | (np.abs(la - r) == upper))
        keep_r = has_r & ((np.abs(rb - r) < upper) | (np.abs(ra - r) == upper))
        br_rows = np.concatenate([rows[keep_l], rows[keep_r]])
        if br_rows.size:
            a0 = np.concatenate([la[keep_l], ra[keep_r]])
            b0 = np.concatenate([lb[keep_l], rb[keep_r]])
            fa0 = np.concatenate([fla[keep_l], fra[keep_r]])
            fb0 = np.concatenate([flb[keep_l], frb[keep_r]])
            ends = self._root(xt[br_rows], a0, b0, fa0, fb0)
            n_l = int(keep_l.sum())
            # left brackets first, then a right one replaces only when strictly closer
            for part in (slice(0, n_l), slice(n_l, None)):
                rr, ee, aa = br_rows[part], ends[part], a0[part]
                better = ~found[rr] | (np.abs(ee - r[rr]) < np.abs(out[rr] - r[rr]))
                rr, ee, aa = rr[better], ee[better], aa[better]
                out[rr], found[rr], inner[rr] = ee, True, aa
        # final check with the certificate's own level (one call for all rows); where rounding
        # differs at the boundary move inwards (towards the bracket's admissible end), then fall
        # back on the admissible candidates, closest first
        levels = np.full(m, np.nan)

        def grid_of(i: int) -> tuple[FloatArray, FloatArray]:
            return next((gc[k], gf[k]) for gr, gc, gf in groups for k in np.flatnonzero(gr == i))

        if np.any(found):
            idx = np.flatnonzero(found)
            levels[idx] = self._cert_level(xt[idx], out[idx, None])
            accept = self._accept  # accepted level (rounding head-room)
            # a request admissible on the grid but within the head-room of the boundary (its
            # window may be that one point): a few ulps inwards
            for i in idx[exact[idx] & ~(levels[idx] <= accept)]:
                hit = self._inwards(xt[i], float(out[i]))
                if hit is not None:
                    out[i], levels[i] = hit
            bad = idx[~(levels[idx] <= accept) & np.isfinite(inner[idx])]
            if bad.size:  # 1, 2, 4, ... ulps inwards: every failing row in one certificate call
                span = inner[bad] - out[bad]
                cand = (
                    out[bad, None] + np.sign(span)[:, None] * np.spacing(np.abs(out[bad]))[:, None] * _INWARD
                )
                cand = np.where(
                    np.abs(cand - out[bad, None]) <= np.abs(span)[:, None], cand, inner[bad, None]
                )
                lev_c = self._cert_level(np.repeat(xt[bad], _INWARD.size, axis=0), cand.reshape(-1, 1))
                # pick with a margin of 8 eps (other batch shapes round the level differently),
                # then accept only what passes the same check as the refined points
                ok_c = lev_c.reshape(cand.shape) <= self._target
                first = np.argmax(ok_c, axis=1)
                hit = bad[ok_c.any(axis=1)]
                if hit.size:
                    pick = cand[ok_c.any(axis=1), first[ok_c.any(axis=1)]]
                    lev_p = self._cert_level(xt[hit], pick[:, None])
                    good = lev_p <= accept
                    out[hit[good]], levels[hit[good]] = pick[good], lev_p[good]
            for i in idx[~(levels[idx] <= accept)]:
                found[i] = False
                tries = [out[i] + t * (inner[i] - out[i]) for t in 10.0 ** np.arange(-14.0, 1.0)]
                ci, fi = grid_of(int(i))
                feas_i = fi <= 0.0
                order = np.argsort(np.abs(ci - r[i]), kind="stable")
                for cand in [*(t for t in tries if np.isfinite(t)), *ci[order][feas_i[order]]]:
                    lev_c = self._cert_level(xt[i : i + 1], np.array([[cand]]))[0]
                    if lev_c <= self._accept:
                        out[i], found[i], levels[i] = cand, True, lev_c
                        break
        return out, found, levels

    def _select(
        self, c: FloatArray, e2: FloatArray, q: FloatArray, r: FloatArray, rc: FloatArray
    ) -> dict[str, Any]:
        """Brackets facing ``r`` on sorted candidate rows ``c`` (m, k), and the guard's uncleared cells.

        Returns ``exact`` (``rc`` admissible), ``j`` (index of ``rc``), ``i_l`` / ``i_r`` (nearest
        admissible candidate left / right of ``rc``; ``-1`` / ``k`` when none), ``n_uncleared`` and
        ``refine = (cells, valid)``: per row the (at most ``_REFINE_CELLS``) uncleared cells closest
        to ``r``, padded where ``valid`` is False.
        """
        m, k = c.shape
        feas = (e2 + q) <= self._target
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
        # Lipschitz guard on inadmissible-inadmissible cells between the brackets and r; the
        # cell touching a bracket's inadmissible end is left out (next to a boundary no
        # Lipschitz bound can clear a cell, see the class notes)
        lo_cell = np.where(i_l >= 0, i_l + 2, 0)  # cells (t, t+1) for lo_cell <= t < hi_cell
        hi_cell = np.where(i_r < k, i_r - 2, k - 1)
        t = idx[:-1]
        en = np.sqrt(np.maximum(e2, 0.0))
        c0, c1 = c[:, :-1], c[:, 1:]
        width = c1 - c0
        # admissible needs ||xt - xt*(rho)||_P <= sqrt(1 - Q (rho - r_nom)^2) on the cell
        rn = self._r_nom[0]
        dq = np.maximum(0.0, np.maximum(c0 - rn, rn - c1))
        thr = np.sqrt(np.minimum(np.maximum(1.0 - self._Q[0, 0] * dq**2, 0.0), 1.0))
        cleared = (en[:, :-1] + en[:, 1:] - self._lip * width) > 2.0 * thr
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
        n_cells = min(_REFINE_CELLS, k - 1)
        if n_unc.any():
            key = np.where(relevant, dist, np.inf)
            cells = np.argsort(key, axis=1, kind="stable")[:, :n_cells]
            valid = np.take_along_axis(relevant, cells, axis=1)
        else:
            cells = np.zeros((m, 0), np.int64)
            valid = np.zeros((m, 0), bool)
        return {
            "exact": exact,
            "j": j,
            "i_l": i_l,
            "i_r": i_r,
            "n_uncleared": n_unc,
            "refine": (cells, valid),
        }

    def _refine(
        self,
        xt: FloatArray,
        c: FloatArray,
        e2: FloatArray,
        q: FloatArray,
        rc: FloatArray,
        j: FloatArray,
        cells: FloatArray,
        valid: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Subdivide the selected cells of every row into ``_REFINE_PIECES``.

        ``cells`` (m, n) holds each row's cells closest to ``r`` first; where ``valid`` is False
        (a row with fewer cells) the new points are copies of ``rc`` with its values (no
        evaluation, so equal candidates keep equal levels).
        """
        m = c.shape[0]
        rows = np.arange(m)
        n = int(valid.sum(axis=1).max())
        cells, valid = cells[:, :n], valid[:, :n]
        frac = _FRAC
        c0 = np.take_along_axis(c, cells, axis=1)
        c1 = np.take_along_axis(c, cells + 1, axis=1)
        new = (c0[..., None] + (c1 - c0)[..., None] * frac).reshape(m, -1)  # (m, n (pieces - 1))
        pe, pq = self._terms(xt, new[..., None])
        vs = np.repeat(valid, _REFINE_PIECES - 1, axis=1)
        new = np.where(vs, new, rc[:, None])
        ne2 = np.where(vs, pe, e2[rows, j][:, None])
        nq = np.where(vs, pq, q[rows, j][:, None])
        c2 = np.concatenate([c, new], axis=1)
        order = np.argsort(c2, axis=1, kind="stable")
        take = np.take_along_axis
        return (
            take(c2, order, axis=1),
            take(np.concatenate([e2, ne2], axis=1), order, axis=1),
            take(np.concatenate([q, nq], axis=1), order, axis=1),
        )

    def _root(
        self, xt: FloatArray, a: FloatArray, b: FloatArray, fa: FloatArray, fb: FloatArray
    ) -> FloatArray:
        """Boundary of ``level <= 1`` in brackets ``[a, b]`` (``a`` admissible, ``b`` not), batched.

        The iteration of :meth:`_root1` for all brackets at once (one batched level evaluation
        per round for the brackets still open): Illinois regula falsi, a bisection after three
        rounds that moved the same end, points kept ``2 eps |x|`` inside the bracket, until
        ``|b - a| <= 4 eps max(|a|, |b|, s)`` (see there). ``fa``, ``fb`` are ``level - self._target`` at
        the ends (from the candidate evaluation). Returns the admissible ends ``a`` (never an
        unchecked point).
        """
        if a.shape[0] <= 2:  # few brackets: the same iteration on Python floats, one at a time
            return np.array(
                [self._root1(xt[i], *map(float, (a[i], b[i], fa[i], fb[i]))) for i in range(a.shape[0])]
            )
        a, b = a.astype(np.float64).copy(), b.astype(np.float64).copy()
        fa, fb = fa.astype(np.float64).copy(), fb.astype(np.float64).copy()
        n = a.shape[0]
        ref = self._ref_scale
        side = np.zeros(n, np.int64)  # +1: a moved last, -1: b moved last
        same = np.zeros(n, np.int64)  # rounds in a row that moved the same end
        for _ in range(400):
            lo_e, hi_e = np.minimum(a, b), np.maximum(a, b)
            act = np.flatnonzero(hi_e - lo_e > 4 * _EPS * np.maximum(np.maximum(np.abs(a), np.abs(b)), ref))
            if act.size == 0:
                break
            if act.size <= 2 and self._py is not None:  # the last few: cheaper on Python floats
                for i in act.tolist():
                    a[i] = self._root1(xt[i], float(a[i]), float(b[i]), float(fa[i]), float(fb[i]))
                break
            A, B, FA, FB, S, SM = a[act], b[act], fa[act], fb[act], side[act], same[act]
            LO, HI = lo_e[act], hi_e[act]
            bis = SM >= 3
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                sec = B - FB * (B - A) / (FB - FA)
            x = np.where(~bis & (FB != FA) & np.isfinite(sec), sec, 0.5 * (A + B))
            SM = np.where(bis, 0, SM)
            delta = 2 * _EPS * np.maximum(np.abs(x), ref)
            x = np.where(HI - LO > 2 * delta, np.minimum(np.maximum(x, LO + delta), HI - delta), x)
            fx = self._fast_level(xt[act], x[:, None, None])[:, 0] - self._target
            bad = fx > 0.0  # inadmissible: the new b (Illinois: halve fa if b moved before)
            new_side = np.where(bad, -1, 1)
            a[act] = np.where(bad, A, x)
            b[act] = np.where(bad, x, B)
            fa[act] = np.where(bad, np.where(S == -1, 0.5 * FA, FA), fx)
            fb[act] = np.where(bad, fx, np.where(S == 1, 0.5 * FB, FB))
            same[act] = np.where(S == new_side, SM + 1, 1)
            side[act] = new_side
        return a

    def _root1(self, xt: FloatArray, a: float, b: float, fa: float, fb: float) -> float:
        """:meth:`_root` for one bracket on Python floats (``fa``, ``fb``: level - target at the ends).

        One level per round: the Illinois regula-falsi point (a bisection after three rounds
        that moved the same end), kept at least ``delta = 2 eps |x|`` inside the bracket so that
        a point within one ulp of the boundary collapses the bracket in the next round. Stops
        at ``|b - a| <= 4 eps max(|a|, |b|, s)`` with ``s`` the largest ``|r|`` of the
        certificate's reference range (machine precision on the reference's own scale: near
        ``r = 0`` a relative test would chase rounding noise of the level down to denormals);
        returns the admissible end ``a``.
        """
        py = self._py
        target = self._target
        if py is not None:
            xl = xt.tolist()
            lev = py.level

            def g(p: float) -> float:
                return lev(xl, p) - target
        else:
            xt1 = xt[None]

            def g(p: float) -> float:
                return float(self._fast_level(xt1, np.array([[[p]]]))[0, 0]) - target

        side = same = 0  # side: the end moved last (+1 a, -1 b); same: rounds in a row it did
        ref = self._ref_scale
        for _ in range(400):
            lo_e, hi_e = (a, b) if a < b else (b, a)
            if hi_e - lo_e <= 4 * _EPS * max(abs(a), abs(b), ref):
                break
            x = 0.5 * (a + b)
            if same >= 3:
                same = 0
            elif fb != fa:
                sec = b - fb * (b - a) / (fb - fa)
                if math.isfinite(sec):
                    x = sec
            delta = 2 * _EPS * max(abs(x), ref)
            if hi_e - lo_e > 2 * delta:
                x = min(max(x, lo_e + delta), hi_e - delta)
            fx = g(x)
            if fx > 0.0:  # inadmissible: the new b
                b, fb = x, fx
                if side == -1:
                    fa *= 0.5
                same = same + 1 if side == -1 else 1
                side = -1
            else:
                a, fa = x, fx
                if side == 1:
                    fb *= 0.5
                same = same + 1 if side == 1 else 1
                side = 1
        return a

    # ----------------------------------------------------- vector projection
    def _project_vector(self, xt: FloatArray, r: FloatArray, prev: FloatArray) -> FloatArray | None:
        """Projection for ``n_r > 1``: exact for affine ``xt*(r)``, else projected search."""
        if self._affine:
            return self._project_ellipsoid(xt, r)
        return self._project_search(xt, r, prev)

    def _ok(self, xt: FloatArray, rho: FloatArray) -> bool:
        return bool(self._cert_level(xt[None], rho[None])[0] <= self._accept)

    def _inwards(self, xt: FloatArray, rho: float) -> tuple[float, float] | None:
        """The closest of ``rho -+ 2^k ulps`` (k < 64, inside the reference range) that the
        certificate accepts with margin, as ``(reference, level)``; None if none does. For a
        point admissible but within the rounding head-room of the boundary (one call)."""
        lo, hi = self._lo[0], self._hi[0]
        steps = np.spacing(max(abs(rho), abs(lo), abs(hi))) * 2.0 ** np.arange(64)
        probe = np.clip(np.concatenate([rho - steps, rho + steps]), lo, hi)
        rows = np.repeat(xt[None], probe.size, axis=0)
        lev = self._cert_level(rows, probe[:, None])
        ok = np.flatnonzero(lev <= self._target)
        if not ok.size:
            return None
        k = ok[np.argmin(np.abs(probe[ok] - rho))]
        return float(probe[k]), float(lev[k])

    def _project_ellipsoid(self, xt: FloatArray, r: FloatArray) -> FloatArray | None:  # noqa: C901 -- secular equation, safeguarded
        """Exact projection onto ``{rho : (rho - c)' H (rho - c) <= gamma}`` (affine ``xt*``)."""
        n_r = self.n_r
        s0 = self._xt_star(np.zeros((1, n_r)))[0]
        S = self._xt_star(np.eye(n_r)) - s0  # rows: columns of the affine map
        S = S.T
        P, Q = self._P, self._Q
        H = S.T @ P @ S + Q
        g = S.T @ P @ (xt - s0) + Q @ self._r_nom
        c = np.linalg.solve(H, g)
        gamma = 1.0 - float(self._fast_level(xt[None], c[None, None])[0, 0])
        if gamma < 0.0:
            return None
        lam, V = np.linalg.eigh(H)
        z = V.T @ (r - c)

        def point(mu: float) -> FloatArray:
            return c + V @ (z / (1.0 + mu * lam))

        def phi(mu: float) -> float:
            return float(np.sum(lam * z**2 / (1.0 + mu * lam) ** 2))

        if phi(0.0) <= gamma and self._ok(xt, r):
            return r.copy()
        # Newton on psi(mu) = 1/sqrt(phi(mu)) - 1/sqrt(gamma) (increasing in mu), from mu = 0
        mu = 0.0
        if gamma > 0.0:
            for _ in range(100):
                ph = phi(mu)
                dph = float(np.sum(-2.0 * lam**2 * z**2 / (1.0 + mu * lam) ** 3))
                step = -(ph**-0.5 - gamma**-0.5) / (-0.5 * ph**-1.5 * dph)
                if not np.isfinite(step):
                    break
                mu = max(mu + step, 0.0)
                if abs(step) <= 4 * _EPS * max(mu, 1.0):
                    break
        # bracket [lo_mu inadmissible, hi_mu admissible] with the certificate's level, then bisect
        hi_mu = None
        for cand in (mu * (1 + 1e-12), mu * (1 + 1e-8), mu * (1 + 1e-4), 2 * mu + 1.0):
            if self._ok(xt, point(cand)):
                hi_mu = cand
                break
        if hi_mu is None:
            hi_mu = 2 * mu + 1.0
            for _ in range(200):
                hi_mu *= 4.0
                if self._ok(xt, point(hi_mu)):
                    break
            else:
                return c.copy() if self._ok(xt, c) else None
        lo_mu = 0.0
        for cand in (mu * (1 - 1e-8), mu * (1 - 1e-4)):
            if cand < hi_mu and not self._ok(xt, point(cand)):
                lo_mu = cand
                break
        for _ in range(2000):
            mid = 0.5 * (lo_mu + hi_mu)
            if mid in (lo_mu, hi_mu):
                break
            if self._ok(xt, point(mid)):
                hi_mu = mid
            else:
                lo_mu = mid
        return point(hi_mu)

    def _project_search(self, xt: FloatArray, r: FloatArray, prev: FloatArray) -> FloatArray | None:
        """Projected search for nonlinear ``xt*`` with ``n_r > 1`` (locally optimal)."""
        anchors = [a for a in (prev, self._r_nom) if np.all(np.isfinite(a)) and self._ok(xt, a)]
        if not anchors:
            return None
        best = None
        for a in anchors:
            t_ok, t_bad = 0.0, 1.0  # bisection along a + t (r - a): keep the admissible end
            for _ in range(60):
                t = 0.5 * (t_ok + t_bad)
                if self._ok(xt, a + t * (r - a)):
                    t_ok = t
                else:
                    t_bad = t
            p = a + t_ok * (r - a)
            if best is None or np.linalg.norm(p - r) < np.linalg.norm(best - r):
                best = p
        assert best is not None
        from scipy.optimize import minimize

        sol = minimize(
            lambda p: float(np.sum((p - r) ** 2)),
            best,
            jac=lambda p: 2.0 * (p - r),
            constraints=[
                {"type": "ineq", "fun": lambda p: 1.0 - self._fast_level(xt[None], p[None, None])[0, 0]}
            ],
            method="SLSQP",
            options={"maxiter": 50, "ftol": 1e-14},
        )
        if sol.success and np.all(np.isfinite(sol.x)):
            p = np.asarray(sol.x, dtype=np.float64)
            # pull the polished point back onto the admissible side along the segment from best
            for _ in range(60):
                if self._ok(xt, p):
                    break
                p = 0.5 * (p + best)
            if self._ok(xt, p) and np.linalg.norm(p - r) < np.linalg.norm(best - r):
                best = p
        return best


# ---------------------------------------------------------------------------- certificate match
def _close(a: ArrayLike, b: ArrayLike) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-12, atol=1e-15))


def _network_clip(network: Any) -> tuple[FloatArray, FloatArray] | None:
    """``(low, high)`` of a final clip layer added by ``Network.with_output_clip``, else None."""
    if network.n_hidden_layers == 0 or network.activations[-1].kind != "hardtanh":
        return None
    W, b = network.weights[-1], network.biases[-1]
    if W.shape[0] != W.shape[1] or np.any(W != np.diag(np.diag(W))) or np.any(np.diag(W) <= 0):
        return None
    lo_p, hi_p = network.activations[-1].params
    d = np.diag(W)
    return d * lo_p + b, d * hi_p + b


def check_certificate(certificate: Any, env: Any, network: Any | None = None) -> None:
    """Refuse a certificate that does not describe ``env``'s loop (and ``network``).

    Refuses an env with plant input saturation (``u_max``), which no certificate models, and
    compares plant ``(A, B, C, Ts)``, ``k_xi``, the observation maps ``Hx, Hr`` of the
    certified network with the env's, and the env's action clip ``[-a_max, a_max]`` with the
    certified network's final clip layer (``Network.with_output_clip``). With ``network``
    (the policy the loop runs), its hash - or that of its clipped version - must equal the
    certificate's ``network_sha256``.

    Raises
    ------
    CertificateMismatchError
        Naming the first mismatch.
    """
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    if getattr(base, "u_max", None) is not None:
        raise CertificateMismatchError(
            f"the env saturates the plant input (u_max = {base.u_max}); certificates assume no "
            "plant saturation, so this certificate does not describe the env's loop"
        )
    cplant, eplant = certificate.plant, base.plant
    for name in ("A", "B", "C"):
        if not _close(getattr(cplant, name), getattr(eplant, name)):
            raise CertificateMismatchError(f"certificate plant {name} differs from the env's plant {name}")
    if not np.isclose(float(cplant.Ts), float(eplant.Ts), rtol=1e-12, atol=0.0):
        raise CertificateMismatchError(f"certificate sampling time {cplant.Ts} != env's {eplant.Ts}")
    if not _close(certificate.loop.k_xi, base.k_xi):
        raise CertificateMismatchError(
            f"certificate k_xi {np.asarray(certificate.loop.k_xi).tolist()} "
            f"!= env's {np.asarray(base.k_xi).tolist()}"
        )
    net = certificate.network
    if not net.has_input_maps or not (_close(net.Hx, base.Hx) and _close(net.Hr, base.Hr)):
        raise CertificateMismatchError(
            "the certified network's input maps Hx, Hr differ from the env's observation maps "
            f"(observation mode {getattr(base, 'observation_mode', '?')!r})"
        )
    a_max = getattr(base, "a_max", None)
    clip = _network_clip(net)
    if a_max is not None and np.all(np.isfinite(a_max)):
        a = np.broadcast_to(np.asarray(a_max, dtype=np.float64), (net.n_out,))
        if clip is None or not (_close(clip[0], -a) and _close(clip[1], a)):
            raise CertificateMismatchError(
                f"the env clips actions to [-a_max, a_max] with a_max = {a.tolist()} but the certified "
                "network has no matching final clip layer (certify Network.with_output_clip(-a_max, a_max))"
            )
    elif clip is not None:
        raise CertificateMismatchError(
            "the certified network ends in a clip layer but the env clips no actions"
        )
    if network is not None:
        ok = [network]
        if not network.has_input_maps:
            ok = [network.with_input_maps(base.Hx, base.Hr)]
        if a_max is not None and np.all(np.isfinite(a_max)):
            ok += [n.with_output_clip(-np.asarray(a_max), np.asarray(a_max)) for n in ok]
        want = str(certificate.network_sha256)
        if want not in {n.sha256() for n in ok}:
            raise CertificateMismatchError(
                f"network hash mismatch: the policy network ({ok[0].sha256()[:12]}...) is not the "
                f"certified one ({want[:12]}...)"
            )


def _check_chain(env: gym.Env) -> None:
    """The governed observation comes from the unwrapped env: no observation wrapper below."""
    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.ObservationWrapper):
            raise ValueError(
                f"{type(e).__name__} transforms observations below the governor; put observation "
                "wrappers above ReferenceGovernorWrapper"
            )
        e = e.env


# ------------------------------------------------------------------------------------ wrappers
class ReferenceGovernorWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Apply the certified reference governor to a :class:`~gym_nntrack.envs.LinearTrackingEnv`.

    Right after ``reset`` and after every transition the governor computes
    ``r_hat_k`` from ``xt_k`` and the env's requested reference (eq. RG) and sets it with
    ``env.unwrapped.set_applied_reference``; the returned observation therefore already
    contains the ``r_hat_k`` that the next step applies, so a policy equal to the certified
    network computes ``kappa(x_k, r_hat_k)`` - the loop the certificate covers.

    Parameters
    ----------
    env : gymnasium.Env
        A ``LinearTrackingEnv`` (e.g. ``gym.make("gym_nntrack/PendulumTracking-v0")``), with
        no observation-transforming wrapper between it and this wrapper.
    certificate : gym_nntrack.Certificate
        A certified certificate of this env's loop.
    network : gym_nntrack.Network, optional
        The policy network the loop runs; its hash is checked against the certificate.
    grid : int
        Grid size of the scalar search (see :class:`ReferenceGovernor`).

    Raises
    ------
    CertificateMismatchError
        Plant, ``k_xi``, observation maps, action clip or network hash differ.

    Notes
    -----
    ``info["reference_applied"]`` is ``r_hat_k``; ``info["governor"]`` holds ``requested``,
    ``applied``, ``intervened``, ``level``, ``margin``, ``certified`` (see
    :class:`GovernorResult`); on the last step of an episode (terminated or truncated) it also
    holds ``episode_interventions``, ``episode_uncertified`` and ``episode_steps``.
    The guarantee only holds when the actions are the certified network's outputs; with any
    other policy the governor still projects, but a previous ``r_hat`` may stop being
    admissible (then ``certified`` turns False and the previous reference is held).
    """

    def __init__(self, env: gym.Env, certificate: Any, network: Any | None = None, grid: int = 129) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, certificate=certificate, network=network, grid=grid)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not hasattr(base, "set_applied_reference"):
            raise TypeError(f"{type(base).__name__} has no set_applied_reference(); use a LinearTrackingEnv")
        _check_chain(env)
        check_certificate(certificate, base, network)
        self.governor = ReferenceGovernor(certificate, grid=grid)
        self._base = base
        from gym_nntrack.envs.tracking import LinearTrackingEnv

        #: the env's private float copies and unchecked setter may be used (see _govern)
        self._native = isinstance(base, LinearTrackingEnv)
        self._prev: FloatArray | None = None
        self._n_int = self._n_unc = self._n_steps = 0
        self.last_result: GovernorResult | None = None

    def _govern(self, info: dict[str, Any], obs: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
        """Govern from the env's current state; ``obs`` is the env's own observation, reused
        when the env already applies exactly ``r_hat`` (no observation wrapper lies below).

        Fast path (Thm 3, ``n_r = 1``, small network): the governor's float level of the
        request on the env's own float copy of the state; clear of the boundary the request is
        applied as is, without any array validation (the env's state and request are finite,
        validated arrays of the right shape).
        """
        base = self._base
        gov = self.governor
        py = gov._py
        if py is not None and self._native:
            r_l = base._r_req_l
            lev = py.level(base._xl, r_l[0])
            if lev <= _SCREEN:
                if obs is None or base._r_app_l != r_l:
                    obs = base._apply_reference(base._r_req)
                req, app = np.array(r_l), np.array(r_l)
                res = GovernorResult(req, app, False, lev, 1.0 - lev, True)
                self._prev = app
                self.last_result = res
                info["reference_applied"] = np.array(r_l)
                info["governor"] = res.info()
                return obs
            res = gov._decide(base.xt, base.reference_requested, self._prev, lev)
        else:
            res = gov(base.xt, base.reference_requested, self._prev)
        if obs is None or not np.array_equal(res.applied, base.reference_applied):
            if self._native:
                obs = base._apply_reference(res.applied.copy())
            else:
                obs = base.set_applied_reference(res.applied)
        self._prev = res.applied
        self.last_result = res
        self._n_int += int(res.intervened)
        self._n_unc += int(not res.certified)
        info["reference_applied"] = res.applied.copy()
        info["governor"] = res.info()
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset the env, then govern the initial reference."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._prev = None
        self._n_int = self._n_unc = self._n_steps = 0
        return self._govern(info, obs), info

    def step(
        self, action: ArrayLike
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Step with the applied ``r_hat_k``, then govern ``r_hat_{k+1}`` from the new state."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._n_steps += 1
        obs = self._govern(info, obs)
        if terminated or truncated:
            info["governor"].update(
                episode_interventions=self._n_int,
                episode_uncertified=self._n_unc,
                episode_steps=self._n_steps,
            )
        return obs, reward, terminated, truncated, info

    def set_requested_reference(self, r: ArrayLike) -> NDArray[np.float32]:
        """Change the requested reference now; returns the observation with the governed ``r_hat``."""
        self.env.unwrapped.set_requested_reference(r)
        return self._govern({})


class VectorReferenceGovernorWrapper(gym.vector.VectorWrapper):
    """Batched reference governor for :class:`~gym_nntrack.envs.LinearTrackingVectorEnv`.

    Same semantics as :class:`ReferenceGovernorWrapper` for each sub-env, with one batched
    :meth:`ReferenceGovernor.batch` call per step (one level evaluation for all sub-envs, the
    search only for the rows whose request is not admissible). Follows the env's
    ``NEXT_STEP`` autoreset: a sub-env that is reset inside ``step`` starts without a previous
    ``r_hat`` and with zero episode counters.

    ``info["reference_applied"]`` is ``(num_envs, n_r)``; ``info["governor"]`` holds the
    :class:`GovernorResult` arrays plus ``episode_interventions``, ``episode_uncertified``
    and ``episode_steps`` (running totals per sub-env; on a sub-env's last step they are that
    episode's totals). ``"_reference_applied"`` and ``"_governor"`` are the usual masks.
    """

    def __init__(
        self, env: gym.vector.VectorEnv, certificate: Any, network: Any | None = None, grid: int = 129
    ):
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "set_applied_reference") or not hasattr(type(base), "xt"):
            raise TypeError(
                f"{type(base).__name__} is not a LinearTrackingVectorEnv (no set_applied_reference)"
            )
        check_certificate(certificate, base, network)
        self.governor = ReferenceGovernor(certificate, grid=grid)
        from gym_nntrack.envs.vector import LinearTrackingVectorEnv

        self._native = isinstance(base, LinearTrackingVectorEnv)
        n = self.num_envs
        self._prev = np.full((n, certificate.loop.n_r), np.nan)
        self._done = np.zeros(n, bool)
        self._n_int = np.zeros(n, np.int64)
        self._n_unc = np.zeros(n, np.int64)
        self._n_steps = np.zeros(n, np.int64)
        self.last_result: GovernorResult | None = None

    def _govern(self, info: dict[str, Any]) -> Any:
        base = self.env.unwrapped
        if self._native:  # the env's own validated arrays; r_hat: the governor's finite array
            res = self.governor.batch(base._require_state(), base._r_req.copy(), self._prev)
            obs = base._apply_reference(res.applied.copy())
        else:
            res = self.governor.batch(base.xt, base.reference_requested, self._prev)
            obs = base.set_applied_reference(res.applied)
        self._prev = res.applied.copy()
        self.last_result = res
        self._n_int += res.intervened
        self._n_unc += ~res.certified
        gi = res.info()
        gi.update(
            episode_interventions=self._n_int.copy(),
            episode_uncertified=self._n_unc.copy(),
            episode_steps=self._n_steps.copy(),
        )
        mask = np.ones(self.num_envs, bool)
        info["reference_applied"], info["_reference_applied"] = res.applied.copy(), mask
        info["governor"], info["_governor"] = gi, mask.copy()
        return obs

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None) -> Any:
        """Reset all sub-envs, then govern their initial references."""
        _, info = self.env.reset(seed=seed, options=options)
        self._prev[:] = np.nan
        self._done[:] = False
        self._n_int[:] = 0
        self._n_unc[:] = 0
        self._n_steps[:] = 0
        return self._govern(info), info

    def step(self, actions: Any) -> Any:
        """Step all sub-envs, then govern from the new states (autoreset rows start afresh)."""
        _, reward, terminated, truncated, info = self.env.step(actions)
        reset_rows = self._done  # NEXT_STEP autoreset: these rows were reset inside this step
        self._prev[reset_rows] = np.nan
        self._n_int[reset_rows] = 0
        self._n_unc[reset_rows] = 0
        self._n_steps[reset_rows] = 0
        self._n_steps[~reset_rows] += 1
        obs = self._govern(info)
        self._done = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        return obs, reward, terminated, truncated, info
