"""``python -m agents.sweep CONFIG.yaml [...]``: the ``nntrack sweep`` command without ``nntrack``.

Until ``nntrack`` finds the agents' commands through its entry-point group, this runs the
same parser (:func:`agents.sweep.cli.register`) with the same one-line errors and exit codes.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from gym_nntrack.cli import UsageError, _Parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` as ``sweep ARGS`` and run it (0 ok, 1 a trial failed, 2 bad input)."""
    from agents.sweep.cli import register

    parser = _Parser(prog="python -m agents.sweep")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args))
    except (UsageError, ValueError, FileNotFoundError, OSError) as exc:
        print(f"nntrack sweep: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
