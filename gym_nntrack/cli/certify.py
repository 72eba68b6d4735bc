"""``nntrack certify`` and ``nntrack verify``: certificates from the command line.

Exit codes: ``certify`` 0 certified, 1 not certified (infeasible / failed / time limit / the
paper's unsound rule, status ``certified_paper_rule``), 2 bad input; ``verify`` 0 verified, 1
verification failed or not a certificate (including ``certified_paper_rule``), 2 unreadable or
malformed file. A paper-rule result always prints :data:`gym_nntrack.certify.certificate.PAPER_RULE_WARNING`
to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``certify`` and ``verify`` subcommands."""
    p = sub.add_parser(
        "certify",
        help="certify a network controller with Thm 1/2/3 (LMIs, Clarabel, verified)",
        description="Certify NETWORK (a .npz network file or 'default') on the plant (default: pendulum).",
    )
    p.add_argument(
        "network", metavar="NETWORK", help="network .npz file, or 'default' for the shipped network"
    )
    p.add_argument(
        "--theorem",
        choices=("global", "local", "reference-set"),
        default="local",
        help="global (Thm 1), local (Thm 2, one reference; default) or reference-set (Thm 3)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--d", type=float, default=None, help="first-layer box half-width (default 0.345)")
    g.add_argument(
        "--optimize-d",
        nargs="?",
        const=True,
        default=False,
        choices=("volume", "range", "union"),
        metavar="SCORE",
        help="search d for the largest certified set; SCORE: volume (Thm 2, default), range (Thm 3, "
        "default) or union (Thm 3: volume of the union of the ellipses)",
    )
    p.add_argument("--reference", type=float, nargs="+", default=None, help="Thm 2 reference r (default 0)")
    p.add_argument("--r-nom", type=float, nargs="+", default=None, help="Thm 3 nominal reference (default 0)")
    p.add_argument(
        "--k-xi",
        type=float,
        nargs="+",
        default=[1.0],
        metavar="K",
        help="integrator gain: one value (K I), n_r values (a diagonal) or n_r*n_r values (the "
        "matrix, row by row); default 1",
    )
    p.add_argument("--no-integrator", action="store_true", help="regulation loop without integrator")
    p.add_argument(
        "--sectors",
        choices=("sound", "paper", "sound-tight"),
        default="sound",
        help="Thm 3 sector rule: sound (slope range over the boxes, default), paper (chords about "
        "v*(r_nom), as printed; not sound for r != r_nom), sound-tight (chords to the steady states "
        "of a searched reference ball)",
    )
    p.add_argument(
        "--objective",
        choices=("trace", "logdet", "range"),
        default="trace",
        help="trace P (+ trace Q; the paper's), logdet (maximum volume), range (Thm 3: widest references)",
    )
    p.add_argument(
        "--solver",
        choices=("auto", "clarabel", "cvxpy", "lowrank"),
        default="auto",
        help="auto (default: clarabel for networks of the paper's size, lowrank for large ones), "
        "clarabel (direct conic assembly), cvxpy (the cvxpy problem, Clarabel), lowrank (low-rank "
        "primal-dual interior-point method); every result is verified independently",
    )
    p.add_argument("--plant", metavar="FILE.npz", default=None, help="plant arrays A, B, C, Ts")
    p.add_argument(
        "--max-input-mb",
        type=float,
        default=None,
        metavar="MB",
        help="size limit of the arrays of the network and plant files, checked from their headers "
        "before reading (default 256 MiB)",
    )
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="S",
        help="wall-clock limit in seconds: when it passes the result is not_certified (reason 'time "
        "limit'), exit 1",
    )
    p.add_argument(
        "--memory-budget",
        type=float,
        default=None,
        metavar="GB",
        help="refuse (exit 2) before allocating when the estimated peak memory is above GB GiB (default 4)",
    )
    p.add_argument("-o", "--output", metavar="CERT.json", default=None, help="write the certificate")
    p.add_argument("--json", action="store_true", help="print the certificate as one JSON object")
    p.set_defaults(func=run_certify)

    v = sub.add_parser("verify", help="check a certificate JSON file independently of any solver")
    v.add_argument("certificate", metavar="CERT.json")
    v.add_argument(
        "--max-input-mb", type=float, default=None, metavar="MB", help="file size limit (default 256 MiB)"
    )
    v.add_argument("--json", action="store_true", help="print the result as one JSON object")
    v.set_defaults(func=run_verify)


def _positive(value: float, flag: str) -> float:
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{flag} must be a positive number")
    return float(value)


def _max_bytes(mb: float | None) -> int | None:
    if mb is None:
        return None
    if not (np.isfinite(mb) and mb > 0):
        raise ValueError("--max-input-mb must be a positive number")
    return int(mb * 2**20)


def _load_network(spec: str, max_bytes: int | None = None) -> Any:
    from gym_nntrack.model.network import Network, default_network

    return default_network() if spec == "default" else Network.load(spec, max_bytes=max_bytes)


def _k_xi(values: list[float], n_r: int) -> Any:
    """``--k-xi`` values as the integrator gain: a scalar, a diagonal or a row-major matrix."""
    arr = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError("--k-xi must be finite numbers")
    if arr.size == 1:
        return float(arr[0])
    if arr.size == n_r:
        return np.diag(arr)
    if arr.size == n_r * n_r:
        return arr.reshape(n_r, n_r)
    counts = "1 value" if n_r == 1 else f"1, {n_r} (diagonal) or {n_r * n_r} (matrix) values"
    raise ValueError(f"--k-xi takes {counts} for this plant (n_r = {n_r}), got {arr.size}")


