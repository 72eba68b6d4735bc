"""``certify(..., solver=...)``: the direct Clarabel assembly, the cvxpy problem and the low-rank
barrier method give the same verified answers, and none is certified on its status alone."""

from __future__ import annotations

import importlib
import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from _certify_nets import coupled_pendulums, lqr_gains, saturated_net, small_gain_net, stable_plant

from gym_nntrack import Network, certify, pendulum
from gym_nntrack.certify.backends import problem
from gym_nntrack.certify.backends.cvxpy import CvxpyProblem
from gym_nntrack.certify.backends.structure import StructureSDP
from gym_nntrack.certify.lmi import LMISolution, lmi_structure
from gym_nntrack.cli import main
from gym_nntrack.model.plant import Plant

certify_mod = importlib.import_module("gym_nntrack.certify")
AUTHORS = Path(__file__).parent / "data" / "authors_2x5_tanh_biasfree.npz"


@cache
def _mimo() -> tuple[Network, Plant, np.ndarray]:
    """Two coupled pendulums, a 3-hidden-layer net with an identity layer and an output clip."""
    plant, Kx, kxi = coupled_pendulums()
    net = Network(
        (-Kx / 2, np.eye(2), np.eye(2), 2 * np.eye(2)), (np.zeros(2),) * 4, ("tanh", "identity", "tanh")
    )
    return net.with_output_clip(-1.5, 1.5), plant, kxi


def _case(name: str) -> tuple[Network, dict]:
    _, kxi = lqr_gains()
    if name == "thm1 infeasible":
        return saturated_net(), dict(theorem="global", k_xi=kxi)
    if name == "thm1 stable plant":
        plant = stable_plant()
        return small_gain_net(plant), dict(theorem="global", plant=plant, k_xi=0.1)
    if name == "thm2":
        return saturated_net(layer2=(0.8, 1.2)), dict(theorem="local", d=0.4, k_xi=kxi)
    if name == "thm2 reference":
        return saturated_net(gamma=0.9), dict(theorem="local", d=0.4, reference=0.3, k_xi=kxi)
    if name == "thm2 infeasible":
        return Network.load(AUTHORS), dict(theorem="local", d=0.345)
    if name == "thm3 trace":
        return saturated_net(gamma=0.7), dict(theorem="reference-set", d=0.345, k_xi=kxi)
    if name == "thm3 range paper":
        net = saturated_net(layer2=(0.8, 1.2), gamma=0.7)
        return net, dict(theorem="reference-set", d=0.345, k_xi=kxi, objective="range", sectors="paper")
    if name == "regulation thm2":
        return Network.load(AUTHORS), dict(theorem="local", d=0.345, integrator=False)
    if name == "mimo thm2":
        net, plant, k = _mimo()
        return net, dict(theorem="local", d=0.3, plant=plant, k_xi=k, reference=[0.05, -0.05])
    if name == "default thm2":  # the shipped network: w0 = [x; r] and a clip layer
        from gym_nntrack.model.network import default_network

        return default_network(), dict(theorem="local")
    if name == "mimo thm3":
        net, plant, k = _mimo()
        return net, dict(theorem="reference-set", d=0.3, plant=plant, k_xi=k, objective="range")
    raise KeyError(name)


CASES = [
    "thm1 infeasible",
    "thm1 stable plant",
    "thm2",
    "thm2 reference",
    "thm2 infeasible",
    "thm3 trace",
    "thm3 range paper",
    "regulation thm2",
    "mimo thm2",
    "mimo thm3",
]


@pytest.mark.parametrize("name", CASES)
def test_direct_clarabel_matches_cvxpy(name: str) -> None:
    net, kw = _case(name)
    ref = certify(net, solver="cvxpy", **kw)
    got = certify(net, solver="clarabel", **kw)
    assert got.status == ref.status, (got.reason, ref.reason)
    assert got.solver["backend"] == "clarabel" and ref.solver["backend"] == "cvxpy+clarabel"
    if ref.certified:
        got.verify()
        np.testing.assert_allclose(got.trace_P, ref.trace_P, rtol=1e-4)
        if ref.Q is not None:
            np.testing.assert_allclose(np.trace(got.Q), np.trace(ref.Q), rtol=1e-4)


