"""Gymnasium environments of the tracking loop; importing this module registers the ids.

- ``gym_nntrack/PendulumTracking-v0``: the paper's pendulum, state feedback (``obs = [x, r]``);
- ``gym_nntrack/PendulumTrackingError-v0``: output-error feedback (``obs = r - y``);
- ``gym_nntrack/PendulumTracking-v1``, ``gym_nntrack/PendulumTrackingError-v1``: the same loop
  as an RL task (:data:`V1_KWARGS`): a reward in ``(0, 1]`` so that ending an episode early
  never pays, starts around the steady state of the requested reference from which the MPC
  expert converges in every measured episode, termination bounds on ``x`` and on the
  integrator ``xi`` (hence a bounded observation space). See ``LinearTrackingEnv``'s
  docstring, section Version History.

:class:`PrivilegedObservation` / :class:`PrivilegedVectorObservation` append the integrator
``xi`` to the observation (the input of privileged critics; the controller still sees only
its own observation).

All truncate after 500 steps and have a native ``vector_entry_point``
(``gym.make_vec(id, num_envs=1024, vectorization_mode="vector_entry_point")``).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from gym_nntrack.envs.privileged import PrivilegedObservation, PrivilegedVectorObservation
from gym_nntrack.envs.task import TrackingTask
from gym_nntrack.envs.tracking import LinearTrackingEnv
from gym_nntrack.envs.vector import LinearTrackingVectorEnv

__all__ = [
    "LinearTrackingEnv",
    "LinearTrackingVectorEnv",
    "TrackingTask",
    "ENV_IDS",
    "V1_KWARGS",
    "PrivilegedObservation",
    "PrivilegedVectorObservation",
]

#: The v1 task's keyword arguments (on top of the env's defaults); how each was chosen is in
#: ``LinearTrackingEnv``'s docstring (Version History) and ``benchmarks/results_rl.md``.
V1_KWARGS: dict[str, object] = {
    "reward": "exp_cost",
    "reward_scale": 0.1,
    "x0_center": "steady_state",
    "x0_range": 0.1,
    "state_bound": 3.0,
    "integrator_bound": 5.0,
}

#: Registered ids and their observation modes.
ENV_IDS = {
    "gym_nntrack/PendulumTracking-v0": "state",
    "gym_nntrack/PendulumTrackingError-v0": "output_error",
    "gym_nntrack/PendulumTracking-v1": "state",
    "gym_nntrack/PendulumTrackingError-v1": "output_error",
}

for _env_id, _mode in ENV_IDS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="gym_nntrack.envs.tracking:LinearTrackingEnv",
            vector_entry_point="gym_nntrack.envs.vector:LinearTrackingVectorEnv",
            max_episode_steps=500,
            kwargs={"observation": _mode, **(V1_KWARGS if _env_id.endswith("-v1") else {})},
        )
