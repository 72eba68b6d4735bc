"""Run a sweep on Ray Tune: the search space, the Tune trial, restore, the results.

- **Where:** an existing Ray cluster when ``address`` (or ``RAY_ADDRESS``) is given, else a
  local Ray started here with ``resources.num_cpus`` CPUs (default: the machine's); a Ray
  already initialised in this process is used as it is. On a cluster the storage must be
  visible to every node (a shared file system or a URI such as ``s3://``), and the nodes
  need this package installed; each trial's metrics come back to the driver in the
  ``ResultGrid``, its artifacts are in its storage directory.
- **A trial** (:func:`_tune_trial`) runs :func:`agents.sweep.trial.run_trial` in a scratch
  directory and reports its metrics with that directory as the Tune checkpoint, so Tune
  persists the artifacts into ``STORAGE/NAME/<trial id>/checkpoint_000000/``. Torch gets as
  many threads as the trial has CPUs (``resources.cpus_per_trial``), so concurrent trials
  do not oversubscribe the cores.
- **Resume** (:func:`run` with ``resume=True``): ``Tuner.restore`` with finished and errored
  trials skipped and unfinished ones resumed. The experiment state is saved every second
  (``TUNE_GLOBAL_CHECKPOINT_S``, unless set) and a resumed trial that had already persisted its
  artifacts re-reports them instead of training again, so no finished trial is lost or rerun.
- **Workers:** Tune's trial actors run in the workers Ray prestarts at ``ray.init``
  (:func:`_prestarted_workers`), not in new processes.
- **Loggers:** Tune's CSV and JSON result files, not its TensorBoard files (:func:`_loggers`).
- **Failures:** a trial that raises is retried ``stop.max_failures`` times, then reported
  with its error; the other trials go on (unless ``stop.fail_fast``).
"""

from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from agents.sweep.config import SelectSettings, SweepConfig, SweepConfigError, trial_from_dict
from agents.sweep.files import write_json

__all__ = [
    "run",
    "SweepResult",
    "TrialRecord",
    "param_space",
    "connect",
    "expected_trials",
    "search_objective",
    "SNAPSHOT",
    "OBJECTIVE",
]

#: the trial and space sections as the sweep started (``--resume`` refuses a changed file)
SNAPSHOT = "sweep_config.json"
#: the metric the searcher optimises (``search.mode: optuna``): :func:`search_objective`
OBJECTIVE = "search_objective"


@dataclass
class TrialRecord:
    """One trial of the sweep, as the driver sees it.

    Attributes
    ----------
    trial_id : Tune's id (also the trial's directory name)
    params : the sampled values of the space keys
    metrics : the reported metrics (empty if the trial failed or did not run)
    status : ``ok``, ``failed`` or ``not_run`` (stopped by the time budget before reporting)
    error : the failure, one line
    path : the trial's directory in the storage; artifacts : its artifact directory
    """

    trial_id: str
    params: dict[str, Any]
    metrics: dict[str, Any] = field(default_factory=dict)
    status: str = "ok"
    error: str = ""
    path: str = ""
    artifacts: str = ""


@dataclass
class SweepResult:
    """All trials of a sweep and where its outputs are."""

    config: SweepConfig
    trials: list[TrialRecord]
    experiment_path: str
    best: TrialRecord | None = None
    table_path: str = ""
    csv_path: str = ""
    figure_path: str = ""
    #: epoch seconds of :func:`run`'s phases: ``started``, ``fit_started`` (checks, Ray and the
    #: Tuner ready), ``fit_ended`` (Tune's ``fit`` returned), ``ended`` (records and files written)
    marks: dict[str, float] = field(default_factory=dict)

    @property
    def failed(self) -> list[TrialRecord]:
        """The trials that raised."""
        return [t for t in self.trials if t.status == "failed"]

    @property
    def never_started(self) -> int:
        """Configurations of the space that Tune never generated (the time budget ran out first)."""
        return max(expected_trials(self.config) - len(self.trials), 0)

    @property
    def complete(self) -> bool:
        """Every configuration of the space ran and reported."""
        return self.never_started == 0 and all(t.status == "ok" for t in self.trials)


def expected_trials(cfg: SweepConfig) -> int:
    """Trials of the sweep: the grid's product times ``num_samples`` (random search: ``num_samples``)."""
    n = cfg.search.num_samples
    if cfg.search.mode == "grid":
        for spec in cfg.space.values():
            if isinstance(spec, list):
                n *= len(spec)
    return n