def _load_plant(path: str | None, max_bytes: int | None = None) -> Any:
    from gym_nntrack.model.plant import Plant, pendulum

    return pendulum() if path is None else Plant.load(path, max_bytes=max_bytes)


def run_certify(args: argparse.Namespace) -> int:
    """Certify; print a summary (or the JSON) and return the exit code."""
    from gym_nntrack.certify import certify
    from gym_nntrack.certify.certificate import PAPER_RULE_WARNING

    if args.d is not None and not (np.isfinite(args.d) and args.d > 0):
        raise ValueError("--d must be a positive number")
    if args.time_limit is not None:
        _positive(args.time_limit, "--time-limit")
    if args.sectors == "sound-tight" and args.theorem != "reference-set":
        raise ValueError("--sectors sound-tight applies to --theorem reference-set only")
    if args.objective == "range" and args.theorem != "reference-set":
        raise ValueError("--objective range applies to --theorem reference-set only")
    if args.no_integrator and args.theorem == "reference-set":
        raise ValueError("--theorem reference-set needs the integrator (drop --no-integrator)")
    limit = _max_bytes(args.max_input_mb)
    network = _load_network(args.network, limit)
    plant = _load_plant(args.plant, limit)
    k_xi = _k_xi(args.k_xi, plant.n_r)
    cert = certify(
        network,
        theorem=args.theorem,
        d=args.d,
        reference=None if args.reference is None else np.array(args.reference),
        r_nom=None if args.r_nom is None else np.array(args.r_nom),
        integrator=not args.no_integrator,
        sectors=args.sectors,
        objective=args.objective,
        plant=plant,
        k_xi=k_xi,
        optimize_d=args.optimize_d,
        solver=args.solver,
        time_limit=args.time_limit,
        memory_budget=None
        if args.memory_budget is None
        else _positive(args.memory_budget, "--memory-budget") * 2**30,
    )
    if args.output:
        cert.save(args.output)
    if cert.paper_rule and cert.lmis_hold:
        print(PAPER_RULE_WARNING, file=sys.stderr)
    if args.json:
        sys.stdout.write(cert.to_json(indent=None) + "\n")
    else:
        print(f"{cert.theorem}: {cert.status} -- {cert.reason}")
        if cert.P is not None:
            print(f"trace P = {cert.trace_P:.6g}, log det P = {cert.log_det_P:.6g}")
        if cert.d is not None:
            print(f"d = {np.array2string(cert.d, precision=4)}  (sectors: {cert.sectors})")
        if cert.certified and cert.theorem == "reference-set":
            lo, hi = cert.reference_range
            print(f"certified reference range: {np.round(lo, 6).tolist()} .. {np.round(hi, 6).tolist()}")
        if cert.certified and (
            cert.theorem == "local" or (cert.theorem == "reference-set" and cert.plant.n_r == 1)
        ):
            what = "union of the ellipses" if cert.theorem == "reference-set" else "ellipsoid E_P"
            print(f"certified state volume ({what}): {cert.state_volume():.6g}")
        search = cert.solver.get("d_search")
        if search:
            gain = "n/a (the start d is not certified)" if search["gain"] is None else f"{search['gain']:.4g}"
            print(
                f"d search ({search['score']}): gain {gain} over the start d in {search['n_solves']} solves"
            )
        st = cert.solver.get("solve_time_s")
        st_txt = f"{st:.3g} s" if isinstance(st, (int, float)) else "not reported"
        print(
            f"solver {cert.solver.get('name')} ({cert.solver.get('status')}), "
            f"solve {st_txt}, total {cert.time_s:.3g} s"
        )
        if args.output:
            print(f"written {args.output}")
    return 0 if cert.certified else 1


def run_verify(args: argparse.Namespace) -> int:
    """Verify a certificate file; 0 verified, 1 failed, 2 unreadable."""
    from gym_nntrack.certify.certificate import (
        PAPER_RULE_STATUS,
        PAPER_RULE_WARNING,
        Certificate,
        CertificateError,
        CertificateFormatError,
    )

    try:
        # a "certified" file is verified while loading, and its derived fields recomputed
        cert = Certificate.load(args.certificate, max_bytes=_max_bytes(args.max_input_mb))
        if cert.status == PAPER_RULE_STATUS:
            print(PAPER_RULE_WARNING, file=sys.stderr)
        # an "infeasible" claim is checked through its stored dual (Farkas) certificate
        margins = cert.verify_infeasibility() if cert.status == "infeasible" else cert.verify()
    except CertificateFormatError as exc:  # unreadable or malformed: bad input
        raise ValueError(str(exc)) from exc
    except CertificateError as exc:
        if args.json:
            sys.stdout.write(json.dumps({"verified": False, "error": str(exc)}) + "\n")
        else:
            print(f"NOT VERIFIED: {exc}")
        return 1
    if args.json:
        out = {"verified": True, "theorem": cert.theorem, "margins": margins}
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        what = "infeasibility claim" if cert.status == "infeasible" else "certificate"
        print(f"verified: {cert.theorem} {what} of network {cert.network_sha256[:12]}")
        for k, val in margins.items():
            print(f"  {k} = {val:.6g}")
    return 0
