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
3. the same instances through the reference solver in the same run (``--reference clarabel``, the
   default: the direct Clarabel assembly, ``solver="clarabel"``; ``--reference cvxpy``: cvxpy +
   Clarabel), dense PSD cones, where the main LMI has at most ``--reference-rows`` rows; statuses
   compared, the time ratio fast / reference and the relative trace P difference printed;
4. with ``--old-sectors``: the edge again with the earlier Thm 2 sector rule (``beta = sup phi'``
   over each box instead of the tight chord bound through ``v*``), and ``log det P`` of both
   rules at the old edge (the Thm 2 volume of ``E_P`` is ``-log det P / 2`` up to a constant).

Per size it prints median and max time, median and max iterations, the status agreement and the
median time ratio against the reference. BLAS and OpenMP (numpy, scipy, torch if loaded) are
pinned to one thread for the whole run (environment variables set before numpy is imported, and
threadpoolctl), and the 1-minute load average is printed at the start and the end (the machine
is shared).

Run (default ~10 min on the shared 2-core machine)::

    python benchmarks/bench_scaling_generated.py
    python benchmarks/bench_scaling_generated.py --widths 16,32,64,128,256 --depths 2,4 --seeds 3
    python benchmarks/bench_scaling_generated.py --widths 64,128,256 --fixed-d 0.02,0.05  # no edge search
    python benchmarks/bench_scaling_generated.py --quick  # the issue's sizes at d = 0.03 (~2-4 min idle)

``--dual-scaling``: instead of the above, the first interior-point solve of ``certify(...,
solver="lowrank")`` (Thm 2, each ``--fixed-d``, default 0.03) on each network is captured and
solved again by the primal-dual method and by the experimental dual-scaling method
(``benchmarks/experiments/dual_scaling.py``), alternating; per solve: status, iterations, time, ms per
iteration, objective relative to the primal-dual one, smallest block eigenvalue::

    python benchmarks/bench_scaling_generated.py --quick --dual-scaling  # 2x64-2x256, ~1-2 min idle

``--quick``: the target sizes of issue 12 (2x64, 2x128, 4x64, 2x256) of ``lqr-pendulum``,
``lqr-cart`` and ``random-tanh`` (seed 0) at the fixed ``d = 0.03``, Thm 2, plus the 2x5 case
(``benchmarks/data/net_2x5.npz`` at its ``d = 0.345``, median of 20 calls after a warm-up); no
edge search, no reference (every main LMI has more than 40 rows).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import argparse  # noqa: E402
import contextlib  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from generated import FAMILIES, Generated, generate  # noqa: E402

from gym_nntrack import certify  # noqa: E402
from gym_nntrack.certify import sectors as bounds  # noqa: E402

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
    ref_time_s: float | None = None
    trace_rel: float | None = None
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


