"""Interval bounds and sector bounds for the neurons of a network (paper section 2.2, Thm 2, Thm 3).

All boxes are for the stacked pre-activations ``v = [v^1; ...; v^l]`` (``n`` neurons). Sectors
are per-neuron ``alpha_j <= (phi(v_j) - phi(v*_j)) / (v_j - v*_j) <= beta_j``, the incremental
quadratic constraint of paper eq. ``QC_NN``. Three rules:

* ``"global"`` -- the activation's global slope restriction (Thm 1, eq. ``sector_bounds``);
* ``"sound"`` about a steady state -- chords about ``v*`` over boxes
  ``v^1 in [v^1* - d, v^1* + d]`` propagated by interval arithmetic (Thm 2, the paper's local
  sectors): ``alpha`` the smallest end chord, ``beta`` the largest chord through ``v*``
  (:func:`chord_sup`, a rounding-safe bracket of the tangent point; before issue 12 it was
  ``sup phi'`` over the box, loose whenever ``v*`` is off the centre of its box); for a *set*
  of references (Thm 3) the sound rule is the slope range of ``phi`` over each box, valid for
  every chord between two points of the box, hence about every steady state ``v*(r)`` of the
  certified set (docs/design.md section 3);
* ``"paper"`` (Thm 3 only) -- chords about ``v*(r_nom)`` only, as printed; reproduction only;
* ``"sound-tight"`` (Thm 3) -- chords between any point of the box and any steady state
  ``v*(r)`` of a given reference ball ``|r - r_nom| <= rho`` (the tighter sound variant of
  docs/design.md section 3; the certificate must then keep its references inside that ball).

Every bound comes from the activation's shape (:meth:`Activation.slope_range`,
:meth:`Activation.chord_range`) and outward-rounded interval arithmetic, never from sampling.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.model.activations import Activation
from gym_nntrack.model.network import Network

__all__ = [
    "Sectors",
    "SectorRule",
    "propagate_boxes",
    "input_boxes",
    "first_layer_box",
    "global_sectors",
    "chord_sectors",
    "box_sectors",
    "split_layers",
    "steady_state_set",
    "set_chord_sectors",
    "certificate_sectors",
    "chord_sup",
]

FloatArray = NDArray[np.float64]
SectorRule = Literal["global", "sound", "paper", "sound-tight"]
_EPS = float(np.finfo(np.float64).eps)
#: refinement of the tangent-point bracket in :func:`chord_sup`: each round evaluates
#: ``len(_GRID)`` points inside the bracket at once and keeps the certified ones next to the
#: tangent point, shrinking it by about ``len(_GRID) + 1``; 5 rounds of 31 leave ~3e-8 of the
#: bracket (the bound's excess over the exact maximum is of that order times ``|phi''|``).
#: The bound is sound after any number of rounds; only its tightness depends on them
_TANGENT_ROUNDS = 5
_GRID = np.arange(1, 32, dtype=np.float64)[None, :] / 32.0


@dataclass(frozen=True)
class Sectors:
    """Per-neuron sector bounds and the boxes they hold on (stacked over all hidden layers).

    Attributes
    ----------
    alpha, beta : (n,) arrays
        Sector bounds, ``alpha <= beta``.
    v_lo, v_hi : (n,) arrays
        Boxes of the pre-activations (``-inf``/``+inf`` for global sectors).
    rule : {"global", "sound", "paper"}
        Which rule produced them (see module docstring).
    """

    alpha: FloatArray
    beta: FloatArray
    v_lo: FloatArray
    v_hi: FloatArray
    rule: SectorRule


def split_layers(network: Network, stacked: ArrayLike) -> list[FloatArray]:
    """Split a stacked ``(n,)`` vector into per-hidden-layer pieces."""
    arr = np.asarray(stacked, dtype=np.float64)
    if arr.shape != (network.n_neurons,):
        raise ValueError(f"expected {network.n_neurons} stacked neuron values, got shape {arr.shape}")
    return list(np.split(arr, np.cumsum(network.layer_sizes)[:-1]))


def _affine_box(
    W: FloatArray, b: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Outward-rounded box of ``W w + b`` for ``w in [lo, hi]`` (centre/radius form)."""
    c = 0.5 * (lo + hi)
    rad = 0.5 * (hi - lo)
    Wa = np.abs(W)
    mid = W @ c + b
    spread = Wa @ rad
    # floating-point error of the two products, the sums and the centre/radius split
    err = 4.0 * (W.shape[1] + 2) * _EPS * (Wa @ (np.abs(c) + rad) + np.abs(b) + np.abs(mid))
    return mid - spread - err, mid + spread + err


