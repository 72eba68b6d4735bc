"""End-to-end certification time for Thm 1/2/3 on 2x5 pendulum networks, per solver backend.

Measures ``gym_nntrack.certify`` (steady state, sectors, solve, independent verification) with
each ``solver=`` in the same run, interleaved:

* ``cvxpy``    -- :class:`gym_nntrack.certify.lmi.LMIProblem` compiled by cvxpy, solved by Clarabel (the
  baseline of the ratio columns);
* ``clarabel`` -- :class:`gym_nntrack.sdp.StructureSDP`, Clarabel's conic form assembled directly
  (chosen by ``solver="auto"``, the default, up to ``AUTO_LOWRANK_ABOVE`` LMI rows);
* ``lowrank``  -- the factored barrier method :func:`gym_nntrack.sdp.solve_lowrank`.

The ``auto`` column is the backend that ``solver="auto"`` (the ``certify`` default) picks for the
case, from one extra untimed call (it runs the chosen backend, so its times are that column's).

``cold`` = first call for a network/loop/theorem (the problem is built: cvxpy compilation, or
the direct conic assembly); ``warm`` = later calls (the built problem is reused, only the
numbers change) -- what a d search or a user re-certifying sees. Medians. Ratios are
``cvxpy / solver`` (> 1: faster than the cvxpy formulation).
Usage: ``python benchmarks/bench_certify.py [--repeats N] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from gym_nntrack import Network, certify

certify_mod = importlib.import_module("gym_nntrack.certify.backends")
ROOT = Path(__file__).resolve().parents[1]
AUTHORS = ROOT / "tests" / "data" / "authors_2x5_tanh_biasfree.npz"


def cases() -> list[tuple[str, Network, dict[str, Any]]]:
    net = Network.load(AUTHORS)
    out = [
        ("authors 2x5, regulation, Thm 1", net, {"theorem": "global", "integrator": False}),
        (
            "authors 2x5, regulation, Thm 2 d=0.345",
            net,
            {"theorem": "local", "d": 0.345, "integrator": False},
        ),
        ("authors 2x5, tracking, Thm 1", net, {"theorem": "global"}),
        ("authors 2x5, tracking, Thm 2 d=0.2", net, {"theorem": "local", "d": 0.2}),
        ("authors 2x5, tracking, Thm 3 d=0.1 sound", net, {"theorem": "reference-set", "d": 0.1}),
        (
            "authors 2x5, tracking, Thm 3 d=0.1 paper",
            net,
            {"theorem": "reference-set", "d": 0.1, "sectors": "paper"},
        ),
    ]
    try:
        from gym_nntrack.model.network import default_network

        dn = default_network()
        out += [
            ("default net, Thm 1", dn, {"theorem": "global"}),
            ("default net, Thm 2 d=0.345", dn, {"theorem": "local", "d": 0.345}),
            ("default net, Thm 3 d=0.345 sound", dn, {"theorem": "reference-set", "d": 0.345}),
        ]
    except (ImportError, FileNotFoundError, ValueError):
        pass
    return out


SOLVERS = ("cvxpy", "clarabel", "lowrank")


def timed(net: Network, kw: dict[str, Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    cert = certify(net, **kw)
    return time.perf_counter() - t0, cert


def measure(net: Network, kw: dict[str, Any], repeats: int) -> dict[str, Any]:
    """Cold and warm times of every solver on one case (interleaved, so load hits all alike)."""
    cold: dict[str, list[float]] = {s: [] for s in SOLVERS}
    warm: dict[str, list[float]] = {s: [] for s in SOLVERS}
    certs: dict[str, Any] = {}
    for _ in range(max(3, repeats // 3)):
        for s in SOLVERS:
            certify_mod._CACHE.clear()
            t, certs[s] = timed(net, dict(kw, solver=s))
            cold[s].append(t)
    for _ in range(repeats):
        for s in SOLVERS:
            warm[s].append(timed(net, dict(kw, solver=s))[0])
    auto = certify(net, **kw)
    out: dict[str, Any] = {"auto": f"{auto.solver.get('backend')} ({auto.status})"}
    for s in SOLVERS:
        c = certs[s]
        out[s] = {
            "status": c.status,
            "attempt": c.solver.get("attempt"),
            "trace_P": c.trace_P if c.P is not None else None,
            "cold_s": statistics.median(cold[s]),
            "warm_s": statistics.median(warm[s]),
            "solve_s": c.solver.get("solve_time_s"),
            "iterations": c.solver.get("iterations"),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--json", default=None, help="write the measurements as JSON")
    args = ap.parse_args()
    import cvxpy  # noqa: F401  (import time is not part of any measurement)

    certify(cases()[0][1], theorem="local", integrator=False)  # first use of every library
    rows = []
    for name, net, kw in cases():
        rows.append({"case": name, **measure(net, kw, args.repeats)})
    print(
        f"{'case':40s} {'status (cvxpy/clarabel/lowrank)':34s} {'cold ms cv/cl/lr':>20s} "
        f"{'warm ms cv/cl/lr':>20s} {'warm x cl':>9s} {'warm x lr':>9s} {'cold x cl':>9s} "
        f"{'trP rel diff cl/lr':>19s}  auto"
    )
    for r in rows:
        cv, cl, lr = (r[s] for s in SOLVERS)
        st = "/".join(
            f"{x['status']}" + (f"({x['attempt']})" if x["attempt"] != 1 else "") for x in (cv, cl, lr)
        )

        def rel(x: dict[str, Any], ref: dict[str, Any] = cv) -> str:
            if ref["trace_P"] is None or x["trace_P"] is None:
                return "-"
            return f"{abs(x['trace_P'] - ref['trace_P']) / ref['trace_P']:.1e}"

        print(
            f"{r['case']:40s} {st:34s} "
            f"{1e3 * cv['cold_s']:6.1f}/{1e3 * cl['cold_s']:5.1f}/{1e3 * lr['cold_s']:6.1f} "
            f"{1e3 * cv['warm_s']:6.1f}/{1e3 * cl['warm_s']:5.1f}/{1e3 * lr['warm_s']:6.1f} "
            f"{cv['warm_s'] / cl['warm_s']:9.2f} {cv['warm_s'] / lr['warm_s']:9.2f} "
            f"{cv['cold_s'] / cl['cold_s']:9.2f} {rel(cl):>9s}/{rel(lr):>9s}  {r['auto']}"
        )
    target = 0.020
    for s in SOLVERS:
        w = [r[s]["warm_s"] for r in rows]
        c = [r[s]["cold_s"] for r in rows]
        print(
            f"{s:8s}: warm median {1e3 * float(np.median(w)):6.1f} ms (max {1e3 * max(w):6.1f}), "
            f"cold median {1e3 * float(np.median(c)):6.1f} ms (max {1e3 * max(c):6.1f}); "
            f"cases with warm <= {1e3 * target:.0f} ms: {sum(x <= target for x in w)}/{len(w)}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
