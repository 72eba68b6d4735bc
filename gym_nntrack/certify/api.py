"""``certify``: solve the LMIs of Thm 1/2/3 and return a verified :class:`Certificate`.

The flow (docs/design.md section 3), one module per step:

1. :class:`CertifyOptions` -- the keyword arguments, checked;
2. :func:`gym_nntrack.certify.theorems.setup` -- the steady state, the sector rule and ``d`` of
   the theorem (:mod:`~gym_nntrack.certify.sectors` computes the sectors);
3. :func:`gym_nntrack.certify.backends.problem` -- the SDP on the matrices of
   :func:`gym_nntrack.certify.lmi.lmi_structure`, built once per network, loop and backend;
4. :func:`gym_nntrack.certify.search.optimize_d_search` / :func:`~gym_nntrack.certify.search.rho_search`
   -- the optional searches over ``d`` and the Thm 3 reference ball;
5. :func:`gym_nntrack.certify.attempts.solve_once` -- the retry ladder, every result checked
   by :meth:`Certificate.verify` (numpy, floating-point error bounds; an ``"infeasible"``
   verdict only with a dual certificate checked by :mod:`gym_nntrack.certify.verify`).

Backends (``solver=``): ``"auto"`` (default: ``"clarabel"`` up to :data:`AUTO_LOWRANK_ABOVE`
LMI rows, ``"lowrank"`` above), ``"clarabel"``, ``"cvxpy"`` and ``"lowrank"``
(:mod:`gym_nntrack.certify.backends`); ``objective="logdet"`` uses the cvxpy problem's
majorisation-minimisation, except on ``"lowrank"`` (its own, on the factored data). BLAS runs
single-threaded inside (:func:`gym_nntrack.sdp.blas_limited`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from gym_nntrack import limits
from gym_nntrack.certify.attempts import solve_once
from gym_nntrack.certify.backends import Backend, Problem, blas_limited, get_backend, problem
from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.certify.lmi import DEFAULT_EPS, OBJECTIVES
from gym_nntrack.certify.search import d_score, optimize_d_search, rho_search
from gym_nntrack.certify.theorems import Theorem, TheoremSetup, check_choices, setup
from gym_nntrack.model.loop import TrackingLoop, input_maps
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, as_plant, pendulum

__all__ = [
    "certify",
    "CertifyOptions",
    "infer_input_maps",
    "SECTOR_CHOICES",
    "DEFAULT_SOLVER",
    "AUTO_LOWRANK_ABOVE",
]

SECTOR_CHOICES = ("sound", "paper", "sound-tight")
#: ``solver="auto"`` (the default): "clarabel" while the main LMI has at most this many rows
#: (``n_xt +`` neurons), "lowrank" above. Measured (benchmarks/bench_certify.py, bench_scaling.py):
#: 2x5 (13 rows) Clarabel 16 ms vs lowrank 33 ms; 2x16 (35 rows) Clarabel 0.58 s vs lowrank
#: 53 ms; 2x32 (67 rows) Clarabel 86 s (4 attempts, 0.5 GB) vs lowrank 0.3 s
AUTO_LOWRANK_ABOVE = 24
#: Clarabel on the direct assembly: same statuses and trace P (within 1e-4 relative) as "cvxpy"
#: on the test suite, 2-4x faster; chosen by "auto" for every network of the paper's size
DEFAULT_SOLVER = "clarabel"


@dataclass(frozen=True)
class CertifyOptions:
    """The options of :func:`certify` (its keyword arguments, same names and meanings), checked
    on construction: an unknown choice or a bad number raises a one-line ``ValueError``."""

    d: ArrayLike | None = None
    reference: ArrayLike | None = None
    r_nom: ArrayLike | None = None
    integrator: bool = True
    sectors: str = "sound"
    objective: str = "trace"
    plant: Plant | None = None
    k_xi: ArrayLike = 1.0
    optimize_d: bool | str = False
    q_weight: float = 1.0
    eps: float = DEFAULT_EPS
    solver: str = "auto"
    solver_options: dict[str, Any] | None = None
    time_limit: float | None = None
    memory_budget: float | None = None

    def __post_init__(self) -> None:
        if self.sectors not in SECTOR_CHOICES:
            raise ValueError(f"unknown sectors {self.sectors!r}; use 'sound', 'paper' or 'sound-tight'")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {self.objective!r}; use one of {', '.join(OBJECTIVES)}")
        if self.solver != "auto":
            get_backend(self.solver)
        elif self.solver_options:
            raise ValueError("solver_options need an explicit solver= ('auto' picks the backend by size)")
        eps, q = self.eps, self.q_weight
        if not (np.isfinite(eps) and eps > 0) or not (np.isfinite(q) and q >= 0):
            raise ValueError("eps must be positive and q_weight non-negative")


@blas_limited
def certify(
    network: Network,
    theorem: str = "local",
    d: ArrayLike | None = None,
    reference: ArrayLike | None = None,
    r_nom: ArrayLike | None = None,
    integrator: bool = True,
    sectors: str = "sound",
    objective: str = "trace",
    plant: Plant | None = None,
    k_xi: ArrayLike = 1.0,
    optimize_d: bool | str = False,
    *,
    q_weight: float = 1.0,
    eps: float = DEFAULT_EPS,
    solver: str = "auto",
    solver_options: dict[str, Any] | None = None,
    time_limit: float | None = None,
    memory_budget: float | None = None,
) -> Certificate:
    """Certify a network controller with Thm 1, 2 or 3 of the paper.

    Parameters
    ----------
    network : Network
        Without input maps they are inferred from its input size (:func:`infer_input_maps`).
    theorem : {"global", "local", "reference-set"}
        Thm 1 (global sectors, every reference), Thm 2 (local sectors, one reference ``r``),
        Thm 3 (a set of references around ``r_nom``; needs the integrator).
    d : float or (n_1,) array, optional
        First-layer half-widths; default :data:`DEFAULT_D` (0.345, the paper's). With
        ``optimize_d`` it is the start of the search. Ignored by Thm 1.
    reference : float or (n_r,) array, optional
        Thm 2 reference (default 0); in regulation mode the reference input of the network.
    r_nom : float or (n_r,) array, optional
        Thm 3 nominal reference (default 0).
    integrator : bool
        False: regulation loop ``x+ = A x + B kappa(x, r)`` about its numerically found
        equilibrium (Yin et al.'s setting; Thm 1 and Thm 2 only).
    sectors : {"sound", "paper", "sound-tight"}
        Thm 3 only: ``"sound"`` (default) uses the slope range over each box, valid about every
        steady state of the certified set; ``"paper"`` the chords about ``v*(r_nom)`` as printed
        (not sound for ``r != r_nom``; labelled ``"paper"`` in the certificate);
        ``"sound-tight"`` chords between the box and the steady states of a reference ball
        ``|r - r_nom| <= rho`` with ``Q >= I / rho^2`` imposed and ``rho`` searched (sound and
        tighter; several solves). Thm 2 chords about its own steady state are sound either way
        (labelled ``"sound"``).
    objective : {"trace", "logdet", "range"}
        ``trace`` P (+ ``q_weight`` trace Q): the paper's; ``logdet``: maximum volume, by
        majorisation-minimisation (weighted-trace SDPs) on the cvxpy problem, or on the factored
        data when the backend is ``"lowrank"`` (which ``"auto"`` picks above
        :data:`AUTO_LOWRANK_ABOVE` LMI rows);
        ``range`` (Thm 3): favour the reference range (docs/design.md section 5).
    plant : Plant, optional
        Default :func:`gym_nntrack.pendulum`.
    k_xi : float or (n_r, n_r) array
        Integrator gain.
    optimize_d : bool or {"volume", "range", "union"}
        Search ``d`` for the largest certified set (module docstring): ``True`` with the
        theorem's default score (Thm 2 ``"volume"``, Thm 3 ``"range"``), or a score by name
        (Thm 3 also ``"union"``: the volume of the union of the ellipses). Thm 1 has no ``d``.
    q_weight : float
        Weight of ``trace Q`` in the Thm 3 ``trace`` objective (1 = the paper's).
    eps : float
        Margin of the strict LMIs (increased automatically when the solver's accuracy does not
        reach it).
    solver : {"auto", "clarabel", "cvxpy", "lowrank"}
        ``"auto"`` (default): ``"clarabel"`` while the main LMI has at most
        :data:`AUTO_LOWRANK_ABOVE` rows (every network of the paper's size), ``"lowrank"``
        above, where Clarabel's dense PSD scaling blocks cost seconds to minutes and GBs
        (``solver["selected_by"] = "auto"`` records the choice). A Clarabel result that is
        ``not_certified`` is retried once on ``"lowrank"`` (``solver["first_attempt"]`` keeps
        Clarabel's reason).
        ``"clarabel"``: the conic form assembled directly and solved by Clarabel
        (:mod:`gym_nntrack.certify.backends.clarabel`, no cvxpy); ``"cvxpy"``: the cvxpy problem
        (:mod:`gym_nntrack.certify.backends.cvxpy`) solved by Clarabel; ``"lowrank"``: the primal-dual
        method on the factored data (:mod:`gym_nntrack.certify.backends.lowrank`). The ``logdet``
        objective runs on the cvxpy problem unless the backend is ``"cvxpy"`` or ``"lowrank"``
        (the backend's label says so). Every result goes through the same independent
        verification; only an ``optimal`` (lowrank: converged) solve that verifies is certified.
    solver_options : dict, optional
        Clarabel settings (``"clarabel"``), ``cvxpy.Problem.solve`` keywords (``"cvxpy"``) or
        :func:`gym_nntrack.sdp.solve_lowrank` keywords (``"lowrank"``); they need an explicit
        ``solver`` (not ``"auto"``).
    time_limit : float, optional
        Wall-clock limit in seconds (:mod:`gym_nntrack.limits`): when it passes the result is
        ``"not_certified"`` with a reason starting ``"time limit"``.
    memory_budget : float, optional
        Bytes (default :data:`gym_nntrack.limits.DEFAULT_MEMORY_BUDGET`, 4 GiB): a network
        whose estimated peak memory is above it is refused before anything is allocated.

    Returns
    -------
    Certificate
        Status ``"certified"`` (verified), ``"infeasible"`` (a verified dual certificate, see
        :meth:`Certificate.verify_infeasibility`) or ``"not_certified"`` with the reason.

    Raises
    ------
    ValueError
        Bad arguments, a plant without offset-free steady state, no regulation equilibrium,
        a network that does not fit the plant, an estimated memory above ``memory_budget``
        (:class:`gym_nntrack.limits.ResourceLimitError`).
    """
    options = CertifyOptions(
        d, reference, r_nom, integrator, sectors, objective, plant, k_xi, optimize_d,
        q_weight, eps, solver, solver_options, time_limit, memory_budget,
    )  # fmt: skip
    with limits.deadline(time_limit):
        cert = _certify_with_fallback(network, Theorem.parse(theorem), options)
        timed_out = limits.expired()
    if timed_out and cert.status == "not_certified":
        cert = dataclasses.replace(
            cert,
            status="not_certified",
            reason=f"{limits.TIME_LIMIT_REASON} of {float(time_limit):g} s reached after {cert.time_s:.3g} s "
            f"({cert.reason})",
            fingerprint="",
        )
    return cert


@functools.cache
def _default_plant() -> Plant:
    """The pendulum, discretised once (``c2d`` costs more than a 2x5 solve)."""
    return pendulum()


def infer_input_maps(network: Network, plant: Plant) -> Network:
    """Give ``network`` input maps from its input size when it has none.

    ``n_in == n_x``: state feedback ``w0 = x``; ``n_in == n_x + n_r``: ``w0 = [x; r]``;
    ``n_in == n_r``: output error ``w0 = r - y`` (:func:`gym_nntrack.model.loop.input_maps`).

    Raises
    ------
    ValueError
        When the size matches none of them, or more than one (set ``Hx``, ``Hr`` explicitly).
    """
    if network.has_input_maps:
        return network
    n_x, n_r = plant.n_x, plant.n_r
    modes = [
        m
        for m, k in (("state", n_x), ("state_reference", n_x + n_r), ("output_error", n_r))
        if k == network.n_in
    ]
    if not modes:
        raise ValueError(
            f"the network takes {network.n_in} inputs; the plant has n_x = {n_x}, n_r = {n_r}, so it is "
            f"neither state ({n_x}), state+reference ({n_x + n_r}) nor output-error ({n_r}) feedback; "
            "give it input maps Hx, Hr"
        )
    if len(modes) > 1:
        raise ValueError(
            f"the network input size {network.n_in} is ambiguous ({' or '.join(modes)}); "
            "set Hx, Hr with Network.with_input_maps"
        )
    return network.with_input_maps(*input_maps(plant, modes[0]))  # type: ignore[arg-type]


def _certify_with_fallback(network: Network, theorem: Theorem, opts: CertifyOptions) -> Certificate:
    """:func:`_certify`; with ``solver="auto"``, a Clarabel result that is ``not_certified``
    is retried once on ``"lowrank"`` within the same deadline.

    Clarabel can report ``optimal`` at a point whose main LMI is far from negative definite
    (e.g. largest eigenvalue +0.255 on a 5x5 LQR imitation at d = 0.025, every margin
    attempt alike), where the barrier method certifies at its first attempt: 7 of 72 small
    generated instances (benchmarks/results_scaling.md, session 7), none the other way. The
    retry's certificate is returned when it is certified or a verified ``infeasible``;
    otherwise the first one, its reason naming both. The independent verification is the
    same for both backends, so the retry can only turn a ``not_certified`` into a checked
    verdict.
    """
    cert = _certify(network, theorem, opts)
    on_clarabel = opts.solver == "auto" and cert.solver.get("backend") == DEFAULT_SOLVER
    if not on_clarabel or cert.status != "not_certified" or limits.expired():
        return cert
    retry = _certify(network, theorem, dataclasses.replace(opts, solver="lowrank"))
    retry.time_s += cert.time_s
    if retry.status != "not_certified":
        retry.solver["selected_by"] = "auto (lowrank after clarabel was not certified)"
        retry.solver["first_attempt"] = {"backend": DEFAULT_SOLVER, "reason": cert.reason}
        return retry
    return dataclasses.replace(
        cert,
        reason=f"{cert.reason}; retried on lowrank: {retry.reason}",
        time_s=retry.time_s,
    )


def _certify(network: Network, theorem: Theorem, opts: CertifyOptions) -> Certificate:
    """:func:`certify` inside its deadline: check, set up the theorem, build, search, solve."""
    t_start = time.perf_counter()
    check_choices(theorem, opts.sectors, opts.objective, opts.integrator)
    score = d_score(opts.optimize_d, theorem)
    if not isinstance(network, Network):
        raise TypeError(f"network must be a gym_nntrack.Network, got {type(network).__name__}")
    plant = as_plant(_default_plant() if opts.plant is None else opts.plant)  # or a discrete StateSpace
    if score == "union" and plant.n_r != 1:
        raise ValueError(
            f"d score 'union' needs a scalar reference (n_r = 1); this plant has n_r = {plant.n_r}"
        )
    net = infer_input_maps(network, plant)
    loop = TrackingLoop(plant, opts.k_xi, integrator=opts.integrator)
    backend, label = _backend(opts, loop.n_xt + net.n_neurons)
    limits.check_memory(loop.n_xt, net.n_neurons, plant.n_r, theorem, backend.name, opts.memory_budget)
    prob = problem(net, loop, theorem, backend.name)
    ts = setup(theorem, net, loop, d=opts.d, reference=opts.reference, r_nom=opts.r_nom, sectors=opts.sectors)
    base = dict(
        theorem=theorem, plant=plant, network=net, k_xi=loop.k_xi, integrator=bool(opts.integrator),
        reference=ts.reference, r_nom=ts.r_nom, x_star=ts.x_star, sectors=ts.rule,
        objective=opts.objective, q_weight=float(opts.q_weight),
    )  # fmt: skip
    # logdet routed to the cvxpy problem: its majorisation-minimisation takes no solver_options
    solve_opts = dict(opts.solver_options or {}) if label == backend.label else {}
    cert = _Solves(prob, backend, label, ts, net, base, opts.eps, solve_opts).run(score)
    if opts.solver == "auto":
        cert.solver["selected_by"] = "auto"
    cert.time_s = time.perf_counter() - t_start
    return cert


def _backend(opts: CertifyOptions, n_rows: int) -> tuple[Backend, str]:
    """The backend of ``opts.solver`` (``"auto"``: by the main LMI's ``n_rows``) and its label;
    ``objective="logdet"`` runs on the cvxpy problem unless the choice is cvxpy or lowrank
    (the fast path's own majorisation-minimisation; the label says so)."""
    name = opts.solver
    if name == "auto":
        name = DEFAULT_SOLVER if n_rows <= AUTO_LOWRANK_ABOVE else "lowrank"
    if opts.objective == "logdet" and name not in ("cvxpy", "lowrank"):
        backend = get_backend("cvxpy")
        return backend, f"{backend.label} (logdet routed from {name})"
    backend = get_backend(name)
    return backend, backend.label


@dataclass(frozen=True)
class _Solves:
    """The solves of one :func:`certify` call: one compiled problem, one theorem setup."""

    prob: Problem
    backend: Backend
    label: str
    ts: TheoremSetup
    net: Network
    base: dict[str, Any]
    eps: float
    opts: dict[str, Any]

    def at(self, d: np.ndarray | None, rule: str | None = None) -> Certificate:
        """The certificate at ``d`` with the setup's sector rule (or ``rule``)."""
        base = self.base if rule is None else dict(self.base, sectors=rule)
        sec = self.ts.sectors(self.net, d, rule=rule)
        return solve_once(self.prob, self.backend, self.label, sec, d, base, self.eps, self.opts)

    def ball(self, d: np.ndarray, rho: float) -> Certificate:
        """Sound-tight Thm 3 at ``d``: chords of the reference ball ``rho``, ``Q >= (1 + 1e-6) / rho^2 I``."""
        sec = self.ts.sectors(self.net, d, rho=rho)
        base = dict(self.base, rho=float(rho))
        q_min = (1.0 + 1e-6) / rho**2
        return solve_once(self.prob, self.backend, self.label, sec, d, base, self.eps, self.opts, q_min)

    def run(self, score: str | None) -> Certificate:
        """Search ``d`` (with ``score``), then the reference ball (sound-tight), then solve."""
        d, report = self.ts.d, None
        tight = self.ts.rule == "sound-tight"
        if score is not None:  # sound-tight: search d with the box rule, then the ball at the best d
            assert d is not None
            d, report = optimize_d_search(lambda dd: self.at(dd, "sound" if tight else None), d, score)
        if tight:
            assert d is not None
            best = d
            cert = rho_search(lambda: self.at(best, "sound"), lambda rho: self.ball(best, rho))
        else:
            cert = self.at(d)
        if report is not None:
            cert.solver["d_search"] = report
        return cert
