"""Certified updates: the line search never leaves certification; files verify."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from agents import imitation as im
from agents.certified.loss import actor_linears
from agents.certified.updates import (
    CertifiedUpdater,
    CertifyConfig,
    certificate_path,
    load_network,
    write_certified,
)
from gym_nntrack import Certificate, Network, certify, default_network, pendulum

MODE = "state_reference"


def _policy(load: bool = True) -> object:
    plant = pendulum()
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=0)
    if load:
        load_network(pol, default_network())
    return pol


def _independently_certified(updater: CertifiedUpdater) -> bool:
    """Export the policy as it is now and certify it from scratch (not the updater's record)."""
    net = updater.export()
    assert updater.certificate is not None and net.sha256() == updater.certificate.network_sha256
    return certify(net, theorem=updater.cfg.theorem, d=updater.cfg.d).certified


@pytest.mark.parametrize("theorem", ["local", "reference-set"])
def test_injected_breaking_update_is_shortened_or_rejected(theorem: str) -> None:
    pol = _policy()
    up = CertifiedUpdater(pol, CertifyConfig(theorem=theorem))
    assert up.check() == "accepted"
    theta0 = up._get()
    lins = actor_linears(pol)
    with torch.no_grad():  # the update that breaks the LMIs: hidden weights x 10
        lins[1].weight.mul_(10.0)
    assert not certify(up.export(), theorem=theorem).certified  # the injection really breaks it
    status = up.check()
    assert status in ("shortened", "rejected")
    assert _independently_certified(up)
    if status == "rejected":
        assert all(torch.equal(a, b) for a, b in zip(theta0, up._get(), strict=True))
    else:
        assert 0 < up.stats.steps[-1] < 1
    assert up.stats.shortened + up.stats.rejected == 1 and up.stats.accepted == 1


def test_line_search_takes_a_certified_partial_step() -> None:
    pol = _policy()
    up = CertifiedUpdater(pol, CertifyConfig(), halvings=6)
    up.check()
    lins = actor_linears(pol)
    with torch.no_grad():  # a large step along a direction whose small multiples certify
        lins[1].weight.mul_(1.0 + 2.4)  # x 1.2 certifies, x 1.5 does not
    assert up.check() == "shortened"
    assert _independently_certified(up)
    assert up.stats.steps[-1] < 1
    # the kept parameters lie on the segment: W1 = (1 + 2.4 t) W1_0
    W1 = lins[1].weight.detach().double().numpy()
    np.testing.assert_allclose(W1, (1 + 2.4 * up.stats.steps[-1]) * default_network().weights[1], rtol=1e-5)


def test_small_update_is_accepted_and_repeat_check_is_free() -> None:
    pol = _policy()
    up = CertifiedUpdater(pol, CertifyConfig())
    up.check()
    with torch.no_grad():
        actor_linears(pol)[2].weight.mul_(1.001)
    assert up.check() == "accepted"
    assert up.check() == "unchanged" and up.stats.checks == 2
    assert _independently_certified(up)


def test_uncertified_start_emits_nothing(tmp_path: os.PathLike[str]) -> None:
    up = CertifiedUpdater(_policy(load=False), CertifyConfig())  # random init: not stabilising
    assert up.check() == "uncertified"
    assert up.certificate is None and up.stats.uncertified_start == 1
    with pytest.raises(RuntimeError, match="no certified policy"):
        up.emit(os.path.join(tmp_path, "x.npz"))
    assert os.listdir(tmp_path) == []


def test_emit_writes_verified_files(tmp_path: os.PathLike[str]) -> None:
    up = CertifiedUpdater(_policy(), CertifyConfig())
    up.check()
    npath, cpath = up.emit(os.path.join(tmp_path, "ckpt"))
    assert npath.endswith("ckpt.npz") and cpath == certificate_path(npath)
    back = Certificate.load(cpath)  # verifies
    assert back.certified and back.network_sha256 == Network.load(npath).sha256()


def test_write_certified_refuses(tmp_path: os.PathLike[str]) -> None:
    net = default_network()
    bad = certify(net, theorem="global")  # Thm 1 is infeasible for this network
    assert not bad.certified
    with pytest.raises(ValueError, match="refusing"):
        write_certified(net, bad, os.path.join(tmp_path, "a.npz"))
    other = Network(tuple(2 * W for W in net.weights), net.biases, net.activations, net.Hx, net.Hr)
    with pytest.raises(ValueError, match="hash"):
        write_certified(other, certify(net, theorem="local"), os.path.join(tmp_path, "b.npz"))
    assert os.listdir(tmp_path) == []


def test_config_validation() -> None:
    for bad in (
        {"theorem": "global"},
        {"objective": "range", "theorem": "local"},
        {"d": 0.0},
        {"target_range": 0.5, "theorem": "local"},
        {"target_range": -1.0},
    ):
        with pytest.raises(ValueError):
            CertifyConfig(**bad)


def test_exception_in_line_search_restores_the_certified_parameters() -> None:
    """An exception mid line search (here from the ``admissible`` hook) must not leave the
    policy with uncertified interpolated weights that the next check calls "unchanged"."""
    from agents.certified.updates import CarryConfig

    pol = _policy()
    seen: dict[str, object] = {"armed": False, "moved": False}

    def admissible(cert: Certificate) -> bool:
        if not seen["armed"]:
            return True
        seen["moved"] = not all(torch.equal(a, b) for a, b in zip(theta0, up._get(), strict=True))
        raise ValueError("xt contains NaN or inf")  # e.g. Certificate.contains on a bad env state

    cfg = CertifyConfig(eps=1e-2)
    up = CertifiedUpdater(pol, cfg, carry=CarryConfig(), admissible=admissible, halvings=0)
    assert up.check() == "accepted"
    theta0 = up._get()
    with torch.no_grad():  # a breaking update: the full step fails, the carried ladder runs
        actor_linears(pol)[1].weight.mul_(10.0)
    seen["armed"] = True
    with pytest.raises(ValueError, match="NaN"):
        up.check()
    assert seen["moved"]  # the exception came while the parameters were interpolated
    assert all(torch.equal(a, b) for a, b in zip(theta0, up._get(), strict=True))
    assert up.certificate is not None and up.export().sha256() == up.certificate.network_sha256
    assert up.stats.failed == 1
    seen["armed"] = False
    assert up.check() in ("unchanged", "accepted")  # truthful either way: these are certified
    assert up.export().sha256() == up.certificate.network_sha256
