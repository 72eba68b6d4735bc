"""Tests of gym_nntrack.envs.tracking.LinearTrackingEnv and the registered ids."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from _tracking_helpers import independent_matrices, lqr_integral_gains, mimo_plant, strict_warnings
from hypothesis import given, settings
from hypothesis import strategies as st

import gym_nntrack
from gym_nntrack import LinearTrackingEnv, Plant, TrackingLoop, input_maps, pendulum
from gym_nntrack.envs import ENV_IDS
from gym_nntrack.model.loop import SingularSteadyStateError

IDS = list(ENV_IDS)


def _rollout_check(env: LinearTrackingEnv, rng: np.random.Generator, steps: int) -> None:
    """Step with random (partly out-of-box) actions and compare with the paper's loop."""
    At, Bt, Br = independent_matrices(env.plant, env.k_xi)
    assert (
        np.array_equal(At, env.loop.At)
        and np.array_equal(Bt, env.loop.Bt)
        and np.array_equal(Br, env.loop.Br)
    )
    C, a_max = env.plant.C, env.a_max
    for k in range(steps):
        xt, r = env.xt, env.reference_applied
        a = rng.uniform(-1.5 * a_max, 1.5 * a_max).astype(np.float32)
        if k % 7 == 3:  # a governor-like wrapper sets the applied reference
            r = rng.uniform(-0.3, 0.3, env.plant.n_r)
            env.set_applied_reference(r)
        a_c = np.clip(a.astype(np.float64), -a_max, a_max)
        obs, reward, terminated, truncated, info = env.step(a)
        expected = xt @ At.T + a_c @ Bt.T + r @ Br.T  # the paper's xt+ = At xt + Bt u~ + Br r
        assert np.array_equal(env.xt, expected)
        assert np.array_equal(env.xt, env.loop.step(xt, a_c, r))
        x_new = expected[: env.plant.n_x]
        if env.observation_mode == "state":
            assert np.array_equal(obs, np.concatenate([x_new, r]).astype(np.float32))
        else:
            assert np.allclose(obs, r - C @ x_new, rtol=1e-6, atol=1e-7)
        assert np.allclose(obs, (env.Hx @ x_new + env.Hr @ r).astype(np.float32), rtol=1e-6, atol=1e-7)
        x, r_req = xt[: env.plant.n_x], info["reference_requested"]
        cost = (
            np.sum((r_req - C @ x) ** 2)
            + 0.1 * np.sum((x - env.loop.M @ r_req) ** 2)
            + 0.001 * np.sum(a_c**2)
        )
        assert reward == pytest.approx(-cost, rel=1e-12, abs=1e-15)
        assert np.allclose(info["u"], env.k_xi @ xt[env.plant.n_x :] + a_c, rtol=1e-12, atol=1e-15)
        assert np.allclose(info["tracking_error"], r_req - C @ x_new, rtol=1e-12, atol=1e-15)
        assert np.allclose(info["applied_tracking_error"], r - C @ x_new, rtol=1e-12, atol=1e-15)
        assert np.array_equal(info["x"], x_new) and np.array_equal(info["reference_applied"], r)
        assert not truncated
        if terminated:
            assert np.max(np.abs(x_new)) > env.task.state_bound
            env.reset()


@pytest.mark.parametrize("observation", ["state", "output_error"])
@pytest.mark.parametrize("k_xi", [1.0, 0.7])
def test_dynamics_equal_paper_loop_exactly(observation: str, k_xi: float) -> None:
    env = LinearTrackingEnv(observation=observation, k_xi=k_xi, state_bound=3.0)
    env.reset(seed=3)
    _rollout_check(env, np.random.default_rng(0), 300)


def test_mimo_dynamics_equal_paper_loop_exactly() -> None:
    K = np.array([[0.8, 0.1], [-0.2, 0.9]])
    for observation in ("state", "output_error"):
        env = LinearTrackingEnv(plant=mimo_plant(), k_xi=K, observation=observation, a_max=[1.0, 0.5])
        obs, info = env.reset(seed=1)
        assert env.observation_space.shape == ((5,) if observation == "state" else (2,))
        assert env.action_space.shape == (2,)
        assert obs.shape == env.observation_space.shape and info["reference_requested"].shape == (2,)
        _rollout_check(env, np.random.default_rng(1), 200)


