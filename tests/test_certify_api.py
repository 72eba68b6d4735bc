"""certify(): Thm 1/2/3 on controllers built here, Monte Carlo soundness, honest statuses."""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import numpy as np
import pytest
from _certify_nets import (
    boundary_points,
    coupled_pendulums,
    lqr_gains,
    saturated_net,
    small_gain_net,
    stable_plant,
)

from gym_nntrack import Network, Plant, certify, input_maps, pendulum
from gym_nntrack.certify.backends import problem
from gym_nntrack.certify.backends.cvxpy import CvxpyProblem
from gym_nntrack.certify.certificate import CertificateError
from gym_nntrack.certify.lmi import LMISolution
from gym_nntrack.sdp import StructureSDP

verify_module = importlib.import_module("gym_nntrack.certify.verify")

certify_mod = importlib.import_module("gym_nntrack.certify")  # the package exports the function

AUTHORS = Path(__file__).parent / "data" / "authors_2x5_tanh_biasfree.npz"


def _monte_carlo(cert, n: int = 2000, steps: int = 1500, seed: int = 0) -> None:
    """From n points on the boundary of the certified set: level never increases, y -> r."""
    xt0, r = boundary_points(cert, n, seed)
    lev0 = cert.level(xt0, r)
    assert np.all(lev0 <= 1.0) and np.all(lev0 > 0.99)
    loop = cert.loop
    xts, _ = loop.simulate(cert.network, xt0, r, steps)
    lev = cert.level(xts, np.broadcast_to(r, (steps + 1, *r.shape)))
    increase = np.diff(lev, axis=0)
    assert np.all(increase <= 1e-9 * np.maximum(1.0, lev[:-1])), f"level increased by {increase.max():.3g}"
    y_end = xts[-1][:, : loop.n_x] @ cert.plant.C.T
    target = r if loop.integrator else cert.plant.C @ cert.x_star
    assert np.max(np.abs(y_end - target)) < 1e-6
    np.testing.assert_allclose(xts[-1], cert.xt_star(r), atol=1e-6)


@pytest.mark.parametrize("layer2", [None, (0.8, 1.2)])
def test_saturating_tanh_thm1_fails_thm2_holds(layer2) -> None:
    _, kxi = lqr_gains()
    net = saturated_net(layer2=layer2)
    g = certify(net, theorem="global", k_xi=kxi)
    assert g.status == "infeasible" and not g.certified and "Thm 1" in g.reason
    loc = certify(net, theorem="local", d=0.5, k_xi=kxi)
    assert loc.certified, loc.reason
    assert loc.sectors == "sound" and loc.solver["status"] == "optimal"
    assert np.all(loc.alpha > 0)  # the local sectors are tighter than the global [0, 1]
    loc.verify()
    _monte_carlo(loc)


def test_thm2_at_a_nonzero_reference() -> None:
    _, kxi = lqr_gains()
    cert = certify(saturated_net(gamma=0.9), theorem="local", d=0.4, reference=0.3, k_xi=kxi)
    assert cert.certified, cert.reason
    np.testing.assert_array_equal(cert.reference_range[0], [0.3])
    _monte_carlo(cert, n=1000, steps=1200, seed=1)


@pytest.mark.parametrize("sectors", ["sound", "paper"])
def test_thm3_reference_range_and_monte_carlo(sectors: str) -> None:
    _, kxi = lqr_gains()
    net = saturated_net(layer2=(0.8, 1.2), gamma=0.7)
    cert = certify(net, theorem="reference-set", d=0.345, k_xi=kxi, sectors=sectors, objective="range")
    assert cert.lmis_hold, cert.reason
    assert cert.certified == (sectors == "sound")  # the paper's rule is never "certified"
    assert cert.sectors == sectors and cert.Q is not None
    lo, hi = cert.reference_range
    assert lo[0] < 0.0 < hi[0] and hi[0] - lo[0] > 1e-3
    np.testing.assert_allclose(hi - 0.0, 1 / np.sqrt(cert.Q[0, 0]))
    if sectors == "paper":
        assert cert.status == "certified_paper_rule" and "UNSOUND" in cert.reason
        with pytest.raises(CertificateError, match="UNSOUND"):
            cert.verify()
    else:
        cert.verify()
    _monte_carlo(cert, seed=2)


