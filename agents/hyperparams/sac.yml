# SAC on the gym_nntrack RL task (rl-baselines3-zoo format).
#
# privileged_critic: true -- an asymmetric actor-critic (Pinto et al. 2018; agents/policies.py):
# the critics see [x, r, xi], the actor only [x, r], so the trained actor is still the paper's
# kappa(x, r) (what is exported and certified). Why: the task is Markov only in (x, xi, r);
# critics Q(x, r, a) cannot tell how much integrator wind-up is coming, and replayed targets
# depend on the xi distribution of older policies. Measured (benchmarks/results_rl.md): these
# same values without privileged critics gave 5-25 % converged at 50k steps over 4 seeds (20
# evaluation episodes; return 250-291 of ~500); with them 100 % at 5k and at 10k steps in 5 of
# 5 seeds (50 episodes; mean |offset| <= 2.1e-9, return 497.8-499.0, MPC 498.1).
#
# n_timesteps 1e4: chosen from the same 5-seed curves (so not an independent test): 100 % at
# 5k, 10k and 15k steps in every seed; at 20k one seed dropped to 94 % (offset 8.7e-4).
#
# Source of the other values: rl-baselines3-zoo's hyperparams/sac.yml, its Pendulum-v1 entry
# (learning_rate 1e-3, SB3's defaults otherwise: batch 256, tau 0.005, train_freq =
# gradient_steps = 1, ent_coef auto), with gamma 0.98 (as ppo.yml: a 1 s horizon),
# learning_starts 1000 and [64, 64] actor and critics. Tried before, without privileged
# critics and all worse: the zoo's pybullet settings with gSDE (log_std_init -3, tau 0.02,
# train_freq = gradient_steps = 8) with [256, 256] and [64, 64] critics; ent_coef 0.01 with
# lr 3e-4; ent_coef auto_0.1. Not tried with privileged critics: any other value (none needed).
gym_nntrack/PendulumTracking-v1: &tracking
  n_envs: 1
  n_timesteps: !!float 1e4
  policy: MlpPolicy
  privileged_critic: true
  learning_rate: !!float 1e-3
  batch_size: 256
  gamma: 0.98
  learning_starts: 1000
  policy_kwargs:
    net_arch: {pi: [64, 64], qf: [64, 64]}

gym_nntrack/PendulumTrackingError-v1:
  <<: *tracking
