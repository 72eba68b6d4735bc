"""The factored LMI data: blocks ``F0 + sum_i y_i U D_i U'``, problems, results (no solver)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class LMIBlock:
    """One block ``F(y) = F0 + sum_i y_i U D_i U' >= 0``.

    The coefficient of variable ``i`` is given by entries ``(var[e], p[e], q[e], val[e])``:
    ``D_i = sum_{e: var[e] = i} val[e] * (e_p e_q' + e_q e_p') / 2``, i.e. each entry adds
    ``val * sym(u_p u_q')`` to ``F_i`` (``val * u_p u_p'`` when ``p == q``).

    Parameters
    ----------
    F0 : (m, m) symmetric array
    U : (m, r) array
        Shared basis of the block (``np.eye(m)`` for a dense block).
    var, p, q : (E,) int arrays
    val : (E,) float array
    name : str
        Label used in messages.
    """

    F0: FloatArray
    U: FloatArray
    var: IntArray
    p: IntArray
    q: IntArray
    val: FloatArray
    name: str = ""

    def __post_init__(self) -> None:
        F0 = np.asarray(self.F0, dtype=np.float64)
        U = np.asarray(self.U, dtype=np.float64)
        if F0.ndim != 2 or F0.shape[0] != F0.shape[1]:
            raise ValueError(f"block {self.name!r}: F0 must be square, got shape {F0.shape}")
        if U.ndim != 2 or U.shape[0] != F0.shape[0]:
            raise ValueError(f"block {self.name!r}: U must have {F0.shape[0]} rows, got shape {U.shape}")
        if not (np.all(np.isfinite(F0)) and np.all(np.isfinite(U))):
            raise ValueError(f"block {self.name!r}: F0 and U must be finite")
        arrs = [np.asarray(a).ravel() for a in (self.var, self.p, self.q, self.val)]
        if len({a.shape for a in arrs}) != 1:
            raise ValueError(f"block {self.name!r}: var, p, q, val must have equal lengths")
        var, p, q = (a.astype(np.int64) for a in arrs[:3])
        val = arrs[3].astype(np.float64)
        r = U.shape[1]
        if var.size and (p.min() < 0 or q.min() < 0 or p.max() >= r or q.max() >= r or var.min() < 0):
            raise ValueError(f"block {self.name!r}: basis index out of range (basis has {r} columns)")
        if not np.all(np.isfinite(val)):
            raise ValueError(f"block {self.name!r}: coefficient values must be finite")
        object.__setattr__(self, "F0", 0.5 * (F0 + F0.T))
        object.__setattr__(self, "U", U)
        for k, a in zip(("var", "p", "q", "val"), (var, p, q, val), strict=True):
            object.__setattr__(self, k, a)

    @property
    def size(self) -> int:
        """Dimension ``m`` of the block."""
        return self.F0.shape[0]

    @classmethod
    def dense(cls, F0: ArrayLike, coeffs: dict[int, ArrayLike], name: str = "") -> LMIBlock:
        """A block with dense coefficients ``{i: F_i}`` (basis ``U = I``)."""
        F0 = np.asarray(F0, dtype=np.float64)
        m = F0.shape[0]
        rows, cols = np.triu_indices(m)
        var, p, q, val = [], [], [], []
        for i, Fi in coeffs.items():
            Fi = np.asarray(Fi, dtype=np.float64)
            if Fi.shape != (m, m):
                raise ValueError(f"block {name!r}: coefficient {i} has shape {Fi.shape}, expected {(m, m)}")
            Fs = 0.5 * (Fi + Fi.T)
            v = Fs[rows, cols] * np.where(rows == cols, 1.0, 2.0)
            nz = v != 0
            var.append(np.full(int(nz.sum()), i))
            p.append(rows[nz])
            q.append(cols[nz])
            val.append(v[nz])
        cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
        return cls(
            F0, np.eye(m), cat(var, np.int64), cat(p, np.int64), cat(q, np.int64), cat(val, float), name
        )

    def coefficient_core(self, y: ArrayLike) -> FloatArray:
        """``D(y) = sum_i y_i D_i`` (``r x r``), so that ``F(y) = F0 + U D(y) U'``."""
        y = np.asarray(y, dtype=np.float64)
        r = self.U.shape[1]
        w = y[self.var] * self.val * 0.5
        D = np.zeros((r, r))
        np.add.at(D, (self.p, self.q), w)
        np.add.at(D, (self.q, self.p), w)
        return D

    def value(self, y: ArrayLike) -> FloatArray:
        """Dense ``F(y)`` (for verification)."""
        D = self.coefficient_core(y)
        F = self.F0 + self.U @ D @ self.U.T
        return 0.5 * (F + F.T)

    def coefficient(self, i: int) -> FloatArray:
        """Dense coefficient matrix ``F_i``."""
        sel = self.var == i
        r = self.U.shape[1]
        D = np.zeros((r, r))
        np.add.at(D, (self.p[sel], self.q[sel]), 0.5 * self.val[sel])
        np.add.at(D, (self.q[sel], self.p[sel]), 0.5 * self.val[sel])
        return self.U @ D @ self.U.T


