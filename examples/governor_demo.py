"""The paper's reference-governor scenario (Pauli et al. 2021, section 3.4 and Fig. 2).

A certified NN controller (Thm 3) tracks a reference far outside its certified range,
r = -1, from an initial state inside the certified set:

- with :class:`gym_nntrack.ReferenceGovernorWrapper` every step stays inside the certified set
  and y converges with zero offset to the admissible reference closest to -1;
- without the governor the same start runs with r = -1 applied directly.

Network: the shipped default network (``gym_nntrack/data/default_network.npz``), with the
env's action clip as its last layer; if it is not shipped (or Thm 3 fails for it) a small
hand-built tanh controller is used instead. Run: ``python examples/governor_demo.py [--steps N]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from gym_nntrack import Network, certify, input_maps, pendulum
from gym_nntrack.reproduce import governor_scenario


def fallback_network() -> Network:
    """``kappa = sum_j c_j/2 tanh((-K (x - [r, 0]) + 0.4 r) / c_j)`` with ``K = [7, 0.5]``, then the clip."""
    Hx, Hr = input_maps(pendulum(), "state_reference")
    row = np.array([-7.0, -0.5, 7.0 + 0.4])
    W0 = np.vstack([row / 0.8, row / 1.6])
    net = Network((W0, np.array([[0.4, 0.8]])), (np.zeros(2), np.zeros(1)), ("tanh",), Hx, Hr)
    return net.with_output_clip(-1.0, 1.0)


def certified_network() -> tuple[str, object]:
    try:
        from gym_nntrack.network import default_network

        net = default_network()
        if net.activations[-1].kind != "hardtanh":
            net = net.with_output_clip(-1.0, 1.0)
        cert = certify(net, theorem="reference-set", d=0.345, r_nom=0.0, plant=pendulum())
        if cert.certified:
            return "shipped default network (d = 0.345)", cert
        print(f"default network: Thm 3 {cert.status} ({cert.reason}); using the fallback network")
    except FileNotFoundError:
        print("no shipped default network; using the fallback network")
    cert = certify(
        fallback_network(), theorem="reference-set", d=0.3, r_nom=0.0, plant=pendulum(), q_weight=100.0
    )
    if not cert.certified:
        raise SystemExit(f"fallback network not certified: {cert.reason}")
    return "hand-built 1x2 tanh network (d = 0.3)", cert


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=750, help="steps (Ts = 0.02 s; default 750)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial state")
    args = parser.parse_args()

    name, cert = certified_network()
    lo, hi = cert.reference_range
    print(f"network: {name}; Thm 3 certified reference range [{lo[0]:+.4f}, {hi[0]:+.4f}]")
    gov = governor_scenario(cert, cert.network, request=-1.0, steps=args.steps, seed=args.seed, governed=True)
    free = governor_scenario(
        cert, cert.network, request=-1.0, steps=args.steps, seed=args.seed, governed=False
    )
    x0 = np.array(gov["initial_state"])
    print(f"initial state xt0 = {np.round(x0, 4).tolist()}, level at its reference <= 0.9")

    # the admissible reference closest to -1 at the final state, on a fine grid (independent check)
    xt_end = gov["xts"][-1]
    grid = np.linspace(lo[0], hi[0], 200001)
    adm = grid[cert.level(np.broadcast_to(xt_end, (grid.size, xt_end.size)), grid[:, None]) <= 1.0]
    closest = adm[np.argmin(np.abs(adm + 1.0))] if adm.size else float("nan")
    print(
        f"with governor:    final r_hat = {gov['final_reference']:+.6f} (closest admissible on a "
        f"200001-point grid: {closest:+.6f}), final |y - r_hat| = {gov['final_offset']:.2e}, "
        f"max level = {gov['max_level']:.17g} (<= 1: {gov['max_level'] <= 1.0}), "
        f"interventions = {gov['interventions']}/{gov['steps']}"
    )
    y_free = free["y"]
    print(
        f"without governor: r = -1 applied; terminated = {free['terminated']} after {free['steps']} steps, "
        f"max level = {free['max_level']:.3g}, final y = {y_free[-1]:+.4f}, "
        f"final |y - r| = {free['final_offset']:.3g}, max |y| = {np.max(np.abs(y_free)):.3g}, "
        f"max |x_i| = {np.max(np.abs(free['xts'][:, : cert.plant.n_x])):.3g}"
    )


if __name__ == "__main__":
    main()
