"""Certifiable test networks for the scaling benchmark (issue 3 item 8, docs/design.md section 5).

Each network is a tanh MLP ``kappa(x)`` (state feedback, ``w0 = x``) fitted to a saturated LQR
of the pendulum with integrator: the LQR of ``[[A, 0], [-C, I]]`` gives ``u = -Kx x - K_xi xi``;
the loop uses ``k_xi = -K_xi`` and the network imitates ``clip(-Kx x, -u_max, u_max)`` on
``x ~ U(-0.5, 0.5)^2``. A small L2 penalty on the hidden-to-hidden weights keeps the deeper
interval boxes narrow so that Thm 2 is actually feasible (docs/design.md section 5: plain MSE fits
fail Thm 2 already at d = 0.1).

``d`` (a common first-layer half-width) is chosen at build time as the largest value of a
fixed list for which Thm 2 (r = 0, sound chord sectors of :mod:`gym_nntrack.certify.sectors`) solves
as a feasibility problem (the low-rank solver's phase 1) and passes the independent checks
(``main LMI < 0``, ``P > 0``, region blocks); the benchmark then solves the trace objective.
Networks are cached as ``benchmarks/data/net_<name>.npz`` (the
:class:`gym_nntrack.Network` file format) with ``benchmarks/data/networks.json`` (d, k_xi,
fit error, sha256). Build or refresh: ``python benchmarks/networks.py [--force]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gym_nntrack import Network, TrackingLoop, input_maps, pendulum
from gym_nntrack.certify.lmi import LMIStructure, lmi_structure, main_lmi, region_slack
from gym_nntrack.certify.sectors import chord_sectors
from gym_nntrack.model.loop import integral_lqr
from gym_nntrack.sdp import (
    LMIProblem,
    lmi_problem_from_structure,
    solve_lowrank,
    unpack_symmetric,
)

DATA = Path(__file__).resolve().parent / "data"
SIZES: dict[str, tuple[int, ...]] = {
    "2x5": (5, 5),
    "2x16": (16, 16),
    "2x32": (32, 32),
    "2x64": (64, 64),
    "2x128": (128, 128),
    "3x64": (64, 64, 64),
}
D_CANDIDATES = (0.345, 0.25, 0.2, 0.15, 0.1, 0.07, 0.05, 0.03, 0.02, 0.01)
U_MAX = 1.0
L2_HIDDEN = 1e-3
SEED = 0


def lqr_gains() -> tuple[np.ndarray, float]:
    """``(Kx, k_xi)`` of the discrete LQR of the pendulum with integrator (Q = diag(10, 1, 1), R = 1)."""
    Kx, kxi = integral_lqr(pendulum(), np.diag([10.0, 1.0, 1.0]), np.eye(1))
    return Kx, float(kxi[0, 0])


def fit_network(widths: tuple[int, ...], seed: int = SEED, steps: int = 1500) -> tuple[Network, float]:
    """Fit a tanh MLP to ``clip(-Kx x, -U_MAX, U_MAX)``; returns the network and its RMS error."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    Kx, _ = lqr_gains()
    X = rng.uniform(-0.5, 0.5, size=(4096, 2))
    Y = np.clip(-X @ Kx.T, -U_MAX, U_MAX)
    Xt, Yt = torch.tensor(X), torch.tensor(Y)
    layers: list[torch.nn.Module] = []
    n_in = 2
    for w in widths:
        layers += [torch.nn.Linear(n_in, w), torch.nn.Tanh()]
        n_in = w
    layers.append(torch.nn.Linear(n_in, 1))
    model = torch.nn.Sequential(*layers).double()
    hidden = [m for m in model if isinstance(m, torch.nn.Linear)][1:-1]
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        opt.zero_grad()
        mse = torch.mean((model(Xt) - Yt) ** 2)
        loss = mse + L2_HIDDEN * sum(torch.sum(m.weight**2) for m in hidden)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        rms = float(torch.sqrt(torch.mean((model(Xt) - Yt) ** 2)))
    Hx, Hr = input_maps(pendulum(), "state")
    return Network.from_torch(model, Hx, Hr), rms


@dataclass
class Instance:
    """A Thm 2 instance: network, loop, structure, sectors and the factored problem."""

    name: str
    network: Network
    loop: TrackingLoop
    d: float
    structure: LMIStructure
    alpha: np.ndarray
    beta: np.ndarray
    problem: LMIProblem


def thm2_instance(name: str, network: Network, k_xi: float, d: float, eps: float = 1e-6) -> Instance:
    """Thm 2 at ``r = 0``, sound chord sectors (gym_nntrack.certify.sectors), common half-width ``d``."""
    loop = TrackingLoop(pendulum(), k_xi)
    ss = loop.steady_state(np.zeros(1), network)
    sec = chord_sectors(network, ss.v, d)
    s = lmi_structure(network, loop, "local")
    prob = lmi_problem_from_structure(s, sec.alpha, sec.beta, d=d, eps=eps)
    return Instance(name, network, loop, d, s, sec.alpha, sec.beta, prob)


