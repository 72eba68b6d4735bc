"""The model-based certified start (certified RL from scratch) and the range floor."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import stable_baselines3 as sb3
import torch

from agents import hyperparams as hpm
from agents.certified.init import InitConfig, InitError, linear_law, model_based_init
from agents.certified.loss import actor_linears
from agents.certified.updates import CertifiedUpdater, CertifyConfig, certify_network, half_range
from agents.export import export_policy
from agents.rl import TrainConfig, make_vec_env, resolve_hyperparams
from gym_nntrack import Certificate, Network
from gym_nntrack.model.loop import TrackingLoop
from gym_nntrack.model.plant import pendulum


def _ppo(seed: int = 0) -> sb3.PPO:
    """PPO with the shipped v1 hyperparameters ([16, 16] tanh actor), SB3's initialisation."""
    cfg = TrainConfig(seed=seed)
    hp = resolve_hyperparams(cfg)
    return sb3.PPO("MlpPolicy", make_vec_env(cfg, 1, seed), seed=seed, device="cpu",
                   **hpm.build_kwargs("ppo", hp, 1))  # fmt: skip


@pytest.fixture(scope="module")
def started() -> tuple[sb3.PPO, Network, Certificate]:
    model = _ppo()
    net, cert = model_based_init(model.policy, CertifyConfig())
    return model, net, cert


def test_integrator_alone_is_unstable() -> None:
    # kappa = 0 (SB3's near-zero action layer): u = xi does not stabilise the pendulum, so no
    # certificate can exist for it; a certified start needs a state feedback
    loop = TrackingLoop(pendulum())
    assert max(abs(np.linalg.eigvals(loop.At))) > 1.0


def test_sb3_initialisation_cannot_be_certified() -> None:
    # SB3's action layer (gain 0.01) keeps kappa ~ 0: the loop linearised at the steady state
    # r = 0 is unstable, so no Lyapunov certificate (Thm 2 or Thm 3) exists for it
    net = export_policy(_ppo().policy, mode="state_reference")
    loop = TrackingLoop(pendulum())
    h = 1e-6
    jac = np.array([(net.forward(h * e) - net.forward(-h * e))[0] / (2 * h) for e in np.eye(3)])
    A_cl = loop.At + loop.Bt @ np.concatenate([jac[:2], [0.0]])[None, :]
    assert max(abs(np.linalg.eigvals(A_cl))) > 1.0


def test_model_based_start_certifies_thm3(
    started: tuple[sb3.PPO, Network, Certificate], tmp_path: Path
) -> None:
    model, net, cert = started
    assert cert.certified and cert.theorem == "reference-set"
    assert cert.network_sha256 == net.sha256() == export_policy(model.policy, "state_reference").sha256()
    assert half_range(cert) >= 0.5  # the target range, at d = 0.345, trace objective
    cert.save(str(tmp_path / "c.cert.json"))
    assert Certificate.load(str(tmp_path / "c.cert.json")).certified  # load re-verifies it


def test_model_based_start_is_the_lqr_law(started: tuple[sb3.PPO, Network, Certificate]) -> None:
    _, net, _ = started
    plant = pendulum()
    g = linear_law(plant)
    M = TrackingLoop(plant).M
    for r in (-0.8, 0.0, 0.6):
        w_star = np.concatenate([M @ [r], [r]])
        assert abs(net.forward(w_star)[0]) < 1e-9  # kappa vanishes on the steady states
        h = 1e-4
        jac = [(net.forward(w_star + h * e) - net.forward(w_star - h * e))[0] / (2 * h) for e in np.eye(3)]
        np.testing.assert_allclose(jac, g, rtol=0.02, atol=0.02)  # ~ the LQR gain (tanh near 0)


def test_model_based_init_refuses_other_observations() -> None:
    model = _ppo()
    before = [p.detach().clone() for lin in actor_linears(model.policy) for p in (lin.weight, lin.bias)]
    with pytest.raises(InitError, match="state observation"):
        model_based_init(model.policy, CertifyConfig(mode="output_error"))
    after = [p for lin in actor_linears(model.policy) for p in (lin.weight, lin.bias)]
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    with pytest.raises(ValueError, match="margins"):
        InitConfig(margins=(0.5,))


