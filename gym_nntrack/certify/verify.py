"""The independent check of an infeasibility claim: a dual (Farkas) certificate, verified.

"A solver status is not a certificate" holds for ``"infeasible"`` too (docs/design.md section
3.8): :func:`farkas_evidence` asks the primal-dual method for a dual ray
(:func:`gym_nntrack.certify.backends.lowrank.farkas_dual_blocks`) and keeps it only when
:func:`gym_nntrack.certify.lmi.farkas_check` accepts it with floating-point error bounds. The
check of a certified result is :meth:`gym_nntrack.Certificate.verify` (``certificate.py``), on
the same numpy LMIs (:mod:`gym_nntrack.certify.lmi`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gym_nntrack.certify.backends.lowrank import farkas_dual_blocks
from gym_nntrack.certify.lmi import LMIStructure, farkas_check
from gym_nntrack.certify.sectors import Sectors
from gym_nntrack.certify.theorems import Theorem

__all__ = ["farkas_evidence"]


def farkas_evidence(
    structure: LMIStructure, sec: Sectors, d: np.ndarray | None, eps: float
) -> dict[str, Any] | str:
    """A verified dual (Farkas) certificate that the LMIs have no solution, or why there is none.

    The problem is the one ``certify`` solves first (scaled: ``P_s = c P``, ``c = min d_j^2``,
    so that the region blocks read ``[[d_j^2 / c, h_j], [h_j', P_s]]``): no ``P_s >= p_min I``
    (``p_min = 1`` for Thm 1, ``eps`` otherwise), ``Lambda_s >= 0`` with main LMI
    ``<= -eps I``. :func:`gym_nntrack.certify.backends.lowrank.farkas_dual_blocks` proposes the
    dual point and :func:`gym_nntrack.certify.lmi.farkas_check` checks it with floating-point
    error bounds; only a checked point is returned (as ``{"X", "T", "scale", "eps", "p_min",
    "claim", "margins"}``, stored in ``certificate.solver["farkas"]`` and re-checked by
    :meth:`gym_nntrack.Certificate.verify_infeasibility`).
    """
    p_min = 1.0 if structure.theorem == Theorem.GLOBAL else float(eps)
    c = 1.0 if d is None or structure.H is None else float(np.min(d) ** 2)
    d_s = None if d is None or structure.H is None else np.asarray(d, dtype=np.float64) / np.sqrt(c)
    rows = None if structure.H is None else structure.H[:, : structure.n_xt]
    found = farkas_dual_blocks(structure, sec.alpha, sec.beta, rows, d_s, float(eps), p_min)
    if found is None:
        return "the primal-dual method found no dual ray"
    main, regions, run = found
    X = _psd_part(main)
    T = None if regions is None else np.stack([_psd_part(t) for t in regions])
    try:
        margins = farkas_check(structure, sec.alpha, sec.beta, d_s, float(eps), p_min, X, T)
    except ValueError as exc:
        return f"dual check failed: {exc}"
    claim = f"no P >= {p_min / c:.3g} I, Lambda >= 0 with main LMI <= -{eps / c:.3g} I" + (
        "" if rows is None else " and E_P inside the boxes of d"
    )
    return {
        "X": X,
        "T": T,
        "scale": c,
        "eps": float(eps),
        "p_min": p_min,
        "claim": claim,
        "margins": margins,
        "iterations": run.get("iterations"),
    }


def _psd_part(M: np.ndarray) -> np.ndarray:
    """``M`` exactly symmetric and shifted by a few ulps of its norm, so that its smallest
    eigenvalue clears the eigenvalue error bound of the check (the shift is part of the evidence:
    the check uses this matrix, nothing else)."""
    S = 0.5 * (M + M.T)
    lo = float(np.linalg.eigvalsh(S)[0])
    shift = max(0.0, -lo) + 16.0 * S.shape[0] * float(np.finfo(np.float64).eps) * float(np.linalg.norm(S))
    return S + shift * np.eye(S.shape[0])
