"""Asymmetric (privileged-critic) SAC and TD3 policies: the actor is ``kappa(x, r)``.

The policies train on :class:`gym_nntrack.envs.privileged.PrivilegedObservation`'s
observation ``[w0, xi]`` (``w0 = [x, r]`` or ``r - y``, the controller input). Their
**actor** reads only the first ``actor_obs_dim`` entries (:class:`ActorObservation`, a
slicing features extractor without parameters), so it is the paper's controller
``u~ = kappa(w0)`` (Pauli et al. 2021, section 2.1) and exports to the same network
(:func:`agents.export.export_policy`); the **critics** ``Q(x, r, xi, a)`` see the full
Markov state of the loop (paper eq. G_tilde), as in the asymmetric actor-critic of Pinto et
al. (2018). Why: ``benchmarks/results_rl.md`` (critics without ``xi`` plateau far below the
target).

SB3 builds the actor with ``SACPolicy.make_actor`` / ``TD3Policy.make_actor`` and a new
features extractor per network (``share_features_extractor=False``, the default of both);
here ``make_actor`` passes the slicing extractor and ``make_critic`` keeps SB3's
``FlattenExtractor``. :meth:`PrivilegedSACPolicy.predict` also takes actor-only observations
(``w0``, as the plain env gives them), so a trained model runs on the plain v1 env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import Actor as SACActor
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import Actor as TD3Actor
from stable_baselines3.td3.policies import TD3Policy

__all__ = ["ActorObservation", "PrivilegedSACPolicy", "PrivilegedTD3Policy", "PRIVILEGED_POLICIES"]


class ActorObservation(BaseFeaturesExtractor):
    """Features = the first ``n_obs`` entries of a flat observation (no parameters).

    Parameters
    ----------
    observation_space : gymnasium.spaces.Box
        The full (privileged) observation space, 1-D.
    n_obs : int
        Entries the actor sees, ``1 <= n_obs <= dim``.
    """

    def __init__(self, observation_space: spaces.Box, n_obs: int) -> None:
        dim = int(np.prod(observation_space.shape))
        if len(observation_space.shape) != 1 or not 1 <= n_obs <= dim:
            raise ValueError(f"actor_obs_dim must be in [1, {dim}] of a 1-D observation, got {n_obs}")
        super().__init__(observation_space, n_obs)
        self.n_obs = n_obs

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """``observations[..., :n_obs]``."""
        return observations[..., : self.n_obs]


class _Privileged:
    """The shared part: the actor's extractor, its observation space, actor-only ``predict``."""

    actor_obs_dim: int
    observation_space: spaces.Box
    _update_features_extractor: Any

    def _actor_kwargs(self, net_kwargs: dict[str, Any], features_extractor: Any) -> dict[str, Any]:
        if features_extractor is None:
            features_extractor = ActorObservation(self.observation_space, self.actor_obs_dim)
        return self._update_features_extractor(net_kwargs, features_extractor)

    @property
    def actor_observation_space(self) -> spaces.Box:
        """The Box of the actor's input (the first ``actor_obs_dim`` entries)."""
        n = self.actor_obs_dim
        space = self.observation_space
        return spaces.Box(space.low[:n], space.high[:n], dtype=space.dtype)  # type: ignore[arg-type]

    def _full(self, observation: Any) -> Any:
        """An actor-only observation padded with zeros to the full size (the actor ignores them)."""
        obs = np.asarray(observation)
        full = int(self.observation_space.shape[0])
        if obs.ndim >= 1 and obs.shape[-1] == self.actor_obs_dim != full:
            pad = np.zeros((*obs.shape[:-1], full - self.actor_obs_dim), dtype=obs.dtype)
            return np.concatenate([obs, pad], axis=-1)
        return observation


def _check(share_features_extractor: bool, actor_obs_dim: Any) -> int:
    if share_features_extractor:
        raise ValueError("a privileged-critic policy cannot share the actor's features extractor")
    if isinstance(actor_obs_dim, bool) or not isinstance(actor_obs_dim, int | np.integer):
        raise ValueError(f"actor_obs_dim must be an integer, got {actor_obs_dim!r}")
    return int(actor_obs_dim)


class PrivilegedSACPolicy(_Privileged, SACPolicy):
    """``SACPolicy`` whose actor sees the first ``actor_obs_dim`` observation entries only.

    Parameters
    ----------
    actor_obs_dim : int
        Size of the controller input ``w0`` (3 for ``[x, r]`` of the pendulum).
    *args, **kwargs
        As ``SACPolicy`` (``share_features_extractor`` must stay False).
    """

    def __init__(self, *args: Any, actor_obs_dim: int, **kwargs: Any) -> None:
        self.actor_obs_dim = _check(kwargs.get("share_features_extractor", False), actor_obs_dim)
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> SACActor:
        """SB3's actor over :class:`ActorObservation`."""
        return SACActor(**self._actor_kwargs(self.actor_kwargs, features_extractor)).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "actor_obs_dim": self.actor_obs_dim}

    def predict(self, observation: Any, *args: Any, **kwargs: Any) -> Any:
        """``SACPolicy.predict`` of a full or an actor-only (``w0``) observation."""
        return super().predict(self._full(observation), *args, **kwargs)


class PrivilegedTD3Policy(_Privileged, TD3Policy):
    """``TD3Policy`` whose actor (and target actor) sees the first ``actor_obs_dim`` entries only.

    Parameters
    ----------
    actor_obs_dim : int
        Size of the controller input ``w0``.
    *args, **kwargs
        As ``TD3Policy`` (``share_features_extractor`` must stay False).
    """

    def __init__(self, *args: Any, actor_obs_dim: int, **kwargs: Any) -> None:
        self.actor_obs_dim = _check(kwargs.get("share_features_extractor", False), actor_obs_dim)
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> TD3Actor:
        """SB3's actor over :class:`ActorObservation`."""
        return TD3Actor(**self._actor_kwargs(self.actor_kwargs, features_extractor)).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "actor_obs_dim": self.actor_obs_dim}

    def predict(self, observation: Any, *args: Any, **kwargs: Any) -> Any:
        """``TD3Policy.predict`` of a full or an actor-only (``w0``) observation."""
        return super().predict(self._full(observation), *args, **kwargs)


#: the privileged-critic policy class per algorithm
PRIVILEGED_POLICIES: dict[str, type] = {"sac": PrivilegedSACPolicy, "td3": PrivilegedTD3Policy}
