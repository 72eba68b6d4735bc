"""Candidate Farkas (dual) certificates of infeasibility from the primal-dual method."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import scipy.linalg as sla

from gym_nntrack.sdp.primal_dual import _dual_blocks, _PDData, solve_primal_dual
from gym_nntrack.sdp.problem import FloatArray, LMIProblem, _sym_index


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


def farkas_dual(
    problem: LMIProblem, max_iter: int = 100, proof_radius: float = 1e10, delta: float = 1e-11
) -> tuple[list[FloatArray], dict[str, Any]] | None:
    """A candidate Farkas certificate of infeasibility of ``problem``'s constraints.

    Runs :func:`solve_primal_dual` on the feasibility problem (objective dropped, no multiplier
    penalty); when it detects infeasibility, returns the normalised dual iterate per block
    (interior, so strictly positive definite) and the run's info, else ``None``. A candidate
    only: the caller checks it independently (:func:`gym_nntrack.certify.lmi.farkas_check`).
    """
    feas = dataclasses.replace(problem, c=np.zeros_like(problem.c))
    res = solve_primal_dual(
        feas, max_iter=max_iter, multiplier_penalty=0.0, keep_dual=True, proof_radius=proof_radius
    )
    if res.status != "infeasible" or "dual" not in res.info:
        return None
    D: _PDData = res.info.pop("pd_data")
    # the ray's residual A(X) pushed to zero (the signs the Farkas argument needs then come from
    # the interior duals of ``P >= p_min I`` and ``lambda >= 0``, where they are not too small)
    Xs = _order_blocks(D, res.info["dual"], res.info["dual_sign"])
    # target -delta (not 0) at the diagonal of P and at every multiplier: C_P <= -delta I and
    # c_lam <= -delta even where those duals vanish, so rounding cannot flip the signs
    target = np.zeros(D.n)
    a_idx, b_idx = _sym_index(int(problem.meta["n_xt"]))
    jP = np.arange(problem.slices["P"].start, problem.slices["P"].stop)
    target[jP] = np.where(a_idx == b_idx, -delta, 0.0)
    target[problem.nonneg] = -delta
    duals, _ = _dual_blocks(D, _project_ray(D, Xs, target))
    info = {k: v for k, v in res.info.items() if isinstance(v, (int, float, str, bool))}
    info.update(iterations=res.iterations, solve_time_s=res.solve_time)
    return duals, info


def _order_blocks(D: _PDData, per_block: list[FloatArray], sign: FloatArray) -> list[FloatArray]:
    """Inverse of :func:`_dual_blocks`: per-block matrices to ``_PDData``'s order."""
    Xs: list[FloatArray] = [per_block[k] for k in D.factored]
    for gr in D.groups:
        Xs.append(np.stack([per_block[k] for k in gr.index]))
    Xs.append(sign)
    return Xs
