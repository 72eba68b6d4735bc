"""Re-measure the certificate rows of ``results_certify.md`` (statuses, trace P, log det P, ranges).

Runs ``gym_nntrack.certify`` with its defaults (``solver="auto"``) on the authors' released
2x5 network (regulation and tracking) and on the shipped default network, one line per row of
the file's tables. Usage: ``python benchmarks/check_results_certify.py``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from gym_nntrack import Network, certify
from gym_nntrack.model.network import default_network

AUTHORS = Path(__file__).resolve().parents[1] / "tests" / "data" / "authors_2x5_tanh_biasfree.npz"
REG: dict[str, Any] = {"integrator": False}
RUNS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("reg Thm 1", dict(REG, theorem="global")),
    ("reg Thm 2 trace d=0.345", dict(REG, d=0.345)),
    ("reg Thm 2 trace d=0.5", dict(REG, d=0.5)),
    ("reg Thm 2 logdet d=0.345", dict(REG, d=0.345, objective="logdet")),
    ("reg Thm 2 optimize_d", dict(REG, d=0.345, optimize_d=True)),
    ("reg Thm 2 d=0.2", dict(REG, d=0.2)),
    ("reg Thm 2 d=0.1", dict(REG, d=0.1)),
    ("reg Thm 2 d=0.05", dict(REG, d=0.05)),
    ("trk Thm 1", {"theorem": "global"}),
    ("trk Thm 2 d=0.345", {"d": 0.345}),
    ("trk Thm 2 d=0.5", {"d": 0.5}),
    ("trk Thm 2 d=0.2", {"d": 0.2}),
    ("trk Thm 2 d=0.1", {"d": 0.1}),
    ("trk Thm 2 optimize_d", {"d": 0.345, "optimize_d": True}),
    ("trk Thm 3 d=0.345 sound", {"theorem": "reference-set", "d": 0.345}),
    ("trk Thm 3 d=0.345 paper", {"theorem": "reference-set", "d": 0.345, "sectors": "paper"}),
    ("trk Thm 3 d=0.1 sound trace", {"theorem": "reference-set", "d": 0.1}),
    ("trk Thm 3 d=0.1 paper trace", {"theorem": "reference-set", "d": 0.1, "sectors": "paper"}),
)
RANGE = {"theorem": "reference-set", "objective": "range"}
RUNS += tuple(
    (f"trk Thm 3 d=0.1 {s} range", dict(RANGE, d=0.1, sectors=s)) for s in ("sound", "sound-tight", "paper")
)
RUNS += tuple(
    (f"trk Thm 3 {s} range optimize_d", dict(RANGE, sectors=s, optimize_d=True)) for s in ("sound", "paper")
)
DEFAULT_RUNS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default Thm 1", {"theorem": "global"}),
    ("default Thm 2 d=0.345", {"d": 0.345}),
    ("default Thm 3 sound trace", {"theorem": "reference-set", "d": 0.345}),
    ("default Thm 3 paper trace", {"theorem": "reference-set", "d": 0.345, "sectors": "paper"}),
) + tuple(
    (f"default Thm 3 {s} range", dict(RANGE, d=0.345, sectors=s)) for s in ("sound", "sound-tight", "paper")
)


def row(name: str, net: Network, kw: dict[str, Any]) -> str:
    t0 = time.perf_counter()
    c = certify(net, **kw)
    wall = time.perf_counter() - t0
    out = f"{name:34s} {c.status:20s} attempt {c.solver.get('attempt')} {c.solver.get('backend')}"
    if c.lmis_hold:  # certified, or certified_paper_rule (the paper's unsound rule, never certified)
        out += f" trP {c.trace_P:.7g} logdetP {c.log_det_P:.4f}"
        if c.theorem == "reference-set":
            lo, hi = c.reference_range
            out += f" range +-{0.5 * float(hi[0] - lo[0]):.4f}"
    search = c.solver.get("d_search")
    if search:
        gain = "-" if search["gain"] is None else f"{search['gain']:.3g}"
        out += f" d {np.round(search['d_best'], 3).tolist()} gain {gain} ({search['n_solves']} solves)"
    return out + f" {wall:.2f} s"


def main() -> None:
    authors = Network.load(AUTHORS)
    for name, kw in RUNS:
        print(row(name, authors, kw))
    dn = default_network()
    for name, kw in DEFAULT_RUNS:
        print(row(name, dn, kw))


if __name__ == "__main__":
    main()
