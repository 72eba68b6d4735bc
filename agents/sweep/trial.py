"""One sweep trial, without Ray: train, export, certify (Thm 2 and 3), evaluate, keep artifacts.

:func:`run_trial` is what a Tune trial runs (:mod:`agents.sweep.runner`) and what the
sequential baseline of ``benchmarks/bench_sweep.py`` runs in one process. It writes into its
directory:

- ``model.zip``: the SB3 model (for ``bc`` a PPO model holding the cloned policy, as
  ``nntrack train imitation`` saves it);
- ``network.npz``: the exact export (:func:`agents.export.export_policy`), what is certified;
- ``cert_local.json`` / ``cert_reference-set.json``: the certificates of Thm 2 (``r = 0``) and
  Thm 3 (``r_nom = 0``), with ``d`` optimised when asked (:func:`gym_nntrack.certify`);
- ``evaluation.json``: :func:`agents.rl.evaluate` without and with the reference governor;
- ``trial.json``: the trial configuration; ``metrics.json``: the flat metrics reported to Tune.

A certificate that is not certified is a result (its status is reported), not a failure; an
exception anywhere is a failed trial.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from agents.sweep.config import TrialConfig
from agents.sweep.files import write_json

__all__ = [
    "run_trial",
    "train_bc",
    "train_rl",
    "certify_network",
    "evaluate_network",
    "import_stack",
    "INPUT_MODE",
    "HEAVY_MODULES",
    "STAGES",
]

#: metrics of :class:`agents.rl.EvalResult` reported per trial -> their names in the metrics
EVAL_METRICS = {
    "converged_fraction": "converged",
    "mean_return": "mean_return",
    "mean_offset": "mean_offset",
    "terminated_fraction": "terminated",
}
#: env observation mode -> network input mode (:func:`gym_nntrack.model.loop.input_maps`)
INPUT_MODE = {"state": "state_reference", "output_error": "output_error"}
#: the modules a trial needs that take seconds to import on a first use in a process: torch,
#: ``torch._dynamo`` (imported by the first ``torch.optim.Adam``), python-control (``pendulum``'s
#: discretisation; it imports scipy.signal and scipy.stats), SB3, cvxpy. :func:`import_stack`
#: imports them first, so that a trial's ``import_s`` is the import cost its process paid (0 after
#: the process's first trial) and its ``train_s`` is training
HEAVY_MODULES = (
    "torch", "torch._dynamo", "control", "stable_baselines3", "cvxpy", "clarabel",
    "agents.imitation", "agents.mpc", "agents.rl", "agents.export", "gym_nntrack.certify",
)  # fmt: skip
#: the stages of :func:`run_trial`, each reported as ``<stage>_s`` (wall) and ``<stage>_cpu_s``
STAGES = ("import", "train", "save", "certify", "evaluate")


def train_bc(cfg: TrialConfig) -> tuple[Any, dict[str, Any]]:
    """Behaviour cloning (or DAgger) of the tracking MPC into a PPO model.

    Returns
    -------
    model, info
        A ``stable_baselines3.PPO`` whose policy is the cloned one, and the MSE before/after;
        for plain BC also the CPU seconds of the MPC data set (``data_cpu_s``) and of the fit
        (``fit_cpu_s``).
    """
    import stable_baselines3 as sb3

    from agents import imitation as im
    from agents.mpc import TrackingMPC
    from agents.rl import ENV_IDS, make_env, policy_kwargs
    from gym_nntrack.model.plant import pendulum

    s = cfg.imitation
    plant = pendulum()
    mode = INPUT_MODE[cfg.observation]
    env = make_env(ENV_IDS[cfg.observation])
    policy = im.make_policy(
        env.observation_space, env.action_space, cfg.net_arch, cfg.activation, seed=cfg.seed
    )
    bc = {"epochs": s.epochs, "batch_size": s.batch_size, "lr": s.lr, "hidden_l2": s.hidden_l2,
          "reference_l2": s.reference_l2, "reference_direction": im.reference_direction(plant, mode),
          "progress": False}  # fmt: skip
    mpc = TrackingMPC(plant, horizon=s.horizon)
    if s.dagger_rounds > 1:
        res, data = im.dagger(policy, mpc, mode, rounds=s.dagger_rounds, n_trajectories=s.trajectories,
                              steps=s.steps, r_range=s.r_range, x0_range=s.x0_range, bc_kwargs=bc,
                              seed=cfg.seed, progress=False)  # fmt: skip
        cpu: dict[str, float] = {}
    else:
        cpu0 = time.thread_time()
        data = im.mpc_dataset(mpc, mode, s.trajectories, s.steps, s.r_range, s.x0_range, seed=cfg.seed,
                              progress=False)  # fmt: skip
        cpu1 = time.thread_time()
        res = im.behaviour_cloning(policy, data, seed=cfg.seed, **bc)
        cpu = {"data_cpu_s": cpu1 - cpu0, "fit_cpu_s": time.thread_time() - cpu1}
    pk = policy_kwargs("ppo", cfg.net_arch, cfg.activation)
    model = sb3.PPO("MlpPolicy", env, seed=cfg.seed, device="cpu", policy_kwargs=pk)
    model.policy.load_state_dict(policy.state_dict())
    return model, {"samples": len(data), "mse_initial": res.initial_loss, "mse_final": res.final_loss, **cpu}


def train_rl(cfg: TrialConfig, bc_policy: Any = None) -> Any:
    """The ONE adapter from a trial configuration to the RL API, :func:`agents.rl.train`.

    Everything the sweep needs from the RL API goes through here, so a change of that API is
    a change of this function only. The algorithm's tuned hyperparameter file
    (:mod:`agents.hyperparams`) is the base; ``rl.hyperparams`` overrides it key by key, the
    trial's ``net_arch`` / ``activation`` set the actor (the critic keeps 64 x 64), and
    ``rl.timesteps`` / ``rl.n_envs`` override the file's when non-zero. Returns the trained
    SB3 model.
    """
    from agents.rl import ENV_IDS, TrainConfig, train

    r = cfg.rl
    hp = dict(r.hyperparams)
    critic = "vf" if cfg.algo == "ppo" else "qf"
    pk = {"net_arch": {"pi": list(cfg.net_arch), critic: [64, 64]}, "activation_fn": cfg.activation}
    hp["policy_kwargs"] = {**pk, **dict(hp.get("policy_kwargs") or {})}
    config = TrainConfig(
        algo=cfg.algo,
        env_id=ENV_IDS[cfg.observation],
        total_timesteps=r.timesteps or None,
        seed=cfg.seed,
        n_envs=r.n_envs or None,
        hyperparams_file=r.hyperparams_file or None,
        hyperparams=hp,
        env_kwargs=dict(r.env_kwargs),
        torch_threads=max(int(torch_threads()), 1),
        bc_policy=bc_policy,
    )
    return train(config)


def torch_threads() -> int:
    """Torch's current intra-op threads (set per trial by :func:`run_trial`)."""
    import torch

    return int(torch.get_num_threads())