def _pin_threads() -> None:
    """One BLAS/OpenMP thread for the whole run (threadpoolctl; torch too when it is loaded)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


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
    if args.fixed_d:
        d_edge, n_solves = None, 0
        cases = [(f"thm2 d={d:g}", "local", d) for d in args.fixed_d]
        if args.thm3:
            cases += [(f"thm3 d={d:g}", "reference-set", d) for d in args.fixed_d]
    else:
        d_edge, n_solves = edge(g, args.bisect)
        cases = []
        if d_edge is not None:
            cases = [("thm2 inside", "local", 0.5 * d_edge), ("thm2 edge", "local", d_edge)]
            if args.thm3:
                cases.append(("thm3 inside", "reference-set", 0.5 * d_edge))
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
    if not args.fixed_d:
        print(
            f"  {g.family} {size} seed {g.seed}: edge d = {d_edge} ({n_solves} solves, {t_edge:.1f} s)",
            flush=True,
        )
    for case, theorem, d in cases:
        cert, t = run_certify(g, d, theorem, solver=args.solver)
        row = Row(size, g.family, g.seed, case, d, cert.status, t, cert.solver.get("iterations"))
        if n_rows <= args.reference_rows:
            ref, row.ref_time_s = run_certify(g, d, theorem, solver=args.reference)
            row.reference = ref.status
            if cert.certified and ref.certified:
                row.trace_rel = (cert.trace_P - ref.trace_P) / ref.trace_P
        rows.append(row)
        note = "" if row.reference in (None, cert.status) else f"  REFERENCE: {row.reference}"
        if row.ref_time_s is not None:
            note += f"  (reference {row.ref_time_s:.3f} s, attempt {ref.solver.get('attempt')}"
            note += "" if row.trace_rel is None else f", trace P rel. diff {row.trace_rel:+.1e}"
            note += ")"
        if not cert.certified:
            note += f"\n      reason: {cert.reason[:300]}"
        print(
            f"    {g.family} {size} {case} d = {d:.4g}: {cert.status}, {t:.3f} s, {row.iterations} "
            f"iterations (attempt {cert.solver.get('attempt')}){note}",
            flush=True,
        )


#: ``--quick``: the sizes of issue 12's targets
QUICK_WIDTHS = ((64, 64), (128, 128), (64, 64, 64, 64), (256, 256))
QUICK_FAMILIES = ("lqr-pendulum", "lqr-cart", "random-tanh")
QUICK_D = 0.03


def time_2x5(calls: int = 20) -> tuple[str, float, float]:
    """Status, median and minimum time of ``certify`` on ``benchmarks/data/net_2x5.npz`` (Thm 2 at
    its stored ``d``, r = 0), after one warm-up call."""
    import json

    from gym_nntrack import Network

    data = Path(__file__).resolve().parent / "data"
    meta = json.loads((data / "networks.json").read_text())["2x5"]
    net = Network.load(data / "net_2x5.npz")
    call = lambda: certify(net, theorem="local", d=meta["d"], reference=0.0, k_xi=meta["k_xi"])  # noqa: E731
    status = call().status
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return status, statistics.median(times), min(times)


def _agreement(sel: list[Row]) -> str:
    # the reference is conclusive when it certifies or proves infeasibility (a Clarabel solution
    # that fails the independent check, "not_certified", decides nothing)
    refd = [r for r in sel if r.reference is not None and r.reference != "not_certified"]
    inconclusive = sum(r.reference == "not_certified" for r in sel)
    if not refd and not inconclusive:
        return "not run"
    agree = f"{sum(r.reference == r.status for r in refd)}/{len(refd)}" if refd else "-"
    return agree + (f" ({inconclusive} reference not_certified)" if inconclusive else "")


def summarise(rows: list[Row]) -> list[str]:
    head = (
        "| size | case | n | median time s | max time s | median / max iterations | statuses "
        "| agrees with reference | median time ratio fast / reference | max trace P rel. diff |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted(
        {(r.size, r.case) for r in rows},
        key=lambda k: (len(k[0].split("x")), int(k[0].split("x")[0]), k[1]),
    )
    for size, case in keys:
        sel = [r for r in rows if r.size == size and r.case == case]
        times = [r.time_s for r in sel]
        its = [r.iterations for r in sel if r.iterations is not None]
        stats = ", ".join(f"{s} {sum(r.status == s for r in sel)}" for s in sorted({r.status for r in sel}))
        ratios = [r.time_s / r.ref_time_s for r in sel if r.ref_time_s]
        rels = [abs(r.trace_rel) for r in sel if r.trace_rel is not None]
        med_it = f"{statistics.median(its):g} / {max(its)}" if its else "-"
        ratio = f"{statistics.median(ratios):.3f}" if ratios else "-"
        rel = f"{max(rels):.1e}" if rels else "-"
        lines.append(
            f"| {size} | {case} | {len(sel)} | {statistics.median(times):.3f} | {max(times):.3f} | "
            f"{med_it} | {stats} | {_agreement(sel)} | "
            f"{ratio} | {rel} |"
        )
    return lines


def _networks(args: argparse.Namespace) -> list[tuple[tuple[int, ...], str, int]]:
    """``(widths, family, seed)`` of the run: ``--quick``'s list, or depths x widths x families x seeds."""
    if args.quick:
        return [(w, f, 0) for w in QUICK_WIDTHS for f in QUICK_FAMILIES]
    return [
        ((width,) * depth, family, seed)
        for depth in (int(x) for x in args.depths.split(","))
        for width in (int(x) for x in args.widths.split(","))
        for family in args.families.split(",")
        for seed in range(args.seeds)
    ]


