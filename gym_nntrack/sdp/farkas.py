"""Candidate Farkas (dual) certificates of infeasibility from the primal-dual method."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from gym_nntrack.sdp.conic import _block_svec_columns, svec_upper_colmajor
from gym_nntrack.sdp.primal_dual import _dual_blocks, _PDData, solve_primal_dual
from gym_nntrack.sdp.problem import FloatArray, LMIBlock, LMIProblem, _sym_index


def _project_ray(
    D: _PDData, Xs: list[FloatArray], target: FloatArray | None = None, rounds: int = 30
) -> list[FloatArray]:
    """A point near the dual iterate ``Xs`` in the PSD cones with ``A(X)`` close to ``target``.

    Alternating projections: onto the affine set ``A(X) = target`` (``X - A*(z)``,
    ``A A* z = A(X) - target``: the Schur complement with identity scaling) and onto the cones
    (negative eigenvalues clipped), ending in the cones. Nothing here is trusted: the independent
    check decides whether the point proves infeasibility.
    """
    t = np.zeros(D.n) if target is None else target
    ident = [
        np.ones_like(x) if x.ndim == 1 else np.broadcast_to(np.eye(x.shape[-1]), x.shape).copy() for x in Xs
    ]
    try:
        cf = sla.cho_factor(D.schur(ident), check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return Xs
    out = Xs
    for _ in range(rounds):
        z = sla.cho_solve(cf, D.a_op(out) - t, check_finite=False)
        out = [_clip_psd(x - c) for x, c in zip(out, D.astar(z, False), strict=True)]
    return out


def _clip_psd(x: FloatArray) -> FloatArray:
    """Nearest point of the PSD cone (batched matrices) or of the non-negative orthant (vectors)."""
    if x.ndim == 1:
        return np.maximum(x, 0.0)
    S = 0.5 * (x + np.swapaxes(x, -1, -2))
    w, V = np.linalg.eigh(S)
    return (V * np.maximum(w, 0.0)[..., None, :]) @ np.swapaxes(V, -1, -2)


#: a dual ray kept from an earlier solve of the same blocks: the dual iterate per block of the
#: problem (block order) and the duals of the sign constraints (``solve_primal_dual``'s
#: ``info["dual"]``, ``info["dual_sign"]`` with ``keep_dual``)
Ray = tuple[list[FloatArray], FloatArray]


def farkas_dual(
    problem: LMIProblem,
    max_iter: int = 100,
    proof_radius: float = 1e10,
    delta: float = 1e-11,
    ray: Ray | None = None,
    homogeneous: LMIProblem | None = None,
) -> Iterator[tuple[list[FloatArray], dict[str, Any]]] | None:
    """Candidate Farkas certificates of infeasibility of ``problem``'s constraints.

    Runs :func:`solve_primal_dual` on the feasibility problem (objective dropped, no multiplier
    penalty); when it detects infeasibility, returns an iterator of candidates, each the dual
    point per block and the run's info: first the dual iterate projected onto the ray's
    equations, then, computed only if the caller asks for it (the first failed its check), the
    polished point of :func:`polish_dual` (one conic solve). ``None`` when no ray was found.
    Candidates only: the caller checks each independently
    (:func:`gym_nntrack.certify.lmi.farkas_check`).

    ``ray``: the dual iterate of an earlier run on the same blocks that ended ``"infeasible"``
    (e.g. the certifying solve itself, whose objective and margin may differ: a dual point only
    meets the blocks); when its shapes fit ``problem``, it replaces the feasibility solve
    (``info["warm_start"]``). Measured (benchmarks/results_scaling.md, session 7): the same
    verified statuses on 10 of 10 claims from 2x16 to 4x64, without a solve of 0.1-5 s.

    ``homogeneous``: ``problem`` without its region blocks (:func:`margin_problem`'s input).
    When given, the candidate after the projected ray (and the only one when no ray was found)
    is the largest-margin point of :func:`margin_dual` on it, with zero region duals (the LMIs
    are homogeneous: a scaled-up solution meets every region block, so a Farkas point needs no
    region part; docs/design.md section 3.8).
    """
    margin = _margin_candidate(problem, homogeneous)
    if ray is not None and _fits(problem, ray):
        D = _PDData(problem)
        Xs = _order_blocks(D, list(ray[0]), np.asarray(ray[1]))
        info: dict[str, Any] = {"warm_start": True, "iterations": 0, "solve_time_s": 0.0}
    else:
        feas = dataclasses.replace(problem, c=np.zeros_like(problem.c))
        res = solve_primal_dual(
            feas, max_iter=max_iter, multiplier_penalty=0.0, keep_dual=True, proof_radius=proof_radius
        )
        if res.status != "infeasible" or "dual" not in res.info:
            alone = None if margin is None else margin()
            return None if alone is None else iter([alone])
        D = res.info.pop("pd_data")
        Xs = _order_blocks(D, res.info["dual"], res.info["dual_sign"])
        info = {k: v for k, v in res.info.items() if isinstance(v, (int, float, str, bool))}
        info.update(iterations=res.iterations, solve_time_s=res.solve_time)
    # the ray's residual A(X) pushed to zero (the signs the Farkas argument needs then come from
    # the interior duals of ``P >= p_min I`` and ``lambda >= 0``, where they are not too small)
    # target -delta (not 0) at the diagonal of P and at every multiplier: C_P <= -delta I and
    # c_lam <= -delta even where those duals vanish, so rounding cannot flip the signs
    target = np.zeros(D.n)
    a_idx, b_idx = _sym_index(int(problem.meta["n_xt"]))
    jP = np.arange(problem.slices["P"].start, problem.slices["P"].stop)
    target[jP] = np.where(a_idx == b_idx, -delta, 0.0)
    target[problem.nonneg] = -delta
    duals, _ = _dual_blocks(D, _project_ray(D, Xs, target))
    return _candidates(problem, duals, info, margin)


def _fits(problem: LMIProblem, ray: Ray) -> bool:
    """Whether ``ray`` has one finite dual matrix of each block's size and one sign dual per
    sign constraint of ``problem``."""
    blocks, sign = ray
    if len(blocks) != len(problem.blocks) or np.shape(sign) != (problem.nonneg.size,):
        return False
    return all(
        np.shape(x) == (b.size, b.size) and bool(np.all(np.isfinite(x)))
        for x, b in zip(blocks, problem.blocks, strict=True)
    ) and bool(np.all(np.isfinite(sign)))


Candidate = tuple[list[FloatArray], dict[str, Any]]


def _margin_candidate(
    problem: LMIProblem, homogeneous: LMIProblem | None
) -> Callable[[], Candidate | None] | None:
    """A deferred :func:`margin_dual` point as duals of ``problem``'s blocks (main block first,
    zero duals elsewhere), or None without ``homogeneous``."""
    if homogeneous is None:
        return None

    def compute() -> Candidate | None:
        found = margin_dual(homogeneous)
        if found is None:
            return None
        X, info = found
        zeros = [np.zeros((b.size, b.size)) for b in problem.blocks[1:]]
        return [X, *zeros], {**info, "margin_dual": True}

    return compute


def _later(margin: Callable[[], Candidate | None] | None) -> Iterator[Candidate]:
    """The deferred margin candidate, computed when the caller asks for it."""
    found = None if margin is None else margin()
    if found is not None:
        yield found


def _candidates(
    problem: LMIProblem,
    duals: list[FloatArray],
    info: dict[str, Any],
    margin: Callable[[], Candidate | None] | None = None,
) -> Iterator[Candidate]:
    """The projected ray, then (each only when the caller asks for another) the largest-margin
    point and the ray's polished point."""
    yield duals, info
    yield from _later(margin)
    polished = polish_dual(problem, duals)
    if polished is not None:
        yield polished[0], {**info, "polish_margin": polished[1]}