def _train(cfg: TrialConfig) -> tuple[Any, dict[str, Any]]:
    if cfg.algo == "bc":
        return train_bc(cfg)
    bc_policy, info = None, {}
    if cfg.rl.bc_warm_start:
        bc_model, info = train_bc(cfg)
        bc_policy = bc_model.policy
    return train_rl(cfg, bc_policy), info


def certify_network(net: Any, cfg: TrialConfig, theorem: str) -> Any:
    """Thm 2 (``theorem="local"``, ``r = 0``) or Thm 3 (``"reference-set"``, ``r_nom = 0``)."""
    from gym_nntrack.certify import certify

    c = cfg.certify
    objective = c.objective if (theorem == "reference-set" or c.objective != "range") else "trace"
    return certify(net, theorem=theorem, d=c.d, sectors=c.sectors, objective=objective,
                   optimize_d=c.optimize_d, solver=c.solver)  # fmt: skip


def _cert_metrics(cert: Any, prefix: str) -> dict[str, Any]:
    """Status, volume (``Certificate.state_volume``) and, for Thm 3, the reference range."""
    out: dict[str, Any] = {f"{prefix}_status": cert.status, f"{prefix}_volume": float("nan")}
    if prefix == "thm3":
        out["thm3_range"] = 0.0
        out["thm3_lo"] = out["thm3_hi"] = float("nan")
    if cert.certified:
        out[f"{prefix}_volume"] = float(cert.state_volume())
        if prefix == "thm3":
            lo, hi = cert.reference_range
            out["thm3_lo"], out["thm3_hi"] = float(np.min(lo)), float(np.max(hi))
            out["thm3_range"] = float(np.min(hi - lo))
    return out


def evaluate_network(net: Any, cfg: TrialConfig, certificate: Any = None) -> dict[str, Any]:
    """:func:`agents.rl.evaluate` of the exported network, inside the governor if a certificate is given."""
    from agents.rl import ENV_IDS, evaluate, make_env

    e = cfg.evaluate
    env_id = ENV_IDS[cfg.observation]
    kwargs = dict(e.env_kwargs) or None
    env = None if certificate is None else make_env(env_id, certificate, net, kwargs)
    try:
        res = evaluate(net, n_episodes=e.episodes, env_id=env_id, seed=e.seed, env=env, env_kwargs=kwargs)
    finally:
        if env is not None:
            env.close()
    return {"env_id": env_id, **res.to_dict()}


def import_stack() -> None:
    """Import :data:`HEAVY_MODULES` (a no-op in a process that already did)."""
    for name in HEAVY_MODULES:
        importlib.import_module(name)


@contextlib.contextmanager
def _stage(m: dict[str, Any], name: str) -> Iterator[None]:
    """Record the stage's wall time ``<name>_s`` and this thread's CPU time ``<name>_cpu_s``.

    The CPU time is the calling thread's (``time.thread_time``): the trial runs torch, BLAS and
    the solvers on one thread, while a Ray worker's own threads (its RPC and I/O) are not the
    trial's work and are left out.
    """
    wall, cpu = time.perf_counter(), time.thread_time()
    try:
        yield
    finally:
        m[f"{name}_s"] = time.perf_counter() - wall
        m[f"{name}_cpu_s"] = time.thread_time() - cpu


