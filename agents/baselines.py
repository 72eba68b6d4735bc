"""Baseline controllers for the tracking env: the MPC expert and its LQR, as ``obs -> action``.

Both act like the NN ``kappa(x, r)`` they are compared with: the action is the NN part ``u~``
and the env adds the integrator, ``u = k_xi xi + u~`` (paper eq. G_tilde). The MPC expert is
the one the shipped network imitates (:class:`agents.mpc.TrackingMPC`: horizon 20,
``Q = diag(10, 1)``, ``R = 0.1``, ``|u| <= 1``); the LQR is its unconstrained law
``u~ = u*(r) - K (x - x*(r))`` (``K`` of ``control.dare``), clipped by the env like any action.
They need the state observation ``[x, r]``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.model.plant import Plant, pendulum

__all__ = ["mpc_expert", "lqr_controller", "BASELINES"]

Controller = Callable[[NDArray[np.floating]], NDArray[np.float64]]


def _split(obs: NDArray[np.floating], n_x: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    o = np.asarray(obs, dtype=np.float64)
    if o.ndim != 1 or o.shape[0] <= n_x:
        raise ValueError(f"baseline controllers need the state observation [x, r], got shape {o.shape}")
    return o[:n_x], o[n_x:]


def mpc_expert(plant: Plant | None = None, horizon: int = 20) -> Controller:
    """The tracking MPC as a controller of the env's state observation ``[x, r]``.

    Raises
    ------
    agents.mpc.MPCSolveError
        When a solve fails (at call time).
    """
    from agents.mpc import TrackingMPC

    mpc = TrackingMPC(plant or pendulum(), horizon=horizon)
    n_x = mpc.plant.n_x

    def act(obs: NDArray[np.floating]) -> NDArray[np.float64]:
        x, r = _split(obs, n_x)
        return mpc.solve(x, r)

    return act


def lqr_controller(plant: Plant | None = None) -> Controller:
    """``u~ = u*(r) - K (x - x*(r))``: the MPC's law where its input bound is inactive."""
    from agents.mpc import TrackingMPC

    mpc = TrackingMPC(plant or pendulum(), horizon=1)
    K, M, M_u, n_x = mpc.K, mpc.M, mpc.M_u, mpc.plant.n_x

    def act(obs: NDArray[np.floating]) -> NDArray[np.float64]:
        x, r = _split(obs, n_x)
        return M_u @ r - K @ (x - M @ r)

    return act


#: names accepted by ``nntrack evaluate`` for the baselines
BASELINES: dict[str, Callable[[], Controller]] = {"mpc": mpc_expert, "lqr": lqr_controller}
