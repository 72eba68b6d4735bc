"""``agents.vec_env.NativeVecEnv``: SB3 semantics over the native vector env, equal to DummyVecEnv."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

import gym_nntrack  # noqa: F401
from agents.vec_env import NativeVecEnv, make_native_vec_env

V1 = "gym_nntrack/PendulumTracking-v1"


def _pair(n: int, seed: int, **kwargs: object) -> tuple[NativeVecEnv, DummyVecEnv]:
    steps = kwargs.pop("max_episode_steps", None)
    extra = {} if steps is None else {"max_episode_steps": steps}
    native = make_native_vec_env(V1, n, seed=seed, env_kwargs={**kwargs, **extra}, info_keys="all")
    dummy = DummyVecEnv([lambda: gym.make(V1, **kwargs, **extra)] * n)
    dummy.seed(seed)
    return native, dummy


@pytest.mark.parametrize(
    "env_kwargs",
    [{"max_episode_steps": 40}, {"setpoint_change_prob": 0.05, "state_bound": 0.5, "max_episode_steps": 6}],
)
def test_step_by_step_equal_to_dummy_vec_env(env_kwargs: dict) -> None:
    """Random actions: terminations (tight bound) and truncations (short limit) in both."""
    native, dummy = _pair(5, seed=3, **env_kwargs)
    o1, o2 = native.reset(), dummy.reset()
    np.testing.assert_allclose(o1, o2, rtol=1e-6, atol=1e-7)
    rng = np.random.default_rng(0)
    ended = {"term": 0, "trunc": 0}
    for _ in range(300):
        a = rng.uniform(-1, 1, size=(5, 1)).astype(np.float32)
        native.step_async(a)
        dummy.step_async(a)
        o1, r1, d1, i1 = native.step_wait()
        o2, r2, d2, i2 = dummy.step_wait()
        np.testing.assert_allclose(o1, o2, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(r1, r2, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(d1, d2)
        for a_info, b_info in zip(i1, i2, strict=True):
            assert ("terminal_observation" in a_info) == ("terminal_observation" in b_info)
            if "terminal_observation" in b_info:
                np.testing.assert_allclose(
                    a_info["terminal_observation"], b_info["terminal_observation"], rtol=1e-6, atol=1e-6
                )
                assert a_info["TimeLimit.truncated"] == b_info["TimeLimit.truncated"]
                ended["trunc" if b_info["TimeLimit.truncated"] else "term"] += 1
            for key in ("x", "xi", "reference_requested", "reference_applied"):
                np.testing.assert_allclose(a_info[key], b_info[key], rtol=1e-6, atol=1e-6)
    assert ended["term"] > 0 and ended["trunc"] > 0  # both paths were exercised


def test_seeds_and_options_used_once() -> None:
    native, dummy = _pair(3, seed=7)
    np.testing.assert_allclose(native.reset(), dummy.reset(), rtol=1e-6)
    # a second reset without seed draws fresh starts in both, still equal
    np.testing.assert_allclose(native.reset(), dummy.reset(), rtol=1e-6)
    native.set_options({"x0": [0.01, 0.0], "reference": [0.1]})
    obs = native.reset()
    np.testing.assert_allclose(obs, np.tile([0.01, 0.0, 0.1], (3, 1)), atol=1e-7)
    assert not np.allclose(native.reset(), obs)  # the options applied once


def test_requires_same_step_autoreset() -> None:
    venv = gym.make_vec(V1, num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match="SAME_STEP"):
        NativeVecEnv(venv)


def test_attributes_and_methods_reach_the_vector_env() -> None:
    venv = make_native_vec_env(V1, 4, seed=0)
    venv.reset()
    assert venv.get_attr("num_envs") == [4, 4, 4, 4]
    obs = venv.env_method("set_requested_reference", [0.05])[0]
    np.testing.assert_allclose(obs[:, 2], 0.05, rtol=1e-6)
    with pytest.raises(ValueError, match="all envs"):
        venv.env_method("set_requested_reference", [0.05], indices=[0])
    assert venv.env_is_wrapped(gym.vector.VectorEnv) == [True] * 4


def test_native_same_step_equals_sync_vector_env() -> None:
    """The native env's SAME_STEP mode against Gymnasium's SyncVectorEnv(SAME_STEP)."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    kw = {"state_bound": 0.4, "max_episode_steps": 25}
    native = gym.make_vec(V1, 3, vectorization_mode="vector_entry_point", autoreset_mode="SameStep", **kw)
    sync = SyncVectorEnv([lambda: gym.make(V1, **kw)] * 3, autoreset_mode=AutoresetMode.SAME_STEP)
    np.testing.assert_allclose(native.reset(seed=1)[0], sync.reset(seed=1)[0], rtol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(120):
        a = rng.uniform(-1, 1, size=(3, 1))
        n_out, s_out = native.step(a), sync.step(a)
        for k in range(4):
            np.testing.assert_allclose(n_out[k], s_out[k], rtol=1e-6, atol=1e-6)
        n_info, s_info = n_out[4], s_out[4]
        np.testing.assert_array_equal(
            n_info.get("_final_obs", np.zeros(3, bool)), s_info.get("_final_obs", np.zeros(3, bool))
        )
        for i in np.flatnonzero(s_info.get("_final_obs", np.zeros(3, bool))):
            np.testing.assert_allclose(n_info["final_obs"][i], s_info["final_obs"][i], rtol=1e-6, atol=1e-6)


def test_ppo_trains_on_it() -> None:
    from stable_baselines3 import PPO

    venv = make_native_vec_env(V1, 4, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256
    ref = make_vec_env(V1, n_envs=4, seed=0)
    assert ref.observation_space == venv.observation_space


def test_vector_governor_over_the_adapter_equals_single_governed_envs() -> None:
    """SAME_STEP resets inside the vector governor: the adapter over
    ``VectorReferenceGovernorWrapper`` equals ``DummyVecEnv`` of single governed envs, step by
    step, with requests outside the certified range and episodes that end."""
    from gym_nntrack import ReferenceGovernorWrapper, VectorReferenceGovernorWrapper, certify, default_network

    net = default_network()
    cert = certify(net, theorem="reference-set", d=0.345)
    kw = {"reference_range": (-0.6, 0.6), "x0_range": 0.02, "max_episode_steps": 15}
    native = make_native_vec_env(
        V1, 4, seed=5, env_kwargs=kw, wrapper=lambda v: VectorReferenceGovernorWrapper(v, cert, network=net)
    )
    dummy = DummyVecEnv([lambda: ReferenceGovernorWrapper(gym.make(V1, **kw), cert, network=net)] * 4)
    dummy.seed(5)
    o1, o2 = native.reset(), dummy.reset()
    np.testing.assert_allclose(o1, o2, rtol=1e-6, atol=1e-7)
    ends = 0
    for _ in range(60):
        a = net.forward(o1.astype(np.float64)).astype(np.float32)
        native.step_async(a)
        dummy.step_async(a)
        o1, r1, d1, i1 = native.step_wait()
        o2, r2, d2, i2 = dummy.step_wait()
        np.testing.assert_allclose(o1, o2, rtol=1e-6, atol=1e-6)  # the governed r_hat is observed
        np.testing.assert_array_equal(d1, d2)
        np.testing.assert_allclose(r1, r2, rtol=1e-6, atol=1e-7)
        ends += int(d1.sum())
        res, base = native.venv.last_result, native.venv.unwrapped
        for i in np.flatnonzero(res.certified):  # what the governor certifies is inside the set
            assert cert.level(base.xt[i], base.reference_applied[i]) <= 1.0
    assert ends >= 8 and res.certified.any()
