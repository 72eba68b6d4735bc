"""Stable-Baselines3 on the native vector env: a ``VecEnv`` over a Gymnasium ``VectorEnv``.

SB3 trains on its own ``VecEnv`` interface (``reset() -> obs``, ``step -> (obs, rewards, dones,
infos)`` with same-step autoreset, ``infos[i]["terminal_observation"]`` and
``infos[i]["TimeLimit.truncated"]``), and rejects a Gymnasium ``VectorEnv``. :class:`NativeVecEnv`
adapts :class:`gym_nntrack.LinearTrackingVectorEnv` (``autoreset_mode=SAME_STEP``), or a
vector wrapper over it such as :class:`gym_nntrack.VectorReferenceGovernorWrapper`, so that
one numpy batch steps all envs instead of ``DummyVecEnv``'s Python loop. Step by step it
equals ``DummyVecEnv`` over the single envs (``tests/agents/test_vec_env.py``).

Example
-------
>>> from agents.vec_env import make_native_vec_env
>>> venv = make_native_vec_env("gym_nntrack/PendulumTracking-v1", n_envs=8, seed=0)
>>> obs = venv.reset()
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

__all__ = ["NativeVecEnv", "make_native_vec_env"]


def _same_step(venv: Any) -> bool:
    from gymnasium.vector import AutoresetMode

    return venv.metadata.get("autoreset_mode") == AutoresetMode.SAME_STEP


class NativeVecEnv(VecEnv):
    """SB3 ``VecEnv`` over a Gymnasium ``VectorEnv`` with same-step autoreset.

    Parameters
    ----------
    venv : gymnasium.vector.VectorEnv
        With ``metadata["autoreset_mode"] == AutoresetMode.SAME_STEP`` (``gym.make_vec(...,
        autoreset_mode="SameStep")`` for the native env; :func:`make_native_vec_env` does it).
    info_keys : iterable of str, optional
        Keys of the vector env's info copied into each env's info dict every step (default:
        none, the fast path; SB3 itself reads only ``terminal_observation``,
        ``TimeLimit.truncated`` and ``episode``). ``"all"`` copies every key, as
        ``DummyVecEnv`` would.

    Notes
    -----
    - ``reset()`` uses the seeds of :meth:`seed` (``seed + i`` for env ``i``, as ``DummyVecEnv``)
      and the options of :meth:`set_options`, each used once.
    - ``get_attr``, ``set_attr`` and ``env_method`` act on ``venv`` itself (the outermost
      wrapper, so a governor wrapper's own methods run); ``get_attr`` returns the (batched)
      value once per requested index.

    Raises
    ------
    ValueError
        When ``venv`` does not reset in the same step.
    """

    def __init__(self, venv: Any, info_keys: Iterable[str] | str | None = None) -> None:
        if not _same_step(venv):
            raise ValueError(
                "NativeVecEnv needs a vector env with autoreset_mode=SAME_STEP, got "
                f"{venv.metadata.get('autoreset_mode')!r} (gym.make_vec(..., autoreset_mode='SameStep'))"
            )
        self.venv = venv
        self.info_keys: tuple[str, ...] | str = "all" if info_keys == "all" else tuple(info_keys or ())
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: NDArray[Any] | None = None

    # --------------------------------------------------------------- stepping
    def reset(self) -> VecEnvObs:
        """Reset every env (seeds and options of :meth:`seed` / :meth:`set_options`, used once)."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._batched_options()
        obs, info = self.venv.reset(seed=seeds, options=options)
        self.reset_infos = self._split(info, self.info_keys)
        self._reset_seeds()
        self._reset_options()
        return obs

    def _batched_options(self) -> dict[str, Any] | None:
        """SB3's per-env option dicts as one Gymnasium option dict with batched values."""
        opts = self._options
        if not any(opts):
            return None
        keys = set(opts[0])
        if any(set(o) != keys for o in opts):
            raise ValueError("NativeVecEnv needs the same option keys for every env")
        return {k: np.stack([np.asarray(o[k], dtype=np.float64) for o in opts]) for k in keys}

    def step_async(self, actions: NDArray[Any]) -> None:
        """Store the actions of the next :meth:`step_wait`."""
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """Step the vector env; SB3's ``dones`` and per-env info dicts."""
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        infos = self._split(info, self.info_keys)
        if dones.any():  # as DummyVecEnv: the ending step's info, the reset's in reset_infos
            final_obs = info["final_obs"]
            final_infos = self._split(info["final_info"], self.info_keys)
            for i in np.flatnonzero(dones).tolist():
                self.reset_infos[i] = infos[i]
                infos[i] = final_infos[i]
                infos[i]["terminal_observation"] = final_obs[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    def _split(self, info: dict[str, Any], keys: tuple[str, ...] | str) -> list[dict[str, Any]]:
        """Per-env info dicts with the selected keys of a batched Gymnasium info."""
        n = self.num_envs
        out: list[dict[str, Any]] = [{} for _ in range(n)]
        wanted: Sequence[str] = (
            [k for k in info if not k.startswith("_") and k not in ("final_obs", "final_info")]
            if keys == "all"
            else keys
        )
        for k in wanted:
            values, mask = info[k], info.get("_" + k, np.ones(n, dtype=bool))
            for i in np.flatnonzero(mask).tolist():
                out[i][k] = values[i]
        return out

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()

    # ------------------------------------------------------------ attributes
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``getattr(venv, attr_name)`` once per index (the vector env's batched value)."""
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """``setattr(venv, attr_name, value)`` on the outermost vector env (all envs at once)."""
        if indices is not None and list(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError("NativeVecEnv sets attributes of all envs at once (indices=None)")
        setattr(self.venv, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call ``venv.method_name(*args, **kwargs)`` once (all envs); its result per index."""
        if indices is not None and list(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError("NativeVecEnv calls methods on all envs at once (indices=None)")
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in range(self.num_envs)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """Whether the vector env is (or wraps) ``wrapper_class``; one entry per index."""
        env, found = self.venv, False
        while env is not None and not found:
            found = isinstance(env, wrapper_class)
            env = getattr(env, "env", None)
        return [found for _ in self._get_indices(indices)]

    def render(self, mode: str | None = None) -> None:  # type: ignore[override]
        """The native vector env does not render (use a single env for frames)."""
        return None


def make_native_vec_env(
    env_id: str,
    n_envs: int,
    seed: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    wrapper: Any = None,
    info_keys: Iterable[str] | str | None = None,
) -> NativeVecEnv:
    """``gym.make_vec(env_id, n_envs, "vector_entry_point", autoreset_mode=SAME_STEP)`` as SB3 VecEnv.

    Parameters
    ----------
    env_id : a registered id with a native ``vector_entry_point`` (the ``gym_nntrack`` ids)
    n_envs : number of envs
    seed : seeds ``seed + i`` at the first reset (as ``make_vec_env``)
    env_kwargs : the env's keyword arguments
    wrapper : callable ``venv -> wrapped venv`` (e.g. a governor), optional
    info_keys : see :class:`NativeVecEnv`
    """
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode

    import gym_nntrack  # noqa: F401 - registers the ids

    venv = gym.make_vec(
        env_id,
        num_envs=n_envs,
        vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.SAME_STEP,
        **(env_kwargs or {}),
    )
    if wrapper is not None:
        venv = wrapper(venv)
    out = NativeVecEnv(venv, info_keys=info_keys)
    if seed is not None:
        out.seed(seed)
    return out
