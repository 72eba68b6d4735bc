"""Soundness of the sector primitives and interval bounds (hypothesis; exact chords via mpmath)."""

from __future__ import annotations

from typing import Any

import mpmath
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from gym_nntrack import Network, get_activation
from gym_nntrack.certify.sectors import (
    _derivative_bounds,
    box_sectors,
    chord_sectors,
    chord_sup,
    first_layer_box,
    global_sectors,
    input_boxes,
    propagate_boxes,
    set_chord_sectors,
    steady_state_set,
)

mpmath.mp.dps = 50

SPECS = [
    "tanh",
    "sigmoid",
    "relu",
    "leaky_relu(0.1)",
    "leaky_relu(2.0)",
    "hardtanh(-1,1)",
    "hardtanh(-0.3,2.5)",
    "identity",
]


def exact(spec: str, v: float) -> mpmath.mpf:
    """The activation at the float ``v``, in 50-digit arithmetic."""
    act = get_activation(spec)
    x = mpmath.mpf(float(v))
    if act.kind == "tanh":
        return mpmath.tanh(x)
    if act.kind == "sigmoid":
        return 1 / (1 + mpmath.exp(-x))
    if act.kind == "relu":
        return max(x, mpmath.mpf(0))
    if act.kind == "leaky_relu":
        return x if x >= 0 else mpmath.mpf(act.params[0]) * x
    if act.kind == "hardtanh":
        return min(max(x, mpmath.mpf(act.params[0])), mpmath.mpf(act.params[1]))
    return x


def chord(spec: str, a: float, b: float) -> mpmath.mpf:
    """Exact-enough chord slope: precision grows with the closeness of the two points."""
    gap = abs(b - a)
    digits = 40 + int(max(0.0, -np.log10(gap))) + int(np.log10(1.0 + max(abs(a), abs(b))))
    with mpmath.workdps(digits):
        return +((exact(spec, b) - exact(spec, a)) / (mpmath.mpf(b) - mpmath.mpf(a)))


finite = st.floats(-8.0, 8.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(SPECS), finite, finite, st.floats(0, 1), st.floats(0, 1))
def test_slope_range_bounds_every_chord(spec: str, x: float, y: float, s: float, t: float) -> None:
    lo, hi = min(x, y), max(x, y)
    a, b = lo + s * (hi - lo), lo + t * (hi - lo)
    a, b = min(max(a, lo), hi), min(max(b, lo), hi)
    dmin, dmax = get_activation(spec).slope_range(lo, hi)
    if a == b:
        return
    c = chord(spec, a, b)
    assert mpmath.mpf(float(dmin)) <= c <= mpmath.mpf(float(dmax)), (spec, lo, hi, a, b, float(c))


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(SPECS), finite, finite, st.floats(0, 1), st.floats(0, 1))
def test_chord_range_bounds_chords_about_vstar(spec: str, x: float, y: float, s: float, t: float) -> None:
    lo, hi = min(x, y), max(x, y)
    vs = min(max(lo + s * (hi - lo), lo), hi)
    v = min(max(lo + t * (hi - lo), lo), hi)
    alpha, beta = get_activation(spec).chord_range(vs, lo, hi)
    assert alpha <= beta
    if v == vs:
        return
    c = chord(spec, vs, v)
    assert mpmath.mpf(float(alpha)) <= c <= mpmath.mpf(float(beta)), (spec, lo, hi, vs, v, float(c))


@pytest.mark.parametrize("spec", SPECS)
def test_chord_range_end_chords_are_tight(spec: str) -> None:
    """The lower sector is the smaller end chord (not a loose global value) for smooth kinds."""
    act = get_activation(spec)
    vs, lo, hi = 0.3, -0.9, 1.7
    alpha, _ = act.chord_range(vs, lo, hi)
    ends = min(float(chord(spec, vs, lo)), float(chord(spec, vs, hi)), float(act.derivative(vs)))
    assert alpha <= ends
    assert alpha >= ends - 1e-12


