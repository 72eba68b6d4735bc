"""The SB3 callback: certified rollouts and files, the governor switched with a hash check."""

from __future__ import annotations

import glob
import os
from types import SimpleNamespace

import pytest
import stable_baselines3 as sb3
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

from agents.certified.callback import CertifiedCallback, find_governors, switch_governor
from agents.certified.loss import PenaltyConfig, actor_linears
from agents.certified.updates import CertifyConfig, certificate_path, load_network
from agents.rl import make_env, policy_kwargs
from gym_nntrack import Certificate, Network, certify, default_network
from gym_nntrack.governor import CertificateMismatchError


def _model(governed: bool, algo: str = "ppo") -> object:
    net = default_network()
    cert = certify(net, theorem="reference-set")
    env = DummyVecEnv([lambda: make_env("state", certificate=cert if governed else None, network=net)])
    if algo == "ppo":
        kw = policy_kwargs("ppo")
        model = sb3.PPO(
            "MlpPolicy", env, seed=0, device="cpu", policy_kwargs=kw, n_steps=64, batch_size=32, n_epochs=2
        )
    else:
        model = sb3.SAC("MlpPolicy", env, seed=0, device="cpu", policy_kwargs=policy_kwargs("sac"),
                        learning_starts=32, train_freq=32, gradient_steps=4)  # fmt: skip
    load_network(model.policy, net) if algo == "ppo" else None
    return model


def test_ppo_governed_rollouts_and_files(tmp_path: os.PathLike[str]) -> None:
    model = _model(governed=True)
    cb = CertifiedCallback(CertifyConfig(), out_dir=tmp_path, save_freq=64, penalty=PenaltyConfig())
    model.learn(192, callback=cb)
    up = cb.updater
    assert up is not None and up.certificate is not None and up.certificate.certified
    # the acting policy is the certified network, and the governor holds its certificate
    assert up.export().sha256() == up.network.sha256()
    (gov,) = find_governors(model.get_env())
    assert gov.governor.certificate.network_sha256 == up.network.sha256()
    assert all(h["status"] in ("accepted", "shortened", "rejected", "unchanged") for h in cb.history)
    files = sorted(glob.glob(os.path.join(tmp_path, "*.npz")))
    assert any(p.endswith("_final.npz") for p in files) and len(files) >= 3
    for path in files:
        cert = Certificate.load(certificate_path(path))
        assert cert.certified and cert.network_sha256 == Network.load(path).sha256()
        zpath = path[:-4] + ".zip"
        if os.path.exists(zpath):  # the saved model's deterministic policy is that network
            from agents.export import export_model

            assert export_model(zpath).sha256() == cert.network_sha256


def test_governed_env_needs_a_certified_start() -> None:
    model = _model(governed=True)
    with torch.no_grad():
        actor_linears(model.policy)[1].weight.mul_(10.0)  # not the certified network any more
    with pytest.raises(ValueError, match="not certified"):
        model.learn(64, callback=CertifiedCallback(CertifyConfig()))


def test_switch_governor_checks_the_hash() -> None:
    model = _model(governed=True)
    (gov,) = find_governors(model.get_env())
    net = default_network()
    other = Network(net.weights, (net.biases[0] + 0.01, *net.biases[1:]), net.activations, net.Hx, net.Hr)
    cert_other = certify(other, theorem="reference-set")
    assert cert_other.certified
    before = gov.governor
    with pytest.raises(CertificateMismatchError, match="hash"):
        switch_governor(gov, cert_other, net)  # a certificate of another network
    assert gov.governor is before
    switch_governor(gov, cert_other, other)
    assert gov.governor.certificate.network_sha256 == other.sha256()


def test_sac_uncertified_start_is_allowed_ungoverned(tmp_path: os.PathLike[str]) -> None:
    model = _model(governed=False, algo="sac")  # random SAC actor: not certified
    cb = CertifiedCallback(CertifyConfig(), out_dir=tmp_path)
    model.learn(64, callback=cb)
    assert cb.updater is not None
    if cb.updater.certificate is None:  # nothing certified: nothing written
        assert os.listdir(tmp_path) == []
        assert cb.updater.stats.uncertified_start == cb.updater.stats.checks


