"""A certificate-aware loss: how far the current weights make the LMIs of Thm 2 / Thm 3 fail.

The anchor (Yin, Seiler and Arcak, "Imitation learning with stability and safety guarantees",
and the paper's Thm 2 / Thm 3): solve the LMIs for the current network
(:func:`gym_nntrack.certify`), then, with the solver's ``P`` (and ``Q``) and multipliers
``Lambda`` *fixed*, the conditions are explicit functions of the weights:

- the main LMI (paper eq. LMI_local / LMI_RoA_2) ``F(W) = R_V' [..P..] R_V + R_phi' [..Lambda,
  alpha(W), beta(W)..] R_phi``, where ``R_V`` holds ``W^l`` and ``R_phi`` holds ``W^0 Hx`` and
  ``W^1 .. W^{l-1}``;
- the region rows ``h_j Z^-1 h_j' <= d_j^2`` (eq. Schur; ``Z = P`` for Thm 2, ``blkdiag(P, Q)``
  with the corrected row ``[W^0 Hx, 0 | W^0 (Hx M + Hr)]`` for Thm 3);
- the sectors ``alpha(W), beta(W)``, recomputed from the weights: the steady state ``v*``
  (forward pass at ``w0* = (Hx M + Hr) r``), the boxes ``v^1* +- d`` propagated by interval
  arithmetic, and the chord (Thm 2: the tight chord sup of :func:`gym_nntrack.certify.sectors.chord_sup`,
  with the gradient of a grid estimate) or slope-range (Thm 3, sound) bounds of each activation.

:class:`CertificatePenalty` evaluates, in torch and differentiably in the weights,

    pen(W) = sum_i relu(eig_i(S F(W) S) + tau)^2 + sum_j relu(h_j Z^-1 h_j' / d_j^2 - 1 + tau)^2

(the fixed congruence ``S = blkdiag(P^-1/2, Lambda^-1/2)`` makes the main term scale-free:
``S F S`` has O(1) blocks whatever the scale of ``P`` and ``Lambda``; ``tau`` asks for a margin
so that the next solve has room). It only steers training; whether a network is certified is decided by
:func:`gym_nntrack.certify` and the independent numpy check of :meth:`Certificate.verify`,
never by this value. The interval and sector formulas here are the plain (not outward-rounded)
versions of :mod:`gym_nntrack.certify.sectors` and :mod:`gym_nntrack.model.activations`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.certify.lmi import MainLMI, main_lmi_of
from gym_nntrack.model.network import Network

__all__ = ["PenaltyConfig", "TorchNetwork", "CertificatePenalty", "actor_linears", "attach_to_optimizer"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PenaltyConfig:
    """Weights of the certificate penalty.

    Attributes
    ----------
    weight : float
        Factor of the penalty in the training loss (``mu``); the trainers schedule it.
    tau : float
        Requested margin: main LMI ``eig(S F S) <= -tau``, region ratios ``<= 1 - tau``.
    target_range : float or None
        Thm 3: penalise the region rows with ``Q`` shrunk so that its reference ellipse holds
        the ball of this radius (steers towards a wider certified range); None keeps ``Q``.
    range_step : float
        Continuation of the target: each anchor asks for at most ``range_step`` times its own
        certified half-range (``inf``: the target at once).
    reference_only : bool
        Thm 3 region rows: let only the reference block ``W^0 (Hx M + Hr)`` of each row carry
        the gradient (the state block's share ``a_j P^-1 a_j' / d_j^2`` is held at its value).
        With the anchor's ``P`` fixed, the full gradient also shrinks the state rows ``W^0 Hx``
        (the feedback gains), although a re-solve could enlarge ``P`` instead; this keeps the
        feedback and moves the reference sensitivity off the neurons whose box the state
        already uses (benchmarks/results_certified.md, "trace-range steering").
    """

    weight: float = 1.0
    tau: float = 1e-3
    target_range: float | None = None
    range_step: float = float("inf")
    reference_only: bool = False

    def __post_init__(self) -> None:
        if not (np.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"penalty weight must be >= 0, got {self.weight}")
        if not (np.isfinite(self.tau) and 0 <= self.tau < 1):
            raise ValueError(f"tau must be in [0, 1), got {self.tau}")
        if self.target_range is not None and not (np.isfinite(self.target_range) and self.target_range > 0):
            raise ValueError(f"target_range must be positive, got {self.target_range}")
        if not self.range_step > 1:
            raise ValueError(f"range_step must be > 1, got {self.range_step}")


def actor_linears(policy: Any) -> list[Any]:
    """The trainable ``nn.Linear`` layers of an SB3 policy's deterministic actor, in order.

    PPO/A2C (``ActorCriticPolicy``): ``mlp_extractor.policy_net`` then ``action_net``; SAC:
    ``actor.latent_pi`` then ``actor.mu``; TD3: ``actor.mu``. These are the first layers of
    :func:`agents.export.export_policy`'s network (without VecNormalize), in the same order.
    """
    import torch.nn as nn
    from stable_baselines3.common.policies import ActorCriticPolicy

    if isinstance(policy, ActorCriticPolicy):
        mods = [*policy.mlp_extractor.policy_net.modules(), policy.action_net]
    elif hasattr(policy, "actor") and hasattr(policy.actor, "latent_pi"):
        mods = [*policy.actor.latent_pi.modules(), *policy.actor.mu.modules()]
    elif hasattr(policy, "actor") and hasattr(policy.actor, "mu"):
        mods = list(policy.actor.mu.modules())
    else:
        raise ValueError(f"cannot find the actor of a {type(policy).__name__}")
    return [m for m in mods if isinstance(m, nn.Linear)]


class TorchNetwork:
    """A :class:`Network` whose first layers are live torch ``Linear`` modules.

    Parameters
    ----------
    network : Network
        The exported network (input maps set); supplies the activations, the constant tail
        layers (action clip, SAC/TD3 squashing) and ``Hx``, ``Hr``.
    linears : list of nn.Linear
        The trainable layers; their weights must equal ``network.weights[:len(linears)]``.

    Raises
    ------
    ValueError
        When the modules do not match the network (more modules than layers, other shapes or
        other values).
    """

    def __init__(self, network: Network, linears: list[Any]) -> None:
        import torch

        if not network.has_input_maps:
            raise ValueError("the network needs input maps Hx, Hr")
        if len(linears) > len(network.weights):
            raise ValueError(f"{len(linears)} trainable layers but the network has {len(network.weights)}")
        for i, lin in enumerate(linears):
            W = lin.weight.detach().double().cpu().numpy()
            if W.shape != network.weights[i].shape or not np.allclose(W, network.weights[i], atol=1e-6):
                raise ValueError(f"trainable layer {i} does not match layer {i} of the exported network")
        self.network = network
        self.linears = list(linears)
        self._const = [
            (torch.tensor(np.array(W), dtype=torch.float64), torch.tensor(np.array(b), dtype=torch.float64))
            for W, b in zip(network.weights, network.biases, strict=True)
        ]
        self.Hx = torch.tensor(np.array(network.Hx), dtype=torch.float64)
        self.Hr = torch.tensor(np.array(network.Hr), dtype=torch.float64)

    def layer(self, i: int) -> tuple[Any, Any]:
        """``(W^i, b^i)`` as float64 tensors (differentiable for the trainable layers)."""
        if i < len(self.linears):
            lin = self.linears[i]
            return lin.weight.double(), lin.bias.double()
        return self._const[i]

    @property
    def n_layers(self) -> int:
        """Number of affine layers ``l + 1``."""
        return len(self._const)


# ------------------------------------------------------------------ activation shape facts (torch)
def _phi(kind: str, params: tuple[float, ...], v: Any) -> Any:
    import torch

    if kind == "tanh":
        return torch.tanh(v)
    if kind == "sigmoid":
        return torch.sigmoid(v)
    if kind == "relu":
        return torch.relu(v)
    if kind == "leaky_relu":
        return torch.where(v >= 0, v, params[0] * v)
    if kind == "hardtanh":
        return torch.clamp(v, params[0], params[1])
    return v


def _dphi(kind: str, params: tuple[float, ...], v: Any) -> Any:
    import torch

    if kind == "tanh":
        return 1 - torch.tanh(v) ** 2
    if kind == "sigmoid":
        s = torch.sigmoid(v)
        return s * (1 - s)
    one = torch.ones_like(v)
    if kind == "relu":
        return torch.where(v > 0, one, 0 * one)
    if kind == "leaky_relu":
        return torch.where(v > 0, one, params[0] * one)
    if kind == "hardtanh":
        return torch.where((v > params[0]) & (v < params[1]), one, 0 * one)
    return one


def _mode(kind: str, params: tuple[float, ...]) -> float:
    if kind in ("tanh", "sigmoid"):
        return 0.0
    if kind == "hardtanh":
        return 0.5 * (params[0] + params[1])
    return float("inf") if kind in ("relu", "leaky_relu") else 0.0


def _slope_range(kind: str, params: tuple[float, ...], lo: Any, hi: Any) -> tuple[Any, Any]:
    """``[inf phi', sup phi']`` over ``[lo, hi]`` (unimodal derivative: ends and the mode)."""
    import torch

    if kind == "hardtanh":  # piecewise constant: inside (1), partly inside (0, 1), outside (0)
        a, b = params
        one = torch.ones_like(lo)
        dmin = torch.where((lo >= a) & (hi <= b), one, 0 * one)
        dmax = torch.where((hi > a) & (lo < b), one, 0 * one)
        return dmin, dmax
    dmin = torch.minimum(_dphi(kind, params, lo), _dphi(kind, params, hi))
    m = _mode(kind, params)
    if np.isfinite(m):
        dmax = _dphi(kind, params, torch.clamp(torch.full_like(lo, m), lo, hi))
    else:
        dmax = torch.maximum(_dphi(kind, params, lo), _dphi(kind, params, hi))
    return dmin, torch.maximum(dmax, dmin)


def _chord_range(kind: str, params: tuple[float, ...], vs: Any, lo: Any, hi: Any) -> tuple[Any, Any]:
    """Sector about ``vs`` over ``[lo, hi]`` (Thm 2): smaller end chord and ``phi'(vs)``."""
    import torch

    dmin, dmax = _slope_range(kind, params, lo, hi)
    f = _phi(kind, params, vs)
    alpha = _dphi(kind, params, vs)
    for end in (lo, hi):
        gap = end - vs
        ok = gap.abs() > 1e-12
        chord = (_phi(kind, params, end) - f) / torch.where(ok, gap, torch.ones_like(gap))
        alpha = torch.where(ok, torch.minimum(alpha, chord), alpha)
    return torch.maximum(alpha, dmin), dmax


