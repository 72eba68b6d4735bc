"""``certify``: solve the LMIs of Thm 1/2/3 and return a verified :class:`Certificate`.

The flow (docs/design.md section 3): steady state -> boxes and sectors -> the parametrised SDP
(built once per network, loop and backend, cached) solved with a margin (``<= -eps I``) -> the
solver-independent checks of :meth:`Certificate.verify`. Only a solve with status ``optimal``
whose matrices pass every check is ``"certified"``; ``"infeasible"`` only with a dual (Farkas)
certificate that :func:`gym_nntrack.lmi.farkas_check` verifies (:func:`farkas_evidence`, stored
in ``certificate.solver["farkas"]``), otherwise ``"not_certified"`` with the reason. BLAS runs
single-threaded inside (:func:`gym_nntrack.sdp.blas_limited`). Backends (``solver=``): ``"auto"``
(default: ``"clarabel"`` up to :data:`AUTO_LOWRANK_ABOVE` LMI rows, ``"lowrank"`` above),
``"clarabel"`` (:class:`gym_nntrack.sdp.StructureSDP`, Clarabel's conic form assembled once,
no cvxpy), ``"cvxpy"`` (:class:`gym_nntrack.lmi.LMIProblem`, compiled by cvxpy, Clarabel) and
``"lowrank"`` (:func:`gym_nntrack.sdp.solve_lowrank`); ``objective="logdet"`` runs the
majorisation-minimisation on the cvxpy problem, except on ``"lowrank"`` (the fast path's own).

Region-of-attraction optimisation (the paper's future work): with ``optimize_d`` a search over
``d`` -- a common scale first, then per first-layer neuron -- re-solves the same compiled
problem and keeps the ``d`` with the largest certified set, measured by a score
(:data:`D_SCORES`): ``"volume"`` of ``E_P`` (Thm 2, ``-log det P / 2``; the default for Thm 2),
``"range"``, the reference range (Thm 3, ``sum log`` of the half-widths; the default for Thm 3),
or ``"union"``, the volume of the union of the Thm 3 ellipses over the certified references
(:meth:`Certificate.state_volume`; scalar references; a seeded Monte Carlo estimate whose
~1.5 % noise varies with ``d``, so a reported union gain below about 1.05 is within it).
The gain over the starting ``d`` is recorded in ``certificate.solver["d_search"]``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from gym_nntrack import limits
from gym_nntrack.bounds import Sectors, certificate_sectors
from gym_nntrack.certificate import PAPER_RULE_STATUS, PAPER_RULE_WARNING, Certificate, CertificateError
from gym_nntrack.lmi import (
    DEFAULT_EPS,
    OBJECTIVES,
    LMIProblem,
    LMISolution,
    LMIStructure,
    Theorem,
    farkas_check,
    lmi_structure,
    region_error_bound,
    region_slack,
)
from gym_nntrack.loop import NoEquilibriumError, TrackingLoop, input_maps
from gym_nntrack.network import Network
from gym_nntrack.plant import Plant, as_plant, pendulum
from gym_nntrack.sdp import StructureSDP, blas_limited, farkas_dual

__all__ = [
    "certify",
    "infer_input_maps",
    "DEFAULT_D",
    "SECTOR_CHOICES",
    "SOLVERS",
    "DEFAULT_SOLVER",
    "AUTO_LOWRANK_ABOVE",
    "Attempt",
    "LADDER",
    "optimize_d_search",
    "D_SCORES",
]

#: default first-layer half-width (the paper's example, section 4: d_i = 0.345)
DEFAULT_D = 0.345
SECTOR_CHOICES = ("sound", "paper", "sound-tight")
#: scores of the d search per theorem (the first is the default of ``optimize_d=True``)
D_SCORES = {"local": ("volume",), "reference-set": ("range", "union")}
#: solver backends: the direct Clarabel assembly (:class:`gym_nntrack.sdp.StructureSDP`), the cvxpy
#: problem (:class:`gym_nntrack.lmi.LMIProblem`, Clarabel through cvxpy), the low-rank barrier method
SOLVERS = ("clarabel", "cvxpy", "lowrank")
#: ``solver="auto"`` (the default): "clarabel" while the main LMI has at most this many rows
#: (``n_xt +`` neurons), "lowrank" above. Measured (benchmarks/bench_certify.py, bench_scaling.py):
#: 2x5 (13 rows) Clarabel 16 ms vs lowrank 33 ms; 2x16 (35 rows) Clarabel 0.58 s vs lowrank
#: 53 ms; 2x32 (67 rows) Clarabel 86 s (4 attempts, 0.5 GB) vs lowrank 0.3 s
AUTO_LOWRANK_ABOVE = 24
#: Clarabel on the direct assembly: same statuses and trace P (within 1e-4 relative) as "cvxpy"
#: on the test suite, 2-4x faster; chosen by "auto" for every network of the paper's size
DEFAULT_SOLVER = "clarabel"
_CACHE: OrderedDict[tuple[Any, ...], LMIProblem | StructureSDP] = OrderedDict()
_CACHE_SIZE = 16
#: Clarabel tolerances of every attempt (clarabel and cvxpy backends): CVXOPT's defaults (1e-7)
#: instead of Clarabel's 1e-8, which its iterates often miss by a factor of 2-3 on these LMIs (the
#: primal residual jumps at the last step and the solve ends "AlmostSolved"). Feasibility is
#: decided by the independent verification, never by this tolerance; a 1e-7 relative gap
#: changes trace P by less than the digits reported
_CLARABEL_TOLERANCES: dict[str, float] = {"tol_feas": 1e-7, "tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7}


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
#: the extra rung of the lowrank backend (a larger margin, see :func:`_solve_once`)
LOWRANK_EXTRA = Attempt(scaled=True, margin=300.0)


@functools.cache
def _default_plant() -> Plant:
    """The pendulum, discretised once (``c2d`` costs more than a 2x5 solve)."""
    return pendulum()


def infer_input_maps(network: Network, plant: Plant) -> Network:
    """Give ``network`` input maps from its input size when it has none.

    ``n_in == n_x``: state feedback ``w0 = x``; ``n_in == n_x + n_r``: ``w0 = [x; r]``;
    ``n_in == n_r``: output error ``w0 = r - y`` (:func:`gym_nntrack.loop.input_maps`).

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