def verify(inst: Instance, P: np.ndarray, lam: np.ndarray) -> dict[str, float | bool]:
    """Independent checks with :mod:`gym_nntrack.certify.lmi`'s dense assembly (not the factored form).

    A region ratio ``c = max_j h_j P^-1 h_j' / d_j^2`` in ``(1, 1.01]`` (solver round-off) is
    absorbed by the exact rescaling ``(P, Lam) -> c (P, Lam)`` (the main LMI is homogeneous, the
    ratio scales by ``1/c``), as :func:`gym_nntrack.certify` does; ``rescaled`` reports it.
    Multipliers below zero by round-off are clipped to 0 first; the main LMI is then evaluated
    at the clipped values, so nothing is assumed.
    """
    lam = np.maximum(np.asarray(lam, dtype=np.float64), 0.0)
    try:
        slack = float(np.max(region_slack(inst.structure, P, None, inst.d)))
    except np.linalg.LinAlgError:
        slack = float("inf")
    rescaled = 1.0 < slack <= 1.01
    if rescaled:
        c = slack * (1.0 + 1e-9)  # a hair more, so that rounding cannot leave the ratio at 1 + ulp
        P, lam = c * P, c * lam
        slack = float(np.max(region_slack(inst.structure, P, None, inst.d)))
    M = main_lmi(inst.structure, P, lam, inst.alpha, inst.beta)
    max_eig = float(np.linalg.eigvalsh(M)[-1])
    min_eig_P = float(np.linalg.eigvalsh(P)[0])
    ok = max_eig < 0 and min_eig_P > 0 and slack <= 1.0 and bool(np.all(lam >= 0))
    return {
        "max_eig_main": max_eig,
        "min_eig_P": min_eig_P,
        "region_slack": slack,
        "rescaled": rescaled,
        "verified": ok,
    }


def unpack(prob: LMIProblem, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(P, lambda)`` from the solver vector."""
    return unpack_symmetric(y, prob.slices["P"], prob.meta["n_xt"]), np.asarray(y[prob.slices["lambda"]])


def select_d(name: str, net: Network, k_xi: float) -> float | None:
    """Largest ``d`` of :data:`D_CANDIDATES` at which Thm 2 is certifiable.

    Certifiable: the feasibility problem (objective dropped) solved by the low-rank solver's
    phase 1 gives a point that passes :func:`verify` (independent dense checks).
    """
    for d in D_CANDIDATES:
        inst = thm2_instance(name, net, k_xi, d)
        feas = dataclasses.replace(inst.problem, c=np.zeros_like(inst.problem.c))
        res = solve_lowrank(feas)
        if res.status == "optimal" and res.y is not None and verify(inst, *unpack(feas, res.y))["verified"]:
            return d
    return None


def build(force: bool = False, names: list[str] | None = None) -> dict[str, dict]:
    """Fit (or load) the networks (default: all) and pick their ``d``; writes ``benchmarks/data``."""
    DATA.mkdir(parents=True, exist_ok=True)
    meta_path = DATA / "networks.json"
    meta: dict[str, dict] = json.loads(meta_path.read_text()) if meta_path.exists() and not force else {}
    _, k_xi = lqr_gains()
    for name, widths in SIZES.items():
        if names is not None and name not in names:
            continue
        path = DATA / f"net_{name}.npz"
        m = meta.get(name)
        if m is not None and path.exists() and (m["d"] is not None or m.get("d_searched")) and not force:
            continue
        if path.exists() and m is not None and not force:
            net, rms, fit_s = Network.load(path), m["fit_rms"], m["fit_seconds"]
        else:
            t0 = time.perf_counter()
            net, rms = fit_network(widths)
            fit_s = time.perf_counter() - t0
            net.save(path)
        meta[name] = {
            "widths": list(widths),
            "d": None,
            "d_searched": False,
            "k_xi": k_xi,
            "fit_rms": rms,
            "fit_seconds": round(fit_s, 2),
            "l2_hidden": L2_HIDDEN,
            "seed": SEED,
            "sha256": net.sha256(),
        }
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
        meta[name]["d"] = select_d(name, net, k_xi)
        meta[name]["d_searched"] = True
        print(
            f"{name}: rms {rms:.4f}, fit {fit_s:.1f} s, Thm 2 verified at d = {meta[name]['d']}", flush=True
        )
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def load_instances(names: list[str] | None = None) -> list[Instance]:
    """The cached benchmark instances (building missing ones first)."""
    meta = build(names=names)
    out = []
    for name in names or list(SIZES):
        m = meta[name]
        if m["d"] is None:
            raise RuntimeError(f"network {name} has no certifiable d in {D_CANDIDATES}")
        net = Network.load(DATA / f"net_{name}.npz")
        if net.sha256() != m["sha256"]:
            raise RuntimeError(f"benchmarks/data/net_{name}.npz does not match networks.json (sha256)")
        out.append(thm2_instance(name, net, m["k_xi"], m["d"]))
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--force", action="store_true", help="refit every network")
    build(force=ap.parse_args().force)
