"""Evaluation helpers on the factored data shared by the interior-point methods."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from gym_nntrack.sdp.problem import FloatArray, IntArray, LMIBlock, LMIProblem


# ---------------------------------------------------------- low-rank barrier
@dataclass
class _BlockEval:
    L: FloatArray  # Cholesky factor (lower) of S = F(y) [- s I]
    logdet: float


def _eval_block(block: LMIBlock, y: FloatArray, s: float | None) -> _BlockEval | None:
    """Factor ``S = F(y) - s I``; ``None`` when ``S`` is not positive definite."""
    S = block.value(y)
    if s is not None:
        S = S - s * np.eye(block.size)
    fact = _cholesky_logdet(S)
    return None if fact is None else _BlockEval(fact[0], float(fact[1]))


def _cholesky_logdet(S: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Cholesky factor(s) and ``log det`` of a (stack of) matrices; ``None`` unless all are
    numerically positive definite."""
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(L)):
        return None
    return L, 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def _block_derivative_data(
    block: LMIBlock, e: _BlockEval, phase1: bool
) -> tuple[FloatArray, FloatArray | None, float, float]:
    """``W = U' S^-1 U`` and, in phase 1, ``V = U' S^-2 U``, ``tr S^-1``, ``tr S^-2``."""
    Z = sla.solve_triangular(e.L, block.U, lower=True, check_finite=False)
    W = Z.T @ Z
    if not phase1:
        return W, None, 0.0, 0.0
    Li = sla.solve_triangular(e.L, np.eye(block.size), lower=True, check_finite=False)
    Sinv = Li.T @ Li
    SU = Li.T @ Z
    return W, SU.T @ SU, float(np.sum(Li * Li)), float(np.sum(Sinv * Sinv))


def _pair_traces(b: LMIBlock, W: FloatArray, pair_index: IntArray, n: int) -> FloatArray:
    """``T_ij = tr(X F_i X F_j)`` for the block's coefficients, given ``W = U' X U`` (``X`` symmetric).

    ``tr(X sym(u_p u_q') X sym(u_r u_s')) = (W_pr W_qs + W_ps W_qr) / 2``; with ``X = S^-1``
    this is the barrier Hessian, with ``X = I`` the Gram matrix of the coefficients.
    ``pair_index`` is ``(var[:, None] * n + var[None, :]).ravel()``.
    """
    Wpp = W[np.ix_(b.p, b.p)]
    Wqq = W[np.ix_(b.q, b.q)]
    Wpq = W[np.ix_(b.p, b.q)]
    h = 0.5 * (Wpp * Wqq + Wpq * Wpq.T) * np.outer(b.val, b.val)
    return np.bincount(pair_index, weights=h.ravel(), minlength=n * n).reshape(n, n)


_DENSE_GROUP_MAX = 16  # blocks with U = I up to this size are evaluated in batches


@dataclass
class _DenseGroup:
    """Blocks of one size ``m`` with ``U = I``, evaluated together (batched Cholesky)."""

    index: list[int]  # block indices
    F0: FloatArray  # (B, m, m)
    act: IntArray  # variables appearing in the group
    A: FloatArray  # (B, m, m, len(act)) dense coefficients


def _dense_groups(problem: LMIProblem) -> tuple[list[int], list[_DenseGroup]]:
    """Split the blocks into factored ones (returned by index) and batched dense groups."""
    by_size: dict[int, list[int]] = {}
    factored: list[int] = []
    for k, b in enumerate(problem.blocks):
        if (
            b.size <= _DENSE_GROUP_MAX
            and b.U.shape == (b.size, b.size)
            and np.array_equal(b.U, np.eye(b.size))
        ):
            by_size.setdefault(b.size, []).append(k)
        else:
            factored.append(k)
    groups = []
    for m, idx in by_size.items():
        blocks = [problem.blocks[k] for k in idx]
        act = np.unique(np.concatenate([b.var for b in blocks] + [np.zeros(0, np.int64)])).astype(np.int64)
        pos = {int(v): j for j, v in enumerate(act)}
        A = np.zeros((len(idx), m, m, act.size))
        for bi, b in enumerate(blocks):
            cols = np.array([pos[int(v)] for v in b.var], dtype=np.int64)
            np.add.at(A, (bi, b.p, b.q, cols), 0.5 * b.val)
            np.add.at(A, (bi, b.q, b.p, cols), 0.5 * b.val)
        groups.append(_DenseGroup(idx, np.stack([b.F0 for b in blocks]), act, A))
    return factored, groups


@dataclass
class _Eval:
    """Factorisations at one point: factored blocks and dense groups."""

    fact: list[_BlockEval]
    groups: list[tuple[FloatArray, FloatArray]]  # (L (B, m, m), logdet (B,)) per group


def _barrier_dimension(problem: LMIProblem) -> int:
    """Barrier parameter ``nu = sum_k m_k + |nonneg|`` (bounds the duality gap by ``nu / t``)."""
    return int(sum(b.size for b in problem.blocks) + problem.nonneg.size)


# ------------------------------------------------ products with a sparse basis U
Index = slice | IntArray