def _problem(
    network: Network, loop: TrackingLoop, theorem: str, solver: str = DEFAULT_SOLVER
) -> LMIProblem | StructureSDP:
    """The problem of one network, loop, theorem and backend, built once and cached."""
    key = (
        solver,
        network.sha256(),
        loop.plant.A.tobytes(),
        loop.plant.B.tobytes(),
        loop.plant.C.tobytes(),
        loop.k_xi.tobytes(),
        loop.integrator,
        theorem,
    )
    prob = _CACHE.get(key)
    if prob is None:
        structure = lmi_structure(network, loop, theorem)
        prob = LMIProblem(structure) if solver == "cvxpy" else StructureSDP(structure, solver)
        _CACHE[key] = prob
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return prob


def _vec(value: ArrayLike | None, n: int, name: str) -> np.ndarray | None:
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
        ``trace`` P (+ ``q_weight`` trace Q): the paper's; ``logdet``: maximum volume (on the
        cvxpy problem with Clarabel unless the solver is ``"lowrank"``, which "auto" picks above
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
        (``solver["selected_by"] = "auto"`` records the choice).
        ``"clarabel"``: the conic form assembled directly and solved by Clarabel
        (:class:`gym_nntrack.sdp.StructureSDP`, no cvxpy); ``"cvxpy"``: the cvxpy problem
        :class:`gym_nntrack.lmi.LMIProblem` solved by Clarabel; ``"lowrank"``: the barrier
        method on the factored data (:func:`gym_nntrack.sdp.solve_lowrank`). The ``logdet``
        objective (majorisation-minimisation) runs on the cvxpy problem for ``"clarabel"`` and
        ``"cvxpy"`` and on the factored data for ``"lowrank"``. Every result goes through the same independent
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
    with limits.deadline(time_limit):
        cert = _certify(
            network, theorem, d, reference, r_nom, integrator, sectors, objective, plant, k_xi,
            optimize_d, q_weight, eps, solver, solver_options, memory_budget,
        )  # fmt: skip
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


