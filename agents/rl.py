"""Reinforcement learning on the tracking env with Stable-Baselines3 (PPO, SAC, TD3).

The agent's action is the NN part ``u~`` of the plant input ``u = k_xi xi + u~`` (the paper's
``kappa``), so any policy trained here can be exported (:mod:`agents.export`) and certified
with Thm 1-3. A run is one :class:`TrainConfig`; :func:`train` builds the vector env (the
native numpy-batched env through :class:`agents.vec_env.NativeVecEnv`, or ``DummyVecEnv``),
the algorithm with the tuned hyperparameters of :mod:`agents.hyperparams` (rl-zoo format,
overridable key by key), and the callbacks (``EvalCallback`` with a best model, checkpoints,
Monitor CSV and TensorBoard logs under ``log_dir``). :func:`evaluate` measures tracking
quality over deterministic episodes.

SAC and TD3 train as an asymmetric actor-critic (``privileged_critic: true`` in their files):
the env is wrapped in :class:`gym_nntrack.envs.privileged.PrivilegedObservation`, the critics
see ``[x, r, xi]`` and the actor (:mod:`agents.policies`) only ``[x, r]``, so the trained actor
is still the paper's ``kappa(x, r)``. PPO is unchanged.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ENV_IDS",
    "DEFAULT_ENV_ID",
    "RL_ALGORITHMS",
    "TrainConfig",
    "make_env",
    "make_vec_env",
    "resolve_hyperparams",
    "train",
    "evaluate",
    "EvalResult",
    "policy_kwargs",
]

FloatArray = NDArray[np.float64]
Observation = Literal["state", "output_error"]

#: the RL task (v1) per observation mode
ENV_IDS: dict[str, str] = {
    "state": "gym_nntrack/PendulumTracking-v1",
    "output_error": "gym_nntrack/PendulumTrackingError-v1",
}
DEFAULT_ENV_ID = ENV_IDS["state"]
RL_ALGORITHMS = ("ppo", "sac", "td3")


@dataclass
class TrainConfig:
    """One RL training run.

    Attributes
    ----------
    algo : {"ppo", "sac", "td3"}
    env_id : a registered ``gym_nntrack`` id (default the v1 RL task, state observation), or an
        observation mode of :data:`ENV_IDS` (``"state"``, ``"output_error"``), resolved to its id
    total_timesteps : env steps; None: the hyperparameter file's ``n_timesteps``
    seed : seeds the algorithm and the envs (``seed + i`` for env ``i``)
    n_envs : parallel envs; None: the file's ``n_envs`` (default 1)
    hyperparams_file : rl-zoo style YAML; None: the shipped ``agents/hyperparams/{algo}.yml``
    hyperparams : overrides merged on top of the file (``policy_kwargs`` merged key by key)
    env_kwargs : keyword arguments of the env (``gym.make``)
    vec_env : ``"native"`` (:class:`agents.vec_env.NativeVecEnv`, one numpy batch) or
        ``"dummy"`` (``DummyVecEnv`` of single envs)
    log_dir : Monitor CSV (``monitor.csv``), TensorBoard (``tb/``), ``config.json``, the
        best model of the evaluations and the checkpoints go here; None: no logs
    eval_freq : evaluate every this many env steps (``EvalCallback``, deterministic, best
        model kept as ``log_dir/best_model.zip``); 0: never
    eval_episodes : episodes per evaluation
    checkpoint_freq : save ``log_dir/checkpoints/{algo}_<steps>_steps.zip`` every this many env
        steps; 0: never
    progress_bar : SB3's progress bar
    torch_threads : torch threads during training (1: the networks are tiny; restored after)
    bc_policy : an ``ActorCriticPolicy`` to warm-start PPO from (its architecture is used)
    certificate, governor_network : train inside the certified reference governor (the
        vector governor over the native env, single-env wrappers under ``DummyVecEnv``; the
        network is hash-checked against the certificate)
    callbacks : extra SB3 callbacks, run before the checkpoint and evaluation callbacks
    certified : an :class:`agents.certified.callback.CertifiedCallback` (certified training,
        ``agents.certified.cli.rl_callback``): it runs first, writes the certified checkpoints
        itself (``checkpoint_freq``, under ``log_dir/certified``) and the certificate of every
        new best model; None: plain training
    verbose : SB3 verbosity
    """

    algo: str = "ppo"
    env_id: str = DEFAULT_ENV_ID
    total_timesteps: int | None = None
    seed: int = 0
    n_envs: int | None = None
    hyperparams_file: str | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    vec_env: Literal["native", "dummy"] = "native"
    log_dir: str | None = None
    eval_freq: int = 0
    eval_episodes: int = 20
    checkpoint_freq: int = 0
    progress_bar: bool = False
    torch_threads: int = 1
    bc_policy: Any = None
    certificate: Any = None
    governor_network: Any = None
    callbacks: Sequence[Any] = ()
    certified: Any = None
    verbose: int = 0

    def __post_init__(self) -> None:
        self.env_id = ENV_IDS.get(self.env_id, self.env_id)  # the same aliases as make_env

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field (before anything is built)."""
        if self.algo not in RL_ALGORITHMS:
            raise ValueError(f"algo must be one of {list(RL_ALGORITHMS)}, got {self.algo!r}")
        if self.bc_policy is not None and self.algo != "ppo":
            raise ValueError("a BC warm start needs PPO (the cloned policy is an ActorCriticPolicy)")
        if self.vec_env not in ("native", "dummy"):
            raise ValueError(f"vec_env must be 'native' or 'dummy', got {self.vec_env!r}")
        for name in ("total_timesteps", "n_envs"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("eval_freq", "checkpoint_freq"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
        if self.eval_episodes < 1 or self.torch_threads < 1:
            raise ValueError("eval_episodes and torch_threads must be positive")
        if (self.eval_freq or self.checkpoint_freq) and self.log_dir is None:
            raise ValueError("eval_freq and checkpoint_freq need a log_dir")


def _check_env_kwargs(env_id: str, env_kwargs: dict[str, Any]) -> None:
    """One-line error naming an unknown env keyword argument (before any env is built)."""
    import inspect

    import gymnasium as gym

    import gym_nntrack  # noqa: F401 - registers the ids

    try:
        spec = gym.spec(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"unknown env id {env_id!r}") from exc
    from gym_nntrack.envs.tracking import LinearTrackingEnv

    if spec.entry_point != "gym_nntrack.envs.tracking:LinearTrackingEnv":
        raise ValueError(f"{env_id!r} is not a gym_nntrack tracking env")
    allowed = set(inspect.signature(LinearTrackingEnv.__init__).parameters) - {"self", "render_mode"}
    for key in env_kwargs:
        if key not in allowed:
            raise ValueError(f"unknown env kwarg {key!r} for {env_id} (known: {sorted(allowed)})")


def make_env(
    env_id: str = DEFAULT_ENV_ID,
    certificate: Any = None,
    network: Any = None,
    env_kwargs: dict[str, Any] | None = None,
    privileged: bool = False,
) -> Any:
    """The tracking env ``gym.make(env_id, **env_kwargs)``, optionally inside the governor.

    Parameters
    ----------
    env_id : str
        A registered ``gym_nntrack`` id; ``"state"`` / ``"output_error"`` name the v1 ids.
    certificate : gym_nntrack.Certificate, optional
        When given, the env is wrapped in :class:`gym_nntrack.ReferenceGovernorWrapper`.
    network : gym_nntrack.Network, optional
        Passed to the governor wrapper (hash check against the certificate).
    env_kwargs : dict, optional
        Keyword arguments of the env (an unknown one is a ``ValueError`` naming it).
    privileged : bool
        Wrap the result in :class:`gym_nntrack.envs.privileged.PrivilegedObservation` (the
        observation of a privileged-critic SAC/TD3).
    """
    import gymnasium as gym

    env_id = ENV_IDS.get(env_id, env_id)
    kwargs = dict(env_kwargs or {})
    _check_env_kwargs(env_id, kwargs)
    env = gym.make(env_id, **kwargs)
    if certificate is not None:
        from gym_nntrack.governor import ReferenceGovernorWrapper

        env = ReferenceGovernorWrapper(env, certificate, network=network)
    if privileged:
        from gym_nntrack.envs.privileged import PrivilegedObservation

        env = PrivilegedObservation(env)
    return env


def policy_kwargs(algo: str, net_arch: Sequence[int] = (5, 5), activation: str = "tanh") -> dict[str, Any]:
    """SB3 ``policy_kwargs`` with the actor ``net_arch`` (the paper's [5, 5] tanh by default).

    PPO/A2C get ``pi = net_arch, vf = [64, 64]`` (as :func:`agents.imitation.make_policy`, so
    a cloned policy loads into PPO); SAC/TD3 get ``pi = net_arch, qf = [64, 64]``.
    """
    import torch.nn as nn

    acts = {"tanh": nn.Tanh, "relu": nn.ReLU}
    if activation not in acts:
        raise ValueError(f"activation must be one of {sorted(acts)}, got {activation!r}")
    critic = "vf" if algo in ("ppo", "a2c") else "qf"
    return {"net_arch": {"pi": list(net_arch), critic: [64, 64]}, "activation_fn": acts[activation]}


def resolve_hyperparams(config: TrainConfig) -> dict[str, Any]:
    """The file's hyperparameters for ``config.env_id`` with ``config.hyperparams`` merged in,
    ``n_timesteps`` / ``n_envs`` set from the config where it gives them (validated)."""
    from agents import hyperparams as hpm

    hp = hpm.load(config.algo, config.env_id, config.hyperparams_file)
    hp = hpm.apply_overrides(hp, config.hyperparams)
    if config.total_timesteps is not None:
        hp["n_timesteps"] = config.total_timesteps
    if config.n_envs is not None:
        hp["n_envs"] = config.n_envs
    hp.setdefault("n_envs", 1)
    hp["n_timesteps"] = int(float(hp.get("n_timesteps", 100_000)))
    hpm.validate(config.algo, hp)
    if config.bc_policy is not None:
        pk = dict(hp.get("policy_kwargs") or {})
        arch = config.bc_policy.net_arch
        pk["net_arch"] = dict(arch) if isinstance(arch, dict) else list(arch)
        pk["activation_fn"] = {"Tanh": "tanh", "ReLU": "relu"}.get(
            config.bc_policy.activation_fn.__name__, "tanh"
        )
        hp["policy_kwargs"] = pk
    return hp


def make_vec_env(
    config: TrainConfig, n_envs: int, seed: int, monitor_file: str | None = None, privileged: bool = False
) -> Any:
    """The training ``VecEnv`` of ``config`` (native or dummy), wrapped in ``VecMonitor``;
    ``privileged``: with the integrator appended to the observation (privileged critics)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from agents.vec_env import make_native_vec_env

    kwargs = dict(config.env_kwargs)
    _check_env_kwargs(config.env_id, kwargs)
    if config.vec_env == "native":

        def wrapper(v: Any) -> Any:
            if config.certificate is not None:
                from gym_nntrack.governor import VectorReferenceGovernorWrapper

                v = VectorReferenceGovernorWrapper(v, config.certificate, network=config.governor_network)
            if privileged:
                from gym_nntrack.envs.privileged import PrivilegedVectorObservation

                v = PrivilegedVectorObservation(v)
            return v

        venv = make_native_vec_env(config.env_id, n_envs, seed=seed, env_kwargs=kwargs, wrapper=wrapper)
    else:

        def factory() -> Any:
            return make_env(config.env_id, config.certificate, config.governor_network, kwargs, privileged)

        venv = DummyVecEnv([factory] * n_envs)
        venv.seed(seed)
    return VecMonitor(venv, filename=monitor_file)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _callbacks(config: TrainConfig, n_envs: int, privileged: bool = False) -> list[Any]:
    from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    cert_cb = config.certified
    out: list[Any] = ([cert_cb] if cert_cb is not None else []) + list(config.callbacks)
    if cert_cb is not None and config.log_dir is not None:
        cert_cb.out_dir = os.path.join(config.log_dir, "certified")
        os.makedirs(cert_cb.out_dir, exist_ok=True)
        cert_cb.save_freq = config.checkpoint_freq
    if config.checkpoint_freq and cert_cb is None:
        assert config.log_dir is not None
        path = os.path.join(config.log_dir, "checkpoints")
        out.append(
            CheckpointCallback(max(config.checkpoint_freq // n_envs, 1), path, name_prefix=config.algo)
        )
    if config.eval_freq:
        assert config.log_dir is not None

        def factory() -> Any:
            return Monitor(
                make_env(
                    config.env_id, config.certificate, config.governor_network, config.env_kwargs, privileged
                )
            )

        eval_env = VecMonitor(DummyVecEnv([factory]))  # same wrapper type as the training env
        eval_env.seed(config.seed + 10_000)
        on_best = None
        if cert_cb is not None:
            from agents.certified.callback import CertifiedBestCallback

            cert_cb.governed_envs.append(eval_env)  # its governor follows the acting policy too

            on_best = CertifiedBestCallback(cert_cb, os.path.join(config.log_dir, "best_model.zip"))
        out.append(
            EvalCallback(
                eval_env,
                n_eval_episodes=config.eval_episodes,
                eval_freq=max(config.eval_freq // n_envs, 1),
                best_model_save_path=config.log_dir,
                log_path=config.log_dir,
                deterministic=True,
                callback_on_new_best=on_best,
                verbose=config.verbose,
            )
        )
    return out


def _write_config(config: TrainConfig, hp: dict[str, Any]) -> None:
    """``log_dir/config.json``: the resolved run (hyperparameters, env kwargs, seed)."""
    assert config.log_dir is not None
    from gym_nntrack._atomic import atomic_write

    skip = {"bc_policy", "certificate", "governor_network", "callbacks", "certified"}
    record = {f.name: getattr(config, f.name) for f in fields(config) if f.name not in skip}
    record["resolved_hyperparams"] = hp
    record["warm_start"] = config.bc_policy is not None
    record["governor"] = config.certificate is not None
    with atomic_write(os.path.join(config.log_dir, "config.json")) as fh:
        json.dump(record, fh, indent=2, default=str)


def _privileged_policy(algo: str, venv: Any, kwargs: dict[str, Any]) -> type:
    """The asymmetric policy class of ``algo``; sets ``policy_kwargs["actor_obs_dim"]`` (the
    size of the env's own observation, before :class:`PrivilegedObservation` appended ``xi``)."""
    from agents.policies import PRIVILEGED_POLICIES

    n_obs = venv.get_attr("n_obs")[0] if hasattr(venv, "get_attr") else None
    if not isinstance(n_obs, int):
        raise ValueError("privileged_critic needs the PrivilegedObservation wrapper on the training env")
    kwargs["policy_kwargs"] = {**(kwargs.get("policy_kwargs") or {}), "actor_obs_dim": n_obs}
    return PRIVILEGED_POLICIES[algo]


def train(config: TrainConfig) -> Any:
    """Train an SB3 agent as ``config`` says and return the model.

    Raises
    ------
    ValueError
        For a bad config field, an unknown hyperparameter or env kwarg (named), or a BC
        policy that does not fit PPO's policy.
    """
    import stable_baselines3 as sb3

    from agents import hyperparams as hpm

    config.validate()
    hp = resolve_hyperparams(config)
    n_envs = int(hp["n_envs"])
    privileged = bool(hp.get("privileged_critic", False))
    tb = None
    monitor = None
    if config.log_dir is not None:
        os.makedirs(config.log_dir, exist_ok=True)
        monitor = os.path.join(config.log_dir, "monitor.csv")
        tb = os.path.join(config.log_dir, "tb")
        _write_config(config, hp)
    with _torch_threads(config.torch_threads):
        venv = make_vec_env(config, n_envs, config.seed, monitor, privileged)
        kwargs = hpm.build_kwargs(config.algo, hp, int(np.prod(venv.action_space.shape)))
        policy = hp.get("policy", "MlpPolicy")
        if privileged:
            policy = _privileged_policy(config.algo, venv, kwargs)
        cls = getattr(sb3, config.algo.upper())
        try:
            model = cls(
                policy,
                venv,
                seed=config.seed,
                device="cpu",
                verbose=config.verbose,
                tensorboard_log=tb,
                **kwargs,
            )
        except TypeError as exc:
            raise ValueError(f"bad hyperparameters for {config.algo.upper()}: {exc}") from exc
        if config.bc_policy is not None:
            try:
                model.policy.load_state_dict(config.bc_policy.state_dict())
            except RuntimeError as exc:
                raise ValueError(f"the BC policy does not match PPO's policy architecture: {exc}") from exc
        model.learn(
            total_timesteps=int(hp["n_timesteps"]),
            callback=_callbacks(config, n_envs, privileged) or None,
            progress_bar=config.progress_bar,
            tb_log_name=config.algo,
        )
    return model


@dataclass(frozen=True)
class EvalResult:
    """Tracking quality over evaluation episodes.

    Attributes
    ----------
    mean_tracking_error : mean over episodes and steps of ``|r_requested - y|``
    steady_state_offset : mean over converged episodes of ``|r_requested - y|`` in the last
        ``tail`` steps (NaN when none converged)
    mean_offset : mean over *all* episodes of ``|r_requested - y|`` at the episode's last step
        (a terminated episode counts with its error when it fell)
    converged_fraction : episodes not terminated whose last-``tail`` error stays below ``tol``
    terminated_fraction : episodes that terminated (the state left the env's bounds)
    mean_return : mean episode return
    episodes : number of episodes
    """

    mean_tracking_error: float
    steady_state_offset: float
    mean_offset: float
    converged_fraction: float
    terminated_fraction: float
    mean_return: float
    episodes: int

    def __str__(self) -> str:
        return (
            f"{self.episodes} episodes: converged = {100 * self.converged_fraction:.1f} %, "
            f"terminated = {100 * self.terminated_fraction:.1f} %, mean |offset| at the end = "
            f"{self.mean_offset:.3g}, mean |r - y| = {self.mean_tracking_error:.4g}, "
            f"mean return = {self.mean_return:.4g}"
        )

    def to_dict(self) -> dict[str, float | int]:
        """Plain-Python fields (for ``--json``)."""
        return asdict(self)


def _action_fn(controller: Any) -> Callable[[NDArray[np.float32]], FloatArray]:
    from gym_nntrack.model.network import Network

    if isinstance(controller, Network):
        return lambda obs: controller.forward(np.asarray(obs, dtype=np.float64))
    if hasattr(controller, "predict"):
        return lambda obs: controller.predict(obs, deterministic=True)[0]
    if callable(controller):
        return controller
    raise TypeError("controller must be an SB3 model/policy, a Network or a callable obs -> action")


def evaluate(
    controller: Any,
    n_episodes: int = 20,
    env_id: str = DEFAULT_ENV_ID,
    seed: int = 0,
    tail: int = 50,
    tol: float = 1e-2,
    env: Any = None,
    env_kwargs: dict[str, Any] | None = None,
) -> EvalResult:
    """Run deterministic episodes and measure tracking.

    Parameters
    ----------
    controller : SB3 model or policy (``predict(obs, deterministic=True)``), a
        :class:`gym_nntrack.Network` (its forward on the observation; include the action clip)
        or a callable ``obs -> action`` (e.g. :mod:`agents.baselines`)
    n_episodes, seed : episodes ``reset(seed=seed + i)``
    env_id : env of :func:`make_env` (``"state"`` / ``"output_error"`` name the v1 ids)
    tail, tol : converged means not terminated and ``max |r - y| < tol`` over the last
        ``tail`` steps
    env : gymnasium.Env, optional (instead of ``env_id``/``env_kwargs``)
    """
    act = _action_fn(controller)
    own = env is None
    env = make_env(env_id, env_kwargs=env_kwargs) if own else env
    errs, offsets, finals, conv, fell, rets = [], [], [], [], [], []
    try:
        for i in range(n_episodes):
            obs, info = env.reset(seed=seed + i)
            ep_err: list[float] = []
            ret, terminated, truncated = 0.0, False, False
            while not (terminated or truncated):
                obs, rew, terminated, truncated, info = env.step(np.asarray(act(obs), dtype=np.float32))
                ret += float(rew)
                ep_err.append(float(np.max(np.abs(info["tracking_error"]))))
            e = np.asarray(ep_err)
            errs.append(float(np.mean(e)))
            finals.append(float(e[-1]))
            rets.append(ret)
            fell.append(bool(terminated))
            ok = (not terminated) and e.size >= tail and float(np.max(e[-tail:])) < tol
            conv.append(ok)
            if ok:
                offsets.append(float(np.mean(e[-tail:])))
    finally:
        if own:
            env.close()
    return EvalResult(
        mean_tracking_error=float(np.mean(errs)),
        steady_state_offset=float(np.mean(offsets)) if offsets else float("nan"),
        mean_offset=float(np.mean(finals)),
        converged_fraction=float(np.mean(conv)),
        terminated_fraction=float(np.mean(fell)),
        mean_return=float(np.mean(rets)),
        episodes=n_episodes,
    )