def _as_index(idx: IntArray) -> Index:
    """A slice when ``idx`` is a contiguous increasing range (views instead of copies)."""
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


@dataclass(frozen=True)
class _ColumnGroup:
    """Columns ``cols`` (a slice of the permuted basis) whose support is ``rows`` plus at most
    one row each: ``U[:, cols] = embed(rows, core) + E_own diag(own_val)``."""

    cols: slice
    rows: Index
    core: FloatArray  # U[rows, cols] with the own entries left out
    own: IntArray  # the extra row of each column (0 with own_val 0 when there is none)
    own_val: FloatArray


#: multiply-adds :class:`SparseBasis` must save to be used: below this its Python loop and
#: gathers cost more than they save (measured, best of 40 on the loaded machine: the 2x64 main
#: LMI, 131 rows, 13.5 M multiply-adds dense: ``U' W U`` 1.33 ms grouped against 0.78 ms dense;
#: 4x64, 259 rows: 3.1 ms against 22 ms; 2x256, 515 rows: 159 ms against 263 ms)
MIN_SAVING = 2e7


@dataclass(frozen=True)
class SparseBasis:
    """A basis ``U`` (``m x r``) stored by column groups, for ``W U`` and ``U' W U`` at a cost
    proportional to the supports instead of ``m``.

    The paper's main LMI has ``U = [G -/+ E | e_j - a_j p_j | e_j - b_j p_j]``
    (:mod:`gym_nntrack.certify.backends.factored_lmi`): the column of neuron ``j`` of layer
    ``l`` is the unit vector of its own row plus row ``j`` of ``Rv``, supported on the rows of
    layer ``l - 1``. Grouped by "support without its last row", the columns of one layer share
    that support, so ``W U`` costs ``m sum_l (n_{l-1} + 1) 2 n_l`` instead of ``m^2 r``. The
    grouping only decides the cost: every entry is the same sum of products (in another
    order) whatever the partition. ``perm`` orders the columns group by group.
    """

    m: int
    r: int
    perm: IntArray
    inv: IntArray
    groups: tuple[_ColumnGroup, ...]

    @classmethod
    def of(cls, U: FloatArray, min_saving: float = MIN_SAVING) -> SparseBasis | None:
        """The grouped form of ``U``, or None when ``W U`` and ``U' W U`` by groups would not save
        ``min_saving`` multiply-adds and half the work (or there are more than 64 groups)."""
        m, r = U.shape
        nz = U != 0
        keys: dict[tuple[int, ...], list[tuple[int, int]]] = {}
        for j in range(r):
            rows = np.flatnonzero(nz[:, j])
            own = int(rows[-1]) if rows.size else -1
            keys.setdefault(tuple(rows[:-1].tolist()), []).append((j, own))
        cost = sum((len(key) + 1) * len(members) for key, members in keys.items()) * (m + r)
        dense = m * r * (m + r)
        if 2 * cost > dense or dense - cost < min_saving or len(keys) > 64:
            return None
        groups, perm, start = [], [], 0
        for key, members in keys.items():
            cols = np.array([j for j, _ in members], dtype=np.int64)
            own = np.array([max(o, 0) for _, o in members], dtype=np.int64)
            rows = np.array(key, dtype=np.int64)
            own_val = np.where([o >= 0 for _, o in members], U[own, cols], 0.0)
            core = np.ascontiguousarray(U[np.ix_(rows, cols)])
            groups.append(_ColumnGroup(slice(start, start + cols.size), _as_index(rows), core, own, own_val))
            perm.append(cols)
            start += cols.size
        p = np.concatenate(perm)
        return cls(m, r, p, np.argsort(p), tuple(groups))

    def permuted(self, block: LMIBlock) -> LMIBlock:
        """``block`` with its basis columns in group order (``U[:, perm]``, ``p``, ``q`` renumbered):
        the same matrices, and :meth:`gram` needs no final permutation."""
        return dataclasses.replace(block, U=block.U[:, self.perm], p=self.inv[block.p], q=self.inv[block.q])

    def times(self, W: FloatArray) -> FloatArray:
        """``W U[:, perm]`` for a symmetric ``W`` (``m x m``)."""
        out = np.empty((self.m, self.r))
        for g in self.groups:
            out[:, g.cols] = W[:, g.rows] @ g.core + W[:, g.own] * g.own_val
        return out

    def gram(self, W: FloatArray) -> FloatArray:
        """``U[:, perm]' W U[:, perm]`` for a symmetric ``W``: the block rows of the upper block
        triangle, mirrored (half the work of the full product)."""
        WU = self.times(W)
        out = np.empty((self.r, self.r))
        for g in self.groups:
            a, b = g.cols.start, g.cols.stop
            blk = g.core.T @ WU[g.rows, a:] + g.own_val[:, None] * WU[g.own, a:]
            diag = blk[:, : b - a]
            out[a:b, a:b] = 0.5 * (diag + diag.T)
            out[a:b, b:] = blk[:, b - a :]
            out[b:, a:b] = blk[:, b - a :].T
        return out