def propagate_boxes(
    network: Network, v1_lo: ArrayLike, v1_hi: ArrayLike
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Interval bound propagation from a box of first-layer pre-activations ``v^1``.

    ``w^i in [phi(lo^i), phi(hi^i)]`` (every activation here is non-decreasing) and
    ``v^{i+1} in W^i c + b^i +- |W^i| rad`` with outward rounding (docs/design.md section 3).

    Returns
    -------
    v_lo, v_hi : lists of per-layer arrays ``[v^1 .. v^l]``.
    """
    lo = np.asarray(v1_lo, dtype=np.float64).copy()
    hi = np.asarray(v1_hi, dtype=np.float64).copy()
    n1 = network.layer_sizes[0] if network.n_hidden_layers else 0
    if lo.shape != (n1,) or hi.shape != (n1,):
        raise ValueError(f"first-layer box must have {n1} entries, got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        raise ValueError("first-layer box must be finite with lo <= hi")
    los, his = [lo], [hi]
    for i in range(1, network.n_hidden_layers):
        act = network.activations[i - 1]
        wlo, whi = act(los[-1]), act(his[-1])
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported just below
            nlo, nhi = _affine_box(network.weights[i], network.biases[i], wlo, whi)
        if not (np.all(np.isfinite(nlo)) and np.all(np.isfinite(nhi))):
            raise ValueError(
                f"interval bounds of hidden layer {i + 1} overflow (weights or box too large for float64)"
            )
        los.append(nlo)
        his.append(nhi)
    return los, his


def input_boxes(
    network: Network, w0_lo: ArrayLike, w0_hi: ArrayLike
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Interval bound propagation from a box of network inputs ``w0`` (all layers)."""
    lo = np.asarray(w0_lo, dtype=np.float64)
    hi = np.asarray(w0_hi, dtype=np.float64)
    if lo.shape != (network.n_in,) or hi.shape != (network.n_in,) or np.any(lo > hi):
        raise ValueError(f"input box must have {network.n_in} entries with lo <= hi")
    v1_lo, v1_hi = _affine_box(network.weights[0], network.biases[0], lo, hi)
    return propagate_boxes(network, v1_lo, v1_hi)


def first_layer_box(vstar1: ArrayLike, d: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The box ``[v^1* - d, v^1* + d]`` of Thm 2 (``d`` scalar or one entry per neuron)."""
    vs = np.asarray(vstar1, dtype=np.float64)
    dd = np.broadcast_to(np.asarray(d, dtype=np.float64), vs.shape)
    if not np.all(np.isfinite(dd)) or np.any(dd <= 0):
        raise ValueError("d must be positive and finite (one value or one per first-layer neuron)")
    # outward rounding so that the real box contains v* +- d
    return np.nextafter(vs - dd, -np.inf), np.nextafter(vs + dd, np.inf)


def _stack(parts: list[FloatArray]) -> FloatArray:
    return np.concatenate(parts) if parts else np.zeros(0)


def global_sectors(network: Network) -> Sectors:
    """Global slope restriction of every neuron (Thm 1)."""
    al, be = [], []
    for act, n_i in zip(network.activations, network.layer_sizes, strict=True):
        a, b = act.global_slope
        al.append(np.full(n_i, a))
        be.append(np.full(n_i, b))
    n = network.n_neurons
    return Sectors(_stack(al), _stack(be), np.full(n, -np.inf), np.full(n, np.inf), "global")


def _chord_error(f_num: FloatArray, f_star: FloatArray, gap: FloatArray, value: FloatArray) -> FloatArray:
    """Bound on the rounding error of ``(f_num - f_star) / gap`` (the convention of
    :meth:`Activation.chord_range`: a few ulps of each activation value, of one, of the
    difference and of the quotient)."""
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        return 8.0 * _EPS * (np.abs(f_num) + np.abs(f_star) + 1.0) / np.abs(gap) + 4.0 * _EPS * np.abs(value)


#: ``x -> (f(x), lower, upper)``: a function's values and an enclosure of both one-sided
#: derivatives at the same points (one evaluation of the function for both)
Evaluator = Callable[[FloatArray], tuple[FloatArray, FloatArray, FloatArray]]


def _right_chord_sup(fd: Evaluator, mode: float, vs: FloatArray, end: FloatArray) -> FloatArray:
    """Sound upper bound of ``s(v) = (f(v) - f(vs)) / (v - vs)`` over ``v in (vs, end]``.

    ``f`` is non-decreasing with a derivative that is non-decreasing up to ``mode`` and
    non-increasing after it; ``fd(x)`` returns ``f(x)`` and an enclosure of both one-sided
    derivatives at ``x``.
    ``s`` is the mean of ``f'`` over ``[vs, v]``, quasi-concave in ``v`` (it grows while
    ``f'(v) >= s(v)`` and falls after); its supremum is, per entry:

    - ``vs >= mode``: ``f'`` is non-increasing on ``[vs, end]``, so every mean is at most
      ``f'_+(vs)``;
    - ``end <= mode``: ``f'`` is non-decreasing, ``s`` grows, the supremum is ``s(end)``;
    - otherwise ``s`` peaks at the tangent point ``v^`` (``f'(v^) = s(v^)``) or at ``end``.
      Any ``a >= mode`` with ``f'(a) >= s(a)`` (certified: the lower derivative bound exceeds
      the chord by its rounding bound) lies left of ``v^``; then every ``s(v) <= f'(a)`` (for
      ``v > a``, ``s(v)`` averages ``s(a) <= f'(a)`` with a mean of the non-increasing ``f'`` on
      ``[a, v]``; for ``v < a`` it is below ``s(a)``). Any ``b`` with ``s(b) >= f'(b)``
      (certified likewise) lies right of ``v^``. With such a bracket ``a <= v^ <= b``, on
      ``[a, b]`` the chord is at most ``(f(b) - f(vs)) / (a - vs)`` (monotone ``f``). The
      bracket starts at ``[mode, end]`` (``f'(mode) = sup f' >= s``) and is narrowed by
      rounds of grid evaluations (:data:`_TANGENT_ROUNDS`); the bound is
      ``min(f'(a), (f(b) - f(vs)) / (a - vs))`` plus the rounding bounds, which tends to the
      exact maximum as the bracket shrinks.

    Entries with ``end <= vs`` (no chord on this side) get ``-inf``.
    """
    out = np.full(vs.shape, -np.inf)
    live = end > vs
    f_vs, _, d_hi_vs = fd(vs)
    concave = live & (vs >= mode)
    out[concave] = d_hi_vs[concave]
    rest = live & ~concave
    if not np.any(rest):
        return out
    v0, e0, f0 = vs[rest], end[rest], f_vs[rest]
    f_end, d_lo_end, _ = fd(e0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_end = (f_end - f0) / (e0 - v0)
    e_end = _chord_error(f_end, f0, e0 - v0, s_end)
    # the chord still rises at ``end`` (or f' grows all the way): the supremum is s(end)
    at_end = (e0 <= mode) | (d_lo_end - s_end >= e_end)
    res = np.where(at_end, s_end + e_end, np.inf)
    idx = np.flatnonzero(~at_end)
    if idx.size:
        res[idx] = _tangent_bound(fd, mode, v0[idx], f0[idx], e0[idx])
    out[rest] = res
    return out


def _tangent_bound(fd: Evaluator, mode: float, v: FloatArray, f_v: FloatArray, end: FloatArray) -> FloatArray:
    """The bracket rounds of :func:`_right_chord_sup` for entries whose chord peaks inside
    ``(mode, end)``: ``min(f'(a), (f(b) - f(v)) / (a - v))`` plus rounding bounds.

    Each round evaluates :data:`_GRID` inside every bracket at once (one call of ``fd``); the
    rounding bound is :func:`_chord_error`'s, written out so that one ``errstate`` covers the
    rounds (the same operations in the same order).
    """
    v_i, f_i = v[:, None], f_v[:, None]
    abs_f_i = np.abs(f_i)
    a = np.full((v.size, 1), float(mode))
    b = end[:, None].copy()
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(_TANGENT_ROUNDS):
            grid = a + (b - a) * _GRID  # (k, K): candidates strictly inside each bracket
            fx, d_lo, d_hi = fd(grid)
            gap = grid - v_i
            c = (fx - f_i) / gap
            err = 8.0 * _EPS * (np.abs(fx) + abs_f_i + 1.0) / np.abs(gap) + 4.0 * _EPS * np.abs(c)
            left = d_lo - c >= err  # grid point <= v^ certified
            right = c - d_hi >= err  # grid point >= v^ certified
            a = np.max(np.where(left, grid, a), axis=1, keepdims=True)
            b = np.min(np.where(right & (grid > a), grid, b), axis=1, keepdims=True)
    a, b = a[:, 0], b[:, 0]
    f_b, _, _ = fd(b)
    _, _, d_hi_a = fd(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = (f_b - f_v) / (a - v)
    ratio = ratio + _chord_error(f_b, f_v, a - v, ratio)
    return np.minimum(d_hi_a, np.where(a > v, ratio, np.inf))


#: absolute error bound of the smooth derivatives ``1 - tanh^2`` and ``s (1 - s)``: at least
#: :meth:`Activation.slope_range`'s (tests/test_certify_sectors.py checks the enclosure)
_SMOOTH_DERIVATIVE_ERROR = 16.0 * _EPS


def _evaluator(act: Activation) -> Evaluator:
    """``x -> (act(x), lower, upper)`` with ``[lower, upper]`` enclosing both one-sided
    derivatives of ``act`` at ``x``.

    Smooth kinds: the derivative from the value, ``1 - t^2`` (tanh) or ``s (1 - s)`` (sigmoid),
    the expressions of :meth:`Activation.derivative` on the same ``t = act(x)``, widened by
    :data:`_SMOOTH_DERIVATIVE_ERROR` (cheap: the grid rounds of :func:`_right_chord_sup`
    evaluate it thousands of times); kinked kinds: the exact one-sided values of
    :meth:`Activation.slope_range` on the point.
    """
    if act.kind in ("tanh", "sigmoid"):
        tanh = act.kind == "tanh"

        def smooth(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
            t = act(x)
            d = 1.0 - t * t if tanh else t * (1.0 - t)
            return t, d - _SMOOTH_DERIVATIVE_ERROR, d + _SMOOTH_DERIVATIVE_ERROR

        return smooth

    def kinked(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        return (act(x), *act.slope_range(x, x))

    return kinked


def _derivative_bounds(act: Activation) -> Callable[[FloatArray], tuple[FloatArray, FloatArray]]:
    """``x ->`` the derivative enclosure of :func:`_evaluator` (without the values)."""
    fd = _evaluator(act)

    def bounds(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        _, lo, hi = fd(x)
        return lo, hi

    return bounds


def chord_sup(
    act: Activation, vstar: ArrayLike, lo: ArrayLike, hi: ArrayLike, d_max: FloatArray | None = None
) -> FloatArray:
    """Sound, tight upper bound of the chord slopes through ``v*`` over ``[lo, hi]`` (Thm 2).

    ``sup {(phi(v) - phi(v*)) / (v - v*) : v in [lo, hi], v != v*}``, the exact ``beta`` of the
    local sector condition of paper Thm 2 (only chords through ``v*`` enter it), bounded from
    above per side by :func:`_right_chord_sup` (the left side by the reflection
    ``psi(u) = -phi(-u)``, whose derivative ``phi'(-u)`` is unimodal with mode ``-mode``).
    Never above ``sup phi'`` over the box (``d_max``: :meth:`Activation.slope_range`'s upper
    bound, computed here unless given; the earlier rule), to which it reduces when the box
    contains the tangent points (e.g. ``v* = 0`` and a symmetric box for tanh).
    """
    vs = np.asarray(vstar, dtype=np.float64)
    lo_a = np.asarray(lo, dtype=np.float64)
    hi_a = np.asarray(hi, dtype=np.float64)
    vs, lo_a, hi_a = np.broadcast_arrays(vs, lo_a, hi_a)
    if np.any(lo_a > vs) or np.any(vs > hi_a):
        raise ValueError("chord_sup: steady state outside its box")

    fd = _evaluator(act)
    if act.kind in ("tanh", "sigmoid"):
        # point-symmetric about (0, phi(0)): psi(u) = -phi(-u) = phi(u) - 2 phi(0) has the chords
        # of phi itself, so both sides go through one vectorised call
        k = vs.size
        both = _right_chord_sup(
            fd,
            act.mode,
            np.concatenate([vs.ravel(), -vs.ravel()]),
            np.concatenate([hi_a.ravel(), -lo_a.ravel()]),
        )
        right, left = both[:k].reshape(vs.shape), both[k:].reshape(vs.shape)
    else:

        def reflected(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
            fx, d_lo, d_hi = fd(-u)
            return -fx, d_lo, d_hi

        right = _right_chord_sup(fd, act.mode, vs, hi_a)
        left = _right_chord_sup(reflected, -act.mode, -vs, -lo_a)
    if d_max is None:
        _, d_max = act.slope_range(lo_a, hi_a)
    beta = np.minimum(np.maximum(right, left), d_max)
    finite = np.isfinite(beta)
    if np.all(finite):
        return beta
    # a box of one point has no chord: keep the derivative there (alpha <= beta stays true)
    _, d_point = act.slope_range(vs, vs)
    return np.where(finite, beta, d_point)


def _by_activation(
    network: Network,
    fn: Callable[..., tuple[FloatArray, FloatArray]],
    *stacked: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """``fn(act, *parts)`` once per distinct activation, on the stacked neurons of all its layers.

    ``stacked`` are ``(n,)`` arrays over all hidden layers; ``fn`` must act entry by entry (every
    sector bound here does), so the result equals the per-layer calls bit for bit; grouping only
    saves numpy's per-call overhead (a 2x5 tanh network: one call instead of two,
    benchmarks/results_scaling.md).
    """
    groups: dict[Activation, list[int]] = {}
    for i, act in enumerate(network.activations):
        groups.setdefault(act, []).append(i)
    if len(groups) == 1:
        (act,) = groups
        return fn(act, *stacked)
    layer_of = np.repeat(np.arange(network.n_hidden_layers), network.layer_sizes)
    first, second = np.zeros(network.n_neurons), np.zeros(network.n_neurons)
    for act, layers in groups.items():
        idx = np.flatnonzero(np.isin(layer_of, layers))
        first[idx], second[idx] = fn(act, *(a[idx] for a in stacked))
    return first, second


def _about_steady_state(
    act: Activation, vs: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``(alpha, beta)`` of the chords through ``vs`` over ``[lo, hi]`` (one activation)."""
    a, d_max = act.chord_range(vs, lo, hi)  # d_max: sup phi' over the box, as chord_sup's cap
    return a, np.maximum(chord_sup(act, vs, lo, hi, d_max), a)


def chord_sectors(network: Network, vstar: ArrayLike, d: ArrayLike, rule: SectorRule = "sound") -> Sectors:
    """Local incremental sectors about ``v*`` over the Thm 2 boxes (paper Thm 2, eq. LMI_local).

    Parameters
    ----------
    network : Network
    vstar : (n,) array
        Stacked steady-state pre-activations ``v*`` (e.g. ``TrackingLoop.steady_state(r).v``).
    d : float or (n_1,) array
        Half-widths of the first-layer box.
    rule : {"sound", "paper"}
        Only the label: chords about ``v*`` are sound for the single reference whose steady
        state ``v*`` is; used about ``v*(r_nom)`` for a reference set they are the paper's rule.
    """
    vs = split_layers(network, vstar)
    lo1, hi1 = first_layer_box(vs[0], d)
    los, his = propagate_boxes(network, lo1, hi1)
    v, lo, hi = _stack(vs), _stack(los), _stack(his)
    if np.any(v < lo) or np.any(v > hi):
        raise ValueError("steady state outside its interval box (inconsistent steady state)")
    al, be = _by_activation(network, _about_steady_state, v, lo, hi)
    return Sectors(al, be, lo, hi, rule)


def box_sectors(network: Network, vstar1: ArrayLike, d: ArrayLike) -> Sectors:
    """Sectors valid for every chord between two points of each box (sound Thm 3 default).

    The boxes are those of :func:`chord_sectors` around the nominal first-layer steady state
    ``v^1*(r_nom)``; the bound is the slope range of ``phi`` over each box
    (:meth:`Activation.slope_range`), so it holds about every steady state ``v*(r)`` that lies
    in the boxes -- which every reference of the certified set does (docs/design.md section 3).
    """
    lo1, hi1 = first_layer_box(vstar1, d)
    los, his = propagate_boxes(network, lo1, hi1)
    lo, hi = _stack(los), _stack(his)
    al, be = _by_activation(network, lambda act, a, b: act.slope_range(a, b), lo, hi)
    return Sectors(al, be, lo, hi, "sound")


def steady_state_set(
    network: Network, v1_nom: ArrayLike, G_r: ArrayLike, rho: float
) -> tuple[FloatArray, FloatArray]:
    """Boxes containing ``v*(r)`` for every ``|r - r_nom|_2 <= rho`` (stacked, all layers).

    The first layer is affine in the reference, ``v^1*(r) = v^1*(r_nom) + G_r (r - r_nom)`` with
    ``G_r = W^0 (Hx M + Hr)`` (the corrected Thm 3 region row), so its exact range over the
    ball is ``v^1*(r_nom) +- rho |G_r|_row``; deeper layers by interval propagation.
    """
    G = np.atleast_2d(np.asarray(G_r, dtype=np.float64))
    c = np.asarray(v1_nom, dtype=np.float64)
    if not (np.isfinite(rho) and rho >= 0):
        raise ValueError("rho must be a non-negative number")
    half = rho * np.linalg.norm(G, axis=1)
    half = half + 4 * _EPS * (np.abs(c) + half)
    los, his = propagate_boxes(network, c - half, c + half)
    return _stack(los), _stack(his)


def set_chord_sectors(network: Network, box: Sectors, s_lo: ArrayLike, s_hi: ArrayLike) -> Sectors:
    """Sectors for chords between any ``v`` in the boxes and any steady state in ``[s_lo, s_hi]``.

    For a unimodal derivative the lower chord bound about ``v*`` (the smaller end chord or the
    limit ``phi'(v*)``) is quasi-concave in ``v*`` as well, so its minimum over the set of
    steady states is at one of the set's ends: ``alpha = min(chord_range(s_lo), chord_range(s_hi))``.
    The set is intersected with the box first (every certified steady state lies in the box).
    The upper bound is :func:`_set_chord_sup`: the tight chord bound about the end of the
    steady-state set nearest to the activation's mode, ``sup phi'`` over the box when the set
    contains the mode.
    """
    lo_all = np.maximum(np.asarray(s_lo, dtype=np.float64), box.v_lo)
    hi_all = np.minimum(np.asarray(s_hi, dtype=np.float64), box.v_hi)
    if np.any(lo_all > hi_all):
        raise ValueError("the steady-state set misses the boxes (reference ball too large)")
    al, be = _by_activation(network, _set_chord_bounds, box.v_lo, box.v_hi, lo_all, hi_all)
    return Sectors(al, be, box.v_lo.copy(), box.v_hi.copy(), "sound-tight")


def _set_chord_bounds(
    act: Activation, lo: FloatArray, hi: FloatArray, sl: FloatArray, sh: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``(alpha, beta)`` of :func:`set_chord_sectors` for the neurons of one activation."""
    a1, b1 = act.chord_range(sl, lo, hi)
    a2, _ = act.chord_range(sh, lo, hi)
    alpha = np.minimum(a1, a2)
    return alpha, np.maximum(_set_chord_sup(act, sl, sh, lo, hi, b1), alpha)


def _set_chord_sup(
    act: Activation, s_lo: FloatArray, s_hi: FloatArray, lo: FloatArray, hi: FloatArray, box_sup: FloatArray
) -> FloatArray:
    """Upper bound of the chords between any ``v`` in ``[lo, hi]`` and any ``s`` in ``[s_lo, s_hi]``.

    If the set lies left of the mode (``s_hi < mode``; ``phi'`` non-decreasing on it), every such
    chord is at most a chord through ``s_hi`` or ``phi'(s_hi)``: for ``v > s_hi`` the chord
    averages the mean of ``phi'`` over ``[s, s_hi]`` (at most ``phi'(s_hi)``) with the chord
    from ``s_hi`` to ``v``; for ``v <= s_hi`` it is a mean of ``phi'`` left of ``s_hi``. Hence
    :func:`chord_sup` about ``s_hi`` (which includes the limit ``phi'(s_hi)``) bounds them all;
    symmetrically about ``s_lo`` when ``s_lo > mode``. Otherwise ``box_sup = sup phi'``.
    """
    m = act.mode
    left = s_hi < m
    right = s_lo > m
    out = np.array(box_sup, dtype=np.float64, copy=True)
    if np.any(left):
        out[left] = np.minimum(out[left], chord_sup(act, s_hi[left], lo[left], hi[left]))
    if np.any(right):
        out[right] = np.minimum(out[right], chord_sup(act, s_lo[right], lo[right], hi[right]))
    return out


def certificate_sectors(
    network: Network,
    theorem: str,
    rule: SectorRule,
    vstar: ArrayLike | None,
    d: ArrayLike | None,
    G_r: ArrayLike | None = None,
    rho: float = 0.0,
) -> Sectors:
    """The sectors a certificate of ``theorem`` uses under ``rule`` (one definition for
    :func:`gym_nntrack.certify` and :meth:`gym_nntrack.Certificate.verify`).

    - Thm 1 (``"global"``): the global slope bounds;
    - Thm 2 (``"local"``): chords about the steady state ``vstar`` over the boxes of ``d``;
    - Thm 3 (``"reference-set"``): ``"sound"`` every chord inside the boxes (valid for every
      steady state of the certified set), ``"paper"`` chords about ``v*(r_nom)`` only (the
      paper's procedure, not sound for ``r != r_nom``), ``"sound-tight"`` chords between the
      boxes and the steady states of the reference ball of radius ``rho`` (``G_r`` is the
      first-layer reference row ``W^0 (Hx M + Hr)``).
    """
    if theorem == "global":
        return global_sectors(network)
    if vstar is None or d is None:
        raise ValueError(f"{theorem} sectors need the steady state and d")
    if theorem == "local":
        return chord_sectors(network, vstar, d, "sound")
    if rule == "paper":
        return chord_sectors(network, vstar, d, "paper")
    v1 = np.asarray(vstar, dtype=np.float64)[: network.layer_sizes[0]]
    box = box_sectors(network, v1, d)
    if rule == "sound-tight":
        if G_r is None:
            raise ValueError("sound-tight sectors need the first-layer reference row G_r")
        s_lo, s_hi = steady_state_set(network, v1, G_r, rho)
        return set_chord_sectors(network, box, s_lo, s_hi)
    return box
