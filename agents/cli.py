"""``nntrack train imitation | train rl | export | evaluate`` (registered by gym_nntrack.cli.agents).

Everything here imports torch / SB3; :mod:`gym_nntrack.cli.agents` imports this module only
inside the subcommand functions, so ``nntrack --help`` and ``import gym_nntrack`` stay light.

- ``train imitation``: MPC data -> behaviour cloning (optionally DAgger) -> a PPO model ``.zip``
  holding the cloned policy (so it can be exported, evaluated and used as an RL warm start).
- ``train rl --algo {ppo,sac,td3}``: SB3 training, optional ``--bc MODEL.zip`` warm start
  (PPO), optional ``--governor CERT.json`` (certified reference governor in the loop).
- ``export MODEL.zip -o NET.npz [--vecnormalize FILE]``: exact export, algorithm detected.
- ``evaluate MODEL``: tracking metrics of a model ``.zip``, a network ``.npz`` or ``default``.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

import numpy as np

from gym_nntrack.cli import UsageError

__all__ = ["train_imitation", "train_rl", "export", "evaluate", "observation_of"]

#: env observation mode -> network input mode (gym_nntrack.model.loop.input_maps)
INPUT_MODE = {"state": "state_reference", "output_error": "output_error"}


def observation_of(model: Any) -> str:
    """Env observation mode of a model from its observation size (3: ``[x, r]``, 1: ``r - y``);
    a privileged-critic policy's actor input (``agents.policies``) is what counts."""
    space = getattr(getattr(model, "policy", None), "actor_observation_space", model.observation_space)
    n = int(np.prod(space.shape))
    modes = {3: "state", 1: "output_error"}
    if n not in modes:
        raise UsageError(f"cannot infer the observation mode of a policy seeing {n} values (--observation)")
    return modes[n]


def _check_out(path: str | None, suffix: str) -> str:
    if not path:
        raise UsageError("an output path (-o) is required")
    if not path.endswith(suffix):
        raise UsageError(f"output {path!r} must end in {suffix}")
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise UsageError(f"output directory {d!r} does not exist")
    return path


def _save_model(model: Any, path: str) -> None:
    """``model.save`` to ``path`` atomically (an interrupted save leaves an old file intact)."""
    from gym_nntrack._atomic import atomic_write

    with atomic_write(path, "wb") as fh:
        model.save(fh)


def _threads(n: int) -> None:
    import torch

    if n < 1:
        raise UsageError("--torch-threads must be positive")
    torch.set_num_threads(n)


def train_imitation(args: argparse.Namespace) -> int:
    """Clone the MPC into an ActorCriticPolicy and save it inside a PPO model."""
    if getattr(args, "structure", False) and not getattr(args, "certified", False):
        raise UsageError("--structure is a certified-BC recipe: add --certified")
    if getattr(args, "certified", False):
        from agents.certified.cli import train_imitation_certified

        return train_imitation_certified(args)
    import stable_baselines3 as sb3

    from agents import imitation as im
    from agents.mpc import TrackingMPC
    from agents.rl import make_env, policy_kwargs
    from gym_nntrack.model.plant import pendulum

    out = _check_out(args.output, ".zip")
    _threads(args.torch_threads)
    if args.epochs < 1 or args.trajectories < 1 or args.steps < 1:
        raise UsageError("--epochs, --trajectories and --steps must be positive")
    plant = pendulum()
    mode = INPUT_MODE[args.observation]
    mpc = TrackingMPC(plant, horizon=args.horizon)
    env = make_env(args.observation)
    policy = im.make_policy(env.observation_space, env.action_space, args.net_arch, seed=args.seed)
    bc = {
        "epochs": args.epochs,
        "hidden_l2": args.hidden_l2,
        "reference_l2": args.reference_l2,
        "reference_direction": im.reference_direction(plant, mode),
        "progress": not args.no_progress,
    }
    r_range = (args.r_range[0], args.r_range[1])
    if args.dagger_rounds > 1:
        res, data = im.dagger(
            policy,
            mpc,
            mode,
            rounds=args.dagger_rounds,
            n_trajectories=args.trajectories,
            steps=args.steps,
            r_range=r_range,
            bc_kwargs=bc,
            seed=args.seed,
            progress=not args.no_progress,
        )
    else:
        data = im.mpc_dataset(
            mpc, mode, args.trajectories, args.steps, r_range, seed=args.seed, progress=not args.no_progress
        )
        res = im.behaviour_cloning(policy, data, seed=args.seed, **bc)
    kwargs = policy_kwargs("ppo", args.net_arch)
    model = sb3.PPO("MlpPolicy", env, seed=args.seed, device="cpu", policy_kwargs=kwargs)
    model.policy.load_state_dict(policy.state_dict())
    _save_model(model, out)
    print(
        f"behaviour cloning: {len(data)} samples, MSE {res.initial_loss:.4g} -> {res.final_loss:.4g} "
        f"({len(res.dataset_sizes)} round(s)); saved {out}"
    )
    if args.network:
        from agents.export import export_policy

        net = export_policy(model.policy, mode, plant)
        net.save(args.network)
        print(f"exported network {args.network} sha256 {net.sha256()}")
    return 0


