"""Certification over network size on networks generated at run time (issue 12, item 5).

Networks come from :mod:`generated` (families ``lqr-pendulum``, ``lqr-cart``, ``random-tanh``,
``random-relu``; any widths and depth; one network per seed), so no constant of the project was
tuned on them. For each network:

1. the edge of Thm 2 feasibility (r = 0): the largest common first-layer half-width ``d`` that
   ``certify`` certifies, by doubling/halving from ``d = 0.05`` and then ``--bisect`` bisection
   steps (a status other than ``certified`` counts as "not certifiable");
2. end-to-end ``certify`` (default solver, verification included) at ``d_in = edge / 2`` (well
   inside) and ``d_edge = edge`` (the edge), Thm 2 and (``--thm3``) Thm 3 at ``d_in``:
   wall time, interior-point iterations, status;
3. the same instances through the reference solver (``solver="cvxpy"``: cvxpy + Clarabel, dense
   PSD cones) where the main LMI has at most ``--reference-rows`` rows; statuses compared;
4. with ``--old-sectors``: the edge again with the earlier Thm 2 sector rule (``beta = sup phi'``
   over each box instead of the tight chord bound through ``v*``), and ``log det P`` of both
   rules at the old edge (the Thm 2 volume of ``E_P`` is ``-log det P / 2`` up to a constant).

Per size it prints median and max time, median iterations and the status agreement. BLAS is
limited to one thread inside ``certify`` (gym_nntrack.sdp.BLAS_THREADS), whatever the
environment says.

Run (default ~10 min on the shared 2-core machine)::

    python benchmarks/bench_scaling_generated.py
    python benchmarks/bench_scaling_generated.py --widths 16,32,64,128,256 --depths 2,4 --seeds 3
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from generated import FAMILIES, Generated, generate  # noqa: E402

from gym_nntrack import bounds, certify  # noqa: E402

D_START = 0.05
D_MIN, D_MAX = 1e-3, 2.0


@dataclass
class Row:
    """One timed ``certify`` call."""

    size: str
    family: str
    seed: int
    case: str
    d: float
    status: str
    time_s: float
    iterations: int | None
    reference: str | None = None
    extra: dict = field(default_factory=dict)


@contextlib.contextmanager
def old_sector_rule() -> Iterator[None]:
    """The Thm 2 sector rule before issue 12: ``beta = sup phi'`` over each box."""
    saved = bounds.chord_sup

    def loose(act, vstar, lo, hi):  # type: ignore[no-untyped-def]
        return act.slope_range(lo, hi)[1]

    bounds.chord_sup = loose
    try:
        yield
    finally:
        bounds.chord_sup = saved


def run_certify(g: Generated, d: float, theorem: str = "local", solver: str = "auto"):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    cert = certify(g.network, theorem=theorem, d=d, plant=g.plant, k_xi=g.k_xi, solver=solver)
    return cert, time.perf_counter() - t0


#: outcomes of every solve of the edge searches: certified / infeasible (verified dual) /
#: solver said infeasible but no dual certificate verified / other not_certified
OUTCOMES: dict[str, int] = {"certified": 0, "infeasible": 0, "infeasible unverified": 0, "other": 0}


def _outcome(cert) -> str:  # type: ignore[no-untyped-def]
    if cert.status in ("certified", "infeasible"):
        return cert.status
    return "infeasible unverified" if "no verified dual certificate" in cert.reason else "other"


def edge(g: Generated, steps: int) -> tuple[float | None, int]:
    """Largest certified d (doubling/halving from D_START, then bisection); and the solves used."""
    n = 0

    def ok(d: float) -> bool:
        nonlocal n
        n += 1
        cert = run_certify(g, d)[0]
        OUTCOMES[_outcome(cert)] += 1
        return cert.status == "certified"

    lo: float | None = None
    hi: float | None = None
    d = D_START
    if ok(d):
        lo = d
        while lo * 2 <= D_MAX and ok(lo * 2):
            lo *= 2
        hi = lo * 2
    else:
        hi = d
        while hi / 2 >= D_MIN:
            if ok(hi / 2):
                lo = hi / 2
                break
            hi /= 2
    if lo is None:
        return None, n
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo, n


def log_det_P(g: Generated, d: float) -> float | None:
    cert = run_certify(g, d)[0]
    return float(np.linalg.slogdet(cert.P)[1]) if cert.certified and cert.P is not None else None


