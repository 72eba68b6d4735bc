"""Privileged observations: the tracking env's observation with the rest of its Markov state.

The controller the paper certifies is ``kappa(x, r)`` (Pauli et al. 2021, section 2.1): it
does not observe the integrator ``xi``, yet the loop ``xt+ = At xt + Bt u~ + Br r`` (paper
eq. G_tilde, ``xt = [x; xi]``) is Markov only in ``(x, xi, r)``. An off-policy critic
``Q(x, r, a)`` on the controller's observation therefore cannot tell how much integrator
wind-up is coming: its bootstrapped target depends on the ``xi`` distribution of whichever
older policy filled the replay buffer. Measured (``benchmarks/results_rl.md``): SAC with the
shipped settings converged in 0 of 20 evaluation episodes on ``[x, r]`` and in 20 of 20 with
``xi`` appended.

An asymmetric ("privileged-critic") actor-critic (Pinto et al. 2018, *Asymmetric Actor Critic
for Image-Based Robot Learning*) gives the critics the full state and the actor only the
controller's input. :class:`PrivilegedObservation` (single env) and
:class:`PrivilegedVectorObservation` (the native vector env) append the missing state to the
observation; the actor must read the first ``n_obs`` entries only
(``agents.policies``), so the trained actor is still a ``kappa(x, r)`` (or ``kappa(r - y)``).

The appended entries, after the env's observation ``w0`` (``n_obs`` entries):

| observation      | privileged observation  | size                  |
|------------------|-------------------------|-----------------------|
| ``"state"``      | ``[x, r, xi]``          | ``n_x + 2 n_r``       |
| ``"output_error"`` | ``[r - y, x, xi]``    | ``n_r + n_x + n_r``   |

(``r - y`` and ``x`` give ``r = (r - y) + C x``.) The values are the env's own ``info["x"]``
and ``info["xi"]`` of the observed state, so the terminal observation carries the terminal
``xi`` as well. The reward uses the *requested* reference; without a reference governor it is
the applied one in the observation, with one it is not appended (the governor's ``r_hat`` is
then part of the state too, see ``gym_nntrack.governor``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from gym_nntrack.envs.task import TrackingTask

__all__ = ["PrivilegedObservation", "PrivilegedVectorObservation", "privileged_space"]

Obs = NDArray[np.float32]


def _outward(bound: NDArray[np.float64]) -> NDArray[np.float32]:
    """A float32 bound no smaller than ``bound`` (rounded outwards)."""
    b32 = bound.astype(np.float32)
    return np.nextafter(b32, np.float32(np.inf), dtype=np.float32)


def _xi_reach(task: TrackingTask) -> NDArray[np.float64]:
    """Bound on ``|xi_i|`` one step after a state with ``|x| <= state_bound``, ``|xi| <=
    integrator_bound`` and a reference in ``reference_range``: ``xi+ = xi + r - C x``, so
    ``b_xi + max|r| + |C| b_x`` (inf when a bound is off)."""
    r_max = np.maximum(np.abs(task.reference_low), np.abs(task.reference_high))
    b_x = np.full(task.n_x, task.state_bound)
    with np.errstate(invalid="ignore"):
        reach = task.integrator_bound + r_max + np.abs(task.plant.C) @ b_x
    return np.where(np.isfinite(reach), reach * (1 + 1e-12), np.inf)


def privileged_space(task: TrackingTask) -> spaces.Box:
    """The float32 Box of the privileged observation of ``task``.

    The env's observation keeps its own bounds (``TrackingTask.observation_space``); ``x``
    is bounded by ``TrackingTask.state_reach()`` and ``xi`` by the one-step reach of
    ``integrator_bound`` (both finite only when ``state_bound`` and ``integrator_bound`` are,
    as in v1). A reference requested outside ``reference_range`` can leave the ``xi`` bound.
    """
    base = task.observation_space()
    parts_high = [base.high.astype(np.float32)]
    finite = np.isfinite(task.state_bound * task.integrator_bound)
    if task.observation_mode == "output_error":
        x_hi = task.state_reach() if finite else np.full(task.n_x, np.inf)
        parts_high.append(_outward(x_hi))
    parts_high.append(_outward(_xi_reach(task)) if finite else np.full(task.n_r, np.inf, np.float32))
    high = np.concatenate(parts_high).astype(np.float32)
    return spaces.Box(low=-high, high=high, dtype=np.float32)


def _extras(task: TrackingTask, info: dict[str, Any]) -> list[Any]:
    """The entries appended to the observation, from the env's info (``x``, ``xi``)."""
    if task.observation_mode == "output_error":
        return [info["x"], info["xi"]]
    return [info["xi"]]


