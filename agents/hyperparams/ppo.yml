# PPO on the gym_nntrack RL task (rl-baselines3-zoo format: env id -> SB3 PPO kwargs + zoo keys).
#
# Source of the values. SB3's defaults (n_steps 2048, lr 3e-4, gamma 0.99, log_std_init 0)
# learn nothing here in 100k steps: an update every 16k samples is too rare, and the initial
# exploration noise (std 1 N m, i.e. a push of 0.47 rad/s per step on the unstable pendulum)
# knocks the pendulum over before any return is seen. The values below are the measured fix,
# in the style of the zoo's Pendulum-v1 entry (short rollouts, lr 1e-3, 10 epochs, gae 0.95):
#   - n_steps 256 x 8 envs: an update every 2048 steps;
#   - log_std_init -1 (std 0.37): exploration that does not topple the pendulum;
#   - gamma 0.98 (a 1 s horizon at Ts = 0.02 s, the time the pendulum takes to fall).
# Measured (benchmarks/bench_rl.py, benchmarks/results_rl.md): 5 seeds from scratch.
gym_nntrack/PendulumTracking-v1: &tracking
  n_envs: 8
  n_timesteps: !!float 2e5
  policy: MlpPolicy
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 1e-3
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs:
    net_arch: {pi: [16, 16], vf: [64, 64]}
    activation_fn: tanh
    log_std_init: -1.0

gym_nntrack/PendulumTrackingError-v1:
  <<: *tracking