@pytest.mark.parametrize(
    "name",
    [
        "thm1 infeasible",
        "thm1 stable plant",
        "thm2",
        "thm2 reference",
        "thm2 infeasible",
        "thm3 trace",
        "regulation thm2",
        "mimo thm2",
        "default thm2",
    ],
)
def test_lowrank_agrees_with_cvxpy(name: str) -> None:
    net, kw = _case(name)
    ref = certify(net, solver="cvxpy", **kw)
    got = certify(net, solver="lowrank", **kw)
    assert got.solver["backend"] == "lowrank"
    assert got.status == ref.status, (got.reason, ref.reason)
    if ref.certified:
        got.verify()
        np.testing.assert_allclose(got.trace_P, ref.trace_P, rtol=1e-4)


@pytest.mark.parametrize("name", ["mimo thm3", "thm3 range paper"])
def test_lowrank_is_certified_only_when_optimal_and_verified(name: str) -> None:
    """Certified only with status optimal and a passing verification; otherwise said why."""
    net, kw = _case(name)
    got = certify(net, solver="lowrank", **kw)
    if got.certified:
        assert got.solver["status"] == "optimal"
        got.verify()
    elif got.status == "certified_paper_rule":  # LMIs hold for the (unsound) paper rule
        assert got.solver["status"] == "optimal" and "UNSOUND" in got.reason
    else:
        assert got.status == "not_certified" and got.reason


def test_default_is_the_direct_assembly_and_reuses_one_structure_across_the_d_search() -> None:
    assert certify_mod.DEFAULT_SOLVER == "clarabel"
    net, kw = _case("regulation thm2")
    cert = certify(net, **kw)
    assert cert.solver["backend"] == "clarabel"
    prob = problem(cert.network, cert.loop, "local", "clarabel")
    assert isinstance(prob, StructureSDP)
    before_solves, before_builds = prob.n_solves, prob.n_assemblies
    opt = certify(net, optimize_d=True, **kw)
    assert opt.certified and problem(cert.network, cert.loop, "local", "clarabel") is prob
    assert prob.n_solves - before_solves >= opt.solver["d_search"]["n_solves"] > 10
    assert prob.n_assemblies - before_builds <= 1  # at most the re-centring form, built once
    ref = certify(net, optimize_d=True, solver="cvxpy", **kw)
    np.testing.assert_allclose(opt.d, ref.d, rtol=1e-6)
    np.testing.assert_allclose(opt.trace_P, ref.trace_P, rtol=1e-4)


def test_logdet_and_sound_tight_on_every_solver() -> None:
    net, kw = _case("regulation thm2")
    ld = {s: certify(net, objective="logdet", solver=s, **kw) for s in certify_mod.SOLVERS}
    assert all(c.certified for c in ld.values())
    assert "logdet routed from clarabel" in ld["clarabel"].solver["backend"]
    np.testing.assert_allclose(ld["clarabel"].log_det_P, ld["cvxpy"].log_det_P, rtol=1e-9)
    _, kxi = lqr_gains()
    net = saturated_net(layer2=(0.8, 1.2), gamma=0.7)
    kw = dict(theorem="reference-set", d=0.345, k_xi=kxi, objective="range", sectors="sound-tight")
    ref, got = certify(net, solver="cvxpy", **kw), certify(net, solver="clarabel", **kw)
    assert ref.certified and got.certified and got.sectors == ref.sectors
    np.testing.assert_allclose(got.reference_range[1], ref.reference_range[1], rtol=1e-4)


@pytest.mark.parametrize("solver", ["clarabel", "cvxpy", "lowrank"])
@pytest.mark.parametrize(
    ("status", "corrupt", "expect"),
    [
        ("optimal", True, "verification failed"),
        ("optimal_inaccurate", False, "not optimal"),
        ("max_iterations", False, "without a solution"),
    ],
)
def test_no_backend_is_certified_on_its_status_alone(
    monkeypatch, solver: str, status: str, corrupt: bool, expect: str
) -> None:
    net, kw = _case("thm2")
    good = certify(net, solver="cvxpy", **kw)
    assert good.certified

    def fake_solve(self, sectors, d=None, **_):
        if status == "max_iterations":
            return LMISolution(status, None, None, None, float("nan"), {"status": status})
        P = good.P * (np.diag([1.0, 1.0, 0.01]) if corrupt else 1.0)
        return LMISolution(status, P, None, good.lam, 1.0, {"status": status})

    monkeypatch.setattr(CvxpyProblem if solver == "cvxpy" else StructureSDP, "solve", fake_solve)
    cert = certify(net, solver=solver, **kw)
    assert cert.status == "not_certified" and expect in cert.reason


