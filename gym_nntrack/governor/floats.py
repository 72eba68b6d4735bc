"""Straight-line Python-float kernels of the governor's per-step path (docs/design.md section 4).

A governed step of one state works on vectors of 3-10 floats, where a numpy call (1.5-3 us)
or a loop of ``sum(map(mul, ...))`` (about 1 us per row) costs more than the arithmetic. The
kernels here are generated once per governor for its dimension and matrix: a function of plain
float locals, the matrix entries written as float literals (``repr`` round-trips a float64
exactly), so that one quadratic form of a 3-vector is about 0.5 us.

Every kernel performs **the same floating-point operations in the same order** as the loop it
replaces, ``sum(e_i * sum(P_ij * e_j for j) for i)`` summed left to right from 0 (``0 + a == a``
exactly), so each result is bit for bit that loop's up to Python 3.11: the rounding analyses of
the callers (the screen's head-room, :mod:`~gym_nntrack.governor.bound`) are unchanged. Python
3.12's ``sum`` of floats is compensated (Neumaier), so there the remaining ``sum`` calls can
differ from the kernels by an ulp; both are within the analyses' bounds, which hold for
recursive summation in any order and a fortiori for the more accurate compensated sum.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["Kernel", "level_form", "matvec", "offset_rows", "quadratic_form"]


def _lit(v: float) -> str:
    """A float literal that evaluates to exactly ``v`` (finite)."""
    s = repr(float(v))
    if s in ("inf", "-inf", "nan"):
        raise ValueError(f"matrix entry {s} is not finite")
    return f"({s})"


def _sum(terms: Sequence[str]) -> str:
    """``sum(terms)`` left to right, as ``sum`` adds them (from 0: the first term is exact)."""
    return "(" + " + ".join(terms) + ")"


def _nonzero(terms: Sequence[tuple[float, str]]) -> list[str]:
    """The products ``literal * name`` of the nonzero literals: a product with an exact zero adds
    a signed zero, which leaves every sum with a nonzero term unchanged (and a zero sum zero, up
    to its sign), so dropping it changes no value the callers compare or bound."""
    return [f"{_lit(v)} * {name}" for v, name in terms if v != 0.0]


def _quadratic_form(P: Sequence[Sequence[float]], shifted: bool = True) -> Callable[..., float]:
    """``f(x, s) = (x - s)' P (x - s)`` (``shifted``) or ``f(x) = x' P x``, on lists of floats.

    The operations of ``e = [x_i - s_i]``, ``sum(e_i * sum(P_ij e_j))`` in that order.

    Parameters
    ----------
    P : (n, n) nested sequence of floats
        The matrix (finite entries).
    shifted : bool
        With the shift ``s`` (the difference is formed first, as ``map(sub, x, s)``).
    """
    n = len(P)
    if n == 0 or any(len(row) != n for row in P):
        raise ValueError("P must be a non-empty square matrix")
    lines = ["def f(x, s):" if shifted else "def f(x):"]
    for i in range(n):
        lines.append(f"    e{i} = x[{i}] - s[{i}]" if shifted else f"    e{i} = x[{i}]")
    rows = [_sum([f"{_lit(P[i][j])} * e{j}" for j in range(n)]) for i in range(n)]
    lines.append("    return " + _sum([f"e{i} * {rows[i]}" for i in range(n)]))
    scope: dict[str, object] = {}
    exec(compile("\n".join(lines), "<gym_nntrack.governor.floats>", "exec"), scope)  # noqa: S102
    return scope["f"]  # type: ignore[return-value]


def _level_form(
    A: Sequence[float], B: Sequence[float], M: Sequence[Sequence[float]]
) -> Callable[..., tuple[float, float]]:
    """``f(r, w, z0) = (z' M z, B' M z)`` with ``z = r A + w B + z0`` (one last-layer unit).

    The operations of :meth:`LevelBound.enclose <gym_nntrack.governor.bound.LevelBound.enclose>`:
    ``z_k = r A_k + w B_k + z0_k``, ``(M z)_k = sum(M_kj z_j)``, ``sum(B_k (M z)_k)`` and
    ``sum(z_k (M z)_k)``, in that order, without the products by an exact zero entry of ``A``,
    ``B`` or ``M`` (see :func:`_nonzero`: the same values; the forward error bounds of
    ``governor/bound.py`` count every term, so they hold for fewer).
    """
    n = len(M)
    if len(A) != n or len(B) != n or any(len(row) != n for row in M):
        raise ValueError("A, B and M must have matching sizes")
    lines = ["def f(r, w, c):"]
    for k in range(n):
        lines.append(f"    z{k} = " + " + ".join([*_nonzero([(A[k], "r"), (B[k], "w")]), f"c[{k}]"]))
    for k in range(n):
        lines.append(f"    m{k} = " + _sum(_nonzero([(M[k][j], f"z{j}") for j in range(n)]) or ["0.0"]))
    lines.append(
        "    return "
        + _sum([f"z{k} * m{k}" for k in range(n)])
        + ", "
        + _sum(_nonzero([(B[k], f"m{k}") for k in range(n)]) or ["0.0"])
    )
    scope: dict[str, object] = {}
    exec(compile("\n".join(lines), "<gym_nntrack.governor.floats>", "exec"), scope)  # noqa: S102
    return scope["f"]  # type: ignore[return-value]


def _offset_rows(c: Sequence[float], G: Sequence[Sequence[float]]) -> Callable[..., tuple[float, ...]]:
    """``f(x) = (c_0 - sum(G_0j x_j), ..., c_{m-1} - sum(G_{m-1,j} x_j))`` with the entries as
    literals (the operations of ``c_i - sum(map(mul, G_i, x))``, in that order)."""
    if len(c) != len(G) or not G or any(len(row) != len(G[0]) for row in G):
        raise ValueError("c and the rows of G must have matching sizes")
    n = len(G[0])
    terms = [_sum([f"{_lit(g[j])} * x[{j}]" for j in range(n)]) for g in G]
    rows = [f"{_lit(ci)} - {t}" for ci, t in zip(c, terms, strict=True)]
    src = "def f(x):\n    return (" + ", ".join(rows) + ",)"
    scope: dict[str, object] = {}
    exec(compile(src, "<gym_nntrack.governor.floats>", "exec"), scope)  # noqa: S102
    return scope["f"]  # type: ignore[return-value]


def _matvec(m: int, n: int) -> Callable[..., tuple[float, ...]]:
    """``f(A, x) = (sum(A_0j x_j), ..., sum(A_{m-1}j x_j))`` for an ``m x n`` nested list ``A``
    given at the call (the operations of ``[sum(map(mul, row, x)) for row in A]``)."""
    if m < 1 or n < 1:
        raise ValueError("m and n must be positive")
    rows = [_sum([f"A[{i}][{j}] * x[{j}]" for j in range(n)]) for i in range(m)]
    src = "def f(A, x):\n    return (" + ", ".join(rows) + ",)"
    scope: dict[str, object] = {}
    exec(compile(src, "<gym_nntrack.governor.floats>", "exec"), scope)  # noqa: S102
    return scope["f"]  # type: ignore[return-value]


_BUILDERS: dict[str, Callable[..., Callable[..., Any]]] = {
    "quadratic_form": _quadratic_form,
    "level_form": _level_form,
    "matvec": _matvec,
    "offset_rows": _offset_rows,
}


class Kernel:
    """A generated kernel (``fn``) that pickles by its recipe and is rebuilt on load.

    The hot paths call ``kernel.fn(...)`` directly; ``kernel(...)`` works as well.
    """

    __slots__ = ("fn", "_recipe")

    def __init__(self, kind: str, *args: Any) -> None:
        self._recipe = (kind, args)
        self.fn = _BUILDERS[kind](*args)

    def __call__(self, *args: Any) -> Any:
        return self.fn(*args)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        kind, args = self._recipe
        return (Kernel, (kind, *args))


def quadratic_form(P: Sequence[Sequence[float]], shifted: bool = True) -> Kernel:
    """``(x - s)' P (x - s)`` (``shifted``) or ``x' P x`` of lists of floats (see :func:`_quadratic_form`)."""
    return Kernel("quadratic_form", [list(map(float, row)) for row in P], shifted)


def level_form(A: Sequence[float], B: Sequence[float], M: Sequence[Sequence[float]]) -> Kernel:
    """``(z' M z, B' M z)`` of ``z = r A + w B + c`` (see :func:`_level_form`)."""
    return Kernel(
        "level_form", list(map(float, A)), list(map(float, B)), [list(map(float, row)) for row in M]
    )


def matvec(m: int, n: int) -> Kernel:
    """The ``m x n`` product of a nested list given at the call (see :func:`_matvec`)."""
    return Kernel("matvec", int(m), int(n))


def offset_rows(c: Sequence[float], G: Sequence[Sequence[float]]) -> Kernel:
    """``c_i - G_i' x`` for every row ``i`` (see :func:`_offset_rows`)."""
    return Kernel("offset_rows", list(map(float, c)), [list(map(float, row)) for row in G])
