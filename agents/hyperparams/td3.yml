# TD3 on the gym_nntrack RL task (rl-baselines3-zoo format).
#
# Source of the values: rl-baselines3-zoo's hyperparams/td3.yml, its Pendulum-v0 entry
# (Gaussian action noise std 0.1, learning_starts 1000, SB3's defaults otherwise: lr 1e-3,
# batch 256, train_freq = gradient_steps = 1). Changed for this task: gamma 0.98 (as the PPO
# and SAC files: a 1 s horizon), buffer 200000, a [64, 64] actor and [256, 256] critics.
# privileged_critic: true -- the asymmetric actor-critic of sac.yml (critics see [x, r, xi],
# the actor kappa(x, r)); without it these values gave 0 % converged after 30k steps (seed 0,
# 20 evaluation episodes, return 88 of ~500). With it (benchmarks/results_rl.md, 5 seeds, 50
# episodes): 2-44 % converged at 5k steps, 100 % at 10k in every seed (mean |offset| <= 9.1e-5,
# return 497.9-498.6, MPC 498.1). n_timesteps 1e4: the budget that was measured (machine time),
# not tuned; longer runs were not measured. No other value was changed or tried.
gym_nntrack/PendulumTracking-v1: &tracking
  n_envs: 1
  n_timesteps: !!float 1e4
  policy: MlpPolicy
  privileged_critic: true
  learning_rate: !!float 1e-3
  buffer_size: 200000
  batch_size: 256
  gamma: 0.98
  train_freq: 1
  gradient_steps: 1
  learning_starts: 1000
  noise_type: normal
  noise_std: 0.1
  policy_kwargs:
    net_arch: {pi: [64, 64], qf: [256, 256]}

gym_nntrack/PendulumTrackingError-v1:
  <<: *tracking