def _certify(  # noqa: C901 -- temporary: issue 14 splits it into per-theorem setup
    network: Network,
    theorem: str,
    d: ArrayLike | None,
    reference: ArrayLike | None,
    r_nom: ArrayLike | None,
    integrator: bool,
    sectors: str,
    objective: str,
    plant: Plant | None,
    k_xi: ArrayLike,
    optimize_d: bool | str,
    q_weight: float,
    eps: float,
    solver: str,
    solver_options: dict[str, Any] | None,
    memory_budget: float | None,
) -> Certificate:
    """:func:`certify` inside its deadline (arguments as there)."""
    t_start = time.perf_counter()
    theorem = Theorem.parse(theorem)
    if sectors not in SECTOR_CHOICES:
        raise ValueError(f"unknown sectors {sectors!r}; use 'sound', 'paper' or 'sound-tight'")
    if sectors == "sound-tight" and theorem != "reference-set":
        raise ValueError("sectors 'sound-tight' are for theorem='reference-set' (Thm 3)")
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; use one of {', '.join(OBJECTIVES)}")
    if objective == "range" and theorem != "reference-set":
        raise ValueError("objective 'range' needs theorem='reference-set'")
    if solver != "auto" and solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; use 'auto' or one of {', '.join(SOLVERS)}")
    if solver == "auto" and solver_options:
        raise ValueError("solver_options need an explicit solver= ('auto' picks the backend by size)")
    d_score = _d_score(optimize_d, theorem)
    if not isinstance(network, Network):
        raise TypeError(f"network must be a gym_nntrack.Network, got {type(network).__name__}")
    if not (np.isfinite(eps) and eps > 0) or not (np.isfinite(q_weight) and q_weight >= 0):
        raise ValueError("eps must be positive and q_weight non-negative")
    plant = _default_plant() if plant is None else plant
    plant = as_plant(plant)  # a Plant or a discrete control.StateSpace
    if not integrator and theorem == "reference-set":
        raise ValueError(
            "Thm 3 (reference-set) needs the integrator; regulation mode supports global and local"
        )
    if d_score == "union" and plant.n_r != 1:
        raise ValueError(
            f"d score 'union' needs a scalar reference (n_r = 1); this plant has n_r = {plant.n_r}"
        )
    net = infer_input_maps(network, plant)
    loop = TrackingLoop(plant, k_xi, integrator=integrator)
    auto = solver == "auto"
    if auto:
        solver = DEFAULT_SOLVER if loop.n_xt + net.n_neurons <= AUTO_LOWRANK_ABOVE else "lowrank"
    backend = "cvxpy" if objective == "logdet" and solver != "lowrank" else solver
    limits.check_memory(loop.n_xt, net.n_neurons, plant.n_r, theorem, backend, memory_budget)
    structure_problem = _problem(net, loop, theorem, backend)
    n_r = plant.n_r
    n1 = net.layer_sizes[0]

    ref = rnom = x_star = v_star = G_r = None
    d_vec = None
    if theorem != "global":
        d_vec = _vec(DEFAULT_D if d is None else d, n1, "d")
        assert d_vec is not None
        if np.any(d_vec <= 0):
            raise ValueError("d must be positive")
    if theorem == "local":
        ref = loop.reference(_vec(0.0 if reference is None else reference, n_r, "reference"))
        if ref.ndim != 1:
            raise ValueError(f"reference must have shape ({n_r},)")
        try:
            ss = loop.steady_state(ref, net)
        except NoEquilibriumError as exc:
            raise ValueError(f"regulation mode: {exc}") from exc
        x_star = ss.x
        v_star = ss.v
        rule = "sound"
    elif theorem == "reference-set":
        rnom = loop.reference(_vec(0.0 if r_nom is None else r_nom, n_r, "r_nom"))
        if rnom.ndim != 1:
            raise ValueError(f"r_nom must have shape ({n_r},)")
        ss = loop.steady_state(rnom, net)
        x_star = ss.x
        v_star = ss.v
        rule = sectors
        assert structure_problem.structure.H is not None
        G_r = structure_problem.structure.H[:, loop.n_xt :]
    else:
        rule = "global"

    def make_sectors(dd: np.ndarray | None, rho: float = 0.0) -> Sectors:
        return certificate_sectors(net, theorem, rule, v_star, dd, G_r, rho)

    base = dict(
        theorem=theorem,
        plant=plant,
        network=net,
        k_xi=loop.k_xi,
        integrator=bool(integrator),
        reference=ref,
        r_nom=rnom,
        x_star=x_star,
        sectors=rule,
        objective=objective,
        q_weight=float(q_weight),
    )
    opts = dict(solver_options or {})
    if backend != solver:  # logdet: the majorisation-minimisation of the cvxpy problem
        opts = {}
    label = {"clarabel": "clarabel", "cvxpy": "cvxpy+clarabel", "lowrank": "lowrank"}[backend]
    if backend != solver:
        label += f" (logdet routed from {solver})"
    solver = label
    search_report = None
    if d_score is not None:
        assert d_vec is not None
        search_sectors = make_sectors
        search_base = base
        if rule == "sound-tight":  # search d with the box rule, then the reference ball at the best d

            def search_sectors(dd: np.ndarray) -> Sectors:
                return certificate_sectors(net, theorem, "sound", v_star, dd)

            search_base = dict(base, sectors="sound")
        d_vec, search_report = optimize_d_search(
            lambda dd: _solve_once(structure_problem, search_sectors, dd, search_base, eps, solver, opts),
            d_vec,
            d_score,
        )
    if rule == "sound-tight":
        assert d_vec is not None
        cert = _rho_search(
            structure_problem,
            make_sectors,
            certificate_sectors(net, theorem, "sound", v_star, d_vec),
            d_vec,
            base,
            eps,
            solver,
            opts,
        )
    else:
        cert = _solve_once(structure_problem, make_sectors, d_vec, base, eps, solver, opts)
    if search_report is not None:
        cert.solver["d_search"] = search_report
    if auto:
        cert.solver["selected_by"] = "auto"
    cert.time_s = time.perf_counter() - t_start
    return cert


