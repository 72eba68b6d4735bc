"""The paper's three theorems as a type, and what each needs before a solve.

:class:`Theorem` names Thm 1 (global), Thm 2 (local) and Thm 3 (reference set) of Pauli et al.
(docs/design.md section 3). :func:`setup` does the per-theorem part of :func:`gym_nntrack.certify`:
the steady state the sectors are taken about (Thm 2: of its reference, Thm 3: of ``r_nom``), the
sector rule (:func:`gym_nntrack.certify.sectors.certificate_sectors`), the first-layer
half-widths ``d`` and the reference row ``W^0 (Hx M + Hr)`` of the corrected Thm 3 region rows
(section 3.5); :func:`check_choices` refuses the options a theorem does not take.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Theorem",
    "THEOREMS",
    "DEFAULT_D",
    "TheoremSetup",
    "setup",
    "check_choices",
    "region_rows",
    "reference_row",
    "as_vector",
]

FloatArray = NDArray[np.float64]

#: default first-layer half-width (the paper's example, section 4: d_i = 0.345)
DEFAULT_D = 0.345


class Theorem(str, Enum):
    """The paper's three certificates (a string type: ``Theorem.LOCAL == "local"``).

    - ``GLOBAL``: Thm 1, global exponential stability (global sectors);
    - ``LOCAL``: Thm 2, local stability of one reference's steady state, with an ellipsoidal
      region of attraction (sectors over the first-layer box about ``v*``);
    - ``REFERENCE_SET``: Thm 3, local stability for a set of references about ``r_nom``.

    Members compare, hash, format and serialise as their values, so the strings used in the
    JSON format, on the command line and in ``certify(theorem="local")`` stay valid.
    """

    GLOBAL = "global"
    LOCAL = "local"
    REFERENCE_SET = "reference-set"

    __hash__ = str.__hash__

    def __str__(self) -> str:
        return str.__str__(self)

    __format__ = str.__format__

    @property
    def label(self) -> str:
        """``"Thm 1"``, ``"Thm 2"`` or ``"Thm 3"``."""
        return {"global": "Thm 1", "local": "Thm 2", "reference-set": "Thm 3"}[self.value]

    @classmethod
    def parse(cls, value: str | Theorem) -> Theorem:
        """``value`` as a :class:`Theorem`.

        Raises
        ------
        ValueError
            Naming the unknown value and the known ones.
        """
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"unknown theorem {value!r}; use one of {', '.join(THEOREMS)}") from None


THEOREMS: tuple[str, ...] = tuple(t.value for t in Theorem)


def check_choices(theorem: Theorem, sectors: str, objective: str, integrator: bool) -> None:
    """Refuse the options ``theorem`` does not take (one-line ``ValueError`` naming them)."""
    if sectors == "sound-tight" and theorem != Theorem.REFERENCE_SET:
        raise ValueError("sectors 'sound-tight' are for theorem='reference-set' (Thm 3)")
    if objective == "range" and theorem != Theorem.REFERENCE_SET:
        raise ValueError("objective 'range' needs theorem='reference-set'")
    if not integrator and theorem == Theorem.REFERENCE_SET:
        raise ValueError(
            "Thm 3 (reference-set) needs the integrator; regulation mode supports global and local"
        )


def region_rows(theorem: Theorem, first_rows: FloatArray, network: Any, loop: Any) -> FloatArray | None:
    """The region rows ``h_j`` of ``theorem`` (paper eqs. LMI_RoA, LMI_RoA_2; docs/design.md 3.4, 3.5).

    ``first_rows`` are the first-layer rows of ``N0``, ``[W^0 Hx, 0]`` (``n_1 x n_xt``). Thm 1 has
    none (None); Thm 2 takes them against ``P``; Thm 3 the corrected rows
    ``[W^0 Hx, 0 | W^0 (Hx M + Hr)]`` against ``blkdiag(P, Q)``.

    Raises
    ------
    ValueError
        Thm 3 without the integrator (it needs the steady-state map ``x* = M r``).
    """
    if theorem == Theorem.GLOBAL:
        return None
    if theorem == Theorem.LOCAL:
        return np.array(first_rows, dtype=np.float64, copy=True)
    if not loop.integrator or loop.M is None:
        raise ValueError("Thm 3 (reference-set) needs the integrator (tracking mode)")
    return np.hstack([first_rows, reference_row(network, loop)])


def reference_row(network: Any, loop: Any) -> FloatArray:
    """``G_r = W^0 (Hx M + Hr)`` (``n_1 x n_r``): the first layer's steady state is
    ``v*^1(r) = G_r r + b^0``; the reference block of the corrected Thm 3 region rows."""
    return network.weights[0] @ loop.steady_input_map(network)


def as_vector(value: ArrayLike | None, n: int, name: str) -> FloatArray | None:
    """``value`` as a finite ``(n,)`` float array (a scalar is broadcast); None stays None."""
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have {n} entries, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


@dataclass(frozen=True)
class TheoremSetup:
    """What one theorem fixes before the solves (the fields a certificate records).

    Attributes
    ----------
    theorem : Theorem
    rule : the sector rule recorded in the certificate (``"global"``, ``"sound"``, ``"paper"``
        or ``"sound-tight"``)
    d : first-layer half-widths (None for Thm 1)
    reference : Thm 2 reference (None otherwise)
    r_nom : Thm 3 nominal reference (None otherwise)
    x_star, v_star : the steady state (state, stacked pre-activations) the sectors are about
    G_r : Thm 3 first-layer reference row ``W^0 (Hx M + Hr)`` (None otherwise)
    """

    theorem: Theorem
    rule: str
    d: FloatArray | None = None
    reference: FloatArray | None = None
    r_nom: FloatArray | None = None
    x_star: FloatArray | None = None
    v_star: FloatArray | None = None
    G_r: FloatArray | None = None

    def sectors(self, network: Any, d: FloatArray | None, rho: float = 0.0, rule: str | None = None) -> Any:
        """The sectors of this setup at ``d`` (``rule`` overrides the recorded one, e.g. the box
        rule ``"sound"`` inside the sound-tight search; ``rho``: its reference ball)."""
        from gym_nntrack.certify.sectors import certificate_sectors

        rule = self.rule if rule is None else rule
        return certificate_sectors(network, self.theorem, rule, self.v_star, d, self.G_r, rho)  # type: ignore[arg-type]


def setup(
    theorem: Theorem,
    network: Any,
    loop: Any,
    *,
    d: ArrayLike | None,
    reference: ArrayLike | None,
    r_nom: ArrayLike | None,
    sectors: str,
) -> TheoremSetup:
    """The per-theorem setup of :func:`gym_nntrack.certify` (arguments as there).

    Raises
    ------
    ValueError
        A ``d`` that is not positive, a reference of the wrong size, no regulation equilibrium.
    """
    if theorem == Theorem.GLOBAL:
        return TheoremSetup(theorem, "global")
    n1, n_r = network.layer_sizes[0], loop.n_r
    d_vec = as_vector(DEFAULT_D if d is None else d, n1, "d")
    assert d_vec is not None
    if np.any(d_vec <= 0):
        raise ValueError("d must be positive")
    if theorem == Theorem.LOCAL:
        ref = _reference(loop, reference, n_r, "reference")
        from gym_nntrack.model.loop import NoEquilibriumError

        try:
            ss = loop.steady_state(ref, network)
        except NoEquilibriumError as exc:
            raise ValueError(f"regulation mode: {exc}") from exc
        return TheoremSetup(theorem, "sound", d_vec, reference=ref, x_star=ss.x, v_star=ss.v)
    rnom = _reference(loop, r_nom, n_r, "r_nom")
    ss = loop.steady_state(rnom, network)
    G_r = reference_row(network, loop)
    return TheoremSetup(theorem, sectors, d_vec, r_nom=rnom, x_star=ss.x, v_star=ss.v, G_r=G_r)


def _reference(loop: Any, value: ArrayLike | None, n_r: int, name: str) -> FloatArray:
    ref = loop.reference(as_vector(0.0 if value is None else value, n_r, name))
    if ref.ndim != 1:
        raise ValueError(f"{name} must have shape ({n_r},)")
    return ref
