"""Loading SB3 models and VecNormalize statistics without running code from the file.

A Stable-Baselines3 ``.zip`` stores its objects (policy class, spaces, schedules) as
cloudpickle inside the ``data`` JSON, and ``VecNormalize.save`` writes a pickle: loading
either the usual way executes whatever the file's author put there (issue 16, item 3).
By default this module never unpickles:

- **Models** (:func:`load_model_safely`): ``data`` is read as plain JSON and only its readable
  entries are used (the policy module, ``use_sde``, ``clip_range``, the string forms of the
  spaces and of ``activation_fn``); the policy's weights are read from ``policy.pth`` with
  ``torch.load(weights_only=True)``; the architecture is rebuilt from the state dict's
  shapes (``net_arch``, ``n_critics``) as a standard SB3 policy (``ActorCriticPolicy``,
  ``SACPolicy``, ``TD3Policy``) and the weights are loaded with ``strict=True``, so every
  parameter must fit. The privileged-critic policies of :mod:`agents.policies` (this
  project's, not the file's, code) are rebuilt the same way, their ``actor_obs_dim`` read as
  a plain integer from the JSON.
- **VecNormalize** (:func:`load_vecnormalize_safely`): a restricted unpickler that resolves
  only numpy arrays/dtypes and record stand-ins for ``VecNormalize``, ``RunningMeanStd`` and
  gymnasium ``Box``; any other global (``os.system``, ``builtins.exec``, ...) is refused
  before it is called.

Anything else -- a custom policy class or features extractor, an unknown activation, extra
policy keywords, another pickled global -- is refused with :class:`UntrustedModelError`
("... pass --trust-model"). Only with ``trust=True`` (``--trust-model`` on the command line)
do :mod:`agents.export` and :mod:`agents.cli` fall back to SB3's own loader / ``pickle``.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "UntrustedModelError",
    "LoadedModel",
    "read_model_zip",
    "algorithm_of",
    "load_model_safely",
    "load_vecnormalize_safely",
    "MAX_DATA_BYTES",
]

#: largest ``data`` JSON (and VecNormalize file) read (bytes); real ones are a few kB
MAX_DATA_BYTES = 16 * 2**20
#: largest ``policy.pth`` read (bytes)
MAX_WEIGHTS_BYTES = 512 * 2**20

_TRUST_HINT = "loading it would run code from the file; pass --trust-model (trust=True) only if you trust it"

_POLICY_MODULES = {
    "stable_baselines3.common.policies": ("ActorCriticPolicy", ("ppo", "a2c")),
    "stable_baselines3.sac.policies": ("SACPolicy", ("sac",)),
    "stable_baselines3.td3.policies": ("TD3Policy", ("td3",)),
}

#: this project's privileged-critic policies (``agents.policies``) and their algorithms
_PRIVILEGED_MODULE = "agents.policies"
_PRIVILEGED_CLASSES = {"PrivilegedSACPolicy": "sac", "PrivilegedTD3Policy": "td3"}

_ACTIVATIONS = ("Tanh", "ReLU", "Sigmoid", "LeakyReLU", "ReLU6", "Hardtanh", "ELU", "SiLU", "GELU")

#: policy keywords whose JSON values are used; the optimiser ones are irrelevant for inference
_KWARGS_USED = {
    "net_arch",
    "activation_fn",
    "log_std_init",
    "ortho_init",
    "squash_output",
    "full_std",
    "use_expln",
    "clip_mean",
    "n_critics",
    "share_features_extractor",
    "normalize_images",
    "use_sde",
    "actor_obs_dim",
}
_KWARGS_IGNORED = {"optimizer_class", "optimizer_kwargs"}


class UntrustedModelError(ValueError):
    """The file can only be loaded by running code from it (needs ``--trust-model``)."""


@dataclass
class LoadedModel:
    """A policy rebuilt from a model ``.zip`` without unpickling (``predict`` like the SB3 model).

    Attributes
    ----------
    algorithm : {"ppo", "a2c", "sac", "td3"}
    policy : ActorCriticPolicy, SACPolicy or TD3Policy
        With the file's weights (``strict`` state-dict load).
    """

    algorithm: str
    policy: Any

    @property
    def observation_space(self) -> Any:
        """The policy's observation space (rebuilt from the file's JSON); for a privileged-critic
        policy the actor's (``[x, r]``: what the exported controller observes)."""
        return getattr(self.policy, "actor_observation_space", self.policy.observation_space)

    @property
    def action_space(self) -> Any:
        """The policy's action space (rebuilt from the file's JSON)."""
        return self.policy.action_space

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[Any, Any]:
        """``policy.predict`` (the same as ``model.predict`` of the SB3 model)."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def __repr__(self) -> str:
        return f"LoadedModel({self.algorithm.upper()}, {type(self.policy).__name__})"


# ------------------------------------------------------------------ the zip
def read_model_zip(path: str | os.PathLike[str]) -> tuple[dict[str, Any], zipfile.ZipFile]:
    """The ``data`` JSON of an SB3 model ``.zip`` (plain JSON, nothing unpickled) and the archive.

    Raises
    ------
    FileNotFoundError, ValueError
        Missing file; not a zip, no ``data``/``policy.pth``, ``data`` not a JSON object.
    """
    p = os.fspath(path)
    if not os.path.exists(p):
        raise FileNotFoundError(f"model file not found: {p!r}")
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{p!r} is not an SB3 model (.zip)")
    try:
        zf = zipfile.ZipFile(p)
        names = set(zf.namelist())
        if "data" not in names or "policy.pth" not in names:
            raise ValueError(f"{p!r} is not an SB3 model (no 'data' or 'policy.pth' in the archive)")
        if zf.getinfo("data").file_size > MAX_DATA_BYTES:
            raise ValueError(f"{p!r}: 'data' is larger than {MAX_DATA_BYTES:,} bytes")
        data = json.loads(zf.read("data").decode("utf-8"))
    except (zipfile.BadZipFile, OSError, UnicodeDecodeError, RecursionError, EOFError) as exc:
        raise ValueError(f"{p!r} is not a readable SB3 model: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p!r} is not an SB3 model ('data' is not JSON: {exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{p!r} is not an SB3 model ('data' is not a JSON object)")
    return data, zf


def algorithm_of(data: dict[str, Any], where: str) -> str:
    """Algorithm from the readable ``policy_class`` entry (module and class name, as strings)."""
    pc = data.get("policy_class")
    if not isinstance(pc, dict):
        raise ValueError(f"{where}: no policy class stored (not an SB3 model?)")
    module = pc.get("__module__")
    init = str(pc.get("__init__", ""))
    if module == _PRIVILEGED_MODULE:
        match = re.match(r"<function (\w+)\.__init__ at ", init)
        if not match or match.group(1) not in _PRIVILEGED_CLASSES:
            raise UntrustedModelError(
                f"{where}: policy class from {module!r} is not one of {sorted(_PRIVILEGED_CLASSES)}; "
                + _TRUST_HINT
            )
        return _PRIVILEGED_CLASSES[match.group(1)]
    if module not in _POLICY_MODULES:
        raise UntrustedModelError(
            f"{where}: policy class from module {module!r} is not a standard SB3 policy; " + _TRUST_HINT
        )
    cls_name, algos = _POLICY_MODULES[module]
    if not re.match(rf"<function {cls_name}\.__init__ at ", init):
        raise UntrustedModelError(
            f"{where}: policy class is not SB3's {cls_name} (a subclass?); " + _TRUST_HINT
        )
    if algos == ("ppo", "a2c"):
        return "ppo" if "clip_range" in data else "a2c"
    return algos[0]


def _state_dict(zf: zipfile.ZipFile, where: str) -> dict[str, Any]:
    import torch

    if zf.getinfo("policy.pth").file_size > MAX_WEIGHTS_BYTES:
        raise ValueError(f"{where}: policy.pth is larger than {MAX_WEIGHTS_BYTES:,} bytes")
    try:
        state = torch.load(io.BytesIO(zf.read("policy.pth")), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - weights_only refuses every non-tensor object
        raise UntrustedModelError(
            f"{where}: policy.pth is not a plain state dict ({exc}); " + _TRUST_HINT
        ) from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{where}: policy.pth does not hold a state dict of tensors")
    for key, val in state.items():
        if val.is_complex() or not (val.is_floating_point() or key.endswith("num_batches_tracked")):
            raise ValueError(
                f"{where}: policy.pth tensor {key!r} has dtype {val.dtype}, expected real floats"
            )
    return state


# ---------------------------------------------------------------- the spaces
def _parse_array(text: Any, name: str, where: str) -> np.ndarray:
    if not isinstance(text, str) or "..." in text:
        raise ValueError(f"{where}: cannot read {name} from the model file")
    body = text.strip().replace("[", " ").replace("]", " ")
    try:
        return np.array([float(tok) for tok in body.split()], dtype=np.float64)
    except ValueError as exc:
        raise ValueError(f"{where}: cannot read {name} from the model file ({exc})") from exc


def _box(entry: Any, name: str, where: str) -> Any:
    from gymnasium import spaces

    if not isinstance(entry, dict) or entry.get(":type:") != "<class 'gymnasium.spaces.box.Box'>":
        raise UntrustedModelError(f"{where}: {name} is not a gymnasium Box; " + _TRUST_HINT)
    shape = entry.get("_shape")
    dtype = entry.get("dtype")
    if not (isinstance(shape, list) and all(isinstance(s, int) and s > 0 for s in shape)) or dtype not in (
        "float32",
        "float64",
    ):
        raise ValueError(f"{where}: {name} has an unreadable shape or dtype ({shape!r}, {dtype!r})")
    n = int(np.prod(shape))
    low = _parse_array(entry.get("low"), f"{name}.low", where)
    high = _parse_array(entry.get("high"), f"{name}.high", where)
    if low.size == 1 and n > 1:
        low, high = np.full(n, low[0]), np.full(n, high[0])
    if (
        low.size != n
        or high.size != n
        or np.any(np.isnan(low))
        or np.any(np.isnan(high))
        or np.any(low > high)
    ):
        raise ValueError(f"{where}: {name} bounds do not fit its shape {shape}")
    dt = np.dtype(dtype)
    return spaces.Box(
        low.reshape(shape).astype(dt), high.reshape(shape).astype(dt), shape=tuple(shape), dtype=dt
    )


# ------------------------------------------------------------ the policy
def _policy_kwargs(data: dict[str, Any], where: str) -> dict[str, Any]:
    import torch.nn as nn

    raw = data.get("policy_kwargs") or {}
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: policy_kwargs is not readable")
    out: dict[str, Any] = {}
    for key, val in raw.items():
        if key in (":type:", ":serialized:") or key in _KWARGS_IGNORED:
            continue
        if key not in _KWARGS_USED:
            raise UntrustedModelError(
                f"{where}: policy keyword {key!r} is not supported safely; " + _TRUST_HINT
            )
        if key == "activation_fn":
            match = re.fullmatch(r"<class 'torch\.nn\.modules\.activation\.(\w+)'>", str(val))
            if not match or match.group(1) not in _ACTIVATIONS:
                raise UntrustedModelError(
                    f"{where}: activation {val!r} is not a standard one; " + _TRUST_HINT
                )
            out[key] = getattr(nn, match.group(1))
        elif key == "net_arch":
            continue  # rebuilt from the weights' shapes
        elif isinstance(val, bool | int | float):
            out[key] = val
        else:
            raise UntrustedModelError(
                f"{where}: policy keyword {key!r} = {val!r:.60} is not plain data; " + _TRUST_HINT
            )
    return out


def _linear_sizes(state: dict[str, Any], prefix: str, where: str) -> list[int]:
    """Output sizes of the ``Linear`` layers ``prefix{0,2,4,...}.weight`` of a Sequential."""
    idx = sorted(
        int(k[len(prefix) :].split(".")[0])
        for k in state
        if re.fullmatch(re.escape(prefix) + r"\d+\.weight", k)
    )
    if idx != list(range(0, 2 * len(idx), 2)):
        raise UntrustedModelError(f"{where}: layers {prefix}* are not a standard MLP; " + _TRUST_HINT)
    return [int(state[f"{prefix}{i}.weight"].shape[0]) for i in idx]


def _n_critics(state: dict[str, Any]) -> int:
    return len({k.split(".")[1] for k in state if re.match(r"critic\.qf\d+\.", k)})


def _build_policy(
    algo: str, obs: Any, act: Any, state: dict[str, Any], data: dict[str, Any], where: str
) -> Any:
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    from agents.policies import PRIVILEGED_POLICIES

    kwargs = _policy_kwargs(data, where)
    privileged = _is_privileged(data)
    if privileged != ("actor_obs_dim" in kwargs):
        raise UntrustedModelError(f"{where}: actor_obs_dim does not match the policy class; " + _TRUST_HINT)
    use_sde = kwargs.pop("use_sde", data.get("use_sde", False))
    if not isinstance(use_sde, bool):
        raise ValueError(f"{where}: use_sde is not a boolean")

    def schedule(_: float) -> float:
        return 0.0

    if algo in ("ppo", "a2c"):
        arch = {
            "pi": _linear_sizes(state, "mlp_extractor.policy_net.", where),
            "vf": _linear_sizes(state, "mlp_extractor.value_net.", where),
        }
        kwargs.pop("n_critics", None)
        kwargs.pop("clip_mean", None)
        kwargs["ortho_init"] = False  # the weights are overwritten anyway
        return ActorCriticPolicy(obs, act, schedule, net_arch=arch, use_sde=use_sde, **kwargs)
    qf = _linear_sizes(state, "critic.qf0.", where)[:-1]
    kwargs.setdefault("n_critics", _n_critics(state))
    for key in ("ortho_init", "squash_output", "full_std"):
        kwargs.pop(key, None)
    if algo == "sac":
        arch = {"pi": _linear_sizes(state, "actor.latent_pi.", where), "qf": qf}
        sac_cls = PRIVILEGED_POLICIES["sac"] if privileged else SACPolicy
        return sac_cls(obs, act, schedule, net_arch=arch, use_sde=use_sde, **kwargs)
    for key in ("log_std_init", "use_expln", "clip_mean"):
        kwargs.pop(key, None)
    arch = {"pi": _linear_sizes(state, "actor.mu.", where)[:-1], "qf": qf}
    td3_cls = PRIVILEGED_POLICIES["td3"] if privileged else TD3Policy
    return td3_cls(obs, act, schedule, net_arch=arch, **kwargs)


def _is_privileged(data: dict[str, Any]) -> bool:
    """Whether the stored policy class is one of :mod:`agents.policies` (checked by
    :func:`algorithm_of` before)."""
    pc = data.get("policy_class")
    return isinstance(pc, dict) and pc.get("__module__") == _PRIVILEGED_MODULE


def load_model_safely(path: str | os.PathLike[str]) -> LoadedModel:
    """Rebuild the policy of an SB3 model ``.zip`` without executing anything from it.

    Raises
    ------
    FileNotFoundError, ValueError
        Missing or malformed file, weights that do not fit the rebuilt architecture.
    UntrustedModelError
        The model needs code from the file (custom classes, pickled non-data): ``--trust-model``.
    """
    where = repr(os.fspath(path))
    data, zf = read_model_zip(path)
    with zf:
        algo = algorithm_of(data, where)
        state = _state_dict(zf, where)
    obs = _box(data.get("observation_space"), "observation_space", where)
    act = _box(data.get("action_space"), "action_space", where)
    if len(obs.shape) != 1 or len(act.shape) != 1:
        raise ValueError(f"{where}: only 1-D Box observation and action spaces are supported")
    try:
        policy = _build_policy(algo, obs, act, state, data, where)
        policy.load_state_dict(state, strict=True)
    except UntrustedModelError:
        raise
    except (RuntimeError, ValueError, TypeError, KeyError, IndexError) as exc:
        msg = " ".join(str(exc).split())
        raise UntrustedModelError(
            f"{where}: the weights do not fit a standard {algo.upper()} policy ({msg:.300}); " + _TRUST_HINT
        ) from exc
    policy.set_training_mode(False)
    return LoadedModel(algo, policy)


# -------------------------------------------------------------- VecNormalize
class _Record:
    """Stand-in for a pickled object: keeps its state as attributes, runs none of its code."""

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update({str(k): v for k, v in state.items()})


def _ignored(*_: Any, **__: Any) -> None:
    return None


def _allowed_globals() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {
        ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"): _Record,
        ("stable_baselines3.common.running_mean_std", "RunningMeanStd"): _Record,
        ("gymnasium.spaces.box", "Box"): _Record,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("numpy.random._pickle", "__generator_ctor"): _ignored,
        ("numpy.random._pickle", "__bit_generator_ctor"): _ignored,
        ("numpy.random._pickle", "__randomstate_ctor"): _ignored,
    }
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray  # type: ignore[no-redef]

    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = multiarray._reconstruct
        allowed[(mod, "scalar")] = multiarray.scalar
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, fh: Any, where: str) -> None:
        super().__init__(fh)
        self._where = where
        self._allowed = _allowed_globals()

    def find_class(self, module: str, name: str) -> Any:
        obj = self._allowed.get((module, name))
        if obj is None:
            raise UntrustedModelError(
                f"VecNormalize file {self._where}: refers to {module}.{name}, which is not plain "
                "statistics; " + _TRUST_HINT
            )
        return obj


def _finite_vector(x: Any, name: str, where: str) -> np.ndarray:
    if not isinstance(x, np.ndarray) or x.dtype.kind != "f" or not np.all(np.isfinite(x)):
        raise ValueError(f"VecNormalize file {where}: {name} is not a finite real array")
    return np.asarray(x, dtype=np.float64)


def load_vecnormalize_safely(path: str | os.PathLike[str]) -> Any:
    """Read the statistics of a ``VecNormalize.save`` file with the restricted unpickler.

    Returns a record with ``obs_rms.mean``, ``obs_rms.var``, ``norm_obs``, ``clip_obs`` and
    ``epsilon`` (what :func:`agents.export.export_policy` folds into the network).

    Raises
    ------
    FileNotFoundError, ValueError
        Missing or malformed file.
    UntrustedModelError
        The pickle refers to anything but the statistics' classes and numpy arrays.
    """
    p = os.fspath(path)
    where = repr(p)
    if not os.path.exists(p):
        raise FileNotFoundError(f"VecNormalize file not found: {p!r}")
    if os.path.getsize(p) > MAX_DATA_BYTES:
        raise ValueError(f"VecNormalize file {where} is larger than {MAX_DATA_BYTES:,} bytes")
    with open(p, "rb") as fh:
        try:
            vn = _RestrictedUnpickler(fh, where).load()
        except UntrustedModelError:
            raise
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
            raise ValueError(f"cannot read VecNormalize file {where}: {exc}") from exc
    rms = getattr(vn, "obs_rms", None)
    if not isinstance(vn, _Record) or not isinstance(rms, _Record):
        raise ValueError(f"{where} is not a saved VecNormalize")
    mean = _finite_vector(getattr(rms, "mean", None), "obs_rms.mean", where)
    var = _finite_vector(getattr(rms, "var", None), "obs_rms.var", where)
    if mean.shape != var.shape or np.any(var < 0):
        raise ValueError(f"VecNormalize file {where}: obs_rms mean/var do not fit")
    for name in ("clip_obs", "epsilon"):
        val = getattr(vn, name, None)
        if isinstance(val, bool) or not isinstance(val, int | float) or np.isnan(val):
            raise ValueError(f"VecNormalize file {where}: {name} is not a number")
    if not isinstance(getattr(vn, "norm_obs", None), bool):
        raise ValueError(f"VecNormalize file {where}: norm_obs is not a boolean")
    return vn
