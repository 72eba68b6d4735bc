"""Certified reference governor (paper section 3.4, eq. RG) and its Gymnasium wrappers.

Modules
-------
level
    :class:`~gym_nntrack.governor.level.LevelFunction`: ``xt*(r)`` and the level, shared with
    :meth:`gym_nntrack.Certificate.level`.
core
    :class:`ReferenceGovernor` (single state or batch) and :class:`GovernorResult`.
scalar
    The table of ``xt*(r)`` built once, and the general (batched) exact scalar projection.
hermite
    The fine Hermite table (and the earlier per-step path: coarse scan, fine window, one level call).
step
    :class:`~gym_nntrack.governor.step.StepProjector`, the per-step projection of one state
    that the governor runs first: the flat fine table, one Newton root, the proof by the bound
    (or one level call).
warm
    :class:`~gym_nntrack.governor.warm.ClearedPrefix`, the warm start of a one-sided step: cells
    proven free at an earlier state stay free within their ``P``-norm slack.
floats
    Straight-line Python-float kernels of the per-step path (bit for bit the loops they replace).
bound
    :class:`~gym_nntrack.governor.bound.LevelBound`, the rigorous enclosure of the level near a
    crossing, and :class:`~gym_nntrack.governor.bound.ProjectionConfig` (exact probes or bound).
rows
    :class:`~gym_nntrack.governor.rows.RowsLane`, the lane of ``step`` batched over states (the
    vector governor).
batch
    The same fast path batched over states (the vector env).
vector
    The projection for vector references.
matching
    :func:`check_certificate`: does a certificate describe an env's loop and network?
wrappers
    :class:`ReferenceGovernorWrapper`, :class:`VectorReferenceGovernorWrapper`.
"""

from gym_nntrack.governor.bound import ProjectionConfig
from gym_nntrack.governor.core import GovernorResult, ReferenceGovernor
from gym_nntrack.governor.matching import CertificateMismatchError, check_certificate
from gym_nntrack.governor.wrappers import ReferenceGovernorWrapper, VectorReferenceGovernorWrapper

__all__ = [
    "GovernorResult",
    "ProjectionConfig",
    "ReferenceGovernor",
    "ReferenceGovernorWrapper",
    "VectorReferenceGovernorWrapper",
    "CertificateMismatchError",
    "check_certificate",
]
