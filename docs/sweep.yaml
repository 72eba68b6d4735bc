# A documented sweep file for `nntrack sweep docs/sweep.yaml` (or `python -m agents.sweep ...`).
# Every key is optional; an unknown key stops the command with one line naming it (exit code 2).
# The values shown are the defaults unless the comment says otherwise.

name: bc-seeds-arch          # experiment name: a directory under `storage`
storage: ~/nntrack_sweeps    # Tune's storage (default "sweeps"); a relative path is taken from this file's
                             # directory; s3://... works too. On a cluster it must be visible to every node

trial:                       # the base trial; `space` overrides keys of it per trial
  algo: bc                   # bc (imitation of the MPC) | ppo | sac | td3 (RL with Stable-Baselines3)
  seed: 0
  net_arch: [5, 5]           # actor hidden sizes
  activation: tanh           # tanh | relu
  observation: state         # state ([x, r]) | output_error (r - y): the v1 RL task of agents.rl.ENV_IDS
  torch_threads: 0           # 0 = the trial's CPUs (resources.cpus_per_trial)
  imitation:                 # bc, and the warm start of ppo with rl.bc_warm_start
    trajectories: 60         # closed-loop MPC trajectories of the data set
    steps: 100               # steps per trajectory
    horizon: 20              # MPC horizon
    epochs: 200
    batch_size: 256
    lr: 0.01
    hidden_l2: 0.001         # penalty on hidden-to-hidden weights (keeps Thm 2 feasible)
    reference_l2: 0.001      # penalty on W0 (Hx M + Hr) (widens the Thm 3 reference range)
    dagger_rounds: 1         # 1 = plain behaviour cloning
    r_range: [-0.5, 0.5]
    x0_range: [-0.5, 0.5]
  rl:                        # ppo | sac | td3 (agents.rl.train with the tuned agents/hyperparams/{algo}.yml)
    timesteps: 0             # 0 = the hyperparameter file's n_timesteps
    n_envs: 0                # 0 = the file's n_envs
    hyperparams_file: ""     # "" = the shipped file of the algorithm
    hyperparams: {}          # overrides of the file, e.g. {n_steps: 1024, learning_rate: 3.0e-4}
    env_kwargs: {}           # keyword arguments of the env
    bc_warm_start: false     # ppo only: start from a behaviour-cloned policy
  certify:
    theorems: [local, reference-set]   # Thm 2 at r = 0, Thm 3 at r_nom = 0
    d: 0.345
    optimize_d: false        # false | true | volume | range | union
    sectors: sound
    objective: trace         # trace | logdet | range (range: Thm 3 only; Thm 2 then uses trace)
    solver: auto
  evaluate:
    episodes: 20
    seed: 10000              # episode i is reset(seed=seed + i), the same for every trial
    governor: true           # also evaluate inside the reference governor (when Thm 3 is certified)
    env_kwargs: {}

space:                       # dotted trial keys -> a list, or one distribution (not the defaults: an example)
  seed: [0, 1, 2, 3]
  net_arch: [[5, 5], [8, 8]]
  imitation.reference_l2: [0.0, 0.001]
  # imitation.hidden_l2: {loguniform: [1.0e-4, 1.0e-2]}   # also uniform: [lo, hi], randint: [lo, hi], choice: [...]

search:
  mode: grid                 # grid: lists are grid_search (the product), distributions are drawn num_samples
                             # times per grid point; random: lists are choice, num_samples draws in all;
                             # optuna: as random, but Optuna's TPE draws them to optimise select.metric
                             # (trials failing select.require_certified count as pruned)
  num_samples: 1
  seed: 0                    # the random draws

resources:
  cpus_per_trial: 1          # CPUs reserved per trial (and its torch threads)
  max_concurrent_trials: 0   # 0 = as many as the CPUs allow
  num_cpus: 0                # CPUs of the local Ray started by the command (0 = the machine's)

stop:
  time_budget_s: 0           # wall-clock budget of the sweep; trials not finished by then: "not_run"; 0 = none
  max_failures: 0            # retries of a failing trial
  fail_fast: false           # true: stop at the first failed trial (default: report it and go on)

select:                      # the trial marked best (*) in the table
  metric: mean_return        # any metric column: mean_return, converged, thm3_range, thm2_volume, ...
  mode: max                  # max | min
  require_certified: true    # only trials whose requested certificates all hold