def _solve_once(  # noqa: C901 -- temporary: issue 14 splits certify by theorem and backend
    prob: LMIProblem,
    make_sectors: Callable[[np.ndarray], Sectors],
    d: np.ndarray | None,
    base: dict[str, Any],
    eps: float,
    solver: str,
    opts: dict[str, Any],
    rho: float | None = None,
) -> Certificate:
    """One certificate for one ``d``: solve (raising the margin if needed), repair, verify.

    ``rho`` (sound-tight Thm 3 only): radius of the reference ball the sectors assume; the
    solve then imposes ``Q >= (1 + 1e-6) / rho^2 I``.
    """
    name = Theorem.parse(base["theorem"]).label
    cvxpy_solver = {"solver": "CLARABEL"} if isinstance(prob, LMIProblem) else {}
    if rho is not None:
        sec = make_sectors(d, rho)  # type: ignore[call-arg]
        base = dict(base, rho=float(rho))
        q_min = (1.0 + 1e-6) / rho**2
    else:
        sec = make_sectors(d) if d is not None else make_sectors(np.zeros(0))
        q_min = None
    sec_fields = dict(alpha=sec.alpha, beta=sec.beta, v_lo=sec.v_lo, v_hi=sec.v_hi, d=d)
    failures: list[str] = []
    fallback: Certificate | None = None
    last: Certificate | None = None
    tried: set[tuple[bool, float]] = set()
    farkas_tried = False
    ladder = LADDER
    if isinstance(prob, StructureSDP) and not prob.recentres:
        # no re-centring step: instead, one more attempt with a larger margin (its multipliers,
        # and so the floating-point error bound of the check, are larger than Clarabel's)
        ladder = LADDER + (LOWRANK_EXTRA,)
    lowrank = isinstance(prob, StructureSDP) and not prob.recentres
    for attempt, rung in enumerate(ladder):
        scaled, mult, recenter, settings = rung.scaled, rung.margin, rung.recenter, dict(rung.settings)
        if limits.expired():
            failures.append(limits.TIME_LIMIT_REASON)
            last = last or Certificate(
                status="not_certified", reason="", solver={}, eps=float(eps), **sec_fields, **base
            )
            break
        cur_eps = float(eps) * mult
        if lowrank:
            if (scaled, mult) in tried:
                continue  # no re-centring step or Clarabel settings: the same solve as before
            tried.add((scaled, mult))
            rung_opts = opts
        else:
            rung_opts = {**_CLARABEL_TOLERANCES, **settings, **opts}
            left = limits.remaining()
            if left is not None:
                rung_opts["time_limit"] = max(left, 1e-3)
        sol = prob.solve(
            sec,
            d,
            objective=base["objective"],
            eps=cur_eps,
            q_weight=base["q_weight"],
            q_min=q_min,
            scale=scaled,
            recenter=recenter,
            **cvxpy_solver,
            **rung_opts,
        )
        # lowrank: the margin raised during the solve to the check's float-error bound
        cur_eps = max(cur_eps, float(sol.solver.get("margin", cur_eps)))
        info = dict(
            sol.solver, backend=solver, eps=cur_eps, build_time_s=prob.build_time_s, attempt=attempt + 1
        )
        if not lowrank:
            info["settings"] = {k: v for k, v in rung_opts.items() if isinstance(v, (int, float, str, bool))}
        how = f"{'scaled' if scaled else 'unscaled'} eps={cur_eps:g}{' re-centred' if recenter else ''}"
        how += "".join(f" {k}={v:g}" for k, v in settings.items())
        label = f"{how}: {sol.status}"
        if sol.status in ("infeasible", "infeasible_inaccurate"):
            # "infeasible" only with a dual (Farkas) certificate that the independent check
            # accepts; otherwise the solver's word is just "not certified" (after the other attempts)
            if not farkas_tried:
                farkas_tried = True
                evidence = farkas_evidence(prob.structure, sec, d, float(eps))
                if isinstance(evidence, dict):
                    return Certificate(
                        status="infeasible",
                        reason=f"the LMIs of {name} are infeasible for these sectors: {evidence['claim']} "
                        f"(solver {solver}: {sol.status}; dual certificate verified independently)",
                        solver=dict(info, farkas=evidence),
                        eps=float(eps),
                        margins=dict(evidence["margins"]),
                        **sec_fields,
                        **base,
                    )
                label += f", no verified dual certificate ({evidence})"
            failures.append(label)
            last = last or Certificate(
                status="not_certified", reason="", solver=info, eps=cur_eps, **sec_fields, **base
            )
            continue
        if sol.P is None or sol.lam is None:
            failures.append(f"{label} without a solution")
            last = last or Certificate(
                status="not_certified", reason="", solver=info, eps=cur_eps, **sec_fields, **base
            )
            continue
        P, Q, lam = _repair(prob, sol, d)
        draft = Certificate(
            status="not_certified",
            reason="",
            P=P,
            Q=Q,
            lam=lam,
            solver=info,
            eps=cur_eps,
            **sec_fields,
            **base,
        )
        last = draft
        try:
            margins = draft._check()
        except CertificateError as exc:
            failures.append(f"{label}, verification failed: {exc}")
            continue
        if sol.status != "optimal":
            failures.append(f"{label} (passes the independent checks)")
            fallback = fallback or dataclasses.replace(draft, margins=margins, fingerprint="")
            continue
        paper = base["theorem"] == "reference-set" and base["sectors"] == "paper"
        return dataclasses.replace(
            draft,
            status=PAPER_RULE_STATUS if paper else "certified",
            reason=f"{name} LMIs solved ({solver}: optimal) and verified independently"
            + (f" (attempt {attempt + 1}; earlier: {'; '.join(failures)})" if failures else "")
            + (f". {PAPER_RULE_WARNING}" if paper else ""),
            margins=margins,
            fingerprint="",
        )
    summary = "; ".join(failures)
    if fallback is not None:
        return dataclasses.replace(
            fallback,
            reason="no solve was optimal; the inexact solution passes the independent checks but an "
            f"inexact solve is not labelled certified (not optimal) [{summary}]",
            fingerprint="",
        )
    assert last is not None
    return dataclasses.replace(last, reason=f"not certified: {summary}", fingerprint="")