def param_space(cfg: SweepConfig) -> dict[str, Any]:
    """Tune's ``param_space`` of the space keys (grid: lists -> ``grid_search``; else ``choice``)."""
    from ray import tune

    out: dict[str, Any] = {}
    for key, spec in cfg.space.items():
        if isinstance(spec, list):
            out[key] = tune.grid_search(spec) if cfg.search.mode == "grid" else tune.choice(list(spec))
            continue
        (dist, args), = spec.items()  # fmt: skip
        if dist == "choice":
            out[key] = tune.choice(list(args))
        elif dist == "uniform":
            out[key] = tune.uniform(float(args[0]), float(args[1]))
        elif dist == "loguniform":
            out[key] = tune.loguniform(float(args[0]), float(args[1]))
        else:
            out[key] = tune.randint(int(args[0]), int(args[1]))
    return out


def _trial_dirname(trial: Any) -> str:
    """The trial's directory: its id (stable across a restore)."""
    return str(trial.trial_id)


def _finished_artifacts(experiment_path: str, trial_id: str) -> str | None:
    """The artifact directory a previous run of this trial persisted (local/shared storage)."""
    if "://" in experiment_path:
        return None
    hits = sorted(glob.glob(os.path.join(experiment_path, trial_id, "checkpoint_*", "metrics.json")))
    return os.path.dirname(hits[-1]) if hits else None


def search_objective(metrics: dict[str, Any], select: SelectSettings) -> dict[str, float]:
    """The searcher's objective :data:`OBJECTIVE`: ``select.metric``, when the trial qualifies.

    A trial qualifies when it reported a finite ``select.metric`` and, with
    ``select.require_certified``, every requested certificate holds. A trial that does not
    qualify reports no objective, which Tune's ``OptunaSearch`` tells Optuna as *pruned*.
    """
    value = metrics.get(select.metric)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        return {}
    if select.require_certified and metrics.get("certified") is not True:
        return {}
    return {OBJECTIVE: float(value)}


