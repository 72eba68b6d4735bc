"""RL on the tracking env: PPO and SAC run, checkpoint, warm start from BC, evaluate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents import imitation as im
from agents.export import export_policy
from agents.rl import EvalResult, evaluate, make_env, train
from gym_nntrack import pendulum


def test_ppo_runs_with_checkpoints(tmp_path: Path) -> None:
    # progress_bar=True as the CLI's default: needs tqdm and rich, which the [rl] extra installs
    model = train(
        "ppo", 1024, seed=0, checkpoint_dir=tmp_path, checkpoint_freq=512, progress_bar=True,
        algo_kwargs={"n_steps": 256, "batch_size": 128, "n_epochs": 2},
    )  # fmt: skip
    assert model.num_timesteps >= 1024
    assert len(list(tmp_path.glob("ppo_*_steps.zip"))) >= 2
    res = evaluate(model, n_episodes=2)
    assert isinstance(res, EvalResult) and np.isfinite(res.mean_tracking_error)


def test_sac_runs() -> None:
    model = train(
        "sac", 1500, seed=0, progress_bar=False, algo_kwargs={"learning_starts": 500, "batch_size": 64}
    )
    assert model.num_timesteps >= 1500
    net = export_policy(model.policy, "state_reference", pendulum())
    obs = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    np.testing.assert_allclose(net.forward(obs), model.predict(obs, deterministic=True)[0], atol=1e-6)


def test_bc_warm_start_carries_the_policy() -> None:
    env = make_env("state")
    pol = im.make_policy(env.observation_space, env.action_space, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, 3))
    data = im.Dataset(obs, -obs[:, :1] * 2.0, obs[:, :2], obs[:, 2:])
    im.behaviour_cloning(pol, data, epochs=5, progress=False)
    kw = {"n_steps": 64, "batch_size": 64, "learning_rate": 0.0}
    model = train("ppo", 64, seed=1, bc_policy=pol, progress_bar=False, algo_kwargs=kw)
    o = obs[:50].astype(np.float32)
    np.testing.assert_allclose(model.predict(o, deterministic=True)[0], pol.predict(o, deterministic=True)[0])
    with pytest.raises(ValueError, match="PPO"):
        train("sac", 10, bc_policy=pol, progress_bar=False)
    with pytest.raises(ValueError, match="algo"):
        train("dqn", 10, progress_bar=False)


def test_evaluate_default_like_network_converges() -> None:
    """A clipped LQR-like network tracks: evaluation reports convergence and ~zero offset."""
    from agents.mpc import TrackingMPC
    from gym_nntrack import Network

    K = TrackingMPC(pendulum()).K
    # kappa([x, r]) = -K (x - [r, 0]) + u*(r) would need M_u; the integrator supplies it
    W = np.hstack([-K, K[:, :1]])
    net = Network(
        [W], [np.zeros(1)], (), *__import__("gym_nntrack").input_maps(pendulum(), "state_reference")
    )
    net = net.with_output_clip(-1.0, 1.0)
    res = evaluate(net, n_episodes=4, env_kwargs={"x0_range": 0.05})
    assert res.converged_fraction == 1.0
    assert res.steady_state_offset < 1e-3


def test_governed_env_and_training() -> None:
    """The governor option: the default network, certified by Thm 3, runs inside the wrapper."""
    from gym_nntrack import certify
    from gym_nntrack.network import default_network

    net = default_network()
    cert = certify(net, theorem="reference-set", d=0.345, objective="range")
    assert cert.certified
    env = make_env("state", certificate=cert, network=net, env_kwargs={"reference_range": (-1.0, 1.0)})
    assert type(env).__name__ == "ReferenceGovernorWrapper"
    res = evaluate(net, n_episodes=2, env=env)
    assert np.isfinite(res.mean_tracking_error)
    model = train(
        "ppo", 128, certificate=cert, progress_bar=False, algo_kwargs={"n_steps": 64, "batch_size": 64}
    )
    assert model.num_timesteps >= 128
