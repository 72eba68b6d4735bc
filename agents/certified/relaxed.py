"""The LMI step for a network that does not certify: the least-violating ``P, Q, Lambda``.

When :func:`gym_nntrack.certify` finds no certificate there are no multipliers to anchor the
penalty on. This solves the relaxed problem (same matrices as Thm 2 / Thm 3,
:func:`gym_nntrack.certify.lmi.lmi_structure`, same sound sectors)::

    min t   s.t.   F(P, Lambda) <= t I,   [[d_j^2, h_j], [h_j', Z]] >= 0,
                   P >= I,   trace P <= p_max,   Q >= q_min I,   Lambda >= 0

(``F`` the main LMI, ``Z = P`` or ``blkdiag(P, Q)``; ``P >= I`` and the cap fix the scale of
the homogeneous main LMI). Its ``P, Q, Lambda`` are wrapped in a :class:`Certificate` with
status ``"not_certified"`` (the reason says it is a relaxation) so that
:class:`agents.certified.loss.CertificatePenalty` can use them. The result is *never* a
certificate: only the penalty's anchor.
"""

from __future__ import annotations

import numpy as np

from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.certify.lmi import lmi_structure
from gym_nntrack.certify.sectors import certificate_sectors
from gym_nntrack.model.loop import TrackingLoop
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, pendulum

__all__ = ["relaxed_anchor"]


def relaxed_anchor(
    net: Network,
    theorem: str = "reference-set",
    d: float = 0.345,
    plant: Plant | None = None,
    k_xi: float = 1.0,
    p_max: float = 1e4,
) -> Certificate | None:
    """Least-violating ``P, Q, Lambda`` of Thm 2 / Thm 3 for ``net`` (module docstring).

    Returns None when the relaxed problem itself fails (e.g. no steady state box).
    """
    import cvxpy as cp

    plant = plant or pendulum()
    loop = TrackingLoop(plant, k_xi)
    s = lmi_structure(net, loop, theorem)
    r = np.zeros(plant.n_r)
    ss = loop.steady_state(r, net)
    dd = np.full(s.n1, float(d))
    G_r = s.H[:, loop.n_xt :] if theorem == "reference-set" and s.H is not None else None
    try:
        sec = certificate_sectors(net, theorem, "sound", ss.v, dd, G_r)
    except ValueError:
        return None
    P = cp.Variable((s.n_xt, s.n_xt), symmetric=True)
    lam = cp.Variable(s.n, nonneg=True)
    t = cp.Variable()
    a, b = sec.alpha, sec.beta
    F = s.G.T @ P @ s.G - s.E.T @ P @ s.E
    F = F + s.Rv.T @ cp.diag(cp.multiply(-2.0 * a * b, lam)) @ s.Rv
    cross = s.Rv.T @ cp.diag(cp.multiply(a + b, lam)) @ s.Rw
    F = F + cross + cross.T + s.Rw.T @ cp.diag(-2.0 * lam) @ s.Rw
    cons = [0.5 * (F + F.T) << t * np.eye(s.size), P >> np.eye(s.n_xt), cp.trace(P) <= p_max]
    Q = None
    if theorem == "reference-set":
        Q = cp.Variable((s.n_r, s.n_r), symmetric=True)
        cons.append(Q >> 1e-6 * np.eye(s.n_r))
        Z = cp.bmat([[P, np.zeros((s.n_xt, s.n_r))], [np.zeros((s.n_r, s.n_xt)), Q]])
    else:
        Z = P
    assert s.H is not None
    for j in range(s.n1):
        h = s.H[j : j + 1]
        cons.append(cp.bmat([[np.array([[dd[j] ** 2]]), h], [h.T, Z]]) >> 0)
    prob = cp.Problem(cp.Minimize(t), cons)
    try:
        prob.solve(solver="CLARABEL")
    except cp.error.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate") or P.value is None:
        return None
    Pv = 0.5 * (P.value + P.value.T)
    Qv = None if Q is None else 0.5 * (Q.value + Q.value.T)
    return Certificate(
        theorem=theorem,
        status="not_certified",
        reason=f"relaxed LMI step (min t, F <= t I; t = {float(t.value):.3g}): a penalty anchor only",
        plant=plant,
        network=net,
        k_xi=loop.k_xi,
        P=Pv,
        Q=Qv,
        lam=np.maximum(lam.value, 0.0),
        d=dd,
        reference=r if theorem == "local" else None,
        r_nom=r if theorem == "reference-set" else None,
        x_star=ss.x,
        sectors="sound",
        alpha=sec.alpha,
        beta=sec.beta,
        v_lo=sec.v_lo,
        v_hi=sec.v_hi,
    )
