"""RL on the tracking env: configs, hyperparameter files, logs, warm start, evaluation, learning."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents import hyperparams as hpm
from agents import imitation as im
from agents.export import export_policy
from agents.rl import EvalResult, TrainConfig, evaluate, make_env, resolve_hyperparams, train
from gym_nntrack import pendulum

TINY_PPO = {"n_steps": 64, "batch_size": 64, "n_epochs": 1}


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_shipped_hyperparameters_are_applied(algo: str) -> None:
    """Every value of the shipped file reaches the SB3 model (a 1-step run builds it)."""
    file_hp = hpm.load(algo, "gym_nntrack/PendulumTracking-v1")
    model = train(
        TrainConfig(algo=algo, total_timesteps=1, hyperparams={"learning_starts": 0} if algo != "ppo" else {})
    )
    for key, value in file_hp.items():
        if key in hpm.SPECIAL_KEYS or key in ("policy_kwargs", "learning_starts"):
            continue
        got = getattr(model, key)
        if callable(got):  # SB3 turns clip_range into a schedule
            got = got(1.0)
        if key == "learning_rate":
            assert model.lr_schedule(1.0) == pytest.approx(float(value))
        elif key in ("train_freq",):
            assert got.frequency == value
        else:
            assert got == pytest.approx(value) if isinstance(value, float) else got == value, key
    assert model.n_envs == file_hp["n_envs"]
    pk = file_hp["policy_kwargs"]
    pi = pk["net_arch"]["pi"]
    actor = {
        "ppo": lambda p: p.mlp_extractor.policy_net,
        "sac": lambda p: p.actor.latent_pi,
        "td3": lambda p: p.actor.mu[:-2],  # without the output layer and its tanh
    }[algo](model.policy)
    widths = [m.out_features for m in actor if hasattr(m, "out_features")]
    assert widths == pi
    if algo == "ppo":
        # one update of lr 1e-3 moves it by a few hundredths; SB3's default would be 0
        assert float(model.policy.log_std.detach().mean()) == pytest.approx(pk["log_std_init"], abs=0.1)
    if algo == "td3":
        assert model.action_noise is not None and np.allclose(model.action_noise._sigma, file_hp["noise_std"])


def test_overrides_and_files(tmp_path: Path) -> None:
    over = hpm.parse_assignments(["learning_rate=3e-4", "policy_kwargs.net_arch.pi=[8]", "gamma=0.9"], "--hp")
    cfg = TrainConfig(algo="ppo", total_timesteps=64, n_envs=2, hyperparams={**over, **TINY_PPO})
    hp = resolve_hyperparams(cfg)
    assert hp["learning_rate"] == 3e-4 and hp["policy_kwargs"]["net_arch"] == {"pi": [8], "vf": [64, 64]}
    assert hp["n_envs"] == 2 and hp["n_timesteps"] == 64
    model = train(cfg)
    assert model.gamma == 0.9 and model.lr_schedule(1.0) == pytest.approx(3e-4)
    # a user's own file, with the zoo's linear schedule
    f = tmp_path / "my.yml"
    f.write_text(
        "gym_nntrack/PendulumTracking-v1:\n  n_timesteps: 64\n  learning_rate: lin_1e-3\n  n_steps: 64\n"
    )
    model = train(TrainConfig(hyperparams_file=str(f)))
    assert model.lr_schedule(1.0) == pytest.approx(1e-3) and model.lr_schedule(0.5) == pytest.approx(5e-4)


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        (TrainConfig(hyperparams={"learning_rat": 1e-3}), "unknown hyperparameter 'learning_rat'"),
        (TrainConfig(hyperparams={"policy_kwargs": {"net_arc": [4]}}), "unknown policy_kwargs key 'net_arc'"),
        (TrainConfig(env_kwargs={"x0_rnge": 0.1}), "unknown env kwarg 'x0_rnge'"),
        (TrainConfig(algo="dqn"), "algo"),
        (TrainConfig(env_id="gym_nntrack/PendulumTracking-v0"), "has no hyperparameters"),
        (TrainConfig(eval_freq=10), "log_dir"),
        (TrainConfig(hyperparams={"policy_kwargs": {"activation_fn": "gelu"}}), "activation_fn"),
    ],
)
def test_bad_config_is_one_clear_error(cfg: TrainConfig, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        train(cfg)


def test_parse_assignments_errors() -> None:
    with pytest.raises(ValueError, match="KEY=VALUE"):
        hpm.parse_assignments(["gamma"], "--hp")
    assert hpm.parse_assignments(["a.b=1", "a.c=[1, 2]"], "--hp") == {"a": {"b": 1, "c": [1, 2]}}


def test_logs_checkpoints_and_best_model(tmp_path: Path) -> None:
    """Monitor CSV, TensorBoard events, config.json, evaluations, best model and checkpoints."""
    cfg = TrainConfig(
        total_timesteps=1024, n_envs=2, hyperparams=TINY_PPO, log_dir=str(tmp_path),
        eval_freq=256, eval_episodes=2, checkpoint_freq=512, progress_bar=True,
    )  # fmt: skip
    train(cfg)
    rows = (tmp_path / "monitor.csv").read_text().splitlines()
    assert rows[0].startswith("#") and rows[1] == "r,l,t" and len(rows) > 2
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert (tmp_path / "best_model.zip").exists() and (tmp_path / "evaluations.npz").exists()
    assert len(list((tmp_path / "checkpoints").glob("ppo_*_steps.zip"))) >= 2
    record = json.loads((tmp_path / "config.json").read_text())
    assert record["resolved_hyperparams"]["n_steps"] == 64 and record["seed"] == 0


def test_torch_threads_one_by_default_and_restored() -> None:
    import torch

    seen = []

    from stable_baselines3.common.callbacks import BaseCallback

    class Probe(BaseCallback):
        def _on_step(self) -> bool:
            seen.append(torch.get_num_threads())
            return True

    before = torch.get_num_threads()
    train(TrainConfig(total_timesteps=64, n_envs=1, hyperparams=TINY_PPO, callbacks=[Probe()]))
    assert set(seen) == {1}
    assert torch.get_num_threads() == before


def test_sac_export_is_exact() -> None:
    model = train(
        TrainConfig(algo="sac", total_timesteps=300, hyperparams={"learning_starts": 100, "batch_size": 64})
    )
    net = export_policy(model.policy, "state_reference", pendulum())
    obs = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    np.testing.assert_allclose(net.forward(obs), model.predict(obs, deterministic=True)[0], atol=1e-6)


def test_bc_warm_start_carries_the_policy() -> None:
    env = make_env("state")
    pol = im.make_policy(env.observation_space, env.action_space, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, 3))
    data = im.Dataset(obs, -obs[:, :1] * 2.0, obs[:, :2], obs[:, 2:])
    im.behaviour_cloning(pol, data, epochs=5, progress=False)
    model = train(
        TrainConfig(
            total_timesteps=64, n_envs=1, bc_policy=pol, hyperparams={**TINY_PPO, "learning_rate": 0.0}
        )
    )
    o = obs[:50].astype(np.float32)
    np.testing.assert_allclose(model.predict(o, deterministic=True)[0], pol.predict(o, deterministic=True)[0])
    with pytest.raises(ValueError, match="PPO"):
        train(TrainConfig(algo="sac", total_timesteps=10, bc_policy=pol))


def test_baselines_converge_on_v1() -> None:
    """The MPC expert and its LQR on the v1 task: converged, zero offset, high return."""
    from agents.baselines import lqr_controller, mpc_expert

    for ctrl in (mpc_expert(), lqr_controller()):
        res = evaluate(ctrl, n_episodes=3, seed=100)
        assert res.converged_fraction == 1.0 and res.terminated_fraction == 0.0
        assert res.mean_offset < 1e-3 and res.mean_return > 450
    assert isinstance(res, EvalResult) and set(res.to_dict()) >= {
        "converged_fraction",
        "mean_offset",
        "mean_return",
    }


def test_governed_env_and_training() -> None:
    """The governor option: the default network, certified by Thm 3, runs inside the wrapper."""
    from gym_nntrack import certify
    from gym_nntrack.model.network import default_network

    net = default_network()
    cert = certify(net, theorem="reference-set", d=0.345, objective="range")
    assert cert.certified
    env = make_env("state", certificate=cert, network=net, env_kwargs={"reference_range": (-1.0, 1.0)})
    assert type(env).__name__ == "ReferenceGovernorWrapper"
    res = evaluate(net, n_episodes=2, env=env)
    assert np.isfinite(res.mean_tracking_error)
    model = train(
        TrainConfig(
            total_timesteps=128, n_envs=1, certificate=cert, governor_network=net, hyperparams=TINY_PPO
        )
    )
    assert model.num_timesteps >= 128


def test_ppo_from_scratch_learns() -> None:
    """Seeded PPO with the shipped hyperparameters and a CI-sized budget (60k steps, about a
    minute): the untrained policy falls in every episode; the trained one survives. Measured
    here: return 28 untrained, 99 after 30k steps, 497 after 50k (every episode converged)."""
    from stable_baselines3 import PPO

    cfg = TrainConfig(total_timesteps=60_000, seed=0)
    untrained = PPO(
        "MlpPolicy", make_env(), seed=0, device="cpu", **hpm.build_kwargs("ppo", resolve_hyperparams(cfg), 1)
    )
    before = evaluate(untrained, n_episodes=10, seed=500)
    after = evaluate(train(cfg), n_episodes=10, seed=500)
    assert before.terminated_fraction == 1.0
    assert after.terminated_fraction < 0.5 and after.mean_return > before.mean_return + 150


@pytest.mark.parametrize("algo", ["sac", "td3"])
@pytest.mark.parametrize("vec_env", ["native", "dummy"])
def test_sac_td3_train_with_privileged_critics_by_default(algo: str, vec_env: str) -> None:
    """The shipped files select the asymmetric policies: the critics see ``[x, r, xi]``, the
    actor ``[x, r]`` only, so changing ``xi`` never changes the action; PPO is unchanged."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    from agents.policies import PRIVILEGED_POLICIES, ActorObservation

    model = train(
        TrainConfig(algo=algo, total_timesteps=1, vec_env=vec_env, hyperparams={"learning_starts": 0})
    )
    policy = model.policy
    assert type(policy) is PRIVILEGED_POLICIES[algo]
    assert model.observation_space.shape == (4,) and policy.actor_obs_dim == 3
    assert isinstance(policy.actor.features_extractor, ActorObservation)
    assert policy.critic.qf0[0].in_features == 4 + 1  # [x, r, xi] and the action
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(200, 4)).astype(np.float32)
    other = obs.copy()
    other[:, 3] = rng.normal(size=200) * 5.0
    a = model.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(a, model.predict(other, deterministic=True)[0])
    np.testing.assert_array_equal(a, model.predict(obs[:, :3], deterministic=True)[0])  # the plain env's obs
    obs_t = policy.obs_to_tensor(obs)[0]
    q = policy.critic(obs_t, policy.actor(obs_t))[0]
    q_other = policy.critic(policy.obs_to_tensor(other)[0], policy.actor(obs_t))[0]
    assert not np.allclose(q.detach().numpy(), q_other.detach().numpy())  # the critics do read xi
    ppo = train(TrainConfig(total_timesteps=64, n_envs=1, hyperparams=TINY_PPO))
    assert type(ppo.policy) is ActorCriticPolicy and ppo.observation_space.shape == (3,)


