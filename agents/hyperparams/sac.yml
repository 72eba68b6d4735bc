# SAC on the gym_nntrack RL task (rl-baselines3-zoo format).
#
# Source of the values: rl-baselines3-zoo's hyperparams/sac.yml, its Pendulum-v1 entry
# (learning_rate 1e-3, SB3's defaults otherwise: batch 256, tau 0.005, train_freq =
# gradient_steps = 1, ent_coef auto), with gamma 0.98 (as ppo.yml: a 1 s horizon),
# learning_starts 1000 and [64, 64] actor and critics.
#
# NOT TUNED TO THE TARGET. Measured on the v1 task (seed 0, 20 evaluation episodes,
# benchmarks/results_rl.md): no configuration tried reached converged episodes within 50k
# steps. This one came closest (10 % converged at 40k steps, return 266 of ~500). Tried and
# worse: the zoo's pybullet settings with gSDE (log_std_init -3, tau 0.02, train_freq =
# gradient_steps = 8) with [256, 256] and [64, 64] critics; ent_coef 0.01 with lr 3e-4;
# ent_coef auto_0.1. PPO (ppo.yml) is the algorithm that learns this task from scratch.
gym_nntrack/PendulumTracking-v1: &tracking
  n_envs: 1
  n_timesteps: !!float 5e4
  policy: MlpPolicy
  learning_rate: !!float 1e-3
  batch_size: 256
  gamma: 0.98
  learning_starts: 1000
  policy_kwargs:
    net_arch: {pi: [64, 64], qf: [64, 64]}

gym_nntrack/PendulumTrackingError-v1:
  <<: *tracking
