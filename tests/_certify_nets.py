"""Hand-built controllers for the certification tests (no training; certificates are solved).

All are smooth saturations of an LQR law of the augmented pendulum loop, so that they are
stabilising near the steady state but saturate far from it (Thm 1 must fail, Thm 2 hold).
"""

from __future__ import annotations

from functools import cache

import numpy as np

from gym_nntrack import Network, TrackingLoop, input_maps, pendulum
from gym_nntrack.model.loop import integral_lqr
from gym_nntrack.model.plant import Plant


@cache
def lqr_gains() -> tuple[np.ndarray, float]:
    """``(Kx, k_xi)``: LQR of ``[[A, 0], [-C, I]]`` (Q = diag(10, 1, 1), R = 1), ``u = -Kx x + k_xi xi``."""
    Kx, kxi = integral_lqr(pendulum(), np.diag([10.0, 1.0, 1.0]), np.eye(1))
    return Kx, float(kxi[0, 0])


@cache
def coupled_pendulums() -> tuple[Plant, np.ndarray, np.ndarray]:
    """Two weakly coupled pendulums (2 inputs/outputs) and their LQR ``(plant, Kx, k_xi)``
    (:func:`gym_nntrack.model.loop.integral_lqr`, Q = diag(10, 1, 10, 1, 1, 1), R = I; the loop is
    ``u = -Kx x + k_xi xi``)."""
    p = pendulum()
    A = np.block([[p.A, 0.01 * np.eye(2)], [0.01 * np.eye(2), p.A]])
    B = np.block([[p.B, np.zeros((2, 1))], [np.zeros((2, 1)), p.B]])
    C = np.block([[p.C, np.zeros((1, 2))], [np.zeros((1, 2)), p.C]])
    plant = Plant(A, B, C, p.Ts)
    Kx, kxi = integral_lqr(plant, np.diag([10, 1, 10, 1, 1, 1.0]), np.eye(2))
    return plant, Kx, kxi


def saturated_net(
    a: float = 1.0,
    scales: tuple[float, ...] = (0.6, 1.0, 1.5),
    layer2: tuple[float, ...] | None = (0.8, 1.2),
    gamma: float = 1.0,
    mode: str = "state_reference",
) -> Network:
    """``kappa ~ -Kx (x - gamma M r)`` for small signals, saturating at about ``a``.

    Layer 1: ``v1_j = -Kx z / (a s_j)``, ``z = x - gamma M r``; optional layer 2 re-saturates
    the mean ``sum_j a s_j / m tanh(v1_j)``. ``gamma != 1`` makes the first layer see the
    reference (``W0 (Hx M + Hr) != 0``), so a Thm 3 reference range is finite.
    """
    plant = pendulum()
    loop = TrackingLoop(plant, 1.0)
    Kx, _ = lqr_gains()
    Hx, Hr = input_maps(plant, mode)  # type: ignore[arg-type]
    if mode == "state_reference":
        row = np.hstack([-Kx, gamma * Kx @ loop.M])
    elif mode == "state":
        row = -Kx
    else:
        raise ValueError(mode)
    m = len(scales)
    W0 = np.vstack([row / (a * s) for s in scales])
    b0 = np.zeros(m)
    out = np.array([[a * s / m for s in scales]])
    if layer2 is None:
        return Network((W0, out), (b0, np.zeros(1)), ("tanh",), Hx, Hr)
    n2 = len(layer2)
    W1 = np.vstack([out / (a * t) for t in layer2])
    W2 = np.array([[a * t / n2 for t in layer2]])
    return Network((W0, W1, W2), (b0, np.zeros(n2), np.zeros(1)), ("tanh", "tanh"), Hx, Hr)


def stable_plant() -> Plant:
    """A stable 2-state plant (A Schur) with output y = x1."""
    return Plant(np.array([[0.6, 0.1], [0.0, 0.5]]), np.array([[0.0], [0.5]]), np.array([[1.0, 0.0]]), 0.1)


def small_gain_net(plant: Plant, act: str = "tanh", seed: int = 0) -> Network:
    """A random 2x4 network with small weights (state feedback) for the stable plant."""
    rng = np.random.default_rng(seed)
    W0 = 0.3 * rng.standard_normal((4, plant.n_x))
    W1 = 0.3 * rng.standard_normal((4, 4))
    W2 = 0.3 * rng.standard_normal((plant.n_u, 4))
    bs = (0.1 * rng.standard_normal(4), 0.1 * rng.standard_normal(4), np.zeros(plant.n_u))
    Hx, Hr = input_maps(plant, "state")
    return Network((W0, W1, W2), bs, (act, act), Hx, Hr)


def boundary_points(cert, n: int, seed: int, shrink: float = 0.999) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points on (just inside) the boundary of the certified set, with their references."""
    rng = np.random.default_rng(seed)
    P = cert.P
    n_xt = P.shape[0]
    L = np.linalg.cholesky(P)
    if cert.theorem == "reference-set":
        n_r = cert.Q.shape[0]
        e = rng.standard_normal((n, n_r))
        e *= (0.999 * rng.uniform(0, 1, (n, 1)) ** (1 / n_r)) / np.linalg.norm(e, axis=1, keepdims=True)
        dr = np.linalg.solve(np.linalg.cholesky(cert.Q).T, e.T).T  # uniform in the r-ellipse
        r = cert.r_nom + dr
        rho = 1.0 - np.einsum("ni,ij,nj->n", dr, cert.Q, dr)
    else:
        r = np.broadcast_to(cert.reference, (n, cert.reference.size)).copy()
        rho = np.ones(n)
    u = rng.standard_normal((n, n_xt))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dx = np.linalg.solve(L.T, u.T).T * np.sqrt(shrink * rho)[:, None]
    return cert.xt_star(r) + dx, r