def test_thm3_sound_sectors_hold_for_every_chord_in_the_boxes() -> None:
    """The sound rule is the slope range: looser than the paper's chords about v*(r_nom)."""
    _, kxi = lqr_gains()
    net = saturated_net(layer2=(0.8, 1.2), gamma=0.7)
    sound = certify(net, theorem="reference-set", d=0.345, k_xi=kxi)
    paper = certify(net, theorem="reference-set", d=0.345, k_xi=kxi, sectors="paper")
    np.testing.assert_array_equal(sound.v_lo, paper.v_lo)
    assert np.all(sound.alpha <= paper.alpha) and np.all(sound.beta >= paper.beta)
    # every steady state of the certified reference range lies in the boxes
    lo, hi = sound.reference_range
    for r in np.linspace(lo[0], hi[0], 11):
        v = sound.loop.steady_state(np.array([r]), net).v
        assert np.all(v >= sound.v_lo) and np.all(v <= sound.v_hi)


def test_q_weight_and_range_objective_trade_ellipse_for_range() -> None:
    _, kxi = lqr_gains()
    net = saturated_net(layer2=(0.8, 1.2), gamma=0.7)
    base = certify(net, theorem="reference-set", d=0.345, k_xi=kxi)
    heavy = certify(net, theorem="reference-set", d=0.345, k_xi=kxi, q_weight=1e3)
    rng = certify(net, theorem="reference-set", d=0.345, k_xi=kxi, objective="range")
    assert base.certified and heavy.certified and rng.certified
    w = [c.reference_range[1][0] for c in (base, heavy, rng)]
    assert w[0] < w[1] <= w[2] * (1 + 1e-6)
    assert base.trace_P < heavy.trace_P


def test_output_error_network_certifies_every_reference_alike() -> None:
    """w0 = r - y: v* = b0 for every r, so Thm 2 gives the same P at any reference."""
    plant = pendulum()
    Hx, Hr = input_maps(plant, "output_error")
    W0 = np.array([[2.0], [1.0]])
    W1 = np.array([[0.8, 0.6]])
    net = Network((W0, W1), (np.zeros(2), np.zeros(1)), ("tanh",), Hx, Hr)
    a = certify(net, theorem="local", d=0.3, reference=0.0, k_xi=0.2)
    b = certify(net, theorem="local", d=0.3, reference=0.7, k_xi=0.2)
    assert a.certified and b.certified, (a.reason, b.reason)
    np.testing.assert_allclose(a.alpha, b.alpha)
    np.testing.assert_allclose(a.P[:2, :2], b.P[:2, :2], rtol=1e-5)
    _monte_carlo(b, n=500, steps=3000, seed=3)


def test_regulation_mode_authors_network() -> None:
    """The authors' released network: regulation (no integrator, equilibrium 0) Thm 1 / Thm 2."""
    net = Network.load(AUTHORS)
    glob = certify(net, theorem="global", integrator=False)
    assert glob.status == "infeasible"
    loc = certify(net, theorem="local", d=0.345, integrator=False)
    assert loc.certified, loc.reason
    np.testing.assert_allclose(loc.x_star, 0.0, atol=1e-12)
    assert loc.P.shape == (2, 2)
    _monte_carlo(loc, n=1000, steps=1500, seed=4)
    with pytest.raises(ValueError, match="integrator"):
        certify(net, theorem="reference-set", integrator=False)


def test_regulation_without_equilibrium_is_a_clear_error() -> None:
    plant = Plant(np.eye(1), np.eye(1), np.eye(1), 0.1)
    net = Network((np.eye(1), np.array([[0.5]])), (np.zeros(1), np.array([1.0])), ("tanh",))
    net = net.with_input_maps(np.eye(1), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="no equilibrium"):
        certify(net, theorem="local", integrator=False, plant=plant)


