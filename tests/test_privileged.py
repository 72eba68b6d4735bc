"""Privileged observations (the critics' input): env observation + the rest of the Markov state."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from hypothesis import given, settings
from hypothesis import strategies as st

import gym_nntrack  # noqa: F401 - registers the ids
from gym_nntrack.envs import PrivilegedObservation, PrivilegedVectorObservation

V1 = "gym_nntrack/PendulumTracking-v1"
V1_ERR = "gym_nntrack/PendulumTrackingError-v1"


def _expected(env_id: str, obs: np.ndarray, info: dict) -> np.ndarray:
    extra = [info["xi"]] if "Error" not in env_id else [info["x"], info["xi"]]
    return np.concatenate([obs, *extra]).astype(np.float32)


@pytest.mark.parametrize("env_id", [V1, V1_ERR, "gym_nntrack/PendulumTracking-v0"])
def test_check_env_passes(env_id: str) -> None:
    check_env(PrivilegedObservation(gym.make(env_id)), skip_render_check=True)


@pytest.mark.parametrize("env_id", [V1, V1_ERR])
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.0, 1.0))
def test_obs_is_env_obs_plus_state_and_in_space(env_id: str, seed: int, scale: float) -> None:
    """Same seed and actions: the wrapped observation is the plain one plus ``(x,) xi`` of the
    same state, and lies in the (bounded in x, xi) space, terminal observations included."""
    plain, priv = gym.make(env_id), PrivilegedObservation(gym.make(env_id))
    n = plain.observation_space.shape[0]
    assert priv.n_obs == n
    assert np.all(np.isfinite(priv.observation_space.high[n:]))
    rng = np.random.default_rng(seed)
    o, info = plain.reset(seed=seed)
    p, _ = priv.reset(seed=seed)
    np.testing.assert_array_equal(p, _expected(env_id, o, info))
    for _ in range(200):
        a = (scale * rng.uniform(-1, 1, 1)).astype(np.float32)
        o, r, term, trunc, info = plain.step(a)
        p, r2, term2, trunc2, _ = priv.step(a)
        np.testing.assert_array_equal(p, _expected(env_id, o, info))
        assert (r, term, trunc) == (r2, term2, trunc2)
        assert priv.observation_space.contains(p), p
        if term or trunc:
            break


def test_vector_wrapper_equals_single_wrappers() -> None:
    """The native vector env's privileged observations (and final observations of ended
    sub-envs, SAME_STEP autoreset) equal the single env's, step by step."""
    n = 3
    venv = PrivilegedVectorObservation(
        gym.make_vec(
            V1, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=AutoresetMode.SAME_STEP
        )
    )
    assert venv.single_observation_space == PrivilegedObservation(gym.make(V1)).observation_space
    singles = [PrivilegedObservation(gym.make(V1)) for _ in range(n)]
    obs, _ = venv.reset(seed=[10, 11, 12])
    exp = [s.reset(seed=10 + i)[0] for i, s in enumerate(singles)]
    np.testing.assert_allclose(obs, np.stack(exp), atol=1e-6)
    ended = 0
    for t in range(120):
        a = np.full((n, 1), 0.8 if t < 30 else -0.8, np.float32)  # pushes the pendulums over
        obs, _, term, trunc, info = venv.step(a)
        for i, s in enumerate(singles):
            o, _, te, tr, _ = s.step(a[i])
            assert te == term[i] and tr == trunc[i]
            if te or tr:
                ended += 1
                np.testing.assert_allclose(info["final_obs"][i], o, atol=1e-6)
                o, _ = s.reset()
            else:
                np.testing.assert_allclose(obs[i], o, atol=1e-6)
    assert ended > 0


def test_not_a_tracking_env_is_refused() -> None:
    with pytest.raises(TypeError, match="tracking env"):
        PrivilegedObservation(gym.make("CartPole-v1"))
