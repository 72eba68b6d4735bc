"""Exact export of Stable-Baselines3 policies to :class:`gym_nntrack.Network`.

What gets certified must be what the env applies. The exported network reproduces
``model.predict(obs, deterministic=True)`` (including SB3's post-processing) as layers of
the paper's NN form (section 2.1), so the certificate of Thm 1-3 covers the deployed map:

- **PPO / A2C** (``ActorCriticPolicy``): ``mlp_extractor.policy_net`` + ``action_net`` give the
  Gaussian mean; SB3 then clips it to the action box, which becomes a final hardtanh layer
  (:meth:`Network.with_output_clip`). With ``squash_output`` (gSDE) the mean is tanh-squashed
  and rescaled instead.
- **SAC / TD3**: the actor's ``latent_pi`` + ``mu`` (SAC) or ``mu`` (TD3), then ``tanh``
  squashing as a hidden layer and the rescaling ``low + (a + 1)(high - low)/2`` folded into
  the output layer.
- **Loading** never runs code from the file unless ``trust=True`` (``--trust-model``):
  :mod:`agents.safe_load` rebuilds standard policies from the JSON data and the weights.
- **Privileged critics** (:mod:`agents.policies`): the actor reads the first
  ``actor_obs_dim`` entries of the privileged observation (``[x, r]`` of ``[x, r, xi]``)
  through a slicing extractor without parameters, so the exported network takes exactly the
  controller input ``[x, r]``: it is the actor, ``kappa(x, r)``, and ignores ``xi``.
- **VecNormalize**: ``clip((obs - mean) / sqrt(var + eps), -c, c)`` is an affine first layer
  with a ``hardtanh(-c, c)`` activation (exact everywhere); with ``clip_obs = inf`` the
  affine map is folded into ``W0``.

The network input is the env observation; ``Hx``, ``Hr`` are set from the observation mode
(:func:`gym_nntrack.model.loop.input_maps`): ``"state_reference"`` for ``[x, r]``,
``"output_error"`` for ``r - y``.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from agents.safe_load import algorithm_of, load_model_safely, load_vecnormalize_safely, read_model_zip
from gym_nntrack.model.loop import InputMode, input_maps
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, pendulum

__all__ = [
    "export_policy",
    "export_model",
    "detect_algorithm",
    "load_model",
    "load_vecnormalize",
    "ALGORITHMS",
]

#: algorithms whose policies can be exported
ALGORITHMS = ("ppo", "a2c", "sac", "td3")


def _obs_normalizer_modules(vecnormalize: Any, n_obs: int, n_full: int | None = None) -> list[Any]:
    """``[Linear, Hardtanh]`` (float64) for VecNormalize's observation normalisation of the
    first ``n_obs`` of ``n_full`` observation entries (it is elementwise, so slicing is exact)."""
    import torch
    import torch.nn as nn

    if vecnormalize is None or not getattr(vecnormalize, "norm_obs", False):
        return []
    rms = vecnormalize.obs_rms
    mean = np.asarray(rms.mean, dtype=np.float64).reshape(-1)
    std = np.sqrt(np.asarray(rms.var, dtype=np.float64).reshape(-1) + float(vecnormalize.epsilon))
    if n_full is not None and mean.shape == (n_full,):
        mean, std = mean[:n_obs], std[:n_obs]
    if mean.shape != (n_obs,):
        raise ValueError(f"VecNormalize statistics have {mean.shape[0]} entries, the policy expects {n_obs}")
    lin = nn.Linear(n_obs, n_obs).double()
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(np.diag(1.0 / std)))
        lin.bias.copy_(torch.from_numpy(-mean / std))
    clip = float(vecnormalize.clip_obs)
    if not np.isfinite(clip):
        return [lin]
    return [lin, nn.Hardtanh(-clip, clip)]


def _rescale_module(low: np.ndarray, high: np.ndarray) -> Any:
    """``a -> low + (a + 1) (high - low) / 2`` (SB3's ``unscale_action``) as a float64 Linear."""
    import torch
    import torch.nn as nn

    n = low.shape[0]
    lin = nn.Linear(n, n).double()
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(np.diag(0.5 * (high - low))))
        lin.bias.copy_(torch.from_numpy(low + 0.5 * (high - low)))
    return lin