@settings(max_examples=60, deadline=None)
@given(a=st.floats(-1e6, 1e6, allow_nan=False, width=32), r=st.floats(-1.0, 1.0))
def test_clipped_step_matches_loop(a: float, r: float) -> None:
    env = LinearTrackingEnv()
    env.reset(seed=0, options={"reference": r})
    xt = env.xt
    action = np.array([a], dtype=np.float32)
    env.step(action)
    expected = env.loop.step(xt, np.clip(action.astype(np.float64), -1.0, 1.0), np.array([r]))
    assert np.array_equal(env.xt, expected)


@settings(max_examples=60, deadline=None)
@given(
    r=st.one_of(
        st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e-310, -3.0]),
        st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
    )
)
def test_applied_reference_term_is_the_matrix_products(r: float) -> None:
    """The step's ``Br r`` term (one reference: products added to 0.0) equals ``r @ Br.T``
    (one product each, rounded once on any CPU), so the next state is ``loop.step``'s. A zero
    term is ``+0.0`` (IEEE: ``0.0 + (-0.0) = +0.0``); the matrix product's sign of a zero is
    the BLAS build's choice, so it is not compared."""
    env = LinearTrackingEnv()
    env.reset(seed=1)
    xt = env.xt
    env.set_applied_reference(np.array([r]))
    term = np.array([r]) @ env.loop.Br.T
    assert np.array_equal(env._rBr, term)
    assert not np.signbit(env._rBr[env._rBr == 0.0]).any()
    env.step(np.zeros(1, dtype=np.float32))
    assert np.array_equal(env.xt, env.loop.step(xt, np.zeros(1), np.array([r])))


@pytest.mark.parametrize(
    "plant, r_values",
    [(pendulum(), [-0.2, 0.0, 0.15, 0.6]), (mimo_plant(), [[0.3, -0.2], [-0.5, 0.1], [0.0, 0.0]])],
)
def test_lqr_with_integrator_tracks_without_offset(plant: Plant, r_values: list) -> None:
    """u = -K_x x - K_i xi from control.dlqr: with k_xi = -K_i the policy is u~ = -K_x x."""
    K_x, K_i = lqr_integral_gains(plant)
    env = LinearTrackingEnv(plant=plant, k_xi=-K_i, a_max=1e3, state_bound=1e3)
    for r in r_values:
        obs, info = env.reset(seed=5, options={"reference": r})
        for _ in range(1500):
            obs, _, terminated, _, info = env.step(
                (-K_x @ obs[: plant.n_x].astype(np.float64)).astype(np.float32)
            )
            assert not terminated
        # float32 observations limit the achievable accuracy to ~1e-7 relative
        assert np.max(np.abs(info["tracking_error"])) < 1e-5
        assert np.allclose(info["y"], r, atol=1e-5)
        assert np.allclose(info["x"], env.loop.M @ np.atleast_1d(r), atol=1e-4)


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    with strict_warnings():
        check_env(gym.make(env_id).unwrapped)
        check_env(gym.make(env_id, render_mode="rgb_array").unwrapped, skip_render_check=False)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id: str) -> None:
    env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with strict_warnings():
        env_checker.check_env(gym.make(env_id).unwrapped, warn=True)