def test_range_floor_refuses_a_narrower_certificate(started: tuple[sb3.PPO, Network, Certificate]) -> None:
    model, net, cert = started
    up = CertifiedUpdater(model.policy, CertifyConfig(), halvings=0)
    up.adopt(net, cert)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a small update: certified on its own, with a narrower range
        for lin in actor_linears(model.policy):
            lin.weight.add_(0.005 * torch.randn(lin.weight.shape, generator=gen))
    plain = certify_network(export_policy(model.policy, "state_reference"), CertifyConfig())
    assert plain.certified and half_range(plain) < half_range(cert)
    up.range_floor = 0.5 * (half_range(plain) + half_range(cert))
    status = up.check()
    assert status == "rejected"  # without the floor it would be "accepted"
    assert half_range(up.certificate) >= up.range_floor
    assert up.export().sha256() == up.network.sha256()


def test_cli_certified_ppo_from_scratch(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gym_nntrack.cli import main

    out = tmp_path / "ppo.zip"
    rc = main(["train", "rl", "--certified", "--theorem", "reference-set", "--timesteps", "256",
               "--n-envs", "1", "--no-progress", "-o", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "model-based initialisation" in text
    cert = Certificate.load(str(tmp_path / "ppo.cert.json"))
    assert cert.certified and cert.network_sha256 == Network.load(tmp_path / "ppo.npz").sha256()
    if out.exists():  # the model is saved only when it acts as the certified network
        from agents.export import export_model

        assert export_model(out).sha256() == cert.network_sha256


def test_cli_without_the_start_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gym_nntrack.cli import main

    out = tmp_path / "ppo.zip"
    rc = main(["train", "rl", "--certified", "--certified-init", "none", "--timesteps", "256",
               "--n-envs", "1", "--no-progress", "-o", str(out)])  # fmt: skip
    assert rc == 1
    assert "nothing saved" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_governed_env_switches_to_the_initialised_network() -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.certified.callback import CertifiedCallback, find_governors
    from agents.rl import make_env, policy_kwargs
    from gym_nntrack import certify, default_network

    shipped = default_network()
    cert = certify(shipped, theorem="reference-set")
    env = DummyVecEnv([lambda: make_env("state", certificate=cert, network=shipped)])
    model = sb3.PPO("MlpPolicy", env, seed=0, device="cpu", policy_kwargs=policy_kwargs("ppo"), n_steps=64,
                    batch_size=32, n_epochs=1)  # fmt: skip
    cb = CertifiedCallback(CertifyConfig(), init=InitConfig())
    model.learn(64, callback=cb)  # SB3's random start: uncertified, replaced by the model-based one
    assert cb.history[1]["status"] == "init"
    (gov,) = find_governors(model.get_env())
    assert gov.governor.certificate.network_sha256 == cb.updater.network.sha256() != shipped.sha256()


def test_the_evaluation_env_governor_follows_the_acting_policy(tmp_path: Path) -> None:
    """``train(eval_freq=...)`` with a governor: the evaluation env's governor is switched with the
    training env's, so the evaluations never run behind another network's certificate."""
    from agents.certified.callback import CertifiedCallback, find_governors
    from agents.rl import train
    from gym_nntrack import certify, default_network

    shipped = default_network()
    cert = certify(shipped, theorem="reference-set")
    cb = CertifiedCallback(CertifyConfig(), init=InitConfig())
    cfg = TrainConfig(algo="ppo", total_timesteps=128, n_envs=1, seed=0, certificate=cert,
                      governor_network=shipped, certified=cb, log_dir=str(tmp_path), eval_freq=64,
                      eval_episodes=1, vec_env="dummy", progress_bar=False,
                      hyperparams={"n_steps": 64, "batch_size": 32, "n_epochs": 1})  # fmt: skip
    model = train(cfg)
    acting = cb.updater.network.sha256()
    assert acting != shipped.sha256()  # the random start was replaced: the certificate had to change
    (train_gov,) = find_governors(model.get_env())
    (eval_gov,) = [g for env in cb.governed_envs for g in find_governors(env)]
    assert train_gov.governor.certificate.network_sha256 == acting
    assert eval_gov.governor.certificate.network_sha256 == acting
