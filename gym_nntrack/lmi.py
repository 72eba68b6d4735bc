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

Two assemblers share :class:`LMIStructure`: :func:`main_lmi` / :func:`region_slack` evaluate the
conditions in numpy for given matrices (used by :meth:`Certificate.verify`, independent of any
solver), and :class:`LMIProblem` is the cvxpy problem, compiled once per network and loop with
the sectors, ``d^2``, the margin and the objective weights as :class:`cvxpy.Parameter` s, so a
search over ``d`` re-solves it without rebuilding (DPP).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.bounds import Sectors
from gym_nntrack.model.loop import TrackingLoop
from gym_nntrack.model.network import Network

__all__ = [
    "Theorem",
    "Objective",
    "THEOREMS",
    "OBJECTIVES",
    "LMIStructure",
    "lmi_structure",
    "main_lmi",
    "region_slack",
    "region_error_bound",
    "region_block",
    "LMIProblem",
    "LMISolution",
    "farkas_check",
]

FloatArray = NDArray[np.float64]
Objective = Literal["trace", "logdet", "range"]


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
OBJECTIVES: tuple[str, ...] = ("trace", "logdet", "range")

#: default margin of the main LMI (``<= -eps I``) and of ``P >= p_min I``
DEFAULT_EPS = 1e-6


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

    @property
    def size(self) -> int:
        """Side of the main LMI (``n_xt + n``)."""
        return self.n_xt + self.n


def lmi_structure(network: Network, loop: TrackingLoop, theorem: str) -> LMIStructure:
    """Assemble ``R_V``, ``R_phi``, ``N0`` and the region rows (paper eq. basis_transformations).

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
    H: FloatArray | None = None
    if theorem == "local":
        H = N0[:n1].copy()
    elif theorem == "reference-set":
        if not loop.integrator or loop.M is None:
            raise ValueError("Thm 3 (reference-set) needs the integrator (tracking mode)")
        Hr_row = network.weights[0] @ loop.steady_input_map(network)
        H = np.hstack([N0[:n1], Hr_row])
    for arr in (G, E, Rv, Rw) + ((H,) if H is not None else ()):
        arr.setflags(write=False)
    return LMIStructure(theorem, G, E, Rv, Rw, H, n_xt, n_r, n, n1)


# ----------------------------------------------------------------------------- numeric assembly
def main_lmi(s: LMIStructure, P: ArrayLike, lam: ArrayLike, alpha: ArrayLike, beta: ArrayLike) -> FloatArray:
    """The main LMI matrix (paper eq. LMI / LMI_local) for given ``P``, ``Lambda``, sectors.

    Returns the symmetric ``(n_xt + n)`` square matrix that must be negative definite.
    """
    P = np.asarray(P, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    F = s.G.T @ P @ s.G - s.E.T @ P @ s.E
    F += s.Rv.T @ ((-2.0 * a * b * lam)[:, None] * s.Rv)
    cross = s.Rv.T @ (((a + b) * lam)[:, None] * s.Rw)
    F += cross + cross.T
    F += s.Rw.T @ ((-2.0 * lam)[:, None] * s.Rw)
    return 0.5 * (F + F.T)


def main_lmi_error_bound(
    s: LMIStructure, P: ArrayLike, lam: ArrayLike, alpha: ArrayLike, beta: ArrayLike
) -> float:
    """A bound on the floating-point error (spectral norm) of :func:`main_lmi`'s result."""
    P = np.abs(np.asarray(P, dtype=np.float64))
    lam = np.abs(np.asarray(lam, dtype=np.float64))
    a = np.abs(np.asarray(alpha, dtype=np.float64))
    b = np.abs(np.asarray(beta, dtype=np.float64))
    G, Rv = np.abs(s.G), np.abs(s.Rv)
    mag = (
        G.T @ P @ G
        + P.sum()
        + Rv.T @ ((2 * a * b * lam)[:, None] * Rv)
        + 2 * Rv.sum() * np.max((a + b) * lam, initial=0.0)
    )
    mag_norm = float(np.linalg.norm(mag)) + 2.0 * float(np.max(lam, initial=0.0))
    eps = float(np.finfo(np.float64).eps)
    return 8.0 * (s.size + 4) * eps * mag_norm