def _rl_config(args: argparse.Namespace) -> Any:
    """The :class:`agents.rl.TrainConfig` of ``nntrack train rl``'s arguments."""
    from agents.hyperparams import apply_overrides, parse_assignments
    from agents.rl import ENV_IDS, TrainConfig

    hp = parse_assignments(args.hp, "--hp")
    if args.net_arch:
        hp = apply_overrides(hp, {"policy_kwargs": {"net_arch": {"pi": list(args.net_arch)}}})
    bc_policy = cert = net = None
    if args.bc:
        from agents.export import load_model

        bc_policy = load_model(args.bc, trust=args.trust_model).policy
    if args.governor:
        from gym_nntrack.certify.certificate import Certificate

        cert = Certificate.load(args.governor)
    if args.governor_network:
        from gym_nntrack.model.network import Network

        net = Network.load(args.governor_network)
    return TrainConfig(
        algo=args.algo,
        env_id=args.env or ENV_IDS[args.observation],
        total_timesteps=args.timesteps,
        seed=args.seed,
        n_envs=args.n_envs,
        hyperparams_file=args.hyperparams,
        hyperparams=hp,
        env_kwargs=parse_assignments(args.env_kwargs, "--env-kwargs"),
        vec_env=args.vec_env,
        log_dir=args.log_dir,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        checkpoint_freq=args.checkpoint_freq,
        progress_bar=not args.no_progress,
        torch_threads=args.torch_threads,
        bc_policy=bc_policy,
        certificate=cert,
        governor_network=net,
        certified=_certified_callback(args),
        verbose=args.verbose,
    )


def _save_certified(cb: Any, model: Any, out: str) -> tuple[int, bool]:
    """Save the certified policy with its network and certificate beside it (``OUT.npz``,
    ``OUT.cert.json``, and ``OUT.zip`` when the model acts as that network).

    Returns the exit code (0 certified and the target, if any, met; 1 target not met: the
    widest certified policy is written; 1 nothing certified: nothing written) and whether
    ``OUT.zip`` was written by this call. An ``OUT.zip`` left from an earlier run is kept but
    named as not this run's certified policy.
    """
    from agents.certified.updates import write_certified

    if cb.init_message:
        print(cb.init_message)
    res = cb.result()
    if res is None:
        print(
            "train rl --certified: no policy of this run could be certified; nothing saved", file=sys.stderr
        )
        return 1, False
    net, cert, verdict = res
    stem = out[: -len(".zip")]
    write_certified(net, cert, stem + ".npz")
    wrote = cb.updater.export().sha256() == net.sha256()  # the model acts as the certified network
    if wrote:
        _save_model(model, out)
    lo, hi = cert.reference_range
    print(
        f"{verdict} ({cert.theorem}): reference range [{lo[0]:+.3f}, {hi[0]:+.3f}]; wrote "
        f"{stem}.npz, {stem}.cert.json" + (f", {out}" if wrote else "")
    )
    if not wrote and os.path.exists(out):
        print(
            f"note: {out} is from an earlier run, not this run's certified policy ({stem}.npz)",
            file=sys.stderr,
        )
    return (1 if cb.target_met is False else 0), wrote