def test_structure_sdp_refuses_what_it_does_not_solve() -> None:
    net, kw = _case("thm2")
    cert = certify(net, **kw)
    prob = StructureSDP(lmi_structure(cert.network, cert.loop, "local"))
    with pytest.raises(ValueError, match="logdet"):
        prob.solve(cert, cert.d, objective="logdet")
    with pytest.raises(ValueError, match="need d"):
        prob.solve(cert)
    with pytest.raises(ValueError, match="backend"):
        StructureSDP(prob.structure, "scs")
    with pytest.raises(ValueError, match="unknown solver"):
        certify(net, solver="CLARABEL", **kw)


def test_cli_solver_flag(capsys) -> None:
    outs = {}
    for solver in ("clarabel", "cvxpy", "lowrank"):
        code = main(
            ["certify", str(AUTHORS), "--no-integrator", "--d", "0.345", "--solver", solver, "--json"]
        )
        obj = json.loads(capsys.readouterr().out)
        assert code == 0 and obj["status"] == "certified"
        outs[solver] = obj["trace_P"]
    np.testing.assert_allclose(outs["clarabel"], outs["cvxpy"], rtol=1e-4)
    np.testing.assert_allclose(outs["lowrank"], outs["cvxpy"], rtol=1e-4)
    with pytest.raises(SystemExit):
        main(["certify", str(AUTHORS), "--solver", "scs"])


def _bench_net(name: str) -> tuple[Network, dict]:
    data = Path(__file__).parents[1] / "benchmarks" / "data"
    return Network.load(data / f"net_{name}.npz"), json.loads((data / "networks.json").read_text())[name]


def test_lowrank_margin_follows_the_check_error_bound_in_one_attempt() -> None:
    """2x32 benchmark net at a 1e-9 margin: the multipliers (~1e5) make verify()'s float-error
    bound larger than the margin; the solver raises the margin to it during the solve, so attempt
    1 certifies; without the rule the 1e-9-margin point fails verification and the ladder needs
    more attempts. (At the default 1e-6 the bound stays below the margin on this net.) Whether
    the plain point fails depends on the solve's last bits (it did with numpy 2.4 on Python
    3.11 and did not with numpy 2.5 on 3.12), so only the rule's own run is asserted on."""
    net, meta = _bench_net("2x32")
    kw = dict(theorem="local", d=meta["d"], k_xi=meta["k_xi"], solver="lowrank", eps=1e-9)
    cert = certify(net, **kw)
    assert cert.certified and cert.solver["attempt"] == 1
    assert cert.solver["margin_updates"] >= 1 and cert.eps > 1e-9
    m = cert.verify()
    assert m["main_lmi_max_eig"] + m["main_lmi_error_bound"] < 0
    assert m["main_lmi_error_bound"] > 1e-9 / min(cert.d) ** 2  # the bound beats the requested margin
    plain = certify(net, **kw, solver_options={"adaptive_margin": False})
    if plain.certified:  # the rule costs no objective
        assert cert.trace_P <= plain.trace_P * (1 + 1e-3)


