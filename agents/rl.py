"""Reinforcement learning on the tracking env with Stable-Baselines3 (PPO, SAC, TD3).

The agent's action is the NN part ``u~`` of the plant input ``u = k_xi xi + u~`` (the paper's
``kappa``), so any policy trained here can be exported (:mod:`agents.export`) and certified
with Thm 1-3. Options: a warm start from a behaviour-cloned policy (:mod:`agents.imitation`,
PPO/A2C only: same ``ActorCriticPolicy``), training inside the certified reference governor
(:class:`gym_nntrack.ReferenceGovernorWrapper`), checkpoints, and an evaluation of tracking
quality (:func:`evaluate`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

__all__ = ["ENV_IDS", "make_env", "train", "evaluate", "EvalResult", "policy_kwargs", "RL_ALGORITHMS"]

FloatArray = NDArray[np.float64]
Observation = Literal["state", "output_error"]

#: env id per observation mode
ENV_IDS: dict[str, str] = {
    "state": "gym_nntrack/PendulumTracking-v0",
    "output_error": "gym_nntrack/PendulumTrackingError-v0",
}
RL_ALGORITHMS = ("ppo", "sac", "td3")


def make_env(
    observation: Observation = "state",
    certificate: Any = None,
    network: Any = None,
    env_kwargs: dict[str, Any] | None = None,
) -> Any:
    """The tracking env (optionally inside the reference governor).

    Parameters
    ----------
    observation : {"state", "output_error"}
    certificate : gym_nntrack.Certificate, optional
        When given, the env is wrapped in :class:`gym_nntrack.ReferenceGovernorWrapper`.
    network : gym_nntrack.Network, optional
        Passed to the governor wrapper (hash check against the certificate).
    env_kwargs : dict, optional
        Keyword arguments of ``gym.make`` (e.g. ``reference_range``).

    Raises
    ------
    ValueError
        For an unknown observation mode.
    ImportError
        When a certificate is given but the governor is not available.
    """
    import gymnasium as gym

    import gym_nntrack  # noqa: F401 - registers the env ids

    if observation not in ENV_IDS:
        raise ValueError(f"observation must be one of {sorted(ENV_IDS)}, got {observation!r}")
    env = gym.make(ENV_IDS[observation], **(env_kwargs or {}))
    if certificate is not None:
        from gym_nntrack.governor import ReferenceGovernorWrapper

        env = ReferenceGovernorWrapper(env, certificate, network=network)
    return env


def policy_kwargs(algo: str, net_arch: Sequence[int] = (5, 5), activation: str = "tanh") -> dict[str, Any]:
    """SB3 ``policy_kwargs``: actor ``net_arch`` (the paper's [5, 5] tanh by default).

    PPO/A2C get ``pi = net_arch, vf = [64, 64]`` (as :func:`agents.imitation.make_policy`, so
    a cloned policy loads into PPO); SAC/TD3 get ``pi = net_arch, qf = [64, 64]``.
    """
    import torch.nn as nn

    acts = {"tanh": nn.Tanh, "relu": nn.ReLU}
    if activation not in acts:
        raise ValueError(f"activation must be one of {sorted(acts)}, got {activation!r}")
    critic = "vf" if algo in ("ppo", "a2c") else "qf"
    return {"net_arch": {"pi": list(net_arch), critic: [64, 64]}, "activation_fn": acts[activation]}


def train(
    algo: str = "ppo",
    total_timesteps: int = 100_000,
    observation: Observation = "state",
    seed: int = 0,
    n_envs: int = 1,
    net_arch: Sequence[int] = (5, 5),
    bc_policy: Any = None,
    certificate: Any = None,
    governor_network: Any = None,
    env_kwargs: dict[str, Any] | None = None,
    checkpoint_dir: str | os.PathLike[str] | None = None,
    checkpoint_freq: int = 10_000,
    progress_bar: bool = True,
    algo_kwargs: dict[str, Any] | None = None,
) -> Any:
    """Train an SB3 agent on the tracking env.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    total_timesteps : int
    observation : {"state", "output_error"}
    seed : int
    n_envs : int
        Parallel envs (``DummyVecEnv``).
    net_arch : actor hidden sizes (default the paper's [5, 5])
    bc_policy : ActorCriticPolicy, optional
        Warm start: its weights are loaded into PPO's policy (same ``net_arch`` needed).
    certificate, governor_network : optional
        Train inside the certified reference governor (see :func:`make_env`).
    env_kwargs : dict, optional
    checkpoint_dir : path, optional
        Save the model every ``checkpoint_freq`` steps (``CheckpointCallback``).
    progress_bar : bool
        SB3's tqdm/rich progress bar.
    algo_kwargs : dict, optional
        Extra keyword arguments of the SB3 algorithm.

    Returns
    -------
    The trained SB3 model.

    Raises
    ------
    ValueError
        For an unknown algorithm, a warm start for an off-policy algorithm or a BC policy
        whose architecture does not match.
    """
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    algo = algo.lower()
    if algo not in RL_ALGORITHMS:
        raise ValueError(f"algo must be one of {RL_ALGORITHMS}, got {algo!r}")
    if bc_policy is not None and algo != "ppo":
        raise ValueError("a BC warm start needs PPO (the cloned policy is an ActorCriticPolicy)")
    if total_timesteps < 1 or n_envs < 1:
        raise ValueError("total_timesteps and n_envs must be positive")

    def factory() -> Any:
        return Monitor(make_env(observation, certificate, governor_network, env_kwargs))

    venv = DummyVecEnv([factory] * n_envs)
    kwargs = dict(algo_kwargs or {})
    kwargs.setdefault("policy_kwargs", policy_kwargs(algo, net_arch))
    model = getattr(sb3, algo.upper())("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)
    if bc_policy is not None:
        try:
            model.policy.load_state_dict(bc_policy.state_dict())
        except RuntimeError as exc:
            raise ValueError(f"the BC policy does not match PPO's policy architecture: {exc}") from exc
    callbacks = []
    if checkpoint_dir is not None:
        freq = max(checkpoint_freq // n_envs, 1)
        ckpt = CheckpointCallback(save_freq=freq, save_path=os.fspath(checkpoint_dir), name_prefix=algo)
        callbacks.append(ckpt)
    model.learn(total_timesteps=total_timesteps, callback=callbacks or None, progress_bar=progress_bar)
    return model


@dataclass(frozen=True)
class EvalResult:
    """Tracking quality over evaluation episodes.

    Attributes
    ----------
    mean_tracking_error : mean over episodes and steps of ``|r_requested - y|``
    steady_state_offset : mean over converged episodes of ``|r_requested - y|`` in the last
        ``tail`` steps (NaN when none converged)
    converged_fraction : episodes not terminated whose last-``tail`` error stays below ``tol``
    mean_return : mean episode return
    episodes : number of episodes
    """

    mean_tracking_error: float
    steady_state_offset: float
    converged_fraction: float
    mean_return: float
    episodes: int

    def __str__(self) -> str:
        return (
            f"{self.episodes} episodes: mean |r - y| = {self.mean_tracking_error:.4g}, "
            f"steady-state offset = {self.steady_state_offset:.3g}, "
            f"converged = {100 * self.converged_fraction:.1f} %, mean return = {self.mean_return:.4g}"
        )


def _action_fn(controller: Any) -> Callable[[NDArray[np.float32]], FloatArray]:
    from gym_nntrack.network import Network

    if isinstance(controller, Network):
        return lambda obs: controller.forward(np.asarray(obs, dtype=np.float64))
    if hasattr(controller, "predict"):
        return lambda obs: controller.predict(obs, deterministic=True)[0]
    if callable(controller):
        return controller
    raise TypeError("controller must be an SB3 model/policy, a Network or a callable obs -> action")


def evaluate(
    controller: Any,
    n_episodes: int = 20,
    observation: Observation = "state",
    seed: int = 0,
    tail: int = 50,
    tol: float = 1e-2,
    env: Any = None,
    env_kwargs: dict[str, Any] | None = None,
) -> EvalResult:
    """Run deterministic episodes and measure tracking.

    Parameters
    ----------
    controller : SB3 model or policy (``predict(obs, deterministic=True)``), a
        :class:`gym_nntrack.Network` (its forward on the observation; include the action clip)
        or a callable ``obs -> action``
    n_episodes, seed : episodes ``reset(seed=seed + i)``
    tail, tol : converged means ``max |r - y| < tol`` over the last ``tail`` steps
    env : gymnasium.Env, optional (default :func:`make_env`)
    """
    act = _action_fn(controller)
    own = env is None
    env = make_env(observation, env_kwargs=env_kwargs) if own else env
    errs, offsets, conv, rets = [], [], [], []
    try:
        for i in range(n_episodes):
            obs, info = env.reset(seed=seed + i)
            ep_err: list[float] = []
            ret, terminated, truncated = 0.0, False, False
            while not (terminated or truncated):
                obs, rew, terminated, truncated, info = env.step(np.asarray(act(obs), dtype=np.float32))
                ret += float(rew)
                ep_err.append(float(np.max(np.abs(info["tracking_error"]))))
            e = np.asarray(ep_err)
            errs.append(float(np.mean(e)))
            rets.append(ret)
            ok = (not terminated) and e.size >= tail and float(np.max(e[-tail:])) < tol
            conv.append(ok)
            if ok:
                offsets.append(float(np.mean(e[-tail:])))
    finally:
        if own:
            env.close()
    return EvalResult(
        float(np.mean(errs)),
        float(np.mean(offsets)) if offsets else float("nan"),
        float(np.mean(conv)),
        float(np.mean(rets)),
        n_episodes,
    )
