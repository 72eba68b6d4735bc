"""The solver backends of :func:`gym_nntrack.certify`: one small protocol, three implementations.

A backend turns the constant matrices of the LMIs (:class:`~gym_nntrack.certify.lmi.LMIStructure`)
into a problem that is built once per network and loop and solved many times (the sectors,
``d``, the margin and the objective weights change between solves). Its ``solve`` returns an
:class:`~gym_nntrack.certify.lmi.LMISolution`, which is never a certificate by itself: every
result goes through the same independent verification (:meth:`gym_nntrack.Certificate.verify`).

- :mod:`~gym_nntrack.certify.backends.clarabel`: Clarabel on the conic form assembled directly;
- :mod:`~gym_nntrack.certify.backends.cvxpy`: the cvxpy problem (DPP), solved by Clarabel; the
  only one with the ``logdet`` objective;
- :mod:`~gym_nntrack.certify.backends.lowrank`: the interior-point method on the factored data
  of :mod:`gym_nntrack.sdp` (large networks), and the dual (Farkas) point of an infeasibility claim.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

from gym_nntrack.certify.backends import clarabel, cvxpy, lowrank
from gym_nntrack.certify.backends.base import Backend, Problem
from gym_nntrack.certify.lmi import lmi_structure
from gym_nntrack.sdp import blas_limited  # the BLAS thread limit of every solve (certify)

__all__ = ["Problem", "Backend", "BACKENDS", "SOLVERS", "get_backend", "problem", "blas_limited"]


#: the backends by their ``solver=`` name
BACKENDS: Mapping[str, Backend] = {b.name: b for b in (clarabel.BACKEND, cvxpy.BACKEND, lowrank.BACKEND)}
#: the ``solver=`` names of the backends
SOLVERS: tuple[str, ...] = tuple(BACKENDS)


def get_backend(name: str) -> Backend:
    """The backend called ``name`` (one of :data:`SOLVERS`)."""
    try:
        return BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown solver {name!r}; use 'auto' or one of {', '.join(SOLVERS)}") from None


_CACHE: OrderedDict[tuple[Any, ...], Problem] = OrderedDict()
_CACHE_SIZE = 16


def problem(network: Any, loop: Any, theorem: str, backend: str) -> Problem:
    """The problem of one network, loop, theorem and backend, built once and cached (LRU, 16)."""
    key = (
        backend,
        network.sha256(),
        loop.plant.A.tobytes(),
        loop.plant.B.tobytes(),
        loop.plant.C.tobytes(),
        loop.k_xi.tobytes(),
        loop.integrator,
        str(theorem),
    )
    prob = _CACHE.get(key)
    if prob is None:
        prob = get_backend(backend).build(lmi_structure(network, loop, theorem))
        _CACHE[key] = prob
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return prob