def test_tanh_known_values() -> None:
    """Derived facts (not sampled): chords about 0 of tanh over [-d, d] are in [tanh(d)/d, 1]."""
    act = get_activation("tanh")
    alpha, beta = act.chord_range(0.0, -0.5, 0.5)
    assert alpha == pytest.approx(np.tanh(0.5) / 0.5, abs=1e-14) and alpha <= np.tanh(0.5) / 0.5
    assert beta >= 1.0
    dmin, _ = act.slope_range(-0.5, 0.5)
    assert dmin <= 1 - np.tanh(0.5) ** 2 <= dmin + 1e-14


def test_slope_range_rejects_reversed_box() -> None:
    with pytest.raises(ValueError, match="lower bound above upper"):
        get_activation("tanh").slope_range(1.0, 0.0)
    with pytest.raises(ValueError, match="outside its box"):
        get_activation("tanh").chord_range(2.0, 0.0, 1.0)


def random_network(
    seed: int, acts: tuple[str, ...], sizes: tuple[int, ...] = (4, 3), n_in: int = 3
) -> Network:
    rng = np.random.default_rng(seed)
    dims = (n_in, *sizes, 2)
    Ws = tuple(rng.standard_normal((dims[i + 1], dims[i])) for i in range(len(dims) - 1))
    bs = tuple(0.5 * rng.standard_normal(dims[i + 1]) for i in range(len(dims) - 1))
    return Network(Ws, bs, acts)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 10_000),
    st.sampled_from(SPECS),
    st.sampled_from(SPECS),
    st.floats(0.01, 3.0),
)
def test_input_boxes_contain_forward_passes(seed: int, a1: str, a2: str, width: float) -> None:
    net = random_network(seed, (a1, a2))
    rng = np.random.default_rng(seed + 1)
    c = rng.standard_normal(net.n_in)
    lo, hi = c - width, c + width
    v_lo, v_hi = input_boxes(net, lo, hi)
    w0 = rng.uniform(lo, hi, size=(2000, net.n_in))
    w0[:8] = np.array([lo, hi, c, c, lo, hi, lo, hi])  # corners/centre too
    vs, _ = net.forward_layers(w0)
    for v, l_, h_ in zip(vs, v_lo, v_hi, strict=True):
        assert np.all(v >= l_) and np.all(v <= h_)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(SPECS), st.sampled_from(SPECS), st.floats(0.01, 2.0))
def test_chord_and_box_sectors_hold_on_sampled_pairs(seed: int, a1: str, a2: str, d: float) -> None:
    """Sampled points whose first layer lies in the box satisfy every returned sector."""
    net = random_network(seed, (a1, a2), n_in=2)
    rng = np.random.default_rng(seed + 7)
    w_star = rng.standard_normal(net.n_in)
    vs_layers, _ = net.forward_layers(w_star)
    vstar = np.concatenate(vs_layers)
    loc = chord_sectors(net, vstar, d)
    box = box_sectors(net, vs_layers[0], d)
    assert np.array_equal(loc.v_lo, box.v_lo) and np.array_equal(loc.v_hi, box.v_hi)
    # inputs w0 whose first-layer pre-activation is in the box: sample and keep those inside
    W0 = net.weights[0]
    w0 = w_star + rng.uniform(-1, 1, size=(20000, net.n_in)) * d / np.abs(W0).sum(1).max()
    vs, ws = net.forward_layers(w0)
    v = np.concatenate(vs, axis=1)
    w = np.concatenate(ws[:-1], axis=1)
    assert np.all(v >= loc.v_lo) and np.all(v <= loc.v_hi)
    w_star_all = np.concatenate([act(x) for act, x in zip(net.activations, vs_layers, strict=True)])
    dv, dw = v - vstar, w - w_star_all
    big = np.abs(dv) > 1e-6  # chord slopes of tiny gaps are dominated by rounding
    slope = np.where(big, dw / np.where(big, dv, 1.0), 0.0)
    tol = 1e-9
    assert np.all(~big | (slope >= loc.alpha - tol)) and np.all(~big | (slope <= loc.beta + tol))
    # box sectors: chords between any two sampled points
    i, j = rng.integers(0, len(v), size=(2, 5000))
    dv2, dw2 = v[i] - v[j], w[i] - w[j]
    big2 = np.abs(dv2) > 1e-6
    s2 = np.where(big2, dw2 / np.where(big2, dv2, 1.0), 0.0)
    assert np.all(~big2 | (s2 >= box.alpha - tol)) and np.all(~big2 | (s2 <= box.beta + tol))
    # the box rule is never tighter than the chord rule
    assert np.all(box.alpha <= loc.alpha + 1e-15) and np.all(box.beta >= loc.beta - 1e-15)


