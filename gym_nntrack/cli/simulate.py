"""``nntrack simulate``: run a network in the tracking env, optionally governed, and plot it."""

from __future__ import annotations

import argparse

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` subcommand."""
    p = sub.add_parser("simulate", help="simulate a network in the pendulum tracking env and plot y, r, u")
    p.add_argument("--network", default="default", help="a .npz network or 'default' (the shipped one)")
    p.add_argument(
        "--certificate",
        help="a Thm 3 certificate JSON: run with the reference governor (default: no governor)",
    )
    p.add_argument("--reference", type=float, required=True, help="requested reference angle [rad]")
    p.add_argument(
        "--x0",
        type=float,
        nargs=2,
        metavar=("THETA", "THETA_DOT"),
        default=(0.0, 0.0),
        help="initial angle [rad] and angular velocity [rad/s] (default 0 0)",
    )
    p.add_argument("--xi0", type=float, default=None, help="initial integrator state (default 0)")
    p.add_argument("--steps", type=int, default=500, help="number of steps, Ts = 0.02 s each (default 500)")
    p.add_argument(
        "--observation",
        choices=("state", "output_error"),
        default="state",
        help="the network's input: state [x, r] (PendulumTracking-v0, default) or output_error "
        "r - y (PendulumTrackingError-v0)",
    )
    p.add_argument("--plot", help="write the plot to this PNG file (default: no plot)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Simulate and print the final output, reference and offset."""
    import gymnasium as gym

    from gym_nntrack.cli import UsageError
    from gym_nntrack.model.network import Network, default_network

    if args.steps < 1:
        raise UsageError("--steps must be positive")
    net = default_network() if args.network == "default" else Network.load(args.network)
    env_id = (
        "gym_nntrack/PendulumTracking-v0"
        if args.observation == "state"
        else "gym_nntrack/PendulumTrackingError-v0"
    )
    env = gym.make(env_id, max_episode_steps=args.steps)
    if net.n_in != env.observation_space.shape[0]:
        raise UsageError(
            f"the network takes {net.n_in} inputs but the {args.observation} observation has "
            f"{env.observation_space.shape[0]}"
        )
    if args.certificate:
        from gym_nntrack.certify.certificate import Certificate
        from gym_nntrack.governor import CertificateMismatchError, ReferenceGovernorWrapper

        cert = Certificate.load(args.certificate)
        try:  # the hash check: the certificate must be the simulated network's
            env = ReferenceGovernorWrapper(env, cert, network=net)
        except CertificateMismatchError as exc:
            raise UsageError(
                f"--certificate {args.certificate} does not match --network {args.network}: {exc}"
            ) from None
    options = {"x0": np.array(args.x0), "reference": np.array([args.reference])}
    if args.xi0 is not None:
        options["xi0"] = np.array([args.xi0])
    obs, info = env.reset(seed=0, options=options)
    ys, req, app, us = [], [], [], []
    for _ in range(args.steps):
        obs, _, terminated, truncated, info = env.step(net.forward(np.asarray(obs, dtype=np.float64)))
        ys.append(float(np.ravel(info["y"])[0]))
        req.append(float(np.ravel(info["reference_requested"])[0]))
        app.append(float(np.ravel(info["reference_applied"])[0]))
        us.append(float(np.ravel(info["u"])[0]))
        if terminated or truncated:
            break
    env.close()
    status = "terminated (state left its bound)" if terminated else "ran to the end"
    print(
        f"{len(ys)} steps, {status}: y = {ys[-1]:+.5f}, applied r = {app[-1]:+.5f}, "
        f"requested r = {req[-1]:+.5f}, offset = {abs(ys[-1] - app[-1]):.2e}"
    )
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from gym_nntrack.paper.plotting import plot_time_series

        t = np.arange(1, len(ys) + 1) * 0.02
        axes = plot_time_series(t, ys, req, app, us)
        axes[0].figure.tight_layout()
        from gym_nntrack._atomic import save_figure

        save_figure(axes[0].figure, args.plot, dpi=120)
        plt.close(axes[0].figure)
        print(f"wrote {args.plot}")
    return 1 if terminated else 0
