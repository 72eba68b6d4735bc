"""Networks generated from seeds at run time for the scaling benchmark (issue 12, item 5).

No network is stored: every family below builds its weights from ``(family, widths, seed)``
with numpy only (no torch, a few milliseconds), so the benchmark sees networks nobody tuned a
constant on. Families:

* ``lqr-pendulum`` -- imitation of a discrete LQR with integral action of the pendulum
  (:func:`gym_nntrack.model.loop.integral_lqr`, state weights drawn per seed): random tanh hidden
  layers (input scale, biases and depth-wise gains drawn per seed), the output layer fitted by
  ridge regression to ``-Kx x`` on ``x ~ U(-0.5, 0.5)^2``; the loop uses the LQR's ``k_xi``.
  Biased random features put the steady state ``v*`` off the centre of its boxes, the case
  where the earlier Thm 2 sector rule was loose (issue 12).
* ``lqr-cart`` -- the same recipe on a second plant: a cart (mass 1 kg, viscous friction
  0.5 Ns/m, force input, position output) sampled at 0.05 s with a zero-order hold.
* ``random-tanh`` / ``random-relu`` -- random weights with per-seed scales; the output layer is
  the minimum-norm one whose linearisation at the origin is the LQR gain of the pendulum plus a
  random part in the null space of that linearisation (otherwise no ``d`` could certify them).

Depth is the length of ``widths`` (e.g. ``(64, 64, 64, 64)`` for 4 hidden layers).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from gym_nntrack import Network, Plant, input_maps, pendulum
from gym_nntrack.model.loop import integral_lqr

FAMILIES = ("lqr-pendulum", "lqr-cart", "random-tanh", "random-relu")
N_SAMPLES = 2048
RIDGE = 1e-3


@dataclass(frozen=True)
class Generated:
    """A generated benchmark case: the network, its plant and the loop's integrator gain."""

    family: str
    widths: tuple[int, ...]
    seed: int
    network: Network
    plant: Plant
    k_xi: float


@functools.cache
def cart(mass: float = 1.0, friction: float = 0.5, Ts: float = 0.05) -> Plant:
    """A cart on a rail, ``p_ddot = (F - friction p_dot) / mass``, output the position (ZOH)."""
    import control

    Ac = np.array([[0.0, 1.0], [0.0, -friction / mass]])
    Bc = np.array([[0.0], [1.0 / mass]])
    sysd = control.c2d(control.ss(Ac, Bc, np.array([[1.0, 0.0]]), np.zeros((1, 1))), Ts, method="zoh")
    return Plant(np.asarray(sysd.A), np.asarray(sysd.B), np.asarray(sysd.C), Ts)


@functools.cache
def _pendulum() -> Plant:
    return pendulum()


def _lqr(plant: Plant, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """LQR with integral action, state weights ``diag(q_theta, q_omega, q_xi)`` drawn per seed."""
    q = np.exp(rng.uniform(np.log([1.0, 0.1, 0.1]), np.log([30.0, 3.0, 3.0])))
    Kx, kxi = integral_lqr(plant, np.diag(q), np.eye(1))
    return Kx, float(kxi[0, 0])


def _hidden(
    widths: tuple[int, ...], act: str, rng: np.random.Generator, n_in: int
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Random hidden layers: input scale, bias scale and layer gains drawn from the seed."""
    Ws, bs = [], []
    fan_in = n_in
    for i, w in enumerate(widths):
        scale = rng.uniform(1.0, 4.0) if i == 0 else rng.uniform(0.3, 1.0) / np.sqrt(fan_in)
        Ws.append(scale * rng.standard_normal((w, fan_in)))
        bs.append(rng.uniform(0.2, 1.0) * rng.standard_normal(w))
        fan_in = w
    return Ws, bs


def _features(Ws: list[np.ndarray], bs: list[np.ndarray], act: str, X: np.ndarray) -> np.ndarray:
    h = X
    for W, b in zip(Ws, bs, strict=True):
        v = h @ W.T + b
        h = np.tanh(v) if act == "tanh" else np.maximum(v, 0.0)
    return h


def generate(family: str, widths: tuple[int, ...], seed: int) -> Generated:
    """Build the network of ``(family, widths, seed)`` (deterministic)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; use one of {', '.join(FAMILIES)}")
    rng = np.random.default_rng([seed, len(widths), *widths, FAMILIES.index(family)])
    plant = cart() if family == "lqr-cart" else _pendulum()
    Kx, k_xi = _lqr(plant, rng)
    act = "relu" if family == "random-relu" else "tanh"
    Ws, bs = _hidden(widths, act, rng, plant.n_x)
    X = rng.uniform(-0.5, 0.5, size=(N_SAMPLES, plant.n_x))
    Hf = _features(Ws, bs, act, X)
    if family.startswith("lqr"):
        target = -X @ Kx.T  # (N, 1), no output clip
        F = np.hstack([Hf, np.ones((N_SAMPLES, 1))])
        coef = np.linalg.solve(F.T @ F + RIDGE * N_SAMPLES * np.eye(F.shape[1]), F.T @ target)
        W_out, b_out = coef[:-1].T, coef[-1]
    else:
        # random output weights whose linearisation at x = 0 equals -Kx: the minimum-norm
        # solution of W_out J = -Kx plus a random component in the null space of J'
        J = _jacobian(Ws, bs, act)  # (n_l, n_x)
        W_min = -Kx @ np.linalg.pinv(J)
        Z = rng.standard_normal((1, widths[-1]))
        Z = Z - (Z @ J) @ np.linalg.pinv(J)
        W_out = W_min + rng.uniform(0.0, 0.5) * Z * np.linalg.norm(W_min) / max(np.linalg.norm(Z), 1e-12)
        b_out = -W_out @ _features(Ws, bs, act, np.zeros((1, plant.n_x)))[0]
    Hx, Hr = input_maps(plant, "state")
    net = Network(tuple(Ws) + (W_out,), tuple(bs) + (np.atleast_1d(b_out),), (act,) * len(widths), Hx, Hr)
    return Generated(family, tuple(widths), seed, net, plant, k_xi)


def _jacobian(Ws: list[np.ndarray], bs: list[np.ndarray], act: str) -> np.ndarray:
    """Jacobian of the last hidden layer's output at input 0."""
    h = np.zeros(Ws[0].shape[1])
    J = np.eye(Ws[0].shape[1])
    for W, b in zip(Ws, bs, strict=True):
        v = W @ h + b
        d = 1.0 - np.tanh(v) ** 2 if act == "tanh" else (v > 0).astype(float)
        J = d[:, None] * (W @ J)
        h = np.tanh(v) if act == "tanh" else np.maximum(v, 0.0)
    return J
