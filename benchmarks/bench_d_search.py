"""d-search scores on the shipped default network: reference range vs union volume (Thm 2 / Thm 3).

``certify(default_network(), theorem=..., d=0.345, sectors="sound", optimize_d=...)`` with the
default backend (``solver="auto"``) for Thm 3 (objectives ``trace`` and ``range``; no search,
score ``"range"``, score ``"union"``) and Thm 2 (objective ``trace``; no search, ``True`` =
score ``"volume"``). Prints a markdown table: status, reference range (Thm 3), union /
ellipsoid volume ``Certificate.state_volume()`` (default arguments), trace P, the d found,
the number of solves of the search and the wall time of the whole ``certify`` call.
Usage: ``python benchmarks/bench_d_search.py``.
"""

from __future__ import annotations

import inspect
import time

import numpy as np

from gym_nntrack import Certificate, certify
from gym_nntrack.model.network import default_network

D0 = 0.345
NAMES = {"local": "Thm 2", "reference-set": "Thm 3"}
RUNS: tuple[tuple[str, str, bool | str], ...] = (
    ("reference-set", "trace", False),
    ("reference-set", "trace", "range"),
    ("reference-set", "trace", "union"),
    ("reference-set", "range", False),
    ("reference-set", "range", "range"),
    ("reference-set", "range", "union"),
    ("local", "trace", False),
    ("local", "trace", True),
)


def main() -> None:
    net = default_network()
    certify(net, theorem="local", d=D0)  # first use of every library (not timed)
    n_refs = inspect.signature(Certificate.state_volume).parameters["n_references"].default
    print(
        f"state_volume defaults: n_references={n_refs} to start, refined (Thm 3 union; "
        "Thm 2: exact ellipsoid volume)\n"
    )
    print(
        "| theorem | objective | optimize_d | status | reference range | state_volume | trace P "
        "| d | n_solves | wall s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for theorem, objective, opt in RUNS:
        t0 = time.perf_counter()
        cert = certify(net, theorem=theorem, d=D0, sectors="sound", objective=objective, optimize_d=opt)
        wall = time.perf_counter() - t0
        vol = cert.state_volume() if cert.P is not None else float("nan")
        rng = "-"
        if theorem == "reference-set" and cert.certified:
            lo, hi = cert.reference_range
            rng = f"[{float(lo[0]):+.4f}, {float(hi[0]):+.4f}]"
        search = cert.solver.get("d_search")
        d = np.round(np.asarray(search["d_best"]), 3).tolist() if search else D0
        n_solves = search["n_solves"] if search else 1
        trace = f"{cert.trace_P:.6g}" if cert.P is not None else "-"
        print(
            f"| {NAMES[theorem]} | {objective} | {opt} | {cert.status} | {rng} | {vol:.4g} | {trace} "
            f"| {d} | {n_solves} | {wall:.2f} |"
        )


if __name__ == "__main__":
    main()
