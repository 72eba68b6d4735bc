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
from typing import Any

import numpy as np

from gym_nntrack.cli import UsageError

__all__ = ["train_imitation", "train_rl", "export", "evaluate", "observation_of"]

#: env observation mode -> network input mode (gym_nntrack.loop.input_maps)
INPUT_MODE = {"state": "state_reference", "output_error": "output_error"}


def observation_of(model: Any) -> str:
    """Env observation mode of a model from its observation size (3: ``[x, r]``, 1: ``r - y``)."""
    n = int(np.prod(model.observation_space.shape))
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


def _threads(n: int) -> None:
    import torch

    if n < 1:
        raise UsageError("--torch-threads must be positive")
    torch.set_num_threads(n)


def train_imitation(args: argparse.Namespace) -> int:
    """Clone the MPC into an ActorCriticPolicy and save it inside a PPO model."""
    if getattr(args, "certified", False):
        from agents.certified.cli import train_imitation_certified

        return train_imitation_certified(args)
    import stable_baselines3 as sb3

    from agents import imitation as im
    from agents.mpc import TrackingMPC
    from agents.rl import make_env, policy_kwargs
    from gym_nntrack.plant import pendulum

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
    model.save(out)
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


def train_rl(args: argparse.Namespace) -> int:
    """Train PPO / SAC / TD3 on the tracking env and save the model."""
    from agents.rl import train

    out = _check_out(args.output, ".zip")
    _threads(args.torch_threads)
    bc_policy = None
    if args.bc:
        from agents.export import load_model

        bc_policy = load_model(args.bc).policy
    cert = net = None
    if args.governor:
        from gym_nntrack.certificate import Certificate

        cert = Certificate.load(args.governor)
    if args.governor_network:
        from gym_nntrack.network import Network

        net = Network.load(args.governor_network)
    model = train(
        args.algo,
        args.timesteps,
        args.observation,
        seed=args.seed,
        n_envs=args.n_envs,
        net_arch=args.net_arch,
        bc_policy=bc_policy,
        certificate=cert,
        governor_network=net,
        checkpoint_dir=args.checkpoint_dir,
        checkpoint_freq=args.checkpoint_freq,
        progress_bar=not args.no_progress,
    )
    model.save(out)
    print(f"trained {args.algo} for {args.timesteps} steps; saved {out}")
    return 0


def export(args: argparse.Namespace) -> int:
    """Export a saved SB3 model to a network ``.npz``."""
    from agents.export import export_policy, load_model

    out = _check_out(args.output, ".npz")
    model = load_model(args.model)
    obs = args.observation or observation_of(model)
    vn = None
    if args.vecnormalize:
        from agents.export import load_vecnormalize

        vn = load_vecnormalize(args.vecnormalize)
    net = export_policy(model.policy, INPUT_MODE[obs], vecnormalize=vn)
    net.save(out)
    print(f"exported {args.model} ({type(model).__name__}, observation {obs}) -> {out}: {net!r}")
    print(f"sha256 {net.sha256()}")
    return 0


def evaluate(args: argparse.Namespace) -> int:
    """Evaluate a model ``.zip``, a network ``.npz`` or the default network on the env."""
    from agents.rl import evaluate as run_eval
    from gym_nntrack.network import Network, default_network

    target = args.model
    obs = args.observation
    if target == "default":
        controller: Any = default_network()
        obs = obs or "state"
    elif target.endswith(".npz"):
        controller = Network.load(target)
        obs = obs or {3: "state", 1: "output_error"}.get(controller.n_in, "state")
    else:
        from agents.export import load_model

        controller = load_model(target)
        obs = obs or observation_of(controller)
    if args.episodes < 1:
        raise UsageError("--episodes must be positive")
    kwargs = {}
    if args.reference_range:
        kwargs["reference_range"] = (args.reference_range[0], args.reference_range[1])
    res = run_eval(controller, args.episodes, obs, seed=args.seed, env_kwargs=kwargs)
    print(res)
    return 0