def test_primal_dual_margin_rule_raises_only_the_main_block_of_a_copy() -> None:
    from gym_nntrack.certify.backends.factored_lmi import lmi_problem_from_structure
    from gym_nntrack.certify.lmi import lmi_structure
    from gym_nntrack.certify.sectors import chord_sectors
    from gym_nntrack.model.loop import TrackingLoop
    from gym_nntrack.sdp import solve_primal_dual

    net, meta = _bench_net("2x5")
    loop = TrackingLoop(pendulum(), meta["k_xi"])
    ss = loop.steady_state(np.zeros(1), net)
    sec = chord_sectors(net, ss.v, meta["d"])
    s = lmi_structure(net, loop, "local")
    pb = lmi_problem_from_structure(s, sec.alpha, sec.beta, d=meta["d"], eps=1e-6)
    F0 = pb.blocks[0].F0.copy()
    res = solve_primal_dual(pb, margin_rule=lambda y: 1e-3)
    assert res.status == "optimal" and res.info["margin_updates"] == 1
    assert res.info["margin"] == pytest.approx(1.5e-3)
    assert np.array_equal(pb.blocks[0].F0, F0)  # the caller's problem is untouched
    # block 0 holds -F(P, Lam) - 1e-6 I: now at least the raised margin (up to the tolerance)
    assert np.linalg.eigvalsh(pb.blocks[0].value(res.y)).min() >= 1.5e-3 - 1e-6 - 1e-5
    plain = solve_primal_dual(pb)
    assert np.linalg.eigvalsh(pb.blocks[0].value(plain.y)).min() < 1e-4


