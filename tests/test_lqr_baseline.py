"""The README's LQR baseline, checked numerically in ``gym_nntrack/PendulumTracking-v0``.

``integral_lqr`` with ``Q = diag(10, 1, 1)``, ``R = 0.1``, from rest, default action clip:
``u~ = -Kx (x - M r)`` tracks with zero offset up to ``|r| = 0.15``; ``u~ = -Kx x`` saturates the
clip at the steady state and leaves the env's bound at ``r = 0.15``.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest

import gym_nntrack

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _baseline() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    plant = gym_nntrack.pendulum()
    Kx, k_xi = gym_nntrack.integral_lqr(plant, np.diag([10.0, 1.0, 1.0]), 0.1 * np.eye(1))
    return Kx, k_xi, gym_nntrack.TrackingLoop(plant, k_xi).M


def _run(policy: Policy, k_xi: np.ndarray, r0: float, steps: int = 500) -> tuple[bool, int, float]:
    env = gym.make("gym_nntrack/PendulumTracking-v0", k_xi=k_xi, max_episode_steps=steps)
    obs, info = env.reset(seed=0, options={"x0": [0.0, 0.0], "reference": [r0]})
    terminated, n = False, 0
    while n < steps and not terminated:
        x, r = obs[:2].astype(np.float64), obs[2:].astype(np.float64)
        obs, _, terminated, truncated, info = env.step(policy(x, r).astype(np.float32))
        n += 1
    env.close()
    return bool(terminated), n, abs(float(np.ravel(info["y"])[0]) - r0)


@pytest.mark.parametrize("r0", [-0.15, 0.05, 0.15])
def test_offset_free_baseline_tracks(r0: float) -> None:
    Kx, k_xi, M = _baseline()
    terminated, _, offset = _run(lambda x, r: -Kx @ (x - M @ r), k_xi, r0)
    assert not terminated and offset < 1e-6


def test_plain_state_feedback_saturates_at_r_015() -> None:
    Kx, k_xi, M = _baseline()
    assert abs((Kx @ M @ [0.15])[0]) > 1.0  # the steady-state action is beyond the clip
    terminated, steps, _ = _run(lambda x, r: -Kx @ x, k_xi, 0.15)
    assert terminated and steps == 47


def test_baseline_fails_from_r_02() -> None:
    """The README's limit: the clip in the transient (integrator wind-up) ends the run at 0.2."""
    Kx, k_xi, M = _baseline()
    terminated, _, _ = _run(lambda x, r: -Kx @ (x - M @ r), k_xi, 0.2)
    assert terminated