@dataclass
class LMIProblem:
    """``minimize c'y [- sum_L log det F_L(y)]`` s.t. ``F_k(y) >= 0`` and ``y_i >= 0`` for ``i in nonneg``.

    Parameters
    ----------
    c : (n,) array
        Linear objective (zero for a feasibility problem).
    blocks : list of LMIBlock
    nonneg : int array
        Indices of variables constrained ``y_i >= 0``.
    logdet_blocks : tuple of int
        Indices of blocks whose ``-log det`` is added to the objective (e.g. a block that
        is just ``P``, for ``minimise -log det P``).
    slices : dict of name -> slice
        Where named unknowns live in ``y`` (e.g. ``"P"``, ``"lambda"``), for unpacking.
    meta : dict
        Free-form data of the builder (e.g. how to unpack ``P``).
    """

    c: FloatArray
    blocks: list[LMIBlock]
    nonneg: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    logdet_blocks: tuple[int, ...] = ()
    slices: dict[str, slice] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.c = np.asarray(self.c, dtype=np.float64).ravel()
        self.nonneg = np.asarray(self.nonneg, dtype=np.int64).ravel()
        n = self.c.size
        if not np.all(np.isfinite(self.c)):
            raise ValueError("objective c must be finite")
        for b in self.blocks:
            if b.var.size and b.var.max() >= n:
                raise ValueError(f"block {b.name!r} refers to variable {b.var.max()} but c has {n} entries")
        if self.nonneg.size and (self.nonneg.min() < 0 or self.nonneg.max() >= n):
            raise ValueError("nonneg index out of range")
        self.logdet_blocks = tuple(int(k) for k in self.logdet_blocks)
        if any(not 0 <= k < len(self.blocks) for k in self.logdet_blocks):
            raise ValueError(f"logdet_blocks {self.logdet_blocks} out of range")

    @property
    def n_vars(self) -> int:
        """Number of scalar unknowns."""
        return self.c.size

    def evaluate(self, y: ArrayLike) -> list[FloatArray]:
        """Dense ``F_k(y)`` for every block (independent of any solver)."""
        return [b.value(y) for b in self.blocks]

    def min_eigenvalues(self, y: ArrayLike) -> FloatArray:
        """Smallest eigenvalue of each assembled block ``F_k(y)`` (all ``>= 0`` when feasible)."""
        return np.array([np.linalg.eigvalsh(F)[0] for F in self.evaluate(y)])

    def objective(self, y: ArrayLike) -> float:
        """``c'y [- log det F_L(y)]`` (``inf`` when the log-det block is not positive definite)."""
        y = np.asarray(y, dtype=np.float64)
        val = float(self.c @ y)
        for k in self.logdet_blocks:
            sign, ld = np.linalg.slogdet(self.blocks[k].value(y))
            val = val - ld if sign > 0 else np.inf
        return val


@dataclass
class SDPResult:
    """Outcome of a solve.

    Attributes
    ----------
    y : unknowns (``None`` when the solver returned nothing usable); status : ``"optimal"``,
    ``"optimal_inaccurate"``, ``"infeasible"``, ``"max_iterations"``, ``"numerical_error"``
    or a backend-specific string; iterations : Newton / interior-point iterations;
    solve_time : seconds inside the solver proper; setup_time : seconds assembling its
    input; objective : ``c'y [- log det]``; backend : name; info : extra data.
    """

    y: FloatArray | None
    status: str
    iterations: int
    solve_time: float
    setup_time: float
    objective: float
    backend: str
    info: dict[str, Any] = field(default_factory=dict)


def _sym_index(m: int) -> tuple[IntArray, IntArray]:
    """Upper-triangle index pairs ``(a, b)``, ``a <= b``, of an ``m x m`` symmetric unknown."""
    a, b = np.triu_indices(m)
    return a.astype(np.int64), b.astype(np.int64)


def unpack_symmetric(y: ArrayLike, sl: slice, m: int) -> FloatArray:
    """The symmetric ``m x m`` matrix stored (upper triangle, row-major) in ``y[sl]``."""
    a, b = _sym_index(m)
    X = np.zeros((m, m))
    X[a, b] = np.asarray(y, dtype=np.float64)[sl]
    X[b, a] = X[a, b]
    return X
