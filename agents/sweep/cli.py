"""``nntrack sweep CONFIG.yaml [--resume] [--address ADDR]``: a sweep on Ray Tune.

:func:`register` adds the parser to the ``nntrack`` subcommands (the agents' entry-point
group); the work is imported inside :func:`sweep`, so registering costs no Ray import.
Exit codes: 0 every trial ran, 1 some trial failed or did not run (time budget), 2 bad input (an unknown
key of the sweep file, a missing file, resume without a sweep, Ray not installed).
"""

from __future__ import annotations

import argparse
import os

__all__ = ["register", "sweep"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``sweep`` to the subcommands ``sub``."""
    p = sub.add_parser("sweep", help="train, certify and evaluate many policies on Ray Tune")
    p.add_argument("config", metavar="CONFIG.yaml", help="the sweep file (see docs/sweep.md)")
    p.add_argument("--resume", action="store_true", help="continue the interrupted sweep of this file")
    p.add_argument(
        "--address", default=None, help="Ray cluster (ray://HOST:PORT); default RAY_ADDRESS or a local Ray"
    )
    p.add_argument("--storage", default=None, help="override the file's storage directory")
    p.add_argument("--name", default=None, help="override the file's experiment name")
    p.add_argument("--no-figure", action="store_true", help="do not write the Pareto figure")
    p.set_defaults(func=sweep)


def _require(module: str) -> None:
    """Import ``module`` of the sweep extra, or raise the one-line error that names the extra."""
    import importlib

    from agents.sweep.config import SweepConfigError

    try:
        importlib.import_module(module)
    except ImportError as exc:
        msg = f"nntrack sweep needs the sweep extra: pip install -e '.[sweep]' ({exc})"
        raise SweepConfigError(msg) from exc


def sweep(args: argparse.Namespace) -> int:
    """Run the sweep of ``args.config`` and print its table."""
    import dataclasses

    from agents.sweep.config import load_config

    _require("yaml")
    cfg = load_config(args.config)  # a bad file is reported before Ray is needed
    _require("ray")
    from agents.sweep.runner import run

    changes = {}
    if args.storage:
        changes["storage"] = os.path.abspath(args.storage) if "://" not in args.storage else args.storage
    if args.name:
        changes["name"] = args.name
    cfg = dataclasses.replace(cfg, **changes) if changes else cfg
    result = run(cfg, address=args.address, resume=args.resume, figure=not args.no_figure)
    from agents.sweep.results import table

    print(table(result), end="")
    for label, path in (
        ("table", result.table_path),
        ("csv", result.csv_path),
        ("figure", result.figure_path),
    ):
        if path:
            print(f"{label}: {path}")
    return 0 if result.complete else 1