def test_global_sectors_per_activation() -> None:
    net = random_network(0, ("sigmoid", "leaky_relu(0.2)"))
    g = global_sectors(net)
    assert np.all(g.alpha[:4] == 0.0) and np.all(g.beta[:4] == 0.25)
    assert np.all(g.alpha[4:] == 0.2) and np.all(g.beta[4:] == 1.0)
    assert np.all(np.isinf(g.v_lo)) and g.rule == "global"


def test_box_errors() -> None:
    net = random_network(1, ("tanh", "tanh"))
    with pytest.raises(ValueError, match="positive"):
        first_layer_box(np.zeros(4), 0.0)
    with pytest.raises(ValueError, match="4 entries"):
        propagate_boxes(net, np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="lo <= hi"):
        propagate_boxes(net, np.ones(4), np.zeros(4))
    with pytest.raises(ValueError, match="stacked"):
        chord_sectors(net, np.zeros(5), 0.3)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(SPECS), st.floats(0.05, 1.5), st.floats(0.0, 1.0))
def test_set_chord_sectors_hold_between_box_and_steady_state_set(
    seed: int, a1: str, d: float, rho: float
) -> None:
    """Chords from any box point to any steady state of the reference ball satisfy the sectors."""
    net = random_network(seed, (a1, "tanh"), n_in=2)
    rng = np.random.default_rng(seed + 3)
    v1_nom = rng.standard_normal(4)
    G_r = 0.3 * rng.standard_normal((4, 1))
    box = box_sectors(net, v1_nom, d)
    try:
        s_lo, s_hi = steady_state_set(net, v1_nom, G_r, rho)
        sec = set_chord_sectors(net, box, s_lo, s_hi)
    except ValueError:
        return  # the ball's steady states miss the boxes: nothing is certified then
    assert np.all(sec.alpha >= box.alpha - 1e-15) and np.all(sec.beta <= box.beta + 1e-15)
    lo = np.maximum(s_lo, box.v_lo)
    hi = np.minimum(s_hi, box.v_hi)
    v = rng.uniform(box.v_lo, box.v_hi, size=(4000, box.v_lo.size))
    vs = rng.uniform(lo, hi, size=(4000, box.v_lo.size))
    acts = [net.activations[0]] * 4 + [net.activations[1]] * 3
    fv = np.column_stack([acts[j](v[:, j]) for j in range(7)])
    fs = np.column_stack([acts[j](vs[:, j]) for j in range(7)])
    dv = v - vs
    big = np.abs(dv) > 1e-6
    slope = np.where(big, (fv - fs) / np.where(big, dv, 1.0), 0.0)
    assert np.all(~big | (slope >= sec.alpha - 1e-9)) and np.all(~big | (slope <= sec.beta + 1e-9))


def test_kinks_outside_the_box_do_not_loosen_it() -> None:
    """Only phi' inside the box counts: an inactive ReLU or saturated clip has slope range ~[0, 0]."""
    for spec, lo, hi in (("relu", -1.0, 0.0), ("hardtanh(-1,1)", 1.0, 3.0), ("hardtanh(-1,1)", -4.0, -1.0)):
        dmin, dmax = get_activation(spec).slope_range(lo, hi)
        assert abs(dmin) < 1e-300 and abs(dmax) < 1e-300
    dmin, dmax = get_activation("leaky_relu(2.0)").slope_range(0.0, 1.0)
    assert dmin <= 1.0 <= dmax < 1.0 + 1e-15


# ------------------------------------------------ tight chord bound through v* (issue 12)
def _kinks(act: Any) -> tuple[float, ...]:
    """The points where the piecewise-linear activations of :data:`SPECS` change slope."""
    if act.kind in ("relu", "leaky_relu"):
        return (0.0,)
    if act.kind == "hardtanh":
        return tuple(float(p) for p in act.params[:2])
    return ()


