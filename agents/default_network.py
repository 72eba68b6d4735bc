"""Recipe of the shipped default network ``gym_nntrack/data/default_network.npz``.

Run ``python -m agents.default_network [-o PATH] [--check]``. Deterministic: seeded numpy
and torch (``torch.manual_seed``, ``torch.use_deterministic_algorithms(True)``, one thread).

Recipe (the paper's section 5: an NN that imitates an MPC, |u| <= 1, k_xi = 1):

1. Expert: :class:`agents.mpc.TrackingMPC` on the pendulum, horizon 20, ``Q = diag(10, 1)``,
   ``R = 0.1``, DARE terminal cost, ``|u| <= 1``.
2. Data: 60 closed-loop MPC trajectories of 100 steps, reference ``r ~ U(-0.5, 0.5)`` per
   trajectory, ``x0 = x*(r) + U(-0.5, 0.5)^2`` (numpy seed ``data_seed = 0``): 6000 pairs
   ``([x, r], u_mpc(x, r))`` - the state-feedback env's observation ``[x, r]``.
3. Network: SB3 ``ActorCriticPolicy``, actor ``net_arch`` [5, 5], tanh (torch seed
   ``seed = 5``, also the minibatch order).
4. Behaviour cloning: MSE on the deterministic mean, 200 epochs of Adam (lr 1e-2, cosine
   decay, batch 256) with two penalties that make the certificates hold (docs/design.md
   section 5): ``1e-3 ||W^1||_F^2`` (hidden-to-hidden weights; Thm 2) and
   ``1e-3 ||W^0 (Hx M + Hr)||_F^2`` (how far the first-layer steady state moves with the
   reference; the Thm 3 region row).
5. Export (:func:`agents.export.export_policy`, exact) with ``Hx, Hr`` of the observation
   ``[x, r]`` and the env's action clip as a final ``hardtanh(-1, 1)`` layer, so what is
   certified is what the env applies.

Certificate figures measured for the shipped file (``gym_nntrack.certify``, sound sectors,
Clarabel, k_xi = 1, d = 0.345 unless said; ``--check`` re-certifies):

- Thm 1 (global sectors): infeasible - not certified (as the paper's network).
- Thm 2 (d = 0.345, r = 0): certified, trace P = 285.8.
- Thm 3 (d = 0.345, r_nom = 0, sound sectors): certified for every reference in
  [-0.206, 0.206] with the paper's trace objective (trace P = 327.2), [-0.344, 0.344] with
  logdet, [-0.743, 0.743] with the ``range`` objective (trace P = 2518; the largest region at
  the paper's d) and [-0.866, 0.866] with ``range`` and ``optimize_d`` (per-neuron d from
  0.24 to 0.40). With the paper's (unsound) chord sectors the trace objective was
  not certified.
- Training: 6000 samples, MSE 0.0973 -> 0.000562; 18 s on 2 shared cores (MPC data 3 s,
  BC 15 s; ``benchmarks/bench_agents.py``), certification of Thm 1-3 about 0.5 s each.

Other seeds of the same recipe (0-5, measured with the solver settings of the time): Thm 2
certified for 1, 2, 3, 5 and not for 0, 4 (the solver ended ``optimal_inaccurate``, which is
not a certificate); with the ``range`` objective the certified Thm 3 ranges were 0.65-0.74.
Re-measured with Clarabel at 1e-7 (``certify.LADDER``): seeds 0 and 4 certify Thm 2 at the
first attempt, but not Thm 3 at d = 0.345 (trace objective; seed 0 every solve inexact, seed 4
numerical errors). Seed 5 is the one whose Thm 3
certificate with the paper's trace objective also contains [-0.2, 0.2].
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

import numpy as np

from gym_nntrack.model.network import Network

__all__ = ["RECIPE", "MEASURED", "SHIPPED_SHA256", "build", "certificates", "half_range", "main"]

#: the recipe's settings (see module docstring)
RECIPE: dict[str, Any] = {
    "data_seed": 0,
    "seed": 5,
    "mode": "state_reference",
    "horizon": 20,
    "n_trajectories": 60,
    "steps": 100,
    "r_range": (-0.5, 0.5),
    "x0_range": (-0.5, 0.5),
    "net_arch": (5, 5),
    "epochs": 200,
    "lr": 1e-2,
    "batch_size": 256,
    "hidden_l2": 1e-3,
    "reference_l2": 1e-3,
}

#: ``Network.sha256()`` of the shipped ``default_network.npz``
SHIPPED_SHA256 = "9bd8f85d6d79f5276d4254990b8fd7b169f8b605b0bc4f05d0dc363d5108d134"

#: certificate figures measured on the shipped network (see module docstring)
MEASURED: dict[str, Any] = {
    "thm1": "infeasible",
    "thm2_d0.345_r0_trace_P": 285.8,
    "thm3_half_range": {"trace": 0.206, "logdet": 0.344, "range": 0.743, "range+optimize_d": 0.866},
}


def build(progress: bool = False, **overrides: Any) -> tuple[Network, dict[str, Any]]:
    """Train the default network by the recipe; returns it and training statistics."""
    import torch

    from agents import imitation as im
    from agents.mpc import TrackingMPC
    from gym_nntrack.model.plant import pendulum

    cfg = {**RECIPE, **overrides}
    unknown = set(overrides) - set(RECIPE)
    if unknown:
        raise ValueError(f"unknown recipe settings {sorted(unknown)}")
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(cfg["seed"])
    t0 = time.perf_counter()
    plant = pendulum()
    mpc = TrackingMPC(plant, horizon=cfg["horizon"])
    data = im.mpc_dataset(
        mpc,
        cfg["mode"],
        cfg["n_trajectories"],
        cfg["steps"],
        tuple(cfg["r_range"]),
        tuple(cfg["x0_range"]),
        seed=cfg["data_seed"],
        progress=progress,
    )
    t_data = time.perf_counter() - t0
    policy = im.make_policy(
        im.observation_space(plant, cfg["mode"]), im.action_space(plant), cfg["net_arch"], seed=cfg["seed"]
    )
    res = im.behaviour_cloning(
        policy,
        data,
        epochs=cfg["epochs"],
        batch_size=cfg["batch_size"],
        lr=cfg["lr"],
        hidden_l2=cfg["hidden_l2"],
        reference_l2=cfg["reference_l2"],
        reference_direction=im.reference_direction(plant, cfg["mode"]),
        seed=cfg["seed"],
        progress=progress,
    )
    net = im.policy_network(policy, plant, cfg["mode"])
    stats = {
        "samples": len(data),
        "initial_mse": res.initial_loss,
        "final_mse": res.final_loss,
        "data_time_s": t_data,
        "total_time_s": time.perf_counter() - t0,
    }
    return net, stats


def half_range(cert: Any) -> float:
    """Largest ``rho`` with ``[r_nom - rho, r_nom + rho]`` inside a certificate's reference range."""
    if not cert.certified:
        return 0.0
    lo, hi = (np.asarray(a, dtype=np.float64) for a in cert.reference_range)
    return float(np.min(np.minimum(-lo, hi)))