def region_block(s: LMIStructure, P: ArrayLike, Q: ArrayLike | None, d: ArrayLike, j: int) -> FloatArray:
    """The region block ``[[d_j^2, h_j], [h_j', Z]]`` of neuron ``j`` (eq. LMI_RoA / LMI_RoA_2)."""
    if s.H is None:
        raise ValueError("Thm 1 has no region blocks")
    Z = _region_matrix(s, P, Q)
    dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
    h = s.H[j]
    return np.block([[np.array([[dd[j] ** 2]]), h[None, :]], [h[:, None], Z]])


def _region_matrix(s: LMIStructure, P: ArrayLike, Q: ArrayLike | None) -> FloatArray:
    P = np.asarray(P, dtype=np.float64)
    if s.theorem != "reference-set":
        return P
    if Q is None:
        raise ValueError("Thm 3 needs Q")
    Q = np.asarray(Q, dtype=np.float64)
    return np.block([[P, np.zeros((s.n_xt, s.n_r))], [np.zeros((s.n_r, s.n_xt)), Q]])


def region_slack(s: LMIStructure, P: ArrayLike, Q: ArrayLike | None, d: ArrayLike) -> FloatArray:
    """``h_j Z^{-1} h_j' / d_j^2`` per first-layer neuron (the region LMI holds iff ``<= 1``).

    For ``Z > 0`` the block ``[[d_j^2, h_j], [h_j', Z]]`` is PSD exactly when this ratio is at
    most one (Schur complement; paper eq. Schur). Raises ``numpy.linalg.LinAlgError`` when
    ``Z`` is not positive definite.
    """
    if s.H is None:
        raise ValueError("Thm 1 has no region blocks")
    Z = _region_matrix(s, P, Q)
    L = np.linalg.cholesky(0.5 * (Z + Z.T))
    y = np.linalg.solve(L, s.H.T)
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


# ----------------------------------------------------------------------------- cvxpy problem
@dataclass
class LMISolution:
    """What a solve returned (not yet a certificate: see :meth:`Certificate.verify`)."""

    status: str
    P: FloatArray | None
    Q: FloatArray | None
    lam: FloatArray | None
    value: float
    solver: dict[str, Any] = field(default_factory=dict)


