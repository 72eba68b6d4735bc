"""Certificate: verify() against tampering, JSON round trip, set queries."""

from __future__ import annotations

import dataclasses
import json
from functools import cache

import numpy as np
import pytest
from _certify_nets import lqr_gains, saturated_net

from gym_nntrack import Certificate, CertificateError, Network, Plant, TrackingLoop, certify, pendulum
from gym_nntrack.certify.certificate import CertificateFormatError
from gym_nntrack.certify.verify import sectors_to_check


@cache
def thm2() -> Certificate:
    _, kxi = lqr_gains()
    cert = certify(saturated_net(), theorem="local", d=0.5, k_xi=kxi)
    assert cert.certified, cert.reason
    return cert


@cache
def thm3() -> Certificate:
    _, kxi = lqr_gains()
    cert = certify(saturated_net(gamma=0.7), theorem="reference-set", d=0.345, k_xi=kxi, objective="range")
    assert cert.certified, cert.reason
    return cert


def forge(cert: Certificate, **changes) -> Certificate:
    """A forger's copy: changed fields and a freshly computed fingerprint."""
    return dataclasses.replace(cert, fingerprint="", **changes)


def test_verify_returns_margins() -> None:
    m = thm2().verify()
    assert m["main_lmi_max_eig"] < 0 and m["P_min_eig"] > 0 and m["region_max_ratio"] <= 1
    m3 = thm3().verify()
    assert m3["Q_min_eig"] > 0


@pytest.mark.parametrize("which", [thm2, thm3])
def test_verify_rejects_a_perturbed_P(which) -> None:
    cert = which()
    edited = dataclasses.replace(cert, P=cert.P * 1.0001)  # fingerprint kept: tampering detected
    with pytest.raises(CertificateError, match="modified"):
        edited.verify()
    n = cert.P.shape[0]
    bump = np.zeros((n, n))
    bump[-1, -1] = -0.999 * np.linalg.eigvalsh(cert.P).min()  # still symmetric, LMI no longer holds
    with pytest.raises(CertificateError, match="main LMI|positive definite|region"):
        forge(cert, P=cert.P + bump).verify()
    with pytest.raises(CertificateError, match="region"):
        forge(cert, P=cert.P * 0.5, lam=cert.lam * 0.5).verify()  # LMI holds, ellipse leaves the box
    with pytest.raises(CertificateError, match="negative"):
        forge(cert, lam=-cert.lam).verify()


def test_verify_rejects_a_different_network() -> None:
    cert = thm2()
    other = saturated_net(scales=(0.6, 1.0, 1.4))
    with pytest.raises(CertificateError, match="do not match the sectors"):
        forge(cert, network=other).verify()
    W = [w.copy() for w in cert.network.weights]
    W[-1] = W[-1] * 3.0  # same first-layer boxes and sectors, different controller
    net3 = Network(W, cert.network.biases, cert.network.activations, cert.network.Hx, cert.network.Hr)
    with pytest.raises(CertificateError, match="main LMI|sectors"):
        forge(cert, network=net3).verify()


def test_verify_rejects_a_wrong_plant() -> None:
    cert = thm2()
    printed = pendulum(input_gain="printed") if "input_gain" in pendulum.__code__.co_varnames else None
    for plant in filter(
        None, (printed, Plant(cert.plant.A * 1.05, cert.plant.B, cert.plant.C, cert.plant.Ts))
    ):
        with pytest.raises(CertificateError):
            forge(cert, plant=plant).verify()
    with pytest.raises(CertificateError):
        forge(cert, k_xi=cert.k_xi * 3).verify()


def test_verify_rejects_wrong_sectors_or_d() -> None:
    cert = thm3()
    with pytest.raises(CertificateError, match="alpha"):
        forge(cert, alpha=cert.alpha + 0.01).verify()
    with pytest.raises(CertificateError, match="do not match"):
        forge(cert, d=cert.d * 1.5).verify()
    with pytest.raises(CertificateError, match="do not match"):
        forge(cert, sectors="paper", status="certified_paper_rule").verify()  # the label decides the rule
    with pytest.raises(ValueError, match="cannot be 'certified'"):
        forge(cert, sectors="paper")  # a paper-rule result is never labelled certified


def test_non_certificates_do_not_verify() -> None:
    cert = certify(saturated_net(), theorem="global", k_xi=lqr_gains()[1])
    assert cert.status == "infeasible" and cert.P is None
    with pytest.raises(CertificateError, match="not a certificate"):
        cert.verify()
    with pytest.raises(CertificateError, match="no certified set"):
        cert.level(np.zeros(3))
    assert not cert.contains(np.zeros((4, 3))).any()
    lo, hi = cert.reference_range
    assert np.isnan(lo).all() and np.isnan(hi).all()