def certificates(net: Network, d: float = 0.345) -> dict[str, Any]:
    """Thm 1, Thm 2 (``d``, r = 0) and Thm 3 (``d``, r_nom = 0, sound sectors) of ``net``.

    Thm 3 is tried with the paper's ``trace`` objective and with ``range``; the result with
    the larger certified reference range is kept.
    """
    from gym_nntrack.certify import certify

    thm1 = certify(net, theorem="global")
    thm2 = certify(net, theorem="local", d=d, reference=0.0)
    thm3 = [
        certify(net, theorem="reference-set", d=d, r_nom=0.0, sectors="sound", objective=o)
        for o in ("trace", "range")
    ]
    best3 = max((c for c in thm3 if c.certified), key=half_range, default=thm3[0])
    return {"thm1": thm1, "thm2": thm2, "thm3": best3}


def main(argv: list[str] | None = None) -> int:
    """Command line: build (and save) the default network; ``--check`` certifies it."""
    from gym_nntrack.model.network import default_network_path

    p = argparse.ArgumentParser(prog="python -m agents.default_network", description=__doc__.splitlines()[0])
    p.add_argument("-o", "--output", help="where to write the .npz (default: the package's data file)")
    p.add_argument("--check", action="store_true", help="certify the result (Thm 1, 2, 3) and print figures")
    p.add_argument("--progress", action="store_true", help="progress bars")
    args = p.parse_args(argv)
    out = args.output
    if out is None:
        try:
            out = default_network_path()
        except FileNotFoundError:
            here = os.path.dirname(os.path.abspath(__file__))
            out = os.path.join(here, os.pardir, "gym_nntrack", "data", "default_network.npz")
    net, stats = build(progress=args.progress)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    net.save(out)
    print(f"wrote {out}  sha256 {net.sha256()}")
    print(", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}" for k, v in stats.items()))
    if args.check:
        for name, cert in certificates(net).items():
            lo, hi = cert.reference_range
            print(f"{name}: certified={cert.certified} status={cert.status} reference range [{lo}, {hi}]")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