def test_global_certificate_on_a_stable_plant_with_clip() -> None:
    """Thm 1 holds for a small-gain net on a stable plant, also with leaky ReLU and a clip."""
    plant = stable_plant()
    for net in (small_gain_net(plant), small_gain_net(plant, "leaky_relu(0.1)").with_output_clip(-0.5, 0.5)):
        cert = certify(net, theorem="global", plant=plant, k_xi=0.1)
        assert cert.certified, cert.reason
        assert cert.contains(np.full((3, 3), 50.0), np.zeros((3, 1))).all()
        rng = np.random.default_rng(0)
        xt0 = 20 * rng.standard_normal((500, 3))
        r = rng.uniform(-2, 2, size=(500, 1))
        xts, _ = cert.loop.simulate(net, xt0, r, 600)
        lev = cert.level(xts, np.broadcast_to(r, (601, 500, 1)))
        assert np.all(np.diff(lev, axis=0) <= 1e-9 * np.maximum(1, lev[:-1]))
        np.testing.assert_allclose(xts[-1][:, 0], r[:, 0], atol=1e-6)


def test_mimo_plant_deep_network_and_clip() -> None:
    """Two coupled pendulums (2 inputs/outputs), a 3-hidden-layer net with an output clip."""
    plant, Kx, kxi = coupled_pendulums()
    s = 2.0
    W0, W1, W2 = -Kx / s, np.eye(2), s * np.eye(2)
    net = Network((W0, W1, np.eye(2), W2), (np.zeros(2),) * 4, ("tanh", "identity", "tanh"))
    net = net.with_output_clip(-1.5, 1.5)  # inferred maps: n_in = n_x -> state feedback
    cert = certify(net, theorem="local", d=0.3, plant=plant, k_xi=kxi, reference=[0.05, -0.05])
    assert cert.certified, cert.reason
    assert cert.network.has_input_maps and cert.lam.size == net.n_neurons
    _monte_carlo(cert, n=500, steps=1500, seed=5)
    c3 = certify(net, theorem="reference-set", d=0.3, plant=plant, k_xi=kxi, objective="range")
    assert c3.certified, c3.reason
    assert c3.reference_range[0].shape == (2,)
    _monte_carlo(c3, n=500, steps=1500, seed=6)
    with pytest.raises(ValueError, match="scalar reference"):  # the union volume: n_r = 1 only
        c3.state_volume()
    with pytest.raises(ValueError, match="scalar reference"):
        certify(net, theorem="reference-set", d=0.3, plant=plant, k_xi=kxi, optimize_d="union")


def test_optimize_d_reuses_the_compiled_problem_and_gains() -> None:
    _, kxi = lqr_gains()
    net = saturated_net(layer2=(0.8, 1.2))
    fixed = certify(net, theorem="local", d=0.345, k_xi=kxi)
    prob = problem(net, fixed.loop, "local", "clarabel")
    before = prob.n_solves
    opt = certify(net, theorem="local", d=0.345, k_xi=kxi, optimize_d=True)
    rep = opt.solver["d_search"]
    assert opt.certified and problem(net, fixed.loop, "local", "clarabel") is prob
    assert prob.n_solves - before >= rep["n_solves"]
    assert rep["gain"] >= 1.0
    vol = lambda c: -0.5 * np.linalg.slogdet(c.P)[1]  # noqa: E731
    assert vol(opt) >= vol(fixed) - 1e-9
    np.testing.assert_allclose(rep["gain"], np.exp(vol(opt) - vol(fixed)), rtol=1e-3)


def test_input_map_inference() -> None:
    plant = pendulum()
    rng = np.random.default_rng(0)

    def net(n_in: int) -> Network:
        return Network(
            (0.1 * rng.standard_normal((3, n_in)), 0.1 * rng.standard_normal((1, 3))),
            (np.zeros(3), np.zeros(1)),
        )

    assert np.array_equal(certify_mod.infer_input_maps(net(2), plant).Hx, np.eye(2))
    assert certify_mod.infer_input_maps(net(3), plant).Hr.shape == (3, 1)
    np.testing.assert_array_equal(certify_mod.infer_input_maps(net(1), plant).Hx, -plant.C)
    with pytest.raises(ValueError, match="neither state"):
        certify(net(5), theorem="local")
    one = Plant(np.array([[0.5]]), np.array([[1.0]]), np.array([[1.0]]), 0.1)
    with pytest.raises(ValueError, match="ambiguous"):
        certify(net(1), plant=one)