def test_vector_governor_is_found_and_switched() -> None:
    import gymnasium as gym

    import gym_nntrack  # noqa: F401 - registers the env ids
    from gym_nntrack.governor import VectorReferenceGovernorWrapper

    net = default_network()
    cert = certify(net, theorem="reference-set")
    venv = gym.make_vec(
        "gym_nntrack/PendulumTracking-v0", num_envs=4, vectorization_mode="vector_entry_point"
    )
    wrapped = VectorReferenceGovernorWrapper(venv, cert, network=net)

    class Adapter:  # any holder of a vector env, like an SB3 adapter over it
        def __init__(self, env: object) -> None:
            self.vector_env = env

    assert find_governors(Adapter(wrapped)) == [wrapped]
    other = Network(net.weights, (net.biases[0] + 0.01, *net.biases[1:]), net.activations, net.Hx, net.Hr)
    switch_governor(wrapped, certify(other, theorem="reference-set"), other)
    assert wrapped.governor.certificate.network_sha256 == other.sha256()


def test_best_model_of_eval_callback_gets_its_certificate(tmp_path: os.PathLike[str]) -> None:
    from stable_baselines3.common.callbacks import EvalCallback

    from agents.certified.callback import CertifiedBestCallback
    from agents.export import export_model

    model = _model(governed=False)
    cb = CertifiedCallback(CertifyConfig())
    best = os.path.join(tmp_path, "best_model.zip")
    on_best = CertifiedBestCallback(cb, best)
    eval_env = DummyVecEnv([lambda: make_env("state")])
    ev = EvalCallback(eval_env, eval_freq=64, n_eval_episodes=1, best_model_save_path=str(tmp_path),
                      callback_on_new_best=on_best)  # fmt: skip
    model.learn(128, callback=[cb, ev])
    assert os.path.exists(best)
    cert = Certificate.load(certificate_path(best))
    assert cert.certified and export_model(best).sha256() == cert.network_sha256


def test_penalty_waits_for_an_anchor_of_the_same_structure() -> None:
    env = DummyVecEnv([lambda: make_env("state")])
    kw = policy_kwargs("ppo", (16, 16))  # not the shipped network's [5, 5]: no borrowed anchor
    model = sb3.PPO(
        "MlpPolicy", env, seed=0, device="cpu", policy_kwargs=kw, n_steps=64, batch_size=32, n_epochs=1
    )
    cb = CertifiedCallback(CertifyConfig(), penalty=PenaltyConfig())
    model.learn(64, callback=cb)
    assert cb.updater is not None
    assert (cb.penalty is None) == (cb.updater.certificate is None)
    if cb.penalty is not None:  # attached once, at the first own certificate
        assert cb.penalty.anchor_sha256 == cb.updater.certificate.network_sha256


def test_penalty_hook_attached_once_from_a_certified_start() -> None:
    model = _model(governed=False)
    cb = CertifiedCallback(CertifyConfig(), penalty=PenaltyConfig())
    model.learn(64, callback=cb)
    assert cb.penalty is not None
    opt = model.policy.optimizer
    # the one handle kept is removed at the end: a second attached hook would still be there
    assert len(opt._optimizer_step_pre_hooks) == 0


def test_governor_inside_the_native_training_env_is_found() -> None:
    from agents import rl

    net = default_network()
    cert = certify(net, theorem="reference-set")
    venv = rl.make_vec_env(rl.TrainConfig(algo="ppo", certificate=cert, governor_network=net), 2, 0)
    (gov,) = find_governors(venv)  # VecMonitor -> native adapter -> vector governor
    other = Network(net.weights, (net.biases[0] + 0.01, *net.biases[1:]), net.activations, net.Hx, net.Hr)
    with pytest.raises(CertificateMismatchError, match="hash"):
        switch_governor(gov, certify(other, theorem="reference-set"), net)


def _outside_point(old: Certificate, new: Certificate) -> tuple[object, object]:
    """A state inside ``old``'s set at r = r_nom whose level under ``new`` is above one."""
    import numpy as np

    r = old.r_nom
    x0 = old.xt_star(r)
    L = np.linalg.cholesky(np.linalg.inv(old.P))
    for a in np.linspace(0.0, 2 * np.pi, 721):
        xt = x0 + 0.97 * L @ np.array([np.cos(a), np.sin(a), 0.3 * np.sin(2 * a)]) / np.sqrt(1.09)
        if old.level(xt, r) < 1 and new.level(xt, r) > 1:
            return xt, r
    raise AssertionError("no state inside the old set and outside the new one")


