"""The sweep configuration: a YAML file validated into dataclasses.

A sweep file has six sections (every key optional except where said; ``docs/sweep.md`` and
``agents/sweep/example.yaml`` show them all)::

    name: bc-seeds              # experiment name (a directory under ``storage``)
    storage: sweeps             # where Tune keeps the experiment (relative to the YAML file)
    trial:                      # the base trial (TrialConfig): algorithm, seed, net_arch, ...
      algo: bc
      imitation: {trajectories: 20, epochs: 100}
      certify: {theorems: [local, reference-set], optimize_d: false}
    space:                      # dotted trial keys -> a list (grid / choice) or a distribution
      seed: [0, 1, 2]
      net_arch: [[5, 5], [8, 8]]
      imitation.hidden_l2: {loguniform: [1.0e-4, 1.0e-2]}
    search: {mode: grid, num_samples: 1, seed: 0}
    resources: {cpus_per_trial: 1, max_concurrent_trials: 0}
    stop: {time_budget_s: 600, max_failures: 0}
    select: {metric: mean_return, mode: max, require_certified: true}

An unknown key anywhere (section, trial field, dotted space key, distribution) raises
:class:`SweepConfigError` with one line naming it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

__all__ = [
    "SweepConfigError",
    "ImitationSettings",
    "RLSettings",
    "CertifySettings",
    "EvaluateSettings",
    "TrialConfig",
    "SearchSettings",
    "Resources",
    "StopSettings",
    "SelectSettings",
    "SweepConfig",
    "load_config",
    "parse_config",
    "trial_from_dict",
    "ALGOS",
    "DISTRIBUTIONS",
    "SEARCH_MODES",
]

#: trial algorithms: behaviour cloning of the MPC (``agents.imitation``) or RL (``agents.rl``)
ALGOS = ("bc", "ppo", "sac", "td3")
#: distributions of the search space -> number of parameters
DISTRIBUTIONS = {"uniform": 2, "loguniform": 2, "randint": 2, "choice": None}
THEOREMS = ("local", "reference-set")
#: ``search.mode`` values (:class:`SearchSettings`)
SEARCH_MODES = ("grid", "random", "optuna")


class SweepConfigError(ValueError):
    """A sweep file that cannot be used (one line, naming the key)."""


@dataclass(frozen=True)
class ImitationSettings:
    """Behaviour cloning / DAgger of the tracking MPC (:mod:`agents.imitation`).

    Attributes
    ----------
    trajectories, steps : closed-loop MPC trajectories and their length (the data set)
    horizon : MPC horizon
    epochs, batch_size, lr : Adam on the MSE (:func:`agents.imitation.behaviour_cloning`)
    hidden_l2, reference_l2 : the certifiability penalties (docs/design.md section 5)
    dagger_rounds : 1 = plain BC
    r_range, x0_range : references and start offsets of the data
    """

    trajectories: int = 60
    steps: int = 100
    horizon: int = 20
    epochs: int = 200
    batch_size: int = 256
    lr: float = 1e-2
    hidden_l2: float = 1e-3
    reference_l2: float = 1e-3
    dagger_rounds: int = 1
    r_range: tuple[float, float] = (-0.5, 0.5)
    x0_range: tuple[float, float] = (-0.5, 0.5)


@dataclass(frozen=True)
class RLSettings:
    """RL with Stable-Baselines3 (:mod:`agents.rl`, through :func:`agents.sweep.trial.train_rl`).

    Attributes
    ----------
    timesteps : total env steps; 0 = the hyperparameter file's ``n_timesteps``
    n_envs : parallel envs; 0 = the file's ``n_envs``
    hyperparams_file : rl-zoo style YAML; empty = the shipped ``agents/hyperparams/{algo}.yml``
    hyperparams : overrides of the file's values (``learning_rate``, ``n_steps``, ...), merged
        key by key (``policy_kwargs`` too; the trial's ``net_arch`` / ``activation`` set the actor)
    env_kwargs : keyword arguments of the env
    bc_warm_start : PPO only: start from a behaviour-cloned policy (the ``imitation`` settings)
    """

    timesteps: int = 0
    n_envs: int = 0
    hyperparams_file: str = ""
    hyperparams: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    bc_warm_start: bool = False


@dataclass(frozen=True)
class CertifySettings:
    """Certification of the exported network (:func:`gym_nntrack.certify`).

    Attributes
    ----------
    theorems : subset of ``("local", "reference-set")`` (Thm 2 at ``r = 0``, Thm 3 at ``r_nom = 0``)
    d : first-layer half-width (the paper's 0.345)
    optimize_d : ``false``, ``true`` or a score (``volume``, ``range``, ``union``)
    sectors, objective, solver : as :func:`gym_nntrack.certify`
    """

    theorems: tuple[str, ...] = THEOREMS
    d: float = 0.345
    optimize_d: bool | str = False
    sectors: str = "sound"
    objective: str = "trace"
    solver: str = "auto"


@dataclass(frozen=True)
class EvaluateSettings:
    """Evaluation episodes (:func:`agents.rl.evaluate`), with and without the governor.

    Attributes
    ----------
    episodes : deterministic episodes, ``reset(seed=seed + i)``
    seed : first episode seed (kept apart from training seeds)
    governor : also evaluate inside :class:`gym_nntrack.ReferenceGovernorWrapper` with the
        Thm 3 certificate (when it is certified)
    env_kwargs : keyword arguments of the evaluation env
    """

    episodes: int = 20
    seed: int = 10_000
    governor: bool = True
    env_kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TrialConfig:
    """Everything one trial does: train, export, certify, evaluate.

    Attributes
    ----------
    algo : ``bc`` (imitation of the MPC) or ``ppo`` / ``sac`` / ``td3`` (RL)
    seed : training seed
    net_arch : actor hidden sizes
    activation : ``tanh`` or ``relu``
    observation : ``state`` (``[x, r]``) or ``output_error`` (``r - y``)
    torch_threads : torch threads of the trial; 0 = the trial's CPUs (``resources.cpus_per_trial``)
    """

    algo: str = "bc"
    seed: int = 0
    net_arch: tuple[int, ...] = (5, 5)
    activation: str = "tanh"
    observation: str = "state"
    torch_threads: int = 0
    imitation: ImitationSettings = field(default_factory=ImitationSettings)
    rl: RLSettings = field(default_factory=RLSettings)
    certify: CertifySettings = field(default_factory=CertifySettings)
    evaluate: EvaluateSettings = field(default_factory=EvaluateSettings)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON/YAML-able; tuples as lists)."""
        return _plain(dataclasses.asdict(self))


@dataclass(frozen=True)
class SearchSettings:
    """How the space is searched.

    Attributes
    ----------
    mode : ``grid``: every list is a ``grid_search`` (the product), distributions are drawn
        ``num_samples`` times per grid point; ``random``: every list is a uniform ``choice``
        and ``num_samples`` configurations are drawn (both: Ray Tune's
        ``BasicVariantGenerator``); ``optuna``: as ``random``, but the draws come from Optuna's
        TPE sampler through Tune's ``OptunaSearch``, which optimises the ``select`` section's
        metric (a trial that does not meet ``select.require_certified`` is told to Optuna as
        pruned: it informs no later draw). Needs ``optuna`` (the ``sweep`` extra).
    num_samples : see ``mode``
    seed : seed of the random draws (reproducible sweeps)
    """

    mode: str = "grid"
    num_samples: int = 1
    seed: int = 0


@dataclass(frozen=True)
class Resources:
    """Resources per trial and of the local Ray.

    Attributes
    ----------
    cpus_per_trial : CPUs reserved for a trial (and its torch threads)
    max_concurrent_trials : 0 = as many as the CPUs allow
    num_cpus : CPUs of the local Ray started by the command (0 = the machine's); ignored on
        a cluster
    """

    cpus_per_trial: float = 1
    max_concurrent_trials: int = 0
    num_cpus: int = 0


@dataclass(frozen=True)
class StopSettings:
    """Stop criteria.

    Attributes
    ----------
    time_budget_s : wall-clock budget of the whole sweep (Tune's ``time_budget_s``); trials
        not started by then are not run and are reported as such; 0 = none
    max_failures : retries of a failing trial before it is reported as failed
    fail_fast : stop the sweep at the first failed trial (default: report it and go on)
    """

    time_budget_s: float = 0
    max_failures: int = 0
    fail_fast: bool = False


@dataclass(frozen=True)
class SelectSettings:
    """Which trial is marked best in the table.

    Attributes
    ----------
    metric, mode : a column of the results (``mean_return``, ``thm3_range``, ...) and
        ``max`` / ``min``
    require_certified : only trials whose requested certificates are all certified compete
    """

    metric: str = "mean_return"
    mode: str = "max"
    require_certified: bool = True


@dataclass(frozen=True)
class SweepConfig:
    """A whole sweep (see the module docstring)."""

    name: str = "sweep"
    storage: str = "sweeps"
    trial: TrialConfig = field(default_factory=TrialConfig)
    space: dict[str, Any] = field(default_factory=dict)
    search: SearchSettings = field(default_factory=SearchSettings)
    resources: Resources = field(default_factory=Resources)
    stop: StopSettings = field(default_factory=StopSettings)
    select: SelectSettings = field(default_factory=SelectSettings)

    @property
    def experiment_path(self) -> str:
        """``storage/name``: the Tune experiment directory."""
        return os.path.join(self.storage, self.name)


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


#: scalar annotation -> (check, conversion, what the error says it must be)
_SCALARS: dict[str, tuple[Any, Any, str]] = {
    "int": (_is_int, int, "an integer"),
    "float": (_is_number, float, "a number"),
    "str": (lambda v: isinstance(v, str), str, "a string"),
    "bool": (lambda v: isinstance(v, bool), bool, "true or false"),
    "bool | str": (lambda v: isinstance(v, (bool, str)), lambda v: v, "true, false or a score name"),
}


def _coerce_tuple(value: Any, t: str, where: str) -> tuple[Any, ...]:
    if not isinstance(value, (list, tuple)):
        raise SweepConfigError(f"{where} must be a list, got {value!r}")
    item = "float" if "float" in t else "int" if "int" in t else "str"
    out = tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if "..." not in t and len(out) != t.count(",") + 1:
        raise SweepConfigError(f"{where} must have {t.count(',') + 1} entries, got {len(out)}")
    return out


def _coerce(value: Any, typ: Any, where: str) -> Any:
    """``value`` as the annotated type ``typ`` (a string annotation of this module)."""
    t = str(typ)
    if t in _SCALARS:
        check, convert, what = _SCALARS[t]
        if not check(value):
            raise SweepConfigError(f"{where} must be {what}, got {value!r}")
        return convert(value)
    if t.startswith("dict"):
        if not isinstance(value, Mapping):
            raise SweepConfigError(f"{where} must be a mapping, got {value!r}")
        return dict(value)
    if t.startswith("tuple"):
        return _coerce_tuple(value, t, where)
    raise AssertionError(f"unhandled annotation {t}")  # pragma: no cover


def _section(f: dataclasses.Field[Any]) -> type | None:
    """The dataclass of a nested section field, else None."""
    fac = f.default_factory
    if fac is not dataclasses.MISSING and isinstance(fac, type) and dataclasses.is_dataclass(fac):
        return fac
    return None


def _build(cls: type, data: Any, where: str) -> Any:
    """Dataclass ``cls`` from a mapping; an unknown key raises naming it."""
    if data is None:
        return cls()
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise SweepConfigError(f"{where or 'the sweep file'} must be a mapping, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{where}.{key}" if where else str(key)
        if key not in known:
            raise SweepConfigError(f"unknown key {name!r} (expected one of: {', '.join(known)})")
        f = known[key]
        section = _section(f)
        if section is not None:
            kwargs[key] = _build(section, value, name)
        else:
            kwargs[key] = _coerce(value, f.type, name)
    return cls(**kwargs)


def _check_trial(t: TrialConfig) -> TrialConfig:
    """Value checks of a trial configuration (one line each)."""
    if t.algo not in ALGOS:
        raise SweepConfigError(f"trial.algo must be one of {ALGOS}, got {t.algo!r}")
    if t.observation not in ("state", "output_error"):
        raise SweepConfigError(f"trial.observation must be 'state' or 'output_error', got {t.observation!r}")
    if not t.net_arch or min(t.net_arch) < 1:
        raise SweepConfigError(f"trial.net_arch must be positive layer sizes, got {list(t.net_arch)}")
    bad = [th for th in t.certify.theorems if th not in THEOREMS]
    if bad:
        raise SweepConfigError(f"trial.certify.theorems: unknown theorem {bad[0]!r} (use {THEOREMS})")
    if t.rl.bc_warm_start and t.algo != "ppo":
        raise SweepConfigError("trial.rl.bc_warm_start needs algo 'ppo' (the cloned policy is PPO's)")
    positive = {
        "imitation.trajectories": t.imitation.trajectories,
        "imitation.steps": t.imitation.steps,
        "imitation.epochs": t.imitation.epochs,
        "evaluate.episodes": t.evaluate.episodes,
    }
    for name, v in positive.items():
        if v < 1:
            raise SweepConfigError(f"trial.{name} must be positive, got {v}")
    for name, v in {"rl.timesteps": t.rl.timesteps, "rl.n_envs": t.rl.n_envs}.items():
        if v < 0:
            raise SweepConfigError(f"trial.{name} must be >= 0 (0: the hyperparameter file's), got {v}")
    if t.torch_threads < 0:
        raise SweepConfigError(f"trial.torch_threads must be >= 0, got {t.torch_threads}")
    return t


def trial_from_dict(base: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> TrialConfig:
    """A checked :class:`TrialConfig` from a nested dict and dotted-key overrides.

    Raises
    ------
    SweepConfigError
        An unknown key or a bad value.
    """
    data = _plain(dict(base))
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise SweepConfigError(f"space key {dotted!r}: {p!r} is not a section")
        node[leaf] = _plain(value)
    return _check_trial(_build(TrialConfig, data, "trial"))


def _check_space(space: Mapping[str, Any], mode: str) -> None:
    valid = _dotted_keys(TrialConfig)
    for key, spec in space.items():
        if key not in valid:
            raise SweepConfigError(f"unknown space key {key!r} (a dotted trial key, e.g. 'imitation.epochs')")
        if isinstance(spec, list):
            if not spec:
                raise SweepConfigError(f"space key {key!r}: empty list")
            continue
        if not isinstance(spec, Mapping) or len(spec) != 1:
            raise SweepConfigError(f"space key {key!r}: a list or one of {{{', '.join(DISTRIBUTIONS)}: ...}}")
        (dist, args), = spec.items()  # fmt: skip
        if dist not in DISTRIBUTIONS:
            raise SweepConfigError(
                f"space key {key!r}: unknown distribution {dist!r} ({', '.join(DISTRIBUTIONS)})"
            )
        n = DISTRIBUTIONS[dist]
        if not isinstance(args, list) or (n is not None and len(args) != n) or not args:
            raise SweepConfigError(f"space key {key!r}: {dist} takes a list of {n or 'one or more'} values")
    if mode not in SEARCH_MODES:
        raise SweepConfigError(f"search.mode must be one of {SEARCH_MODES}, got {mode!r}")


def _dotted_keys(cls: type, prefix: str = "") -> set[str]:
    out: set[str] = set()
    for f in fields(cls):
        section = _section(f)
        if section is not None:
            out |= _dotted_keys(section, f"{prefix}{f.name}.")
        else:
            out.add(prefix + f.name)
    return out


def parse_config(data: Any, base_dir: str | os.PathLike[str] = ".") -> SweepConfig:
    """Validate a loaded YAML document into a :class:`SweepConfig`.

    ``storage`` (``~`` expanded) is resolved against ``base_dir`` (the YAML file's directory)
    unless it is absolute or a URI (``s3://...``, for a cluster).
    """
    cfg: SweepConfig = _build(SweepConfig, data, "")
    _check_trial(cfg.trial)
    _check_space(cfg.space, cfg.search.mode)
    if cfg.search.num_samples < 1:
        raise SweepConfigError(f"search.num_samples must be positive, got {cfg.search.num_samples}")
    if cfg.resources.cpus_per_trial <= 0:
        raise SweepConfigError(
            f"resources.cpus_per_trial must be positive, got {cfg.resources.cpus_per_trial}"
        )
    if cfg.select.mode not in ("max", "min"):
        raise SweepConfigError(f"select.mode must be 'max' or 'min', got {cfg.select.mode!r}")
    if not cfg.name or os.sep in cfg.name:
        raise SweepConfigError(f"name must be a plain directory name, got {cfg.name!r}")
    storage = os.path.expanduser(cfg.storage)
    if "://" not in storage and not os.path.isabs(storage):
        storage = os.path.abspath(os.path.join(os.fspath(base_dir), storage))
    return dataclasses.replace(cfg, storage=storage)


def load_config(path: str | os.PathLike[str]) -> SweepConfig:
    """Read and validate a sweep YAML file.

    Raises
    ------
    FileNotFoundError
        No such file.
    SweepConfigError
        Not YAML, an unknown key or a bad value (one line).
    """
    import yaml

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"sweep file not found: {path!r}")
    with open(path, encoding="utf-8") as fh:
        try:
            data = yaml.safe_load(fh)
        except yaml.YAMLError as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise SweepConfigError(f"{path}: not valid YAML ({first})") from exc
    return parse_config(data or {}, base_dir=os.path.dirname(os.path.abspath(path)))