class LMIProblem:
    """The SDP of Thm 1/2/3 for one network and loop, compiled once and re-solved.

    Every objective is a weighted trace ``trace(W_P P) + trace(W_Q Q)`` with the weights as
    parameters, so one compiled problem serves them all:

    * ``"trace"``: ``W_P = I``, ``W_Q = q_weight I`` -- the paper's ``min trace P``
      (``+ trace Q`` for Thm 3 with ``q_weight = 1``);
    * ``"logdet"``: maximum volume of the certified ellipsoid, i.e. ``min log det P``
      (``log det blkdiag(P, Q)`` for Thm 3). That objective is concave, so it is minimised by
      majorisation-minimisation: each step minimises its linearisation
      ``trace(P_k^-1 P)`` (``W_P = P_k^-1``), which never increases ``log det P``;
    * ``"range"`` (Thm 3): ``W_Q = I``, ``W_P = p_weight I`` -- favour the reference range
      over the ellipse (docs/design.md section 5: ``trace P + trace Q`` is dominated by ``P``).

    Thm 1 is a feasibility problem normalised by ``P >= I``; its objective is ``trace P``.

    Parameters
    ----------
    structure : LMIStructure

    Notes
    -----
    The local problems are solved in the scaled variables ``c (P, Q, Lambda)`` with
    ``c = min(d)^2`` (the main LMI is homogeneous; the region rows take ``d^2 / c``), so the
    margin ``eps`` acts relative to that scale: in the returned, unscaled matrices the main LMI
    holds with ``<= -(eps / c) I``.

    Parameters (changed without recompiling, cvxpy DPP): ``ab = alpha * beta`` and
    ``apb = alpha + beta`` per neuron, ``d2 = d^2`` per first-layer neuron, ``eps`` (the margin:
    main LMI ``<= -eps I``, ``P >= eps I``), ``W_P``, ``W_Q``, ``q_min`` (``Q >= q_min I``).
    """

    def __init__(self, structure: LMIStructure) -> None:
        import cvxpy as cp

        s = structure
        self.structure = s
        t0 = time.perf_counter()
        self.P = cp.Variable((s.n_xt, s.n_xt), symmetric=True, name="P")
        self.lam = cp.Variable(s.n, nonneg=True, name="lam")
        self.ab = cp.Parameter(s.n, name="alpha_beta")
        self.apb = cp.Parameter(s.n, name="alpha_plus_beta")
        self.eps = cp.Parameter(nonneg=True, name="eps", value=DEFAULT_EPS)
        self.W_P = cp.Parameter((s.n_xt, s.n_xt), name="W_P", value=np.eye(s.n_xt))
        P, lam = self.P, self.lam
        N = s.size
        F = s.G.T @ P @ s.G - s.E.T @ P @ s.E
        F = F + s.Rv.T @ cp.diag(-2.0 * cp.multiply(self.ab, lam)) @ s.Rv
        cross = s.Rv.T @ cp.diag(cp.multiply(self.apb, lam)) @ s.Rw
        F = F + cross + cross.T + s.Rw.T @ cp.diag(-2.0 * lam) @ s.Rw
        F = 0.5 * (F + F.T)
        self._F = F
        self._main_con = F << -self.eps * np.eye(N)
        cons = [self._main_con]
        self.C_P = cp.Parameter((s.n_xt, s.n_xt), name="C_P", value=np.eye(s.n_xt))
        self.C_Q = None
        self.Q = None
        self.W_Q = None
        self.q_min = None
        self.d2 = None
        if s.theorem == "global":
            cons.append(P >> np.eye(s.n_xt))
            obj = cp.sum(cp.multiply(self.W_P, P))
            capped = cp.sum(cp.multiply(self.C_P, P))
        else:
            cons.append(P >> self.eps * np.eye(s.n_xt))
            assert s.H is not None
            self.d2 = cp.Parameter(s.n1, pos=True, name="d_squared")
            obj = cp.sum(cp.multiply(self.W_P, P))
            capped = cp.sum(cp.multiply(self.C_P, P))
            if s.theorem == "reference-set":
                self.Q = cp.Variable((s.n_r, s.n_r), symmetric=True, name="Q")
                self.W_Q = cp.Parameter((s.n_r, s.n_r), name="W_Q", value=np.eye(s.n_r))
                self.q_min = cp.Parameter(nonneg=True, name="q_min", value=DEFAULT_EPS)
                cons.append(self.Q >> self.q_min * np.eye(s.n_r))
                Z = cp.bmat([[P, np.zeros((s.n_xt, s.n_r))], [np.zeros((s.n_r, s.n_xt)), self.Q]])
                obj = obj + cp.sum(cp.multiply(self.W_Q, self.Q))
                self.C_Q = cp.Parameter((s.n_r, s.n_r), name="C_Q", value=np.eye(s.n_r))
                capped = capped + cp.sum(cp.multiply(self.C_Q, self.Q))
            else:
                Z = P
            for j in range(s.n1):
                h = s.H[j : j + 1]
                cons.append(cp.bmat([[cp.reshape(self.d2[j], (1, 1), order="C"), h], [h.T, Z]]) >> 0)
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self._capped = capped
        self._recentre_problem: Any = None
        self.build_time_s = time.perf_counter() - t0
        self.n_solves = 0
        self._scale = 1.0

    def _solve_raw(
        self, solver: str, options: dict[str, Any], problem: Any = None
    ) -> tuple[str, dict[str, Any]]:
        import cvxpy as cp

        prob = self.problem if problem is None else problem

        t0 = time.perf_counter()
        info: dict[str, Any] = {}
        try:
            with warnings.catch_warnings():  # inaccuracy is reported by the status, not a warning
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                # warm_start=False: cvxpy would otherwise update the previous Clarabel object in
                # place, which made results depend on the solve history
                prob.solve(solver=solver, **{"warm_start": False, **options})
            status = str(prob.status)
        except cp.error.SolverError as exc:
            status = "solver_error"
            info["error"] = str(exc)
        self.n_solves += 1
        stats = prob.solver_stats if status != "solver_error" else None
        info.update(
            status=status,
            solve_time_s=float(stats.solve_time) if stats and stats.solve_time is not None else 0.0,
            iterations=int(stats.num_iters) if stats and stats.num_iters is not None else 0,
            wall_time_s=time.perf_counter() - t0,
        )
        return status, info

    def _result(self, status: str, info: dict[str, Any]) -> LMISolution:
        ok = status in ("optimal", "optimal_inaccurate") and self.P.value is not None
        c = self._scale
        P = np.array(self.P.value) / c if ok else None
        Q = np.array(self.Q.value) / c if ok and self.Q is not None else None
        lam = np.array(self.lam.value) / c if ok else None
        value = float(self.problem.value) if ok and self.problem.value is not None else float("nan")
        return LMISolution(status, P, Q, lam, value, info)

    def solve(
        self,
        sectors: Sectors,
        d: ArrayLike | None = None,
        *,
        objective: str = "trace",
        eps: float = DEFAULT_EPS,
        q_weight: float = 1.0,
        p_weight: float = 1e-4,
        logdet_steps: int = 8,
        q_min: float | None = None,
        scale: bool = True,
        recenter: float | None = None,
        solver: str = "CLARABEL",
        **solver_options: Any,
    ) -> LMISolution:
        """Set the parameters and solve; never raises on solver failure (the status says it).

        For ``objective="logdet"`` up to ``logdet_steps`` majorisation steps are taken (stops
        when ``log det`` improves by less than 1e-4); the solver info sums their times and
        iterations and records ``mm_steps``. ``recenter`` (e.g. ``1e-3``): follow the solve by
        the re-centring step of :meth:`_recentred`. ``q_min`` (Thm 3) imposes ``Q >= q_min I``, i.e.
        the certified references within a ball of radius ``q_min^-1/2`` about ``r_nom``.
        """
        s = self.structure
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; use one of {', '.join(OBJECTIVES)}")
        if objective == "range" and s.theorem != "reference-set":
            raise ValueError("objective 'range' is for the reference-set theorem (Thm 3)")
        a, b = np.asarray(sectors.alpha, dtype=np.float64), np.asarray(sectors.beta, dtype=np.float64)
        if a.shape != (s.n,) or b.shape != (s.n,):
            raise ValueError(f"sectors must have {s.n} entries")
        self.ab.value = a * b
        self.apb.value = a + b
        self.eps.value = float(eps)
        self._scale = 1.0
        if self.d2 is not None:
            if d is None:
                raise ValueError("local theorems need d")
            dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
            # scaling (P, Q, Lam) = (P^, Q^, Lam^) / c with c = min(d)^2 keeps the variables
            # O(1) (P grows like 1/d^2); the region blocks become h P^-1 h' <= d^2 / c
            self._scale = float(np.min(dd) ** 2) if scale else 1.0
            self.d2.value = dd**2 / self._scale
        eye_p, eye_q = np.eye(s.n_xt), np.eye(s.n_r)
        if objective == "range":
            self.W_P.value = p_weight * eye_p
        else:
            self.W_P.value = eye_p
        if self.q_min is not None:
            self.q_min.value = float(eps if q_min is None else max(q_min * self._scale, eps))
        if self.W_Q is not None:
            self.W_Q.value = eye_q * (1.0 if objective in ("range", "logdet") else q_weight)
        status, info = self._solve_raw(solver, solver_options)
        info["name"] = solver
        info["scale"] = self._scale
        sol = self._result(status, info)
        if objective != "logdet" or s.theorem == "global" or status != "optimal":
            return self._recentred(sol, recenter, solver, solver_options)
        best = sol
        best_ld = _logdet(sol.P, sol.Q)
        steps = 1
        for _ in range(logdet_steps - 1):
            assert best.P is not None
            self.W_P.value = _sym_inv(best.P)
            if self.W_Q is not None and best.Q is not None:
                self.W_Q.value = _sym_inv(best.Q)
            status, step_info = self._solve_raw(solver, solver_options)
            steps += 1
            info["solve_time_s"] += step_info["solve_time_s"]
            info["iterations"] += step_info["iterations"]
            info["wall_time_s"] += step_info["wall_time_s"]
            if status != "optimal":
                break
            cand = self._result(status, dict(info))
            ld = _logdet(cand.P, cand.Q)
            improved = best_ld - ld
            if ld < best_ld:
                best, best_ld = cand, ld
            if improved < 1e-4:
                break
        best.solver = dict(info, status=best.status, mm_steps=steps)
        return self._recentred(best, recenter, solver, solver_options)

    def _recentred(
        self, sol: LMISolution, recenter: float | None, solver: str, options: dict[str, Any]
    ) -> LMISolution:
        """Re-centring: keep the objective within ``(1 + recenter)`` of the optimum and
        maximise an extra margin ``t`` of the main LMI (``<= -(eps + t) I``).

        The optimum of ``min trace P`` sits where the main LMI is tight, so the solver's
        ~1e-8 relative error can leave it slightly indefinite; the re-centred point gives up a
        fraction ``recenter`` of the objective for a margin far above that error.
        """
        if recenter is None or sol.status not in ("optimal", "optimal_inaccurate") or sol.P is None:
            return sol
        import cvxpy as cp

        if self._recentre_problem is None:  # compiled once, on first use
            N = self.structure.size
            self.t = cp.Variable(nonneg=True, name="t")
            self.cap = cp.Parameter(name="objective_cap", value=1.0)
            cons = [c for c in self.problem.constraints if c is not self._main_con]
            cons += [self._F << -(self.eps + self.t) * np.eye(N), self._capped <= self.cap, self.t <= 1e6]
            self._recentre_problem = cp.Problem(cp.Maximize(self.t), cons)
        c = self._scale
        value = float(np.sum(self.W_P.value * (sol.P * c)))
        self.C_P.value = np.array(self.W_P.value)
        if self.Q is not None and self.W_Q is not None and self.C_Q is not None and sol.Q is not None:
            value += float(np.sum(self.W_Q.value * (sol.Q * c)))
            self.C_Q.value = np.array(self.W_Q.value)
        self.cap.value = value * (1.0 + recenter) + 1e-12
        status, info = self._solve_raw(solver, options, self._recentre_problem)
        merged = dict(sol.solver)
        for k in ("solve_time_s", "iterations", "wall_time_s"):
            merged[k] = merged.get(k, 0) + info[k]
        merged.update(status=status, recentred=True, primary_status=sol.status, recenter=recenter)
        out = self._result(status, merged)
        if out.P is None:
            return sol
        return out