@pytest.mark.parametrize("which", [thm2, thm3])
def test_json_round_trip(tmp_path, which) -> None:
    cert = which()
    path = tmp_path / "cert.json"
    cert.save(path)
    text = path.read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    for key in (
        "status",
        "theorem",
        "P",
        "Q",
        "lambda",
        "d",
        "r_nom",
        "reference",
        "reference_range",
        "k_xi",
        "plant",
        "network",
        "network_sha256",
        "trace_P",
        "log_det_P",
        "solver",
        "solve_time_s",
    ):
        assert key in data
    assert set(data["plant"]) >= {"A", "B", "C", "Ts"}
    assert set(data["network"]) >= {"weights", "biases", "activations", "Hx", "Hr"}
    back = Certificate.load(path)
    np.testing.assert_array_equal(back.P, cert.P)
    assert back.network == cert.network and back.status == "certified"
    assert back.verify()["main_lmi_max_eig"] < 0
    np.testing.assert_array_equal(back.reference_range[1], cert.reference_range[1])


def test_json_tampering_is_refused(tmp_path) -> None:
    cert = thm2()
    data = cert.to_dict()
    path = tmp_path / "c.json"

    def write(d) -> None:
        path.write_text(json.dumps(d))

    bad = json.loads(json.dumps(data))
    bad["network"]["weights"][0][0][0] += 1e-9
    write(bad)
    with pytest.raises(CertificateError, match="network_sha256"):
        Certificate.load(path)
    bad["network_sha256"] = Network.from_dict(bad["network"]).sha256()  # forger updates the hash
    write(bad)
    with pytest.raises(CertificateError, match="fingerprint"):
        Certificate.load(path)
    bad = json.loads(json.dumps(data))
    bad["P"][0][0] *= 1.001
    write(bad)
    with pytest.raises(CertificateError, match="fingerprint"):
        Certificate.load(path)
    bad = json.loads(json.dumps(data))
    bad["status"] = "infeasible"
    write(bad)
    with pytest.raises(CertificateError, match="fingerprint"):
        Certificate.load(path)