def _task_of(env: Any) -> TrackingTask:
    task = getattr(env.unwrapped, "task", None)
    if not isinstance(task, TrackingTask):
        raise TypeError(f"privileged observations need a gym_nntrack tracking env, got {env.unwrapped!r}")
    return task


class PrivilegedObservation(gym.Wrapper[Obs, Any, Obs, Any], gym.utils.RecordConstructorArgs):
    """Append the integrator ``xi`` (and, for ``"output_error"``, ``x``) to the observation.

    Follows ``gymnasium.ObservationWrapper``'s conventions (a new ``observation_space``; the
    observations of ``reset`` and ``step`` transformed, everything else passed through) but
    reads the appended state from ``info``, which ``ObservationWrapper.observation`` does not
    receive. ``n_obs`` is the size of the wrapped env's observation: the actor's input.

    Parameters
    ----------
    env : gymnasium.Env
        A ``gym_nntrack`` tracking env (possibly wrapped), whose info has ``x`` and ``xi``.

    Raises
    ------
    TypeError
        When ``env`` is not a tracking env.
    """

    def __init__(self, env: gym.Env[Obs, Any]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self.task = _task_of(env)
        self.n_obs = int(np.prod(env.observation_space.shape))
        self.observation_space = privileged_space(self.task)

    def observation(self, obs: Obs, info: dict[str, Any]) -> Obs:
        """``[obs, (x,) xi]`` as float32."""
        return np.concatenate([obs, *_extras(self.task, info)]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Obs, Any]:
        """Reset the env; the privileged observation of its start."""
        obs, info = self.env.reset(seed=seed, options=options)
        return self.observation(obs, info), info

    def step(self, action: Any) -> tuple[Obs, Any, bool, bool, dict[str, Any]]:
        """Step the env; the privileged observation of the new state."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.observation(obs, info), reward, terminated, truncated, info


class PrivilegedVectorObservation(gym.vector.VectorWrapper):
    """:class:`PrivilegedObservation` for :class:`gym_nntrack.LinearTrackingVectorEnv` (batched).

    With ``autoreset_mode=SAME_STEP`` the ended sub-envs' ``info["final_obs"]`` are augmented
    from ``info["final_info"]`` too, so a terminal observation carries the terminal ``xi``.
    """

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        super().__init__(env)
        self.task = _task_of(env)
        self.n_obs = int(np.prod(env.single_observation_space.shape))
        self.single_observation_space = privileged_space(self.task)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)

    def _augment(self, obs: Obs, info: dict[str, Any]) -> Obs:
        return np.concatenate([obs, *_extras(self.task, info)], axis=-1).astype(np.float32)

    def reset(self, **kwargs: Any) -> tuple[Obs, dict[str, Any]]:
        """Reset all sub-envs; batched privileged observations."""
        obs, info = self.env.reset(**kwargs)
        return self._augment(obs, info), info

    def step(self, actions: Any) -> tuple[Obs, Any, Any, Any, dict[str, Any]]:
        """Step all sub-envs; batched privileged observations (and final observations)."""
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        if "final_obs" in info:
            final = info["final_obs"].copy()
            fin_info = info["final_info"]
            full = np.stack([np.zeros(self.n_obs, np.float32) if o is None else o for o in final])
            aug = self._augment(full, fin_info)
            for i in np.flatnonzero(info["_final_obs"]).tolist():
                final[i] = aug[i]
            info = {**info, "final_obs": final}
        return self._augment(obs, info), rewards, terminated, truncated, info