def _dense_max_chord(spec: str, vs: float, lo: float, hi: float, k: int = 4001) -> float:
    """Largest chord through ``vs`` on a dense grid of the box (float arithmetic; a lower bound
    of the true maximum, used only for the tightness check)."""
    act = get_activation(spec)
    v = np.linspace(lo, hi, k)
    v = v[np.abs(v - vs) > 1e-5 * (hi - lo)]  # float chords of tiny gaps are rounding noise
    if v.size == 0:
        return -np.inf
    best = float(np.max((act(v) - act(np.float64(vs))) / (v - vs)))
    # a piecewise-linear chord peaks at a kink: include the kinks in the box, however close
    # to v* (e.g. v* = lo = -5e-324 and the kink 0 of leaky_relu(2.0): chord 2 exactly)
    for k in _kinks(act):
        if lo <= k <= hi and k != vs:
            best = max(best, float(chord(spec, vs, k)))
    # the supremum includes the one-sided limits phi'(v*+-) of the non-empty sides
    for end, toward in ((hi, np.inf), (lo, -np.inf)):
        if end != vs:
            best = max(best, float(act.derivative(np.nextafter(np.float64(vs), toward))))
    return best


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(SPECS), finite, finite, st.floats(0, 1), st.floats(0, 1))
def test_chord_sup_bounds_every_chord_through_vstar(
    spec: str, x: float, y: float, s: float, t: float
) -> None:
    """Soundness against 50+-digit chords: no chord through v* exceeds the tight beta."""
    lo, hi = min(x, y), max(x, y)
    vs = min(max(lo + s * (hi - lo), lo), hi)
    v = min(max(lo + t * (hi - lo), lo), hi)
    beta = chord_sup(get_activation(spec), vs, lo, hi)
    alpha, _ = get_activation(spec).chord_range(vs, lo, hi)
    assert alpha <= beta
    for w in (v, lo, hi):  # the end points are where the earlier rules were tight
        if w != vs:
            c = chord(spec, vs, w)
            assert c <= mpmath.mpf(float(beta)), (spec, lo, hi, vs, w, float(c), float(beta))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(SPECS), finite, st.floats(0.01, 6.0), st.floats(0, 1))
@example("leaky_relu(2.0)", -5e-324, 1.0, 0.0)  # v* = lo next to the kink: the chord to 0 is 2
def test_chord_sup_is_tight(spec: str, x: float, width: float, s: float) -> None:
    """The bound exceeds the largest chord through v* by no more than the grid can resolve."""
    lo, hi = x, x + width
    vs = min(max(lo + s * (hi - lo), lo), hi)
    beta = float(chord_sup(get_activation(spec), vs, lo, hi))
    dense = _dense_max_chord(spec, vs, lo, hi)
    if not np.isfinite(dense):
        return
    if 0 < min(vs - lo, hi - vs) < 1e-9:
        # a side shorter than 1e-9: the chord's rounding bound (~eps / gap) exceeds the chord
        # itself and the bound falls back, soundly, to sup phi' over the box
        assert beta <= float(get_activation(spec).slope_range(lo, hi)[1])
        return
    # smooth kinds: the maximum is flat (grid error ~ h^2); kinks: ~ h * jump / distance
    tol = 1e-6 if spec in ("tanh", "sigmoid") else 2e-3 * (1.0 + width)
    assert dense - 1e-9 <= beta <= dense + tol, (spec, lo, hi, vs, beta, dense)
    assert beta <= float(get_activation(spec).slope_range(lo, hi)[1])


def test_chord_sup_issue_example() -> None:
    """Issue 12, neuron 67: box [-2.816, -0.765], v* = -1.793, chords through v* in [0.046, 0.294];
    the earlier rule used sup tanh' over the box, 0.585."""
    act = get_activation("tanh")
    beta = float(chord_sup(act, -1.793, -2.816, -0.765))
    assert 0.2938 <= beta <= 0.2939
    assert float(act.slope_range(-2.816, -0.765)[1]) > 0.58
    # v* = 0 with a symmetric box: the tangent point is v* itself, beta = tanh'(0) = 1 as before
    assert float(chord_sup(act, 0.0, -0.5, 0.5)) == pytest.approx(1.0, abs=1e-14)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(SPECS), st.floats(0.05, 2.0))
