"""The retry ladder: how one certificate is attempted, rung by rung, each result verified.

Numerically hard instances get shorter steps, a re-centred point, the other scaling and more
head-room (:data:`LADDER`). A rung's solve is repaired (:func:`repair`) and checked by the
independent verification (:func:`gym_nntrack.certify.verify.check`, docs/design.md section 3.8):
only an ``optimal`` solve that passes is ``"certified"``; ``"infeasible"`` only with a dual
certificate that :func:`gym_nntrack.certify.verify.farkas_evidence` checked; otherwise
``"not_certified"`` with every rung's outcome in the reason.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gym_nntrack import limits
from gym_nntrack.certify.backends.base import Backend, Problem
from gym_nntrack.certify.certificate import (
    PAPER_RULE_STATUS,
    PAPER_RULE_WARNING,
    Certificate,
    CertificateError,
)
from gym_nntrack.certify.lmi import LMISolution, LMIStructure, _gamma, region_error_bound, region_slack
from gym_nntrack.certify.sectors import Sectors
from gym_nntrack.certify.theorems import Theorem
from gym_nntrack.certify.verify import check, farkas_evidence

__all__ = ["Attempt", "LADDER", "LOWRANK_EXTRA", "STOP_AFTER_INFEASIBLE", "ladder", "solve_once", "repair"]


@dataclass(frozen=True)
class Attempt:
    """One rung of the retry ladder :data:`LADDER`: how a solve is attempted.

    Attributes
    ----------
    scaled : solve in scaled variables (Clarabel's equilibration of the direct assembly)
    margin : factor on the LMI margin ``eps`` (more head-room for the independent check)
    recenter : re-centring slack (objective within this fraction of the optimum, largest extra
        margin), or None
    settings : extra Clarabel settings of this rung (the caller's ``solver_options`` override them)
    """

    scaled: bool
    margin: float = 1.0
    recenter: float | None = None
    settings: Mapping[str, float] = field(default_factory=dict)

    def describe(self, eps: float) -> str:
        """``"scaled eps=1e-06 re-centred max_step_fraction=0.95"``: the rung in a reason."""
        how = f"{'scaled' if self.scaled else 'unscaled'} eps={eps:g}{' re-centred' if self.recenter else ''}"
        return how + "".join(f" {k}={v:g}" for k, v in self.settings.items())


#: solve attempts: numerically hard instances get shorter steps, a re-centred point, the other
#: scaling and more head-room; every attempt is verified independently
LADDER: tuple[Attempt, ...] = (
    Attempt(scaled=True),
    Attempt(scaled=False),
    Attempt(scaled=True, settings={"max_step_fraction": 0.95}),
    Attempt(scaled=True, recenter=1e-3),
    Attempt(scaled=False, recenter=1e-3),
    Attempt(scaled=True, margin=30.0, recenter=1e-3),
)
#: the extra rung of a backend without re-centring step (lowrank): a larger margin (its
#: multipliers, and so the floating-point error bound of the check, are larger than Clarabel's)
LOWRANK_EXTRA = Attempt(scaled=True, margin=300.0)


#: why the ladder stops at a solver's "infeasible" claim (docs/design.md section 3.8)
STOP_AFTER_INFEASIBLE = (
    "ladder stopped at the solver's infeasibility claim: the later rungs solve the same LMIs in "
    "other units or with larger margins (subsets of this feasible set), so none can certify if the "
    "claim is right; the claim itself is not verified, hence not_certified, not infeasible"
)


def ladder(backend: Backend) -> tuple[Attempt, ...]:
    """The rungs ``backend`` runs: :data:`LADDER`, without re-centring step one more
    (:data:`LOWRANK_EXTRA`) and each ``(scaled, margin)`` once (the other rungs would repeat a solve)."""
    if backend.recentres:
        return LADDER
    seen: set[tuple[bool, float]] = set()
    out = []
    for rung in (*LADDER, LOWRANK_EXTRA):
        if (rung.scaled, rung.margin) not in seen:
            seen.add((rung.scaled, rung.margin))
            out.append(rung)
    return tuple(out)


@dataclass
class _Run:
    """What the rungs of one :func:`solve_once` left: their outcomes and the best drafts."""

    fields: dict[str, Any]
    failures: list[str] = field(default_factory=list)
    fallback: Certificate | None = None
    last: Certificate | None = None
    farkas_tried: bool = False
    #: why the ladder stopped before its last rung (None: it did not)
    stopped: str | None = None

    def fail(self, label: str, info: dict[str, Any] | None = None, eps: float = 0.0) -> None:
        self.failures.append(label)
        if info is not None:
            self.last = self.last or Certificate(
                status="not_certified", reason="", solver=info, eps=eps, **self.fields
            )

    def result(self) -> Certificate:
        summary = "; ".join(self.failures + ([self.stopped] if self.stopped else []))
        if self.fallback is not None:
            return dataclasses.replace(
                self.fallback,
                reason="no solve was optimal; the inexact solution passes the independent checks but an "
                f"inexact solve is not labelled certified (not optimal) [{summary}]",
                fingerprint="",
            )
        assert self.last is not None
        return dataclasses.replace(self.last, reason=f"not certified: {summary}", fingerprint="")


def solve_once(
    prob: Problem,
    backend: Backend,
    label: str,
    sec: Sectors,
    d: np.ndarray | None,
    base: dict[str, Any],
    eps: float,
    opts: Mapping[str, Any],
    q_min: float | None = None,
) -> Certificate:
    """One certificate for one ``d`` and its sectors: run the ladder until a rung is certified.

    ``label`` is recorded as ``solver["backend"]``; ``base`` holds the certificate's fields
    (theorem, plant, network, references, ...); ``q_min`` (sound-tight Thm 3) imposes
    ``Q >= q_min I``.
    """
    fields = dict(alpha=sec.alpha, beta=sec.beta, v_lo=sec.v_lo, v_hi=sec.v_hi, d=d, **base)
    run = _Run(fields)
    for attempt, rung in enumerate(ladder(backend), 1):
        if limits.expired():
            run.fail(limits.TIME_LIMIT_REASON, {}, float(eps))
            break
        cert = _rung(prob, backend, label, sec, d, eps, opts, q_min, attempt, rung, run)
        if cert is not None:
            return cert
        if run.stopped:
            break
    return run.result()


def _rung(
    prob: Problem,
    backend: Backend,
    label: str,
    sec: Sectors,
    d: np.ndarray | None,
    eps: float,
    opts: Mapping[str, Any],
    q_min: float | None,
    attempt: int,
    rung: Attempt,
    run: _Run,
) -> Certificate | None:
    """Solve, repair and verify one rung; a final certificate, or None (``run`` records why)."""
    base = run.fields
    rung_opts = backend.options(rung, opts)
    sol = prob.solve(
        sec, d, objective=base["objective"], eps=float(eps) * rung.margin, q_weight=base["q_weight"],
        q_min=q_min, scale=rung.scaled, recenter=rung.recenter, **rung_opts,
    )  # fmt: skip
    # lowrank: the margin raised during the solve to the check's float-error bound
    cur_eps = max(float(eps) * rung.margin, float(sol.solver.get("margin", float(eps) * rung.margin)))
    info = dict(sol.solver, backend=label, eps=cur_eps, build_time_s=prob.build_time_s, attempt=attempt)
    if backend.recentres:
        info["settings"] = {k: v for k, v in rung_opts.items() if isinstance(v, (int, float, str, bool))}
    how = f"{rung.describe(cur_eps)}: {sol.status}" + (
        f" ({sol.solver['error']})" if sol.solver.get("error") else ""
    )
    if sol.status in ("infeasible", "infeasible_inaccurate"):
        # the solve's own dual ray starts the Farkas search when it solved that search's problem
        # (scaled, the margin eps): benchmarks/results_scaling.md, session 7
        ray = sol.dual_ray if rung.scaled and rung.margin == 1.0 else None
        return _infeasible(prob, sec, d, eps, label, sol, info, how, run, ray)
    if sol.P is None or sol.lam is None:
        run.fail(f"{how} without a solution", info, cur_eps)
        return None
    P, Q, lam = repair(prob, sol, d)
    draft = Certificate(
        status="not_certified", reason="", P=P, Q=Q, lam=lam, solver=info, eps=cur_eps, **base
    )
    run.last = draft
    try:
        margins = check(draft)
    except CertificateError as exc:
        run.failures.append(f"{how}, verification failed: {exc}")
        return None
    if sol.status != "optimal":
        run.failures.append(f"{how} (passes the independent checks)")
        run.fallback = run.fallback or dataclasses.replace(draft, margins=margins, fingerprint="")
        return None
    name = Theorem.parse(base["theorem"]).label
    paper = base["theorem"] == Theorem.REFERENCE_SET and base["sectors"] == "paper"
    earlier = f" (attempt {attempt}; earlier: {'; '.join(run.failures)})" if run.failures else ""
    return dataclasses.replace(
        draft,
        status=PAPER_RULE_STATUS if paper else "certified",
        reason=f"{name} LMIs solved ({label}: optimal) and verified independently{earlier}"
        + (f". {PAPER_RULE_WARNING}" if paper else ""),
        margins=margins,
        fingerprint="",
    )


def _infeasible(
    prob: Problem,
    sec: Sectors,
    d: np.ndarray | None,
    eps: float,
    label: str,
    sol: LMISolution,
    info: dict[str, Any],
    how: str,
    run: _Run,
    ray: Any = None,
) -> Certificate | None:
    """A solver's "infeasible": ``"infeasible"`` only with a dual (Farkas) certificate that the
    independent check accepts (tried once per :func:`solve_once`); otherwise the solver's word is
    just "not certified", and after a plain ``"infeasible"`` (not ``"infeasible_inaccurate"``) the
    ladder stops (:data:`STOP_AFTER_INFEASIBLE`; measured on lqr-pendulum 2x128 at d = 0.02: all
    four lowrank rungs said "infeasible", 43 s in all, benchmarks/results_scaling.md)."""
    if not run.farkas_tried:
        run.farkas_tried = True
        evidence = farkas_evidence(prob.structure, sec, d, float(eps), ray)
        if isinstance(evidence, dict):
            name = Theorem.parse(run.fields["theorem"]).label
            return Certificate(
                status="infeasible",
                reason=f"the LMIs of {name} are infeasible for these sectors: {evidence['claim']} "
                f"(solver {label}: {sol.status}; dual certificate verified independently)",
                solver=dict(info, farkas=evidence),
                eps=float(eps),
                margins=dict(evidence["margins"]),
                **run.fields,
            )
        how += f", no verified dual certificate ({evidence}{_linear_note(prob.structure, sec)})"
    run.fail(how, info, float(info["eps"]))
    if sol.status == "infeasible":
        run.stopped = STOP_AFTER_INFEASIBLE
    return None


def _linear_note(structure: LMIStructure, sec: Sectors) -> str:
    """Why no dual may pass on some multipliers: neurons nearly linear on their box.

    With ``g = beta_j - alpha_j``, ``c_lam_j = 2 u_a' X u_b`` and ``u_b = u_a - g Rv_j'``, so for
    ``X >= 0`` it is at least ``-g^2 (Rv X Rv')_jj / 2``, while the check's rounding bound is at
    least ``8 gamma_(N+4) |alpha_j beta_j| (Rv X Rv')_jj`` (its ``alpha beta`` term alone): if
    ``g^2 < 16 gamma_(N+4) |alpha_j beta_j|`` the bound exceeds the largest margin that
    multiplier can have (docs/design.md section 3.8). Empty when no neuron is that close.
    """
    a, b = np.asarray(sec.alpha), np.asarray(sec.beta)
    lin = (b - a) ** 2 < 16.0 * _gamma(structure.n_xt + structure.n + 4) * np.abs(a * b)
    k = int(np.sum(lin))
    if k == 0:
        return ""
    return (
        f"; {k} of {a.size} neurons are linear on their boxes to rounding "
        "((beta - alpha)^2 < 16 gamma |alpha beta|): the check's rounding bound exceeds any margin "
        "their multipliers' dual coefficients can have"
    )


def repair(prob: Problem, sol: LMISolution, d: np.ndarray | None) -> tuple[Any, Any, Any]:
    """Clip tiny negative multipliers and rescale ``(P, Q, Lambda)`` into the region constraints.

    The main LMI is homogeneous in ``(P, Lambda)``, so ``c (P, Q, Lambda)`` with ``c >= 1``
    keeps it negative definite and shrinks the ellipsoid; used only to absorb the
    solver's small relative infeasibility of the region blocks (``c <= 1.01``; any ``c >= 1`` is
    sound, it only gives away up to 1 % of the ellipse).
    """
    assert sol.P is not None and sol.lam is not None
    P = 0.5 * (sol.P + sol.P.T)
    Q = None if sol.Q is None else 0.5 * (sol.Q + sol.Q.T)
    lam = np.maximum(sol.lam, 0.0)
    s = prob.structure
    if s.H is None or d is None:
        return P, Q, lam
    try:
        ratio = float(region_slack(s, P, Q, d).max())
    except np.linalg.LinAlgError:
        return P, Q, lam
    # a little inside what the check accepts: ratio * (1 + its float-error bound) <= 1
    target = (1.0 - 1e-9) / (1.0 + min(region_error_bound(s, P, Q), 1e-3))
    if target < ratio <= 1.01:
        c = ratio / target
        P, lam = P * c, lam * c
        Q = None if Q is None else Q * c
    return P, Q, lam