def _outside_setup(wrap: object = None) -> tuple[object, object, object, object]:
    """A governed PPO whose env sits at a pair the shipped certificate holds and the
    certificate of an updated network ``other`` excludes (the switch gap)."""
    import numpy as np

    net = default_network()
    cert = certify(net, theorem="reference-set")
    env = DummyVecEnv([lambda: (wrap or (lambda e: e))(make_env("state", certificate=cert, network=net))])
    model = sb3.PPO("MlpPolicy", env, seed=0, device="cpu", policy_kwargs=policy_kwargs("ppo"),
                    n_steps=64, batch_size=32, n_epochs=2)  # fmt: skip
    load_network(model.policy, net)
    cb = CertifiedCallback(CertifyConfig())
    cb.init_callback(model)
    cb.on_training_start({}, {})
    (wrapper,) = find_governors(model.get_env())
    old = cb.updater.certificate
    other = Network(
        (net.weights[0] * 1.08, *net.weights[1:]), net.biases, net.activations, net.Hx, net.Hr
    )
    new = certify(other, theorem="reference-set")
    assert new.certified  # the update certifies on its own ...
    xt, r = _outside_point(old, new)  # ... but its set excludes a pair the old one holds
    obs, _ = wrapper.reset(options={"x0": xt[:2], "xi0": xt[2:], "reference": r})
    assert np.allclose(wrapper.env.unwrapped.xt, xt) and wrapper.last_result.applied.tolist() == r.tolist()
    model._last_obs = np.array([obs])  # what SB3 acts on next
    load_network(model.policy, other)
    return model, cb, wrapper, new


def test_switch_regoverns_a_pair_outside_the_new_certificate() -> None:
    """The pair the next step starts from is outside the new set, but the new governor has a
    certified reference at the current state: the update is taken, r_hat is re-governed
    through the wrapper, and the observation SB3 acts on next carries the new r_hat."""
    import numpy as np

    from gym_nntrack.governor import ReferenceGovernor

    model, cb, wrapper, new = _outside_setup()
    xt = wrapper.env.unwrapped.xt.copy()
    status = cb._check()
    assert status == "accepted" and cb.regoverned == 1
    gov = wrapper.governor
    assert gov.certificate.network_sha256 == cb.updater.network.sha256()
    r_hat = wrapper.last_result.applied
    assert wrapper.env.unwrapped.xt.tolist() == xt.tolist()  # the state is untouched
    assert wrapper.env.unwrapped.reference_applied.tolist() == r_hat.tolist()
    assert float(ReferenceGovernor(gov.certificate).level(xt, r_hat)) <= gov.accepted_level
    assert model._last_obs[0].tolist() == wrapper.env.unwrapped.set_applied_reference(r_hat).tolist()
    assert np.float32(r_hat[0]) == model._last_obs[0, -1]  # state obs: [x, r_hat]


def test_switch_is_refused_when_the_observation_cannot_be_refreshed() -> None:
    """An observation wrapper between SB3 and the governor: the observation SB3 holds cannot be
    rebuilt, so re-governing would be unsound; the update counts as breaking (as before)."""
    import gymnasium as gym

    class Identity(gym.ObservationWrapper):  # unknown to the refresh
        def observation(self, observation: object) -> object:
            return observation

    model, cb, wrapper, new = _outside_setup(Identity)
    status = cb._check()
    assert status in ("shortened", "rejected") and cb.regoverned == 0  # the full update was not taken
    assert wrapper.governor.certificate.network_sha256 == cb.updater.network.sha256()
    lev = float(wrapper.governor.level(wrapper.env.unwrapped.xt, wrapper.last_result.applied))
    assert lev <= wrapper.governor.accepted_level


