# SAC on the gym_nntrack RL task (rl-baselines3-zoo format).
#
# Source of the values: rl-baselines3-zoo's hyperparams/sac.yml, its tuned pybullet entry
# (InvertedDoublePendulumBulletEnv-v0 and the other "pybullet-defaults": gSDE with
# log_std_init -3, gamma 0.98, tau 0.02, train_freq = gradient_steps = 8, lr 7.3e-4,
# batch 256). Changed for this task, by measurement: learning_starts 1000 (was 10000, a fifth
# of the 50k budget), a [64, 64] actor (the certifier's cost grows with the width; the zoo's
# [400, 300]) and [256, 256] critics. gSDE with a small initial std matters most: SB3's
# default SAC explores with std ~1 N m and the pendulum falls at once.
# Measured: benchmarks/bench_rl.py, benchmarks/results_rl.md.
gym_nntrack/PendulumTracking-v1: &tracking
  n_envs: 1
  n_timesteps: !!float 5e4
  policy: MlpPolicy
  learning_rate: !!float 7.3e-4
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.98
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  learning_starts: 1000
  use_sde: true
  policy_kwargs:
    net_arch: {pi: [64, 64], qf: [256, 256]}
    log_std_init: -3.0

gym_nntrack/PendulumTrackingError-v1:
  <<: *tracking
