"""Thm 2 certification time over network size: cvxpy formulations vs gym_nntrack.sdp backends.

For each network of :mod:`networks` (tanh nets fitted to a saturated LQR, Thm 2 at r = 0 with the
network's cached d) and each method, one fresh subprocess measures (best of ``--repeat``):

* ``wall``: end to end from (network, loop, d) to a verified answer -- steady state, sound
  sectors (gym_nntrack.certify.sectors), LMI structure (gym_nntrack.certify.lmi), problem build, solve and the
  independent check (dense main LMI of gym_nntrack.certify.lmi, eigenvalues);
* ``solver``: time inside the solver (Clarabel's own timer; the whole barrier method for
  ``lowrank``; cvxpy's ``solver_stats.solve_time``, not reported for CVXOPT);
* iterations, status, peak RSS of the subprocess (``ru_maxrss``) and its RSS after imports;
* verification: max eigenvalue of the assembled main LMI (< 0), min eigenvalue of P (> 0), the
  largest region ratio ``h_j P^-1 h_j' / d_j^2`` (<= 1).

Methods: ``cvxpy+clarabel`` (gym_nntrack.certify.lmi.LMIProblem, the straightforward formulation),
``cvxpy+cvxopt`` (same problem, CVXOPT, if installed), ``clarabel`` (gym_nntrack.sdp direct
conic assembly), ``lowrank`` (``gym_nntrack.sdp.solve_lowrank`` with its default, the
primal-dual NT predictor-corrector method on the factored data, ``solve_primal_dual``) and
``lowrank-barrier`` (the same function's primal barrier method, 500 Newton steps), and
``certify-lowrank``: ``gym_nntrack.certify(net, theorem="local", d, k_xi, solver="lowrank")``
end to end, i.e. with ``Certificate.verify``'s floating-point error bound on the main LMI
(status column: the ladder attempt that certified, the margin used and that bound). The
speed-up column is against cvxpy+clarabel, or cvxpy+cvxopt where cvxpy+clarabel is skipped
(both: the straightforward cvxpy formulation, same run). Sizes
where a dense-PSD-cone solver needs minutes or GBs (docs/design.md section 6) are skipped with the
scaling-block size from the formula ``(N(N+1)/2)^2`` doubles, not timed.

Run: ``python benchmarks/bench_scaling.py [--sizes 2x5,2x16] [--repeat 3]``. BLAS threads are
pinned to one (``OPENBLAS_NUM_THREADS=1``) in every subprocess: on this shared 2-core machine a
multi-threaded OpenBLAS made small factorisations up to 20x slower.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
METHODS = ("cvxpy+clarabel", "cvxpy+cvxopt", "clarabel", "lowrank", "lowrank-barrier", "certify-lowrank")
DENSE_CONE_LIMIT_GB = 0.2  # skip dense-PSD-cone solvers whose scaling block exceeds this
CVXOPT_MAX_N = 200  # docs/design.md section 6: CVXOPT took 69 s at 2x128 (N = 259)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _lmi_size(name: str) -> int:
    from networks import SIZES

    return 3 + sum(SIZES[name])


def skip_reason(name: str, method: str) -> str | None:
    """Why a method is not timed at this size (None: run it)."""
    N = _lmi_size(name)
    dense_gb = (N * (N + 1) / 2) ** 2 * 8 / 1e9
    if method in ("cvxpy+clarabel", "clarabel") and dense_gb > DENSE_CONE_LIMIT_GB:
        return f"skipped: dense PSD cone ({N}x{N}) needs a {dense_gb:.2g} GB scaling block"
    if method == "cvxpy+cvxopt":
        try:
            import cvxopt  # noqa: F401
        except ImportError:
            return "skipped: cvxopt not installed"
        if N > CVXOPT_MAX_N:
            return f"skipped: {N}x{N} LMI (docs/design.md: 69 s at 259x259)"
    return None


def run_one(name: str, method: str, repeat: int) -> dict:
    """Measure one (size, method) in this process; returns the JSON-able record."""
    import numpy as np
    from networks import DATA, thm2_instance, unpack, verify

    from gym_nntrack import Network, certify
    from gym_nntrack.certify.backends.cvxpy import CvxpyProblem
    from gym_nntrack.certify.sectors import chord_sectors
    from gym_nntrack.sdp import solve_clarabel, solve_lowrank

    meta = json.loads((DATA / "networks.json").read_text())[name]
    net = Network.load(DATA / f"net_{name}.npz")
    d, k_xi = meta["d"], meta["k_xi"]
    if d is None:
        return {"status": "no certifiable d", "skipped": "no d in the candidate list verified"}
    import cvxpy  # noqa: F401  (import cost outside the timed region for every method)

    rss_base = _rss_mb()
    best: dict | None = None
    for _ in range(repeat):
        extra: dict = {}
        t0 = time.perf_counter()
        inst = thm2_instance(name, net, k_xi, d)
        if method.startswith("cvxpy"):
            ss = inst.loop.steady_state(np.zeros(1), net)
            sec = chord_sectors(net, ss.v, d)
            solver = "CLARABEL" if method == "cvxpy+clarabel" else "CVXOPT"
            sol = CvxpyProblem(inst.structure).solve(sec, d, eps=1e-6, solver=solver)
            status, P, lam = sol.status, sol.P, sol.lam
            st = sol.solver.get("solve_time_s")
            solver_time = float(st) if st is not None else float("nan")
            iters = sol.solver.get("iterations")
        elif method == "certify-lowrank":
            # end to end through the public API: problem build, solve (margin raised to the
            # check's float-error bound), Certificate.verify's checks; "optimal" = certified
            cert = certify(net, theorem="local", d=d, k_xi=k_xi, solver="lowrank")
            status = "optimal" if cert.certified else cert.status
            solver_time = float(cert.solver.get("solve_time_s", float("nan")))
            iters = cert.solver.get("iterations")
            P, lam = cert.P, cert.lam
            extra = {
                "certified": cert.certified,
                "attempt": cert.solver.get("attempt"),
                "eps_used": cert.eps,
                "main_lmi_error_bound": cert.margins.get("main_lmi_error_bound"),
            }
        elif method == "lowrank-barrier":
            res = solve_lowrank(inst.problem, method="barrier")
            status, solver_time, iters = res.status, res.solve_time, res.iterations
            P, lam = unpack(inst.problem, res.y) if res.y is not None else (None, None)
        else:
            res = (solve_clarabel if method == "clarabel" else solve_lowrank)(inst.problem)
            status, solver_time, iters = res.status, res.solve_time, res.iterations
            P, lam = unpack(inst.problem, res.y) if res.y is not None else (None, None)
        checks = verify(inst, P, lam) if P is not None else {"verified": False}
        wall = time.perf_counter() - t0
        rec = {
            "wall_s": wall,
            "solver_s": solver_time,
            "iterations": iters,
            "status": status,
            "trace_P": float(np.trace(P)) if P is not None else None,
            **checks,
            **extra,
        }
        if best is None or wall < best["wall_s"]:
            best = rec
    assert best is not None
    best["rss_base_mb"] = rss_base
    best["rss_peak_mb"] = _rss_mb()
    best["N"] = inst.structure.size
    best["d"] = d
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description="Thm 2 certification time over network size")
    ap.add_argument("--sizes", default="2x5,2x16,2x32,2x64,2x128,3x64")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per (size, method)")
    ap.add_argument("--one", nargs=2, metavar=("SIZE", "METHOD"), help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, help="also write the records to this file")
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one[0], args.one[1], args.repeat)))
        return
    from networks import build

    build(names=args.sizes.split(","))
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    records: list[dict] = []
    for name in args.sizes.split(","):
        base: dict | None = None
        for method in args.methods.split(","):
            reason = skip_reason(name, method)
            if reason is None:
                cmd = [
                    sys.executable,
                    str(Path(__file__)),
                    "--one",
                    name,
                    method,
                    "--repeat",
                    str(args.repeat),
                ]
                try:
                    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
                    line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
                    rec = (
                        json.loads(line)
                        if line.startswith("{")
                        else {"status": "crashed", "error": out.stderr[-300:]}
                    )
                except subprocess.TimeoutExpired:
                    rec = {"status": f"timeout > {args.timeout:.0f} s"}
            else:
                rec = {"status": reason}
            rec.update(size=name, method=method)
            if method in ("cvxpy+clarabel", "cvxpy+cvxopt") and "wall_s" in rec and base is None:
                base = rec
            if base is not None and "wall_s" in rec:
                rec["speedup_vs_cvxpy_clarabel"] = base["wall_s"] / rec["wall_s"]
                rec["baseline"] = base["method"]
            records.append(rec)
            print(_row(rec), flush=True)
    if args.json:
        args.json.write_text(json.dumps(records, indent=2) + "\n")


def _fmt(x: object, spec: str) -> str:
    return format(x, spec) if isinstance(x, (int, float)) and x == x else "-"


def _row(r: dict) -> str:
    if "wall_s" not in r:
        return f"| {r['size']} | {r['method']} | {r['status']} |" + " |" * 9
    if r["method"] == "certify-lowrank":
        status = (
            f"certified (attempt {r['attempt']}, eps {r['eps_used']:.2g}, err bound "
            f"{r['main_lmi_error_bound']:.2g})"
            if r.get("certified")
            else r["status"]
        )
        r = dict(r, status=status)
    return (
        f"| {r['size']} | {r['method']} | {r['status']} | {_fmt(r['wall_s'] * 1e3, '.1f')} ms"
        f" | {_fmt(r['solver_s'] * 1e3, '.1f')} ms | {_fmt(r['iterations'], 'd')}"
        f" | {_fmt(r['rss_peak_mb'] - r['rss_base_mb'], '.0f')} MB ({_fmt(r['rss_peak_mb'], '.0f')})"
        f" | {('yes*' if r.get('rescaled') else 'yes') if r['verified'] else 'NO'}"
        f" | {_fmt(r.get('trace_P'), '.6g')} | {_fmt(r['max_eig_main'], '.2e')}"
        f" | {_fmt(r['min_eig_P'], '.2e')} | {_fmt(r.get('speedup_vs_cvxpy_clarabel'), '.2f')} |"
    )


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    main()
