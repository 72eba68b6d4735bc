"""The batched lane's pieces (gym_nntrack.governor.rows): each equals the form it replaced.

The rewritten bracket search, the clearing of the spans' (row, cell) pairs and the stacked
Newton bracket of ``_newton`` (``test_governor_batch``) must decide exactly what the earlier
forms decided (a reversed ``argmax`` scan, the first test on the whole table with a cumulative
count of the cells it leaves, two ``searchsorted`` calls); the earlier forms are written out
here as the oracles, and the whole lane is compared with its frozen earlier version
(``_governor_rows_reference.py``). A cleared span holds no admissible reference by the
certificate's own level on a dense grid.
"""

from __future__ import annotations

import numpy as np
import pytest
from _governor_helpers import state_in_set
from _governor_rows_reference import _cleared_sides as frozen_sides
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gym_nntrack.governor.rows import _cleared_sides, _nearest_admissible

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _ranks(K: int, dtype=np.int16):
    k = np.arange(K, dtype=dtype)
    return k, k + 1, K - k


def _scan_oracle(feas, nl, cr):
    """The earlier scan: masks, ``any`` and a reversed ``argmax``."""
    K = feas.shape[1]
    idx = np.arange(K)
    left = feas & (idx < nl[:, None])
    il = np.where(left.any(1), K - 1 - np.argmax(left[:, ::-1], axis=1), -1)
    right = feas & (idx > cr[:, None])
    ir = np.where(right.any(1), np.argmax(right, axis=1), K)
    return il, ir


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), K=st.integers(2, 300), p=st.floats(0.0, 1.0))
def test_nearest_admissible_equals_the_reversed_scan(seed, K, p):
    """Random masks (empty, full, sparse), every split point including both ends and beyond."""
    rng = np.random.default_rng(seed)
    m = 50
    feas = rng.random((m, K)) < p
    feas[0], feas[1] = False, True
    nl = rng.integers(0, K + 1, m)
    cr = nl - 1 + rng.integers(0, 2, m)
    want = _scan_oracle(feas, nl, cr)
    for dtype in (np.int16, np.int64):
        got = _nearest_admissible(feas, nl, cr, _ranks(K, dtype))
        assert all(np.array_equal(g, w) and g.dtype == np.int64 for g, w in zip(got, want, strict=True))


def test_last_point_at_most_r_equals_searchsorted(gov):
    """``cr = nl - 1 + (g[min(nl, K-1)] == rc)`` is ``searchsorted(g, rc, 'right') - 1`` for a strictly
    increasing grid: on its points, between them, at and beyond its ends, and for NaN."""
    g = gov.step.g
    K = g.size
    mid = 0.5 * (g[:-1] + g[1:])
    rc = np.concatenate([g, mid, np.nextafter(g, -np.inf), np.nextafter(g, np.inf), [np.nan]])
    nl = np.searchsorted(g, rc, side="left")
    cr = nl - 1 + (g[np.minimum(nl, K - 1)] == rc)
    assert np.array_equal(cr, np.searchsorted(g, rc, side="right") - 1)


def _rows(cert, gov, seed: int, m: int = 40):
    """States in and around the certified set (P-distance up to 1.6 from a certified steady state),
    with ``e`` and the first test as the lane has them."""
    rng = np.random.default_rng(seed)
    sp = gov.step
    xt = np.stack([state_in_set(cert, rng, 0.0)[0] for _ in range(m)])  # steady states
    d = rng.standard_normal(xt.shape)
    d /= np.sqrt(np.einsum("ij,jk,ik->i", d, cert.P, d))[:, None]
    xt += rng.uniform(0.0, 1.6, (m, 1)) * d
    xPx = (np.dot(xt, sp.P) * xt).sum(1)
    L = sp.Cc - np.dot(xt, sp.G2cT) + xPx[:, None]
    e = np.sqrt(np.maximum(L - sp.qc, 0.0))
    simple = (e[:, :-1] + e[:, 1:] - sp.lipwc) > sp.thr2c
    return rng, xt, xPx, L, e, simple


def _sides_oracle(ft, xt, xPx, e, simple, left, right):
    """The frozen form: a cumulative count of the cells the first test leaves, then ``_cleared``
    (coarse piece test first) on the rows with such a cell in a used span."""
    m, nc = simple.shape
    bad = np.zeros((m, nc + 1), np.int64)
    np.cumsum(~simple, axis=1, out=bad[:, 1:])
    return frozen_sides(ft, xt, xPx, e, simple, bad, left, right)


def _spans(rng, m: int, K: int):
    lo = rng.integers(-3, K + 3, (2, m))
    hi = lo + rng.integers(-2, K // 2, (2, m))
    use = rng.random((2, m)) < 0.8
    return (lo[0], hi[0], use[0]), (lo[1], hi[1], use[1])


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_cleared_sides_equal_the_cumulative_count_form(cert, gov, seed):
    """Random spans (empty, reversed, past both ends, overlapping) on states in and out of the set."""
    rng, xt, xPx, L, e, simple = _rows(cert, gov, seed)
    left, right = _spans(rng, xt.shape[0], gov.step.Kc)
    got = _cleared_sides(gov.step, xt, xPx, L, left, right)
    want = _sides_oracle(gov.table.fine, xt, xPx, e, simple, left, right)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_a_cleared_span_holds_no_admissible_reference(cert, gov, seed):
    """Where a side is cleared, the certificate's own level exceeds the accepted level at 65 points
    of every coarse cell of the span (ends included)."""
    rng, xt, xPx, L, _, _ = _rows(cert, gov, seed, m=12)
    sp = gov.step
    left, right = _spans(rng, xt.shape[0], sp.Kc)
    oks = _cleared_sides(sp, xt, xPx, L, left, right)
    t = np.linspace(0.0, 1.0, 65)
    for (lo, hi, use), ok in zip((left, right), oks, strict=True):
        for i in np.flatnonzero(use & ok):
            cells = np.arange(max(lo[i], 0), min(hi[i], sp.Kc - 1))
            if cells.size == 0:
                continue
            rho = (sp.g[cells, None] + t * (sp.g[cells + 1] - sp.g[cells])[:, None]).ravel()
            lev = cert.level(np.broadcast_to(xt[i], (rho.size, xt.shape[1])), rho[:, None])
            assert np.all(lev > gov.accepted_level), (i, rho[np.argmin(lev)], lev.min())


@pytest.fixture(scope="module")
def frozen(gov):
    """The lane as it was before the rewrite (``tests/_governor_rows_reference.py``)."""
    from _governor_rows_reference import FrozenLane

    return FrozenLane(gov.table.fine, gov.step.config)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_project_rows_equals_the_frozen_lane_bit_for_bit(cert, gov, frozen, seed):
    """80 states in and out of the certified set, requests inside the range, at and beyond its
    ends and far out: ``(r_hat, found, level)`` equal the frozen lane's, NaNs included."""
    rng, xt, _, _, _, _ = _rows(cert, gov, seed, m=80)
    lo, hi = gov.step.lo, gov.step.hi
    r = np.select(
        [rng.random(80) < 0.4, rng.random(80) < 0.5, rng.random(80) < 0.5],
        [rng.uniform(lo, hi, 80), rng.choice([lo, hi, -1.0, 1.0], 80), rng.uniform(-2.0, 2.0, 80)],
        rng.uniform(1.01 * lo, 1.01 * hi, 80),
    )
    out = cert.level(xt, r[:, None]) > gov.accepted_level
    xt, r = xt[out], r[out]
    got, want = gov.step.project_rows(xt, r), frozen.project_rows(xt, r)
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w, equal_nan=True)
