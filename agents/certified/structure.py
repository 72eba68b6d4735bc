"""An error-coordinate first layer for certified BC: feedback neurons blind to ``r`` (issue 11).

Why (docs/design.md section 8, "What sets the Thm 3 range"): the Thm 3 region row of
first-layer neuron ``j`` splits into a state block ``a_j = W^0_j Hx`` and a reference block
``c_j = W^0_j (Hx M + Hr)``, ``a_j P^-1 a_j' + c_j^2 / Q <= d^2``. A neuron carrying both a
large feedback gain and the reference sensitivity makes the trace optimum pick a small range.
The structure here separates the two roles, and the network stays a plain ``W^0 w0 + b^0``:

- **feedback neurons** (all first-layer neurons but the last) have ``c_j = 0``: they see the
  error coordinates ``x - M r`` only (for ``w0 = [x; r]``: ``W^0_j = [g, -g M]``);
- **one reference neuron** (the last) has ``a_j = 0`` and ``|c_j| <= c_max``: it sees ``r``
  only (for ``w0 = [x; r]``: ``W^0_j = [0, 0, c]``).

Then ``Q`` appears in the reference neuron's row alone, so both objectives (trace and range)
give the half-range ``d / |c|`` (scalar ``r``) whenever the rest certifies; ``c_max = d /
(margin * target)`` sets the range. The price is paid in the action clip's box: its interval
bound (docs/design.md 3.3) now adds the reference path's excursion (about ``|M_u| * range``)
to the feedback's, and the clip's sector is ``[0, 1]`` (no certificate) once that box leaves
``[-a_max, a_max]``: ``StructureConfig.feedback_margin`` leaves the reference path its share
(1.8 for a target of 0.5, 4 for 1.0), and :func:`clip_box_penalty` keeps the box inside
during training.

- :func:`project` puts the first layer back on the structure (after every optimiser step; a
  linear subspace, so the certified updater's interpolations stay on it);
- :func:`structured_init` writes a certified start: the model's LQR law along one path
  (:func:`agents.certified.init.model_based_init`, neuron 0) plus the reference path
  ``u~ = M_u r`` along the last neuron of every hidden layer;
- :func:`clip_box_penalty` -- the interval box of the clip's input, penalised outside the
  clip's linear range (less ``box_margin``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.certified.init import InitConfig, InitError, model_based_init
from agents.certified.updates import CertifyConfig, certify_network, half_range
from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.model.loop import TrackingLoop, input_maps
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant

__all__ = [
    "StructureConfig",
    "Structure",
    "structured_init",
    "clip_box_penalty",
    "STRUCTURED_BC",
    "feedback_margin_for",
]

FloatArray = NDArray[np.float64]


#: the certified-BC settings that go with the structure (``CertifiedBCConfig`` fields; measured
#: on 5 seeds, benchmarks/results_certified.md, "error coordinates"): no certificate penalty
#: (the structure does its work), an LMI step every 5 epochs, training continued from the
#: unrepaired parameters (the best certified one is kept), Adam at 3e-3
STRUCTURED_BC: dict[str, Any] = {"mu0": 0.0, "mu_min": 0.0, "project": False, "check_every": 5, "lr": 3e-3}


def feedback_margin_for(target_range: float) -> float:
    """:attr:`StructureConfig.feedback_margin` for a target half-range on the pendulum: 1.8 up to
    +-0.5, 4 above (the reference path takes ~0.36 of the clip's box at 0.525 and ~0.72 at 1.05;
    margins 1.8, 2.5 and 3 do not certify the start at a target of 1.0, 4 does; measured in
    benchmarks/results_certified.md, "error coordinates")."""
    return 1.8 if target_range <= 0.5 else 4.0


@dataclass(frozen=True)
class StructureConfig:
    """Settings of the error-coordinate structure (module docstring).

    Attributes
    ----------
    reference_gain : float or None
        ``c_max``, the bound on the reference neuron's ``|c|``; None: ``d / (range_margin *
        target_range)`` (needs a target range).
    range_margin : float
        Head-room of the range over the target (``>= 1``).
    feedback_margin : float
        Scale margin of the LQR path (:class:`agents.certified.init.InitConfig`): the feedback
        path's share of the clip's box is ``1 / feedback_margin``; the reference path takes
        about ``|M_u| * range`` of it (pendulum: 0.36 at range 0.525, 0.72 at 1.05), so a
        target of 1.0 needs 4 (measured: 1.8 and 3 do not certify at the start, 4 does;
        benchmarks/results_certified.md, "error coordinates").
    box_weight, box_margin : the clip-box penalty's weight and its margin (a fraction of
        ``a_max``; :func:`clip_box_penalty`)
    """

    reference_gain: float | None = None
    range_margin: float = 1.05
    feedback_margin: float = 1.8
    box_weight: float = 1.0
    box_margin: float = 0.03

    def __post_init__(self) -> None:
        g = self.reference_gain
        if g is not None and not (np.isfinite(g) and g > 0):
            raise ValueError(f"reference_gain must be positive, got {self.reference_gain}")
        if not (np.isfinite(self.range_margin) and self.range_margin >= 1):
            raise ValueError(f"range_margin must be >= 1, got {self.range_margin}")
        if not (np.isfinite(self.feedback_margin) and self.feedback_margin >= 1):
            raise ValueError(f"feedback_margin must be >= 1, got {self.feedback_margin}")
        if not (np.isfinite(self.box_weight) and self.box_weight >= 0 and 0 <= self.box_margin < 1):
            raise ValueError("need box_weight >= 0 and 0 <= box_margin < 1")

    def c_max(self, cert_cfg: CertifyConfig) -> float:
        """The bound on the reference neuron's ``|c|`` for ``cert_cfg``'s ``d`` and target.

        Raises
        ------
        ValueError
            Without ``reference_gain`` and without a target range.
        """
        if self.reference_gain is not None:
            return float(self.reference_gain)
        if cert_cfg.target_range is None:
            raise ValueError("the structure needs reference_gain or a target range")
        return float(cert_cfg.d / (self.range_margin * cert_cfg.target_range))


class Structure:
    """The first-layer structure of one policy: the projection and its maps.

    Parameters
    ----------
    linears : the actor's ``nn.Linear`` layers (:func:`agents.certified.loss.actor_linears`)
    plant : Plant
    cert_cfg : CertifyConfig (its ``mode`` and ``d``)
    c_max : bound on the reference neuron's ``|c|``

    Raises
    ------
    ValueError
        For several references, fewer than two first-layer neurons, or an observation that
        does not show ``r`` apart from ``x`` (no row with ``a = 0`` and ``c != 0`` exists).
    """

    def __init__(self, linears: list[Any], plant: Plant, cert_cfg: CertifyConfig, c_max: float) -> None:
        import torch

        if plant.n_r != 1:
            raise ValueError(f"the error-coordinate structure needs one reference, the plant has {plant.n_r}")
        W0 = linears[0].weight
        if W0.shape[0] < 2:
            raise ValueError("the error-coordinate structure needs at least two first-layer neurons")
        Hx, Hr = input_maps(plant, cert_cfg.mode)
        D = Hx @ TrackingLoop(plant).M + Hr  # (n_obs, 1): c_j = W0_j D
        u = (np.eye(Hx.shape[0]) - Hx @ np.linalg.pinv(Hx)) @ D  # rows with a = 0 live here
        if float(u[:, 0] @ D[:, 0]) <= 1e-12:
            raise ValueError(f"observation mode {cert_cfg.mode!r} does not show r apart from x")
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=W0.dtype)  # noqa: E731
        self.linears = linears
        self.c_max = float(c_max)
        self.D = t(D[:, 0])
        self.Hx = t(Hx)
        self.ref_row = t(u[:, 0] / float(u[:, 0] @ D[:, 0]))  # a = 0, c = 1
        self.P_fb = t(np.eye(D.shape[0]) - D @ np.linalg.pinv(D))  # removes c
        self.P_ref = t(np.eye(Hx.shape[0]) - Hx @ np.linalg.pinv(Hx))  # removes a

    def project(self) -> None:
        """Put the first layer on the structure (in place): ``c = 0`` on the feedback rows,
        ``a = 0`` and ``|c| <= c_max`` on the last row."""
        import torch

        with torch.no_grad():
            W0 = self.linears[0].weight
            W0[:-1] = W0[:-1] @ self.P_fb
            ref = W0[-1] @ self.P_ref
            c = float(ref @ self.D)
            if abs(c) > self.c_max:
                ref = ref * (self.c_max / abs(c))
            W0[-1] = ref

    def reference_blocks(self) -> FloatArray:
        """``c_j = W^0_j (Hx M + Hr)`` of every first-layer neuron."""
        return (self.linears[0].weight.detach() @ self.D).double().numpy()

    def state_blocks(self) -> FloatArray:
        """``|a_j| = |W^0_j Hx|`` (Euclidean norm of the state block) of every first-layer neuron."""
        return np.linalg.norm((self.linears[0].weight.detach() @ self.Hx).double().numpy(), axis=1)


def _write_reference_path(linears: list[Any], st: Structure, gain: float) -> None:
    """The last neuron of every hidden layer carries ``r``: ``c = c_max``, pass-through 1, and
    the output weight ``gain / c_max`` (``tanh'(0) = 1``: the steady input ``u~* = gain r``
    at small ``r``)."""
    import torch

    with torch.no_grad():
        for i, lin in enumerate(linears):
            if i == 0:
                lin.weight[-1] = st.ref_row * st.c_max
                lin.bias[-1] = 0.0
            elif i < len(linears) - 1:
                lin.weight[-1, :] = 0.0
                lin.weight[:, -1] = 0.0
                lin.weight[-1, -1] = 1.0
                lin.bias[-1] = 0.0
            else:
                lin.weight[:, -1] = gain / st.c_max
    st.project()


def structured_init(
    policy: Any, cert_cfg: CertifyConfig, plant: Plant, cfg: StructureConfig
) -> tuple[Network, Certificate, Structure]:
    """Write the certified error-coordinate start into ``policy``'s actor and certify it.

    The LQR path of :func:`agents.certified.init.model_based_init` (first-layer neuron 0,
    ``kappa = -K (x - M r)``: ``c = 0``) at ``cfg.feedback_margin``, then the reference path
    (module docstring) with the steady input ``M_u`` of the plant, projected on the structure.

    Returns
    -------
    (Network, Certificate, Structure)

    Raises
    ------
    agents.certified.init.InitError
        When the start does not certify under ``cert_cfg`` (the policy keeps the written
        weights; the message gives the solver's reason), or the policy does not fit.
    """
    from agents.certified.loss import actor_linears
    from agents.export import export_policy

    loop = TrackingLoop(plant)
    assert loop.M_u is not None
    base = replace(cert_cfg, objective="trace", target_range=None, optimize_d=False)  # the LQR path alone
    linears = actor_linears(policy)
    if any(lin.out_features < 2 for lin in linears[:-1]):
        raise InitError("the error-coordinate start needs two neurons in every hidden layer (two paths)")
    model_based_init(policy, base, plant, InitConfig(margins=(cfg.feedback_margin,)))
    try:
        st = Structure(linears, plant, cert_cfg, cfg.c_max(cert_cfg))
    except ValueError as exc:
        raise InitError(str(exc)) from exc
    _write_reference_path(linears, st, float(loop.M_u[0, 0]))
    net = export_policy(policy, mode=cert_cfg.mode, plant=plant)
    cert = certify_network(net, cert_cfg, plant)
    if not cert.certified:
        raise InitError(f"the error-coordinate start (c_max {st.c_max:.4g}) did not certify: {cert.reason}")
    if cert_cfg.theorem == "reference-set" and not np.isfinite(half_range(cert)):
        raise InitError("the error-coordinate start has no certified range")
    return net, cert, st


def clip_box_penalty(st: Structure, network: Network, d: float, margin: float, r_nom: float = 0.0) -> Any:
    """How far the action clip's input box leaves the clip's linear range, squared.

    ``relu(hi - (u_hi - s))^2 + relu((u_lo + s) - lo)^2`` with the clip ``[u_lo, u_hi]`` and
    ``s = margin (u_hi - u_lo) / 2``.

    The box is the interval bound of docs/design.md 3.3 (not outward-rounded): the first-layer
    box ``v^1*(r_nom) +- d``, ``v^1*(r_nom) = W^0 (Hx M + Hr) r_nom + b^0``, propagated through
    the actor's layers ``st.linears`` (``network``: the exported policy, for the activations
    and the clip). Differentiable in the weights; zero (no graph) when ``network`` has no
    action clip after the actor.
    """
    import torch

    from agents.certified.loss import _phi

    lins = st.linears
    n = len(lins)
    acts = network.activations
    if len(acts) < n or acts[n - 1].kind != "hardtanh":
        return torch.zeros(())
    u_lo, u_hi = (float(v) for v in acts[n - 1].params)
    centre = lins[0].weight @ (st.D * r_nom) + lins[0].bias
    lo, hi = centre - d, centre + d
    for i in range(1, n):
        act = acts[i - 1]
        wl, wh = _phi(act.kind, act.params, lo), _phi(act.kind, act.params, hi)
        mid = lins[i].weight @ (0.5 * (wl + wh)) + lins[i].bias
        spread = lins[i].weight.abs() @ (0.5 * (wh - wl))
        lo, hi = mid - spread, mid + spread
    slack = 0.5 * margin * (u_hi - u_lo)
    return torch.sum(torch.relu(hi - (u_hi - slack)) ** 2 + torch.relu((u_lo + slack) - lo) ** 2)
