"""Projection of eq. (RG) for vector references (``n_r > 1``).

When ``xt*(r)`` is affine in ``r`` (output-error feedback, where ``Hx M + Hr = 0``, or a network
of identity layers) the admissible set ``S(xt) = {rho : level(xt, rho) <= 1}`` is an ellipsoid
``(rho - c)' H (rho - c) <= gamma``; the governor projects onto it exactly through its secular
equation (eigendecomposition of ``H``, Newton on the Lagrange multiplier) and, if rounding puts
the point outside, bisects the multiplier towards the admissible side with the level function.
Otherwise (nonlinear ``xt*``) it runs a projected search: bisection along the segments from the
admissible anchors (previous ``r_hat``, ``r_nom``) towards ``r``, then a local SLSQP polish that
is accepted only if admissible and closer. It returns an admissible point at least as close as
those segment points, *locally* optimal; global optimality is not guaranteed in this case.
Every returned point passed ``level <= 1 - h`` (the governor's accepted level).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["project_vector"]

FloatArray = NDArray[np.float64]
_EPS = float(np.finfo(np.float64).eps)


def _is_affine(gov: Any) -> bool:
    """``xt*(r)`` affine in ``r``: ``Hx M + Hr = 0`` or only identity layers."""
    fn, net = gov.fn, gov.network
    return bool(
        np.max(np.abs(fn.Hs), initial=0.0) <= 1e-12 * max(1.0, np.max(np.abs(net.Hr), initial=1.0))
        or all(a.kind == "identity" for a in net.activations)
    )


def project_vector(gov: Any, xt: FloatArray, r: FloatArray, prev: FloatArray) -> FloatArray | None:
    """Projection for ``n_r > 1``: exact for affine ``xt*(r)``, else projected search."""
    if _is_affine(gov):
        return _project_ellipsoid(gov, xt, r)
    return _project_search(gov, xt, r, prev)


def _ok(gov: Any, xt: FloatArray, rho: FloatArray) -> bool:
    return bool(gov._levels(xt[None], rho[None])[0] <= gov._accept)


def _project_ellipsoid(gov: Any, xt: FloatArray, r: FloatArray) -> FloatArray | None:  # noqa: C901 - secular equation with safeguards, one loop
    """Exact projection onto ``{rho : (rho - c)' H (rho - c) <= gamma}`` (affine ``xt*``)."""
    n_r = gov.n_r
    s0 = gov.fn.xt_star(np.zeros((1, n_r)))[0]
    S = gov.fn.xt_star(np.eye(n_r)) - s0  # rows: columns of the affine map
    S = S.T
    P, Q = gov.fn.P, gov.fn.Q
    H = S.T @ P @ S + Q
    g = S.T @ P @ (xt - s0) + Q @ gov._r_nom
    c = np.linalg.solve(H, g)
    gamma = 1.0 - float(gov.fn.level(xt[None], c[None])[0])
    if gamma < 0.0:
        return None
    lam, V = np.linalg.eigh(H)
    z = V.T @ (r - c)

    def point(mu: float) -> FloatArray:
        return c + V @ (z / (1.0 + mu * lam))

    def phi(mu: float) -> float:
        return float(np.sum(lam * z**2 / (1.0 + mu * lam) ** 2))

    if phi(0.0) <= gamma and _ok(gov, xt, r):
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
        if _ok(gov, xt, point(cand)):
            hi_mu = cand
            break
    if hi_mu is None:
        hi_mu = 2 * mu + 1.0
        for _ in range(200):
            hi_mu *= 4.0
            if _ok(gov, xt, point(hi_mu)):
                break
        else:
            return c.copy() if _ok(gov, xt, c) else None
    lo_mu = 0.0
    for cand in (mu * (1 - 1e-8), mu * (1 - 1e-4)):
        if cand < hi_mu and not _ok(gov, xt, point(cand)):
            lo_mu = cand
            break
    for _ in range(2000):
        mid = 0.5 * (lo_mu + hi_mu)
        if mid in (lo_mu, hi_mu):
            break
        if _ok(gov, xt, point(mid)):
            hi_mu = mid
        else:
            lo_mu = mid
    return point(hi_mu)


def _project_search(gov: Any, xt: FloatArray, r: FloatArray, prev: FloatArray) -> FloatArray | None:
    """Projected search for nonlinear ``xt*`` with ``n_r > 1`` (locally optimal)."""
    anchors = [a for a in (prev, gov._r_nom) if np.all(np.isfinite(a)) and _ok(gov, xt, a)]
    if not anchors:
        return None
    best = None
    for a in anchors:
        t_ok, t_bad = 0.0, 1.0  # bisection along a + t (r - a): keep the admissible end
        for _ in range(60):
            t = 0.5 * (t_ok + t_bad)
            if _ok(gov, xt, a + t * (r - a)):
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
        constraints=[{"type": "ineq", "fun": lambda p: 1.0 - gov.fn.level(xt[None], p[None])[0]}],
        method="SLSQP",
        options={"maxiter": 50, "ftol": 1e-14},
    )
    if sol.success and np.all(np.isfinite(sol.x)):
        p = np.asarray(sol.x, dtype=np.float64)
        # pull the polished point back onto the admissible side along the segment from best
        for _ in range(60):
            if _ok(gov, xt, p):
                break
            p = 0.5 * (p + best)
        if _ok(gov, xt, p) and np.linalg.norm(p - r) < np.linalg.norm(best - r):
            best = p
    return best
