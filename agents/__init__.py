"""Agents for gym_nntrack: MPC expert, imitation, RL, exact export, the default network.

Separate from :mod:`gym_nntrack` so that certifying weights never imports torch or
Stable-Baselines3. Modules (each imports torch/SB3 only inside the functions that need them):

- :mod:`agents.mpc` - reference-tracking MPC (cvxpy + Clarabel), the expert;
- :mod:`agents.imitation` - behaviour cloning and DAgger into an SB3 ``ActorCriticPolicy``;
- :mod:`agents.rl` - PPO / SAC / TD3 training and evaluation on the tracking env;
- :mod:`agents.export` - exact SB3 policy -> :class:`gym_nntrack.Network` export;
- :mod:`agents.default_network` - the seeded recipe of ``gym_nntrack/data/default_network.npz``;
- :mod:`agents.cli` - the ``nntrack train / export / evaluate`` subcommands.
"""
