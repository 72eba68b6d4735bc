"""Carried certificates: the last solve's multipliers for a new network, checked, never assumed."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from agents import imitation as im
from agents.certified.carry import carry_certificate, region_scale
from agents.certified.loss import actor_linears
from agents.certified.updates import (
    CarryConfig,
    CertifiedUpdater,
    CertifyConfig,
    certify_network,
    half_range,
    load_network,
    write_certified,
)
from gym_nntrack import Certificate, Network, certify, default_network, pendulum
from gym_nntrack.certify.verify import check

MODE = "state_reference"


@pytest.fixture(scope="module")
def anchor() -> Certificate:
    """Thm 3 at d = 0.345 of the shipped network, solved with the margin 1e-2."""
    cert = certify_network(default_network(), CertifyConfig(eps=1e-2))
    assert cert.certified
    return cert


def _perturbed(net: Network, rel: float, seed: int = 0) -> Network:
    rng = np.random.default_rng(seed)
    W = tuple(w * (1.0 + rel * rng.standard_normal(w.shape)) for w in net.weights)
    return Network(W, net.biases, net.activations, net.Hx, net.Hr)


def test_same_network_carries_with_scale_one(anchor: Certificate) -> None:
    c = carry_certificate(anchor, anchor.network)
    assert c.certified and c.solver["name"] == "carried"
    assert c.solver["scale"] == pytest.approx(1.0, abs=1e-5)
    assert half_range(c) == pytest.approx(half_range(anchor), rel=1e-5)
    c.verify()


def test_small_update_carries_and_the_files_verify(anchor: Certificate, tmp_path: os.PathLike[str]) -> None:
    new = _perturbed(anchor.network, 1e-3)
    c = carry_certificate(anchor, new)
    assert c.certified and c.network_sha256 == new.sha256() != anchor.network_sha256
    # the sectors are the new network's own, not the anchor's
    assert not np.allclose(c.v_lo, anchor.v_lo)
    npath, cpath = write_certified(new, c, os.path.join(tmp_path, "carried.npz"))
    back = Certificate.load(cpath)  # re-verified from the file, solver-independent
    assert back.certified and back.network_sha256 == Network.load(npath).sha256()


def test_breaking_update_is_not_carried(anchor: Certificate) -> None:
    net = anchor.network
    broken = Network(
        (net.weights[0], net.weights[1] * 10.0, *net.weights[2:]), net.biases, net.activations, net.Hx, net.Hr
    )
    assert not certify(broken, theorem="reference-set").certified  # it really breaks the LMIs
    c = carry_certificate(anchor, broken)
    assert c.status == "not_certified" and "main LMI" in c.reason
    assert c.P is None and c.lam is None  # no matrices that could pass for a certificate


def test_region_rows_are_restored_by_scaling_the_multipliers(anchor: Certificate) -> None:
    net = anchor.network
    wider = Network((net.weights[0] * 1.01, *net.weights[1:]), net.biases, net.activations, net.Hx, net.Hr)
    c = carry_certificate(anchor, wider)
    assert c.certified  # the main LMI holds: the region rows needed c > 1, the set shrank by sqrt(c)
    scale = c.solver["scale"]
    assert scale > 1.0
    assert half_range(c) == pytest.approx(half_range(anchor) / np.sqrt(scale), rel=1e-3)
    refused = carry_certificate(anchor, wider, max_scale=1.0)
    assert not refused.certified


def test_carried_draft_without_the_scale_fails_the_check(anchor: Certificate) -> None:
    """The scale is needed, not decoration: the unscaled draft leaves the box."""
    import dataclasses

    net = anchor.network
    wider = Network((net.weights[0] * 1.01, *net.weights[1:]), net.biases, net.activations, net.Hx, net.Hr)
    c = carry_certificate(anchor, wider)
    assert c.certified
    s = c.solver["scale"]
    unscaled = dataclasses.replace(
        c, status="not_certified", P=c.P / s, Q=c.Q / s, lam=c.lam / s, fingerprint=""
    )
    assert region_scale(unscaled) > 1.0
    with pytest.raises(ValueError, match="region LMI"):
        check(unscaled)


def _policy() -> object:
    plant = pendulum()
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=0)
    load_network(pol, default_network())
    return pol


def test_updater_carries_small_updates_without_a_solve() -> None:
    pol = _policy()
    up = CertifiedUpdater(pol, CertifyConfig(eps=1e-2), carry=CarryConfig())
    assert up.check() == "accepted" and up.stats.solves == 1
    with torch.no_grad():
        for lin in actor_linears(pol):
            lin.weight.mul_(1.0 + 1e-4)
    assert up.check() == "accepted"
    assert up.stats.solves == 1 and up.stats.carried == 1  # no second solve
    assert up.certificate.solver["name"] == "carried"
    assert certify(up.export(), theorem="reference-set").certified  # from scratch, too


def test_updater_with_carry_never_keeps_an_uncertified_update() -> None:
    pol = _policy()
    up = CertifiedUpdater(pol, CertifyConfig(eps=1e-2), carry=CarryConfig(solve_gap=5), halvings=0)
    assert up.check() == "accepted"
    with torch.no_grad():  # the update that breaks the LMIs
        actor_linears(pol)[1].weight.mul_(10.0)
    status = up.check()
    assert status in ("shortened", "rejected")
    assert up.stats.solves == 1  # solve_gap: the line search ran on carried checks only
    net = up.export()
    assert net.sha256() == up.certificate.network_sha256
    up.certificate.verify()
    assert certify(net, theorem="reference-set").certified


def test_solve_at_accepted_renews_the_anchor_where_the_policy_is() -> None:
    pol = _policy()
    up = CertifiedUpdater(pol, CertifyConfig(eps=1e-2), carry=CarryConfig(solve_at="accepted"), halvings=0)
    assert up.check() == "accepted"
    with torch.no_grad():
        actor_linears(pol)[1].weight.mul_(10.0)
    assert up.check() == "shortened"  # a carried step of the line search
    assert up.stats.solves == 2  # no solve of the broken full update; one where the policy now is
    assert up.certificate.solver.get("name") != "carried"  # the carried step renewed by that solve
    assert up.anchor is up.certificate
    assert up.export().sha256() == up.certificate.network_sha256
    up.certificate.verify()


def test_carried_certificate_says_so_and_claims_only_the_margin_it_meets(
    anchor: Certificate, tmp_path: os.PathLike[str]
) -> None:
    """A carried file must not claim the anchor's solve settings: the objective is "carried",
    and ``eps`` is the margin its main LMI meets (here below the anchor's 1e-2)."""
    rng = np.random.default_rng(3)
    base = anchor.network
    W = list(base.weights)
    W[2] = (
        W[2] * (1 + 0.03 * rng.standard_normal(W[2].shape))
        + 0.009 * rng.standard_normal(W[2].shape) * np.abs(W[2]).mean()
    )
    B = list(base.biases)
    B[2] = B[2] + 0.03 * rng.standard_normal(B[2].shape) * (np.abs(B[2]).mean() + 0.1)
    new = Network(tuple(W), tuple(B), base.activations, base.Hx, base.Hr)
    c = carry_certificate(anchor, new)
    assert c.certified
    met = -(c.margins["main_lmi_max_eig"] + c.margins["main_lmi_error_bound"])
    assert 0 < met < anchor.eps  # the update used up part of the anchor's margin
    assert c.objective == "carried" and c.solver["name"] == "carried"
    assert 0 <= c.eps <= met and c.eps == pytest.approx(met)
    assert c.solver["anchor_eps"] == anchor.eps and c.solver["anchor_objective"] == anchor.objective
    _, cpath = write_certified(new, c, os.path.join(tmp_path, "carried.npz"))
    back = Certificate.load(cpath)
    assert back.objective == "carried" and back.eps == c.eps and back.solver["anchor_eps"] == anchor.eps
