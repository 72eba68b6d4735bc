"""Stability certificates of Thm 1/2/3: the result of :func:`gym_nntrack.certify`.

A :class:`Certificate` holds everything needed to check it again without any solver: the
plant, the integrator gain, the network (with its input maps and hash), ``d``, the sectors
and boxes with the rule that produced them, ``P`` (and ``Q`` for Thm 3) and ``Lambda``.
:meth:`Certificate.verify` rebuilds the steady state, the boxes, the sectors and the LMIs in
numpy from the stored network and plant and checks them (docs/design.md section 3, "Strictness").

Certified sets (paper section 3):

* Thm 1 (``"global"``): every ``xt`` and ``r``; ``V = (xt - xt*(r))' P (xt - xt*(r))``.
* Thm 2 (``"local"``): ``E_P = {(xt - xt*)' P (xt - xt*) <= 1}`` for the one reference ``r``.
* Thm 3 (``"reference-set"``): ``E_PQ = {(xt, r): (xt - xt*(r))' P (xt - xt*(r))
  + (r - r_nom)' Q (r - r_nom) <= 1}``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack._atomic import write_text
from gym_nntrack.certify.sectors import Sectors
from gym_nntrack.certify.theorems import THEOREMS
from gym_nntrack.model.loop import TrackingLoop
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant

__all__ = [
    "Certificate",
    "CertificateError",
    "CertificateFormatError",
    "STATUSES",
    "PAPER_RULE_STATUS",
    "PAPER_RULE_WARNING",
    "MAX_CERTIFICATE_BYTES",
    "MAX_JSON_DEPTH",
    "FORMAT_VERSION",
    "ellipse_points",
    "to_jsonable",
]

FloatArray = NDArray[np.float64]
STATUSES = ("certified", "certified_paper_rule", "infeasible", "not_certified")
#: status of a Thm 3 result with the paper's sector rule whose LMIs hold: NOT a certificate
PAPER_RULE_STATUS = "certified_paper_rule"
#: the loud line printed with every paper-rule result
PAPER_RULE_WARNING = (
    "WARNING: sectors='paper' (the paper's Thm 3 chords about v*(r_nom)) are UNSOUND for r != r_nom: "
    "this is NOT a stability certificate (the LMIs hold for the printed rule only; kept to reproduce "
    "the paper)"
)
#: largest certificate file read by :meth:`Certificate.load` (bytes)
MAX_CERTIFICATE_BYTES = 256 * 2**20
#: deepest JSON nesting accepted in a certificate file (a valid one nests at most 5 deep)
MAX_JSON_DEPTH = 32
SECTOR_RULES = ("global", "sound", "paper", "sound-tight")
FORMAT_VERSION = 1
_EQ_TOL = 1e-9


class CertificateError(ValueError):
    """A certificate that does not check out: tampered, mismatched or not a certificate."""


class CertificateFormatError(CertificateError):
    """A certificate file that cannot be read: not JSON, not an object, missing/invalid keys."""


def _arr(x: ArrayLike | None) -> FloatArray | None:
    return None if x is None else np.array(x, dtype=np.float64)


@dataclass(eq=False)
class Certificate:
    """A stability certificate (or an honest record of why there is none).

    Attributes
    ----------
    theorem : {"global", "local", "reference-set"}
    status : {"certified", "infeasible", "not_certified"}
    reason : str
        Human-readable explanation of the status.
    plant : Plant
    network : Network
        With input maps ``Hx``, ``Hr``.
    k_xi : (n_r, n_r) array
    integrator : bool
        False for the regulation loop (no integrator; Thm 1 and Thm 2 only).
    P, Q : arrays or None
        Lyapunov matrix; ``Q`` only for Thm 3.
    lam : (n,) array or None
        Diagonal of ``Lambda``.
    d : (n_1,) array or None
        First-layer box half-widths (Thm 2/3).
    reference : (n_r,) array or None
        Thm 2 reference ``r`` (also the regulation reference).
    r_nom : (n_r,) array or None
        Thm 3 nominal reference.
    x_star : (n_x,) array or None
        The plant steady state the sectors are about (Thm 2: at ``reference``; Thm 3: at
        ``r_nom``; regulation: the equilibrium found numerically).
    rho : float or None
        ``"sound-tight"`` Thm 3 only: radius of the reference ball the sectors were computed
        for; the certificate then has ``Q >= I / rho^2``.
    sectors : {"global", "sound", "paper", "sound-tight"}
        Rule of the sectors (see :mod:`gym_nntrack.certify.sectors`).
    alpha, beta, v_lo, v_hi : (n,) arrays
        Sectors and the boxes of the pre-activations.
    objective : str
    q_weight : float
        Weight of ``trace Q`` (Thm 3, objective ``trace``).
    eps : float
        Margin the LMI was solved with.
    solver : dict
        ``name``, ``status``, ``solve_time_s``, ``iterations``, ``wall_time_s``, ...
    margins : dict
        Verification margins (filled by :meth:`verify`).
    """

    theorem: str
    status: str
    reason: str
    plant: Plant
    network: Network
    k_xi: FloatArray
    integrator: bool = True
    P: FloatArray | None = None
    Q: FloatArray | None = None
    lam: FloatArray | None = None
    d: FloatArray | None = None
    reference: FloatArray | None = None
    r_nom: FloatArray | None = None
    x_star: FloatArray | None = None
    rho: float | None = None
    sectors: str = "global"
    alpha: FloatArray | None = None
    beta: FloatArray | None = None
    v_lo: FloatArray | None = None
    v_hi: FloatArray | None = None
    objective: str = "trace"
    q_weight: float = 1.0
    eps: float = 0.0
    solver: dict[str, Any] = field(default_factory=dict)
    margins: dict[str, float] = field(default_factory=dict)
    time_s: float = float("nan")
    fingerprint: str = ""

    def __post_init__(self) -> None:
        if self.theorem not in THEOREMS:
            raise ValueError(f"unknown theorem {self.theorem!r}")
        if self.status not in STATUSES:
            raise ValueError(f"unknown status {self.status!r}")
        if self.sectors not in SECTOR_RULES:
            raise ValueError(f"unknown sector rule {self.sectors!r}")
        paper = self.theorem == "reference-set" and self.sectors == "paper"
        if self.status == "certified" and paper:
            raise ValueError(
                f"a result with the paper's sector rule cannot be 'certified' (use {PAPER_RULE_STATUS!r}: "
                "the rule is unsound for r != r_nom)"
            )
        if self.status == PAPER_RULE_STATUS and not paper:
            raise ValueError(f"status {PAPER_RULE_STATUS!r} is for Thm 3 with sectors='paper' only")
        for name in ("P", "Q", "lam", "d", "reference", "r_nom", "x_star", "alpha", "beta", "v_lo", "v_hi"):
            setattr(self, name, _arr(getattr(self, name)))
        self.k_xi = np.array(self.k_xi, dtype=np.float64)
        if not self.network.has_input_maps:
            raise ValueError("a certificate's network must carry its input maps Hx, Hr")
        if not self.fingerprint:
            self.fingerprint = self._compute_fingerprint()

    # ----------------------------------------------------------- properties
    @property
    def certified(self) -> bool:
        """True only for a verified certificate (status ``"certified"``).

        False for ``"certified_paper_rule"``: its LMIs hold, but for sectors that are not sound.
        """
        return self.status == "certified"

    @property
    def lmis_hold(self) -> bool:
        """True when the stored matrices passed the checks: ``"certified"`` or ``"certified_paper_rule"``."""
        return self.status in ("certified", PAPER_RULE_STATUS)

    @property
    def paper_rule(self) -> bool:
        """True for the paper's (unsound) Thm 3 sector rule (:data:`PAPER_RULE_WARNING`)."""
        return self.theorem == "reference-set" and self.sectors == "paper"

    @cached_property
    def loop(self) -> TrackingLoop:
        """The tracking (or regulation) loop of this certificate."""
        return TrackingLoop(self.plant, self.k_xi, integrator=self.integrator)

    @cached_property
    def _level_function(self) -> Any:
        """The shared ``xt*(r)`` / level evaluator (:class:`gym_nntrack.governor.level.LevelFunction`)."""
        from gym_nntrack.governor.level import LevelFunction

        ref_set = self.theorem == "reference-set"
        return LevelFunction(
            self.loop, self.network, self.P, self.Q if ref_set else None, self.r_nom if ref_set else None
        )

    @property
    def network_sha256(self) -> str:
        """Content hash of the certified network (:meth:`Network.sha256`)."""
        return self.network.sha256()

    @property
    def boxes(self) -> tuple[FloatArray | None, FloatArray | None]:
        """Pre-activation boxes ``(v_lo, v_hi)`` the sectors hold on."""
        return self.v_lo, self.v_hi

    @property
    def trace_P(self) -> float | None:
        """``trace P`` (the paper's objective) or None."""
        return None if self.P is None else float(np.trace(self.P))

    @property
    def log_det_P(self) -> float | None:
        """``log det P`` (the ellipsoid volume is proportional to ``exp(-log det P / 2)``)."""
        if self.P is None:
            return None
        sign, val = np.linalg.slogdet(self.P)
        return float(val) if sign > 0 else float("nan")

    @property
    def reference_range(self) -> tuple[FloatArray, FloatArray]:
        """Per-component range of certified references ``(lo, hi)``, each ``(n_r,)``.

        Thm 3: ``r_nom -+ sqrt(diag(Q^-1))`` (the r-extent of ``E_PQ``), shrunk by a relative
        ``1e-12`` so that the end points themselves pass :meth:`contains` despite rounding; Thm 2: ``(r, r)``;
        Thm 1: ``(-inf, inf)``. NaN when nothing is certified. For ``"certified_paper_rule"``
        it is the range the paper's (unsound) rule claims, for the reproduction table only.
        """
        n_r = self.plant.n_r
        if not self.lmis_hold:
            return np.full(n_r, np.nan), np.full(n_r, np.nan)
        if self.theorem == "global":
            return np.full(n_r, -np.inf), np.full(n_r, np.inf)
        if self.theorem == "local":
            assert self.reference is not None
            return self.reference.copy(), self.reference.copy()
        assert self.Q is not None and self.r_nom is not None
        half = np.sqrt(np.diag(np.linalg.inv(self.Q))) * (1.0 - 1e-12)
        return self.r_nom - half, self.r_nom + half

    # ---------------------------------------------------------- set queries
    def _ref(self, r: ArrayLike | None) -> FloatArray:
        if r is None:
            base = self.reference if self.reference is not None else self.r_nom
            return np.zeros(self.plant.n_r) if base is None else base.copy()
        arr = np.asarray(r, dtype=np.float64)
        if arr.ndim == 0:
            arr = arr.reshape(1)
        if arr.shape[-1] != self.plant.n_r:
            if self.plant.n_r == 1:
                arr = arr[..., None]
            else:
                raise ValueError(f"reference must have last dimension {self.plant.n_r}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("reference contains NaN or inf")
        return arr

    def xt_star(self, r: ArrayLike | None = None) -> FloatArray:
        """Steady state ``xt*(r)`` (batched over leading dimensions of ``r``).

        With the integrator ``x* = M r``, ``xi* = k_xi^{-1} (M_u r - kappa(x*, r))`` (nonlinear
        in ``r``). Regulation: the stored equilibrium for the certificate's reference, else the
        equilibrium found numerically for each ``r``.
        """
        r = self._ref(r)
        loop = self.loop
        if self.integrator:
            return self._level_function.xt_star(r)
        flat = r.reshape(-1, self.plant.n_r)
        base = self.reference if self.reference is not None else np.zeros(self.plant.n_r)
        out = np.empty((flat.shape[0], self.plant.n_x))
        known = np.all(flat == base, axis=1) if self.x_star is not None else np.zeros(len(flat), bool)
        out[known] = self.x_star
        if not known.all():
            uniq, inverse = np.unique(flat[~known], axis=0, return_inverse=True)
            eq = np.array([loop.steady_state(ri, self.network).x for ri in uniq])
            out[~known] = eq[np.ravel(inverse)]
        return out.reshape(*r.shape[:-1], self.plant.n_x)

    def level(self, xt: ArrayLike, r: ArrayLike | None = None) -> FloatArray:
        """Certified level (``<= 1`` is inside the certified set), batched.

        Thm 3: ``(xt - xt*(r))' P (xt - xt*(r)) + (r - r_nom)' Q (r - r_nom)``; Thm 2:
        ``(xt - xt*)' P (xt - xt*)`` for the certificate's reference and ``+inf`` for any other
        ``r``; Thm 1: the Lyapunov value ``(xt - xt*(r))' P (xt - xt*(r))``. ``xt`` (..., n_xt)
        and ``r`` (..., n_r) broadcast; with ``n_r = 1`` a scalar is one reference and an array
        whose last dimension is not 1 is a batch of references (``(N,)`` reads as ``(N, 1)``).
        """
        if self.P is None:
            raise CertificateError(f"no certified set: status {self.status} ({self.reason})")
        xt = np.asarray(xt, dtype=np.float64)
        if xt.shape[-1:] != (self.loop.n_xt,):
            raise ValueError(f"xt must have last dimension {self.loop.n_xt}, got {xt.shape}")
        if not np.all(np.isfinite(xt)):
            raise ValueError("xt contains NaN or inf")
        r = self._ref(r)
        shape = np.broadcast_shapes(xt.shape[:-1], r.shape[:-1])
        r_b = np.broadcast_to(r, (*shape, self.plant.n_r))
        if self.integrator:  # the evaluator the reference governor shares (governor/level.py)
            V = self._level_function.level(np.broadcast_to(xt, (*shape, xt.shape[-1])), r_b)
        else:
            dx = xt - self.xt_star(r_b)
            V = np.einsum("...i,ij,...j->...", dx, self.P, dx)
        if self.theorem == "local":
            assert self.reference is not None
            V = np.where(np.all(r_b == self.reference, axis=-1), V, np.inf)
        return V

    def contains(self, xt: ArrayLike, r: ArrayLike | None = None) -> NDArray[np.bool_]:
        """Whether ``(xt, r)`` is in the certified set (Thm 1: everywhere once certified)."""
        if not self.certified:
            xt = np.asarray(xt, dtype=np.float64)
            return np.zeros(xt.shape[:-1], dtype=bool)
        lev = self.level(xt, r)
        if self.theorem == "global":
            return np.ones(np.shape(lev), dtype=bool)
        return lev <= 1.0

    def ellipse_slice(
        self,
        r: ArrayLike | None = None,
        dims: tuple[int, int] = (0, 1),
        n_points: int = 200,
        kind: Literal["slice", "projection"] = "slice",
    ) -> FloatArray:
        """Boundary points ``(n_points, 2)`` of the certified set at ``r`` in coordinates ``dims``.

        Thm 2 ``{V <= 1}``; Thm 3 ``{V <= 1 - (r - r_nom)' Q (r - r_nom)}`` (empty when that is
        negative); Thm 1 the level set ``V = 1``. ``kind="slice"`` cuts through ``xt*(r)`` (the
        other coordinates at their steady-state values); ``kind="projection"`` gives the
        shadow of the ellipsoid, which contains the projection of every state in the set.
        """
        if self.P is None:
            raise CertificateError(f"no certified set: status {self.status} ({self.reason})")
        r = self._ref(r)
        if r.ndim != 1:
            raise ValueError("ellipse_slice takes one reference")
        i, j = dims
        if i == j or not (0 <= i < self.loop.n_xt and 0 <= j < self.loop.n_xt):
            raise ValueError(f"dims must be two different coordinates in 0..{self.loop.n_xt - 1}")
        rho = 1.0
        if self.theorem == "reference-set":
            assert self.Q is not None and self.r_nom is not None
            rho -= float((r - self.r_nom) @ self.Q @ (r - self.r_nom))
        elif self.theorem == "local" and not np.array_equal(r, self.reference):
            rho = -1.0
        return ellipse_points(self.P, self.xt_star(r), rho, dims, kind, n_points)

    def state_volume(self, n_references: int = 129, n_samples: int = 4096, seed: int = 0) -> float:
        """Volume of the certified states ``xt`` (the set the paper's figures draw).

        Thm 2: ``vol E_P = omega_n / sqrt(det P)`` (exact). Thm 3 with a scalar reference: the
        *union of the ellipses*, ``U = union over certified r of {xt : level(xt, r) <= 1}`` --
        the states from which the reference governor finds a certified reference (paper
        section 4, Fig. 2). ``U`` is estimated over evenly spaced references of the certified
        range, whose slices are balls in the coordinates ``P^{1/2} xt``, by the Karp-Luby-Madras
        estimator: draw a slice with probability proportional to its volume, a point uniformly
        in it, and average ``1 / (number of slices containing the point)``. The union over a
        finite set of references lies inside ``U``; the grid starts at ``n_references`` and is
        refined (doubled, up to 4097 references) until neighbouring slice centres are at most
        a quarter of the larger radius apart (slices of at least a tenth of the full radius),
        so the discretisation misses little of ``U``. The relative standard error is at most
        ``sqrt((k - 1) / n_samples)`` with ``k`` the largest overlap count (usually about 1 %
        at the defaults). ``seed`` fixes the draws, so equal certificates give equal volumes
        (the ``"union"`` score of ``certify(optimize_d=...)``). Thm 1: ``inf``.

        Raises
        ------
        CertificateError
            Without a certified set (no ``P``).
        ValueError
            Thm 3 with a vector reference (``n_r > 1``): a reference grid dense enough for the
            union grows exponentially with ``n_r`` and is not implemented.
        """
        if self.P is None:
            raise CertificateError(f"no certified set: status {self.status} ({self.reason})")
        if self.theorem == "global":
            return math.inf
        n = self.loop.n_xt
        log_ball = 0.5 * n * math.log(math.pi) - math.lgamma(0.5 * n + 1.0)
        sign, logdet = np.linalg.slogdet(self.P)
        if sign <= 0:
            raise CertificateError("P is not positive definite")
        if self.theorem == "local":
            return math.exp(log_ball - 0.5 * logdet)
        if self.plant.n_r != 1:
            raise ValueError(
                f"the union volume of a Thm 3 certificate is implemented for a scalar reference; "
                f"this one has n_r = {self.plant.n_r}"
            )
        if n_references < 3 or n_samples < 1:
            raise ValueError("n_references must be at least 3 and n_samples at least 1")
        assert self.Q is not None and self.r_nom is not None
        lp = np.linalg.cholesky(self.P)
        half = 1.0 / math.sqrt(float(self.Q[0, 0]))  # r = r_nom + half u, u in [-1, 1]
        m = n_references
        while True:
            u = np.linspace(-1.0, 1.0, m)
            radius = np.sqrt(np.maximum(1.0 - u * u, 0.0))
            centres = self.xt_star((self.r_nom[0] + half * u)[:, None]) @ lp  # z_k = Lp' xt*(r_k)
            gap = np.linalg.norm(np.diff(centres, axis=0), axis=1)
            big = np.maximum(radius[1:], radius[:-1])
            wide = big >= 0.1
            if m >= 4097 or not np.any(gap[wide] > 0.25 * big[wide]):
                break
            m = min(2 * m - 1, 4097)
        weights = radius**n
        rng = np.random.default_rng(seed)
        k = rng.choice(m, size=n_samples, p=weights / weights.sum())
        g = rng.standard_normal((n_samples, n))
        ball = g / np.linalg.norm(g, axis=1, keepdims=True) * rng.random((n_samples, 1)) ** (1 / n)
        z = centres[k] + radius[k, None] * ball
        # slices containing each point: centre pairs within the largest radius (k-d trees),
        # then each slice's own radius
        from scipy.spatial import cKDTree

        near = cKDTree(centres).sparse_distance_matrix(
            cKDTree(z), max_distance=float(radius.max()), output_type="ndarray"
        )
        inside = near["v"] <= radius[near["i"]]
        count = np.bincount(near["j"][inside], minlength=n_samples)
        inv_count = 1.0 / np.maximum(count, 1)  # at least the drawn slice (rounding at its edge)
        log_total = log_ball + math.log(weights.sum()) - 0.5 * logdet
        return math.exp(log_total) * float(np.mean(inv_count))

    # --------------------------------------------------------- verification
    def _compute_fingerprint(self) -> str:
        h = hashlib.sha256()
        meta = {
            "theorem": self.theorem,
            "status": self.status,
            "sectors": self.sectors,
            "integrator": bool(self.integrator),
            "network": self.network.sha256(),
            "rho": self.rho,
        }
        h.update(json.dumps(meta, sort_keys=True).encode())
        arrays: list[Any] = [self.plant.A, self.plant.B, self.plant.C, [self.plant.Ts], self.k_xi]
        for name in ("P", "Q", "lam", "d", "reference", "r_nom", "x_star", "alpha", "beta", "v_lo", "v_hi"):
            val = getattr(self, name)
            arrays.append([] if val is None else val)
            h.update(name.encode())
        for arr in arrays:
            h.update(np.ascontiguousarray(np.asarray(arr, dtype="<f8")).tobytes())
            h.update(b"|")
        return h.hexdigest()

    def recompute_sectors(self) -> Sectors:
        """Sectors and boxes from the stored network, plant, ``d`` and reference(s)
        (:func:`gym_nntrack.certify.verify.recompute_sectors`)."""
        from gym_nntrack.certify.verify import recompute_sectors

        return recompute_sectors(self)

    def _check(self) -> dict[str, float]:
        """The solver-independent checks, any status (:func:`gym_nntrack.certify.verify.check`);
        raises :class:`CertificateError`."""
        from gym_nntrack.certify.verify import check

        return check(self)

    def verify(self) -> dict[str, float]:
        """Check the certificate independently of any solver; return the margins.

        Rebuilds the loop from the stored plant and ``k_xi``, the steady state, boxes and
        sectors from the stored network and ``d`` (they must equal the stored ones), then
        checks ``P > 0``, ``Lambda >= 0``, the main LMI negative definite (largest eigenvalue
        plus a floating-point error bound below zero) and every region block PSD (Schur
        complement ``h_j Z^-1 h_j' <= d_j^2``).

        Raises
        ------
        CertificateError
            If the status is not ``"certified"`` or any check fails, naming the check. A
            ``"certified_paper_rule"`` result is refused after its checks (the rule is unsound).
        """
        if self.status == PAPER_RULE_STATUS:
            self.margins = self._check()
            raise CertificateError(f"not a certificate: status {self.status}. {PAPER_RULE_WARNING}")
        if not self.certified:
            raise CertificateError(f"not a certificate: status {self.status} ({self.reason})")
        margins = self._check()
        self.margins = margins
        return margins

    def verify_infeasibility(self) -> dict[str, float]:
        """Re-check the stored dual (Farkas) certificate of an ``"infeasible"`` certificate and
        return its margins (:func:`gym_nntrack.certify.verify.check_infeasibility`).

        Raises
        ------
        CertificateError
            If the status is not ``"infeasible"``, no dual certificate is stored, or a check fails.
        """
        from gym_nntrack.certify.verify import check_infeasibility

        self.margins = check_infeasibility(self)
        return self.margins

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (non-finite numbers as the strings ``"inf"``, ``"-inf"``, ``"nan"``)."""
        lo, hi = self.reference_range
        data: dict[str, Any] = {
            "format_version": FORMAT_VERSION,
            "status": self.status,
            "certified": self.certified,
            "theorem": self.theorem,
            "reason": self.reason,
            "P": self.P,
            "Q": self.Q,
            "lambda": self.lam,
            "d": self.d,
            "r_nom": self.r_nom,
            "reference": self.reference,
            "reference_range": [lo, hi],
            "k_xi": self.k_xi,
            "integrator": bool(self.integrator),
            "x_star": self.x_star,
            "rho": self.rho,
            "plant": {"A": self.plant.A, "B": self.plant.B, "C": self.plant.C, "Ts": float(self.plant.Ts)},
            "network": self.network.to_dict(),
            "network_sha256": self.network_sha256,
            "sectors": self.sectors,
            "alpha": self.alpha,
            "beta": self.beta,
            "boxes": {"v_lo": self.v_lo, "v_hi": self.v_hi},
            "objective": self.objective,
            "q_weight": self.q_weight,
            "eps": self.eps,
            "trace_P": self.trace_P,
            "log_det_P": self.log_det_P,
            "solver": dict(self.solver),
            "solve_time_s": self.solver.get("solve_time_s"),
            "time_s": self.time_s,
            "margins": dict(self.margins),
            "fingerprint_sha256": self.fingerprint,
        }
        return to_jsonable(data)

    def to_json(self, indent: int | None = 1) -> str:
        """The JSON text of :meth:`to_dict` (strict JSON: no NaN/Infinity literals)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the certificate as JSON, atomically (a failure leaves an existing file intact)."""
        text = self.to_json() + "\n"  # serialise first: an error here writes nothing
        write_text(path, text)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Certificate:
        """Inverse of :meth:`to_dict`; checks the network hash, the fingerprint and every derived field.

        Authoritative fields (the claim, checked by :meth:`verify` from first principles):
        ``theorem``, ``status``, ``plant``, ``network``, ``k_xi``, ``integrator``, ``P``, ``Q``,
        ``lambda``, ``d``, ``reference``, ``r_nom``, ``x_star``, ``rho``, ``sectors``, ``alpha``,
        ``beta``, ``boxes``. Derived fields, recomputed here and refused on a mismatch:
        ``certified``, ``reference_range``, ``network_sha256``, ``trace_P``, ``log_det_P``,
        ``fingerprint_sha256`` and (when the matrices pass the checks) ``margins`` (all but the
        error bounds compared), which are then replaced by the recomputed values.
        Informational only (never trusted, never part of a claim): ``reason``, ``objective``,
        ``q_weight``, ``eps``, ``solver``, ``solve_time_s``, ``time_s``.

        Raises
        ------
        CertificateError
            (:class:`CertificateFormatError` for malformed data, naming the field.) Missing keys,
            a network that does not match ``network_sha256``, matrices that do not match the
            recorded fingerprint, a derived field that does not match, or (status
            "certified" or "certified_paper_rule") failed checks.
        """
        if not isinstance(data, dict):
            raise CertificateFormatError("a certificate file holds one JSON object")
        if data.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
            raise CertificateFormatError(
                f"certificate field 'format_version' is {data.get('format_version')!r}; this version "
                f"reads {FORMAT_VERSION}"
            )
        try:
            cert = cls._from_fields(data)
        except CertificateError:
            raise
        except (
            TypeError,
            ValueError,
            AttributeError,
            ArithmeticError,
            IndexError,
            np.linalg.LinAlgError,
        ) as exc:
            raise CertificateFormatError(f"certificate data is invalid: {exc}") from exc
        if cert.fingerprint != cert._compute_fingerprint():
            raise CertificateError(
                "the certificate's matrices, sectors or plant do not match its fingerprint (tampered?)"
            )
        # the fingerprint is an unkeyed hash: it catches accidents, not forgery, so a file whose
        # matrices are claimed to pass is re-checked from its network and plant before use
        if cert.lmis_hold:
            try:
                fresh = cert._check()
            except CertificateError:
                raise
            except (ValueError, ArithmeticError, np.linalg.LinAlgError, AssertionError, TypeError) as exc:
                raise CertificateError(
                    f"the certificate cannot be checked: {exc or type(exc).__name__}"
                ) from exc
            _same_margins(cert.margins, fresh)
            cert.margins = fresh
        _check_derived(cert, data)
        return cert

    @classmethod
    def _from_fields(cls, data: dict[str, Any]) -> Certificate:
        """Build the certificate from the JSON fields, naming the field on every error."""
        if "network" not in data:
            raise CertificateFormatError("certificate lacks the key 'network'")
        try:
            net = Network.from_dict(data["network"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CertificateFormatError(f"certificate field 'network' is invalid: {exc}") from exc
        if data.get("network_sha256") != net.sha256():
            raise CertificateError(
                "network_sha256 does not match the stored network (the weights were changed or the "
                "hash is wrong)"
            )
        for key in ("plant", "theorem", "status", "k_xi", "fingerprint_sha256"):
            if key not in data:
                raise CertificateFormatError(f"certificate lacks the key {key!r}")
        pl = _typed(data, "plant", dict)
        missing = [k for k in ("A", "B", "C", "Ts") if k not in pl]
        if missing:
            raise CertificateFormatError(f"certificate field 'plant' lacks {', '.join(missing)}")
        try:
            plant = Plant.from_dict({k: _dec(pl[k], f"plant.{k}") for k in ("A", "B", "C", "Ts")})
        except ValueError as exc:
            if isinstance(exc, CertificateError):
                raise
            raise CertificateFormatError(f"certificate field 'plant' is invalid: {exc}") from exc
        boxes = _typed(data, "boxes", dict, {})
        fields: dict[str, Any] = {
            "theorem": _typed(data, "theorem", str),
            "status": _typed(data, "status", str),
            "reason": _typed(data, "reason", str, ""),
            "integrator": _typed(data, "integrator", bool, True),
            "sectors": _typed(data, "sectors", str, "global"),
            "objective": _typed(data, "objective", str, "trace"),
            "solver": dict(_typed(data, "solver", dict, {})),
            "fingerprint": _typed(data, "fingerprint_sha256", str),
            "k_xi": _dec(data["k_xi"], "k_xi"),
        }
        for name, key in (
            ("P", "P"),
            ("Q", "Q"),
            ("lam", "lambda"),
            ("d", "d"),
            ("reference", "reference"),
            ("r_nom", "r_nom"),
            ("x_star", "x_star"),
            ("alpha", "alpha"),
            ("beta", "beta"),
        ):
            fields[name] = _dec(data.get(key), key)
        fields["v_lo"] = _dec(boxes.get("v_lo"), "boxes.v_lo")
        fields["v_hi"] = _dec(boxes.get("v_hi"), "boxes.v_hi")
        for name in ("rho", "q_weight", "eps", "time_s"):
            default = {"q_weight": 1.0, "eps": 0.0, "time_s": float("nan"), "rho": None}[name]
            val = data.get(name, default)
            fields[name] = None if val is None else _scalar(val, name)
        needs = {"local": ("reference",), "reference-set": ("r_nom",)}.get(fields["theorem"], ())
        for name in needs:
            if fields[name] is None:
                raise CertificateFormatError(f"a {fields['theorem']} certificate needs the field {name!r}")
        margins = _typed(data, "margins", dict, {})
        fields["margins"] = {str(k): _scalar(v, f"margins.{k}") for k, v in margins.items()}
        try:
            return cls(plant=plant, network=net, **fields)
        except ValueError as exc:
            raise CertificateFormatError(f"certificate data is invalid: {exc}") from exc

    @classmethod
    def load(cls, path: str | os.PathLike[str], max_bytes: int | None = None) -> Certificate:
        """Read a certificate JSON file (see :meth:`from_dict` for the checks).

        A file whose status is ``"certified"`` is verified (:meth:`verify`, solver-independent)
        while loading, so a loaded certificate is never trusted on its status string alone.
        Files above ``max_bytes`` (default :data:`MAX_CERTIFICATE_BYTES`) or nested deeper than
        :data:`MAX_JSON_DEPTH` are refused before parsing.

        Raises
        ------
        CertificateError
            For every bad file: unreadable or invalid file (:class:`CertificateFormatError`),
            hash or fingerprint mismatch, a derived field that does not match, or a "certified"
            certificate that fails verification.
        """
        p = os.fspath(path)
        limit = MAX_CERTIFICATE_BYTES if max_bytes is None else int(max_bytes)
        try:
            size = os.path.getsize(p)
            if size > limit:
                raise CertificateFormatError(
                    f"certificate {p!r} has {size:,} bytes, above the limit of {limit:,} bytes"
                )
            with open(p, encoding="utf-8") as fh:
                text = fh.read()
        except FileNotFoundError as exc:
            raise CertificateFormatError(f"certificate file not found: {p!r}") from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise CertificateFormatError(f"cannot read certificate {p!r}: {exc}") from exc
        depth = json_depth(text)
        if depth > MAX_JSON_DEPTH:
            raise CertificateFormatError(
                f"certificate {p!r} nests JSON {depth} levels deep (limit {MAX_JSON_DEPTH}): "
                "not a certificate"
            )
        try:
            data = json.loads(text, parse_constant=_refuse_constant)
        except (ValueError, RecursionError) as exc:
            raise CertificateFormatError(f"cannot read certificate {p!r}: {exc}") from exc
        return cls.from_dict(data)

    def __repr__(self) -> str:
        extra = ""
        if self.P is not None:
            extra = f", trace P = {np.trace(self.P):.6g}"
        if self.certified and self.theorem == "reference-set":
            lo, hi = self.reference_range
            extra += f", r in [{lo}, {hi}]"
        return f"Certificate({self.theorem}, {self.status}{extra}, sectors={self.sectors})"


def ellipse_points(
    P: ArrayLike,
    center: ArrayLike,
    rho: float = 1.0,
    dims: tuple[int, int] = (0, 1),
    kind: Literal["slice", "projection"] = "slice",
    n_points: int = 200,
) -> FloatArray:
    """Boundary of ``{z: (z - c)' P (z - c) <= rho}`` in coordinates ``dims``, ``(n_points, 2)``.

    ``kind="slice"`` uses the sub-block ``P[dims, dims]`` (a cut through the centre);
    ``kind="projection"`` the inverse of the sub-block of ``P^{-1}`` (the shadow). Empty
    ``(0, 2)`` when ``rho <= 0``.
    """
    if kind not in ("slice", "projection"):
        raise ValueError(f"kind must be 'slice' or 'projection', got {kind!r}")
    if rho <= 0:
        return np.zeros((0, 2))
    P = np.asarray(P, dtype=np.float64)
    idx = np.ix_(dims, dims)
    P2 = P[idx] if kind == "slice" else np.linalg.inv(np.linalg.inv(P)[idx])
    L = np.linalg.cholesky(P2)  # z = c + sqrt(rho) L^{-T} u with |u| = 1
    t = np.linspace(0.0, 2.0 * np.pi, n_points)
    circle = np.stack([np.cos(t), np.sin(t)])
    c = np.asarray(center, dtype=np.float64)[list(dims)]
    return (c[:, None] + np.sqrt(rho) * np.linalg.solve(L.T, circle)).T


def to_jsonable(obj: Any) -> Any:
    """Nested lists/dicts of plain numbers; non-finite floats as ``"inf"``, ``"-inf"``, ``"nan"``."""
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float):
        if math.isnan(obj):
            return "nan"
        if math.isinf(obj):
            return "inf" if obj > 0 else "-inf"
        return obj
    return obj


def _dec(obj: Any, name: str = "value") -> Any:
    """Inverse of the non-finite encoding of :func:`to_jsonable`, as float arrays (field ``name``).

    An in-memory numpy array (a certificate not yet written to JSON) passes when its dtype is real.
    """
    if obj is None:
        return None
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "fiu":
            raise CertificateFormatError(
                f"certificate field {name!r}: expected real numbers, got dtype {obj.dtype}"
            )
        return obj.astype(np.float64)

    def conv(v: Any) -> Any:
        if isinstance(v, list):
            return [conv(u) for u in v]
        if isinstance(v, str):
            if v in ("inf", "-inf", "nan"):
                return float(v)
            raise CertificateFormatError(
                f"certificate field {name!r}: unexpected string {v!r:.40} in numeric data"
            )
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise CertificateFormatError(
                f"certificate field {name!r}: expected numbers, got {type(v).__name__} {v!r:.40}"
            )
        return v

    try:
        return np.array(conv(obj), dtype=np.float64)
    except CertificateFormatError:
        raise
    except (ValueError, TypeError, OverflowError) as exc:
        raise CertificateFormatError(f"certificate field {name!r}: not a numeric array ({exc})") from exc


def _scalar(obj: Any, name: str) -> float:
    arr = _dec(obj, name)
    if arr is None:
        raise CertificateFormatError(f"certificate field {name!r} must be a number, got null")
    if arr.ndim != 0:
        raise CertificateFormatError(f"certificate field {name!r} must be one number, got shape {arr.shape}")
    return float(arr)


_MISSING = object()


def _typed(data: dict[str, Any], key: str, kind: type, default: Any = _MISSING) -> Any:
    """``data[key]`` checked to be a ``kind`` (``default`` when absent or null)."""
    val = data.get(key)
    if val is None:
        if default is _MISSING:
            raise CertificateFormatError(f"certificate lacks the key {key!r}")
        return default
    if not isinstance(val, kind):
        raise CertificateFormatError(
            f"certificate field {key!r} must be a {kind.__name__}, got {type(val).__name__}"
        )
    return val


def _refuse_constant(token: str) -> Any:
    raise CertificateFormatError(
        f"non-standard JSON constant {token} (certificates write 'inf'/'nan' strings)"
    )


def json_depth(text: str) -> int:
    """Deepest nesting of ``[``/``{`` in the JSON ``text`` (strings skipped), without parsing it."""
    import re

    stripped = re.sub(r'"(?:[^"\\]|\\.)*"', '""', text)
    raw = np.frombuffer(stripped.encode("utf-8", "replace"), dtype=np.uint8)
    step = np.isin(raw, (ord("["), ord("{"))).astype(np.int64) - np.isin(raw, (ord("]"), ord("}")))
    return int(np.cumsum(step).max()) if step.size else 0


def _close(a: Any, b: Any) -> bool:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-9, atol=1e-12, equal_nan=True))


def _same_margins(stored: dict[str, float], fresh: dict[str, float]) -> None:
    """Stored margins must be the recomputed ones (up to rounding across platforms).

    Compared: every key both have except the floating-point error bounds (``*error_bound``),
    whose formulas may be refined between versions; the loaded certificate then carries the
    fresh values only (stored keys the checks do not compute are dropped).
    """
    for key, val in stored.items():
        if key not in fresh or key.endswith("error_bound"):
            continue
        ref = fresh[key]
        if not np.isclose(val, ref, rtol=1e-6, atol=1e-9 * max(1.0, abs(ref))):
            raise CertificateFormatError(
                f"certificate field 'margins.{key}' is {val:.12g}, the checks give {ref:.12g} (tampered?)"
            )


def _check_derived(cert: Certificate, data: dict[str, Any]) -> None:
    """Refuse a stored derived field that differs from the value recomputed from the claim.

    An inconsistent file is malformed (:class:`CertificateFormatError`, exit code 2 of
    ``nntrack verify``), whatever its claim.
    """
    if "certified" in data and data["certified"] is not cert.certified:
        raise CertificateFormatError(
            f"certificate field 'certified' is {data['certified']!r} but the status is {cert.status!r}"
        )
    if data.get("reference_range") is not None:
        lo, hi = cert.reference_range
        stored = _dec(data["reference_range"], "reference_range")
        if not _close(stored, np.stack([lo, hi])):
            raise CertificateFormatError(
                "certificate field 'reference_range' does not match the range recomputed from Q and r_nom "
                f"({np.round(lo, 9).tolist()} .. {np.round(hi, 9).tolist()})"
            )
    for key, fresh in (("trace_P", cert.trace_P), ("log_det_P", cert.log_det_P)):
        if data.get(key) is not None or fresh is not None:
            stored = None if data.get(key) is None else _scalar(data[key], key)
            if (stored is None) != (fresh is None) or (stored is not None and not _close(stored, fresh)):
                raise CertificateFormatError(f"certificate field {key!r} does not match P ({fresh!r})")
