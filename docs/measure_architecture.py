"""Measure the architecture figures of issue 14: longest function, highest complexity, largest file.

Run from the repository root: ``python docs/measure_architecture.py [PACKAGE ...]`` (default
``gym_nntrack``). Function length is ``end_lineno - lineno + 1`` of the ``def`` (decorators
excluded, nested functions counted on their own too); complexity is ruff's McCabe measure
(C901, the rule ``pyproject.toml`` enforces); file size in lines. The places that build the
main LMI and compute ``xt*(r)`` are semantic and counted by hand in
``docs/architecture-figures.md``.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path


def functions(root: Path) -> list[tuple[int, int, str]]:
    """``(lines, parameters, "file:line name")`` of every function under ``root``."""
    out = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                n_par = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
                n_lines = (node.end_lineno or node.lineno) - node.lineno + 1
                out.append((n_lines, n_par, f"{path}:{node.lineno} {node.name}"))
    return sorted(out, reverse=True)


def files(root: Path) -> list[tuple[int, str]]:
    """``(lines, file)`` of every module under ``root``, largest first."""
    return sorted(((len(p.read_text().splitlines()), str(p)) for p in root.rglob("*.py")), reverse=True)


def complexity(root: Path) -> list[tuple[int, str]]:
    """``(McCabe complexity, "file:line name")`` from ruff, for every function above 1."""
    cmd = [
        "ruff", "check", str(root), "--no-cache", "--select", "C901", "--ignore-noqa",
        "--config", "lint.mccabe.max-complexity=1", "--output-format", "json",
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    out = []
    for d in json.loads(res.stdout or "[]"):
        m = re.match(r"`(.+)` is too complex \((\d+) > \d+\)", d["message"])
        if m:
            out.append((int(m.group(2)), f"{d['filename']}:{d['location']['row']} {m.group(1)}"))
    return sorted(out, reverse=True)


def main(argv: list[str]) -> int:
    """Print the five largest of each figure for every package given."""
    for pkg in argv or ["gym_nntrack"]:
        root = Path(pkg)
        print(f"== {pkg}")
        print("longest functions (lines, parameters):")
        for n, k, where in functions(root)[:5]:
            print(f"  {n:5d} {k:3d}  {where}")
        print("highest complexity (ruff C901):")
        for c, where in complexity(root)[:5]:
            print(f"  {c:5d}  {where}")
        print("largest files (lines):")
        for n, where in files(root)[:5]:
            print(f"  {n:5d}  {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
