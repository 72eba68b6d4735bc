"""``nntrack reproduce``: the paper's example end to end (figure + table + results.json)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``reproduce`` subcommand."""
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's example on the shipped network (figure, table, results.json)",
    )
    p.add_argument("--out", default="out", help="output directory (default: ./out)")
    p.add_argument(
        "--network",
        help="a .npz network to use instead of the shipped default (to retrain the default with its "
        "recipe: python -m agents.default_network -o NET.npz, then --network NET.npz)",
    )
    p.add_argument("--steps", type=int, default=750, help="steps of the governor scenario (default 750)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenario's initial state")
    p.add_argument("--json", action="store_true", help="print results.json to stdout instead of the table")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run :func:`gym_nntrack.paper.reproduce.reproduce` and print the table."""
    from pathlib import Path

    from gym_nntrack.certify.certificate import to_jsonable
    from gym_nntrack.cli import UsageError
    from gym_nntrack.model.network import Network
    from gym_nntrack.paper.reproduce import format_table, reproduce

    if args.steps < 1:
        raise UsageError("--steps must be positive")
    network = Network.load(args.network) if args.network else None
    results = reproduce(
        args.out, network=network, steps=args.steps, seed=args.seed, progress=not args.no_progress
    )
    if args.json:
        print(json.dumps(to_jsonable(results), indent=2, allow_nan=False))
    else:
        print(format_table(results["table"]))
        gov, free = results["governor"], results["no_governor"]
        if "skipped" in gov:
            print(f"governor scenario skipped: {gov['skipped']}")
        else:
            print(
                f"governor, request r = -1: final r_hat = {gov['final_reference']:+.4f}, "
                f"offset = {gov['final_offset']:.2e}, max level = {gov['max_level']:.4f}, "
                f"interventions = {gov['interventions']}"
            )
            state = "diverged" if free["diverged"] else "did not diverge"
            print(
                f"no governor, same start: {state} (terminated={free['terminated']}, "
                f"steps={free['steps']}, final offset = {free['final_offset']:.3g})"
            )
        print(
            f"wrote {Path(args.out) / 'results.json'}"
            + (f" and {results['figure']}" if "figure" in results else "")
        )
    th = results["theorem3"]
    return 0 if th["certified"] else 1