def _chord_sup(act: Any, vs: Any, lo: Any, hi: Any, n_grid: int = 32) -> Any:
    """Thm 2's upper sector: the value of :func:`gym_nntrack.certify.sectors.chord_sup` (the tight sup of
    the chords through ``vs``), with the gradient of its differentiable grid estimate
    (the largest chord to ``n_grid`` points of each side, or ``phi'(vs)``)."""
    import torch

    from gym_nntrack.certify.sectors import chord_sup

    t = torch.linspace(0.0, 1.0, n_grid + 1, dtype=torch.float64)[1:, None]
    pts = torch.cat([vs + t * (lo - vs), vs + t * (hi - vs)], 0)
    gap = pts - vs
    ok = gap.abs() > 1e-12
    f = _phi(act.kind, act.params, vs)
    chords = (_phi(act.kind, act.params, pts) - f) / torch.where(ok, gap, torch.ones_like(gap))
    chords = torch.where(ok, chords, torch.full_like(chords, -torch.inf))
    est = torch.maximum(chords.max(0).values, _dphi(act.kind, act.params, vs))
    exact = chord_sup(act, vs.detach().numpy(), lo.detach().numpy(), hi.detach().numpy())
    return est + (torch.as_tensor(exact, dtype=torch.float64) - est).detach()


