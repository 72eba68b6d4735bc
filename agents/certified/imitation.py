"""Certified behaviour cloning: the MSE fit alternated with the LMI step of Thm 2 / Thm 3.

The alternation (a penalty schedule; the anchor is Yin, Seiler and Arcak's alternation of a
network step and a convex LMI step):

1. **network step** -- ``check_every`` epochs of Adam on
   ``MSE + mu * pen(W)``, where ``pen`` is :class:`agents.certified.loss.CertificatePenalty`
   with the last certificate's ``P, Q, Lambda`` fixed (main LMI, region rows, sectors
   recomputed from the weights);
2. **LMI step** -- export the policy and :func:`gym_nntrack.certify` it
   (:class:`agents.certified.updates.CertifiedUpdater`): certified -> its ``P, Q, Lambda``
   become the new anchor; not certified -> line search towards the last certified parameters
   (or keep them) and ``mu *= mu_growth`` (the schedule: the penalty weight grows only while
   updates break certification).

While the network has no certificate there are no multipliers of its own; the penalty is then
steered by today's heuristic penalties (``warmup_l2``) and, optionally, anchored on
``fallback`` (the relaxed LMI step, :mod:`agents.certified.relaxed`, or the shipped network's
certificate; measured worse than the heuristics, see benchmarks/results_certified.md).

Every checkpoint, the best and the final policy are certified networks written with their
certificate file beside them (:func:`agents.certified.updates.write_certified`). When the
target range is not reached the result says so (``target_met = False``, ``message``) and the
best certified policy (the widest range) is kept; when nothing certified, nothing is written
and :class:`NotCertifiedError` is raised.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.certified.init import InitError
from agents.certified.loss import CertificatePenalty, PenaltyConfig, TorchNetwork
from agents.certified.structure import Structure, StructureConfig, clip_box_penalty, structured_init
from agents.certified.updates import (
    CertifiedUpdater,
    CertifyConfig,
    certify_network,
    half_range,
    write_certified,
)
from agents.imitation import Dataset, hidden_weights, reference_direction
from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, pendulum

__all__ = [
    "CertifiedBCConfig",
    "CertifiedBCResult",
    "NotCertifiedError",
    "certified_behaviour_cloning",
    "default_anchor",
    "load_params",
]


class NotCertifiedError(RuntimeError):
    """A certified trainer ended without any certified policy (nothing was written).

    ``history`` holds the records of the LMI steps (as :attr:`CertifiedBCResult.history`).
    """

    def __init__(self, message: str, history: list[dict[str, Any]] | None = None) -> None:
        super().__init__(message)
        self.history = list(history or [])


@dataclass(frozen=True)
class CertifiedBCConfig:
    """Settings of :func:`certified_behaviour_cloning`.

    Attributes
    ----------
    epochs, batch_size, lr : Adam, cosine-decayed learning rate (:func:`agents.imitation.behaviour_cloning`)
    lr_floor : the cosine decays to ``lr * lr_floor`` (the LMI steps late in a run still move)
    check_every : epochs between LMI steps (certify, anchor, line search)
    mu0, mu_growth, mu_decay, mu_min, mu_max : penalty weight, its factor after an update
        that broke certification, its divisor after a certified one, and its bounds
        (``mu_growth = mu_decay = 1``: a constant weight)
    penalty_every : the penalty's gradient is recomputed every this many minibatches and
        reused in between (it does not depend on the data; its weights move slowly)
    tau, range_step : requested LMI margin and target-range continuation of the penalty
        (:class:`PenaltyConfig`)
    reference_only : the region rows steer the reference block only
        (:attr:`PenaltyConfig.reference_only`)
    hold_target : once a certified policy meets the target range, a new certificate with a
        narrower range counts as breaking (:attr:`CertifiedUpdater.range_floor`: line search
        or rollback), so that the fit continues inside the target
    steer_margin : the penalty asks for ``steer_margin`` times the target range (the result
        is still judged against the target itself: a margin so that the trace re-solve lands
        on the target)
    hidden_l2, reference_l2 : today's heuristic penalties throughout (0: off)
    warmup_l2 : both heuristic penalties at this weight while no certified network exists yet
        (the steering before the first LMI anchor; see ``fallback``)
    halvings : line-search steps (:class:`CertifiedUpdater`)
    project : after an update that broke certification, continue from the line-search /
        last certified parameters (True) or from the uncertified ones (False; only the
        emitted policies are certified then)
    structure : StructureConfig or None
        Train in error coordinates (:mod:`agents.certified.structure`): the run starts from
        :func:`agents.certified.structure.structured_init` (the policy's actor is overwritten),
        the first layer is projected on the structure after every optimiser step, and the
        clip-box penalty's gradient is added (recomputed every ``penalty_every`` minibatches)
    seed : minibatch order
    """

    epochs: int = 200
    batch_size: int = 256
    lr: float = 1e-2
    lr_floor: float = 0.3
    check_every: int = 10
    mu0: float = 1.0
    mu_growth: float = 2.0
    mu_decay: float = 1.0
    mu_min: float = 1e-2
    mu_max: float = 1e4
    penalty_every: int = 8
    tau: float = 1e-3
    range_step: float = 1.25
    reference_only: bool = False
    steer_margin: float = 1.0
    hold_target: bool = False
    hidden_l2: float = 0.0
    reference_l2: float = 0.0
    warmup_l2: float = 1e-3
    halvings: int = 4
    project: bool = True
    structure: StructureConfig | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "check_every", "penalty_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not (self.lr > 0 and self.mu0 >= 0 and self.mu_growth >= 1 and self.mu_decay >= 1):
            raise ValueError("need lr > 0, mu0 >= 0, mu_growth >= 1, mu_decay >= 1")
        if not 0 <= self.mu_min <= self.mu0 <= self.mu_max:
            raise ValueError("need 0 <= mu_min <= mu0 <= mu_max")
        if not (np.isfinite(self.steer_margin) and self.steer_margin >= 1):
            raise ValueError(f"steer_margin must be >= 1, got {self.steer_margin}")

    def penalty(self, mu: float, target_range: float | None) -> PenaltyConfig:
        """The penalty's settings at weight ``mu`` for the run's target range."""
        steer = None if target_range is None else target_range * self.steer_margin
        return PenaltyConfig(mu, self.tau, steer, self.range_step, self.reference_only)


@dataclass
class CertifiedBCResult:
    """Outcome of :func:`certified_behaviour_cloning`.

    Attributes
    ----------
    policy : the trained policy, holding the final *certified* parameters
    network, certificate : the final certified network and its certificate
    best_network, best_certificate : the best certified policy (target met: lowest MSE among
        those meeting it; otherwise the widest reference range; Thm 2: lowest MSE)
    best_params : its actor parameters (``CertifiedUpdater`` order; :func:`load_params`)
    best_mse, final_mse : full-data MSE of those two
    losses : full-data MSE after every epoch (``losses[0]`` before training)
    history : one record per LMI step (epoch, status, half range, MSE, mu, penalty terms)
    stats : counts of accepted / shortened / rejected updates
    target_met : None without a target range
    message : a one-line summary (says when the target was not met)
    train_time_s, certify_time_s : wall time of the network steps and of the LMI steps
    files : paths written (checkpoints, best, final)
    """

    policy: Any
    network: Network
    certificate: Certificate
    best_network: Network
    best_certificate: Certificate
    best_params: list[Any]
    best_mse: float
    final_mse: float
    losses: list[float] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    target_met: bool | None = None
    message: str = ""
    train_time_s: float = 0.0
    certify_time_s: float = 0.0
    files: list[str] = field(default_factory=list)


def default_anchor(cfg: CertifyConfig, plant: Plant | None = None) -> Certificate | None:
    """The shipped network's certificate under ``cfg`` (a fallback anchor), or None."""
    from gym_nntrack.model.network import default_network

    if cfg.mode != "state_reference":
        return None
    cert = certify_network(default_network(), cfg, plant)
    return cert if cert.P is not None else None


def _fallback_anchor(
    fallback: Certificate | None | str, updater: CertifiedUpdater, cfg: CertifyConfig, plant: Plant
) -> Certificate | None:
    if fallback is None or isinstance(fallback, Certificate):
        return fallback
    if fallback == "default":
        return default_anchor(cfg, plant)
    if fallback == "relaxed":
        from agents.certified.relaxed import relaxed_anchor

        return relaxed_anchor(updater.export(), cfg.theorem, cfg.d, plant, cfg.k_xi)
    raise ValueError(f"fallback must be 'relaxed', 'default', a Certificate or None, got {fallback!r}")


def _better(
    cert: Certificate, mse: float, best: tuple[Certificate, float] | None, target: float | None
) -> bool:
    if best is None:
        return True
    bc, bm = best
    if cert.theorem != "reference-set":
        return mse < bm
    h, bh = half_range(cert), half_range(bc)
    if target is not None:
        ok, bok = h >= target, bh >= target
        if ok != bok:
            return ok
        return mse < bm if ok else h > bh
    return mse < bm


def certified_behaviour_cloning(  # noqa: C901 -- the alternation loop; to split into BC, LMI and line-search steps
    policy: Any,
    data: Dataset,
    cert_cfg: CertifyConfig | None = None,
    cfg: CertifiedBCConfig | None = None,
    plant: Plant | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    fallback: Certificate | None | str = None,
    progress: bool = False,
) -> CertifiedBCResult:
    """Behaviour cloning whose every emitted policy is certified (module docstring).

    Parameters
    ----------
    policy : ActorCriticPolicy (:func:`agents.imitation.make_policy`)
    data : Dataset (:func:`agents.imitation.mpc_dataset`)
    cert_cfg : CertifyConfig
        The certificate asked for (Thm 2 / Thm 3, ``d``, objective, target range).
    cfg : CertifiedBCConfig
    plant : Plant, optional
    out_dir : path, optional
        When given, ``ckpt_EEEE.npz`` for every certified LMI step, ``best.npz`` and
        ``final.npz``, each with its ``.cert.json``.
    fallback : "relaxed", "default", a Certificate or None
        Anchor of the penalty while the network has no certificate of its own: the relaxed
        LMI step on the current network (:func:`agents.certified.relaxed.relaxed_anchor`), the
        shipped network's certificate, a given one, or none (no penalty until certified).
    progress : tqdm bar over epochs

    Raises
    ------
    NotCertifiedError
        When no policy of the run was certified (nothing is written).
    ValueError
        Empty or non-finite data.
    """
    import torch
    from tqdm.auto import tqdm

    cert_cfg = cert_cfg or CertifyConfig()
    cfg = cfg or CertifiedBCConfig()
    plant = plant or pendulum()
    if len(data) == 0:
        raise ValueError("empty dataset")
    if not (np.all(np.isfinite(data.obs)) and np.all(np.isfinite(data.act))):
        raise ValueError("dataset contains NaN or inf")
    if out_dir is not None and not os.path.isdir(out_dir):
        raise ValueError(f"output directory {os.fspath(out_dir)!r} does not exist")
    st = _structure_start(policy, cert_cfg, cfg, plant)
    floor = cert_cfg.target_range if cfg.hold_target else None
    updater = CertifiedUpdater(policy, cert_cfg, plant, halvings=cfg.halvings, range_floor=floor)
    pcfg = cfg.penalty(cfg.mu0, cert_cfg.target_range)
    obs = torch.as_tensor(data.obs, dtype=torch.float32)
    act = torch.as_tensor(data.act, dtype=torch.float32)
    params = [p for lin in updater.linears for p in (lin.weight, lin.bias)]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs, eta_min=cfg.lr * cfg.lr_floor)
    gen = torch.Generator().manual_seed(cfg.seed)
    D = torch.as_tensor(reference_direction(plant, cert_cfg.mode), dtype=torch.float32)

    acts_net = updater.export() if st is not None else None

    def mean_action(x: Any) -> Any:
        return policy.get_distribution(x).mode()

    def full_mse() -> float:
        with torch.no_grad():
            return float(torch.mean((mean_action(obs) - act) ** 2))

    penalty: CertificatePenalty | None = None
    history: list[dict[str, Any]] = []
    files: list[str] = []
    best: tuple[Certificate, float] | None = None
    best_net: Network | None = None
    best_params: list[Any] = []
    mu = cfg.mu0

    def lmi_step(epoch: int) -> None:
        nonlocal penalty, best, best_net, best_params, mu
        status = updater.check()
        cert = updater.certificate if status != "uncertified" else None
        mse = full_mse()
        anchor = (
            cert
            if cert is not None
            else (updater.last if updater.last and updater.last.P is not None else None)
        )
        if anchor is None:
            anchor = _fallback_anchor(fallback, updater, cert_cfg, plant)
        if status in ("shortened", "rejected", "uncertified") and epoch > 0 and penalty is not None:
            mu = min(mu * cfg.mu_growth, cfg.mu_max)
        elif status == "accepted" and epoch > 0:
            mu = max(mu / cfg.mu_decay, cfg.mu_min)
        if anchor is not None:
            if penalty is None:
                penalty = CertificatePenalty(anchor, TorchNetwork(updater.export(), updater.linears), pcfg)
            else:
                penalty.update(anchor)
            penalty.config = cfg.penalty(mu, cert_cfg.target_range)
        rec: dict[str, Any] = {"epoch": epoch, "status": status, "mse": mse, "mu": mu}
        if penalty is not None:
            with torch.no_grad():
                rec["penalty_main"], rec["penalty_region"] = (float(x) for x in penalty.terms())
        if cert is not None:
            rec["half_range"] = half_range(cert)
            rec["trace_P"] = cert.trace_P
            if _better(cert, mse, best, cert_cfg.target_range):
                best, best_net, best_params = (cert, mse), updater.network, updater._get()
            if out_dir is not None and status != "rejected":
                files.extend(updater.emit(os.path.join(out_dir, f"ckpt_{epoch:04d}.npz")))
        history.append(rec)

    lmi_step(0)
    losses = [full_mse()]
    n = len(data)
    train_time = 0.0
    pen_grads: list[Any] | None = None
    box_grads: list[Any] | None = None
    step = 0
    for epoch in tqdm(range(1, cfg.epochs + 1), desc="certified BC", disable=not progress, leave=False):
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            loss = torch.mean((mean_action(obs[idx]) - act[idx]) ** 2)
            h_l2, r_l2 = cfg.hidden_l2, cfg.reference_l2
            if updater.certificate is None:
                h_l2, r_l2 = max(h_l2, cfg.warmup_l2), max(r_l2, cfg.warmup_l2)
            if h_l2 > 0:
                loss = loss + h_l2 * sum(torch.sum(W**2) for W in hidden_weights(policy))
            if r_l2 > 0:
                loss = loss + r_l2 * torch.sum((updater.linears[0].weight @ D) ** 2)
            opt.zero_grad()
            loss.backward()
            if st is not None and acts_net is not None and cfg.structure and cfg.structure.box_weight > 0:
                if step % cfg.penalty_every == 0 or box_grads is None:  # data-free, reused
                    box_grads = box_gradient(st, acts_net, cert_cfg.d, cfg.structure, params)
                for p, g in zip(params, box_grads, strict=True):
                    p.grad = p.grad + g
            if penalty is not None and mu > 0:
                if step % cfg.penalty_every == 0 or pen_grads is None:
                    pen_grads = penalty_gradient(penalty, params)
                for p, g in zip(params, pen_grads, strict=True):
                    p.grad = p.grad + g
            opt.step()
            if st is not None:
                st.project()
            step += 1
        sched.step()
        train_time += time.perf_counter() - t0
        if epoch % cfg.check_every == 0 or epoch == cfg.epochs:
            theta = updater._get() if not cfg.project else None
            lmi_step(epoch)
            pen_grads = box_grads = None
            if theta is not None:  # keep training from the unrepaired parameters
                updater._set(theta)
        losses.append(full_mse())
    if not cfg.project and updater.certificate is not None:
        updater._set(updater._theta_c)  # type: ignore[arg-type]
    if updater.certificate is None or best is None or best_net is None:
        raise NotCertifiedError(
            f"no policy of this run was certified ({cert_cfg.theorem}, d = {cert_cfg.d}); "
            f"last solve: {updater.last.status if updater.last else 'none'}; nothing was written",
            history,
        )
    final_mse = full_mse()
    target = cert_cfg.target_range
    met = None if target is None else bool(half_range(best[0]) >= target)
    rng = f", range +-{half_range(best[0]):.3f}" if cert_cfg.theorem == "reference-set" else ""
    msg = f"certified BC: best certified policy MSE {best[1]:.4g}{rng}"
    if met is False:
        msg += f"; target range +-{target:g} NOT met (kept the widest certified policy)"
    elif met:
        msg += f"; target range +-{target:g} met"
    if out_dir is not None:
        files.extend(write_certified(best_net, best[0], os.path.join(out_dir, "best.npz")))
        files.extend(updater.emit(os.path.join(out_dir, "final.npz")))
    assert updater.network is not None
    return CertifiedBCResult(
        policy=policy,
        network=updater.network,
        certificate=updater.certificate,
        best_network=best_net,
        best_certificate=best[0],
        best_params=best_params,
        best_mse=best[1],
        final_mse=final_mse,
        losses=losses,
        history=history,
        stats=updater.stats.as_dict(),
        target_met=met,
        message=msg,
        train_time_s=train_time,
        certify_time_s=updater.stats.certify_time_s,
        files=files,
    )


