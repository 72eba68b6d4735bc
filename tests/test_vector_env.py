"""Tests of gym_nntrack.envs.vector.LinearTrackingVectorEnv (native batch) vs SyncVectorEnv."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from _tracking_helpers import mimo_plant
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from gym_nntrack import LinearTrackingEnv, LinearTrackingVectorEnv

ID = "gym_nntrack/PendulumTracking-v0"
INFO_TOL = {"rtol": 1e-12, "atol": 1e-13}


def _assert_infos_agree(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        if key.startswith("_") or a[key].dtype == np.bool_:
            assert np.array_equal(a[key], b[key]), key
        else:
            np.testing.assert_allclose(a[key], b[key], **INFO_TOL, err_msg=key)


def _singles_step(envs: list, done: np.ndarray, actions: np.ndarray) -> tuple:
    """Hand-written next-step autoreset over single envs (what SyncVectorEnv documents)."""
    out = []
    for env, d, a in zip(envs, done, actions, strict=True):
        if d:
            obs, info = env.reset()
            out.append((obs, 0.0, False, False, info))
        else:
            out.append(env.step(a))
    obs = np.array([o[0] for o in out])
    rew = np.array([o[1] for o in out])
    term = np.array([o[2] for o in out])
    trunc = np.array([o[3] for o in out])
    return obs, rew, term, trunc, [o[4] for o in out]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"observation": "state", "setpoint_change_prob": 0.05},
        {"observation": "output_error", "u_max": 1.2, "termination_penalty": 3.0},
        {"plant": mimo_plant(), "k_xi": [[0.8, 0.1], [-0.2, 0.9]], "setpoint_change_prob": 0.02},
    ],
)
def test_native_sync_and_single_envs_agree_step_by_step(kwargs: dict) -> None:
    N, T, steps = 6, 40, 320  # > 2 setpoint chunks (128 draws) and many autoresets
    kw = {"state_bound": 1.2, **kwargs}
    native = gym.make_vec(ID, num_envs=N, vectorization_mode="vector_entry_point", max_episode_steps=T, **kw)
    sync = gym.make_vec(ID, num_envs=N, vectorization_mode="sync", max_episode_steps=T, **kw)
    singles = [gym.make(ID, max_episode_steps=T, **kw) for _ in range(N)]
    assert isinstance(native.unwrapped, LinearTrackingVectorEnv) and isinstance(sync, SyncVectorEnv)
    assert native.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP == sync.metadata["autoreset_mode"]
    o1, i1 = native.reset(seed=42)
    o2, i2 = sync.reset(seed=42)
    starts = [env.reset(seed=42 + i) for i, env in enumerate(singles)]
    assert np.array_equal(o1, o2) and np.array_equal(o1, np.array([s[0] for s in starts]))
    _assert_infos_agree(i1, i2)
    rng = np.random.default_rng(0)
    done = np.zeros(N, dtype=bool)
    n_resets = n_term = n_sat = 0
    loop = native.unwrapped.loop
    for _ in range(steps):
        a = rng.uniform(-1.5, 1.5, native.action_space.shape).astype(np.float32)
        xt, r_app = native.unwrapped.xt, native.unwrapped.reference_applied
        o1, r1, te1, tr1, i1 = native.step(a)
        o2, r2, te2, tr2, i2 = sync.step(a)
        o3, r3, te3, tr3, i3 = _singles_step(singles, done, a)
        active = ~done
        exact = active & ~i1["input_saturated"]  # exactly the paper's loop on the batch
        a_c = np.clip(a.astype(np.float64), -1.0, 1.0)
        assert np.array_equal(native.unwrapped.xt[exact], loop.step(xt, a_c, r_app)[exact])
        n_sat += int(i1["input_saturated"].sum())
        np.testing.assert_allclose(o1, o2, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(o1, o3, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(r1, r2, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(r1, r3, rtol=1e-12, atol=1e-13)
        assert np.array_equal(te1, te2) and np.array_equal(tr1, tr2)
        assert np.array_equal(te1, te3) and np.array_equal(tr1, tr3)
        _assert_infos_agree(i1, i2)
        for key in ("x", "reference_requested", "tracking_error", "u"):
            np.testing.assert_allclose(i1[key], np.array([info[key] for info in i3]), **INFO_TOL)
        n_resets += int(done.sum())
        n_term += int(te1.sum())
        done = te1 | tr1
    assert n_resets > 20 and n_term > 0  # autoreset was exercised by terminations and truncations
    assert (n_sat > 0) == ("u_max" in kw)


def test_make_vec_1024_and_shapes() -> None:
    env = gym.make_vec(ID, num_envs=1024, vectorization_mode="vector_entry_point")
    assert env.unwrapped.max_episode_steps == 500
    obs, info = env.reset(seed=0)
    assert obs.shape == (1024, 3) and obs.dtype == np.float32
    assert env.single_observation_space.shape == (3,) and env.action_space.shape == (1024, 1)
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert rew.shape == (1024,) and term.dtype == np.bool_ and trunc.shape == (1024,)
    for key in ("x", "xi", "y", "u", "reference_requested", "reference_applied", "tracking_error"):
        assert info[key].shape[0] == 1024 and info["_" + key].all()
    assert info["input_saturated"].dtype == np.bool_
    err = gym.make_vec(
        "gym_nntrack/PendulumTrackingError-v0", num_envs=8, vectorization_mode="vector_entry_point"
    )
    assert err.reset(seed=0)[0].shape == (8, 1)


def test_truncation_and_autoreset_values() -> None:
    env = LinearTrackingVectorEnv(num_envs=3, max_episode_steps=5, state_bound=1e6)
    obs0, _ = env.reset(seed=1)
    for _ in range(4):
        _, _, term, trunc, _ = env.step(np.zeros((3, 1)))
        assert not trunc.any()
    _, _, term, trunc, _ = env.step(np.zeros((3, 1)))
    assert trunc.all() and not term.any()
    obs, rew, term, trunc, info = env.step(np.full((3, 1), np.nan))  # actions of resetting envs are ignored
    assert np.array_equal(rew, np.zeros(3)) and not term.any() and not trunc.any()
    assert np.array_equal(info["u"], np.zeros((3, 1)))
    single = LinearTrackingEnv(state_bound=1e6)
    single.reset(seed=1)
    assert np.array_equal(obs[0], single.reset()[0])  # the sub-env's generator continues


def test_non_finite_state_terminates_and_resets() -> None:
    env = LinearTrackingVectorEnv(num_envs=2, state_bound=np.inf)
    with np.errstate(over="ignore"):
        env.reset(seed=0, options={"x0": [[1e308, 1e308], [0.0, 0.0]]})
    for _ in range(200):
        with np.errstate(over="ignore", invalid="ignore"):  # the float32 cast of the observation
            _, _, term, _, info = env.step(np.zeros((2, 1)))
        if term.any():
            break
    assert np.array_equal(term, [True, False])
    assert not np.isfinite(np.concatenate([info["x"][0], info["xi"][0]])).all()  # xi overflows first
    obs, rew, term, _, _ = env.step(np.zeros((2, 1)))  # autoreset of sub-env 0
    assert np.isfinite(obs).all() and rew[0] == 0.0 and not term.any()


def test_set_applied_reference_batch() -> None:
    env = LinearTrackingVectorEnv(num_envs=4)
    env.reset(seed=0)
    r = np.array([[0.1], [0.2], [-0.1], [0.0]])
    obs = env.set_applied_reference(r)
    assert np.array_equal(obs[:, 2], r[:, 0].astype(np.float32))
    assert np.array_equal(env.reference_applied, r) and not np.array_equal(env.reference_requested, r)
    xt = env.xt
    env.step(np.zeros((4, 1)))
    assert np.array_equal(env.xt, env.loop.step(xt, np.zeros((4, 1)), r))
    env.set_applied_reference([0.05])  # (n_r,) broadcasts
    assert np.all(env.reference_applied == 0.05)
    env.set_requested_reference(r)
    assert np.array_equal(env.reference_applied, r) and np.array_equal(env.reference_requested, r)
    for bad in (np.zeros((3, 1)), np.zeros((4, 2)), np.full((4, 1), np.nan)):
        with pytest.raises(ValueError, match="reference"):
            env.set_applied_reference(bad)
    assert np.array_equal(env.reference_applied, r)


def test_reset_options_broadcast_and_validation() -> None:
    env = LinearTrackingVectorEnv(num_envs=3)
    obs, info = env.reset(seed=0, options={"x0": [0.1, 0.0], "reference": [[0.1], [0.0], [-0.1]]})
    assert np.array_equal(info["x"], np.tile([0.1, 0.0], (3, 1)))
    assert np.array_equal(info["reference_requested"][:, 0], [0.1, 0.0, -0.1])
    xt = env.xt
    for options, match in [
        ({"reference": np.zeros((2, 1))}, "reference"),
        ({"x0": [np.nan, 0.0]}, "NaN"),
        ({"bogus": 1}, "unknown"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.reset(options=options)
    assert np.array_equal(env.xt, xt)


def test_bad_actions() -> None:
    env = LinearTrackingVectorEnv(num_envs=2)
    env.reset(seed=0)
    xt = env.xt
    for bad, match in [
        (np.zeros((2, 2)), "shape"),
        (np.zeros(2), "shape"),
        (np.array([[0.0], [np.inf]]), "NaN"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    assert np.array_equal(env.xt, xt)
    with pytest.raises(ValueError, match="num_envs"):
        LinearTrackingVectorEnv(num_envs=0)
    with pytest.raises(RuntimeError, match="reset"):
        LinearTrackingVectorEnv(num_envs=2).step(np.zeros((2, 1)))


def test_pickle_and_determinism() -> None:
    def make() -> LinearTrackingVectorEnv:
        return LinearTrackingVectorEnv(
            num_envs=4, setpoint_change_prob=0.1, max_episode_steps=30, state_bound=1.5
        )

    env = make()
    env.reset(seed=7)
    for _ in range(10):
        env.step(np.full((4, 1), 0.3))
    clone = pickle.loads(pickle.dumps(env))
    again = make()
    again.reset(seed=7)
    for _ in range(10):
        again.step(np.full((4, 1), 0.3))
    for k in range(200):
        a = np.full((4, 1), np.sin(k), dtype=np.float32)
        o1, r1, t1, u1, _ = env.step(a)
        o2, r2, t2, u2, _ = clone.step(a)
        o3, r3, *_ = again.step(a)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(t1, t2)
        assert np.array_equal(o1, o3) and np.array_equal(r1, r3)
