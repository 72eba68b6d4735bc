"""Slope-restricted activation functions and their exact shape facts.

Every activation here has a derivative that is *unimodal* (non-decreasing up to a mode,
non-increasing after it; monotone derivatives are the special cases with the mode at
``+inf`` or ``-inf``). That single shape fact is what makes the sector bounds of the paper
(eq. ``sector_bounds`` and the local sectors of Thm 2) computable soundly:

* the slope of any chord between two points of ``[lo, hi]`` is a mean value of the
  derivative on a sub-interval, so it lies in ``[inf phi', sup phi']`` over ``[lo, hi]``,
  and for a unimodal derivative the infimum is attained at an end point and the supremum
  at ``clip(mode, lo, hi)``;
* the chord slope ``s(v) = (phi(v) - phi(v*)) / (v - v*)`` about a fixed ``v*`` is a running
  mean of a unimodal function, hence quasi-concave on each side of ``v*``: its minimum over
  the box is at an end point of the box (or the limit ``phi'(v*)``).

No bound is obtained by sampling. Floating-point error of the end-point chords is bounded
and subtracted, so the returned lower bounds are never above the true infimum.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Activation", "get_activation", "ACTIVATION_NAMES"]

FloatArray = NDArray[np.float64]
_EPS = np.finfo(np.float64).eps


@dataclass(frozen=True)
class Activation:
    """A scalar, monotone, slope-restricted activation applied element-wise.

    Parameters
    ----------
    kind : {"tanh", "sigmoid", "relu", "leaky_relu", "hardtanh", "identity"}
        The function.
    params : tuple of float
        ``(negative_slope,)`` for ``leaky_relu``, ``(min_val, max_val)`` for ``hardtanh``,
        empty otherwise.
    """

    kind: str
    params: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        """Validate ``kind`` and ``params`` (an invalid activation would make bounds unsound)."""
        if self.kind not in ACTIVATION_NAMES:
            raise ValueError(f"unknown activation {self.kind!r}; known: {', '.join(ACTIVATION_NAMES)}")
        try:
            params = tuple(float(p) for p in self.params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"activation {self.kind}: parameters must be numbers") from exc
        if not all(np.isfinite(params)):
            raise ValueError(f"activation {self.kind}{params}: parameters must be finite")
        if self.kind == "leaky_relu":
            if len(params) != 1 or params[0] < 0:
                raise ValueError(f"activation leaky_relu{params}: takes one slope >= 0")
        elif self.kind == "hardtanh":
            if len(params) != 2 or not params[0] < params[1]:
                raise ValueError(f"activation hardtanh{params}: takes (min_val, max_val), min < max")
        elif params:
            raise ValueError(f"activation {self.kind} takes no parameters, got {params}")
        object.__setattr__(self, "params", params)

    # ------------------------------------------------------------------ naming
    @property
    def spec(self) -> str:
        """Canonical string, e.g. ``"tanh"``, ``"leaky_relu(0.01)"``, ``"hardtanh(-1,1)"``."""
        if not self.params:
            return self.kind
        return f"{self.kind}({','.join(repr(float(p)) for p in self.params)})"

    def __str__(self) -> str:
        return self.spec

    # --------------------------------------------------------------- function
    def __call__(self, v: ArrayLike) -> FloatArray:
        v = np.asarray(v, dtype=np.float64)
        k = self.kind
        if k == "tanh":
            return np.tanh(v)
        if k == "sigmoid":
            return 0.5 * (1.0 + np.tanh(0.5 * v))
        if k == "relu":
            return np.maximum(v, 0.0)
        if k == "leaky_relu":
            return np.where(v >= 0.0, v, self.params[0] * v)
        if k == "hardtanh":
            return np.clip(v, self.params[0], self.params[1])
        return v.copy()  # identity

    # ------------------------------------------------------------ derivative
    @property
    def mode(self) -> float:
        """Point where the derivative is largest (``+-inf`` for monotone derivatives)."""
        if self.kind in ("tanh", "sigmoid"):
            return 0.0
        if self.kind == "relu":
            return np.inf
        if self.kind == "leaky_relu":
            return np.inf if self.params[0] <= 1.0 else -np.inf
        if self.kind == "hardtanh":
            return 0.5 * (self.params[0] + self.params[1])
        return 0.0

    def _derivative(self, v: FloatArray, side: int) -> FloatArray:
        """One-sided derivative (``side=+1`` right, ``-1`` left) at ``v``."""
        k = self.kind
        if k == "tanh":
            t = np.tanh(v)
            return 1.0 - t * t
        if k == "sigmoid":
            s = 0.5 * (1.0 + np.tanh(0.5 * v))
            return s * (1.0 - s)
        if k == "relu":
            return np.where((v > 0) | ((v == 0) & (side > 0)), 1.0, 0.0)
        if k == "leaky_relu":
            return np.where((v > 0) | ((v == 0) & (side > 0)), 1.0, self.params[0])
        if k == "hardtanh":
            lo, hi = self.params
            inside = (v > lo) & (v < hi)
            inside |= (v == lo) & (side > 0)
            inside |= (v == hi) & (side < 0)
            return np.where(inside, 1.0, 0.0)
        return np.ones_like(v)

    def derivative(self, v: ArrayLike) -> FloatArray:
        """Derivative (the smaller one-sided value at kinks)."""
        v = np.asarray(v, dtype=np.float64)
        return np.minimum(self._derivative(v, -1), self._derivative(v, +1))

    @property
    def global_slope(self) -> tuple[float, float]:
        """Global slope restriction ``[alpha, beta]`` of paper eq. (sector_bounds)."""
        k = self.kind
        if k == "sigmoid":
            return 0.0, 0.25
        if k == "leaky_relu":
            a = self.params[0]
            return min(a, 1.0), max(a, 1.0)
        if k == "identity":
            return 1.0, 1.0
        return 0.0, 1.0

    def slope_range(self, lo: ArrayLike, hi: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Range of every chord slope between two points of ``[lo, hi]`` (element-wise).

        Equals ``[inf phi', sup phi']`` over the interval; sound for every pair of points
        in the box, hence for any steady state inside it (docs/design.md section 3, sets of
        references). For ``lo == hi`` it is the derivative there.
        """
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        if np.any(lo > hi):
            raise ValueError("slope_range: lower bound above upper bound")
        # A chord slope is a mean of phi' over a sub-interval, so only phi' *inside* the box
        # matters: the inner one-sided derivatives at the ends (a kink just outside, e.g. a
        # ReLU box [lo, 0] or a saturated hardtanh box, does not loosen the bound).
        inner_lo = self._derivative(lo, +1)
        inner_hi = self._derivative(hi, -1)
        point = lo == hi
        both_lo = (self._derivative(lo, -1), self._derivative(lo, +1))
        # inf of a unimodal derivative: at an end point
        dmin = np.where(point, np.minimum(*both_lo), np.minimum(inner_lo, inner_hi))
        # sup: at clip(mode, lo, hi), one-sided towards the inside when that is an end point
        m = np.clip(self.mode, lo, hi)
        g_m = np.where(
            m == lo,
            self._derivative(m, +1),
            np.where(
                m == hi, self._derivative(m, -1), np.maximum(self._derivative(m, -1), self._derivative(m, +1))
            ),
        )
        dmax = np.where(point, np.maximum(*both_lo), np.maximum(g_m, np.maximum(inner_lo, inner_hi)))
        err = self._derivative_error
        return _round_down(dmin - err), _round_up(dmax + err)

    @property
    def _derivative_error(self) -> float:
        """Bound on the absolute floating-point error of :meth:`_derivative`.

        ``1 - tanh(v)^2`` and ``s (1 - s)`` are computed with an absolute error of a few
        ulps of 1 (not of the result: for large ``|v|`` the relative error is unbounded), so
        one ``nextafter`` step is not enough; the piecewise-linear derivatives are exact.
        """
        return 8.0 * _EPS if self.kind in ("tanh", "sigmoid") else 0.0

    def chord_range(self, vstar: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Incremental sector ``[alpha, beta]`` about ``vstar`` over ``[lo, hi]`` (Thm 2).

        Bounds ``(phi(v) - phi(v*)) / (v - v*)`` for every ``v`` in ``[lo, hi]``,
        ``v != v*``. Requires ``lo <= vstar <= hi``.

        The lower bound is the smaller end-point chord (quasi-concavity of the chord slope,
        see module docstring), rounded down by a bound on its floating-point error and
        never below ``inf phi'``; the upper bound is ``sup phi'`` over the box.
        """
        vs = np.asarray(vstar, dtype=np.float64)
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        if np.any(lo > vs) or np.any(vs > hi):
            raise ValueError("chord_range: steady state outside its box")
        dmin_all, dmax_all = self.slope_range(lo, hi)
        alpha = np.full(np.broadcast(vs, lo, hi).shape, np.inf)
        f_s = self(vs)
        for end, side in ((lo, -1), (hi, +1)):
            gap = end - vs
            ok = np.abs(gap) > 0
            # a sub-normal gap overflows the error bound to inf: that end point then falls back
            # to the (sound) derivative bound dmin_side below
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                chord = (self(end) - f_s) / np.where(ok, gap, 1.0)
                err = 8.0 * _EPS * (np.abs(self(end)) + np.abs(f_s) + 1.0) / np.where(ok, np.abs(gap), 1.0)
            side_lo, side_hi = (end, vs) if side < 0 else (vs, end)
            dmin_side, _ = self.slope_range(side_lo, side_hi)
            cand = np.where(ok, np.maximum(chord - err - 4 * _EPS * np.abs(chord), dmin_side), np.inf)
            alpha = np.minimum(alpha, cand)
        # limit v -> v* on both sides (one-sided derivatives)
        limit = np.minimum(self._derivative(vs, -1), self._derivative(vs, +1)) - self._derivative_error
        alpha = np.minimum(alpha, limit)
        alpha = np.maximum(alpha, dmin_all)
        return _round_down(alpha), dmax_all


def _round_down(x: FloatArray) -> FloatArray:
    return np.nextafter(np.asarray(x, dtype=np.float64), -np.inf)


def _round_up(x: FloatArray) -> FloatArray:
    return np.nextafter(np.asarray(x, dtype=np.float64), np.inf)


ACTIVATION_NAMES = ("tanh", "sigmoid", "relu", "leaky_relu", "hardtanh", "identity")
_ALIASES = {"linear": "identity", "none": "identity", "clip": "hardtanh", "leakyrelu": "leaky_relu"}
_SPEC = re.compile(r"^\s*([A-Za-z_]+)\s*(?:\(([^)]*)\))?\s*$")


def get_activation(spec: str | Activation) -> Activation:
    """Parse an activation spec such as ``"tanh"``, ``"leaky_relu(0.1)"``, ``"hardtanh(-2,2)"``.

    Raises
    ------
    ValueError
        For an unknown name or bad parameters.
    """
    if isinstance(spec, Activation):
        return spec
    m = _SPEC.match(str(spec))
    if not m:
        raise ValueError(f"unknown activation {spec!r}; known: {', '.join(ACTIVATION_NAMES)}")
    name = _ALIASES.get(m.group(1).lower(), m.group(1).lower())
    if name not in ACTIVATION_NAMES:
        raise ValueError(f"unknown activation {spec!r}; known: {', '.join(ACTIVATION_NAMES)}")
    try:
        params = tuple(float(p) for p in m.group(2).split(",")) if m.group(2) else ()
    except ValueError as exc:
        raise ValueError(f"activation {spec!r}: parameters must be numbers") from exc
    if not params:
        params = {"leaky_relu": (0.01,), "hardtanh": (-1.0, 1.0)}.get(name, ())
    try:
        return Activation(name, params)
    except ValueError as exc:
        raise ValueError(f"activation {spec!r}: {exc}") from exc
