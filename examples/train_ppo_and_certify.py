"""Train a policy (MPC imitation, then PPO fine-tuning), export it exactly and certify it.

The workflow of a user who brings their own controller:

1. behaviour cloning of the tracking MPC into an SB3 ``ActorCriticPolicy`` (2x5 tanh),
2. PPO on the RL task ``gym_nntrack/PendulumTracking-v1`` warm-started from it (``agents.rl``;
   ``nntrack train rl --algo ppo`` learns from scratch too, with the shipped hyperparameters),
3. exact export of the deterministic policy (mean + action clip) to a ``Network``,
4. Thm 1/2/3 certificates (sound sectors) and the reference governor around the policy.

    python examples/train_ppo_and_certify.py [PPO_STEPS] [OUT_DIR] [BC_EPOCHS]

Small budgets by default (about a minute on 2 cores); the figures it prints are measured
in the run. Needs the ``[rl]`` extra.
"""

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import gym_nntrack
from agents import imitation as im
from agents.export import export_policy
from agents.mpc import TrackingMPC
from agents.rl import TrainConfig, evaluate, train

ppo_steps = int(sys.argv[1]) if len(sys.argv) > 1 else 4096
out = Path(sys.argv[2] if len(sys.argv) > 2 else "out_ppo")
bc_epochs = int(sys.argv[3]) if len(sys.argv) > 3 else 100
out.mkdir(parents=True, exist_ok=True)
plant = gym_nntrack.pendulum()

# 1. imitation of the MPC (the paper's training procedure)
mpc = TrackingMPC(plant)
data = im.mpc_dataset(mpc, n_trajectories=40, steps=100, seed=0)
policy = im.make_policy(im.observation_space(plant, "state_reference"), im.action_space(plant), seed=0)
bc = im.behaviour_cloning(
    policy,
    data,
    epochs=bc_epochs,
    reference_l2=1e-3,
    reference_direction=im.reference_direction(plant, "state_reference"),
)
print(f"BC: MSE {bc.initial_loss:.4f} -> {bc.final_loss:.6f}")

# 2. PPO fine-tuning from the cloned policy
model = train(TrainConfig(algo="ppo", total_timesteps=ppo_steps, bc_policy=policy, seed=0))
model.save(out / "ppo_policy.zip")

# 3. exact export (what `nntrack export ppo_policy.zip -o net.npz` does)
net = export_policy(model.policy, mode="state_reference", plant=plant)
net.save(out / "ppo_network.npz")
obs = np.random.default_rng(0).uniform(-1, 1, size=(1000, 3)).astype(np.float32)
gap = np.max(np.abs(net.forward(obs) - model.predict(obs, deterministic=True)[0]))
print(f"export: max |network - model.predict| over 1000 observations = {gap:.2e}")
print(evaluate(net, n_episodes=20, seed=1))

# 4. certificates
for theorem in ("global", "local", "reference-set"):
    cert = gym_nntrack.certify(net, theorem=theorem, d=0.345)
    lo, hi = cert.reference_range
    print(f"{theorem:>14}: {cert.status:<14} reference range [{lo[0]:+.3f}, {hi[0]:+.3f}]  ({cert.reason})")
    if theorem == "reference-set" and cert.certified:
        cert.save(out / "ppo_certificate.json")
        env = gym_nntrack.ReferenceGovernorWrapper(
            gym.make("gym_nntrack/PendulumTracking-v0"), cert, network=net
        )
        obs, info = env.reset(seed=0, options={"x0": [0.0, 0.0], "reference": [-1.0]})
        for _ in range(500):
            obs, _, terminated, truncated, info = env.step(net.forward(obs))
            if terminated or truncated:
                break
        print(
            f"governed request r = -1: applied r = {info['reference_applied'][0]:+.4f}, "
            f"y = {info['y'][0]:+.4f}, level = {info['governor']['level']:.3f}"
        )
