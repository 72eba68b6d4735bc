"""The certificate penalty: equal to the numpy LMIs at a certificate, differentiable, steering."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import imitation as im
from agents.certified.loss import (
    CertificatePenalty,
    PenaltyConfig,
    TorchNetwork,
    actor_linears,
    attach_to_optimizer,
)
from agents.certified.updates import load_network
from gym_nntrack import certify, default_network, pendulum
from gym_nntrack.certify.lmi import lmi_structure, main_lmi, region_slack

MODE = "state_reference"


def _policy_at_default() -> object:
    plant = pendulum()
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=0)
    load_network(pol, default_network())
    return pol


@pytest.mark.parametrize("theorem", ["local", "reference-set"])
def test_matches_numpy_lmis_at_the_certificate(theorem: str) -> None:
    cert = certify(default_network(), theorem=theorem, d=0.345)
    assert cert.certified
    pen = CertificatePenalty(cert, TorchNetwork(cert.network, []), PenaltyConfig(tau=0.0))
    alpha, beta, _ = pen.sectors()
    # the sectors recomputed from the weights are the certificate's (up to its outward rounding)
    np.testing.assert_allclose(alpha.numpy(), cert.alpha, atol=1e-12)
    np.testing.assert_allclose(beta.numpy(), cert.beta, atol=1e-12)
    s = lmi_structure(cert.network, cert.loop, theorem)
    F = main_lmi(s, cert.P, cert.lam, cert.alpha, cert.beta)
    np.testing.assert_allclose(pen.main_lmi().detach().numpy(), F, rtol=0, atol=1e-9 * np.abs(F).max())
    np.testing.assert_allclose(pen.region_ratios().detach().numpy(), region_slack(s, cert.P, cert.Q, cert.d))
    with torch.no_grad():
        main, region = pen.terms()
    assert float(main) == 0.0 and float(region) == 0.0  # certified: no violation without margin


def test_positive_when_the_weights_break_the_lmis_and_descends() -> None:
    pol = _policy_at_default()
    cert = certify(default_network(), theorem="reference-set")
    lins = actor_linears(pol)
    net = TorchNetwork(im.policy_network(pol, pendulum(), MODE), lins)
    pen = CertificatePenalty(cert, net, PenaltyConfig(tau=0.0))
    assert pen.value() == 0.0
    with torch.no_grad():
        lins[1].weight.mul_(3.0)  # hidden-to-hidden weights up: the main LMI fails (docs/design.md section 5)
        lins[0].weight.mul_(2.0)  # first layer up: the region rows fail
    with torch.no_grad():
        main, region = pen.terms()
    assert float(main) > 0 and float(region) > 0
    before = pen.value()
    opt = torch.optim.SGD([p for lin in lins for p in lin.parameters()], lr=1e-3)
    for _ in range(20):
        opt.zero_grad()
        pen().backward()
        opt.step()
    assert pen.value() < 0.5 * before


def test_optimizer_hook_adds_the_penalty_gradient() -> None:
    pol = _policy_at_default()
    cert = certify(default_network(), theorem="reference-set")
    lins = actor_linears(pol)
    with torch.no_grad():
        lins[1].weight.mul_(3.0)
    pen = CertificatePenalty(cert, TorchNetwork(im.policy_network(pol, pendulum(), MODE), lins))
    params = [p for lin in lins for p in lin.parameters()]
    opt = torch.optim.SGD(params, lr=1e-3)
    handle = attach_to_optimizer(opt, pen)
    before = pen.value()
    for _ in range(10):
        opt.zero_grad()
        for p in params:  # a zero task loss: only the hook's gradient moves the weights
            p.grad = torch.zeros_like(p)
        opt.step()
    assert pen.value() < before
    handle.remove()
    w = lins[1].weight.detach().clone()
    opt.zero_grad()
    for p in params:
        p.grad = torch.zeros_like(p)
    opt.step()
    assert torch.equal(w, lins[1].weight.detach())  # detached: nothing added any more


def test_target_range_activates_the_region_rows() -> None:
    cert = certify(default_network(), theorem="reference-set")
    half = float(cert.reference_range[1][0])
    net = TorchNetwork(cert.network, [])
    assert CertificatePenalty(cert, net, PenaltyConfig(tau=0.0)).value() == 0.0
    with torch.no_grad():
        _, region = CertificatePenalty(cert, net, PenaltyConfig(tau=0.0, target_range=3 * half)).terms()
    assert float(region) > 0


def test_bad_inputs() -> None:
    cert = certify(default_network(), theorem="reference-set")
    pol = _policy_at_default()
    lins = actor_linears(pol)
    with torch.no_grad():
        lins[0].weight.add_(1.0)
    with pytest.raises(ValueError, match="does not match"):
        TorchNetwork(default_network(), lins)
    with pytest.raises(ValueError, match="Thm 2 or Thm 3"):
        CertificatePenalty(certify(default_network(), theorem="global"), TorchNetwork(cert.network, []))
    for bad in ({"weight": -1.0}, {"tau": 1.0}, {"target_range": 0.0}):
        with pytest.raises(ValueError):
            PenaltyConfig(**bad)


def test_relaxed_anchor_is_never_a_certificate() -> None:
    from agents.certified.relaxed import relaxed_anchor

    net = default_network()
    broken = type(net)(
        (net.weights[0], 10 * net.weights[1], *net.weights[2:]), net.biases, net.activations, net.Hx, net.Hr
    )
    assert not certify(broken, theorem="reference-set").certified
    anchor = relaxed_anchor(broken)
    assert anchor is not None and anchor.status == "not_certified" and "anchor" in anchor.reason
    assert anchor.P is not None and np.linalg.eigvalsh(anchor.P).min() >= 1 - 1e-6  # P >= I
    pen = CertificatePenalty(anchor, TorchNetwork(broken, []), PenaltyConfig(tau=0.0))
    with torch.no_grad():
        main, _ = pen.terms()
    assert float(main) > 0  # the relaxation's t > 0 shows up as a violated main LMI


def test_reference_only_keeps_the_value_and_moves_only_the_reference_block() -> None:
    """Same region ratios; the gradient no longer reaches the state-only column of ``W^0``."""
    cert = certify(default_network(), theorem="reference-set")
    half = float(cert.reference_range[1][0])
    pol = _policy_at_default()
    lins = actor_linears(pol)
    net = TorchNetwork(im.policy_network(pol, pendulum(), MODE), lins)
    grads = {}
    for only in (False, True):
        cfg = PenaltyConfig(tau=0.0, target_range=3 * half, reference_only=only)
        pen = CertificatePenalty(cert, net, cfg)
        ratios = pen.region_ratios()
        grads[only] = torch.autograd.grad(torch.sum(ratios), lins[0].weight)[0]
        grads[(only, "value")] = ratios.detach()
    torch.testing.assert_close(grads[(True, "value")], grads[(False, "value")])
    # w0 = [theta, omega, r]; D = Hx M + Hr = [1, ~0 (-4.6e-15), 1]: omega's column is in the
    # state block only (up to the rounding of M)
    full = float(grads[False][:, 1].abs().max())
    assert full > 1e-3
    assert float(grads[True][:, 1].abs().max()) <= 1e-9 * full
    assert float(grads[True][:, 2].abs().max()) > 0  # the reference column still steers
