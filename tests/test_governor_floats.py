"""Tests of the straight-line float kernels (gym_nntrack.governor.floats)."""

from __future__ import annotations

import pickle
from functools import reduce
from operator import add, mul, sub

import numpy as np
import pytest

from gym_nntrack.governor.floats import level_form, matvec, offset_rows, quadratic_form


def _lsum(terms) -> float:
    """Left-to-right float summation from 0 (``sum`` up to Python 3.11; 3.12's ``sum`` of
    floats is compensated, so it is not the reference here)."""
    return reduce(add, terms, 0)


def _dot(a, b) -> float:
    return _lsum(map(mul, a, b))


def _loop_quad(P: list[list[float]], x: list[float], s: list[float] | None) -> float:
    e = list(map(sub, x, s)) if s is not None else x
    return _lsum([ei * _dot(row, e) for ei, row in zip(e, P, strict=True)])


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_quadratic_form_is_bit_for_bit_the_loop(n):
    rng = np.random.default_rng(n)
    for _ in range(200):
        A = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-3, 3)
        P = (A @ A.T).tolist()
        x, s = (rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 2)).tolist(), rng.standard_normal(n).tolist()
        assert quadratic_form(P).fn(x, s) == _loop_quad(P, x, s)
        assert quadratic_form(P, shifted=False).fn(x) == _loop_quad(P, x, None)


@pytest.mark.parametrize("sparse", [False, True])
def test_level_form_is_bit_for_bit_the_loop(sparse):
    """Equal to the loop; with exact zeros in ``A``, ``B`` and ``M`` (a block-diagonal ``M``, as
    ``blkdiag(P, Q)``; zero and negative-zero entries, whose products the kernel leaves out) too,
    also where ``r``, ``w`` or ``c`` are zero."""
    rng = np.random.default_rng(1)
    for n in (2, 4, 7):
        for _ in range(100):
            A, B, c = (rng.standard_normal(n) for _ in range(3))
            G = rng.standard_normal((n, n))
            M = G @ G.T
            r, w = float(rng.standard_normal()), float(rng.standard_normal())
            if sparse:
                A[rng.random(n) < 0.3] = 0.0
                B[rng.random(n) < 0.5] = -0.0
                k = int(rng.integers(1, n))
                M[:k, k:] = M[k:, :k] = 0.0
                c[rng.random(n) < 0.3] = 0.0
                r, w = (0.0 if rng.random() < 0.2 else r), (0.0 if rng.random() < 0.2 else w)
            A, B, c, M = A.tolist(), B.tolist(), c.tolist(), M.tolist()
            z = [r * a + w * b + q for a, b, q in zip(A, B, c, strict=True)]
            Mz = [_dot(row, z) for row in M]
            assert level_form(A, B, M).fn(r, w, c) == (_dot(z, Mz), _dot(B, Mz))


def test_offset_rows_is_bit_for_bit_the_loop():
    rng = np.random.default_rng(3)
    for m, n in ((1, 1), (6, 3), (4, 7)):
        for _ in range(100):
            c = (rng.standard_normal(m) * 10.0 ** rng.uniform(-3, 3)).tolist()
            G = rng.standard_normal((m, n)).tolist()
            x = (rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 2)).tolist()
            assert list(offset_rows(c, G).fn(x)) == [ci - _dot(g, x) for ci, g in zip(c, G, strict=True)]
    with pytest.raises(ValueError, match="matching sizes"):
        offset_rows([1.0, 2.0], [[1.0]])
    k = offset_rows([1.0], [[2.0, 3.0]])
    assert pickle.loads(pickle.dumps(k)).fn([1.0, 1.0]) == k.fn([1.0, 1.0]) == (1.0 - 5.0,)


def test_matvec_is_bit_for_bit_the_loop():
    rng = np.random.default_rng(2)
    f = matvec(3, 4).fn
    for _ in range(100):
        A, x = rng.standard_normal((3, 4)).tolist(), rng.standard_normal(4).tolist()
        assert list(f(A, x)) == [_dot(row, x) for row in A]


def test_kernels_pickle_and_refuse_bad_input():
    k = quadratic_form([[2.0, 0.5], [0.5, 1.0]])
    k2 = pickle.loads(pickle.dumps(k))
    assert k2([1.0, 2.0], [0.5, -1.0]) == k.fn([1.0, 2.0], [0.5, -1.0])
    with pytest.raises(ValueError, match="not finite"):
        quadratic_form([[np.inf]])
    with pytest.raises(ValueError, match="square"):
        quadratic_form([[1.0, 2.0]])
    with pytest.raises(ValueError, match="matching"):
        level_form([1.0], [1.0, 2.0], [[1.0]])
