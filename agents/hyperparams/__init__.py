"""Tuned default hyperparameters per algorithm, as data files in the rl-baselines3-zoo format.

``ppo.yml``, ``sac.yml`` and ``td3.yml`` beside this module map an env id to the keyword
arguments of the SB3 algorithm plus the zoo's special keys: ``n_timesteps``, ``n_envs``,
``policy``, ``policy_kwargs`` (a YAML mapping here, never a Python string to ``eval``; an
``activation_fn`` is a name: ``tanh``, ``relu``, ...), ``learning_rate: lin_X`` (a linear
schedule from ``X`` to 0), and for TD3 ``noise_type: normal`` with ``noise_std``. SAC and
TD3 take ``privileged_critic: true`` (this project's key, in the role of the zoo's
``env_wrapper`` but naming no code): the env is wrapped in
:class:`gym_nntrack.envs.privileged.PrivilegedObservation` and the policy is
:mod:`agents.policies`' asymmetric one (critics see ``xi``, the actor ``kappa(x, r)``). Every
file says where its values come from. ``load`` reads a file and validates every key against
the algorithm's signature; ``apply_overrides`` merges ``key=value`` overrides (values
parsed as YAML; a string that is a float literal, such as YAML 1.1's ``3e-4``, is a float).
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import Any

__all__ = ["load", "apply_overrides", "parse_assignments", "build_kwargs", "SPECIAL_KEYS", "ACTIVATIONS"]

#: keys that are not keyword arguments of the algorithm (rl-baselines3-zoo's names)
SPECIAL_KEYS = ("n_timesteps", "n_envs", "policy", "noise_type", "noise_std", "privileged_critic")
#: activation names allowed in ``policy_kwargs.activation_fn``
ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu", "sigmoid")
_ALGOS = ("ppo", "sac", "td3")


def _algo_class(algo: str) -> type:
    import stable_baselines3 as sb3

    if algo not in _ALGOS:
        raise ValueError(f"algo must be one of {list(_ALGOS)}, got {algo!r}")
    return getattr(sb3, algo.upper())


def _read_yaml(path: str | os.PathLike[str] | None, algo: str) -> tuple[dict[str, Any], str]:
    import yaml

    if path is None:
        text = resources.files(__name__).joinpath(f"{algo}.yml").read_text()
        name = f"agents/hyperparams/{algo}.yml"
    else:
        name = os.fspath(path)
        try:
            with open(name, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as exc:
            raise ValueError(f"cannot read hyperparameter file {name!r}: {exc.strerror}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"hyperparameter file {name!r} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"hyperparameter file {name!r} must map env ids to settings")
    return data, name


def load(algo: str, env_id: str, path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The hyperparameters of ``algo`` on ``env_id`` (shipped file, or ``path``), validated.

    Raises
    ------
    ValueError
        For an unreadable file, an env id the file does not list, or an unknown key (named).
    """
    data, name = _read_yaml(path, algo)
    if env_id not in data:
        raise ValueError(f"{name} has no hyperparameters for {env_id!r} (it lists {sorted(data)})")
    hp = _number(data[env_id])
    if not isinstance(hp, dict):
        raise ValueError(f"{name}: the entry of {env_id!r} must be a mapping")
    validate(algo, hp)
    return dict(hp)


def validate(algo: str, hp: Mapping[str, Any]) -> None:
    """Check every key of ``hp`` against the algorithm's and its policy's signatures.

    Raises
    ------
    ValueError
        Naming the first unknown key.
    """
    cls = _algo_class(algo)
    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "env", "policy", "verbose"}
    for key in hp:
        if key not in allowed and key not in SPECIAL_KEYS:
            raise ValueError(f"unknown hyperparameter {key!r} for {algo.upper()}")
    if "noise_type" in hp and (algo != "td3" or hp["noise_type"] != "normal"):
        raise ValueError(f"noise_type must be 'normal' (TD3 only), got {hp['noise_type']!r} for {algo}")
    if "privileged_critic" in hp:
        if not isinstance(hp["privileged_critic"], bool):
            raise ValueError(f"privileged_critic must be true or false, got {hp['privileged_critic']!r}")
        if hp["privileged_critic"] and algo not in ("sac", "td3"):
            raise ValueError(f"privileged_critic needs SAC or TD3, got {algo}")
    pk = hp.get("policy_kwargs", {}) or {}
    if not isinstance(pk, dict):
        raise ValueError("policy_kwargs must be a mapping")
    policy_cls = cls.policy_aliases["MlpPolicy"]
    p_allowed = set(inspect.signature(policy_cls.__init__).parameters) - {"self"}
    for key in pk:
        if key not in p_allowed:
            raise ValueError(f"unknown policy_kwargs key {key!r} for {algo.upper()}")
    act = pk.get("activation_fn")
    if act is not None and act not in ACTIVATIONS:
        raise ValueError(f"policy_kwargs.activation_fn must be one of {list(ACTIVATIONS)}, got {act!r}")


def _number(value: Any) -> Any:
    """YAML 1.1 reads ``3e-4`` as a string; a string that is a float literal becomes the float."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    if isinstance(value, dict):
        return {k: _number(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_number(v) for v in value]
    return value


def parse_assignments(items: Sequence[str] | None, what: str) -> dict[str, Any]:
    """``["a=1", "b=[64, 64]"]`` -> ``{"a": 1, "b": [64, 64]}`` (values parsed as YAML).

    A dotted key sets a nested entry (``policy_kwargs.log_std_init=-1``).

    Raises
    ------
    ValueError
        For an item without ``=`` or a value that is not valid YAML (the item is named).
    """
    import yaml

    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{what} {item!r} must be KEY=VALUE")
        try:
            value = _number(yaml.safe_load(raw))
        except yaml.YAMLError as exc:
            raise ValueError(f"{what} {item!r}: the value is not valid YAML") from exc
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"{what} {item!r} conflicts with another assignment")
        node[leaf] = value
    return out


def apply_overrides(hp: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``hp`` with ``overrides`` merged in (nested mappings such as ``policy_kwargs`` merged)."""
    out = dict(hp)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = apply_overrides(out[key], value)
        else:
            out[key] = value
    return out


def _schedule(value: Any) -> Any:
    """rl-zoo's ``lin_X``: a linear schedule from ``X`` (start of training) to 0."""
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[4:])
        return lambda progress_remaining: progress_remaining * start
    return value


def build_kwargs(algo: str, hp: Mapping[str, Any], n_actions: int) -> dict[str, Any]:
    """The SB3 constructor keyword arguments of validated hyperparameters ``hp``.

    Drops the special keys, turns ``activation_fn`` names into torch modules, ``lin_X`` into
    schedules, and TD3's ``noise_type``/``noise_std`` into a ``NormalActionNoise``.
    """
    import numpy as np
    import torch.nn as nn

    validate(algo, hp)
    kwargs = {k: _schedule(v) for k, v in hp.items() if k not in SPECIAL_KEYS}
    pk = dict(kwargs.get("policy_kwargs") or {})
    if "activation_fn" in pk:
        acts = {
            "tanh": nn.Tanh,
            "relu": nn.ReLU,
            "elu": nn.ELU,
            "leaky_relu": nn.LeakyReLU,
            "sigmoid": nn.Sigmoid,
        }
        pk["activation_fn"] = acts[pk["activation_fn"]]
    if pk:
        kwargs["policy_kwargs"] = pk
    if hp.get("noise_type") == "normal":
        from stable_baselines3.common.noise import NormalActionNoise

        std = float(hp.get("noise_std", 0.1))
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_actions), std * np.ones(n_actions))
    return kwargs
