"""The ``"lowrank"`` backend and the dual point of an infeasibility claim: the calls into
:mod:`gym_nntrack.sdp`.

:func:`build` and :func:`farkas_dual_blocks` are the only places where :mod:`gym_nntrack.certify`
calls the generic solvers of :mod:`gym_nntrack.sdp` (besides the Clarabel assembly of
:mod:`~gym_nntrack.certify.backends.clarabel`): the interior-point method on the factored LMI
data (large networks, above :data:`gym_nntrack.certify.api.AUTO_LOWRANK_ABOVE` rows), and the
primal-dual method's Farkas ray, which :func:`gym_nntrack.certify.lmi.farkas_check` then checks.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from gym_nntrack.certify.backends.base import Backend, Problem
from gym_nntrack.certify.lmi import FloatArray, LMIStructure

__all__ = ["BACKEND", "farkas_dual_blocks"]


def build(structure: LMIStructure) -> Problem:
    """-- the call into :mod:`gym_nntrack.sdp` (lowrank backend) --"""
    from gym_nntrack.certify.backends.structure import StructureSDP

    return StructureSDP(structure, "lowrank")


def lowrank_options(rung: Any, opts: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`gym_nntrack.sdp.solve_lowrank` keywords of one rung: the caller's (no re-centring
    step and no Clarabel settings)."""
    return dict(opts)


def farkas_dual_blocks(
    structure: LMIStructure,
    alpha: FloatArray,
    beta: FloatArray,
    rows: FloatArray | None,
    d: FloatArray | None,
    eps: float,
    p_min: float,
    ray: Any = None,
) -> Iterator[tuple[FloatArray, list[FloatArray] | None, dict[str, Any]]] | None:
    """-- the call into :mod:`gym_nntrack.sdp` (infeasibility) --

    Candidate dual (Farkas) points of the feasibility problem ``P >= p_min I``, ``Lambda >= 0``,
    main LMI ``<= -eps I`` (and the region blocks of ``rows``, ``d``), in the order of
    :func:`gym_nntrack.sdp.farkas_dual` (each computed when asked for): the main block, the
    region blocks (None for Thm 1) and the run's info; None when the primal-dual method finds no
    ray. Candidates only (:func:`gym_nntrack.certify.verify.farkas_evidence` checks each).
    ``ray``: the dual ray of the certifying solve of the same blocks
    (:attr:`~gym_nntrack.certify.backends.structure.StructureSDP.last_ray`), used instead of a
    new feasibility solve when it fits (:func:`gym_nntrack.sdp.farkas_dual`). The same blocks
    without the region rows give the largest-margin candidate (:func:`gym_nntrack.sdp.farkas.margin_dual`).
    """
    from gym_nntrack.certify.backends.factored_lmi import _factored_problem
    from gym_nntrack.sdp import farkas_dual

    pb = _factored_problem(structure.G, structure.Rv, alpha, beta, rows, d, eps, p_min, 1.0, 1.0)
    hom = _factored_problem(structure.G, structure.Rv, alpha, beta, None, None, eps, p_min, 1.0, 1.0)
    found = farkas_dual(pb, ray=ray, homogeneous=hom)
    if found is None:
        return None
    blocks = pb.meta.get("region_blocks", [])
    return (
        (np.asarray(duals[0]), None if rows is None else [np.asarray(duals[k]) for k in blocks], run)
        for duals, run in found
    )


BACKEND = Backend("lowrank", "lowrank", build, lowrank_options, recentres=False)
