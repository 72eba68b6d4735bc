"""A certifiable initialisation from the plant model: certified RL from scratch (issue 11).

The certified updates (:mod:`agents.certified.updates`) keep a policy certified only once it is:
their line search needs a certified point. SB3's random initialisation is not one (its action
layer has gain 0.01, so ``kappa ~ 0`` and the loop is the integrator alone, ``u = xi``, which
does not stabilise the inverted pendulum), and no expert data or pre-trained network is to be
used. What is used is the **plant model**, which certification needs anyway:

1. the linear law ``kappa(x, r) = -K (x - M r)``, with ``K`` the LQR gain of ``(A, B, Q, R)``
   (``control.dare``, the MPC's default weights ``Q = diag(10, 1)``, ``R = 0.1``) and ``x* = M r``
   the offset-free steady state (paper eq. steady_state). It vanishes on the steady states,
   ``kappa(x*(r), r) = 0``, so the integrator holds the steady input (``xi* = u*(r)``) and the
   network's steady-state pre-activations ``v*(r)`` do not move with ``r``: the sound sectors of
   Thm 3 are the same over the whole reference set (what BC's ``reference_l2`` penalty only
   approximates);
2. a tanh network carrying it along one path: neuron 0 of the first layer gets ``s g / |g|``
   (``g = [-K, K M]``, the law on ``w0 = [x; r]``), neuron 0 of each further layer passes it on
   with weight 1, and the output gain is ``|g| / s``; the other neurons keep SB3's random input
   weights scaled by ``eps`` and have zero output weights (so they can learn, but start without
   effect). The scale ``s`` puts the first-layer box ``|v - v*| <= d`` at the action clip:
   ``s = margin |g| tanh(d)`` makes ``|kappa| <= 1 / margin`` inside the box, so the clip layer's
   sector is 1 there and only the tanh sectors (``[tanh(d)/d, 1]`` at most) remain, a small
   gain uncertainty that the LQR loop tolerates.

:func:`model_based_init` writes these weights into the actor and certifies the result with the
caller's settings (:func:`agents.certified.updates.certify_network`); a failure is reported,
never hidden. Measured (benchmarks/results_certified.md): with [16, 16] tanh, ``d = 0.345``,
the loop is Thm 3 certified (trace objective) and returns 498.2 on the v1 task (50 episodes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.certified.updates import CertifyConfig, certify_network
from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.model.loop import TrackingLoop
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, pendulum

__all__ = ["InitConfig", "linear_law", "model_based_init", "InitError"]

FloatArray = NDArray[np.float64]


class InitError(RuntimeError):
    """The model-based initialisation did not certify (or does not apply to this policy)."""


@dataclass(frozen=True)
class InitConfig:
    """Settings of the model-based initialisation.

    Attributes
    ----------
    q : tuple of float
        Diagonal of the LQR state weight (default the MPC's ``diag(10, 1)``).
    r : float
        LQR input weight (default the MPC's 0.1).
    margins : tuple of float
        Scale margins tried in order (``s = margin |g| tanh(d)``); the first that certifies is
        kept.
    eps : float
        Scale of the off-path neurons' (random, SB3-initialised) input weights.
    """

    q: tuple[float, ...] = (10.0, 1.0)
    r: float = 0.1
    margins: tuple[float, ...] = (1.1, 1.5, 2.0)
    eps: float = 0.1

    def __post_init__(self) -> None:
        if not self.margins or any(not (np.isfinite(m) and m >= 1) for m in self.margins):
            raise ValueError(f"margins must be finite and >= 1, got {self.margins}")
        if not (np.isfinite(self.r) and self.r > 0) or any(not (np.isfinite(v) and v >= 0) for v in self.q):
            raise ValueError("the LQR weights must be finite, q >= 0 and r > 0")
        if not (np.isfinite(self.eps) and self.eps >= 0):
            raise ValueError(f"eps must be >= 0, got {self.eps}")


def linear_law(plant: Plant, cfg: InitConfig | None = None) -> FloatArray:
    """The row ``g`` of ``kappa(x, r) = g [x; r] = -K (x - M r)`` (module docstring, item 1).

    Raises
    ------
    ValueError
        For a plant with more than one input (the path construction carries one action).
    """
    import control

    cfg = cfg or InitConfig()
    if plant.n_u != 1:
        raise ValueError(f"the model-based initialisation needs a single input, the plant has {plant.n_u}")
    if len(cfg.q) != plant.n_x:
        raise ValueError(f"InitConfig.q needs {plant.n_x} entries, got {len(cfg.q)}")
    _, _, K = control.dare(plant.A, plant.B, np.diag(cfg.q), np.array([[cfg.r]]))
    K = np.asarray(K, dtype=np.float64)
    M = TrackingLoop(plant).M
    return np.hstack([-K, K @ M])[0]


def _write_path(linears: list[Any], g: FloatArray, s: float, eps: float, base: list[Any]) -> None:
    """Write the one-path network of the module docstring into the actor's layers."""
    import torch

    gn = float(np.linalg.norm(g))
    with torch.no_grad():
        for i, (lin, w) in enumerate(zip(linears, base, strict=True)):
            lin.bias.zero_()
            if i == len(linears) - 1:
                lin.weight.zero_()
                lin.weight[0, 0] = gn / s
                continue
            lin.weight.copy_(eps * w)
            lin.weight[0, :] = 0.0
            if i == 0:
                lin.weight[0, :] = torch.as_tensor(s * g / gn, dtype=lin.weight.dtype)
            else:
                lin.weight[0, 0] = 1.0


def model_based_init(
    policy: Any,
    cfg: CertifyConfig,
    plant: Plant | None = None,
    init: InitConfig | None = None,
    vecnormalize: Any = None,
) -> tuple[Network, Certificate]:
    """Initialise ``policy``'s actor with the model's LQR law and certify it (module docstring).

    Parameters
    ----------
    policy : SB3 policy (PPO/A2C, SAC or TD3) of the state observation ``[x, r]``
    cfg : CertifyConfig
        The certificate asked for (its ``mode`` must be ``"state_reference"``).
    plant : Plant, optional (default the pendulum)
    init : InitConfig, optional
    vecnormalize : must be None (observation normalisation would rescale the law)

    Returns
    -------
    (Network, Certificate)
        The exported network and its certificate (certified).

    Raises
    ------
    InitError
        When the policy does not fit (other observation, no tanh actor, several actions) or no
        scale margin certifies; the policy's parameters are then restored.
    """
    from agents.certified.loss import actor_linears
    from agents.export import export_policy

    plant = plant or pendulum()
    init = init or InitConfig()
    if cfg.mode != "state_reference" or vecnormalize is not None:
        raise InitError(
            "the model-based initialisation needs the state observation [x, r] without VecNormalize"
        )
    linears = actor_linears(policy)
    n_in = plant.n_x + plant.n_r
    if linears[0].in_features != n_in or linears[-1].out_features != 1 or len(linears) < 2:
        raise InitError(f"the actor must map [x, r] ({n_in} inputs) through hidden layers to one action")
    try:
        g = linear_law(plant, init)
    except ValueError as exc:
        raise InitError(str(exc)) from exc
    base = [lin.weight.detach().clone() for lin in linears]
    saved = [(lin.weight.detach().clone(), lin.bias.detach().clone()) for lin in linears]
    gn = float(np.linalg.norm(g))
    last: Certificate | None = None
    for margin in init.margins:
        _write_path(linears, g, margin * gn * float(np.tanh(cfg.d)), init.eps, base)
        net = export_policy(policy, mode=cfg.mode, plant=plant)
        last = certify_network(net, cfg, plant)
        if last.certified:
            return net, last
    import torch

    with torch.no_grad():
        for lin, (w, b) in zip(linears, saved, strict=True):
            lin.weight.copy_(w)
            lin.bias.copy_(b)
    why = last.reason if last is not None else "no attempt"
    raise InitError(f"the model-based initialisation did not certify (margins {init.margins}): {why}")