def _tune_trial(
    params: dict[str, Any], base: dict[str, Any], experiment_path: str, cpus: float, select: SelectSettings
) -> None:
    """The Tune function trainable: one :func:`agents.sweep.trial.run_trial`, reported once."""
    from ray import tune

    from agents.sweep.trial import run_trial

    trial_id = tune.get_context().get_trial_id()
    previous = _finished_artifacts(experiment_path, trial_id)
    ckpt = tune.get_checkpoint()
    if previous is not None or ckpt is not None:
        if previous is None:
            with ckpt.as_directory() as d:  # type: ignore[union-attr]
                metrics = _read_metrics(d)
        else:
            metrics = _read_metrics(previous)
        tune.report({**metrics, **search_objective(metrics, select), "reused": True})
        return
    cfg = trial_from_dict(base, params)
    scratch = tempfile.mkdtemp(prefix=f"nntrack-{trial_id}-")
    try:
        metrics = run_trial(cfg, scratch, cpus=cpus)
        tune.report(
            {**metrics, **search_objective(metrics, select), "reused": False},
            checkpoint=tune.Checkpoint.from_directory(scratch),
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _read_metrics(directory: str) -> dict[str, Any]:
    with open(os.path.join(directory, "metrics.json"), encoding="utf-8") as fh:
        return dict(json.load(fh))


def _tune_actor_env() -> dict[str, str] | None:
    """Tune's default environment variables of a trial actor (``PL_DISABLE_FORK=1``), or None.

    The dict is ``ray.tune.execution.class_cache.DEFAULT_ENV_VARS`` (Ray 2.61), a private name:
    None where a Ray release no longer has it, and then :func:`_prestarted_workers` does nothing.
    """
    try:
        from ray.tune.execution import class_cache
    except ImportError:
        return None
    env = getattr(class_cache, "DEFAULT_ENV_VARS", None)
    return env if isinstance(env, dict) else None


@contextlib.contextmanager
def _prestarted_workers() -> Iterator[None]:
    """Let Tune place its trial actors in the workers Ray prestarted (docs/sweep.md, session 7).

    Tune registers the trainable actor with the ``runtime_env`` ``{"env_vars": {"PL_DISABLE_FORK":
    "1"}}`` (for PyTorch Lightning, which no trial uses). A worker with a ``runtime_env`` other than
    the job's is a new process, so the ``num_cpus`` workers Ray prestarts at ``ray.init``, which
    have already paid Python and ``import ray``, were left idle, and every trial actor waited for a
    new process (0.5-1.3 s of CPU per worker, on the sweep's critical path). Inside this context
    Tune's default is empty, so the actor's ``runtime_env`` is the job's and Ray hands it a
    prestarted worker. The variable itself still reaches the workers of a local Ray started by
    :func:`connect`, through the environment they inherit. Tune's default is restored on exit.
    """
    env = _tune_actor_env()
    saved = dict(env or {})
    if env is not None:
        env.clear()
    try:
        yield
    finally:
        if env is not None:
            env.update(saved)


def connect(address: str | None = None, num_cpus: int = 0) -> bool:
    """Connect to Ray: ``address`` / ``RAY_ADDRESS``, else start a local Ray.

    A local Ray inherits Tune's default actor environment (:func:`_prestarted_workers`).
    Returns True when this call started (or connected) Ray and should shut it down.
    """
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            for name, value in (_tune_actor_env() or {}).items():
                os.environ.setdefault(name, value)  # the local raylet's workers inherit it
            ray.init(num_cpus=num_cpus or None, include_dashboard=False, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = address or "a local Ray"
        raise SweepConfigError(
            f"cannot start or reach Ray ({where}): {str(exc).strip().splitlines()[0]}"
        ) from exc
    return True


def _check_searcher(cfg: SweepConfig) -> None:
    """Optuna is importable when the search needs it (checked before Ray starts)."""
    if cfg.search.mode != "optuna":
        return
    try:
        import optuna  # noqa: F401 - Tune's OptunaSearch needs it
    except ImportError as exc:
        raise SweepConfigError("search.mode 'optuna' needs optuna (pip install -e '.[sweep]')") from exc


def _searcher(cfg: SweepConfig) -> Any:
    """The search algorithm of ``cfg.search.mode``, limited to ``max_concurrent_trials``."""
    s, limit = cfg.search, cfg.resources.max_concurrent_trials
    if s.mode != "optuna":
        from ray.tune.search.basic_variant import BasicVariantGenerator

        # the generator's own limit: Tune ignores max_concurrent_trials with a SearchGenerator
        return BasicVariantGenerator(random_state=s.seed, max_concurrent=limit)
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    searcher = OptunaSearch(metric=OBJECTIVE, mode=cfg.select.mode, seed=s.seed)
    return ConcurrencyLimiter(searcher, max_concurrent=limit) if limit > 0 else searcher


def _loggers() -> list[Any]:
    """Tune's CSV and JSON result loggers, what ``ExperimentAnalysis`` reads.

    Not its TensorBoard logger: tensorboardX imports torch into the driver before the first
    trial can start (a 6-trial sweep at a load average of 8-12: the driver's CPU 10.7 s with it,
    4.8 s without; docs/sweep.md). ``TUNE_DISABLE_AUTO_CALLBACK_LOGGERS``, set by :func:`run`
    unless already set, keeps Tune from adding it; set it to ``0`` for TensorBoard files.
    """
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback

    return [CSVLoggerCallback(), JsonLoggerCallback()]


def _tuner(cfg: SweepConfig, resume: bool) -> Any:
    from ray import tune

    cpus = float(cfg.resources.cpus_per_trial)
    trainable = tune.with_resources(
        tune.with_parameters(
            _tune_trial,
            base=cfg.trial.to_dict(),
            experiment_path=cfg.experiment_path,
            cpus=cpus,
            select=cfg.select,
        ),
        {"cpu": cpus},
    )
    if resume:
        return tune.Tuner.restore(
            cfg.experiment_path,
            trainable,
            resume_unfinished=True,
            resume_errored=False,
            restart_errored=False,
        )
    s, st = cfg.search, cfg.stop
    tune_config = tune.TuneConfig(
        num_samples=s.num_samples,
        search_alg=_searcher(cfg),
        time_budget_s=st.time_budget_s or None,
        trial_dirname_creator=_trial_dirname,
        reuse_actors=True,  # a worker imports torch, SB3 and cvxpy once, not once per trial
    )
    run_config = tune.RunConfig(
        name=cfg.name,
        storage_path=cfg.storage,
        failure_config=tune.FailureConfig(max_failures=st.max_failures, fail_fast=st.fail_fast),
        verbose=0,
        callbacks=_loggers(),
    )
    return tune.Tuner(trainable, param_space=param_space(cfg), tune_config=tune_config, run_config=run_config)


def _trial_configs(grid: Any) -> dict[str, dict[str, Any]]:
    """Trial id -> sampled config of every trial, also those that never reported."""
    import logging

    from ray import tune

    log = logging.getLogger("ray.tune.analysis.experiment_analysis")
    level = log.level
    log.setLevel(logging.ERROR)  # its warning lists every trial without results: the table says it
    try:
        analysis = tune.ExperimentAnalysis(grid.experiment_path)
    except Exception:  # noqa: BLE001 - the configs of reported trials are still in the results
        return {}
    finally:
        log.setLevel(level)
    return {str(t.trial_id): dict(t.config or {}) for t in analysis.trials}


def _records(grid: Any, cfg: SweepConfig) -> list[TrialRecord]:
    configs = _trial_configs(grid)
    out = []
    for res in grid:
        tid = os.path.basename(str(res.path))  # the trial's directory is its id (_trial_dirname)
        conf = dict(res.config or configs.get(tid, {}))
        rec = TrialRecord(tid, {k: conf.get(k) for k in cfg.space}, path=str(res.path))
        if res.error is not None:
            rec.status = "failed"
            rec.error = _one_line(res.error)
        elif not res.metrics or "mean_return" not in res.metrics:
            rec.status = "not_run"
        else:
            rec.metrics = dict(res.metrics)
            # a trial resumed after its artifacts were persisted but before Tune recorded them
            # re-reports without a checkpoint: its artifacts are still on the storage
            found = _finished_artifacts(cfg.experiment_path, tid) if res.checkpoint is None else None
            rec.artifacts = str(res.checkpoint.path) if res.checkpoint is not None else (found or "")
        out.append(rec)
    return sorted(out, key=lambda r: r.trial_id)


def _one_line(exc: BaseException) -> str:
    """The innermost error of a Tune failure, as ``Type: message`` on one line."""
    cause: BaseException = exc
    while getattr(cause, "cause", None) is not None and cause is not cause.cause:  # type: ignore[attr-defined]
        cause = cause.cause  # type: ignore[attr-defined]
    text = str(cause).strip().splitlines()
    last = [ln.strip() for ln in text if ln.strip()]
    msg = last[-1] if last else type(cause).__name__
    return msg if len(msg) <= 300 else msg[:297] + "..."


def _check_storage(cfg: SweepConfig, resume: bool) -> None:
    from ray import tune

    exists = tune.Tuner.can_restore(cfg.experiment_path)
    if resume and not exists:
        raise SweepConfigError(f"nothing to resume at {cfg.experiment_path!r}")
    if not resume and exists:
        raise SweepConfigError(
            f"{cfg.experiment_path!r} already holds a sweep (use --resume or another name)"
        )
    if "://" in cfg.experiment_path:
        return
    snapshot = os.path.join(cfg.experiment_path, SNAPSHOT)
    current = {"trial": cfg.trial.to_dict(), "space": json.loads(json.dumps(cfg.space))}
    if not resume:
        os.makedirs(cfg.experiment_path, exist_ok=True)
        write_json(snapshot, current)
    elif os.path.isfile(snapshot):
        with open(snapshot, encoding="utf-8") as fh:
            stored = json.load(fh)
        changed = _first_difference(stored, current)
        if changed:
            raise SweepConfigError(f"the sweep file changed since the sweep started: {changed!r} differs")


def _first_difference(a: Any, b: Any, prefix: str = "") -> str:
    """The first dotted key whose value differs between two nested dicts ('' if none)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
            if d:
                return d
        return ""
    return "" if a == b else prefix.rstrip(".")


def run(
    cfg: SweepConfig, address: str | None = None, resume: bool = False, figure: bool = True
) -> SweepResult:
    """Run (or resume) a sweep and write its table and Pareto figure.

    Parameters
    ----------
    cfg : SweepConfig
    address : str, optional
        A Ray cluster (``ray://HOST:PORT`` or a GCS address); default ``RAY_ADDRESS``, else a
        local Ray.
    resume : bool
        Continue the interrupted sweep at ``cfg.experiment_path`` (Tune's restore).
    figure : bool
        Write the Pareto figure (matplotlib).

    Returns
    -------
    SweepResult
        Every trial (failed ones with their error) and the best one (:mod:`agents.sweep.results`).

    Raises
    ------
    SweepConfigError
        Resume without a sweep, or a new sweep over an existing one.
    """
    from agents.sweep import results

    os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", "1")
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # no TensorBoard logger: _loggers
    if "://" not in cfg.storage:
        os.makedirs(cfg.storage, exist_ok=True)
    marks = {"started": time.time()}
    _check_searcher(cfg)
    _check_storage(cfg, resume)  # before Ray starts: a bad request fails fast
    owned = connect(address, cfg.resources.num_cpus)
    try:
        tuner = _tuner(cfg, resume)
        marks["fit_started"] = time.time()
        with _prestarted_workers():
            grid = tuner.fit()
        marks["fit_ended"] = time.time()
    finally:
        if owned:
            import ray

            ray.shutdown()
    out = SweepResult(cfg, _records(grid, cfg), cfg.experiment_path, marks=marks)
    results.write(out, figure=figure)
    marks["ended"] = time.time()
    return out