def capture_first_solve(g: Generated, d: float):  # type: ignore[no-untyped-def]
    """The :class:`~gym_nntrack.sdp.LMIProblem` and keywords of the first primal-dual solve inside
    ``certify(..., solver="lowrank")`` (Thm 2 at ``d``)."""
    import gym_nntrack.sdp.barrier as barrier

    class _Captured(Exception):
        pass

    got: dict = {}
    original = barrier.solve_primal_dual

    def spy(problem, **kw):  # type: ignore[no-untyped-def]
        got.update(problem=problem, kw=kw)
        raise _Captured

    barrier.solve_primal_dual = spy
    try:
        with contextlib.suppress(_Captured):
            run_certify(g, d, solver="lowrank")
    finally:
        barrier.solve_primal_dual = original
    return got["problem"], got["kw"]


def compare_dual_scaling(args: argparse.Namespace) -> None:
    """``--dual-scaling``: the primal-dual and the dual-scaling method on the same captured problems."""
    from experiments.dual_scaling import solve_dual_scaling

    from gym_nntrack.sdp.primal_dual import solve_primal_dual

    keep = ("tol_gap_rel", "max_iter", "multiplier_penalty", "margin_rule")
    print(
        "| network | d | method | status | iterations | time s | ms / iteration | objective / PD | min eig |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for widths, family, seed in _networks(args):
        g = generate(family, widths, seed)
        for d in args.fixed_d or [QUICK_D]:
            pb, kw = capture_first_solve(g, d)
            pd = solve_primal_dual(pb, **kw)
            ds = solve_dual_scaling(pb, **{k: v for k, v in kw.items() if k in keep})
            for name, res in (("primal-dual", pd), ("dual-scaling", ds)):
                ratio = res.objective / pd.objective if pd.objective else float("nan")
                mine = float(np.min(pb.min_eigenvalues(res.y))) if res.y is not None else float("nan")
                print(
                    f"| {family} {'x'.join(map(str, widths))} | {d:g} | {name} | {res.status} | "
                    f"{res.iterations} | "
                    f"{res.solve_time:.3f} | {1e3 * res.solve_time / max(res.iterations, 1):.1f} | "
                    f"{ratio:.6f} | {mine:.1e} |",
                    flush=True,
                )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--widths", default="16,32", help="hidden-layer widths")
    ap.add_argument("--depths", default="2", help="numbers of hidden layers")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--bisect", type=int, default=3, help="bisection steps at the feasibility edge")
    ap.add_argument("--reference-rows", type=int, default=40, help="largest LMI for the reference solver")
    ap.add_argument("--solver", default="auto", help="solver under test (auto: lowrank above 24 rows)")
    ap.add_argument("--reference", default="clarabel", choices=("clarabel", "cvxpy"), help="reference solver")
    ap.add_argument(
        "--fixed-d",
        type=lambda s: [float(x) for x in s.split(",")],
        default=None,
        help="comma-separated d values instead of the edge search",
    )
    ap.add_argument("--thm3", action="store_true", help="also time Thm 3 at d_in")
    ap.add_argument("--old-sectors", action="store_true", help="measure the edge with the earlier beta rule")
    ap.add_argument("--quick", action="store_true", help="issue 12's target sizes at d = 0.03, and 2x5")
    ap.add_argument("--dual-scaling", action="store_true", help="primal-dual vs dual-scaling")
    args = ap.parse_args(argv)
    if args.quick:
        args.fixed_d = [QUICK_D]
    _pin_threads()
    rows: list[Row] = []
    gains: list[dict] = []
    load0 = os.getloadavg()
    print(f"load average at start: {load0[0]:.2f} (1 min), {load0[1]:.2f} (5 min)", flush=True)
    print(f"gym_nntrack from {Path(sys.modules['gym_nntrack'].__file__).parent}", flush=True)
    t0 = time.perf_counter()
    if args.dual_scaling:
        compare_dual_scaling(args)
        load = os.getloadavg()[0]
        print(f"total {time.perf_counter() - t0:.0f} s; load average at the end: {load:.2f} (1 min)")
        return 0
    if args.quick:
        status, med, low = time_2x5()
        print(
            f"  2x5 (net_2x5.npz, d = 0.345): {status}, median {1e3 * med:.1f} ms, min {1e3 * low:.1f} ms",
            flush=True,
        )
    for widths, family, seed in _networks(args):
        bench_one(generate(family, widths, seed), args, rows, gains)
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
    load1 = os.getloadavg()
    print(f"total {time.perf_counter() - t0:.0f} s; load average at the end: {load1[0]:.2f} (1 min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
