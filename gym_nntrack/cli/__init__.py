"""The ``nntrack`` command line.

Each subcommand lives in its own module with a ``register(subparsers)`` function that adds
its parser and sets ``func``; ``func(args)`` returns the exit code. Heavy imports (cvxpy,
torch, SB3) happen inside the subcommands, never at start-up. Other packages add commands
through the entry-point group :data:`ENTRY_POINT_GROUP` (each entry a ``register``
function): that is how ``agents`` contributes ``train``, ``export`` and ``evaluate`` without
the core importing it.

Exit codes: 0 success/certified, 1 ran but not certified / failed check, 2 bad input
(141, as for any process killed by SIGPIPE, when the reader of stdout closed the pipe).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import NoReturn

from gym_nntrack._version import __version__

__all__ = ["main", "UsageError"]

#: modules contributing subcommands, in help order
SUBCOMMAND_MODULES = (
    "gym_nntrack.cli.info",
    "gym_nntrack.cli.certify",
    "gym_nntrack.cli.reproduce",
    "gym_nntrack.cli.simulate",
)
#: entry-point group of commands contributed by other packages (``agents``: train, export, evaluate)
ENTRY_POINT_GROUP = "gym_nntrack.cli"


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
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        ep.load()(sub)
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
        code = int(args.func(args))
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        return _closed_pipe()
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


def _closed_pipe() -> int:
    """The reader of stdout went away (``nntrack ... | head``): stop quietly, like ``yes | head``.

    stdout is pointed at ``/dev/null`` so that the interpreter's final flush cannot raise again
    (the recipe of the Python docs, "Note on SIGPIPE"); the exit code is the shell's for a
    process ended by SIGPIPE, 128 + 13.
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 141


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