def _modules(seq: Any) -> list[Any]:
    import torch.nn as nn

    if isinstance(seq, nn.Sequential):
        out: list[Any] = []
        for m in seq:
            out += _modules(m)
        return out
    return [seq]


def _identity_linear(n: int) -> Any:
    """``Linear(n, n)`` with weight I and bias 0: exact in floating point (``1 * x + 0 = x``)."""
    import torch
    import torch.nn as nn

    lin = nn.Linear(n, n)
    with torch.no_grad():
        lin.weight.copy_(torch.eye(n))
        lin.bias.zero_()
    return lin


def _separate_activations(mods: list[Any]) -> list[Any]:
    """Insert an identity ``Linear`` between two consecutive activations (a network alternates
    affine maps and activations). SAC with gSDE clips its mean, ``Hardtanh(-2, 2)``, before
    the squashing ``Tanh``."""
    import torch.nn as nn

    out: list[Any] = []
    width = None
    for m in mods:
        if isinstance(m, nn.Linear):
            width = m.out_features
        elif out and not isinstance(out[-1], nn.Linear) and width is not None:
            out.append(_identity_linear(width))
        out.append(m)
    return out


def export_policy(
    policy: Any,
    mode: InputMode = "state_reference",
    plant: Plant | None = None,
    vecnormalize: Any = None,
) -> Network:
    """Export an SB3 policy's deterministic action map as a :class:`Network`.

    Parameters
    ----------
    policy : ActorCriticPolicy, SACPolicy or TD3Policy (``model.policy``), including the
        privileged-critic ones of :mod:`agents.policies` (the network then takes the actor's
        ``actor_obs_dim`` inputs)
    mode : {"state_reference", "output_error", "state"}
        Observation mode of the env the policy acts in (sets ``Hx``, ``Hr``).
    plant : Plant, optional
        Plant of the env (default: the pendulum).
    vecnormalize : VecNormalize, optional
        Observation normalisation used in training (folded in exactly).

    Returns
    -------
    Network
        ``net.forward(obs) == model.predict(obs, deterministic=True)[0]`` up to float32
        rounding, with input maps set.

    Raises
    ------
    ValueError
        For a policy type, feature extractor or action space that cannot be exported.
    """
    import torch.nn as nn
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    from agents.policies import ActorObservation

    plant = pendulum() if plant is None else plant
    action_space = policy.action_space
    if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(f"only 1-D Box action spaces can be exported, got {action_space}")
    obs_space = policy.observation_space
    if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"only 1-D Box observation spaces can be exported, got {obs_space}")
    low = np.asarray(action_space.low, dtype=np.float64)
    high = np.asarray(action_space.high, dtype=np.float64)
    n_obs = obs_space.shape[0]

    if isinstance(policy, ActorCriticPolicy):
        extractor = policy.pi_features_extractor
        body = [*_modules(policy.mlp_extractor.policy_net), policy.action_net]
        squash = bool(policy.squash_output)
    elif isinstance(policy, SACPolicy):
        extractor = policy.actor.features_extractor
        body = [*_modules(policy.actor.latent_pi), *_modules(policy.actor.mu)]
        squash = True
    elif isinstance(policy, TD3Policy):
        extractor = policy.actor.features_extractor
        body = _modules(policy.actor.mu)
        if not body or not isinstance(body[-1], nn.Tanh):
            raise ValueError("a TD3 actor must end in Tanh (squash_output=True)")
        body = body[:-1]
        squash = True
    else:
        raise ValueError(f"cannot export a {type(policy).__name__} (PPO/A2C, SAC and TD3 policies only)")
    n_full = n_obs
    if isinstance(extractor, ActorObservation):  # privileged critics: the actor reads w0 only
        n_obs = extractor.n_obs
    elif not isinstance(extractor, FlattenExtractor):
        raise ValueError(f"only FlattenExtractor features can be exported, got {type(extractor).__name__}")
    mods = _obs_normalizer_modules(vecnormalize, n_obs, n_full) + body
    if squash:
        mods += [nn.Tanh(), _rescale_module(low, high)]
    mods = _separate_activations(mods)
    Hx, Hr = input_maps(plant, mode)
    if Hx.shape[0] != n_obs:
        raise ValueError(
            f"observation mode {mode!r} gives {Hx.shape[0]} network inputs but the policy observes {n_obs}"
        )
    net = Network.from_torch(nn.Sequential(*mods), Hx, Hr)
    if not squash and np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
        net = net.with_output_clip(low, high)
    return net


