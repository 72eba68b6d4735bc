"""Behaviour cloning / DAgger of the tracking MPC into an SB3 ActorCriticPolicy."""

from __future__ import annotations

import numpy as np
import pytest

from agents import imitation as im
from agents.mpc import TrackingMPC
from gym_nntrack import TrackingLoop, pendulum

MODE = "state_reference"


@pytest.fixture(scope="module")
def setup() -> tuple[TrackingMPC, im.Dataset]:
    mpc = TrackingMPC(pendulum())
    data = im.mpc_dataset(mpc, MODE, n_trajectories=16, steps=60, seed=0, progress=False)
    return mpc, data


def test_dataset_is_mpc_closed_loop(setup: tuple[TrackingMPC, im.Dataset]) -> None:
    mpc, data = setup
    assert len(data) == 16 * 60
    np.testing.assert_array_equal(data.obs, np.hstack([data.x, data.r]))  # the env's [x, r]
    assert np.all(np.abs(data.act) <= 1.0 + 1e-9)
    i = 7
    np.testing.assert_allclose(data.act[i], mpc.solve(data.x[i], data.r[i]), atol=1e-6)


def test_bc_lowers_loss_and_stabilises(setup: tuple[TrackingMPC, im.Dataset]) -> None:
    mpc, data = setup
    plant = mpc.plant
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=0)
    D = im.reference_direction(plant, MODE)
    res = im.behaviour_cloning(pol, data, epochs=150, batch_size=64, reference_l2=1e-3, reference_direction=D,
                               progress=False)  # fmt: skip
    assert res.final_loss < 0.05 * res.initial_loss
    assert len(res.losses) == 151
    net = im.policy_network(pol, plant, MODE)
    loop = TrackingLoop(plant, k_xi=1.0)
    rng = np.random.default_rng(5)
    r = rng.uniform(-0.2, 0.2, size=(8, 1))
    xt0 = np.hstack([r @ mpc.M.T + rng.uniform(-0.1, 0.1, size=(8, 2)), np.zeros((8, 1))])
    xts, _ = loop.simulate(net, xt0, r, 600)
    # offset-free: the angle reaches every reference (the integrator removes the fit's offset)
    np.testing.assert_allclose(xts[-1, :, 0], r[:, 0], atol=1e-3)
    np.testing.assert_allclose(xts[-1, :, 1], 0.0, atol=1e-3)


def test_hidden_penalty_shrinks_hidden_weights(setup: tuple[TrackingMPC, im.Dataset]) -> None:
    _, data = setup
    plant = pendulum()
    norms = []
    for pen in (0.0, 1e-1):
        pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=0)
        im.behaviour_cloning(pol, data, epochs=30, hidden_l2=pen, progress=False)
        norms.append(sum(float((W.detach() ** 2).sum()) for W in im.hidden_weights(pol)))
    assert norms[1] < 0.5 * norms[0]


def test_dagger_aggregates(setup: tuple[TrackingMPC, im.Dataset]) -> None:
    mpc, data = setup
    plant = mpc.plant
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=0)
    res, agg = im.dagger(
        pol, mpc, MODE, rounds=2, n_trajectories=4, steps=30, x0_range=(-0.1, 0.1), initial=data,
        bc_kwargs={"epochs": 20}, progress=False,
    )  # fmt: skip
    assert res.dataset_sizes[0] == len(data) and res.dataset_sizes[1] > len(data)
    assert len(agg) == res.dataset_sizes[-1]
    new = slice(len(data), len(agg))
    np.testing.assert_allclose(
        agg.act[new][:3], [mpc.solve(x, r) for x, r in zip(agg.x[new][:3], agg.r[new][:3], strict=True)]
    )


def test_bad_dataset() -> None:
    plant = pendulum()
    pol = im.make_policy(im.observation_space(plant, MODE), im.action_space(plant))
    bad = im.Dataset(np.full((4, 3), np.nan), np.zeros((4, 1)), np.zeros((4, 2)), np.zeros((4, 1)))
    with pytest.raises(ValueError, match="NaN"):
        im.behaviour_cloning(pol, bad, epochs=1, progress=False)
    with pytest.raises(ValueError, match="reference_direction"):
        zeros = im.Dataset(*(np.zeros_like(a) for a in bad.astuple()))
        im.behaviour_cloning(pol, zeros, epochs=1, reference_l2=1.0, progress=False)