def bench_one(g: Generated, args: argparse.Namespace, rows: list[Row], gains: list[dict]) -> None:
    size = "x".join(str(w) for w in g.widths)
    n_rows = 3 + sum(g.widths)
    t0 = time.perf_counter()
    d_edge, n_solves = edge(g, args.bisect)
    t_edge = time.perf_counter() - t0
    if args.old_sectors:
        with old_sector_rule():
            d_old, _ = edge(g, args.bisect)
        gain = {"size": size, "family": g.family, "seed": g.seed, "edge_new": d_edge, "edge_old": d_old}
        if d_old is not None:
            with old_sector_rule():
                gain["logdetP_old"] = log_det_P(g, d_old)
            gain["logdetP_new"] = log_det_P(g, d_old)
        gains.append(gain)
    print(
        f"  {g.family} {size} seed {g.seed}: edge d = {d_edge} ({n_solves} solves, {t_edge:.1f} s)",
        flush=True,
    )
    if d_edge is None:
        return
    cases = [("thm2 inside", "local", 0.5 * d_edge), ("thm2 edge", "local", d_edge)]
    if args.thm3:
        cases.append(("thm3 inside", "reference-set", 0.5 * d_edge))
    for case, theorem, d in cases:
        cert, t = run_certify(g, d, theorem)
        ref = None
        if n_rows <= args.reference_rows:
            ref = run_certify(g, d, theorem, solver="cvxpy")[0].status
        its = cert.solver.get("iterations")
        rows.append(Row(size, g.family, g.seed, case, d, cert.status, t, its, ref))
        note = "" if ref in (None, cert.status) else f"  REFERENCE: {ref}"
        print(f"    {case} d = {d:.4g}: {cert.status}, {t:.3f} s, {its} iterations{note}", flush=True)


def summarise(rows: list[Row]) -> list[str]:
    head = (
        "| size | case | n | median time s | max time s | median iterations | statuses "
        "| agrees with reference |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r.size, r.case) for r in rows}, key=lambda k: (int(k[0].split("x")[0]), len(k[0]), k[1]))
    for size, case in keys:
        sel = [r for r in rows if r.size == size and r.case == case]
        times = [r.time_s for r in sel]
        its = [r.iterations for r in sel if r.iterations is not None]
        stats = ", ".join(f"{s} {sum(r.status == s for r in sel)}" for s in sorted({r.status for r in sel}))
        # the reference is conclusive when it certifies or proves infeasibility (a Clarabel solution
        # that fails the independent check, "not_certified", decides nothing)
        refd = [r for r in sel if r.reference is not None and r.reference != "not_certified"]
        inconclusive = sum(r.reference == "not_certified" for r in sel)
        agree = f"{sum(r.reference == r.status for r in refd)}/{len(refd)}" if refd else "-"
        if inconclusive:
            agree += f" ({inconclusive} reference not_certified)"
        if not refd and not inconclusive:
            agree = "not run"
        med_it = statistics.median(its) if its else "-"
        lines.append(
            f"| {size} | {case} | {len(sel)} | {statistics.median(times):.3f} | {max(times):.3f} | "
            f"{med_it} | {stats} | {agree} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--widths", default="16,32,64", help="hidden-layer widths")
    ap.add_argument("--depths", default="2", help="numbers of hidden layers")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--bisect", type=int, default=3, help="bisection steps at the feasibility edge")
    ap.add_argument("--reference-rows", type=int, default=40, help="largest LMI for the cvxpy reference")
    ap.add_argument("--thm3", action="store_true", help="also time Thm 3 at d_in")
    ap.add_argument("--old-sectors", action="store_true", help="measure the edge with the earlier beta rule")
    args = ap.parse_args(argv)
    rows: list[Row] = []
    gains: list[dict] = []
    t0 = time.perf_counter()
    for depth in (int(x) for x in args.depths.split(",")):
        for width in (int(x) for x in args.widths.split(",")):
            for family in args.families.split(","):
                for seed in range(args.seeds):
                    bench_one(generate(family, (width,) * depth, seed), args, rows, gains)
    print()
    print("\n".join(summarise(rows)))
    if gains:
        print()
        print(
            "| network | seed | edge d, earlier beta | edge d, tight beta "
            "| log det P at the earlier edge (earlier / tight) |"
        )
        print("|---|---|---|---|---|")
        for g in gains:
            ld = (
                f"{g.get('logdetP_old'):.2f} / {g.get('logdetP_new'):.2f}"
                if g.get("logdetP_old") is not None and g.get("logdetP_new") is not None
                else "-"
            )
            print(f"| {g['family']} {g['size']} | {g['seed']} | {g['edge_old']} | {g['edge_new']} | {ld} |")
    print(f"\nedge-search solves: {OUTCOMES}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