def detect_algorithm(path: str | os.PathLike[str], trust: bool = False) -> str:
    """Algorithm (``"ppo"``, ``"a2c"``, ``"sac"``, ``"td3"``) of a saved SB3 model ``.zip``.

    Reads the saved policy class (SAC/TD3 policies) and, for actor-critic policies, the
    PPO-only ``clip_range`` entry. Without ``trust`` only the readable JSON is used (nothing
    is unpickled, :mod:`agents.safe_load`); with ``trust`` SB3 unpickles the class.

    Raises
    ------
    FileNotFoundError, ValueError
        When the file is not an SB3 model of a supported algorithm
        (:class:`agents.safe_load.UntrustedModelError` when it needs ``trust``).
    """
    path = os.fspath(path)
    data, zf = read_model_zip(path)
    zf.close()
    if not trust:
        return algorithm_of(data, repr(path))
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.save_util import load_from_zip_file
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    data, _, _ = load_from_zip_file(path, load_data=True, print_system_info=False)
    cls = (data or {}).get("policy_class")
    if not isinstance(cls, type):
        raise ValueError(f"{path!r}: no policy class stored (not an SB3 model?)")
    if issubclass(cls, SACPolicy):
        return "sac"
    if issubclass(cls, TD3Policy):
        return "td3"
    if issubclass(cls, ActorCriticPolicy):
        return "ppo" if "clip_range" in data else "a2c"
    raise ValueError(f"{path!r}: unsupported policy class {cls.__name__}")


def load_model(path: str | os.PathLike[str], trust: bool = False) -> Any:
    """Load a saved SB3 model.

    Without ``trust`` (the default) nothing from the file is executed: the policy is rebuilt
    from the JSON data and ``policy.pth`` (``torch.load(weights_only=True)``) as a
    :class:`agents.safe_load.LoadedModel` (``.policy``, ``.predict``, ``.observation_space``).
    With ``trust=True`` (``--trust-model``) SB3's loader runs, which unpickles -- and so
    executes -- the objects stored in the file; needed for custom policies only.

    Raises
    ------
    agents.safe_load.UntrustedModelError
        Without ``trust``, for a model that cannot be rebuilt without running its code.
    """
    if not trust:
        return load_model_safely(path)
    import stable_baselines3 as sb3

    algo = detect_algorithm(path, trust=True)
    return getattr(sb3, algo.upper()).load(os.fspath(path), device="cpu")


def export_model(
    path: str | os.PathLike[str],
    mode: InputMode = "state_reference",
    plant: Plant | None = None,
    vecnormalize: str | os.PathLike[str] | None = None,
    trust: bool = False,
) -> Network:
    """Export a saved SB3 model ``.zip`` (and optional saved VecNormalize) to a Network.

    ``trust`` as in :func:`load_model` and :func:`load_vecnormalize`.
    """
    model = load_model(path, trust=trust)
    vn = None if vecnormalize is None else load_vecnormalize(vecnormalize, trust=trust)
    return export_policy(model.policy, mode=mode, plant=plant, vecnormalize=vn)


def load_vecnormalize(path: str | os.PathLike[str], trust: bool = False) -> Any:
    """Read a file written by ``VecNormalize.save`` (a pickle of the wrapper without its env).

    Without ``trust`` a restricted unpickler reads the statistics only (numpy arrays and
    record stand-ins, :func:`agents.safe_load.load_vecnormalize_safely`); any other pickled
    global is refused. With ``trust=True`` the file is unpickled normally (runs code: only
    for files you trust).

    Raises
    ------
    FileNotFoundError, ValueError
        Missing file; a file that is not a saved VecNormalize
        (:class:`agents.safe_load.UntrustedModelError` when it needs ``trust``).
    """
    if not trust:
        return load_vecnormalize_safely(path)
    import pickle

    vpath = os.fspath(path)
    if not os.path.exists(vpath):
        raise FileNotFoundError(f"VecNormalize file not found: {vpath!r}")
    with open(vpath, "rb") as fh:
        try:
            vn = pickle.load(fh)
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
            raise ValueError(f"cannot read VecNormalize file {vpath!r}: {exc}") from exc
    if not hasattr(vn, "obs_rms"):
        raise ValueError(f"{vpath!r} is not a saved VecNormalize")
    return vn