def farkas_evidence(
    structure: LMIStructure, sec: Sectors, d: np.ndarray | None, eps: float
) -> dict[str, Any] | str:
    """A verified dual (Farkas) certificate that the LMIs have no solution, or why there is none.

    The problem is the one ``certify`` solves first (scaled: ``P_s = c P``, ``c = min d_j^2``,
    so that the region blocks read ``[[d_j^2 / c, h_j], [h_j', P_s]]``): no ``P_s >= p_min I``
    (``p_min = 1`` for Thm 1, ``eps`` otherwise), ``Lambda_s >= 0`` with main LMI
    ``<= -eps I``. :func:`gym_nntrack.sdp.farkas_dual` proposes the dual point and
    :func:`gym_nntrack.lmi.farkas_check` checks it with floating-point error bounds; only a
    checked point is returned (as ``{"X", "T", "scale", "eps", "p_min", "claim", "margins"}``,
    stored in ``certificate.solver["farkas"]`` and re-checked by
    :meth:`gym_nntrack.Certificate.verify_infeasibility`).
    """
    p_min = 1.0 if structure.theorem == "global" else float(eps)
    c = 1.0 if d is None or structure.H is None else float(np.min(d) ** 2)
    d_s = None if d is None or structure.H is None else np.asarray(d, dtype=np.float64) / np.sqrt(c)
    rows = None if structure.H is None else structure.H[:, : structure.n_xt]
    from gym_nntrack.sdp import _factored_problem

    pb = _factored_problem(
        structure.G, structure.Rv, sec.alpha, sec.beta, rows, d_s, float(eps), p_min, 1.0, 1.0
    )
    found = farkas_dual(pb)
    if found is None:
        return "the primal-dual method found no dual ray"
    duals, run = found
    X = _psd_part(duals[0])
    T = None
    if rows is not None:
        T = np.stack([_psd_part(duals[k]) for k in pb.meta["region_blocks"]])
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


