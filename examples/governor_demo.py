"""The paper's reference-governor scenario (Pauli et al. 2021, section 3.4 and Fig. 2).

A certified NN controller (Thm 3) tracks a reference far outside its certified range,
r = -1, from an initial state inside the certified set:

- with :class:`gym_nntrack.ReferenceGovernorWrapper` every step stays inside the certified set
  and y converges with zero offset to the admissible reference closest to -1;
- without the governor the same start runs with r = -1 applied directly.

Network: the shipped default network (``gym_nntrack/data/default_network.npz``), with the
env's action clip as its last layer. Run: ``python examples/governor_demo.py [--steps N]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from gym_nntrack import certify, default_network
from gym_nntrack.paper.reproduce import governor_scenario


def certified() -> object:
    """Thm 3 certificate (sound sectors, d = 0.345, r_nom = 0) of the shipped default network."""
    cert = certify(default_network(), theorem="reference-set", d=0.345, r_nom=0.0)
    if not cert.certified:
        raise SystemExit(f"the default network is not Thm 3 certified: {cert.status} ({cert.reason})")
    return cert


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=750, help="steps (Ts = 0.02 s; default 750)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial state")
    args = parser.parse_args()

    cert = certified()
    lo, hi = cert.reference_range
    print(f"shipped default network: Thm 3 certified reference range [{lo[0]:+.4f}, {hi[0]:+.4f}]")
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
