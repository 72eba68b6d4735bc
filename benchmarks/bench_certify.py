"""End-to-end certification time for Thm 1/2/3 on 2x5 pendulum networks.

Measures ``gym_nntrack.certify`` (steady state, sectors, solve, independent verification)
three ways in the same run:

* ``cold``     -- first call for a network/loop/theorem (builds and compiles the cvxpy problem);
* ``warm``     -- later calls (the compiled, parametrised problem is reused; only the parameters
  change) -- what a d search or a user re-certifying sees;
* ``baseline`` -- the straightforward formulation: a fresh cvxpy problem built and compiled for
  every call (the cache is cleared before each call).

Prints a table with wall time, Clarabel's own solve time, iterations and the ratio
``baseline / warm``. Usage: ``python benchmarks/bench_certify.py [--repeats N] [--json OUT]``.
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

certify_mod = importlib.import_module("gym_nntrack.certify")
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
        from gym_nntrack.network import default_network

        dn = default_network()
        out += [
            ("default net, Thm 1", dn, {"theorem": "global"}),
            ("default net, Thm 2 d=0.345", dn, {"theorem": "local", "d": 0.345}),
            ("default net, Thm 3 d=0.345 sound", dn, {"theorem": "reference-set", "d": 0.345}),
        ]
    except (ImportError, FileNotFoundError, ValueError):
        pass
    return out


def timed(net: Network, kw: dict[str, Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    cert = certify(net, **kw)
    return time.perf_counter() - t0, cert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--json", default=None, help="write the measurements as JSON")
    args = ap.parse_args()
    import cvxpy  # noqa: F401  (import time is not part of any measurement)

    rows = []
    for name, net, kw in cases():
        certify_mod._CACHE.clear()
        cold, cert = timed(net, kw)
        warm = [timed(net, kw)[0] for _ in range(args.repeats)]
        base = []
        for _ in range(max(3, args.repeats // 3)):
            certify_mod._CACHE.clear()
            base.append(timed(net, kw)[0])
        row = {
            "case": name,
            "status": cert.status,
            "trace_P": cert.trace_P,
            "cold_s": cold,
            "warm_s": statistics.median(warm),
            "baseline_s": statistics.median(base),
            "clarabel_solve_s": cert.solver.get("solve_time_s"),
            "iterations": cert.solver.get("iterations"),
        }
        if cert.certified and cert.theorem == "reference-set":
            row["reference_range"] = [float(cert.reference_range[0][0]), float(cert.reference_range[1][0])]
        rows.append(row)
    hdr = f"{'case':44s} {'status':13s} {'cold ms':>8s} {'warm ms':>8s} {'base ms':>8s} {'base/warm':>9s}"
    hdr += f" {'solver ms':>9s} {'iters':>5s}"
    print(hdr)
    for r in rows:
        st = r["clarabel_solve_s"]
        print(
            f"{r['case']:44s} {r['status']:13s} {1e3 * r['cold_s']:8.1f} {1e3 * r['warm_s']:8.1f} "
            f"{1e3 * r['baseline_s']:8.1f} {r['baseline_s'] / r['warm_s']:9.2f} "
            f"{'-' if st is None else f'{1e3 * st:9.2f}':>9s} {r['iterations'] or '-':>5}"
        )
    target = 0.020
    warm_all = [r["warm_s"] for r in rows]
    print(
        f"\nwarm end-to-end median over cases: {1e3 * float(np.median(warm_all)):.1f} ms "
        f"(issue target for 2x5: {1e3 * target:.0f} ms)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