def test_bad_arguments_are_clear_errors() -> None:
    net = saturated_net()
    with pytest.raises(ValueError, match="unknown theorem"):
        certify(net, theorem="thm2")
    with pytest.raises(ValueError, match="unknown sectors"):
        certify(net, sectors="tight")
    with pytest.raises(ValueError, match="unknown objective"):
        certify(net, objective="volume")
    with pytest.raises(ValueError, match="range"):
        certify(net, theorem="local", objective="range")
    with pytest.raises(ValueError, match="d must"):
        certify(net, d=-1.0)
    with pytest.raises(ValueError, match="d must"):
        certify(net, d=[0.1, 0.2])
    with pytest.raises(ValueError, match="reference"):
        certify(net, reference=[np.nan])
    with pytest.raises(TypeError, match="Network"):
        certify(np.eye(2))


@pytest.mark.parametrize(
    ("status", "corrupt", "expect"),
    [
        ("optimal", True, "verification failed"),
        ("optimal_inaccurate", False, "not optimal"),
        ("solver_error", False, "without a solution"),
        ("unbounded", False, "without a solution"),
        ("infeasible_inaccurate", False, "infeasible_inaccurate"),  # not a proof: not "infeasible"
    ],
)
def test_failing_solves_are_never_certified(monkeypatch, status: str, corrupt: bool, expect: str) -> None:
    _, kxi = lqr_gains()
    net = saturated_net()
    good = certify(net, theorem="local", d=0.4, k_xi=kxi)
    assert good.certified

    def fake_solve(self, sectors, d=None, **kw):
        if status in ("solver_error", "unbounded", "infeasible_inaccurate"):
            return LMISolution(status, None, None, None, float("nan"), {"name": "fake", "status": status})
        P = good.P * (np.diag([1.0, 1.0, 0.01]) if corrupt else 1.0)
        return LMISolution(status, P, None, good.lam, 1.0, {"name": "fake", "status": status})

    # every backend: the cvxpy problem and the direct Clarabel assembly
    monkeypatch.setattr(CvxpyProblem, "solve", fake_solve)
    monkeypatch.setattr(StructureSDP, "solve", fake_solve)
    for solver in ("cvxpy", "clarabel"):
        cert = certify(net, theorem="local", d=0.4, k_xi=kxi, solver=solver)
        assert cert.status == "not_certified" and not cert.certified, solver
        assert expect in cert.reason
        assert not cert.contains(np.zeros((1, 3))).any()


def test_sound_tight_thm3_is_sound_and_never_narrower() -> None:
    _, kxi = lqr_gains()
    net = saturated_net(layer2=(0.8, 1.2), gamma=0.7)
    box = certify(net, theorem="reference-set", d=0.345, k_xi=kxi, objective="range")
    tight = certify(net, theorem="reference-set", d=0.345, k_xi=kxi, objective="range", sectors="sound-tight")
    assert tight.certified, tight.reason
    assert tight.reference_range[1][0] >= box.reference_range[1][0] * (1 - 1e-9)
    if tight.sectors == "sound-tight":
        assert tight.rho > 0 and np.linalg.eigvalsh(tight.Q).min() * tight.rho**2 >= 1.0
        assert np.all(tight.alpha >= box.alpha - 1e-15)
        margins = tight.verify()
        assert margins["Q_ball_ratio"] >= 1.0
        with pytest.raises(Exception, match="leave the ball|do not match"):
            dataclasses.replace(tight, rho=tight.rho * 0.5, fingerprint="").verify()
    _monte_carlo(tight, n=1000, seed=7)
    with pytest.raises(ValueError, match="reference-set"):
        certify(net, theorem="local", sectors="sound-tight")