def test_replacing_the_initial_policy_is_said() -> None:
    """The model-based initialisation replaces an uncertified policy loudly (message, result)."""
    from agents.certified.init import InitConfig

    model = _model(governed=False)
    with torch.no_grad():
        actor_linears(model.policy)[1].weight.mul_(10.0)  # not certified any more
    cb = CertifiedCallback(CertifyConfig(), init=InitConfig())
    model.learn(64, callback=cb)
    assert cb.replaced_initial_policy and "REPLACED" in cb.init_message
    assert "is not certified (solver status" in cb.init_message
    assert "REPLACED" in cb.result()[2]


def test_uncertified_start_message_names_the_reason() -> None:
    model = _model(governed=True)
    with torch.no_grad():
        actor_linears(model.policy)[1].weight.mul_(10.0)
    with pytest.raises(ValueError, match=r"is not certified \(solver status") as info:
        model.learn(64, callback=CertifiedCallback(CertifyConfig()))
    assert "(certified)" not in str(info.value)


def test_switch_check_uses_the_governors_accepted_level() -> None:
    """A pair at a level in (accepted_level, 1] is inside ``certificate.contains`` but the new
    governor would not accept it: the switch check must count it as outside."""
    import numpy as np

    from agents.certified.callback import governed_states_inside
    from gym_nntrack.governor import ReferenceGovernor

    model = _model(governed=True)
    (wrapper,) = find_governors(model.get_env())
    cert = wrapper.governor.certificate
    gov = ReferenceGovernor(cert)
    r = np.asarray(cert.r_nom, dtype=np.float64).reshape(1)
    x0 = cert.xt_star(r)
    e = np.linalg.cholesky(np.linalg.inv(cert.P))[:, 0]  # level of x0 + s e at r_nom: s^2
    target = 0.5 * (1.0 + gov.accepted_level)
    xt = x0 + np.sqrt(target) * e
    for _ in range(60):  # nudge onto the band (accepted_level, 1] despite rounding
        lev = float(cert.level(xt, r))
        if gov.accepted_level < lev <= 1.0:
            break
        xt = x0 + (xt - x0) * (1.0 + (target - lev) / 2.0)
    lev = float(cert.level(xt, r))
    assert gov.accepted_level < lev <= 1.0 and bool(cert.contains(xt, r)[()])
    # the pair as a governed env would hold it (a governor stepping there would move r_hat)
    pair = SimpleNamespace(env=SimpleNamespace(unwrapped=SimpleNamespace(xt=xt, reference_applied=r)),
                           last_result=None, governor=wrapper.governor)  # fmt: skip
    assert not governed_states_inside([pair], cert)
    pair.env.unwrapped.xt = x0 + 0.9 * (xt - x0)
    assert governed_states_inside([pair], cert)


def test_refresh_last_obs_goes_through_vecnormalize() -> None:
    """The re-governed observation SB3 acts on is the normalised one; VecNormalize's raw copy
    (``get_original_obs``) and the model's ``_last_original_obs`` take the raw row."""
    import numpy as np
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.certified.switch import observation_rows, refresh_last_obs

    net = default_network()
    cert = certify(net, theorem="reference-set")
    vn = VecNormalize(DummyVecEnv([lambda: make_env("state", certificate=cert, network=net)] * 2))
    vn.obs_rms.mean[:] = [0.1, -0.2, 0.3]
    vn.obs_rms.var[:] = [4.0, 9.0, 0.25]
    vn.reset()
    (w0, w1) = [find_governors(e)[0] for e in vn.venv.envs]
    assert {k: v.tolist() for k, v in observation_rows(vn, [w1]).items()} == {id(w1): [1]}
    raw = np.array([1.0, 2.0, 0.5], dtype=np.float32)
    model = SimpleNamespace(get_vec_normalize_env=lambda: vn, _last_obs=np.zeros((2, 3), np.float32),
                            _last_original_obs=np.zeros((2, 3), np.float32))  # fmt: skip
    refresh_last_obs(model, np.array([1]), raw)
    assert model._last_obs[0].tolist() == [0.0, 0.0, 0.0]
    assert np.allclose(model._last_obs[1], vn.normalize_obs(raw)) and not np.allclose(model._last_obs[1], raw)
    assert vn.get_original_obs()[1].tolist() == raw.tolist() == model._last_original_obs[1].tolist()
