"""Certification of Thm 1/2/3 (Pauli et al., L4DC 2021): from a network to a verified certificate.

Read in this order (docs/design.md section 3):

- :mod:`~gym_nntrack.certify.api`: :func:`certify` and :class:`CertifyOptions` -- the entry point;
- :mod:`~gym_nntrack.certify.theorems`: :class:`Theorem` and the per-theorem setup;
- :mod:`~gym_nntrack.certify.sectors`: boxes and sectors of the activations (sound rules);
- :mod:`~gym_nntrack.certify.lmi`: the LMIs' matrices and their numpy evaluation with error bounds,
  shared by every backend and by the verification;
- :mod:`~gym_nntrack.certify.backends`: the solvers (Clarabel, cvxpy, lowrank), one protocol;
- :mod:`~gym_nntrack.certify.attempts`: the retry ladder; :mod:`~gym_nntrack.certify.search`:
  the searches over ``d`` and the reference ball;
- :mod:`~gym_nntrack.certify.certificate`: the :class:`Certificate` record and JSON v1;
  :mod:`~gym_nntrack.certify.verify`: its independent check (:meth:`Certificate.verify`) and the
  check of an infeasibility claim.

Note: ``gym_nntrack.certify`` (the attribute of the top-level package) is the function
:func:`certify`; import the modules with ``from gym_nntrack.certify.<module> import ...``.
"""

from gym_nntrack.certify.api import (
    AUTO_LOWRANK_ABOVE,
    DEFAULT_SOLVER,
    SECTOR_CHOICES,
    CertifyOptions,
    certify,
    infer_input_maps,
)
from gym_nntrack.certify.attempts import LADDER, LOWRANK_EXTRA, Attempt
from gym_nntrack.certify.backends import SOLVERS
from gym_nntrack.certify.certificate import Certificate, CertificateError
from gym_nntrack.certify.search import D_SCORES, optimize_d_search
from gym_nntrack.certify.theorems import DEFAULT_D, Theorem

__all__ = [
    "certify",
    "CertifyOptions",
    "Certificate",
    "CertificateError",
    "Theorem",
    "infer_input_maps",
    "DEFAULT_D",
    "SECTOR_CHOICES",
    "SOLVERS",
    "DEFAULT_SOLVER",
    "AUTO_LOWRANK_ABOVE",
    "Attempt",
    "LADDER",
    "LOWRANK_EXTRA",
    "optimize_d_search",
    "D_SCORES",
]
