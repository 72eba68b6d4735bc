"""Gymnasium environments of the tracking loop; importing this module registers the ids.

- ``gym_nntrack/PendulumTracking-v0``: the paper's pendulum, state feedback (``obs = [x, r]``);
- ``gym_nntrack/PendulumTrackingError-v0``: output-error feedback (``obs = r - y``).

Both truncate after 500 steps and have a native ``vector_entry_point``
(``gym.make_vec(id, num_envs=1024, vectorization_mode="vector_entry_point")``).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from gym_nntrack.envs.task import TrackingTask
from gym_nntrack.envs.tracking import LinearTrackingEnv
from gym_nntrack.envs.vector import LinearTrackingVectorEnv

__all__ = ["LinearTrackingEnv", "LinearTrackingVectorEnv", "TrackingTask", "ENV_IDS"]

#: Registered ids and their observation modes.
ENV_IDS = {
    "gym_nntrack/PendulumTracking-v0": "state",
    "gym_nntrack/PendulumTrackingError-v0": "output_error",
}

for _env_id, _mode in ENV_IDS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="gym_nntrack.envs.tracking:LinearTrackingEnv",
            vector_entry_point="gym_nntrack.envs.vector:LinearTrackingVectorEnv",
            max_episode_steps=500,
            kwargs={"observation": _mode},
        )
