"""The ``"clarabel"`` backend: the conic form of the LMIs assembled once, solved by Clarabel.

The assembly is :class:`gym_nntrack.sdp.StructureSDP` (no cvxpy): a solve writes only the
numbers that change and calls Clarabel; the default backend for every network of the paper's
size (:data:`gym_nntrack.certify.api.AUTO_LOWRANK_ABOVE`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gym_nntrack import limits
from gym_nntrack.certify.backends.base import Backend, Problem
from gym_nntrack.certify.lmi import LMIStructure

__all__ = ["BACKEND", "CLARABEL_TOLERANCES", "clarabel_options"]

#: Clarabel tolerances of every attempt (clarabel and cvxpy backends): CVXOPT's defaults (1e-7)
#: instead of Clarabel's 1e-8, which its iterates often miss by a factor of 2-3 on these LMIs (the
#: primal residual jumps at the last step and the solve ends "AlmostSolved"). Feasibility is
#: decided by the independent verification, never by this tolerance; a 1e-7 relative gap
#: changes trace P by less than the digits reported
CLARABEL_TOLERANCES: Mapping[str, float] = {"tol_feas": 1e-7, "tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7}


def build(structure: LMIStructure) -> Problem:
    """-- the call into :mod:`gym_nntrack.sdp` (Clarabel backend) --"""
    from gym_nntrack.sdp import StructureSDP

    return StructureSDP(structure, "clarabel")


def clarabel_options(rung: Any, opts: Mapping[str, Any]) -> dict[str, Any]:
    """Clarabel settings of one rung: the tolerances, the rung's settings, then the caller's,
    and the time left before the deadline (:mod:`gym_nntrack.limits`)."""
    out = {**CLARABEL_TOLERANCES, **rung.settings, **opts}
    left = limits.remaining()
    if left is not None:
        out["time_limit"] = max(left, 1e-3)
    return out


BACKEND = Backend("clarabel", "clarabel", build, clarabel_options)