#: blocks up to this size keep a full PSD dual in :func:`polish_dual`; in larger ones (the main
#: LMI) the dual is ``V_r Y V_r' + V_o diag(y) V_o'`` in the ray's eigenbasis (``Y`` PSD over
#: the :data:`_POLISH_RANK` leading eigenvectors, ``y >= 0`` on the others): Clarabel's cost
#: grows with the cube of a PSD cone's svec size (measured: a full 67-row cone took 25 s)
_POLISH_FULL = 16
_POLISH_RANK = 24


def _split_block(
    block: LMIBlock, X: FloatArray, n: int
) -> tuple[LMIBlock, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The ray's eigenbasis ``[V_r, V_o]`` of ``X`` (leading :data:`_POLISH_RANK` first), the block
    projected onto ``V_r`` (``V_r' F_i V_r``), and for ``V_o`` the columns ``<F_i, v_j v_j'>``
    (``n x m_o``) and ``<F_0, v_j v_j'>``."""
    w, V = np.linalg.eigh(0.5 * (X + X.T))
    V = V[:, ::-1]
    r = min(_POLISH_RANK, V.shape[1])
    Vr, Vo = V[:, :r], V[:, r:]
    proj = LMIBlock(Vr.T @ block.F0 @ Vr, Vr.T @ block.U, block.var, block.p, block.q, block.val, block.name)
    UV = block.U.T @ Vo
    H = np.zeros((n, Vo.shape[1]))
    np.add.at(H, block.var, block.val[:, None] * UV[block.p] * UV[block.q])
    return proj, Vr, Vo, H, np.einsum("ij,ik,kj->j", Vo, block.F0, Vo)


@dataclass(frozen=True)
class _Part:
    """One group of variables of :func:`polish_dual`: a PSD dual in svec form (``size`` rows;
    ``basis`` maps it back, ``margin``: at least ``delta I``) or non-negative weights of the
    rank-one duals ``v_j v_j'`` (the columns of ``basis``)."""

    kind: str  # "svec" or "diag"
    dim: int  # the matrix size (svec) or the number of weights (diag)
    size: int  # number of variables
    margin: bool = False
    basis: FloatArray | None = None


def _polish_columns(
    problem: LMIProblem, duals: list[FloatArray], margin_blocks: set[int]
) -> tuple[FloatArray, FloatArray, list[_Part]]:
    """``A(X)`` and ``<F_0, X>`` as linear maps of the polish variables (blocks, then the sign
    duals and ``delta``): ``(H, f, parts)``."""
    n = problem.n_vars
    H_parts, f_parts, parts = [], [], []
    for k, (b, X) in enumerate(zip(problem.blocks, duals, strict=True)):
        if b.size > _POLISH_FULL:
            proj, Vr, Vo, H, f0 = _split_block(b, X, n)
            A, g0 = _block_svec_columns(proj, n)
            H_parts += [A.T.toarray(), H]
            f_parts += [g0, f0]
            parts += [
                _Part("svec", proj.size, A.shape[0], False, Vr),
                _Part("diag", H.shape[1], H.shape[1], False, Vo),
            ]
        else:
            A, f0 = _block_svec_columns(b, n)
            H_parts.append(A.T.toarray())
            f_parts.append(f0)
            parts.append(_Part("svec", b.size, A.shape[0], k in margin_blocks))
    nn = problem.nonneg
    Hs = np.zeros((n, nn.size))
    Hs[nn, np.arange(nn.size)] = 1.0
    parts.append(_Part("diag", nn.size, nn.size, True))
    return (
        np.hstack([*H_parts, Hs, np.zeros((n, 1))]),
        np.concatenate([*f_parts, np.zeros(nn.size + 1)]),
        parts,
    )


def _polish_cones(parts: list[_Part], off: int, nz: int) -> tuple[sp.csc_matrix, FloatArray, Any]:
    """Rows ``s = b - A z`` and the cone of one part (variables from ``off``; ``delta`` last)."""
    import clarabel

    p = parts[0]
    sel = sp.csc_matrix((-np.ones(p.size), (np.arange(p.size), off + np.arange(p.size))), shape=(p.size, nz))
    if p.kind == "diag":
        shift = np.ones(p.size) if p.margin else np.zeros(p.size)
        cone = clarabel.NonnegativeConeT(p.size)
    else:
        r, c, _ = svec_upper_colmajor(p.dim)
        shift = np.where(r == c, 1.0, 0.0) if p.margin else np.zeros(p.size)
        cone = clarabel.PSDTriangleConeT(p.dim)
    delta = sp.csc_matrix((shift, (np.arange(p.size), np.full(p.size, nz - 1))), shape=(p.size, nz))
    return sp.csc_matrix(sel + delta), np.zeros(p.size), cone


def _polish_blocks(z: FloatArray, parts: list[_Part]) -> list[FloatArray]:
    """The block duals of the polish solution (the sign duals are implied: not returned)."""
    out: list[FloatArray] = []
    off = 0
    for p in parts[:-1]:
        x = z[off : off + p.size]
        off += p.size
        if p.kind == "diag":  # rank-one terms added to the projected part of the same block
            assert p.basis is not None
            out[-1] = out[-1] + (p.basis * np.maximum(x, 0.0)) @ p.basis.T
            continue
        r, c, scale = svec_upper_colmajor(p.dim)
        M = np.zeros((p.dim, p.dim))
        M[r, c] = x / scale
        M[c, r] = x / scale
        out.append(M if p.basis is None else p.basis @ M @ p.basis.T)
    return out


def polish_dual(problem: LMIProblem, duals: list[FloatArray]) -> tuple[list[FloatArray], float] | None:
    """A Farkas point near the ray ``duals`` with the largest margin ``delta`` (one conic solve).

    The dual of infeasibility of ``F_k(y) >= 0`` (all ``k``, the sign constraints as a diagonal
    block): ``X_k >= 0`` with ``sum_k <F_ki, X_k> = 0`` for every ``i`` and ``sum_k <F_k0, X_k> < 0``.
    The independent check (:func:`gym_nntrack.certify.lmi.farkas_check`) recomputes the implied
    duals of ``P >= p_min I`` and of ``lambda >= 0`` (every block but the main LMI, block 0, and
    the region blocks ``meta["region_blocks"]``; the sign duals) from the main and region duals,
    with rounding, so they must be bounded away from zero. Maximise ``delta <= 1`` subject to
    those duals ``>= delta I``, ``sum_k <F_k0, X_k> <= -1``, full PSD duals for the small blocks
    and, for a large one (the main LMI), ``V_r Y V_r' + V_o diag(y) V_o'`` in the ray's eigenbasis
    (:data:`_POLISH_RANK`). Solved by Clarabel (``n_vars`` equality rows). Measured on the generated
    16x16 and 32x32 Thm 2 instances at d = 0.3 where the projected ray failed the check (a
    multiplier coefficient of +2e-12 to +4e-11): every polished point passed, in 0.5-1.5 s.
    ``None`` unless Clarabel ends solved with ``delta > 0``. A candidate only: the caller checks it.
    """
    import clarabel

    n = problem.n_vars
    margin_blocks = set(range(1, len(problem.blocks))) - set(problem.meta.get("region_blocks", []))
    H, f, parts = _polish_columns(problem, duals, margin_blocks)
    nz = H.shape[1]
    rows = [
        sp.csc_matrix(H),
        sp.csc_matrix(f[None, :]),
        sp.csc_matrix(([1.0], ([0], [nz - 1])), shape=(1, nz)),
    ]
    rhs = [np.zeros(n), np.array([-1.0]), np.array([1.0])]
    cones = [clarabel.ZeroConeT(n), clarabel.NonnegativeConeT(2)]
    off = 0
    for k in range(len(parts)):
        A, b, cone = _polish_cones(parts[k:], off, nz)
        rows.append(A)
        rhs.append(b)
        cones.append(cone)
        off += parts[k].size
    q = np.zeros(nz)
    q[-1] = -1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    A_all, b_all = sp.vstack(rows).tocsc(), np.concatenate(rhs)
    try:
        solver = clarabel.DefaultSolver(sp.csc_matrix((nz, nz)), q, A_all, b_all, cones, settings)
        sol = solver.solve()
    except Exception:  # a failed polish leaves the projected ray (the check decides)
        return None
    except BaseException as exc:  # pyo3's PanicException (a Rust panic in Clarabel) included
        if type(exc).__name__ != "PanicException":
            raise
        return None
    z = np.asarray(sol.x)
    if str(sol.status).split(".")[-1] != "Solved" or not z[-1] > 0:
        return None
    return _polish_blocks(z, parts), float(z[-1])


def _order_blocks(D: _PDData, per_block: list[FloatArray], sign: FloatArray) -> list[FloatArray]:
    """Inverse of :func:`_dual_blocks`: per-block matrices to ``_PDData``'s order."""
    Xs: list[FloatArray] = [per_block[k] for k in D.factored]
    for gr in D.groups:
        Xs.append(np.stack([per_block[k] for k in gr.index]))
    Xs.append(sign)
    return Xs


def margin_problem(problem: LMIProblem) -> LMIProblem:
    """The largest-margin Farkas search of a homogeneous ``problem`` (its dual is that search).

    ``problem``: block 0 the main LMI (``F_0 = -eps I``), the other blocks homogeneous up to
    their ``F_0`` (``P >= p_min I``), sign constraints ``y_i >= 0``, no region blocks (e.g.
    :func:`gym_nntrack.certify.backends.factored_lmi._factored_problem` without region rows).
    Returned: variables ``(y, tau)``, minimise ``tau`` s.t. block 0 without ``F_0`` plus
    ``tau I`` ``>= 0``, the other blocks without ``F_0`` (``P >= 0``), the same sign
    constraints, and ``tr P + sum_{i in nonneg} y_i >= 1``. Its dual: ``X_0 >= 0`` with
    ``tr X_0 = 1`` whose adjoint is ``<= -nu`` on ``P`` (``C_P <= -nu I``) and on every sign
    variable (``c_lam <= -nu``), maximising ``nu``: a Farkas point with the largest margin that
    the floating-point check (:func:`gym_nntrack.certify.lmi.farkas_check`) needs, which the
    ray of a feasibility solve does not seek (its duals of ``P >= p_min I`` and of
    ``lambda >= 0`` tend to zero: docs/design.md section 3.8). ``tau* > 0`` iff such a point
    with ``nu > 0`` exists; a strictly feasible ``problem`` makes this one unbounded below.
    """
    n = problem.n_vars
    tau = n
    main = problem.blocks[0]
    m, r = main.size, main.U.shape[1]
    blocks = [
        LMIBlock(
            np.zeros((m, m)),
            np.hstack([main.U, np.eye(m)]),
            np.concatenate([main.var, np.full(m, tau)]),
            np.concatenate([main.p, r + np.arange(m)]),
            np.concatenate([main.q, r + np.arange(m)]),
            np.concatenate([main.val, np.ones(m)]),
            main.name,
        )
    ]
    blocks += [dataclasses.replace(b, F0=np.zeros_like(b.F0)) for b in problem.blocks[1:]]
    a_idx, b_idx = _sym_index(int(problem.meta["n_xt"]))
    jP = np.arange(problem.slices["P"].start, problem.slices["P"].stop)[a_idx == b_idx]
    jn = np.concatenate([jP, problem.nonneg])
    blocks.append(
        LMIBlock(-np.ones((1, 1)), np.ones((1, 1)), jn, 0 * jn, 0 * jn, np.ones(jn.size), "normalisation")
    )
    c = np.zeros(n + 1)
    c[tau] = 1.0
    return LMIProblem(c=c, blocks=blocks, nonneg=problem.nonneg, slices=problem.slices, meta=problem.meta)


def margin_dual(
    problem: LMIProblem, max_iter: int = 100, tol_feas: float = 1e-9, tol_gap_rel: float = 1e-6
) -> tuple[FloatArray, dict[str, Any]] | None:
    """The main block's dual of :func:`margin_problem` solved by :func:`solve_primal_dual`.

    ``(X_0, info)`` when the solve ends ``"optimal"`` with ``tau > 0`` (``info["margin_tau"]``:
    the optimal ``tau``, ``info["iterations"]``); ``None`` otherwise (a ``problem`` that is
    feasible has no such point). A candidate only: the caller's check decides.
    """
    mp = margin_problem(problem)
    # tol_feas: the dual residual |c - A(X)| must stay below the margin itself (tau ~ 1e-7 on the
    # generated instances); at the default 1e-6 it did not on lqr-cart 2x256 (a multiplier
    # coefficient of +9e-12 instead of <= -1e-7)
    res = solve_primal_dual(
        mp, tol_gap_rel, tol_feas, max_iter, multiplier_penalty=0.0, keep_dual=True
    )
    if res.status != "optimal" or res.y is None or "dual" not in res.info or not res.y[-1] > 0:
        return None
    info = {"margin_tau": float(res.y[-1]), "iterations": res.iterations, "solve_time_s": res.solve_time}
    return np.asarray(res.info["dual"][0]), info