def test_privileged_critic_config_errors() -> None:
    with pytest.raises(ValueError, match="privileged_critic needs SAC or TD3"):
        resolve_hyperparams(TrainConfig(algo="ppo", hyperparams={"privileged_critic": True}))
    with pytest.raises(ValueError, match="privileged_critic must be true or false"):
        resolve_hyperparams(TrainConfig(algo="sac", hyperparams={"privileged_critic": "yes"}))


def test_train_evaluate_cli_privileged_sac(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``nntrack train rl --algo sac`` (no other flag) and ``nntrack evaluate --json`` on the
    plain v1 env, whose observation is the actor's ``[x, r]``; the export takes 3 inputs."""
    from gym_nntrack.cli import main
    from gym_nntrack.model.network import Network

    path = tmp_path / "sac.zip"
    assert main(["train", "rl", "--algo", "sac", "--timesteps", "300", "--seed", "1", "-o", str(path)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(path), "--json", "--episodes", "2"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["env"] == "gym_nntrack/PendulumTracking-v1" and res["episodes"] == 2
    assert {"converged_fraction", "mean_offset", "mean_return"} <= set(res)
    net_path = tmp_path / "sac.npz"
    assert main(["export", str(path), "-o", str(net_path)]) == 0
    assert Network.load(net_path).n_in == 3


def test_sac_from_scratch_learns() -> None:
    """Seeded SAC with the shipped (privileged-critic) hyperparameters and a CI-sized budget
    (4000 steps, about 25 s on a quiet core): the untrained actor falls in every episode, the
    trained one earns far more. Measured here (seed 0, episodes 500-504): return 21 untrained,
    62 after 2000 steps, 140 after 3000, 498 after 4000 (every episode converged)."""
    from stable_baselines3 import SAC

    from agents.policies import PrivilegedSACPolicy

    cfg = TrainConfig(algo="sac", total_timesteps=4000, seed=0)
    hp = resolve_hyperparams(cfg)
    kwargs = hpm.build_kwargs("sac", hp, 1)
    kwargs["policy_kwargs"] = {**kwargs.get("policy_kwargs", {}), "actor_obs_dim": 3}
    untrained = SAC(PrivilegedSACPolicy, make_env(privileged=True), seed=0, device="cpu", **kwargs)
    before = evaluate(untrained, n_episodes=5, seed=500)
    after = evaluate(train(cfg), n_episodes=5, seed=500)
    assert before.terminated_fraction == 1.0
    assert after.mean_return > before.mean_return + 100


def test_privileged_sac_output_error_exports_kappa_of_the_error() -> None:
    """On the output-error task the critics see ``[r - y, x, xi]``, the actor ``r - y`` only."""
    model = train(
        TrainConfig(
            algo="sac",
            env_id="gym_nntrack/PendulumTrackingError-v1",
            total_timesteps=1,
            vec_env="dummy",
            hyperparams={"learning_starts": 0},
        )
    )
    assert model.observation_space.shape == (4,) and model.policy.actor_obs_dim == 1
    net = export_policy(model.policy, "output_error", pendulum())
    e = np.random.default_rng(0).normal(size=(100, 1)).astype(np.float32)
    np.testing.assert_allclose(net.forward(e), model.predict(e, deterministic=True)[0], atol=1e-6)


def test_train_config_takes_the_observation_mode_aliases_of_make_env() -> None:
    from agents.rl import ENV_IDS

    for mode, env_id in ENV_IDS.items():
        cfg = TrainConfig(algo="ppo", env_id=mode)
        assert cfg.env_id == env_id
        assert resolve_hyperparams(cfg)["n_steps"] == resolve_hyperparams(TrainConfig(algo="ppo"))["n_steps"]
