"""The error-coordinate structure: projection, certified start, clip-box penalty, certified BC."""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest

from agents import imitation as im
from agents.certified.imitation import CertifiedBCConfig, NotCertifiedError, certified_behaviour_cloning
from agents.certified.loss import actor_linears
from agents.certified.structure import Structure, StructureConfig, clip_box_penalty, structured_init
from agents.certified.updates import CertifyConfig, certificate_path, certify_network, half_range
from agents.export import export_policy
from agents.mpc import TrackingMPC
from gym_nntrack import Certificate, Network, pendulum
from gym_nntrack.certify.sectors import first_layer_box, propagate_boxes

MODE = "state_reference"
D = 0.345


def _policy(seed: int = 0) -> object:
    plant = pendulum()
    return im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=seed)


def _structure(policy: object, c_max: float = 0.5) -> Structure:
    return Structure(actor_linears(policy), pendulum(), CertifyConfig(), c_max)


def test_projection_separates_the_two_roles() -> None:
    """After ``project`` the feedback rows have ``c = 0``, the last row ``a = 0`` and ``|c| <= c_max``;
    a random first layer has neither (so the checks can fail)."""
    import torch

    pol = _policy()
    st = _structure(pol, c_max=0.2)
    W0 = actor_linears(pol)[0].weight
    with torch.no_grad():
        W0.copy_(torch.randn(W0.shape, generator=torch.Generator().manual_seed(3)))
    assert np.max(np.abs(st.reference_blocks()[:-1])) > 0.1 and st.state_blocks()[-1] > 0.1
    st.project()
    c, a = st.reference_blocks(), st.state_blocks()
    np.testing.assert_allclose(c[:-1], 0.0, atol=1e-6)
    assert a[-1] < 1e-6 and abs(c[-1]) == pytest.approx(0.2, rel=1e-6)
    assert np.all(a[:-1] > 0)  # the feedback rows keep their state blocks
    before = W0.detach().clone()
    st.project()
    np.testing.assert_allclose(W0.detach().numpy(), before.numpy(), atol=1e-7)  # a projection


def test_c_max_from_the_target() -> None:
    cfg = StructureConfig(range_margin=1.1)
    assert cfg.c_max(CertifyConfig(target_range=0.5)) == pytest.approx(D / 0.55)
    assert StructureConfig(reference_gain=0.4).c_max(CertifyConfig()) == 0.4
    with pytest.raises(ValueError, match="target range"):
        cfg.c_max(CertifyConfig())
    with pytest.raises(ValueError, match="range_margin"):
        StructureConfig(range_margin=0.9)


def test_structured_start_certifies_with_range_d_over_c() -> None:
    """Only the reference neuron sees ``r``, so ``Q`` sits in its region row alone: the trace
    and the range objective give the same half-range ``d / |c|``."""
    plant = pendulum()
    pol = _policy(1)
    cfg = CertifyConfig(target_range=0.5)
    net, cert, st = structured_init(pol, cfg, plant, StructureConfig())
    assert cert.certified
    c = st.reference_blocks()
    np.testing.assert_allclose(c[:-1], 0.0, atol=1e-6)
    expected = D / abs(c[-1])
    assert expected == pytest.approx(0.5 * 1.05, rel=1e-6)
    assert half_range(cert) == pytest.approx(expected, rel=1e-3)
    wide = certify_network(net, CertifyConfig(objective="range"), plant)
    assert half_range(wide) == pytest.approx(expected, rel=1e-3)
    # the steady input of the reference path is the plant's u* = M_u r at small r
    obs = im.observations(plant, MODE, np.array([[0.1, 0.0]]), np.array([[0.1]]))
    assert float(net(obs[0])[0]) == pytest.approx(-0.73575 * 0.1, rel=0.02)


def test_a_wide_target_needs_the_feedback_margin() -> None:
    """Range 1.05: the reference path's steady input ``|M_u| r`` takes ~0.72 of the clip's box.
    At the default feedback margin (1.8) the box leaves the clip: refused, with the solver's
    reason; at margin 4 the start certifies with half-range ``d / |c| = 1.05``."""
    from agents.certified.init import InitError

    cfg = CertifyConfig(target_range=1.0)
    with pytest.raises(InitError, match="did not certify"):
        structured_init(_policy(), cfg, pendulum(), StructureConfig())
    _, cert, _ = structured_init(_policy(), cfg, pendulum(), StructureConfig(feedback_margin=4.0))
    assert half_range(cert) == pytest.approx(1.05, rel=1e-3)


