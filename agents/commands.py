"""``nntrack train imitation | train rl``, ``nntrack export``, ``nntrack evaluate``: the parsers.

``gym_nntrack.cli`` finds :func:`register` through the entry-point group ``gym_nntrack.cli``
(``pyproject.toml``), so the core never imports ``agents``. The work is in :mod:`agents.cli`,
imported inside ``func`` so that torch and Stable-Baselines3 load only when one of these
subcommands runs.
"""

from __future__ import annotations

import argparse
from typing import Any


def _lazy(name: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        from agents import cli

        return int(getattr(cli, name)(args))

    return run


def _common(p: argparse.ArgumentParser, obs_default: str | None = "state") -> None:
    p.add_argument(
        "--observation",
        choices=("state", "output_error"),
        default=obs_default,
        help="env observation: state [x, r] or output_error r - y"
        + (" (default: state)" if obs_default else " (default: inferred)"),
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


_TRUST_HELP = (
    "allow running code stored in the model file (SB3's cloudpickle, the VecNormalize pickle); "
    "without it the policy is rebuilt from the file's JSON and weights only and nothing from the "
    "file is executed. Use only for files you trust (custom policies need it)"
)


def _certificate_args(p: argparse.ArgumentParser) -> None:
    """The certificate asked for by ``--certified`` (imitation and RL alike)."""
    p.add_argument(
        "--theorem",
        choices=("local", "reference-set"),
        default="reference-set",
        help="--certified: Thm 2 (local, r = 0) or Thm 3 (reference-set, r_nom = 0) (default: reference-set)",
    )
    p.add_argument(
        "--d", type=float, default=0.345, help="--certified: first-layer box half-width (default 0.345)"
    )
    p.add_argument(
        "--objective",
        choices=("trace", "range"),
        default="trace",
        help="--certified: objective (default trace)",
    )
    p.add_argument("--target-range", type=float, default=None, help="--certified: Thm 3 half-range to reach")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``train`` (with ``imitation`` and ``rl``), ``export`` and ``evaluate``."""
    train = sub.add_parser("train", help="train an NN controller (imitation of the MPC, or RL)")
    tsub = train.add_subparsers(dest="train_command", metavar="KIND")
    train.set_defaults(func=lambda args: (train.print_help(), 2)[1])
    _register_imitation(tsub)
    _register_rl(tsub)
    _register_export(sub)
    _register_evaluate(sub)


def _register_imitation(tsub: argparse._SubParsersAction) -> None:
    """``train imitation``: behaviour cloning of the MPC, optionally certified."""
    im = tsub.add_parser("imitation", help="behaviour cloning (optionally DAgger) of the tracking MPC")
    _common(im)
    im.add_argument("-o", "--output", required=True, metavar="MODEL.zip", help="PPO model holding the policy")
    im.add_argument("--network", metavar="NET.npz", help="also export the cloned policy to this file")
    im.add_argument("--net-arch", type=int, nargs="+", default=[5, 5], help="actor hidden sizes (5 5)")
    im.add_argument("--trajectories", type=int, default=60, help="MPC trajectories (default 60)")
    im.add_argument("--steps", type=int, default=100, help="steps per trajectory (default 100)")
    im.add_argument("--horizon", type=int, default=20, help="MPC horizon (default 20)")
    im.add_argument("--r-range", type=float, nargs=2, default=[-0.5, 0.5], metavar=("LO", "HI"))
    im.add_argument("--epochs", type=int, default=200, help="BC epochs (per DAgger round; default 200)")
    im.add_argument("--hidden-l2", type=float, default=1e-3, help="penalty on hidden-to-hidden weights")
    im.add_argument("--reference-l2", type=float, default=1e-3, help="penalty on W0 (Hx M + Hr)")
    im.add_argument("--dagger-rounds", type=int, default=1, help="DAgger rounds (1 = plain BC)")
    im.add_argument("--no-progress", action="store_true", help="no progress bars")
    im.add_argument("--torch-threads", type=int, default=1, help="torch threads (default 1: tiny networks)")
    im.add_argument("--certified", action="store_true", help="certified BC: every emitted policy certified")
    _certificate_args(im)
    im.add_argument("--checkpoint-dir", metavar="DIR", help="--certified: certified checkpoints, best, final")
    im.add_argument(
        "--init-network", metavar="NET.npz", help="--certified: start from this network ('default')"
    )
    im.add_argument(
        "--structure",
        action="store_true",
        help="--certified: error coordinates (feedback neurons blind to r, one reference neuron; needs "
        "--theorem reference-set and --target-range): the Thm 3 range is d / |c| with either objective",
    )
    im.set_defaults(func=_lazy("train_imitation"))


def _register_rl(tsub: argparse._SubParsersAction) -> None:
    """``train rl``: SB3 with the tuned hyperparameter files, optionally certified."""
    rl = tsub.add_parser(
        "rl",
        help="reinforcement learning with Stable-Baselines3 (tuned defaults per algorithm)",
        description="Train PPO, SAC or TD3 on the RL task (gym_nntrack/PendulumTracking-v1). "
        "Hyperparameters come from agents/hyperparams/{algo}.yml (rl-baselines3-zoo format), "
        "or --hyperparams FILE, with --hp KEY=VALUE overrides.",
    )
    rl.add_argument("--algo", choices=("ppo", "sac", "td3"), default="ppo", help="algorithm (default ppo)")
    rl.add_argument(
        "-o", "--output", required=True, metavar="MODEL.zip", help="where to save the final model"
    )
    rl.add_argument(
        "--env",
        metavar="ENV_ID",
        default=None,
        help="env id (default: the v1 id of --observation, gym_nntrack/PendulumTracking-v1)",
    )
    rl.add_argument(
        "--observation",
        choices=("state", "output_error"),
        default="state",
        help="env observation: state [x, r] or output_error r - y (default: state)",
    )
    rl.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    rl.add_argument(
        "--timesteps", type=int, default=None, help="total env steps (default: the file's n_timesteps)"
    )
    rl.add_argument("--n-envs", type=int, default=None, help="parallel envs (default: the file's n_envs)")
    rl.add_argument("--hyperparams", metavar="FILE", help="rl-zoo style YAML instead of the shipped file")
    rl.add_argument(
        "--hp",
        nargs="+",
        action="extend",
        metavar="KEY=VALUE",
        default=[],
        help="hyperparameter overrides, values in YAML (e.g. learning_rate=3e-4 "
        "policy_kwargs.net_arch.pi=[5,5])",
    )
    rl.add_argument(
        "--env-kwargs",
        nargs="+",
        action="extend",
        metavar="KEY=VALUE",
        default=[],
        help="env keyword arguments, values in YAML (e.g. x0_range=0.05)",
    )
    rl.add_argument(
        "--net-arch",
        type=int,
        nargs="+",
        default=None,
        help="actor hidden sizes (shorthand for --hp policy_kwargs.net_arch.pi=[...])",
    )
    rl.add_argument(
        "--vec-env",
        choices=("native", "dummy"),
        default="native",
        help="native: the numpy-batched vector env (default); dummy: SB3 DummyVecEnv",
    )
    rl.add_argument(
        "--log-dir", metavar="DIR", help="Monitor CSV, TensorBoard, config.json, best model, checkpoints"
    )
    rl.add_argument(
        "--eval-freq",
        type=int,
        default=0,
        help="evaluate every N env steps and keep the best model in --log-dir (default 0: off)",
    )
    rl.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation (default 20)")
    rl.add_argument(
        "--checkpoint-freq",
        type=int,
        default=0,
        help="save a checkpoint every N env steps under --log-dir/checkpoints (default 0: off)",
    )
    rl.add_argument("--bc", metavar="MODEL.zip", help="warm start from `nntrack train imitation` (PPO)")
    rl.add_argument("--trust-model", action="store_true", help="for --bc: " + _TRUST_HELP)
    rl.add_argument("--governor", metavar="CERT.json", help="train inside the certified reference governor")
    rl.add_argument("--governor-network", metavar="NET.npz", help="network checked against the certificate")
    rl.add_argument(
        "--certified",
        action="store_true",
        help="certified training: every rollout starts from a certified policy (line search on breaking "
        "updates), and the final model, the checkpoints and the best model get a verified NET.npz and "
        "NET.cert.json beside them; an uncertified start is replaced by the plant model's certified LQR law "
        "(--certified-init); exit 1 when no policy could be certified or a --target-range was not met "
        "(the widest certified policy is then written)",
    )
    _certificate_args(rl)
    rl.add_argument(
        "--certified-init",
        choices=("model", "none"),
        default="model",
        help="--certified: when the initial policy is not certified, start from the plant model's LQR law "
        "carried by the network (model, default; state observation, not with --bc) or not (none)",
    )
    rl.add_argument("--no-progress", action="store_true", help="no progress bar")
    rl.add_argument("--torch-threads", type=int, default=1, help="torch threads (default 1: tiny networks)")
    rl.add_argument("--verbose", type=int, default=0, help="SB3 verbosity (default 0)")
    rl.set_defaults(func=_lazy("train_rl"))


def _register_export(sub: argparse._SubParsersAction) -> None:
    """``export``: an SB3 model to a network ``.npz``, exactly."""
    ex = sub.add_parser("export", help="export an SB3 model .zip exactly to a network .npz")
    ex.add_argument("model", metavar="MODEL.zip", help="saved PPO/A2C/SAC/TD3 model (algorithm detected)")
    ex.add_argument("-o", "--output", required=True, metavar="NET.npz")
    ex.add_argument("--vecnormalize", metavar="FILE", help="VecNormalize statistics saved in training")
    ex.add_argument(
        "--observation", choices=("state", "output_error"), default=None, help="default: from the policy"
    )
    ex.add_argument("--trust-model", action="store_true", help=_TRUST_HELP)
    ex.set_defaults(func=_lazy("export"))


def _register_evaluate(sub: argparse._SubParsersAction) -> None:
    """``evaluate``: tracking metrics of a model, a network or a baseline."""
    ev = sub.add_parser(
        "evaluate",
        help="tracking metrics of a model .zip, a network .npz, 'default', 'mpc' or 'lqr'",
    )
    ev.add_argument(
        "model",
        metavar="MODEL",
        help="MODEL.zip, NET.npz, 'default' (the shipped network), 'mpc' (the MPC expert) or 'lqr'",
    )
    ev.add_argument(
        "--env",
        metavar="ENV_ID",
        default=None,
        help="env id (default: the v1 id of the observation, gym_nntrack/PendulumTracking-v1)",
    )
    ev.add_argument(
        "--observation",
        choices=("state", "output_error"),
        default=None,
        help="observation of the controller: state [x, r] or output_error r - y "
        "(default: inferred from the model)",
    )
    ev.add_argument("--seed", type=int, default=0, help="episode i resets with seed + i (default 0)")
    ev.add_argument("--episodes", type=int, default=20, help="evaluation episodes (default 20)")
    ev.add_argument(
        "--reference-range",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        default=None,
        help="requested references drawn from [LO, HI] (default: the env's)",
    )
    ev.add_argument(
        "--env-kwargs",
        nargs="+",
        action="extend",
        metavar="KEY=VALUE",
        default=[],
        help="env keyword arguments, values in YAML",
    )
    ev.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ev.add_argument("--trust-model", action="store_true", help=_TRUST_HELP)
    ev.set_defaults(func=_lazy("evaluate"))