def _rho_search(
    prob: LMIProblem,
    make_sectors: Callable[..., Sectors],
    box: Sectors,
    d: np.ndarray,
    base: dict[str, Any],
    eps: float,
    solver: str,
    opts: dict[str, Any],
) -> Certificate:
    """Sound-tight Thm 3: the largest reference ball ``rho`` whose tighter sectors certify.

    Starts from the box-rule certificate's radius (feasible for the tighter sectors too),
    grows ``rho`` by 1.3x while certified, then bisects 6 times; returns the certificate with
    the widest certified reference range. The search is recorded in ``solver["rho_search"]``.
    """
    t0 = time.perf_counter()
    start = _solve_once(prob, lambda dd: box, d, dict(base, sectors="sound"), eps, solver, opts)
    trials: list[tuple[float, Certificate]] = []

    def attempt(rho: float) -> Certificate:
        try:
            cert = _solve_once(prob, make_sectors, d, base, eps, solver, opts, rho=rho)
        except ValueError as exc:  # the ball misses the boxes
            cert = dataclasses.replace(start, status="not_certified", reason=str(exc), fingerprint="")
        trials.append((rho, cert))
        return cert

    def width(c: Certificate) -> float:
        return float(np.min(c.reference_range[1] - c.reference_range[0])) if c.certified else -np.inf

    if start.certified:
        assert start.Q is not None
        rho = 1.0 / np.sqrt(np.linalg.eigvalsh(start.Q).min())
    else:
        rho = 1e-3

    def binding(c: Certificate, r: float) -> bool:
        # the ball constraint is active: a larger ball may certify a wider range
        return c.certified and width(c) / 2 >= r * (1 - 1e-3)

    good, bad = None, None
    cert = attempt(rho)
    if not binding(cert, rho):
        rho *= 1.05
        cert = attempt(rho)
    while binding(cert, rho) and len(trials) < 20:
        good = rho
        rho *= 1.3
        cert = attempt(rho)
    if binding(cert, rho):
        good = rho
    else:
        bad = rho
    if good is not None and bad is not None:
        for _ in range(5):
            mid = np.sqrt(good * bad)
            if binding(attempt(mid), mid):
                good = mid
            else:
                bad = mid
    best = max(trials, key=lambda t: width(t[1]))[1]
    note = ""
    if start.certified and width(start) >= width(best):
        best = dataclasses.replace(
            start,
            reason=start.reason + "; the sound-tight search found no wider range, so this is the box-rule "
            "(sound) certificate",
            fingerprint="",
        )
        note = "box rule kept"
    best.solver["rho_search"] = {
        "rho_best": best.rho,
        "n_solves": len(trials) + 1,
        "box_rule_status": start.status,
        "box_rule_range": None if not start.certified else [a.tolist() for a in start.reference_range],
        "note": note,
        "time_s": time.perf_counter() - t0,
    }
    return best


def _repair(prob: LMIProblem, sol: LMISolution, d: np.ndarray | None) -> tuple[Any, Any, Any]:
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


