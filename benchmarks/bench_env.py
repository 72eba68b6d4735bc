"""Benchmark of the tracking envs (issue 2, item 7); a plain script: ``python benchmarks/bench_env.py``.

Prints, measured in this run:

1. time per step of ``gym_nntrack/PendulumTracking-v0`` vs Gymnasium's ``Pendulum-v1``, both made
   by ``gym.make`` (same wrappers), stepped in the same loop with the same pre-drawn actions and
   reset when an episode ends; target ratio <= 1.0;
2. throughput of the native vector env (``vector_entry_point``) at 1, 64 and 1024 envs vs
   ``SyncVectorEnv`` of single envs; target >= 1e6 env-steps/s at 1024 envs.

Timings are the best of several interleaved repeats (the machine is shared).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import gym_nntrack  # noqa: F401  (registers the ids)

ID = "gym_nntrack/PendulumTracking-v0"


def time_single(env: gym.Env, actions: np.ndarray) -> float:
    """Seconds per step over ``actions`` (resetting when an episode ends; resets are included)."""
    env.reset(seed=0)
    step, reset = env.step, env.reset
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = step(a)
        if terminated or truncated:
            reset()
    return (time.perf_counter() - t0) / len(actions)


def time_vector(env: gym.vector.VectorEnv, steps: int) -> float:
    """Env-steps per second of ``steps`` batched steps (autoreset included)."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, (steps, *env.action_space.shape)).astype(np.float32)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return steps * env.num_envs / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="single-env steps per repeat")
    parser.add_argument("--repeats", type=int, default=7, help="interleaved repeats (best is kept)")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, (args.steps, 1)).astype(np.float32)
    ours, theirs = gym.make(ID), gym.make("Pendulum-v1")
    t_ours, t_theirs = [], []
    for _ in range(args.repeats):
        t_ours.append(time_single(ours, actions))
        t_theirs.append(time_single(theirs, actions))
    a, b = min(t_ours), min(t_theirs)
    print(
        "single env, gym.make (TimeLimit, OrderEnforcing, PassiveEnvChecker), random actions, resets included"
    )
    print(f"  {ID}: {a * 1e6:7.2f} us/step (episodes end by termination, ~40 steps)")
    print(f"  Pendulum-v1:                    {b * 1e6:7.2f} us/step (200-step episodes)")
    print(f"  ratio (target <= 1.0):          {a / b:7.3f}")
    # the same episode length for both: no termination (state_bound=inf), truncation at 200 steps
    same = gym.make(ID, state_bound=np.inf, max_episode_steps=200)
    t_same = [time_single(same, actions) for _ in range(args.repeats)]
    print(
        f"  equal 200-step episodes (state_bound=inf): {min(t_same) * 1e6:.2f} us/step,"
        f" ratio {min(t_same) / b:.3f}"
    )
    # the unwrapped envs, to separate the env's own cost from the wrappers'
    ua, ub = [], []
    for _ in range(args.repeats):
        ua.append(time_single(ours.unwrapped, actions))
        ub.append(time_single(theirs.unwrapped, actions))
    print(f"  unwrapped: {min(ua) * 1e6:.2f} vs {min(ub) * 1e6:.2f} us/step, ratio {min(ua) / min(ub):.3f}")

    print("vector env throughput (env-steps/s; random actions, autoreset included)")
    print(f"  {'num_envs':>8} {'native':>14} {'SyncVectorEnv':>14} {'speed-up':>9}")
    for n in (1, 64, 1024):
        native = gym.make_vec(ID, num_envs=n, vectorization_mode="vector_entry_point")
        sync = gym.make_vec(ID, num_envs=n, vectorization_mode="sync")
        steps_native = max(200, 400000 // n)
        steps_sync = max(20, 40000 // n)
        tn = max(time_vector(native, steps_native) for _ in range(3))
        ts = max(time_vector(sync, steps_sync) for _ in range(2))
        print(f"  {n:>8} {tn:>14,.0f} {ts:>14,.0f} {tn / ts:>8.1f}x")
        native.close()
        sync.close()
    print("target: >= 1,000,000 env-steps/s at 1024 envs")


if __name__ == "__main__":
    main()