def _sym_inv(M: FloatArray) -> FloatArray:
    inv = np.linalg.inv(0.5 * (M + M.T))
    return 0.5 * (inv + inv.T)


def _logdet(P: FloatArray | None, Q: FloatArray | None) -> float:
    total = 0.0
    for M in (P, Q):
        if M is not None:
            sign, val = np.linalg.slogdet(M)
            total += val if sign > 0 else np.inf
    return float(total)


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
    ``<P, C_P> + c_lam' Lambda + k`` with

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
    C = s.E @ X @ s.E.T - s.G @ X @ s.G.T
    Xa = np.abs(X)
    mag = np.abs(s.E) @ Xa @ np.abs(s.E).T + np.abs(s.G) @ Xa @ np.abs(s.G).T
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
    V = s.Rv @ X
    nx = s.n_xt
    idx = np.arange(s.n)
    rvr = np.sum(V * s.Rv, axis=1)
    rvw = V[idx, nx + idx]
    rww = X[nx + idx, nx + idx]
    c_lam = 2.0 * a * b * rvr - 2.0 * (a + b) * rvw + 2.0 * rww
    Va = np.abs(s.Rv) @ Xa
    e_lam = (
        4.0
        * _gamma(N + 4)
        * (
            np.abs(2.0 * a * b) * np.sum(Va * np.abs(s.Rv), axis=1)
            + 2.0 * np.abs(a + b) * Va[idx, nx + idx]
            + 2.0 * np.abs(rww)
        )
    )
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