def _d_score(optimize_d: bool | str, theorem: str) -> str | None:
    """The score of the d search asked for by ``optimize_d`` (None: no search)."""
    if isinstance(optimize_d, (bool, np.bool_)):
        if not optimize_d or theorem == "global":
            return None
        return D_SCORES[theorem][0]
    if not isinstance(optimize_d, str):
        raise TypeError(f"optimize_d must be a bool or a score name, got {type(optimize_d).__name__}")
    allowed = D_SCORES.get(theorem, ())
    if optimize_d not in allowed:
        known = sorted({x for v in D_SCORES.values() for x in v})
        if optimize_d not in known:
            raise ValueError(f"unknown d score {optimize_d!r}; use one of {', '.join(known)}")
        raise ValueError(
            f"d score {optimize_d!r} does not apply to theorem {theorem!r}"
            + (f" (use {', '.join(allowed)})" if allowed else " (Thm 1 has no d)")
        )
    return optimize_d


def _score(cert: Certificate, score: str) -> float:
    """Log size of the certified set: ``"volume"`` of E_P (Thm 2), ``"range"`` (log of the
    reference half-widths, Thm 3) or ``"union"`` (log volume of the union of the Thm 3 ellipses)."""
    if not cert.certified or cert.P is None:
        return -np.inf
    if score == "range":
        lo, hi = cert.reference_range
        return float(np.sum(np.log(0.5 * (hi - lo))))
    if score == "union":
        vol = cert.state_volume()
        return float(np.log(vol)) if vol > 0 else -np.inf
    sign, logdet = np.linalg.slogdet(cert.P)
    return -0.5 * float(logdet) if sign > 0 else -np.inf


def optimize_d_search(
    attempt: Callable[[np.ndarray], Certificate], d0: np.ndarray, score: str
) -> tuple[np.ndarray, dict[str, Any]]:
    """Search ``d``: common scale on a log grid, golden refinement, then per-neuron steps.

    Returns the best ``d`` and a report with the score (:data:`D_SCORES`) at ``d0`` and at the
    best ``d``, the gain factor (ratio of volumes, of reference ranges or of union volumes)
    and the number of solves. Every candidate is a full solve + verification of the one
    compiled problem.
    """
    t0 = time.perf_counter()
    evals: dict[bytes, float] = {}

    def f(dd: np.ndarray) -> float:
        key = np.round(dd, 12).tobytes()
        if key not in evals:
            try:
                evals[key] = _score(attempt(dd), score)
            except ValueError:
                evals[key] = -np.inf
        return evals[key]

    s0 = f(d0)
    scales = np.geomspace(0.05, 4.0, 15)
    vals = [f(d0 * s) for s in scales]
    best_i = int(np.argmax(vals))
    best_d, best = d0.copy(), s0
    if np.isfinite(vals[best_i]) and vals[best_i] > best:
        best_d, best = d0 * scales[best_i], vals[best_i]
    if np.isfinite(vals[best_i]):
        lo = np.log(scales[max(best_i - 1, 0)])
        hi = np.log(scales[min(best_i + 1, len(scales) - 1)])
        g = (np.sqrt(5) - 1) / 2
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        fa, fb = f(d0 * np.exp(a)), f(d0 * np.exp(b))
        for _ in range(8):
            if fa >= fb:
                hi, b, fb = b, a, fa
                a = hi - g * (hi - lo)
                fa = f(d0 * np.exp(a))
            else:
                lo, a, fa = a, b, fb
                b = lo + g * (hi - lo)
                fb = f(d0 * np.exp(b))
        for cand, val in ((d0 * np.exp(a), fa), (d0 * np.exp(b), fb)):
            if val > best:
                best_d, best = cand, val
        # per-neuron coordinate steps
        for step in (1.3, 1.1):
            improved = True
            sweeps = 0
            while improved and sweeps < 2:
                improved, sweeps = False, sweeps + 1
                for j in range(best_d.size):
                    for fac in (step, 1.0 / step):
                        cand = best_d.copy()
                        cand[j] *= fac
                        val = f(cand)
                        if val > best + 1e-9:
                            best_d, best, improved = cand, val, True
    report = {
        "score": score,
        "d_start": d0.tolist(),
        "score_start": s0 if np.isfinite(s0) else None,
        "d_best": best_d.tolist(),
        "score_best": best if np.isfinite(best) else None,
        "gain": float(np.exp(best - s0)) if np.isfinite(best) and np.isfinite(s0) else None,
        "n_solves": len(evals),
        "time_s": time.perf_counter() - t0,
    }
    return best_d, report
