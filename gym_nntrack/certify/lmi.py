"""The LMIs of Thm 1, 2 and 3 (paper eqs. LMI, LMI_local, LMI_RoA, LMI_local_2, LMI_RoA_2).

Notation of docs/design.md section 3. Stacked neurons ``v = [v^1; ...; v^l]``, ``n`` in total;
``N0`` (n x n_xt) has the rows ``[W^0 Hx, 0]`` for layer 1 and zeros below, ``N_mid`` (n x n)
is block sub-diagonal with ``W^1 ... W^{l-1}``, ``N_l = [0 ... 0, W^l]``. With
``R_V = [[I, 0], [0, N_l]]`` and ``R_phi = [[N0, N_mid], [0, I]]`` the main LMI is::

    R_V' [[At'P At - P, At'P Bt], [Bt'P At, Bt'P Bt]] R_V
      + R_phi' [[-2 diag(alpha beta) Lam, diag(alpha + beta) Lam],
                [diag(alpha + beta) Lam, -2 Lam]] R_phi  < 0.

Region rows (one per first-layer neuron ``j``) against ``P`` (Thm 2) or ``blkdiag(P, Q)``
(Thm 3, with the corrected row ``[W^0 Hx, 0 | W^0 (Hx M + Hr)]``)::

    [[d_j^2, h_j], [h_j', Z]] >= 0.

The LMIs are described once, here: :data:`MAIN_LMI_TERMS` lists the terms of the main LMI in
factored form (each ``scale * sym(L' X R)`` for one decision variable ``X``), which is the
same matrix as above::

    F(P, Lambda) = sym((G - E)' P (G + E)) - 2 sym((Rw - A Rv)' Lambda (Rw - B Rv)),

``A = diag(alpha)``, ``B = diag(beta)``; :class:`RegionLMI` lists the variables of ``Z``.
:class:`MainLMI` binds the terms to one structure's matrices and gives the two forms every
converter starts from: the factors (:meth:`MainLMI.factor`, for the factored data of
:mod:`gym_nntrack.sdp`) and the expansion into congruences ``coef mono(alpha, beta)
(M' X N [+ N' X M])`` (:attr:`MainLMI.expanded`, for the dense numpy check, the cvxpy
expression and Clarabel's svec data). A new term of the LMI is written in
:data:`MAIN_LMI_TERMS` only; the converters are generic over it:

* :func:`assemble_main_lmi` (numpy: :func:`main_lmi`, the verification; cvxpy:
  :class:`gym_nntrack.certify.backends.cvxpy.CvxpyProblem`), with its error bound
  :func:`main_lmi_error_bound`;
* :func:`gym_nntrack.certify.backends.factored_lmi.main_block` (lowrank);
* :meth:`gym_nntrack.certify.backends.structure.StructureSDP._assemble` (Clarabel).

Every backend and the verification share :class:`LMIStructure` (:func:`lmi_structure`, the
constant matrices and the description, built once per network and loop): :func:`main_lmi` /
:func:`region_slack` evaluate the conditions in numpy for given matrices, with floating-point
error bounds (:func:`main_lmi_error_bound`, :func:`region_error_bound`; used by
:meth:`Certificate.verify`, independent of any solver); :func:`farkas_check` checks a dual
certificate of infeasibility; :class:`LMISolution` is what a backend
(:mod:`gym_nntrack.certify.backends`) returns.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.certify.theorems import THEOREMS, Theorem, region_rows
from gym_nntrack.model.loop import TrackingLoop
from gym_nntrack.model.network import Network

__all__ = [
    "Objective",
    "OBJECTIVES",
    "Part",
    "Term",
    "Congruence",
    "MAIN_LMI_TERMS",
    "MainLMI",
    "RegionLMI",
    "LMIStructure",
    "lmi_structure",
    "assemble_main_lmi",
    "main_lmi",
    "main_lmi_of",
    "region_slack",
    "region_error_bound",
    "region_block",
    "LMISolution",
    "farkas_check",
]

FloatArray = NDArray[np.float64]
Objective = Literal["trace", "logdet", "range"]


OBJECTIVES: tuple[str, ...] = ("trace", "logdet", "range")

#: default margin of the main LMI (``<= -eps I``) and of ``P >= p_min I``
DEFAULT_EPS = 1e-6


Sector = Literal["alpha", "beta"]
Monomial = Literal["1", "alpha+beta", "alpha*beta"]


# ----------------------------------------------------------------------------- the description
@dataclass(frozen=True)
class Part:
    """One summand ``coef * diag(sector) * M`` of a factor; ``M`` is the structure's matrix
    ``name`` (``"G"``, ``"E"``, ``"Rv"``, ``"Rw"``), ``sector`` None for no row scaling."""

    name: str
    coef: float
    sector: Sector | None = None


@dataclass(frozen=True)
class Term:
    """One term ``scale * sym(L' X R)`` of the main LMI, ``sym(Y) = (Y + Y') / 2``.

    ``X`` is the decision variable: ``"P"`` (symmetric ``n_xt x n_xt``) or ``"lambda"``
    (``diag(lambda)``, one multiplier per neuron); ``L``, ``R`` are sums of :class:`Part` s.
    """

    variable: Literal["P", "lambda"]
    left: tuple[Part, ...]
    right: tuple[Part, ...]
    scale: float


#: The main LMI of Thm 1/2/3 (paper eqs. LMI, LMI_local; docs/design.md section 3.2), the one
#: place where it is written: ``F(P, Lambda) = sym((G - E)' P (G + E))
#: - 2 sym((Rw - A Rv)' Lambda (Rw - B Rv))``. The first term is ``G' P G - E' P E`` (the
#: cross terms are antisymmetric); the second the S-procedure terms of the sectors,
#: ``-2 lambda_j (w_j - alpha_j v_j)(w_j - beta_j v_j)`` per neuron (docs/design.md section 3.2).
#: The factors avoid cancellation: ``G - E`` for an integrator row of ``At`` close to ``e``,
#: ``Rw - A Rv`` for nearly linear neurons (``alpha ~ beta``).
MAIN_LMI_TERMS: tuple[Term, ...] = (
    Term("P", (Part("G", 1.0), Part("E", -1.0)), (Part("G", 1.0), Part("E", 1.0)), 1.0),
    Term(
        "lambda",
        (Part("Rv", -1.0, "alpha"), Part("Rw", 1.0)),
        (Part("Rv", -1.0, "beta"), Part("Rw", 1.0)),
        -2.0,
    ),
)


@dataclass(frozen=True)
class Congruence:
    """``coef * mono(alpha, beta) * (M' X N)`` if ``left == right``, else
    ``coef * mono * (M' X N + N' X M)``; for ``"lambda"``, ``X = diag(lambda)`` and ``mono``
    scales each multiplier (``"1"``, ``alpha_j + beta_j`` or ``alpha_j beta_j``)."""

    variable: Literal["P", "lambda"]
    left: str
    right: str
    monomial: Monomial
    coef: float


@dataclass(frozen=True)
class MainLMI:
    """:data:`MAIN_LMI_TERMS` bound to one structure's matrices.

    Attributes
    ----------
    matrices : mapping
        ``"G"``, ``"E"``, ``"Rv"``, ``"Rw"`` (:class:`LMIStructure`).
    terms : tuple of Term
    size : int
        Side of the LMI, ``n_xt + n``.
    """

    matrices: Mapping[str, FloatArray] = field(compare=False)
    terms: tuple[Term, ...] = MAIN_LMI_TERMS

    @property
    def size(self) -> int:
        """Side of the main LMI (``n_xt + n``)."""
        return int(self.matrices["G"].shape[1])

    def factor(self, parts: tuple[Part, ...], alpha: Any = None, beta: Any = None) -> FloatArray:
        """The rows of ``sum coef diag(sector) M`` for given sectors (one factor of a term)."""
        sectors = {"alpha": alpha, "beta": beta}
        out: FloatArray | None = None
        for part in parts:
            M = self.matrices[part.name]
            if part.sector is not None:
                M = np.asarray(sectors[part.sector], dtype=np.float64)[:, None] * M
            M = M if part.coef == 1.0 else part.coef * M
            out = M if out is None else out + M
        assert out is not None
        return out

    @cached_property
    def abs_matrices(self) -> dict[str, FloatArray]:
        """``|M|`` of every matrix (:func:`main_lmi_error_bound`)."""
        return {k: np.abs(v) for k, v in self.matrices.items()}

    @cached_property
    def expanded(self) -> tuple[Congruence, ...]:
        """The terms expanded into :class:`Congruence` s, in order of first appearance.

        ``sym(L' X R) = sum_{i,k} c_i c_k sym(M_i' S_i X S_k N_k)``; the ordered pairs
        ``(M, N)`` and ``(N, M)`` merge (``sym(M' X N) = sym(N' X M)``), sector monomials
        multiply, and vanishing pairs are dropped (``G, E`` of the first term). The multiplier
        terms must be symmetric in ``alpha, beta`` (the parametric forms are linear in
        ``alpha + beta`` and ``alpha beta``); ValueError otherwise.
        """
        acc: dict[tuple[str, str, str], dict[tuple[str, ...], float]] = {}
        for t in self.terms:
            for lp in t.left:
                for rp in t.right:
                    key = (t.variable, lp.name, rp.name)
                    if key not in acc and (t.variable, rp.name, lp.name) in acc:
                        key = (t.variable, rp.name, lp.name)
                    mono = tuple(sorted(s for s in (lp.sector, rp.sector) if s is not None))
                    half = 1.0 if lp.name == rp.name else 0.5
                    monos = acc.setdefault(key, {})
                    monos[mono] = monos.get(mono, 0.0) + half * t.scale * lp.coef * rp.coef
        return tuple(c for (var, m, n), monos in acc.items() for c in _congruences(var, m, n, monos))


def _congruences(
    variable: str, left: str, right: str, monos: dict[tuple[str, ...], float]
) -> list[Congruence]:
    """The nonzero :class:`Congruence` s of one merged pair (see :attr:`MainLMI.expanded`)."""
    c_a, c_b = monos.pop(("alpha",), 0.0), monos.pop(("beta",), 0.0)
    if c_a != c_b:
        raise ValueError(f"the {variable} term {left}, {right} is not symmetric in alpha, beta")
    names: dict[tuple[str, ...], Monomial] = {(): "1", ("alpha", "beta"): "alpha*beta"}
    out = [Congruence(variable, left, right, "alpha+beta", c_a)] if c_a != 0.0 else []  # type: ignore[arg-type]
    for mono, coef in monos.items():
        if mono not in names or (variable == "P" and mono):
            raise ValueError(f"unsupported sector monomial {mono} in the {variable} term {left}, {right}")
        if coef != 0.0:
            out.append(Congruence(variable, left, right, names[mono], coef))  # type: ignore[arg-type]
    return out


@dataclass(frozen=True)
class RegionLMI:
    """The region blocks ``[[d_j^2, h_j], [h_j', Z]] >= 0`` (paper eqs. LMI_RoA, LMI_RoA_2),
    one per row ``h_j`` of ``H``, with ``Z = blkdiag`` of ``variables`` (``(("P", n_xt),)``
    for Thm 2, ``(("P", n_xt), ("Q", n_r))`` for Thm 3; docs/design.md sections 3.4, 3.5)."""

    H: FloatArray
    variables: tuple[tuple[str, int], ...]

    @property
    def size(self) -> int:
        """Side of one block (``1 + n_z``)."""
        return 1 + int(self.H.shape[1])

    def offsets(self) -> dict[str, int]:
        """The row/column where each variable starts in a block (after the ``d_j^2`` entry)."""
        out, k = {}, 1
        for name, m in self.variables:
            out[name] = k
            k += m
        return out

    def z_matrix(self, values: Mapping[str, Any], bmat: Callable[[list[list[Any]]], Any] = np.block) -> Any:
        """``Z = blkdiag(values[name] ...)``; ``bmat`` assembles blocks (numpy or cvxpy)."""
        names = [name for name, _ in self.variables]
        sizes = dict(self.variables)
        if len(names) == 1:
            return values[names[0]]
        return bmat(
            [[values[a] if a == b else np.zeros((sizes[a], sizes[b])) for b in names] for a in names]
        )


def region_lmi(H: FloatArray | None, n_xt: int) -> RegionLMI | None:
    """:class:`RegionLMI` of rows ``H`` (``n_xt`` columns against ``P``, the rest against ``Q``)."""
    if H is None:
        return None
    n_q = int(H.shape[1]) - n_xt
    return RegionLMI(H, (("P", n_xt),) + ((("Q", n_q),) if n_q > 0 else ()))


@dataclass(frozen=True)
class LMIStructure:
    """The constant matrices of the LMIs for one network and loop.

    Attributes
    ----------
    theorem : str
    G : (n_xt, n_xt + n) array
        ``[At, Bt N_l]`` -- the closed-loop increment ``xt+ - xt*+ = G [xt - xt*; w - w*]``.
    E : (n_xt, n_xt + n) array
        ``[I, 0]``.
    Rv, Rw : (n, n_xt + n) arrays
        The two block rows of ``R_phi``: ``v - v* = Rv z``, ``w - w* = Rw z``.
    H : (n_1, n_z) array or None
        Region rows (``n_z = n_xt`` for Thm 2, ``n_xt + n_r`` for Thm 3), None for Thm 1.
    n_xt, n_r, n, n1 : int
    terms : tuple of Term
        The main LMI's terms (:data:`MAIN_LMI_TERMS`; another tuple poses another LMI on the
        same matrices, e.g. in the tests of the converters).
    """

    theorem: str
    G: FloatArray
    E: FloatArray
    Rv: FloatArray
    Rw: FloatArray
    H: FloatArray | None
    n_xt: int
    n_r: int
    n: int
    n1: int
    terms: tuple[Term, ...] = MAIN_LMI_TERMS

    @property
    def size(self) -> int:
        """Side of the main LMI (``n_xt + n``)."""
        return self.n_xt + self.n

    @cached_property
    def main(self) -> MainLMI:
        """The main LMI (:data:`MAIN_LMI_TERMS`) on this structure's matrices."""
        return MainLMI({"G": self.G, "E": self.E, "Rv": self.Rv, "Rw": self.Rw}, self.terms)

    @cached_property
    def region(self) -> RegionLMI | None:
        """The region blocks (:class:`RegionLMI`), None for Thm 1."""
        return region_lmi(self.H, self.n_xt)


def lmi_structure(network: Network, loop: TrackingLoop, theorem: str) -> LMIStructure:
    """Assemble ``R_V``, ``R_phi``, ``N0`` (paper eq. basis_transformations) and the region rows
    of the theorem (:func:`gym_nntrack.certify.theorems.region_rows`).

    Raises
    ------
    ValueError
        Unknown theorem, a network without hidden layers or input maps, sizes that do not fit
        the loop, or Thm 3 without integrator (it needs the steady-state map ``x* = M r``).
    """
    if theorem not in THEOREMS:
        raise ValueError(f"unknown theorem {theorem!r}; use one of {', '.join(THEOREMS)}")
    if not network.has_input_maps:
        raise ValueError("the network needs input maps Hx, Hr")
    if network.n_hidden_layers < 1:
        raise ValueError("the network has no hidden layer: there is nothing to certify with sectors")
    n_x, n_r, n_xt = loop.n_x, loop.n_r, loop.n_xt
    assert network.Hx is not None and network.Hr is not None
    if network.Hx.shape[1] != n_x or network.Hr.shape[1] != n_r:
        raise ValueError(
            f"input maps Hx {network.Hx.shape}, Hr {network.Hr.shape} do not fit the plant "
            f"(n_x = {n_x}, n_r = {n_r})"
        )
    if network.n_out != loop.plant.n_u:
        raise ValueError(f"the network has {network.n_out} outputs, the plant {loop.plant.n_u} inputs")
    sizes = network.layer_sizes
    n, n1 = int(sum(sizes)), sizes[0]
    offs = np.concatenate([[0], np.cumsum(sizes)])
    W0Hx = network.weights[0] @ network.Hx
    N0 = np.zeros((n, n_xt))
    N0[:n1, :n_x] = W0Hx
    Nmid = np.zeros((n, n))
    for i in range(1, network.n_hidden_layers):
        Nmid[offs[i] : offs[i + 1], offs[i - 1] : offs[i]] = network.weights[i]
    Nl = np.zeros((network.n_out, n))
    Nl[:, offs[-2] : offs[-1]] = network.weights[-1]
    G = np.hstack([loop.At, loop.Bt @ Nl])
    E = np.hstack([np.eye(n_xt), np.zeros((n_xt, n))])
    Rv = np.hstack([N0, Nmid])
    Rw = np.hstack([np.zeros((n, n_xt)), np.eye(n)])
    H = region_rows(Theorem.parse(theorem), N0[:n1], network, loop)
    for arr in (G, E, Rv, Rw) + ((H,) if H is not None else ()):
        arr.setflags(write=False)
    return LMIStructure(theorem, G, E, Rv, Rw, H, n_xt, n_r, n, n1)


# ----------------------------------------------------------------------------- numeric assembly
#: ``mono(alpha, beta)`` per neuron, from ``alpha`` and ``beta``
MONOMIALS: dict[str, Callable[[Any, Any], Any]] = {
    "alpha+beta": lambda a, b: a + b,
    "alpha*beta": lambda a, b: a * b,
}


def add_scaled(acc: Any, coef: float, x: Any) -> Any:
    """``acc + coef x``, ``coef x`` when ``acc`` is None (numpy arrays or cvxpy expressions;
    ``coef = +-1`` without a product, so that ``a - b`` stays one rounding)."""
    if coef == 1.0:
        return x if acc is None else acc + x
    if coef == -1.0:
        return -x if acc is None else acc - x
    return coef * x if acc is None else acc + coef * x


def assemble_main_lmi(
    lmi: MainLMI,
    P: Any,
    multiplier: Callable[[Congruence], Any],
    scale_rows: Callable[[Any, FloatArray], Any],
) -> Any:
    """The main LMI ``F(P, Lambda)`` (paper eq. LMI / LMI_local) from :attr:`MainLMI.expanded`.

    The sum of the congruences ``coef mono (M' X N [+ N' X M])``, symmetrised (for the
    description of today, ``G' P G - E' P E + Rv' diag(c_vv) Rv + Rv' diag(c_vw) Rw
    + Rw' diag(c_vw) Rv + Rw' diag(c_ww) Rw`` with ``c_vv = -2 alpha beta Lam``,
    ``c_vw = (alpha + beta) Lam``, ``c_ww = -2 Lam``; docs/design.md section 3.2).
    ``multiplier(t)`` is the vector ``t.coef * mono * lambda`` of a multiplier congruence and
    ``scale_rows(c, R)`` is ``diag(c) R``: numpy arrays give the matrix (:func:`main_lmi`, the
    verification), cvxpy expressions give the constraint's expression
    (:class:`gym_nntrack.certify.backends.cvxpy.CvxpyProblem`).
    """
    F: Any = None
    for t in lmi.expanded:
        M, N = lmi.matrices[t.left], lmi.matrices[t.right]
        X = M.T @ P @ N if t.variable == "P" else M.T @ scale_rows(multiplier(t), N)
        if t.left != t.right:
            X = X + X.T
        F = add_scaled(F, t.coef if t.variable == "P" else 1.0, X)
    return 0.5 * (F + F.T)


def _scale_rows(c: FloatArray, R: FloatArray) -> FloatArray:
    return c[:, None] * R


def _numpy_multiplier(lam: FloatArray, a: FloatArray, b: FloatArray) -> Callable[[Congruence], FloatArray]:
    def coeff(t: Congruence) -> FloatArray:
        mono = t.coef if t.monomial == "1" else t.coef * MONOMIALS[t.monomial](a, b)
        return mono * lam

    return coeff


def main_lmi(s: LMIStructure, P: ArrayLike, lam: ArrayLike, alpha: ArrayLike, beta: ArrayLike) -> FloatArray:
    """The main LMI matrix (paper eq. LMI / LMI_local) for given ``P``, ``Lambda``, sectors.

    Returns the symmetric ``(n_xt + n)`` square matrix that must be negative definite
    (:func:`assemble_main_lmi` in numpy; its rounding is bounded by :func:`main_lmi_error_bound`).
    """
    P = np.asarray(P, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    return main_lmi_of(s.main, P, lam, a, b)


def main_lmi_of(lmi: MainLMI, P: Any, lam: Any, alpha: Any, beta: Any) -> Any:
    """:func:`main_lmi` for matrices of any array type with ``@``, ``.T`` and broadcasting.

    ``lmi.matrices`` holds ``"G"``, ``"E"``, ``"Rv"``, ``"Rw"`` (:class:`LMIStructure`); with
    torch tensors built from the weights the result is differentiable in them (the
    certificate-aware loss of ``agents.certified.loss``), from the same description
    (:data:`MAIN_LMI_TERMS`) as the verification's.
    """
    return assemble_main_lmi(lmi, P, _numpy_multiplier(lam, alpha, beta), _scale_rows)


def main_lmi_error_bound(
    s: LMIStructure, P: ArrayLike, lam: ArrayLike, alpha: ArrayLike, beta: ArrayLike
) -> float:
    """A bound on the floating-point error (spectral norm) of :func:`main_lmi`'s result.

    Each congruence ``coef mono (M' X N)`` is two matrix products of inner dimension at most
    ``n_xt + n`` (``diag(c) N`` and the coefficient ``c`` a few roundings more), so its computed
    value errs entrywise by at most ``gamma_k |coef| |M|' |X| |N|`` (Higham, Thm 3.5), with ``X``
    the matrix ``P`` or ``diag(|mono lambda|)``; summing the ``T`` congruences (and their
    transposes) and symmetrising adds ``gamma_{2T+1}`` of the sum of magnitudes. The total,
    ``gamma_{2 (n_xt + n) + 2T + 8}``, is below ``8 (n_xt + n + 4) eps`` while ``T <= 6 (n_xt + n)
    + 12``; the spectral norm of the error is below the Frobenius norm of its entrywise bound.
    Today's five congruences use at most ``gamma_{max(2 n_xt + 2, n + 5) + T + 1}``; the rest of
    the constant covers ``eigvalsh``'s own error, which the check adds no term for. The budget
    and the inputs taken as exact (dyadic coefficients, ``G`` and ``Rv``) are in docs/design.md
    section 3.8.
    """
    P = np.abs(np.asarray(P, dtype=np.float64))
    lam = np.abs(np.asarray(lam, dtype=np.float64))
    a = np.asarray(alpha, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    mats = s.main.abs_matrices
    # sum_t k_t |M|' |X_t| |N| (k_t = 2 for a pair M != N), one product per left matrix M;
    # the magnitude is its symmetric part (M' X N + N' X M has the magnitude sym(2 |M|'|X||N|))
    right: dict[str, Any] = {}
    terms = s.main.expanded
    for t in terms:
        k = abs(t.coef) * (1.0 if t.left == t.right else 2.0)
        if t.variable == "P":
            Y = k * (P @ mats[t.right])
        else:
            mono = 1.0 if t.monomial == "1" else np.abs(MONOMIALS[t.monomial](a, b))
            Y = (k * mono * lam)[:, None] * mats[t.right]
        right[t.left] = Y if t.left not in right else right[t.left] + Y
    mag = sum(mats[name].T @ Y for name, Y in right.items())
    mag = 0.5 * (mag + mag.T)
    if len(terms) > 6 * s.size + 12:
        raise ValueError("too many congruences for the error bound's constant")
    eps = float(np.finfo(np.float64).eps)
    return 8.0 * (s.size + 4) * eps * float(np.linalg.norm(mag))


def region_block(s: LMIStructure, P: ArrayLike, Q: ArrayLike | None, d: ArrayLike, j: int) -> FloatArray:
    """The region block ``[[d_j^2, h_j], [h_j', Z]]`` of neuron ``j`` (eq. LMI_RoA / LMI_RoA_2)."""
    if s.region is None:
        raise ValueError("Thm 1 has no region blocks")
    Z = _region_matrix(s, P, Q)
    dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
    h = s.region.H[j]
    return np.block([[np.array([[dd[j] ** 2]]), h[None, :]], [h[:, None], Z]])


def _region_matrix(s: LMIStructure, P: ArrayLike, Q: ArrayLike | None) -> FloatArray:
    """``Z`` of the region blocks (:meth:`RegionLMI.z_matrix`) for given ``P`` (and ``Q``)."""
    assert s.region is not None
    values = {"P": np.asarray(P, dtype=np.float64)}
    if "Q" in dict(s.region.variables):
        if Q is None:
            raise ValueError("Thm 3 needs Q")
        values["Q"] = np.asarray(Q, dtype=np.float64)
    return s.region.z_matrix(values)


def region_slack(s: LMIStructure, P: ArrayLike, Q: ArrayLike | None, d: ArrayLike) -> FloatArray:
    """``h_j Z^{-1} h_j' / d_j^2`` per first-layer neuron (the region LMI holds iff ``<= 1``).

    For ``Z > 0`` the block ``[[d_j^2, h_j], [h_j', Z]]`` is PSD exactly when this ratio is at
    most one (Schur complement; paper eq. Schur). Raises ``numpy.linalg.LinAlgError`` when
    ``Z`` is not positive definite.
    """
    if s.region is None:
        raise ValueError("Thm 1 has no region blocks")
    Z = _region_matrix(s, P, Q)
    L = np.linalg.cholesky(0.5 * (Z + Z.T))
    y = np.linalg.solve(L, s.region.H.T)
    dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
    return np.sum(y * y, axis=0) / dd**2


def region_error_bound(s: LMIStructure, P: ArrayLike, Q: ArrayLike | None) -> float:
    """A relative bound on the floating-point error of :func:`region_slack`.

    With ``Z = blkdiag(P, Q)`` of size ``m``, unit roundoff ``u`` and ``gamma_k = k u / (1 - k u)``,
    the computed Cholesky factor satisfies ``L L' = Z + dZ`` with
    ``||dZ|| <= m gamma_{m+1} ||Z||`` and the triangular solve ``(L + dL) y = h'`` with
    ``|dL| <= gamma_m |L|`` (Higham, *Accuracy and Stability of Numerical Algorithms*, Thms 10.3
    and 8.5), so ``|y|^2 = h (Z + E)^-1 h'`` with ``||E|| <= e = (m gamma_{m+1} + 2 sqrt(m)
    gamma_m + m gamma_m^2) ||Z||`` (doubled below). From ``Z >= (Z + E)(1 - e / lambda_min(Z + E))`` the exact
    ratio is at most the computed one times ``(1 + 2 m u) / (1 - delta)``, ``delta = e /
    (lambda_min(Z) - e)`` (the ``2 m u`` covers the sum of squares and the division by
    ``d^2``). Returns ``(1 + 2 m u) / (1 - delta) - 1``, or ``inf`` when ``delta >= 1``; the
    eigenvalue estimate is itself lowered by ``m u ||Z||``.
    """
    Z = _region_matrix(s, P, Q)
    m = Z.shape[0]
    u = float(np.finfo(np.float64).eps) / 2
    gamma = lambda k: k * u / (1 - k * u)  # noqa: E731
    ev = np.linalg.eigvalsh(0.5 * (Z + Z.T))
    z_norm = float(np.max(np.abs(ev)))
    # doubled: ||L||^2 = ||Z + dZ|| exceeds ||Z|| by at most ||dZ||, and for head-room
    e = 2.0 * (m * gamma(m + 1) + 2 * np.sqrt(m) * gamma(m) + m * gamma(m) ** 2) * z_norm
    lam_min = float(ev[0]) - m * u * z_norm
    if not lam_min > e:
        return float("inf")
    delta = e / (lam_min - e)
    return (1 + 2 * m * u) / (1 - delta) - 1 if delta < 1 else float("inf")


# ----------------------------------------------------------------------------- solver results
@dataclass
class LMISolution:
    """What a solve returned (not yet a certificate: see :meth:`Certificate.verify`).

    ``dual_ray``: after an ``"infeasible"`` status, the solver's dual iterate when it kept one
    (the ``"lowrank"`` backend: per block of its problem, and the sign duals), the start of the
    search for a verified dual certificate (:func:`gym_nntrack.certify.verify.farkas_evidence`);
    only a candidate, never evidence by itself.
    """

    status: str
    P: FloatArray | None
    Q: FloatArray | None
    lam: FloatArray | None
    value: float
    solver: dict[str, Any] = field(default_factory=dict)
    dual_ray: Any = None


# ----------------------------------------------------------------------------- infeasibility
def _gamma(k: int) -> float:
    """``gamma_k = k u / (1 - k u)`` (Higham's bound for ``k`` floating-point operations)."""
    u = float(np.finfo(np.float64).eps) / 2
    return k * u / (1 - k * u)


def _eig_error(M: FloatArray) -> float:
    """Bound on the error of ``eigvalsh``'s eigenvalues of ``M`` (backward stable: a small
    multiple of ``m u ||M||``; taken 4x)."""
    m = M.shape[-1]
    return 4.0 * m * float(np.finfo(np.float64).eps) * float(np.linalg.norm(M))


def _adjoint_P(lmi: MainLMI, X: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``C_P`` with ``<-F(P, 0), X> = <P, C_P>``, and its magnitude ``sum |M| |X| |N|'``.

    The adjoint of the ``P`` congruences of :attr:`MainLMI.expanded`:
    ``C_P = -sum coef (M X N' [+ N X M'])`` (``E X E' - G X G'`` for :data:`MAIN_LMI_TERMS`).
    """
    C: FloatArray | None = None
    mag: FloatArray | None = None
    Xa = np.abs(X)
    for t in lmi.expanded:
        if t.variable != "P":
            continue
        M, N = lmi.matrices[t.left], lmi.matrices[t.right]
        Y = M @ X @ N.T
        Ya = abs(t.coef) * (np.abs(M) @ Xa @ np.abs(N).T)
        if t.left != t.right:
            Y, Ya = Y + Y.T, Ya + Ya.T
        C = add_scaled(C, -t.coef, Y)
        mag = Ya if mag is None else mag + Ya
    assert C is not None and mag is not None
    return C, mag


def _adjoint_lambda(
    lmi: MainLMI, X: FloatArray, a: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``c_lam`` with ``<-F(0, Lambda), X> = c_lam' lambda``, and its magnitude.

    The adjoint of the multiplier congruences: ``c_lam_j = -sum coef (1 or 2) mono_j
    (M X N')_jj`` (``2 a b (Rv X Rv')_jj - 2 (a + b) (Rv X Rw')_jj + 2 (Rw X Rw')_jj`` for
    :data:`MAIN_LMI_TERMS`); the magnitude takes ``|coef mono|`` and ``|M| |X| |N|'``.
    """
    c_lam: FloatArray | None = None
    mag: FloatArray | None = None
    Xa = np.abs(X)
    for t in lmi.expanded:
        if t.variable != "lambda":
            continue
        M, N = lmi.matrices[t.left], lmi.matrices[t.right]
        k = -t.coef * (1.0 if t.left == t.right else 2.0)
        mono = MONOMIALS[t.monomial](a, b) if t.monomial != "1" else None
        kk = k if mono is None else k * mono
        term = kk * np.sum((M @ X) * N, axis=1)
        tmag = np.abs(kk) * np.sum((np.abs(M) @ Xa) * np.abs(N), axis=1)
        c_lam = term if c_lam is None else c_lam + term
        mag = tmag if mag is None else mag + tmag
    assert c_lam is not None and mag is not None
    return c_lam, mag


def farkas_check(
    s: LMIStructure,
    alpha: ArrayLike,
    beta: ArrayLike,
    d: ArrayLike | None,
    eps: float,
    p_min: float,
    X: ArrayLike,
    T: ArrayLike | None,
) -> dict[str, float]:
    """Check a dual (Farkas) certificate that the LMIs of ``s`` have no solution.

    The claim: no ``P >= p_min I``, ``Lambda >= 0`` (and, Thm 3, no ``Q``) with
    ``-M(P, Lambda) - eps I >= 0`` (:func:`main_lmi`) and every region block
    ``[[d_j^2, h_j], [h_j', Z]] >= 0``. Evidence: ``X >= 0`` (size of the main LMI) and, for the
    local theorems, ``T_j >= 0`` of size ``1 + n_xt`` (the ``[1, P]`` principal part of the region
    blocks; ``Q`` only loosens a region block, so it takes no part). For a solution, the sum
    ``<-M - eps I, X> + sum_j <[[d_j^2, h_j], [h_j', P]], T_j>`` is non-negative; it equals
    ``<P, C_P> + c_lam' Lambda + k`` with (the adjoint of :attr:`MainLMI.expanded`,
    :func:`_adjoint_P`, :func:`_adjoint_lambda`; for :data:`MAIN_LMI_TERMS`)::

        C_P = E X E' - G X G' + sum_j T_j[P, P],
        c_lam_i = 2 a_i b_i (Rv X Rv')_ii - 2 (a_i + b_i) (Rv X Rw')_ii + 2 (Rw X Rw')_ii,
        k = -eps tr X + sum_j (d_j^2 T_j[0, 0] + 2 h_j T_j[P, 0]).

    If ``C_P <= 0`` then ``<P, C_P> <= p_min tr C_P`` for ``P >= p_min I``; with ``c_lam <= 0``
    the sum is at most ``k + p_min tr C_P``, so ``k + p_min tr C_P < 0`` contradicts the
    solution: the LMIs are infeasible (a theorem of alternatives, e.g. Boyd & Vandenberghe,
    *Convex Optimization*, section 5.9.4). Every inequality is checked with a floating-point
    error bound (``gamma_k`` sums of absolute values, eigenvalue backward error).

    Returns
    -------
    dict
        ``farkas_value`` (the bound ``k + p_min tr C_P`` plus its error bound, < 0),
        ``farkas_C_P_max_eig``, ``farkas_lambda_max``, ``farkas_X_min_eig``.

    Raises
    ------
    ValueError
        Naming the condition that fails.
    """
    N = s.n_xt + s.n
    X = np.asarray(X, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    if X.shape != (N, N) or not np.all(np.isfinite(X)) or not np.array_equal(X, X.T):
        raise ValueError(f"the dual main block must be a finite symmetric {N}x{N} matrix")
    if a.shape != (s.n,) or b.shape != (s.n,):
        raise ValueError(f"sectors must have {s.n} entries")
    if not (eps > 0 and p_min > 0):
        raise ValueError("eps and p_min must be positive")
    margins: dict[str, float] = {}
    x_min = float(np.linalg.eigvalsh(X)[0])
    margins["farkas_X_min_eig"] = x_min
    if not x_min - _eig_error(X) >= 0:
        raise ValueError(
            f"the dual main block is not positive semidefinite (smallest eigenvalue {x_min:.3g})"
        )
    C, mag = _adjoint_P(s.main, X)
    Xa = np.abs(X)
    kappa = -eps * float(np.trace(X))
    kmag = eps * float(np.trace(Xa))
    n_ops = N + 4
    if s.H is not None:
        if T is None or d is None:
            raise ValueError("the local theorems need the region duals T and d")
        T = np.asarray(T, dtype=np.float64)
        m = 1 + s.n_xt
        if (
            T.shape != (s.n1, m, m)
            or not np.all(np.isfinite(T))
            or not np.array_equal(T, T.transpose(0, 2, 1))
        ):
            raise ValueError(f"the region duals must be {s.n1} finite symmetric {m}x{m} matrices")
        t_min = np.linalg.eigvalsh(T)[:, 0]
        t_err = np.array([_eig_error(t) for t in T])
        margins["farkas_T_min_eig"] = float(t_min.min())
        if not np.all(t_min - t_err >= 0):
            raise ValueError("a region dual is not positive semidefinite")
        dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
        hP = s.H[:, : s.n_xt]
        C = C + T[:, 1:, 1:].sum(axis=0)
        mag = mag + np.abs(T[:, 1:, 1:]).sum(axis=0)
        terms = dd**2 * T[:, 0, 0] + 2.0 * np.sum(hP * T[:, 1:, 0], axis=1)
        kappa += float(np.sum(terms))
        kmag += float(np.sum(dd**2 * np.abs(T[:, 0, 0]) + 2.0 * np.sum(np.abs(hP * T[:, 1:, 0]), axis=1)))
        n_ops += s.n1 + s.n_xt
    C = 0.5 * (C + C.T)
    e_C = 2.0 * _gamma(n_ops) * float(np.linalg.norm(mag)) + _eig_error(C)
    c_max = float(np.linalg.eigvalsh(C)[-1])
    margins["farkas_C_P_max_eig"] = c_max
    if not c_max + e_C <= 0:
        raise ValueError(
            f"the dual does not bound P: C_P has eigenvalue {c_max:.3g} "
            f"(float error bound {e_C:.2g}), not <= 0"
        )
    c_lam, e_lam = _adjoint_lambda(s.main, X, a, b)
    e_lam = 4.0 * _gamma(N + 4) * e_lam
    margins["farkas_lambda_max"] = float(np.max(c_lam + e_lam, initial=-np.inf))
    if not np.all(c_lam + e_lam <= 0):
        i = int(np.argmax(c_lam + e_lam))
        raise ValueError(
            f"the dual does not bound multiplier {i}: coefficient {c_lam[i]:.3g} > 0 within rounding"
        )
    tr_C = float(np.trace(C))
    value = kappa + p_min * tr_C
    err = 2.0 * _gamma(n_ops + s.n1 + N) * (kmag + p_min * abs(tr_C)) + p_min * s.n_xt * e_C
    margins["farkas_value"] = value + err
    if not value + err < 0:
        raise ValueError(
            f"the dual does not separate: k + p_min tr C_P = {value:.3g} "
            f"(float error bound {err:.2g}), not < 0"
        )
    return margins
