"""Certified behaviour cloning: ends certified where plain BC does not; every file verifies."""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest

from agents import imitation as im
from agents.certified.imitation import (
    CertifiedBCConfig,
    NotCertifiedError,
    certified_behaviour_cloning,
    load_params,
)
from agents.certified.updates import (
    CertifyConfig,
    certificate_path,
    certify_network,
    half_range,
    load_network,
)
from agents.mpc import TrackingMPC
from gym_nntrack import Certificate, Network, default_network, pendulum

MODE = "state_reference"
#: measured (3 seeds, this budget): plain BC from the shipped network ends not_certified /
#: infeasible (MSE 4-5e-4), certified BC certified (MSE 1.0-2.0e-3 depending on the CPU),
#: about 4 s per run
EPOCHS = 30
#: "it imitates": the MSE is below this fraction of the best constant policy's MSE on the same
#: data (the variance of the expert actions, measured in the test; 0.15 on this dataset), i.e.
#: R^2 >= 0.95. Measured: certified BC 0.007-0.013 of it, the untrained network ~0.98.
IMITATES = 0.05


@pytest.fixture(scope="module")
def data() -> im.Dataset:
    return im.mpc_dataset(TrackingMPC(pendulum()), MODE, n_trajectories=16, steps=60, seed=0, progress=False)


def _policy(seed: int, load: bool = True) -> object:
    plant = pendulum()
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=seed)
    if load:
        load_network(pol, default_network())  # both runs start from the same certified network
    return pol


def _constant_mse(data: im.Dataset) -> float:
    """MSE of the best constant policy (the mean expert action) on ``data``."""
    return float(np.mean((data.act - data.act.mean(axis=0)) ** 2))


def _policy_mse(policy: object, data: im.Dataset) -> float:
    import torch

    obs = torch.as_tensor(data.obs, dtype=torch.float32)
    with torch.no_grad():
        u = policy.get_distribution(obs).mode().numpy()  # type: ignore[attr-defined]
    return float(np.mean((u - data.act) ** 2))


def _imitates(mse: float, data: im.Dataset) -> bool:
    return mse < IMITATES * _constant_mse(data)


def test_imitation_check_can_fail(data: im.Dataset) -> None:
    """The criterion used below rejects policies that do not imitate (zero, untrained)."""
    assert _constant_mse(data) > 0
    assert not _imitates(float(np.mean(data.act**2)), data)  # the zero action
    assert not _imitates(_policy_mse(_policy(0, load=False), data), data)  # untrained network
    assert _imitates(_policy_mse(_policy(0), data), data)  # the shipped network imitates MPC


@pytest.mark.parametrize("seed", [0, 1])
def test_certified_where_plain_bc_is_not(data: im.Dataset, seed: int, tmp_path: os.PathLike[str]) -> None:
    plant = pendulum()
    plain = _policy(seed)
    im.behaviour_cloning(plain, data, epochs=EPOCHS, batch_size=64, hidden_l2=0, seed=seed, progress=False)
    assert not certify_network(im.policy_network(plain, plant, MODE), CertifyConfig()).certified

    pol = _policy(seed)
    cfg = CertifiedBCConfig(epochs=EPOCHS, batch_size=64, check_every=5, seed=seed)
    res = certified_behaviour_cloning(pol, data, CertifyConfig(), cfg, out_dir=tmp_path)
    final = certify_network(im.policy_network(pol, plant, MODE), CertifyConfig())  # from scratch
    assert final.certified and final.network_sha256 == res.network.sha256()
    assert res.final_mse == pytest.approx(_policy_mse(pol, data), rel=1e-5)
    assert _imitates(res.final_mse, data), (res.final_mse, _constant_mse(data))  # it does imitate
    # every checkpoint, the best and the final file verify against the network beside them
    nets = sorted(glob.glob(os.path.join(tmp_path, "*.npz")))
    assert {"best.npz", "final.npz"} <= {os.path.basename(p) for p in nets}
    assert len(nets) >= 4
    for path in nets:
        cert = Certificate.load(certificate_path(path))
        assert cert.certified and cert.network_sha256 == Network.load(path).sha256()
    st = res.stats
    assert st["checks"] == st["accepted"] + st["shortened"] + st["rejected"] + st["uncertified_start"]


def test_target_not_met_keeps_the_widest(data: im.Dataset) -> None:
    pol = _policy(0)
    res = certified_behaviour_cloning(
        pol,
        data,
        CertifyConfig(target_range=50.0),
        CertifiedBCConfig(epochs=10, batch_size=64, check_every=5),
    )
    assert res.target_met is False and "NOT met" in res.message
    widest = max(h["half_range"] for h in res.history if "half_range" in h)
    assert half_range(res.best_certificate) == pytest.approx(widest)
    load_params(pol, res.best_params)
    assert im.policy_network(pol, pendulum(), MODE).sha256() == res.best_network.sha256()


def test_never_certified_raises_and_writes_nothing(data: im.Dataset, tmp_path: os.PathLike[str]) -> None:
    pol = _policy(0, load=False)  # random init; 2 epochs cannot reach a certified network
    with pytest.raises(NotCertifiedError, match="nothing was written") as info:
        certified_behaviour_cloning(
            pol, data, CertifyConfig(), CertifiedBCConfig(epochs=2, check_every=1), out_dir=tmp_path
        )
    assert [h["status"] for h in info.value.history] == ["uncertified"] * 3
    assert os.listdir(tmp_path) == []


def test_bad_input(data: im.Dataset) -> None:
    pol = _policy(0)
    with pytest.raises(ValueError, match="empty"):
        certified_behaviour_cloning(pol, im.Dataset(*(a[:0] for a in data.astuple())))
    bad = im.Dataset(data.obs.copy(), data.act.copy(), data.x, data.r)
    bad.act[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        certified_behaviour_cloning(pol, bad)
    with pytest.raises(ValueError, match="does not exist"):
        certified_behaviour_cloning(pol, data, out_dir="/nonexistent/dir")
    for kw in ({"epochs": 0}, {"mu_growth": 0.5}, {"mu0": -1.0}):
        with pytest.raises(ValueError):
            CertifiedBCConfig(**kw)


def test_steering_settings(data: im.Dataset) -> None:
    cfg = CertifiedBCConfig(steer_margin=1.3, reference_only=True)
    pen = cfg.penalty(2.0, 0.5)
    assert pen.weight == 2.0 and pen.target_range == pytest.approx(0.65) and pen.reference_only
    assert cfg.penalty(1.0, None).target_range is None
    with pytest.raises(ValueError, match="steer_margin"):
        CertifiedBCConfig(steer_margin=0.9)


def test_hold_target_sets_the_updaters_range_floor(data: im.Dataset, monkeypatch: pytest.MonkeyPatch) -> None:
    """``hold_target`` hands the target to :class:`CertifiedUpdater` as its range floor; without
    it there is no floor (the floor itself:
    ``test_certified_init.test_range_floor_refuses_a_narrower_certificate``)."""
    import agents.certified.imitation as cbc

    floors = []

    class Recording(cbc.CertifiedUpdater):
        def __init__(self, *args: object, **kwargs: object) -> None:
            floors.append(kwargs.get("range_floor"))
            super().__init__(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(cbc, "CertifiedUpdater", Recording)
    for hold in (True, False):
        certified_behaviour_cloning(
            _policy(0),
            data,
            CertifyConfig(target_range=0.3),
            CertifiedBCConfig(epochs=1, batch_size=64, check_every=1, hold_target=hold),
        )
    assert floors == [0.3, None]