def test_check_env_mimo_and_saturated() -> None:
    from gymnasium.utils.env_checker import check_env

    with strict_warnings():
        check_env(LinearTrackingEnv(plant=mimo_plant(), observation="output_error"), skip_render_check=True)
        check_env(LinearTrackingEnv(u_max=2.0, setpoint_change_prob=0.05), skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_registration(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps == 500
    assert env.unwrapped.observation_mode == ENV_IDS[env_id]
    Hx, Hr = input_maps(pendulum(), "state_reference" if ENV_IDS[env_id] == "state" else "output_error")
    assert np.array_equal(env.unwrapped.Hx, Hx) and np.array_equal(env.unwrapped.Hr, Hr)
    assert isinstance(env.unwrapped.loop, TrackingLoop) and env.unwrapped.plant == pendulum()
    obs, _ = env.reset(seed=0)
    n = 0
    truncated = terminated = False
    while not (truncated or terminated):
        obs, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
        n += 1
    assert n <= 500 and (truncated == (n == 500))
    assert gym_nntrack.LinearTrackingEnv is LinearTrackingEnv


def test_deterministic_given_seed_and_reset_options() -> None:
    def run(seed: int) -> list:
        env = LinearTrackingEnv(setpoint_change_prob=0.2)
        out = [env.reset(seed=seed)[0]]
        for _ in range(300):  # > one setpoint chunk of 128 draws
            out.append(env.step(np.array([0.2], np.float32))[0])
        return out

    a, b, c = run(4), run(4), run(5)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    env = LinearTrackingEnv(xi0=0.3)
    obs, info = env.reset(seed=0, options={"x0": [0.1, -0.2], "reference": 0.05})
    assert np.array_equal(info["x"], [0.1, -0.2]) and np.array_equal(info["xi"], [0.3])
    assert np.array_equal(info["u"], [0.0]) and info["input_saturated"] is False
    assert np.array_equal(obs, np.array([0.1, -0.2, 0.05], np.float32))
    obs, info = env.reset(options={"xi0": [-1.0]})
    assert np.array_equal(info["xi"], [-1.0])
    assert -0.5 <= info["x"].min() and info["x"].max() <= 0.5
    assert -0.2 <= info["reference_requested"][0] <= 0.2


def test_start_distribution_covers_the_training_box() -> None:
    env = LinearTrackingEnv(x0_range=[0.5, 0.25], reference_range=(0.1, 0.3))
    x0 = []
    r0 = []
    for s in range(400):
        _, info = env.reset(seed=s)
        x0.append(info["x"])
        r0.append(info["reference_requested"][0])
    x0 = np.array(x0)
    assert np.all(np.abs(x0) <= [0.5, 0.25]) and np.all(np.abs(x0).max(axis=0) > [0.45, 0.22])
    assert min(r0) >= 0.1 and max(r0) <= 0.3 and max(r0) - min(r0) > 0.15


def test_requested_and_applied_reference() -> None:
    env = LinearTrackingEnv()
    obs, info = env.reset(seed=0, options={"reference": 0.1})
    assert np.array_equal(env.reference_applied, env.reference_requested)
    obs = env.set_applied_reference([0.05])
    assert obs[-1] == np.float32(0.05) and env.reference_requested[0] == 0.1
    xt = env.xt
    obs, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert np.array_equal(env.xt, env.loop.step(xt, np.zeros(1), np.array([0.05])))
    assert info["reference_applied"][0] == 0.05 and info["reference_requested"][0] == 0.1
    assert info["tracking_error"][0] == pytest.approx(0.1 - info["y"][0])
    with pytest.raises(ValueError, match="read-only"):
        info["x"][0] = 1.0  # info views cannot corrupt the env's state
    obs = env.set_requested_reference(-0.1)
    assert env.reference_applied[0] == -0.1 and obs[-1] == np.float32(-0.1)
    # output-error observation is r_applied - y
    env = LinearTrackingEnv(observation="output_error")
    env.reset(seed=0, options={"x0": [0.02, 0.0], "reference": 0.1})
    assert env.set_applied_reference(0.2)[0] == np.float32(0.2 - 0.02)


def test_setpoint_changes_are_piecewise_constant_and_in_range() -> None:
    env = LinearTrackingEnv(setpoint_change_prob=0.1, reference_range=(-0.3, 0.3))
    env.reset(seed=2)
    refs = []
    for k in range(400):
        if k == 10:
            env.set_applied_reference([0.9])
        _, _, terminated, _, info = env.step(np.zeros(1, np.float32))
        refs.append(info["reference_requested"][0])
        if terminated:
            env.reset()
    refs = np.array(refs)
    changes = np.count_nonzero(np.diff(refs))
    assert 15 < changes < 70  # about 40 expected for p = 0.1 over 400 steps
    assert np.all(np.abs(refs) <= 0.3)
    env = LinearTrackingEnv()
    env.reset(seed=0)
    r0 = env.reference_requested
    for _ in range(50):
        env.step(np.zeros(1, np.float32))
    assert np.array_equal(env.reference_requested, r0)  # default: constant per episode


def test_input_saturation_is_reported() -> None:
    env = LinearTrackingEnv(u_max=0.5)
    assert env.u_max is not None and env.u_max[0] == 0.5
    env.reset(seed=0, options={"x0": [0.0, 0.0], "xi0": [0.4], "reference": 0.0})
    xt = env.xt
    _, _, _, _, info = env.step(np.array([0.3], np.float32))  # u = 0.4 + 0.3 > 0.5
    assert info["input_saturated"] is True and info["u"][0] == 0.5
    A, B, C = env.plant.A, env.plant.B, env.plant.C
    assert np.allclose(env.xt[:2], A @ xt[:2] + B[:, 0] * 0.5, rtol=1e-12, atol=1e-15)
    assert np.allclose(env.xt[2:], xt[2:] + 0.0 - C @ xt[:2])
    _, _, _, _, info = env.step(np.array([-0.1], np.float32))
    assert info["input_saturated"] is False
    assert LinearTrackingEnv().task.spec_summary()["input_saturation"] is False


def test_termination_bound_and_penalty() -> None:
    env = LinearTrackingEnv(state_bound=0.6, termination_penalty=5.0)
    env.reset(seed=0, options={"x0": [0.55, 0.5], "reference": 0.0})
    for _ in range(100):
        _, reward, terminated, _, info = env.step(np.ones(1, np.float32))
        if terminated:
            break
    assert terminated and np.max(np.abs(info["x"])) > 0.6
    assert reward < -5.0
    env = LinearTrackingEnv(state_bound=np.inf)  # only a non-finite state terminates
    with np.errstate(over="ignore", invalid="ignore"):
        env.reset(seed=0, options={"x0": [1e308, 1e308]})
        steps, terminated = 0, False
        while not terminated and steps < 200:
            _, _, terminated, _, info = env.step(np.zeros(1, np.float32))
            assert terminated == (not np.all(np.isfinite(env.xt)))
            steps += 1
    assert terminated and steps > 1


def test_pickle_round_trip_mid_episode() -> None:
    env = gym.make("gym_nntrack/PendulumTracking-v0", setpoint_change_prob=0.3)
    env.reset(seed=11)
    for _ in range(20):
        env.step(np.array([0.1], np.float32))
    clone = pickle.loads(pickle.dumps(env))
    for k in range(200):
        a = np.array([np.sin(k)], np.float32)
        out1, out2 = env.step(a), clone.step(a)
        assert np.array_equal(out1[0], out2[0]) and out1[1:4] == out2[1:4]
        if out1[2] or out1[3]:
            assert np.array_equal(env.reset()[0], clone.reset()[0])


def test_render_rgb_array() -> None:
    env = LinearTrackingEnv(render_mode="rgb_array")
    env.reset(seed=0, options={"x0": [0.3, 0.0], "reference": -0.2})
    frame = env.render()
    assert frame is not None and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    env.set_applied_reference([0.2])
    assert not np.array_equal(frame, env.render())  # the applied-reference line moved
    clone = pickle.loads(pickle.dumps(env))
    assert clone.render().shape == frame.shape
    env.close()
    with pytest.warns(UserWarning, match="render_mode"):
        assert LinearTrackingEnv().render() is None
    mimo = LinearTrackingEnv(plant=mimo_plant(), render_mode="rgb_array")
    mimo.reset(seed=0)
    assert mimo.render().shape[1] == 2 * frame.shape[1]
    with pytest.raises(ValueError, match="render_mode"):
        LinearTrackingEnv(render_mode="human")


@pytest.mark.parametrize(
    "action, match",
    [
        (np.array([np.nan], np.float32), "NaN or inf"),
        (np.array([np.inf]), "NaN or inf"),
        (np.array([0.1, 0.2], np.float32), r"shape \(1,\)"),
        (np.array([[0.1]], np.float32), r"shape \(1,\)"),
        (0.5, r"shape \(1,\)"),
        ("a", "numeric"),
    ],
)
def test_bad_action_raises_and_leaves_state(action: object, match: str) -> None:
    env = LinearTrackingEnv()
    env.reset(seed=0)
    env.step(np.array([0.2], np.float32))
    xt, r = env.xt, env.reference_applied
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert np.array_equal(env.xt, xt) and np.array_equal(env.reference_applied, r)
    env.step(np.array([0.25], np.float32))
    assert np.array_equal(env.xt, env.loop.step(xt, np.array([0.25]), r))


def test_step_before_reset() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        LinearTrackingEnv().step(np.zeros(1, np.float32))


@pytest.mark.parametrize(
    "options, match",
    [
        ({"reference": [0.1, 0.2]}, r"reference.*shape \(1,\)"),
        ({"reference": np.nan}, "NaN"),
        ({"x0": [0.1]}, r"x0.*shape \(2,\)"),
        ({"xi0": [[0.0]]}, r"xi0.*shape"),
        ({"x_init": 1.0}, "unknown reset option"),
    ],
)
def test_bad_reset_options(options: dict, match: str) -> None:
    env = LinearTrackingEnv()
    env.reset(seed=0)
    xt, r = env.xt, env.reference_requested
    with pytest.raises(ValueError, match=match):
        env.reset(options=options)
    assert np.array_equal(env.xt, xt) and np.array_equal(env.reference_requested, r)


def test_bad_applied_reference() -> None:
    env = LinearTrackingEnv()
    env.reset(seed=0)
    r = env.reference_applied
    for bad in ([0.1, 0.2], [np.inf], [[0.1]]):
        with pytest.raises(ValueError, match="reference"):
            env.set_applied_reference(bad)
    assert np.array_equal(env.reference_applied, r)


def test_bad_construction() -> None:
    with pytest.raises(SingularSteadyStateError, match="singular"):
        LinearTrackingEnv(plant=pendulum(output="printed"))
    with pytest.raises(ValueError, match="n_u = n_r"):
        LinearTrackingEnv(plant=Plant(np.eye(2), np.ones((2, 2)), [[1.0, 0.0]]))
    for kwargs, match in [
        ({"observation": "pixels"}, "observation"),
        ({"a_max": 0.0}, "a_max"),
        ({"a_max": [1.0, 1.0]}, "a_max"),
        ({"u_max": -1.0}, "u_max"),
        ({"reference_range": (0.2, -0.2)}, "low <= high"),
        ({"reference_range": 0.2}, "pair"),
        ({"x0_range": np.nan}, "x0_range"),
        ({"setpoint_change_prob": 1.5}, "setpoint_change_prob"),
        ({"state_bound": 0.0}, "state_bound"),
        ({"q_y": -1.0}, "q_y"),
        ({"k_xi": 0.0}, "invertible"),
        ({"plant": "pendulum"}, "Plant"),
    ]:
        with pytest.raises(ValueError, match=match):
            LinearTrackingEnv(**kwargs)


# ---------------------------------------------------------------- v1: the RL task
V1_IDS = [i for i in IDS if i.endswith("-v1")]


@pytest.mark.parametrize("env_id", V1_IDS)
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), gain=st.floats(0.0, 8.0), noise=st.floats(0.0, 1.0))
def test_v1_ending_early_never_pays(env_id: str, seed: int, gain: float, noise: float) -> None:
    """On random trajectories (a random stabilising-or-not linear policy plus noise), every
    reward lies in (0, 1] minus nothing (no termination penalty), so the return of any prefix
    of an episode is at most the return of the whole episode: ending early never pays."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rewards, done = [], False
    while not done:
        e = obs[-1] - obs[0] if env.unwrapped.observation_mode == "state" else obs[0]
        a = np.clip(gain * e + noise * rng.normal(), -1, 1)
        obs, r, term, trunc, _ = env.step(np.array([a], dtype=np.float32))
        rewards.append(r)
        done = term or trunc
    rew = np.asarray(rewards)
    assert np.all(rew > 0) and np.all(rew <= 1)
    prefix = np.cumsum(rew)
    assert np.all(prefix <= prefix[-1])


def test_v0_reward_pays_for_falling() -> None:
    """Why v1 exists: under v0's reward every step costs, so every prefix of an episode
    returns at least as much as the whole episode (ending early is never worse)."""
    env = gym.make(IDS[0])
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    rewards, done = [], False
    while not done:
        _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
        rewards.append(r)
        done = term or trunc
    prefix = np.cumsum(rewards)
    assert np.all(np.asarray(rewards) <= 0) and np.all(prefix >= prefix[-1])


@pytest.mark.parametrize("env_id", V1_IDS)
def test_v1_observations_stay_in_the_bounded_space(env_id: str) -> None:
    """Random actions until termination: every observation, the terminal one included, lies in
    the observation space, whose x entries are bounded (state and integrator bounds)."""
    env = gym.make(env_id)
    space = env.observation_space
    if env.unwrapped.observation_mode == "state":
        assert np.all(np.isfinite(space.high[:2])) and np.all(np.isinf(space.high[2:]))
    rng = np.random.default_rng(0)
    for ep in range(30):
        obs, _ = env.reset(seed=ep)
        assert space.contains(obs)
        done = False
        while not done:
            obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
            assert space.contains(obs), obs
            done = term or trunc


def test_v1_integrator_bound_terminates() -> None:
    env = gym.make(V1_IDS[0])
    env.reset(seed=0, options={"x0": [0.0, 0.0], "xi0": [4.99], "reference": [0.0]})
    _, _, term, _, info = env.step(np.array([0.0], np.float32))
    assert not term
    env.reset(seed=0, options={"x0": [0.0, 0.0], "xi0": [4.99], "reference": [0.1]})
    _, _, term, _, info = env.step(np.array([0.0], np.float32))
    assert term and abs(info["xi"][0]) > 5.0


def test_v1_starts_around_the_steady_state() -> None:
    env = gym.make(V1_IDS[0])
    for s in range(50):
        _, info = env.reset(seed=s)
        r = info["reference_requested"]
        assert np.all(np.abs(info["x"] - env.unwrapped.loop.M @ r) <= 0.1)


def test_v1_kwargs_are_validated() -> None:
    for bad in ({"reward": "nope"}, {"reward_scale": 0.0}, {"integrator_bound": -1.0}, {"x0_center": "x"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            gym.make(V1_IDS[0], **bad)