def test_chord_sectors_use_the_tight_beta(seed: int, a1: str, d: float) -> None:
    """Every neuron of every layer gets ``beta = chord_sup`` over its propagated box."""
    net = random_network(seed, (a1, "tanh"), n_in=2)
    vs_layers, _ = net.forward_layers(np.random.default_rng(seed).standard_normal(net.n_in))
    vstar = np.concatenate(vs_layers)
    sec = chord_sectors(net, vstar, d)
    acts = [net.activations[0]] * 4 + [net.activations[1]] * 3
    for j in range(7):
        b = float(chord_sup(acts[j], vstar[j], sec.v_lo[j], sec.v_hi[j]))
        assert sec.beta[j] == max(b, float(sec.alpha[j]))
        assert sec.beta[j] <= float(acts[j].slope_range(sec.v_lo[j], sec.v_hi[j])[1])


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(SPECS), finite)
def test_derivative_bounds_enclose_the_one_sided_derivatives(spec: str, x: float) -> None:
    """The cheap derivative enclosure of chord_sup contains slope_range's on the point."""
    act = get_activation(spec)
    lo, hi = _derivative_bounds(act)(np.float64(x))
    dlo, dhi = act.slope_range(x, x)
    assert lo <= dlo and dhi <= hi


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(SPECS), finite, st.floats(0.0, 6.0), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1))
def test_set_chord_sup_bounds_chords_from_the_steady_state_set(
    spec: str, lo: float, width: float, s1: float, s2: float, t: float
) -> None:
    """Sound-tight beta against 50+-digit chords: any box point to any point of the steady-state
    set [s_lo, s_hi] (the set's ends, where the bound is built, included)."""
    from gym_nntrack.certify.sectors import _set_chord_sup

    act = get_activation(spec)
    hi = lo + width
    a, b = sorted((lo + s1 * width, lo + s2 * width))
    a, b = min(max(a, lo), hi), min(max(b, lo), hi)
    arr = np.array
    box_sup = act.slope_range(arr([lo]), arr([hi]))[1]
    beta = float(_set_chord_sup(act, arr([a]), arr([b]), arr([lo]), arr([hi]), box_sup)[0])
    assert beta <= float(box_sup[0])
    v = min(max(lo + t * width, lo), hi)
    for s in (a, b, 0.5 * (a + b)):
        for w in (v, lo, hi):
            if w != s:
                c = chord(spec, s, w)
                assert c <= mpmath.mpf(beta), (spec, lo, hi, a, b, s, w, float(c), beta)


@pytest.mark.parametrize(
    "acts", [("relu", "tanh", "relu"), ("tanh", "sigmoid", "tanh", "tanh"), ("tanh", "tanh")]
)
def test_sectors_grouped_by_activation_equal_the_per_layer_bounds(acts: tuple[str, ...]) -> None:
    """Layers with the same activation are bounded in one call (``_by_activation``); every
    neuron still gets exactly its own layer's bounds: chord_range / chord_sup (Thm 2),
    slope_range (box) over its own box."""
    sizes = (4, 3, 5, 2)[: len(acts)]
    net = random_network(7, acts, sizes=sizes)
    vs_layers, _ = net.forward_layers(np.random.default_rng(3).standard_normal(net.n_in))
    vstar = np.concatenate(vs_layers)
    sec = chord_sectors(net, vstar, 0.4)
    box = box_sectors(net, vstar[: sizes[0]], 0.4)
    start = 0
    for act, n_i in zip(net.activations, sizes, strict=True):
        j = slice(start, start + n_i)
        a, _ = act.chord_range(vstar[j], sec.v_lo[j], sec.v_hi[j])
        b = np.maximum(chord_sup(act, vstar[j], sec.v_lo[j], sec.v_hi[j]), a)
        assert np.array_equal(sec.alpha[j], a) and np.array_equal(sec.beta[j], b)
        lo, hi = act.slope_range(box.v_lo[j], box.v_hi[j])
        assert np.array_equal(box.alpha[j], lo) and np.array_equal(box.beta[j], hi)
        start += n_i