# ------------------------------------------------------------------ the penalty
class CertificatePenalty:
    """The LMI violation of the current weights with a certificate's ``P, Q, Lambda`` fixed.

    Parameters
    ----------
    certificate : Certificate
        A certificate *with* matrices (certified, or the last solve's); Thm 2 (``"local"``) or
        Thm 3 (``"reference-set"``, sound or paper sectors). Its loop, ``d``, reference and
        ``r_nom`` define the conditions.
    net : TorchNetwork
        The live network (weights shared with the policy being trained).
    config : PenaltyConfig

    Notes
    -----
    :meth:`update` swaps the anchor (the LMI step of the alternation); the network stays.
    """

    def __init__(
        self, certificate: Certificate, net: TorchNetwork, config: PenaltyConfig | None = None
    ) -> None:
        self.net = net
        self.config = config or PenaltyConfig()
        self.update(certificate)

    def update(self, certificate: Certificate) -> None:
        """Fix ``P, Q, Lambda`` (and ``d``, the reference) of ``certificate`` as the anchor.

        Raises
        ------
        ValueError
            For Thm 1, a certificate without matrices or another network structure.
        """
        import torch

        c = certificate
        if c.theorem not in ("local", "reference-set"):
            raise ValueError(f"the certificate penalty needs Thm 2 or Thm 3, got {c.theorem!r}")
        if c.P is None or c.lam is None or c.d is None or (c.theorem == "reference-set" and c.Q is None):
            raise ValueError(f"certificate has no matrices to anchor the penalty ({c.status}: {c.reason})")
        if c.network.layer_sizes != self.net.network.layer_sizes:
            raise ValueError("certificate network structure differs from the trained network")
        if not c.integrator:
            raise ValueError("the certificate penalty supports the tracking loop (with integrator) only")
        t = lambda a: torch.tensor(np.array(a, dtype=np.float64))  # noqa: E731
        loop = c.loop
        self.theorem = c.theorem
        self.P = t(0.5 * (c.P + c.P.T))
        self.lam = t(c.lam)
        self.d = t(np.broadcast_to(c.d, (c.network.layer_sizes[0],)))
        # scale-free main term: congruence with S = blkdiag(P^-1/2, diag(lam)^-1/2) (fixed)
        ev, V = np.linalg.eigh(0.5 * (c.P + c.P.T))
        lam_s = np.maximum(c.lam, 1e-6 * max(float(np.max(c.lam)), 1e-12))
        S = np.zeros((c.P.shape[0] + lam_s.size,) * 2)
        S[: ev.size, : ev.size] = V @ np.diag(np.maximum(ev, 1e-12) ** -0.5) @ V.T
        S[ev.size :, ev.size :] = np.diag(lam_s**-0.5)
        self.S = t(S)
        self.At, self.Bt = t(loop.At), t(loop.Bt)
        self.M = t(loop.M)
        r = c.reference if c.theorem == "local" else c.r_nom
        self.r = t(np.zeros(c.plant.n_r) if r is None else r)
        self.n_x, self.n_xt, self.n_r = loop.n_x, loop.n_xt, loop.n_r
        self.chords = c.theorem == "local" or c.sectors == "paper"
        Z = c.P if c.Q is None else _blkdiag(c.P, self._target_Q(c.Q))
        self.Zinv = t(np.linalg.inv(0.5 * (Z + Z.T)))
        self.anchor_sha256 = c.network_sha256

    def _target_Q(self, Q: FloatArray) -> FloatArray:
        R = self.config.target_range
        if R is None:
            return Q
        top = float(np.linalg.eigvalsh(Q).max())
        now = 1.0 / np.sqrt(top)  # the anchor's smallest certified half-range
        goal = min(R, now * self.config.range_step)  # continuation: widen step by step
        return Q * min(1.0, 1.0 / (goal * goal * top))

    # ----------------------------------------------------------- pieces
    def sectors(self) -> tuple[Any, Any, list[Any]]:
        """``alpha, beta`` (stacked) and the per-layer steady states ``v*``, from the weights."""
        import torch

        net = self.net
        acts = net.network.activations
        w = (net.Hx @ self.M + net.Hr) @ self.r
        vs: list[Any] = []
        for i in range(len(acts)):
            W, b = net.layer(i)
            vs.append(W @ w + b)
            w = _phi(acts[i].kind, acts[i].params, vs[-1])
        lo, hi = vs[0] - self.d, vs[0] + self.d
        al, be = [], []
        for i, act in enumerate(acts):
            if i > 0:
                W, b = net.layer(i)
                wl, wh = (
                    _phi(acts[i - 1].kind, acts[i - 1].params, lo),
                    _phi(acts[i - 1].kind, acts[i - 1].params, hi),
                )
                cen, rad = 0.5 * (wl + wh), 0.5 * (wh - wl)
                mid = W @ cen + b
                spread = W.abs() @ rad
                lo, hi = mid - spread, mid + spread
            if self.chords:
                a, bb = _chord_range(act.kind, act.params, vs[i], lo, hi)
                bb = torch.maximum(_chord_sup(act, vs[i], lo, hi), a)
            else:
                a, bb = _slope_range(act.kind, act.params, lo, hi)
            al.append(a)
            be.append(bb)
        return torch.cat(al), torch.cat(be), vs

    def main_lmi(self) -> Any:
        """The main LMI matrix ``F(W)`` (must be negative definite), float64 tensor."""
        import torch

        net = self.net
        sizes = list(net.network.layer_sizes)
        n, n_xt = int(sum(sizes)), self.n_xt
        alpha, beta, _ = self.sectors()
        W0, _ = net.layer(0)
        rows = [torch.cat([W0 @ net.Hx, torch.zeros(sizes[0], n_xt - self.n_x, dtype=torch.float64)], 1)]
        rows += [torch.zeros(s, n_xt, dtype=torch.float64) for s in sizes[1:]]
        N0 = torch.cat(rows, 0)
        offs = np.concatenate([[0], np.cumsum(sizes)])
        blocks = []
        for i in range(len(sizes)):
            row = [torch.zeros(sizes[i], sizes[k], dtype=torch.float64) for k in range(len(sizes))]
            if i > 0:
                row[i - 1] = net.layer(i)[0]
            blocks.append(torch.cat(row, 1))
        Nmid = torch.cat(blocks, 0)
        Wl, _ = net.layer(len(sizes))
        Nl = torch.cat([torch.zeros(Wl.shape[0], int(offs[-2]), dtype=torch.float64), Wl], 1)
        G = torch.cat([self.At, self.Bt @ Nl], 1)
        E = torch.cat([torch.eye(n_xt, dtype=torch.float64), torch.zeros(n_xt, n, dtype=torch.float64)], 1)
        Rv = torch.cat([N0, Nmid], 1)
        Rw = torch.cat([torch.zeros(n, n_xt, dtype=torch.float64), torch.eye(n, dtype=torch.float64)], 1)
        lmi = MainLMI({"G": G, "E": E, "Rv": Rv, "Rw": Rw})
        return main_lmi_of(lmi, self.P, self.lam, alpha, beta)

    def region_ratios(self) -> Any:
        """``h_j Z^-1 h_j' / d_j^2`` per first-layer neuron (the region rows hold iff ``<= 1``)."""
        import torch

        net = self.net
        W0, _ = net.layer(0)
        H = torch.cat([W0 @ net.Hx, torch.zeros(W0.shape[0], self.n_xt - self.n_x, dtype=torch.float64)], 1)
        if self.theorem != "reference-set":
            return torch.sum((H @ self.Zinv) * H, 1) / self.d**2
        Hr = W0 @ (net.Hx @ self.M + net.Hr)
        if not self.config.reference_only:
            H = torch.cat([H, Hr], 1)
            return torch.sum((H @ self.Zinv) * H, 1) / self.d**2
        n = self.n_xt  # Z = blkdiag(P, Q): the two blocks of a row add up
        state = torch.sum((H @ self.Zinv[:n, :n]) * H, 1).detach()
        return (state + torch.sum((Hr @ self.Zinv[n:, n:]) * Hr, 1)) / self.d**2

    def terms(self) -> tuple[Any, Any]:
        """``(main, region)``: the two penalty terms (float64 tensors)."""
        import torch

        tau = self.config.tau
        eig = torch.linalg.eigvalsh(self.S @ self.main_lmi() @ self.S)
        main = torch.sum(torch.relu(eig + tau) ** 2)
        region = torch.sum(torch.relu(self.region_ratios() - 1 + tau) ** 2)
        return main, region

    def value(self) -> float:
        """The penalty as a float (no graph)."""
        import torch

        with torch.no_grad():
            return float(self())

    def __call__(self) -> Any:
        """``weight * (main + region)`` as a float32 scalar tensor (add it to the loss)."""
        main, region = self.terms()
        return (self.config.weight * (main + region)).float()


def attach_to_optimizer(optimizer: Any, penalty: CertificatePenalty) -> Any:
    """Add the penalty's gradient to every ``optimizer.step()`` (for SB3's RL policy losses).

    SB3 computes its policy loss, backpropagates and steps inside ``train()``; a step
    pre-hook adds ``d penalty / d W`` to the ``.grad`` of the actor's layers just before each
    step, which is the gradient of ``policy_loss + penalty``. Returns the hook handle
    (``handle.remove()`` detaches it).
    """
    import torch

    params = [p for lin in penalty.net.linears for p in (lin.weight, lin.bias)]

    def hook(opt: Any, args: Any, kwargs: Any) -> None:
        if penalty.config.weight == 0:
            return
        grads = torch.autograd.grad(penalty(), params, allow_unused=True)
        for p, g in zip(params, grads, strict=True):
            if g is None:
                continue
            p.grad = g.to(p.dtype) if p.grad is None else p.grad + g.to(p.dtype)

    return optimizer.register_step_pre_hook(hook)


def _blkdiag(A: FloatArray, B: FloatArray) -> FloatArray:
    n, m = A.shape[0], B.shape[0]
    out = np.zeros((n + m, n + m))
    out[:n, :n], out[n:, n:] = A, B
    return out
