"""The ``nntrack`` command line.

Each subcommand lives in its own module with a ``register(subparsers)`` function that adds
its parser and sets ``func``; ``func(args)`` returns the exit code. Heavy imports (cvxpy,
torch, SB3) happen inside the subcommands, never at start-up.

Exit codes: 0 success/certified, 1 ran but not certified / failed check, 2 bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from gym_nntrack._version import __version__

__all__ = ["main", "UsageError"]

#: modules contributing subcommands, in help order
SUBCOMMAND_MODULES = (
    "gym_nntrack.cli.info",
    "gym_nntrack.cli.certify",
    "gym_nntrack.cli.reproduce",
    "gym_nntrack.cli.simulate",
    "gym_nntrack.cli.agents",
)


class UsageError(ValueError):
    """Bad input from the command line: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``PROG: error: MESSAGE (see PROG --help)``, exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered subcommand (subparsers inherit the
    one-line errors)."""
    parser = _Parser(
        prog="nntrack",
        description="Certified NN tracking controllers: environments, certificates, governor.",
    )
    parser.add_argument("--version", action="version", version=f"nntrack {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _error(command: str, message: str) -> None:
    """Print ``nntrack COMMAND: error: MESSAGE`` as exactly one line on stderr."""
    line = " ".join(part.strip() for part in message.splitlines() if part.strip())
    print(f"nntrack {command}: error: {line}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nntrack`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except (UsageError, ValueError, FileNotFoundError, OSError) as exc:
        _error(args.command, str(exc) or type(exc).__name__)
        return 2
    except MemoryError as exc:
        _error(args.command, f"out of memory ({exc or 'MemoryError'}); see the size limits in the README")
        return 2
    except RecursionError as exc:
        _error(args.command, f"input nested too deeply ({exc})")
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
