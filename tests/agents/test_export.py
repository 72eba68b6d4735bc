"""Exact export of SB3 policies: ``Network.forward(obs) == model.predict(obs, deterministic=True)``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from agents.export import detect_algorithm, export_model, export_policy
from gym_nntrack import input_maps, pendulum

N_OBS = 4000


class BoxEnv(gym.Env):
    """Minimal env with the state-feedback observation shape ``[x, r]`` and a custom action box."""

    def __init__(self, low: float = -1.0, high: float = 1.0) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
        self.action_space = spaces.Box(low, high, shape=(1,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.np_random.normal(size=3).astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.np_random.normal(size=3).astype(np.float32), 0.0, False, False, {}


def _model(algo: str, low: float, high: float) -> Any:
    import stable_baselines3 as sb3

    from agents.rl import policy_kwargs

    kw = {"learning_starts": 10**9} if algo in ("sac", "td3") else {}
    model = getattr(sb3, algo.upper())(
        "MlpPolicy", BoxEnv(low, high), seed=0, device="cpu", policy_kwargs=policy_kwargs(algo), **kw
    )
    # random weights of a realistic scale, so that clip / squash are exercised
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in model.policy.named_parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * (0.8 if "weight" in name else 0.1))
    return model


def _vecnormalize(clip: float) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    vn = VecNormalize(DummyVecEnv([BoxEnv]), norm_obs=True, norm_reward=False, clip_obs=clip)
    rng = np.random.default_rng(2)
    vn.obs_rms.mean = rng.normal(size=3)
    vn.obs_rms.var = rng.uniform(0.1, 3.0, size=3)
    return vn


def _observations() -> np.ndarray:
    rng = np.random.default_rng(0)
    return (rng.normal(size=(N_OBS, 3)) * 2.0).astype(np.float32)


@pytest.mark.parametrize("algo", ["ppo", "a2c", "sac", "td3"])
@pytest.mark.parametrize("normalize", [None, 1.5, np.inf])
def test_export_equals_predict(algo: str, normalize: float | None) -> None:
    low, high = (-1.0, 1.0) if algo != "sac" else (-0.5, 2.0)  # asymmetric box: the rescale
    model = _model(algo, low, high)
    obs = _observations()
    vn = None if normalize is None else _vecnormalize(normalize)
    net = export_policy(model.policy, "state_reference", pendulum(), vecnormalize=vn)
    pin = obs if vn is None else vn.normalize_obs(obs)
    expected = model.predict(pin, deterministic=True)[0]
    got = net.forward(obs)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=1e-6, rtol=0)
    # the export is not trivially constant, and the action box is both reached and respected
    assert np.ptp(got) > 0.5
    assert np.all(got >= low - 1e-12) and np.all(got <= high + 1e-12)
    if algo in ("ppo", "a2c"):
        assert net.activations[-1].spec.startswith("hardtanh")  # the env/SB3 clip is a layer
        assert np.mean(np.isclose(got, high) | np.isclose(got, low)) > 0.05
    if normalize is not None and np.isfinite(normalize):
        assert net.activations[0].spec == f"hardtanh({-normalize!r},{normalize!r})"
        assert np.any(np.abs(vn.normalize_obs(obs)) >= normalize)  # the obs clip is active
    Hx, Hr = input_maps(pendulum(), "state_reference")
    np.testing.assert_array_equal(net.Hx, Hx)
    np.testing.assert_array_equal(net.Hr, Hr)


def test_saved_model_roundtrip(tmp_path: Any) -> None:
    for algo in ("ppo", "a2c", "sac", "td3"):
        model = _model(algo, -1.0, 1.0)
        path = tmp_path / f"{algo}.zip"
        model.save(path)
        assert detect_algorithm(path) == algo
        vn = _vecnormalize(3.0)
        vpath = tmp_path / f"{algo}_vn.pkl"
        vn.save(vpath)
        net = export_model(path, vecnormalize=vpath)
        obs = _observations()[:500]
        np.testing.assert_allclose(
            net.forward(obs), model.predict(vn.normalize_obs(obs), deterministic=True)[0], atol=1e-6, rtol=0
        )


def test_export_errors(tmp_path: Any) -> None:
    model = _model("ppo", -1.0, 1.0)
    with pytest.raises(ValueError, match="network inputs"):
        export_policy(model.policy, "output_error", pendulum())
    bad = tmp_path / "x.zip"
    bad.write_text("not a zip")
    with pytest.raises(ValueError, match="not an SB3 model"):
        detect_algorithm(bad)
    with pytest.raises(FileNotFoundError):
        detect_algorithm(tmp_path / "missing.zip")


class PrivilegedBoxEnv(BoxEnv):
    """:class:`BoxEnv` with one privileged entry (a stand-in for ``xi``) after ``[x, r]``."""

    def __init__(self, low: float = -1.0, high: float = 1.0) -> None:
        super().__init__(low, high)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.np_random.normal(size=4).astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.np_random.normal(size=4).astype(np.float32), 0.0, False, False, {}


def _privileged_model(algo: str, low: float, high: float) -> Any:
    import stable_baselines3 as sb3

    from agents.policies import PRIVILEGED_POLICIES
    from agents.rl import policy_kwargs

    model = getattr(sb3, algo.upper())(
        PRIVILEGED_POLICIES[algo],
        PrivilegedBoxEnv(low, high),
        seed=0,
        device="cpu",
        learning_starts=10**9,
        policy_kwargs={**policy_kwargs(algo), "actor_obs_dim": 3},
    )
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in model.policy.named_parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * (0.8 if "weight" in name else 0.1))
    return model


@pytest.mark.parametrize("algo", ["sac", "td3"])
@pytest.mark.parametrize("normalize", [None, 1.5])
def test_privileged_export_is_the_actor(algo: str, normalize: float | None, tmp_path: Any) -> None:
    """A privileged-critic model exports to a 3-input network equal to ``model.actor`` on
    random ``(x, r)`` (any value of the privileged entry), also from the saved file."""
    low, high = (-0.5, 2.0) if algo == "sac" else (-1.0, 1.0)
    model = _privileged_model(algo, low, high)
    obs = _observations()
    vn = None
    if normalize is not None:
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        vn = VecNormalize(
            DummyVecEnv([PrivilegedBoxEnv]), norm_obs=True, norm_reward=False, clip_obs=normalize
        )
        rng = np.random.default_rng(2)
        vn.obs_rms.mean, vn.obs_rms.var = rng.normal(size=4), rng.uniform(0.1, 3.0, size=4)
    net = export_policy(model.policy, "state_reference", pendulum(), vecnormalize=vn)
    assert net.n_in == 3
    xi = np.random.default_rng(3).normal(size=(N_OBS, 1)).astype(np.float32) * 5
    full = np.concatenate([obs, xi], axis=1)
    pin = full if vn is None else vn.normalize_obs(full)
    with torch.no_grad():
        actor = model.policy.actor(torch.as_tensor(pin), deterministic=True) if algo == "sac" else None
        if actor is None:
            actor = model.policy.actor(torch.as_tensor(pin))
    expected = model.policy.unscale_action(actor.numpy())
    got = net.forward(obs)
    np.testing.assert_allclose(got, expected, atol=1e-6, rtol=0)
    assert np.ptp(got) > 0.5
    if vn is None:
        path = tmp_path / f"{algo}.zip"
        model.save(path)
        assert detect_algorithm(path) == algo
        for trust in (False, True):
            assert export_model(path, trust=trust) == net