def test_a_forged_certified_file_is_verified_on_load(tmp_path) -> None:
    # a forger shrinks P and Q (a wider set) and drops or recomputes the fingerprint
    cert = thm3()
    path = tmp_path / "forged.json"
    data = cert.to_dict()
    data.pop("fingerprint_sha256")
    path.write_text(json.dumps(data))
    with pytest.raises(CertificateError, match="fingerprint"):
        Certificate.load(path)
    forged = forge(cert, P=cert.P * 1e-4, Q=cert.Q * 1e-4)
    forged.save(path)
    with pytest.raises(CertificateError):
        Certificate.load(path)
    cert.save(path)
    assert Certificate.load(path).certified  # the genuine file still loads


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("not json", "cannot read"),
        ("[1, 2]", "one JSON object"),
        ("{}", "network"),
        ('{"network": {"weights": [[[1.0]]], "biases": [[0.0]]}}', "network_sha256"),
    ],
)
def test_unreadable_files(tmp_path, content: str, match: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(CertificateError, match=match):
        Certificate.load(path)
    with pytest.raises(CertificateFormatError):
        Certificate.load(tmp_path / "missing.json")


def test_level_contains_and_reference_range_thm2() -> None:
    cert = thm2()
    xs = cert.xt_star(0.0)
    np.testing.assert_allclose(cert.level(xs, 0.0), 0.0, atol=1e-20)
    rng = np.random.default_rng(0)
    xt = xs + 0.05 * rng.standard_normal((4, 5, 3))
    lev = cert.level(xt, np.zeros(1))
    assert lev.shape == (4, 5)
    np.testing.assert_array_equal(cert.contains(xt), lev <= 1)
    assert np.isinf(cert.level(xs, 0.1))  # Thm 2 says nothing about another reference
    assert not cert.contains(xs, 0.1)
    lo, hi = cert.reference_range
    assert lo.shape == hi.shape == (1,) and lo[0] == hi[0] == 0.0


def test_level_and_slices_thm3() -> None:
    cert = thm3()
    lo, hi = cert.reference_range
    r = np.array([0.5 * hi[0]])
    q = float((r - cert.r_nom) @ cert.Q @ (r - cert.r_nom))
    pts = cert.ellipse_slice(r, dims=(0, 1), n_points=64)
    assert pts.shape == (64, 2)
    xs = cert.xt_star(r)
    full = np.tile(xs, (64, 1))
    full[:, :2] = pts
    np.testing.assert_allclose(cert.level(full, r), 1.0, rtol=1e-9)
    np.testing.assert_allclose(cert.level(xs, r), q)
    assert cert.ellipse_slice(np.array([hi[0] * 1.01])).shape == (0, 2)
    # batched over references, xt* nonlinear in r (the network sees r)
    rs = np.linspace(lo[0], hi[0], 7)[:, None]
    stars = cert.xt_star(rs)
    np.testing.assert_allclose(stars[3], cert.xt_star(rs[3]))
    assert cert.contains(stars, rs).all()
    assert not cert.contains(cert.xt_star(hi * 1.01), hi * 1.01)
    with pytest.raises(ValueError, match="dims"):
        cert.ellipse_slice(r, dims=(0, 0))


def test_thm1_semantics() -> None:
    plant = Plant(np.array([[0.6, 0.1], [0.0, 0.5]]), np.array([[0.0], [0.5]]), np.array([[1.0, 0.0]]), 0.1)
    net = Network((0.2 * np.ones((2, 2)), 0.2 * np.ones((1, 2))), (np.zeros(2), np.zeros(1)))
    cert = certify(net, theorem="global", plant=plant, k_xi=0.1)
    assert cert.certified, cert.reason
    assert np.isinf(cert.state_volume())
    lo, hi = cert.reference_range
    assert np.isneginf(lo).all() and np.isposinf(hi).all()
    assert cert.contains(np.full(3, 1e3), 5.0)
    assert cert.level(cert.xt_star(2.0), 2.0) == pytest.approx(0.0, abs=1e-12)
    d = json.loads(cert.to_json())
    assert d["reference_range"] == [["-inf"], ["inf"]]
    Certificate.from_dict(d).verify()


def _linear_thm3(gamma: float) -> Certificate:
    """Thm 3 for a network of identity layers: ``xt*(r)`` is affine in ``r``, so the union of
    the ellipses is the projection of ``E_PQ`` onto ``xt``, an ellipsoid with shape matrix
    ``P^-1 + S Q^-1 S'`` (``S = d xt* / d r``)."""
    Kx, kxi = lqr_gains()
    plant = pendulum()
    loop = TrackingLoop(plant, kxi)
    row = np.hstack([-Kx, gamma * Kx @ loop.M])  # u~ = -Kx (x - gamma M r), w0 = [x; r]
    net = Network((np.vstack([row, row]), np.array([[0.5, 0.5]])), (np.zeros(2), np.zeros(1)), ("identity",))
    cert = certify(net, theorem="reference-set", d=0.3, k_xi=kxi, objective="range")
    assert cert.certified, cert.reason
    return cert


@pytest.mark.parametrize("gamma", [0.7, 0.95])
def test_state_volume_thm3_is_exact_for_an_affine_steady_state(gamma: float) -> None:
    cert = _linear_thm3(gamma)
    S = (cert.xt_star(np.array([1.0])) - cert.xt_star(np.array([0.0])))[:, None]
    shape = np.linalg.inv(cert.P) + S @ np.linalg.inv(cert.Q) @ S.T
    exact = 4.0 / 3.0 * np.pi * np.sqrt(np.linalg.det(shape))
    single = 4.0 / 3.0 * np.pi / np.sqrt(np.linalg.det(cert.P))  # the slice at r_nom
    assert exact > 1.2 * single  # the steady state moves: the union is more than one slice
    vol = cert.state_volume(n_samples=16384)
    assert vol == pytest.approx(exact, rel=0.03)
    assert vol == cert.state_volume(n_samples=16384)  # fixed draws
    assert cert.state_volume(n_samples=16384, seed=4) == pytest.approx(exact, rel=0.03)


def test_state_volume_thm2_is_the_ellipsoid_volume() -> None:
    cert = thm2()
    n = cert.P.shape[0]
    # unit ball volume in n dimensions times det(P)^-1/2, by a route independent of lgamma
    ball = {2: np.pi, 3: 4.0 / 3.0 * np.pi, 4: np.pi**2 / 2}[n]
    assert cert.state_volume() == pytest.approx(ball / np.sqrt(np.linalg.det(cert.P)), rel=1e-10)
    failed = certify(saturated_net(), theorem="global", k_xi=lqr_gains()[1])
    assert failed.P is None, failed.status
    with pytest.raises(CertificateError, match="no certified set"):
        failed.state_volume()


def test_state_volume_thm3_union_of_ellipses() -> None:
    """Nonlinear xt*(r): the union contains the r_nom slice, and the default estimate agrees
    with a much denser and larger one."""
    cert = thm3()
    vol = cert.state_volume()
    single = 4.0 / 3.0 * np.pi / np.sqrt(np.linalg.det(cert.P))
    assert vol > 1.2 * single
    assert vol == pytest.approx(cert.state_volume(n_references=2049, n_samples=32768, seed=7), rel=0.04)
    with pytest.raises(ValueError, match="n_references"):
        cert.state_volume(n_references=1)


def test_verify_widens_beta_to_a_looser_stored_rule_never_tightens() -> None:
    """A certificate of the earlier, looser beta rule (sup phi' over the box) is checked with its
    own beta; a stored beta below the recomputed sound one is rejected (issue 12)."""
    cert = thm2()
    fresh = cert.recompute_sectors()
    looser = forge(cert, beta=cert.beta + 0.1)
    assert np.array_equal(sectors_to_check(looser, fresh).beta, cert.beta + 0.1)
    assert np.array_equal(sectors_to_check(cert, fresh).beta, fresh.beta)
    with pytest.raises(CertificateError, match="beta"):
        forge(cert, beta=cert.beta - 1e-3).verify()
