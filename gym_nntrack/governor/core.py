"""The certified reference governor of paper section 3.4, eq. (RG): :class:`ReferenceGovernor`.

Given a Theorem 3 certificate ``(P, Q, r_nom)`` of the tracking loop, the governor replaces a
requested reference ``r`` by

    r_hat_k = argmin ||r - r_hat||^2  s.t.  level(xt_k, r_hat) <= 1,
    level(xt, r) = (xt - xt*(r))' P (xt - xt*(r)) + (r - r_nom)' Q (r - r_nom)     (eq. RG)

so that ``(xt_k, r_hat_k)`` always lies in the certified set ``E_{P,Q}(r_nom)``. Because
``E_{P,Q}`` is positively invariant for a constant reference (Thm 3: ``V`` does not increase),
``r_hat_{k-1}`` is admissible again at step ``k`` (recursive feasibility), so once the loop is
certified it stays certified and ``y`` converges with zero offset to the last ``r_hat``.

The level is the certificate's own (:class:`~gym_nntrack.governor.level.LevelFunction`, which
:meth:`Certificate.level` delegates to). The scalar projection runs on a table of ``xt*(r)``
built once (:mod:`gym_nntrack.governor.scalar`), the vector one in
:mod:`gym_nntrack.governor.vector`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.governor.batch import project_batch
from gym_nntrack.governor.bound import ProjectionConfig
from gym_nntrack.governor.floats import quadratic_form
from gym_nntrack.governor.headroom import rounding_size
from gym_nntrack.governor.level import LevelFunction
from gym_nntrack.governor.scalar import ScalarTable
from gym_nntrack.governor.step import StepProjector
from gym_nntrack.governor.vector import project_vector
from gym_nntrack.model.loop import real_array

__all__ = ["GovernorResult", "ReferenceGovernor"]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)
#: a request whose level (a cached or Python-float form of it) is at most this, and at most
#: ``1 - 2 h`` (:meth:`ReferenceGovernor._setup_headroom`), is accepted at once; above it the
#: request is checked by the certificate's level against the accepted level ``1 - h``
_SCREEN = 1.0 - 1e-9
#: smallest rounding head-room of an accepted level
_HEADROOM = 16 * _EPS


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
        ``level(xt, r_hat)`` by the certificate's level function (``<= 1`` when certified).
        Thm 1: the Lyapunov value.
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
        Table points over the certificate's reference range for scalar references (>= 3).
    max_refine : int
        Refinement rounds of cells the table's bound cannot clear (see
        :class:`~gym_nntrack.governor.scalar.ScalarTable`).
    projection : ProjectionConfig, optional
        How an intervening step proves its answer: the rigorous bound of
        :mod:`~gym_nntrack.governor.bound` first (default), or ``ProjectionConfig(exact=True)``
        for the exact probes only.

    Raises
    ------
    ValueError
        If the certificate is not certified, uses the paper's (unsound for ``r != r_nom``)
        sectors, or has no integrator.

    Notes
    -----
    **One level.** Every level the governor computes is the certificate's level function
    (:attr:`Certificate._level_function`, the code behind :meth:`Certificate.level`); there is
    no second implementation of the network.

    **Fast path.** The steady state ``xt*(r)`` of the last request is cached, so while the
    request stays the same a step costs one small quadratic form (Python floats; the wrappers
    call :meth:`step_floats` with the env's ``float_view``, no array per admissible step). A request
    with level ``<= min(1 - 1e-9, 1 - 2 h)`` is applied as is; one in the boundary layer above is
    accepted when the certificate's level is ``<= 1 - h``. A request out of reach (scalar
    references) goes to the lane
    of :class:`~gym_nntrack.governor.step.StepProjector` (one state: :meth:`__call__`; many:
    :meth:`batch`), then to the earlier fast paths of ``hermite`` / ``batch`` for what the lane
    leaves, then to the general projection of ``scalar``; a request with
    ``Q (r - r_nom)^2 > 1 + 1e-6`` cannot be admissible and skips its level.

    **Relaxed exactness.** An intervening step's answer is proven by the rigorous bound of
    :mod:`~gym_nntrack.governor.bound` (its level ``<= 1 - h`` by the certificate's own
    ``level()``, the boundary within ``delta`` of it: about ``1e-13`` of the range, at most
    ``projection.resolution``), the exact probes deciding what the bound cannot
    (docs/design.md section 4).

    **Numerical safety.** A new reference is accepted only at a level ``<= 1 - h``, the
    head-room ``h = max(16 eps, 16 eps S)`` with ``S`` the size of the level's floating-point
    terms sampled over the certified set (:meth:`_setup_headroom`; about 180 eps for the
    shipped network): the same level evaluated in another batch shape (a user's
    ``certificate.level(xt, r_hat)``) may round up to ~``S eps`` differently, and an accepted
    point must read ``<= 1`` there too.

    **Outside every certified ellipse.** When no admissible reference exists, the result has
    ``certified=False`` and ``applied`` holds the previous ``r_hat`` (or the request when there
    is none); nothing is guaranteed and nothing pretends otherwise.
    """

    def __init__(
        self,
        certificate: Any,
        grid: int = 129,
        max_refine: int = 3,
        projection: ProjectionConfig | None = None,
    ) -> None:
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
                "'sound-tight' (see docs/design.md section 3)"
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
        #: the certificate's level function (shared with Certificate.level)
        self.fn: LevelFunction = certificate._level_function
        self.table: ScalarTable | None = None
        self.step: StepProjector | None = None
        #: rows the per-step fast path left to the general scalar projection (cumulative)
        self.general_rows = 0
        self._cache: tuple[Any, FloatArray, float] | None = None  # (r key, xt*(r), Q term)
        #: (requests, xt*(requests), their Q terms) of the last batch
        self._batch_cache: tuple[FloatArray, FloatArray, FloatArray] | None = None
        #: the state and request the lane of :meth:`step_floats` just left unsettled: the wrapper's
        #: :meth:`__call__` on them goes on to the other paths without running the lane again
        self._lane_miss: tuple[list[float], float] | None = None
        if theorem == "reference-set":
            lo, hi = certificate.reference_range
            self._lo = np.asarray(lo, dtype=np.float64).reshape(self.n_r)
            self._hi = np.asarray(hi, dtype=np.float64).reshape(self.n_r)
            self._r_nom = loop.reference(certificate.r_nom).astype(np.float64)
        elif theorem == "local":
            self._ref = loop.reference(certificate.reference).copy()
        self._accept = self._target = self._screen_level = np.inf
        if theorem != "global":
            self._setup_headroom()
        self._P_rows = np.asarray(certificate.P, dtype=np.float64).tolist()
        #: ``(x - s)' P (x - s)`` and ``x' P x`` on Python floats (straight-line kernels)
        self._quad = quadratic_form(self._P_rows)
        self._quad0 = quadratic_form(self._P_rows, shifted=False)
        #: requests outside this interval have Q (r - r_nom)^2 > 1 + 1e-6 (n_r = 1, Thm 3)
        self._far = (-np.inf, np.inf)
        if theorem == "reference-set" and self.n_r == 1:
            half = math.sqrt((1.0 + 1e-6) / float(certificate.Q[0, 0]))
            self._far = (float(self._r_nom[0]) - half, float(self._r_nom[0]) + half)
        if theorem == "reference-set" and self.n_r == 1:
            self.table = ScalarTable(self, self.grid, self.max_refine)
            #: the lean per-step projection of one state on the fine grid
            self.step = StepProjector(self.table.fine, projection)

    @property
    def unresolved_cells(self) -> int:
        """Cells the table's bound could not clear at the finest refinement (cumulative)."""
        return 0 if self.table is None else self.table.unresolved_cells

    @property
    def accepted_level(self) -> float:
        """The largest level at which a new reference is accepted (``1 - h``)."""
        return self._accept

    # ------------------------------------------------------------------ setup
    def _setup_headroom(self) -> None:
        """The accepted level ``1 - h``, the search target 8 eps inside and the screens' level
        (:func:`~gym_nntrack.governor.headroom.rounding_size`: ``S`` and the argument)."""
        if self.theorem == "reference-set":
            S = rounding_size(self.fn, self.certificate.P, self.certificate.Q, self._r_nom, None)
        else:
            S = rounding_size(self.fn, self.certificate.P, None, self._ref, self._ref)
        self._accept = 1.0 - max(_HEADROOM, 16.0 * _EPS * S)
        self._target = self._accept - 8 * _EPS
        # the screens' arithmetic differs from the level function's by about S eps <= h / 16:
        # a screened value <= 1 - 2 h is a certificate level < 1 - h (a fixed 1 - 1e-9 alone
        # let ill-conditioned P through with a level above 1)
        self._screen_level = min(_SCREEN, 2.0 * self._accept - 1.0)

    # -------------------------------------------------------------- levels
    def _levels(self, xt: FloatArray, r: FloatArray) -> FloatArray:
        """The certificate's level function for rows ``xt`` (m, n_xt), ``r`` (m, n_r) -> (m,)."""
        if self.theorem == "local":
            lev = self.fn.level(xt, np.broadcast_to(self._ref, r.shape))
            return np.where(np.all(r == self._ref, axis=1), lev, np.inf)
        return self.fn.level(xt, r)

    def _batch_levels(self, xt: FloatArray, r: FloatArray) -> FloatArray:
        """Levels of a batch of requests, ``xt*(r)`` cached for the rows whose request is unchanged.

        Values ``<= min(1 - 1e-9, 1 - 2 h)`` of the cached form are final, and so are those
        ``> 1 + 1e-9`` (not admissible: the forms differ by about ``S eps``); the boundary layer
        between is recomputed with the level function itself (the certificate's arithmetic).
        """
        if self.theorem != "reference-set":
            return self._levels(xt, r)
        c = self._batch_cache
        if c is None or c[0].shape != r.shape:
            stars, key, rq = self.fn.xt_star(r), r.copy(), self._q_terms(r)
        else:
            key, stars, rq = c
            new = np.flatnonzero(key[:, 0] != r[:, 0] if self.n_r == 1 else np.any(key != r, axis=1))
            if new.size:  # the cache's own arrays, updated in place (nothing else holds them)
                rn = r[new]
                s_new, q_new = self.fn.xt_star(rn), self._q_terms(rn)
                key[new], stars[new], rq[new] = rn, s_new, q_new
        self._batch_cache = (key, stars, rq)
        if self.n_r != 1:
            rq = self._q_terms(r)
        e = xt - stars
        lev = ((e @ self.fn.P) * e).sum(-1)
        lev += rq
        # the boundary layer is decided by the level function itself; above 1 + 1e-9 the cached
        # form (within about S eps << 1e-9 of it, see _setup_headroom) already shows the request
        # is not admissible, and the projection computes its own levels
        near = np.flatnonzero((lev > self._screen_level) & ~(lev > 1.0 + 1e-9))
        if near.size:
            lev[near] = self._levels(xt[near], r[near])
        return lev

    def _q_terms(self, r: FloatArray) -> FloatArray:
        """``(r - r_nom)' Q (r - r_nom)`` per row of ``r`` (m, n_r), cached by :meth:`_batch_levels`
        for ``n_r = 1`` (one product per factor: the same floats on any subset of the rows); for
        ``n_r > 1`` recomputed on every call (a matrix product's rounding may depend on the batch)."""
        d = r - self._r_nom
        return ((d @ self.fn.Q) * d).sum(-1)

    def _request_level(self, xt: FloatArray, r: FloatArray) -> float:
        """Level of one request with ``xt*(r)`` and its Q term cached per request (Thm 3).

        Python floats (no floating-point warnings for a non-finite ``xt``: the level is then
        NaN or inf and the caller validates); only a screen far from the boundary
        (``<= min(1 - 1e-9, 1 - 2 h)``) trusts this arithmetic, the boundary layer is decided
        by the level function.
        """
        return self._level_l(xt.tolist(), r.tolist())

    def _level_l(self, x: list[float], key: list[float]) -> float:
        """:meth:`_request_level` of a state and a request given as lists of Python floats."""
        c = self._cache
        if c is None or c[0] != key:
            r = np.array(key)
            with np.errstate(invalid="ignore", over="ignore"):
                star = self.fn.xt_star(r[None])[0]
                d = r - self._r_nom
                c = self._cache = (key, star.tolist(), float(d @ self.fn.Q @ d))
        return self._quad.fn(x, c[1]) + c[2]

    def _xPx(self, xt: FloatArray) -> float:
        """``xt' P xt`` in Python floats."""
        return self._quad0.fn(xt.tolist())

    def step_floats(self, x: list[float], r0: float) -> tuple[float, float] | None:
        """``(r_hat, level)`` for one state ``x`` (a list of ``n_xt`` Python floats) and a scalar
        request ``r0``: the wrappers' per-step path (Thm 3, ``n_r = 1``; None otherwise).

        The screen and the lean lane of :meth:`__call__`, on Python floats: a request with level
        ``<= min(1 - 1e-9, 1 - 2 h)`` is applied as is; one with level ``> 1 + 1e-9`` (or
        ``Q (r - r_nom)^2 > 1 + 1e-6``) goes to :meth:`StepProjector.project`, whose answer is
        proven as there. None for everything else (non-finite values, the boundary layer, a
        state the lane does not settle): the caller then runs :meth:`__call__`, which validates
        and decides with the certificate's level (after a lane that did not settle, on that same
        state and request, without running the lane again).

        Raises
        ------
        ValueError
            When ``x`` does not have ``n_xt`` entries.
        """
        if len(x) != self.n_xt:
            raise ValueError(f"augmented state xt must have {self.n_xt} entries, got {len(x)}")
        step = self.step
        if step is None or not math.isfinite(r0):
            return None
        if self._far[0] <= r0 <= self._far[1]:
            lev = self._level_l(x, [r0])
            if lev <= self._screen_level:
                return r0, lev
            if not (lev > 1.0 + 1e-9 and math.isfinite(lev)):
                return None
        xPx = self._quad0.fn(x)
        if not math.isfinite(xPx):
            return None
        got = step.project_floats(x, r0, xPx)
        if got is None:
            self._lane_miss = (x, r0)
        return got

    def _previous(self, previous: ArrayLike | None) -> FloatArray | None:
        """The validated previous reference (the governor's own last answer passes at once)."""
        if previous is None:
            return None
        if (
            type(previous) is np.ndarray
            and previous.shape == (self.n_r,)
            and previous.dtype == np.float64
            and all(map(math.isfinite, previous.tolist()))
        ):
            return previous
        return self._check_r(previous, "previous reference", batch=False)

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
        arr = real_array(r, name)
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
        if (  # the screen first, on float arrays of the right shapes (NaN/inf fail it)
            self.theorem == "reference-set"
            and type(xt) is np.ndarray
            and type(r) is np.ndarray
            and xt.shape == (self.n_xt,)
            and r.shape == (self.n_r,)
            and xt.dtype == np.float64
            and r.dtype == np.float64
        ):
            res, lev = self._screen(xt, r, previous)
            if res is not None:
                return res
            screened = math.isfinite(lev)  # a finite level: xt and r are finite (P > 0)
        else:
            screened = False
        tried = screened and lev > 1.0 + 1e-9  # the screen ran the lean lane already
        xt_a = xt if screened else self._check_xt(xt, batch=False)
        r_a = r if screened else self._check_r(r, "reference r", batch=False)
        prev = self._previous(previous)
        if self.theorem == "global":
            lev = float(self.fn.level(xt_a[None], r_a[None])[0])
            return GovernorResult(r_a, r_a.copy(), False, lev, np.inf, True)
        if not screened:
            lev = np.inf
        if self.theorem == "reference-set" and not screened:
            lev = self._request_level(xt_a, r_a)
            if lev <= self._screen_level:
                return GovernorResult(r_a, r_a.copy(), False, lev, 1.0 - lev, True)
        if lev <= 1.0 + 1e-9:  # the boundary layer (or Thm 2): the certificate's level decides
            lev = float(self._levels(xt_a[None], r_a[None])[0])
        if lev <= self._accept:
            return GovernorResult(r_a, r_a.copy(), False, lev, 1.0 - lev, True)
        if self.table is not None:  # the per-step fast paths of one state
            got = None
            if self.step is not None and not tried:
                got = self.step.project(xt_a, float(r_a[0]), self._xPx(xt_a))
            if got is None:
                got = self.table.fine.project(xt_a, float(r_a[0]), lev)
            if got is not None:
                return GovernorResult(r_a, np.array([got[0]]), got[0] != r_a[0], got[1], 1.0 - got[1], True)
            self.general_rows += 1
            lev_r = np.array([lev])
            c, f, lv = self.table.project(xt_a[None], r_a, lev_r)
            if f[0]:
                return GovernorResult(r_a, c, bool(c[0] != r_a[0]), float(lv[0]), 1.0 - float(lv[0]), True)
        res = self._slow(xt_a[None], r_a[None], None if prev is None else prev[None], np.array([lev]))
        return GovernorResult(
            r_a,
            res.applied[0],
            bool(res.intervened[0]),
            float(res.level[0]),
            float(res.margin[0]),
            bool(res.certified[0]),
        )

    def _screen(
        self, xt: FloatArray, r: FloatArray, previous: ArrayLike | None
    ) -> tuple[GovernorResult | None, float]:
        """Thm 3, float64 inputs of the right shapes: the admissible request, then the lean lane.

        Returns the result when settled, else ``(None, level of the request)`` (NaN or inf when
        ``xt`` or ``r`` is not finite: the caller validates).
        """
        r0 = r.item() if self.n_r == 1 else 0.0
        if not math.isfinite(r0):  # NaN or inf: the caller raises
            return None, math.nan
        self._previous(previous)  # validated on every path (the contract); only the slow path uses it
        if self.step is not None and not (self._far[0] <= r0 <= self._far[1]):
            # Q (r - r_nom)^2 > 1 + 1e-6: the request's level exceeds 1 whatever the state
            xPx = self._xPx(xt)
            if not math.isfinite(xPx):  # xt not finite (P > 0): the caller raises
                return None, xPx
            lev = np.inf
        else:
            lev = self._request_level(xt, r)
            if lev <= self._screen_level:
                return GovernorResult(r, r.copy(), False, lev, 1.0 - lev, True), lev
            if not (math.isfinite(lev) and lev > 1.0 + 1e-9 and self.step is not None):
                return None, lev
            xPx = self._xPx(xt)
        miss, self._lane_miss = self._lane_miss, None
        if miss is not None and miss[1] == r0 and miss[0] == xt.tolist():
            got = None  # step_floats ran the lane on this very state and request
        else:
            got = self.step.project(xt, r0, xPx)
        if got is not None:
            a, lv = got
            return GovernorResult(r, np.array([a]), a != r0, lv, 1.0 - lv, True), lev
        return None, self._request_level(xt, r) if math.isinf(lev) else lev

    def batch(self, xt: ArrayLike, r: ArrayLike, previous: ArrayLike | None = None) -> GovernorResult:
        """``r_hat`` for a batch of states (rows); all fields are arrays along axis 0.

        ``previous`` may hold NaN rows for "no previous reference" (e.g. right after a reset).
        """
        xt_a = self._check_xt(xt, batch=True)
        n = xt_a.shape[0]
        r_a = self._check_r(r, "reference r", batch=True, n=n)
        prev = None
        if previous is not None:
            prev = real_array(previous, "previous reference")
            if prev.ndim == 1 and self.n_r == 1:
                prev = prev.reshape(-1, 1)
            if prev.shape != (n, self.n_r):
                raise ValueError(f"previous reference must have shape {(n, self.n_r)}, got {prev.shape}")
            if np.any(np.isinf(prev)):
                raise ValueError("previous reference contains inf")
        lev = self._batch_levels(xt_a, r_a)
        if self.theorem == "global":
            return GovernorResult(
                r_a, r_a.copy(), np.zeros(n, bool), lev, np.full(n, np.inf), np.ones(n, bool)
            )
        return self.batch_from_levels(xt_a, r_a, prev, lev)

    def batch_from_levels(
        self, xt: FloatArray, r: FloatArray, prev: FloatArray | None, lev: FloatArray
    ) -> GovernorResult:
        """:meth:`batch` for validated rows whose request levels ``lev`` are known."""
        ok = lev <= self._accept
        applied = r.copy()
        certified = ok.copy()
        level = lev.copy()
        bad = np.flatnonzero(~ok)
        if bad.size:
            res = self._slow(xt[bad], r[bad], None if prev is None else prev[bad], lev[bad])
            applied[bad] = res.applied
            certified[bad] = res.certified
            level[bad] = res.level
        return GovernorResult(r, applied, self._changed(applied, r), level, 1.0 - level, certified)

    def _changed(self, applied: FloatArray, r: FloatArray) -> NDArray[np.bool_]:
        """``np.any(applied != r, axis=1)`` of (m, n_r) rows (one comparison when ``n_r = 1``)."""
        return applied[:, 0] != r[:, 0] if self.n_r == 1 else np.any(applied != r, axis=1)

    # -------------------------------------------------------------- slow path
    def _project_scalar(
        self, xt: FloatArray, r: FloatArray, lev_r: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Scalar projection: the fast path per row, the general (batched) path for the rest."""
        assert self.table is not None
        m = xt.shape[0]
        cand = np.full((m, 1), np.nan)
        found = np.zeros(m, bool)
        level = np.full(m, np.nan)
        fine = self.table.fine
        if m == 1:
            got = fine.project(xt[0], float(r[0, 0]), float(lev_r[0]))
            if got is not None:
                cand[0, 0], level[0], found[0] = got[0], got[1], True
        else:
            c, found, level = self.step.project_rows(xt, r[:, 0])  # type: ignore[union-attr]
            cand[:, 0] = c
            more = np.flatnonzero(~found)
            if more.size == 0:  # the lane settled every row
                return cand, found, level
            # the rows the lane leaves: the batched fast path of hermite/batch
            c, f, lv = project_batch(fine, xt[more], r[more, 0])
            cand[more, 0], found[more], level[more] = c, f, lv
        rest = np.flatnonzero(~found)
        if rest.size:
            self.general_rows += rest.size
            c, f, lv = self.table.project(xt[rest], r[rest, 0], lev_r[rest])
            cand[rest, 0], found[rest], level[rest] = c, f, lv
        return cand, found, level

    def _slow(
        self, xt: FloatArray, r: FloatArray, prev: FloatArray | None, lev_r: FloatArray
    ) -> GovernorResult:
        """Rows whose request is not admissible (``lev_r``: their levels)."""
        m = xt.shape[0]
        if prev is None:
            prev = np.full_like(r, np.nan)
        if self.theorem == "local":
            cand = np.broadcast_to(self._ref, r.shape).copy()
            level = self._levels(xt, cand)
            found = level <= self._accept
        elif self.table is not None:
            cand, found, level = self._project_scalar(xt, r, lev_r)
        else:
            cand = np.empty_like(r)
            found = np.zeros(m, bool)
            for i in range(m):
                c = project_vector(self, xt[i], r[i], prev[i])
                if c is not None:
                    cand[i], found[i] = c, True
            level = self._levels(xt, np.where(found[:, None], cand, r))
        if found.all():  # every row projected: no previous reference to hold, none uncertified
            return GovernorResult(r, cand, self._changed(cand, r), level, 1.0 - level, level <= 1.0)
        has_prev = ~np.isnan(prev).any(axis=1)
        applied = np.where(found[:, None], cand, np.where(has_prev[:, None], prev, r))
        fallback = np.flatnonzero(~found & has_prev)
        if fallback.size:  # the previous r_hat (recursive feasibility), with the same head-room
            level[fallback] = self._levels(xt[fallback], applied[fallback])
            found[fallback] = level[fallback] <= self._accept
            if self.table is not None:  # within the head-room of the boundary: a few ulps inwards
                for j in fallback[~found[fallback]]:
                    hit = self.table.inwards(xt[j], float(applied[j, 0]))
                    if hit is not None:
                        applied[j, 0], level[j], found[j] = hit[0], hit[1], True
        none = ~found & ~has_prev
        if none.any():  # nothing admissible and no previous reference: the request, uncertified
            level[none] = lev_r[none]
        certified = found & (level <= 1.0)
        return GovernorResult(r, applied, self._changed(applied, r), level, 1.0 - level, certified)
