"""``nntrack train imitation --certified``: certified behaviour cloning from the command line.

Wired from :func:`agents.cli.train_imitation` (one ``if``). Writes, for ``-o OUT.zip``:

- ``OUT.zip``: a PPO model holding the **best** certified policy (target range met: the lowest
  MSE among the policies meeting it; otherwise the widest certified range);
- ``OUT.npz`` and ``OUT.cert.json``: its network and verified certificate (``--network``
  writes the network there too, with its certificate beside it);
- with ``--checkpoint-dir DIR``: ``ckpt_EEEE``, ``best`` and ``final`` networks with certificates.

``--init-network NET.npz`` (or ``default``, the shipped network) starts from a network of the
same structure (certified fine-tuning); otherwise the policy starts from SB3's random
initialisation and today's heuristic penalties steer it until the first certificate.
``--structure`` (with ``--theorem reference-set --target-range R``) trains in error coordinates
(:mod:`agents.certified.structure`) from a certified start: the recipe that reached +-1.05 on 5
of 5 seeds with the MSE within 1.7x of plain BC (benchmarks/results_certified.md).

Exit 0 when certified (and the target range, if any, met); 1 when the target was not met (the
best certified policy is still written and the message says so) or nothing certified
(nothing written); 2 for bad input.
"""

from __future__ import annotations

import argparse
import os

from gym_nntrack.cli import UsageError

__all__ = ["train_imitation_certified", "rl_callback", "RL_TAU", "RL_HALVINGS", "RL_EPS", "RL_SOLVE_GAP"]

#: margin asked by the RL penalty (``PenaltyConfig.tau``): 0.05 cut the rejected PPO updates
#: from 5 to 1 of 10 against 1e-3 (seed 0, 20k steps, benchmarks/results_certified.md)
RL_TAU = 0.05
#: solved line-search steps of certified RL (only when a solve is allowed, see RL_SOLVE_GAP)
RL_HALVINGS = 3
#: margin of the solves in certified RL (``CertifyConfig.eps``): with 1e-6 no PPO update passed
#: the carried check (the main LMI is tight at the solve), with 1e-2 most do, at a range of
#: +-3.45 instead of +-3.66 for the model-based start (benchmarks/results_certified.md)
RL_EPS = 1e-2
#: at most one solve per this many checks (``CarryConfig.solve_gap``); in between, carried checks
#: and the carried line search only (seed 0, 20k steps: 3 solves instead of 7, same counts)
RL_SOLVE_GAP = 3


