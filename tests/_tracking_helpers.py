"""Shared helpers of the plant/loop/env tests: a MIMO plant, independent loop matrices, LQR."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from gym_nntrack import Plant
from gym_nntrack.model.loop import integral_lqr


def mimo_plant() -> Plant:
    """A 3-state, 2-input, 2-output discrete plant with a non-singular steady-state matrix."""
    A = np.array([[0.95, 0.10, 0.00], [0.00, 1.02, 0.05], [0.03, 0.00, 0.90]])
    B = np.array([[0.10, 0.00], [0.00, 0.08], [0.05, 0.12]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return Plant(A, B, C, Ts=0.1)


def independent_matrices(plant: Plant, k_xi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``At, Bt, Br`` built entry by entry from the paper's definition (not via TrackingLoop)."""
    n_x, n_r = plant.n_x, plant.n_r
    A, B, C = plant.A, plant.B, plant.C
    At = np.zeros((n_x + n_r, n_x + n_r))
    Bt = np.zeros((n_x + n_r, n_r))
    Br = np.zeros((n_x + n_r, n_r))
    for i in range(n_x):
        for j in range(n_x):
            At[i, j] = A[i, j]
        for j in range(n_r):
            At[i, n_x + j] = sum(B[i, m] * k_xi[m, j] for m in range(n_r))
            Bt[i, j] = B[i, j]
    for i in range(n_r):
        for j in range(n_x):
            At[n_x + i, j] = -C[i, j]
        At[n_x + i, n_x + i] = 1.0
        Br[n_x + i, i] = 1.0
    return At, Bt, Br


def lqr_integral_gains(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """``(K_x, K_i)`` with ``u = -K_x x - K_i xi``: :func:`gym_nntrack.model.loop.integral_lqr` with
    ``Q = diag(10 I, I)``, ``R = 0.1 I`` (``K_i = -k_xi``)."""
    Q = np.diag([10.0] * plant.n_x + [1.0] * plant.n_r)
    K_x, k_xi = integral_lqr(plant, Q, 0.1 * np.eye(plant.n_r))
    return K_x, -k_xi


@contextmanager
def strict_warnings() -> Iterator[None]:
    """Turn warnings into errors, except Gymnasium's note on unbounded Box observation spaces.

    The observation (plant state and reference) is genuinely unbounded, as CartPole's velocities are.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=r".*A Box observation space (minimum|maximum) value is")
        warnings.filterwarnings("ignore", message=r".*-v0 is out of date", category=DeprecationWarning)
        yield