def test_a_one_neuron_layer_is_refused() -> None:
    from agents.certified.init import InitError

    plant = pendulum()
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), net_arch=(5, 1), seed=0)
    with pytest.raises(InitError, match="two neurons"):
        structured_init(pol, CertifyConfig(target_range=0.5), plant, StructureConfig())


def test_clip_box_penalty_matches_the_interval_bound() -> None:
    """The torch box equals :func:`propagate_boxes` of the exported network (the clip's input is
    its last layer); the penalty is 0 inside the clip and positive once the output layer is
    scaled up."""
    import torch

    plant = pendulum()
    pol = _policy(2)
    net, _, st = structured_init(pol, CertifyConfig(target_range=0.5), plant, StructureConfig())
    lo1, hi1 = first_layer_box(net.biases[0], D)
    los, his = propagate_boxes(net, lo1, hi1)
    assert his[-1][0] < 1.0  # certified: the clip is linear on its box
    assert float(clip_box_penalty(st, net, D, 0.0).detach()) == 0.0
    margin = 1.0 - 0.5 * float(his[-1][0])  # asks for the box inside +-0.5 |hi|
    want = max(0.0, his[-1][0] - 0.5 * his[-1][0]) ** 2 + max(0.0, -0.5 * his[-1][0] - los[-1][0]) ** 2
    assert float(clip_box_penalty(st, net, D, margin).detach()) == pytest.approx(want, rel=1e-4)
    with torch.no_grad():
        actor_linears(pol)[-1].weight.mul_(3.0)
    assert float(clip_box_penalty(st, export_policy(pol, mode=MODE, plant=plant), D, 0.0).detach()) > 0


@pytest.fixture(scope="module")
def data() -> im.Dataset:
    return im.mpc_dataset(TrackingMPC(pendulum()), MODE, n_trajectories=16, steps=60, seed=0, progress=False)


@pytest.mark.parametrize(("objective", "target", "margin"), [("trace", 0.5, 1.8), ("range", 1.0, 4.0)])
def test_structured_certified_bc_keeps_the_structure_and_the_range(
    data: im.Dataset, tmp_path: os.PathLike[str], objective: str, target: float, margin: float
) -> None:
    """Small budget: every file verifies, the first layer stays on the structure, the emitted
    policies meet the target range, and the fit improves on the start."""
    cert_cfg = CertifyConfig(objective=objective, target_range=target)
    cfg = CertifiedBCConfig(
        epochs=20, batch_size=64, lr=3e-3, check_every=5, mu0=0.0, mu_min=0.0, project=False,
        structure=StructureConfig(feedback_margin=margin), seed=0,
    )  # fmt: skip
    pol = _policy(0)
    res = certified_behaviour_cloning(pol, data, cert_cfg, cfg, out_dir=tmp_path)
    assert res.target_met and res.best_certificate.certified
    assert half_range(res.best_certificate) >= target
    trace = certify_network(res.best_network, CertifyConfig(), pendulum())  # plain trace objective
    assert half_range(trace) >= target
    assert res.best_mse < res.losses[0]
    c = res.best_network.weights[0] @ np.array([1.0, 0.0, 1.0])  # W0 (Hx M + Hr), M = [1; 0]
    np.testing.assert_allclose(c[:-1], 0.0, atol=1e-6)
    np.testing.assert_allclose(res.best_network.weights[0][-1, :2], 0.0, atol=1e-7)
    files = sorted(glob.glob(os.path.join(tmp_path, "*.npz")))
    assert len(files) >= 3
    for f in files:
        cert = Certificate.load(certificate_path(f))  # re-verifies
        assert cert.certified and cert.network_sha256 == Network.load(f).sha256()
        assert half_range(cert) >= target


def test_structured_bc_reports_an_uncertifiable_start(data: im.Dataset) -> None:
    cfg = CertifiedBCConfig(epochs=2, structure=StructureConfig())
    with pytest.raises(NotCertifiedError, match="error coordinates"):
        certified_behaviour_cloning(_policy(), data, CertifyConfig(target_range=1.0), cfg)