def _structure_start(
    policy: Any, cert_cfg: CertifyConfig, cfg: CertifiedBCConfig, plant: Plant
) -> Structure | None:
    """The structured start of ``cfg.structure`` (None without one).

    Raises
    ------
    NotCertifiedError
        When the structured start does not certify (nothing was written).
    """
    if cfg.structure is None:
        return None
    try:
        return structured_init(policy, cert_cfg, plant, cfg.structure)[2]
    except InitError as exc:
        raise NotCertifiedError(f"certified BC in error coordinates: {exc}; nothing was written") from exc


def load_params(policy: Any, params: list[Any]) -> None:
    """Copy ``params`` (e.g. :attr:`CertifiedBCResult.best_params`) into the policy's actor layers."""
    import torch

    from agents.certified.loss import actor_linears

    targets = [p for lin in actor_linears(policy) for p in (lin.weight, lin.bias)]
    if len(targets) != len(params):
        raise ValueError(f"{len(params)} parameter tensors for an actor with {len(targets)}")
    with torch.no_grad():
        for p, v in zip(targets, params, strict=True):
            p.copy_(v)


def box_gradient(
    st: Structure, network: Network, d: float, cfg: StructureConfig, params: list[Any]
) -> list[Any]:
    """``d (box_weight * clip_box_penalty) / d params`` (zeros while the clip's box is inside)."""
    import torch

    value = cfg.box_weight * clip_box_penalty(st, network, d, cfg.box_margin)
    if not value.requires_grad or float(value.detach()) == 0.0:
        return [torch.zeros_like(p) for p in params]
    grads = torch.autograd.grad(value, params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g.to(p.dtype) for p, g in zip(params, grads, strict=True)]


def penalty_gradient(penalty: CertificatePenalty, params: list[Any]) -> list[Any]:
    """``d penalty / d params`` (zeros, without a backward pass, when the penalty is inactive)."""
    import torch

    value = penalty()
    if not value.requires_grad or float(value.detach()) == 0.0:
        return [torch.zeros_like(p) for p in params]
    grads = torch.autograd.grad(value, params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g.to(p.dtype) for p, g in zip(params, grads, strict=True)]