def _set_threads(cfg: TrialConfig, cpus: float) -> int:
    import torch

    n = cfg.torch_threads or max(int(math.floor(cpus)), 1)
    torch.set_num_threads(n)
    return n


def _blas_threads() -> int:
    """The most threads any loaded BLAS / OpenMP library would use now (threadpoolctl)."""
    from threadpoolctl import threadpool_info

    return max((int(lib.get("num_threads") or 1) for lib in threadpool_info()), default=1)


def _certify_all(net: Any, cfg: TrialConfig, trial_dir: str, m: dict[str, Any]) -> dict[str, Any]:
    """Certify ``net`` for every requested theorem, save each certificate, add its metrics to ``m``."""
    certs: dict[str, Any] = {}
    for theorem in cfg.certify.theorems:
        cert = certify_network(net, cfg, theorem)
        cert.save(os.path.join(trial_dir, f"cert_{theorem}.json"))
        certs[theorem] = cert
        m.update(_cert_metrics(cert, "thm2" if theorem == "local" else "thm3"))
    return certs


def run_trial(cfg: TrialConfig, trial_dir: str, cpus: float = 1) -> dict[str, Any]:
    """Train, export, certify and evaluate one configuration; artifacts in ``trial_dir``.

    Parameters
    ----------
    cfg : TrialConfig
    trial_dir : str
        Created if missing; receives the files listed in the module docstring.
    cpus : float
        CPUs of the trial; torch gets ``cfg.torch_threads`` threads, or this many when 0.

    Returns
    -------
    dict
        Flat metrics (also in ``metrics.json``): ``converged``, ``mean_return``,
        ``mean_offset``, the same with the ``gov_`` prefix (NaN when no certified Thm 3
        certificate), ``thm2_status``, ``thm2_volume``, ``thm3_status``, ``thm3_volume``,
        ``thm3_range`` (width of the certified reference interval, 0 when not certified),
        ``certified`` (every requested theorem certified), and the accounting of the trial:
        ``started_at`` / ``ended_at`` (epoch s), ``pid``, ``wall_s``, ``cpu_s`` (the trial
        thread's CPU time), ``process_cpu_s`` (the whole process's, e.g. a Ray worker's own
        threads too), ``process_cpu_before_s`` (the CPU the process had spent before this trial
        began: in a worker's first trial, what starting the worker cost) and, per stage of
        :data:`STAGES`, ``<stage>_s`` and ``<stage>_cpu_s``.
    """
    from agents.export import export_policy
    from gym_nntrack.model.plant import pendulum

    os.makedirs(trial_dir, exist_ok=True)
    # the process clock is read first and last, so that its interval encloses the thread's
    # (read the other way round, cpu_s exceeded process_cpu_s by a few us under load)
    process_cpu0 = time.process_time()
    started, cpu0 = time.time(), time.thread_time()
    write_json(os.path.join(trial_dir, "trial.json"), cfg.to_dict())
    m: dict[str, Any] = {"started_at": started, "pid": os.getpid(), "process_cpu_before_s": process_cpu0}
    with _stage(m, "import"):
        import_stack()
    m["torch_threads"] = _set_threads(cfg, cpus)
    m["blas_threads"] = _blas_threads()
    with _stage(m, "train"):
        model, info = _train(cfg)
    m.update({f"bc_{k}": v for k, v in info.items()})
    with _stage(m, "save"):
        model.save(os.path.join(trial_dir, "model.zip"))
        net = export_policy(model.policy, INPUT_MODE[cfg.observation], pendulum())  # type: ignore[arg-type]
        net.save(os.path.join(trial_dir, "network.npz"))
    m["network_sha256"] = net.sha256()
    with _stage(m, "certify"):
        certs = _certify_all(net, cfg, trial_dir, m)
    m["certified"] = bool(certs) and all(c.certified for c in certs.values())
    with _stage(m, "evaluate"):
        evaluation = {"plain": evaluate_network(net, cfg)}
        thm3 = certs.get("reference-set")
        if cfg.evaluate.governor and thm3 is not None and thm3.certified:
            evaluation["governor"] = evaluate_network(net, cfg, thm3)
        write_json(os.path.join(trial_dir, "evaluation.json"), evaluation)
    gov = evaluation.get("governor", {})
    for key, name in EVAL_METRICS.items():
        m[name] = evaluation["plain"][key]
        m[f"gov_{name}"] = gov.get(key, float("nan"))
    m["ended_at"] = time.time()
    m["wall_s"] = m["ended_at"] - started
    m["cpu_s"] = time.thread_time() - cpu0
    m["process_cpu_s"] = time.process_time() - process_cpu0
    write_json(os.path.join(trial_dir, "metrics.json"), m)
    return m