@pytest.mark.parametrize("solver", ["clarabel", "cvxpy"])
def test_clarabel_tolerances_per_attempt_and_user_override(solver: str) -> None:
    """Every Clarabel attempt runs at the ladder's tolerances (1e-7) unless the caller overrides
    them; the settings used are recorded in the certificate. (With Clarabel 0.11.1 at its own
    1e-8 the shipped network's first Thm 2 solve ends AlmostSolved and a later attempt
    certifies; that is solver-version behaviour, so only the certificate is compared here.)"""
    from gym_nntrack.model.network import default_network

    net = default_network()
    cert = certify(net, theorem="local", solver=solver)
    assert cert.certified, cert.reason
    assert cert.solver["settings"]["tol_feas"] == 1e-7
    strict = certify(
        net,
        theorem="local",
        solver=solver,
        solver_options={"tol_feas": 1e-8, "tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8},
    )
    assert strict.solver["settings"]["tol_gap_rel"] == 1e-8
    assert strict.certified, strict.reason
    assert strict.trace_P == pytest.approx(cert.trace_P, rel=1e-4)


def test_auto_solver_picks_lowrank_for_large_networks() -> None:
    """2x16 benchmark net (35 LMI rows > AUTO_LOWRANK_ABOVE): auto = lowrank, the same certificate
    as Clarabel's within the tolerances; a 2x5 net stays on Clarabel."""
    net, meta = _bench_net("2x16")
    kw = dict(theorem="local", d=meta["d"], k_xi=meta["k_xi"])
    auto = certify(net, **kw)
    assert auto.certified, auto.reason
    assert auto.solver["backend"] == "lowrank" and auto.solver["selected_by"] == "auto"
    clar = certify(net, **kw, solver="clarabel")
    assert clar.certified and "selected_by" not in clar.solver
    np.testing.assert_allclose(auto.trace_P, clar.trace_P, rtol=1e-4)
    small = certify(*_bench_net("2x5")[:1], theorem="local", k_xi=meta["k_xi"])
    assert small.solver["backend"] == "clarabel" and small.solver["selected_by"] == "auto"
    with pytest.raises(ValueError, match="explicit solver"):
        certify(net, **kw, solver_options={"max_iter": 10})
    with pytest.raises(ValueError, match="unknown Clarabel setting 'max_iters'"):
        certify(*_bench_net("2x5")[:1], theorem="local", solver="clarabel", solver_options={"max_iters": 10})


def test_cvxpy_problem_uses_the_one_main_lmi_assembly() -> None:
    """The cvxpy constraint's expression evaluates to the numpy matrix of the verification
    (both come from ``lmi.assemble_main_lmi``) at random ``P``, ``Lambda`` and sectors."""
    from gym_nntrack import TrackingLoop
    from gym_nntrack.certify.lmi import main_lmi

    _, kxi = lqr_gains()
    s = lmi_structure(saturated_net(), TrackingLoop(pendulum(), kxi), "local")
    prob = CvxpyProblem(s)
    rng = np.random.default_rng(3)
    L = rng.normal(size=(s.n_xt, s.n_xt))
    P, lam = L @ L.T + np.eye(s.n_xt), rng.uniform(0.1, 2.0, s.n)
    a, b = rng.uniform(0.0, 0.5, s.n), rng.uniform(0.5, 1.0, s.n)
    prob.P.value, prob.lam.value = P, lam
    prob.ab.value, prob.apb.value = a * b, a + b
    np.testing.assert_allclose(prob._F.value, main_lmi(s, P, lam, a, b), rtol=1e-12, atol=1e-12)
    assert not np.allclose(main_lmi(s, P, lam, a, b), main_lmi(s, P, lam, a, b + 0.1))  # sectors matter


@pytest.mark.parametrize(("seed", "d"), [(1, 0.3), (3, 0.05), (5, 0.1), (2, 2.0)])
def test_lowrank_and_clarabel_certify_generated_networks_alike(seed: int, d: float) -> None:
    """End to end on seeded random tanh networks (tests/test_sdp.random_tanh_net, 2x6): the low-rank
    path and the direct Clarabel assembly give the same status, the same trace P (1e-4) when both
    certify at their first attempt (a later Clarabel attempt is a re-centred point, up to 1e-3 above
    the optimum), and an ``infeasible`` of either carries a dual certificate that re-verifies."""
    from test_sdp import random_tanh_net

    net, loop = random_tanh_net(seed, (6, 6))
    kw = dict(theorem="local", d=d, reference=0.0, k_xi=loop.k_xi)
    low = certify(net, **kw, solver="lowrank")
    ref = certify(net, **kw, solver="clarabel")
    assert low.status == ref.status, (low.reason, ref.reason)
    if low.certified:
        assert low.solver["attempt"] == 1 and low.solver["iterations"] <= 60
        if ref.solver["attempt"] == 1:
            assert low.trace_P == pytest.approx(ref.trace_P, rel=1e-4)
        assert low.trace_P <= ref.trace_P * (1 + 1e-4)
    if low.status == "infeasible":
        assert low.verify_infeasibility()["farkas_value"] < 0
        assert ref.verify_infeasibility()["farkas_value"] < 0
    assert low.status in ("certified", "infeasible")


def test_logdet_runs_on_the_fast_path_above_the_clarabel_size() -> None:
    """2x16 benchmark net (35 rows): objective="logdet" with the default solver is the lowrank
    majorisation-minimisation (no cvxpy), certified, and reaches the cvxpy problem's log det P
    (the two stop on the same 1e-4 improvement rule, so within a few 1e-3) with a larger
    ellipsoid than the trace-optimal certificate's."""
    net, meta = _bench_net("2x16")
    kw = dict(theorem="local", d=meta["d"], k_xi=meta["k_xi"])
    fast = certify(net, **kw, objective="logdet")
    assert fast.certified, fast.reason
    assert fast.solver["backend"] == "lowrank" and fast.solver["mm_steps"] >= 2
    ref = certify(net, **kw, objective="logdet", solver="cvxpy")
    assert ref.certified
    assert abs(fast.log_det_P - ref.log_det_P) <= 1e-2
    trace = certify(net, **kw)
    assert fast.log_det_P < trace.log_det_P - 1e-3


_FALLBACK_K_XI = 0.4296351582343187  # tests/data/README.md


def test_auto_retries_on_lowrank_when_clarabel_is_not_certified() -> None:
    """A small network Clarabel fails on (tests/data/lqr_pendulum_5x5_seed1.npz, Thm 2 at
    d = 0.025): auto ends certified and verified, on lowrank when Clarabel alone does not
    certify, and records the first attempt; an explicit ``solver="clarabel"`` is never retried."""
    net = Network.load(Path(__file__).parent / "data" / "lqr_pendulum_5x5_seed1.npz")
    kw = dict(theorem="local", d=0.025, k_xi=_FALLBACK_K_XI)
    clar = certify(net, **kw, solver="clarabel")
    auto = certify(net, **kw)
    assert auto.certified and auto.verify(), auto.reason
    assert "first_attempt" not in clar.solver and "selected_by" not in clar.solver
    if clar.certified:  # Clarabel did certify on this CPU: auto kept it, no retry
        assert auto.solver["backend"] == "clarabel" and "first_attempt" not in auto.solver
    else:
        assert auto.solver["backend"] == "lowrank"
        assert auto.solver["selected_by"] == "auto (lowrank after clarabel was not certified)"
        assert auto.solver["first_attempt"] == {"backend": "clarabel", "reason": clar.reason}