def test_paper_sectors_can_be_unsound_the_default_is_not() -> None:
    """docs/design.md 3: the printed Thm 3 sectors (about v*(r_nom) only) can certify a set in which
    the Lyapunov level increases; the sound rule's certificate never does (authors' network)."""
    net = Network.load(AUTHORS)
    d = [0.2196, 0.2196, 0.1819, 0.1653, 0.1653]
    paper = certify(net, theorem="reference-set", d=d, sectors="paper", objective="range")
    assert paper.status == "certified_paper_rule" and not paper.certified and paper.sectors == "paper"
    assert certify(net, theorem="reference-set", d=d, objective="range").status != "certified"
    xt0, r = boundary_points(paper, 3000, 0)
    xts, _ = paper.loop.simulate(paper.network, xt0, r, 400)
    lev = paper.level(xts, np.broadcast_to(r, (401, *r.shape)))
    assert np.diff(lev, axis=0).max() > 1e-4  # the "certificate" is violated
    sound = certify(net, theorem="reference-set", d=0.1, objective="range")
    assert sound.certified
    _monte_carlo(sound, n=1000, steps=1500, seed=8)


def test_optimize_d_union_score_and_bad_scores() -> None:
    _, kxi = lqr_gains()
    net = saturated_net(gamma=0.7)
    kw = dict(theorem="reference-set", d=0.345, k_xi=kxi, objective="range")
    fixed = certify(net, **kw)
    opt = certify(net, **kw, optimize_d="union")
    rep = opt.solver["d_search"]
    assert fixed.certified and opt.certified, opt.reason
    assert rep["score"] == "union" and rep["gain"] >= 1.0
    # the score is the union volume with the search's fixed draws: recomputed, it agrees
    assert opt.state_volume() >= fixed.state_volume() * (1 - 1e-12)
    np.testing.assert_allclose(rep["gain"], opt.state_volume() / fixed.state_volume(), rtol=1e-6)
    assert certify(net, **kw, optimize_d=True).solver["d_search"]["score"] == "range"
    with pytest.raises(ValueError, match="does not apply"):
        certify(net, theorem="local", k_xi=kxi, optimize_d="union")
    with pytest.raises(ValueError, match="unknown d score"):
        certify(net, **kw, optimize_d="area")
    with pytest.raises(ValueError, match="Thm 1 has no d"):
        certify(net, theorem="global", k_xi=kxi, optimize_d="volume")


def test_infeasible_only_with_a_verified_dual_certificate(tmp_path) -> None:
    """Every "infeasible" carries a Farkas certificate that re-checks after a JSON round trip;
    a tampered one does not (issue 12)."""
    from gym_nntrack.certify.certificate import Certificate, CertificateError

    _, kxi = lqr_gains()
    cert = certify(saturated_net(), theorem="global", k_xi=kxi)
    assert cert.status == "infeasible" and "dual certificate verified" in cert.reason
    assert cert.verify_infeasibility()["farkas_value"] < 0
    path = tmp_path / "inf.json"
    cert.save(path)
    again = Certificate.load(path)
    assert again.verify_infeasibility()["farkas_value"] < 0
    data = again.to_dict()
    data["solver"]["farkas"]["X"] = (-np.asarray(data["solver"]["farkas"]["X"])).tolist()
    with pytest.raises(CertificateError, match="dual certificate does not verify"):
        Certificate.from_dict(data).verify_infeasibility()
    del data["solver"]["farkas"]
    with pytest.raises(CertificateError, match="no dual certificate"):
        Certificate.from_dict(data).verify_infeasibility()
    with pytest.raises(CertificateError, match="not an infeasibility claim"):
        certify(saturated_net(), theorem="local", d=0.4, k_xi=kxi).verify_infeasibility()


def test_unverifiable_infeasibility_is_not_certified(monkeypatch) -> None:
    """A solver that says "infeasible" without a dual the check accepts yields "not_certified"."""
    _, kxi = lqr_gains()
    monkeypatch.setattr(verify_module, "farkas_dual_blocks", lambda *args: None)
    cert = certify(saturated_net(), theorem="global", k_xi=kxi)
    assert cert.status == "not_certified"
    assert "no verified dual certificate" in cert.reason