def _certified_callback(args: argparse.Namespace) -> Any:
    """``--certified``: the certified-training callback (None without the flag)."""
    if not args.certified:
        return None
    from agents.certified.cli import rl_callback

    mode = INPUT_MODE[args.observation]
    init = getattr(args, "certified_init", "model") == "model" and not args.bc
    return rl_callback(args.theorem, args.d, args.objective, args.target_range, mode=mode, init=init)


def train_rl(args: argparse.Namespace) -> int:
    """Train PPO / SAC / TD3 on the tracking env and save the model (atomically)."""
    from agents.rl import train

    out = _check_out(args.output, ".zip")
    if args.torch_threads < 1:
        raise UsageError("--torch-threads must be positive")
    config = _rl_config(args)
    model = train(config)  # validates the config, the hyperparameters and env kwargs first
    code, wrote = 0, True
    if config.certified is not None:
        code, wrote = _save_certified(config.certified, model, out)
        if config.certified.result() is None:
            return 1
    else:
        _save_model(model, out)
    where = f"; logs in {config.log_dir}" if config.log_dir else ""
    saved = f"; saved {out}" if wrote else ""
    print(
        f"trained {args.algo} on {config.env_id} for {model.num_timesteps} steps "
        f"({model.n_envs} envs){saved}{where}"
    )
    return code


def export(args: argparse.Namespace) -> int:
    """Export a saved SB3 model to a network ``.npz``."""
    from agents.export import export_policy, load_model

    out = _check_out(args.output, ".npz")
    trust = bool(getattr(args, "trust_model", False))
    model = load_model(args.model, trust=trust)
    obs = args.observation or observation_of(model)
    vn = None
    if args.vecnormalize:
        from agents.export import load_vecnormalize

        vn = load_vecnormalize(args.vecnormalize, trust=trust)
    net = export_policy(model.policy, INPUT_MODE[obs], vecnormalize=vn)
    net.save(out)
    kind = getattr(model, "algorithm", type(model).__name__).upper()
    print(f"exported {args.model} ({kind}, observation {obs}) -> {out}: {net!r}")
    print(f"sha256 {net.sha256()}")
    return 0


def _controller(target: str, observation: str | None, trust: bool = False) -> tuple[Any, str]:
    """The controller named on the command line and its observation mode."""
    from agents.baselines import BASELINES
    from gym_nntrack.model.network import Network, default_network

    if target == "default":
        return default_network(), observation or "state"
    if target in BASELINES:
        if observation == "output_error":
            raise UsageError(f"the {target} baseline needs the state observation")
        return BASELINES[target](), "state"
    if target.endswith(".npz"):
        net = Network.load(target)
        return net, observation or {3: "state", 1: "output_error"}.get(net.n_in, "state")
    from agents.export import load_model

    model = load_model(target, trust=trust)
    return model, observation or observation_of(model)


def evaluate(args: argparse.Namespace) -> int:
    """Evaluate a model ``.zip``, a network ``.npz``, the default network or a baseline."""
    import json

    from agents.hyperparams import parse_assignments
    from agents.rl import ENV_IDS
    from agents.rl import evaluate as run_eval

    if args.episodes < 1:
        raise UsageError("--episodes must be positive")
    kwargs = parse_assignments(args.env_kwargs, "--env-kwargs")
    if args.reference_range:
        kwargs["reference_range"] = (args.reference_range[0], args.reference_range[1])
    controller, obs = _controller(args.model, args.observation, args.trust_model)
    env_id = args.env or ENV_IDS[obs]
    res = run_eval(controller, args.episodes, env_id, seed=args.seed, env_kwargs=kwargs)
    if args.json:
        print(json.dumps({"model": args.model, "env": env_id, **res.to_dict()}))
    else:
        print(f"{args.model} on {env_id}: {res}")
    return 0
