"""The protocol of a backend (:mod:`gym_nntrack.certify.backends`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from gym_nntrack.certify.lmi import LMISolution, LMIStructure
from gym_nntrack.certify.sectors import Sectors

__all__ = ["Problem", "Backend"]


class Problem(Protocol):
    """A compiled SDP of Thm 1/2/3 (:class:`~gym_nntrack.certify.backends.cvxpy.CvxpyProblem`,
    :class:`gym_nntrack.sdp.StructureSDP`)."""

    structure: LMIStructure
    build_time_s: float

    def solve(self, sectors: Sectors, d: Any = None, **kwargs: Any) -> LMISolution:
        """Set the numbers and solve; never raises on solver failure (the status says it)."""
        ...


@dataclass(frozen=True)
class Backend:
    """How :func:`gym_nntrack.certify` builds and calls one solver.

    Attributes
    ----------
    name : ``"clarabel"``, ``"cvxpy"`` or ``"lowrank"`` (the ``solver=`` value)
    label : recorded in ``certificate.solver["backend"]``
    build : the problem of one :class:`LMIStructure`
    options : the solve keywords of one rung of the retry ladder
        (:class:`~gym_nntrack.certify.attempts.Attempt`), given the caller's ``solver_options``
    recentres : whether the backend takes the re-centring step of a rung (else the ladder gets
        :data:`~gym_nntrack.certify.attempts.LOWRANK_EXTRA` and rungs that differ only in what it
        ignores are solved once)
    """

    name: str
    label: str
    build: Callable[[LMIStructure], Problem]
    options: Callable[[Any, Mapping[str, Any]], dict[str, Any]]
    recentres: bool = True
