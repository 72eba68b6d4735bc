"""Tests of gym_nntrack.certify.verify's own helpers (the check itself: test_certify_certificate)."""

from __future__ import annotations

import numpy as np

from gym_nntrack.certify.verify import smallest_eigenvalue


def _lower_triangle_hides_indefinite(n: int = 6) -> np.ndarray:
    """A matrix within the check's symmetry tolerance whose lower triangle is positive definite
    while ``sym(M)`` has the eigenvalue ``-2e-13`` (built by a reviewer of the check)."""
    rng = np.random.default_rng(0)
    Qm, _ = np.linalg.qr(rng.standard_normal((n, n)))
    Qm[:, 0] = np.ones(n) / np.sqrt(n)
    Qm, _ = np.linalg.qr(Qm)
    S = (Qm * np.array([-0.2e-12] + [1.0] * (n - 1))) @ Qm.T
    S = 0.5 * (S + S.T)
    A = np.zeros((n, n))
    low = np.tril_indices(n, -1)
    A[low] = 0.49e-12 * np.sign(np.outer(Qm[:, 0], Qm[:, 0]))[low]
    return S + A - A.T


def test_smallest_eigenvalue_is_that_of_the_symmetric_part() -> None:
    M = _lower_triangle_hides_indefinite()
    tol = 1e-12 * max(1.0, float(np.abs(M).max()))
    assert np.max(np.abs(M - M.T)) <= tol  # passes the check's symmetry test
    assert np.linalg.eigvalsh(M).min() > tol  # one triangle alone looks positive definite
    assert smallest_eigenvalue(M) < 0  # sym(M), which the LMIs use, is not
    P = np.diag([1.0, 2.0, 3.0])
    assert smallest_eigenvalue(P) == 1.0