def rl_callback(
    theorem: str = "reference-set",
    d: float = 0.345,
    objective: str = "trace",
    target_range: float | None = None,
    out_dir: str | None = None,
    save_freq: int = 0,
    penalty: bool = False,
    mode: str = "state_reference",
    init: bool = True,
) -> object:
    """The :class:`agents.certified.callback.CertifiedCallback` for ``nntrack train rl --certified``.

    For the RL command's wiring: ``callbacks=[rl_callback(args.theorem, ..., out_dir=log_dir)]``
    (add it before an ``EvalCallback``, so that every rollout starts certified). With ``init``
    (default) an uncertified start is replaced by the model-based certified initialisation
    (:mod:`agents.certified.init`; state observation only): certified RL from scratch. Every
    update is checked with the last solve's multipliers first (carried, no solve;
    :class:`agents.certified.updates.CarryConfig` with ``solve_gap = RL_SOLVE_GAP``), the solves
    use the margin ``RL_EPS``. The certificate penalty is off by default (``penalty=True``
    adds it; measured: more CPU and more rejected updates, benchmarks/results_certified.md).
    Bad settings raise ``UsageError`` (exit 2).
    """
    from agents.certified.callback import CertifiedCallback
    from agents.certified.init import InitConfig
    from agents.certified.loss import PenaltyConfig
    from agents.certified.updates import CarryConfig, CertifyConfig

    try:
        cfg = CertifyConfig(
            theorem=theorem, d=d, objective=objective, target_range=target_range, mode=mode, eps=RL_EPS  # type: ignore[arg-type]
        )
        pen = PenaltyConfig(tau=RL_TAU, target_range=target_range) if penalty else None
        start = InitConfig() if init and mode == "state_reference" else None
        return CertifiedCallback(
            cfg,
            out_dir=out_dir,
            save_freq=save_freq,
            penalty=pen,
            init=start,
            halvings=RL_HALVINGS,
            carry=CarryConfig(solve_gap=RL_SOLVE_GAP),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def _structure(args: argparse.Namespace) -> dict[str, object]:
    """``--structure``: the error-coordinate recipe's ``CertifiedBCConfig`` fields
    (:data:`agents.certified.structure.STRUCTURED_BC`), checked against the other flags."""
    if not getattr(args, "structure", False):
        return {}
    from agents.certified.structure import STRUCTURED_BC, StructureConfig, feedback_margin_for

    if args.theorem != "reference-set" or args.target_range is None:
        raise UsageError("--structure needs --theorem reference-set and a --target-range")
    if args.init_network:
        raise UsageError("--structure writes its own certified start; drop --init-network")
    margin = feedback_margin_for(args.target_range)
    return {"structure": StructureConfig(feedback_margin=margin), **STRUCTURED_BC}


def train_imitation_certified(args: argparse.Namespace) -> int:
    """Run certified BC with the imitation parser's arguments (see module docstring)."""
    import stable_baselines3 as sb3

    from agents import imitation as im
    from agents.certified.imitation import (
        CertifiedBCConfig,
        NotCertifiedError,
        certified_behaviour_cloning,
        load_params,
    )
    from agents.certified.updates import (
        CertifyConfig,
        certificate_path,
        half_range,
        load_network,
        write_certified,
    )
    from agents.cli import INPUT_MODE, _check_out, _threads
    from agents.mpc import TrackingMPC
    from agents.rl import make_env, policy_kwargs
    from gym_nntrack.model.plant import pendulum

    out = _check_out(args.output, ".zip")
    _threads(args.torch_threads)
    if args.epochs < 1 or args.trajectories < 1 or args.steps < 1:
        raise UsageError("--epochs, --trajectories and --steps must be positive")
    if args.dagger_rounds > 1:
        raise UsageError("--certified does not support DAgger rounds (use --dagger-rounds 1)")
    if args.checkpoint_dir and not os.path.isdir(args.checkpoint_dir):
        raise UsageError(f"--checkpoint-dir {args.checkpoint_dir!r} does not exist")
    mode = INPUT_MODE[args.observation]
    try:
        ccfg = CertifyConfig(
            theorem=args.theorem,
            d=args.d,
            objective=args.objective,
            target_range=args.target_range,
            mode=mode,
        )
        cfg = CertifiedBCConfig(
            epochs=args.epochs, seed=args.seed, hidden_l2=0.0, reference_l2=0.0, **_structure(args)
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    plant = pendulum()
    env = make_env(args.observation)
    policy = im.make_policy(env.observation_space, env.action_space, args.net_arch, seed=args.seed)
    if args.init_network:
        from gym_nntrack.model.network import Network, default_network

        init = default_network() if args.init_network == "default" else Network.load(args.init_network)
        load_network(policy, init)
    mpc = TrackingMPC(plant, horizon=args.horizon)
    r_range = (args.r_range[0], args.r_range[1])
    data = im.mpc_dataset(
        mpc, mode, args.trajectories, args.steps, r_range, seed=args.seed, progress=not args.no_progress
    )
    try:
        res = certified_behaviour_cloning(
            policy, data, ccfg, cfg, plant, out_dir=args.checkpoint_dir, progress=not args.no_progress
        )
    except NotCertifiedError as exc:
        print(f"certified BC: {exc}")
        return 1
    load_params(policy, res.best_params)
    model = sb3.PPO(
        "MlpPolicy", env, seed=args.seed, device="cpu", policy_kwargs=policy_kwargs("ppo", args.net_arch)
    )
    model.policy.load_state_dict(policy.state_dict())
    net_path, cert_path = write_certified(
        res.best_network, res.best_certificate, os.path.splitext(out)[0] + ".npz"
    )
    model.save(out)
    if args.network:
        write_certified(res.best_network, res.best_certificate, args.network)
        print(f"exported network {args.network} (certificate {certificate_path(args.network)})")
    rng = f", range +-{half_range(res.best_certificate):.3f}" if args.theorem == "reference-set" else ""
    print(
        f"{res.message}\nsaved {out}, {net_path}, {cert_path} "
        f"(sha256 {res.best_network.sha256()[:12]}...{rng}); "
        f"updates: {res.stats['accepted']} accepted, {res.stats['shortened']} shortened, "
        f"{res.stats['rejected']} rejected; certification {res.certify_time_s:.1f} s of "
        f"{res.certify_time_s + res.train_time_s:.1f} s"
    )
    return 1 if res.target_met is False else 0
