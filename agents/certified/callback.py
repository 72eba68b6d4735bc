"""Certified RL: an SB3 callback that keeps the acting deterministic policy certified.

:class:`CertifiedCallback` works with PPO / A2C / SAC / TD3 policies (the deterministic map is
exported exactly by :func:`agents.export.export_policy`):

- **certified updates** -- at the start of every rollout (after each ``train()``: PPO every
  ``n_steps * n_envs`` steps, SAC/TD3 every ``train_freq``) the policy is certified; an update
  that broke certification is line-searched towards the last certified parameters or
  rejected (:class:`agents.certified.updates.CertifiedUpdater`), so every rollout is collected
  with a certified deterministic policy, and the counts are kept;
- **files** -- every ``save_freq`` steps, and at the end, the model ``.zip``, its network
  ``.npz`` and the verified ``.cert.json`` (only certified policies are written;
  :class:`CertifiedBestCallback` does the same for ``EvalCallback``'s best model);
- **the governor** -- every :class:`gym_nntrack.ReferenceGovernorWrapper` /
  ``VectorReferenceGovernorWrapper`` found in the training env is switched to the new
  certificate whenever the certified network changes, through
  :func:`gym_nntrack.governor.check_certificate` with the new network (hash check): the
  governor never runs with another network's certificate; and a new certificate is taken only
  when every governed env's current pair ``(xt, r_hat)`` lies in the set its new governor
  accepts (level ``<= accepted_level``), as it is or re-governed: the new governor's projection
  of the requested reference at the current state, applied through the wrapper and put into
  the observation SB3 acts on next (:mod:`agents.certified.switch`; otherwise the update counts
  as breaking), so the pair the next step starts from is covered by the certificate the
  governor switches to (``regoverned`` counts the re-governed switches);
- **carried checks** -- with ``carry=CarryConfig()`` an update is first checked with the last
  solve's multipliers (:mod:`agents.certified.carry`, no solve), see
  :class:`agents.certified.updates.CarryConfig`;
- **a certified start from scratch** -- with ``init=InitConfig()`` an uncertified initial
  policy (SB3's random initialisation) is replaced, before the first rollout, by the plant
  model's LQR law carried by the network (:func:`agents.certified.init.model_based_init`, no
  expert data, no pre-trained network), certified, and training goes on from there;
- **a range floor** -- with a ``target_range``, once the certified policy reaches it an update
  that certifies a narrower range counts as breaking (line search / rollback), so the range
  never falls back below the target;
- **the loss** -- with ``penalty=PenaltyConfig(...)`` the certificate penalty
  (:mod:`agents.certified.loss`, anchored on the current certificate) is added to the actor's
  gradient at every optimiser step (:func:`agents.certified.loss.attach_to_optimizer`).

What is **not** covered: the certificate is about the deterministic policy (the mean action,
clipped). Exploration noise (PPO's Gaussian sampling, SAC's entropy-driven sampling, TD3's
action noise) acts on the loop as a disturbance outside the certificate: during training the
applied actions are not those of the certified map, so the invariance of the certified set
(and so the governor's recursive feasibility) is not guaranteed for the training
trajectories; it is for the deterministic policy (``predict(deterministic=True)``) every
emitted file describes. Also, between two checks SAC/TD3 with ``gradient_steps`` spread over a
rollout act with the parameters certified at its start only if ``train_freq`` covers the
whole rollout (SB3 trains after collecting), which is SB3's default order.
"""

from __future__ import annotations

import os
from typing import Any

from agents.certified.init import InitConfig, InitError, model_based_init
from agents.certified.loss import CertificatePenalty, PenaltyConfig, TorchNetwork, attach_to_optimizer
from agents.certified.switch import (
    SwitchPlan,
    candidate_governor,
    governed_states_inside,
    observation_rows,
    plan_switch,
    refresh_last_obs,
)
from agents.certified.updates import (
    NO_CARRY,
    CarryConfig,
    CertifiedUpdater,
    CertifyConfig,
    half_range,
    write_certified,
)
from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant

__all__ = [
    "CertifiedCallback",
    "CertifiedBestCallback",
    "find_governors",
    "switch_governor",
    "governed_states_inside",
    "candidate_governor",
]


def find_governors(env: Any) -> list[Any]:
    """Every governor wrapper inside ``env`` (an SB3 VecEnv, a gymnasium env or vector env).

    Walks the attributes of ``env`` that hold environments (gymnasium ``Env`` / ``VectorEnv``
    and SB3 ``VecEnv`` objects, or lists of them: ``DummyVecEnv.envs``, ``VecEnvWrapper.venv``,
    ``Wrapper.env``, an adapter's vector env); a wrapper is an object whose ``governor``
    attribute is a :class:`gym_nntrack.governor.ReferenceGovernor`.
    """
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnv

    from gym_nntrack.governor import ReferenceGovernor

    kinds = (gym.Env, gym.vector.VectorEnv, VecEnv)
    found: list[Any] = []
    seen: set[int] = set()
    stack = [env]
    while stack:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(getattr(obj, "governor", None), ReferenceGovernor):
            found.append(obj)
        for child in getattr(obj, "__dict__", {}).values():
            items = child if isinstance(child, (list, tuple)) else (child,)
            stack.extend(c for c in items if isinstance(c, kinds))
    return found


def switch_governor(
    wrapper: Any, certificate: Certificate, network: Network, governor: Any = None
) -> None:
    """Give a governor wrapper ``certificate`` for ``network`` (checked: plant, maps, clip, hash).

    ``governor`` : the wrapper's new governor when already built for ``certificate``
    (:func:`agents.certified.switch.candidate_governor`).

    Raises
    ------
    gym_nntrack.governor.CertificateMismatchError
        When the certificate does not describe the wrapper's loop or is not ``network``'s.
    """
    from gym_nntrack.governor import ReferenceGovernor, check_certificate

    if not certificate.certified:
        raise ValueError(f"a governor needs a certified certificate, got {certificate.status!r}")
    check_certificate(certificate, wrapper.env.unwrapped, network)
    if governor is None or governor.certificate is not certificate:
        governor = ReferenceGovernor(certificate, grid=getattr(wrapper.governor, "grid", 129))
    wrapper.governor = governor


def _log() -> Any:
    import logging

    return logging.getLogger(__name__)


def _sb3_callback_base() -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    return BaseCallback


class CertifiedCallback(_sb3_callback_base()):  # type: ignore[misc]
    """Keep an SB3 agent's deterministic policy certified (module docstring).

    Parameters
    ----------
    cfg : CertifyConfig
        The certificate asked for (Thm 2 / Thm 3, ``d``, objective, target range).
    plant : Plant, optional
    out_dir : path, optional
        Where checkpoints and the final files go (``PREFIX_STEPS_steps.{zip,npz,cert.json}``,
        ``PREFIX_final.*``).
    save_freq : int
        Checkpoint every this many env steps (0: only the final files).
    prefix : str
    penalty : PenaltyConfig, optional
        Add the certificate penalty to the actor's optimiser steps.
    halvings : int
        Line-search steps.
    vecnormalize : VecNormalize, optional
        Folded into the exported network.
    init : InitConfig, optional
        Replace an uncertified initial policy by the model-based certified initialisation.
    carry : CarryConfig
        Carried checks before the solves (:class:`agents.certified.updates.CarryConfig`;
        default: every check solves).
    require_certified_start : bool
        Raise at the start when the initial policy is not certified (always, when the env is
        governed: a governor needs the certificate of the acting network).
    verbose : int

    Attributes
    ----------
    updater : CertifiedUpdater
    history : list of dict
        ``timesteps``, ``status``, ``half_range`` per check.
    files : list of str
    best : (Network, Certificate) or None
        The widest certified policy of the run (Thm 3 half-range; Thm 2: the first).
    init_message : str
        What the model-based initialisation did (empty when it did not run); when it replaced
        the initial policy, why (also logged as a warning and said in :meth:`result`).
    replaced_initial_policy : bool
        The model-based initialisation replaced the user's (uncertified) initial policy.
    regoverned : int
        Governed envs whose ``r_hat`` was re-governed at a switch (:mod:`agents.certified.switch`).
    governed_envs : list
        Envs besides the training env whose governors follow the acting policy (e.g. the
        evaluation env of ``EvalCallback``, :func:`agents.rl.train` adds it): every governor in
        them is switched with the training env's, so none runs with another network's certificate.
    """

    def __init__(
        self,
        cfg: CertifyConfig | None = None,
        plant: Plant | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        save_freq: int = 0,
        prefix: str = "certified",
        penalty: PenaltyConfig | None = None,
        halvings: int = 4,
        vecnormalize: Any = None,
        require_certified_start: bool = False,
        verbose: int = 0,
        init: InitConfig | None = None,
        carry: CarryConfig = NO_CARRY,
    ) -> None:
        super().__init__(verbose)
        if save_freq < 0:
            raise ValueError("save_freq must be >= 0")
        if out_dir is not None and not os.path.isdir(out_dir):
            raise ValueError(f"output directory {os.fspath(out_dir)!r} does not exist")
        self.cfg = cfg or CertifyConfig()
        self.plant = plant
        self.out_dir = None if out_dir is None else os.fspath(out_dir)
        self.save_freq = int(save_freq)
        self.prefix = prefix
        self.penalty_cfg = penalty
        self.halvings = halvings
        self.vecnormalize = vecnormalize
        self.require_certified_start = require_certified_start
        self.init = init
        self.carry = carry
        self.init_message = ""
        self.best: tuple[Network, Certificate] | None = None
        self.updater: CertifiedUpdater | None = None
        self.penalty: CertificatePenalty | None = None
        self._hook: Any = None
        self._governed_sha: str | None = None
        self._plans: dict[int, SwitchPlan] = {}
        self.regoverned = 0
        self.replaced_initial_policy = False
        self.governed_envs: list[Any] = []
        self._last_save = 0
        self.history: list[dict[str, Any]] = []
        self.files: list[str] = []

    # ----------------------------------------------------------- SB3 hooks
    def _on_training_start(self) -> None:
        self.updater = CertifiedUpdater(
            self.model.policy,
            self.cfg,
            self.plant,
            halvings=self.halvings,
            vecnormalize=self.vecnormalize,
            range_floor=self.cfg.target_range,
            carry=self.carry,
            admissible=self._admissible,
        )
        status = self._check()
        if status == "uncertified" and self.init is not None:
            reason = self._uncertified_reason()
            status = self._initialise()
            if status == "accepted":  # never silently: the user's policy was replaced
                self.replaced_initial_policy = True
                self.init_message = f"the initial policy {reason}; it was REPLACED: {self.init_message}"
                _log().warning(self.init_message)
        governed = self._governors()
        if status == "uncertified" and (governed or self.require_certified_start):
            why = "the training env is governed, and a governor needs the acting network's certificate"
            raise ValueError(
                f"the initial policy {self._uncertified_reason()}; "
                + (why if governed else "require_certified_start=True")
            )
        if self.penalty_cfg is not None and self._hook is None:
            self._attach_penalty()

    def _on_rollout_start(self) -> None:
        self._check()

    def _on_step(self) -> bool:
        if self.save_freq and self.out_dir and self.num_timesteps - self._last_save >= self.save_freq:
            self._last_save = self.num_timesteps
            if self.updater is not None and self.updater.certificate is not None:  # certified only
                self.save(os.path.join(self.out_dir, f"{self.prefix}_{self.num_timesteps}_steps"))
        return True

    def _on_training_end(self) -> None:
        self._check()  # the last train() ran after the last rollout
        if self._hook is not None:
            self._hook.remove()
            self._hook = None
        if self.out_dir and self.updater is not None and self.updater.certificate is not None:
            self.save(os.path.join(self.out_dir, f"{self.prefix}_final"))

    # ----------------------------------------------------------- pieces
    def _admissible(self, cert: Certificate) -> bool:
        """A new certificate must hold every governed env's current pair, as it is or
        re-governed (:func:`agents.certified.switch.plan_switch`; the switch gap)."""
        wrappers = self._governors()
        if not wrappers:
            return True
        plan = plan_switch(wrappers, cert, self._refreshable(wrappers))
        if plan is None:
            return False
        self._plans[id(cert)] = plan
        return True

    def _train_wrappers(self) -> list[Any]:
        return find_governors(self.training_env)

    def _refreshable(self, wrappers: list[Any]) -> set[int]:
        """Wrappers that may be re-governed: those of the training env whose observation SB3
        holds can be rebuilt, and every one of :attr:`governed_envs` (SB3's evaluation resets
        them before use)."""
        train = {id(w) for w in self._train_wrappers()}
        rows = observation_rows(self.training_env, [w for w in wrappers if id(w) in train]) or {}
        return {id(w) for w in wrappers if id(w) not in train or id(w) in rows}

    def _uncertified_reason(self) -> str:
        """Why the current policy has no certificate the run can take (for messages)."""
        assert self.updater is not None
        last = self.updater.last
        if last is None:
            return "was not checked"
        if last.certified:
            return (
                "is certified, but its certified set does not hold a governed env's current "
                "(xt, r_hat) and its governor has no certified reference there"
            )
        return f"is not certified (solver status {last.status}: {last.reason})"

    def _initialise(self) -> str:
        """The model-based certified start (``init``); ``"uncertified"`` when it fails."""
        assert self.updater is not None and self.init is not None
        try:
            net, cert = model_based_init(
                self.model.policy, self.cfg, self.plant, self.init, self.vecnormalize
            )
        except InitError as exc:
            self.init_message = f"model-based initialisation failed: {exc}"
            return "uncertified"
        if not self._admissible(cert):
            self.init_message = (
                "model-based initialisation: a governed env's current state lies outside its certified set"
            )
            return "uncertified"
        self.updater.adopt(net, cert)
        self._switch_governors()  # a governed env now runs with the new network's certificate
        self.best = (net, cert)
        self.init_message = f"model-based initialisation (LQR law), certified: +-{half_range(cert):.3f}"
        self.history.append({"timesteps": 0, "status": "init", "half_range": half_range(cert)})
        return "accepted"

    @property
    def target_met(self) -> bool | None:
        """Whether the certified policy reaches ``cfg.target_range`` (None: no target or none)."""
        up = self.updater
        if self.cfg.target_range is None or up is None or up.certificate is None:
            return None
        return bool(half_range(up.certificate) >= self.cfg.target_range)

    def result(self) -> tuple[Network, Certificate, str] | None:
        """The policy the run hands out and a one-line verdict; None when none was certified.

        The last certified policy; when a target range was asked and it does not reach it, the
        widest certified one of the run (``best``) instead, and the verdict says so.
        """
        up = self.updater
        if up is None or up.certificate is None or up.network is None:
            return None
        net, cert = up.network, up.certificate
        target = self.cfg.target_range
        init = "; the initial policy was REPLACED by the model-based initialisation"
        init *= self.replaced_initial_policy
        if target is None or half_range(cert) >= target:
            met = "" if target is None else f" (target +-{target:g} met)"
            return net, cert, f"certified{met}{init}"
        assert self.best is not None
        net, cert = self.best
        return (
            net,
            cert,
            (
                f"target range +-{target:g} NOT met: the widest certified policy of the run, "
                f"+-{half_range(cert):.3f}, is kept{init}"
            ),
        )

    def _optimizer(self) -> Any:
        pol = self.model.policy
        return (
            pol.actor.optimizer
            if hasattr(pol, "actor") and hasattr(pol.actor, "optimizer")
            else pol.optimizer
        )

    def _attach_penalty(self) -> None:
        """Attach the penalty, anchored on the policy's certificate or, before it has one, on
        the shipped network's (only when the structures match; otherwise it waits)."""
        assert self.updater is not None and self.penalty_cfg is not None
        anchor = self.updater.certificate
        net = self.updater.export()
        if anchor is None:
            from agents.certified.imitation import default_anchor

            anchor = default_anchor(self.cfg, self.plant)
            if anchor is not None and anchor.network.layer_sizes != net.layer_sizes:
                anchor = None
        if anchor is None:
            return
        self.penalty = CertificatePenalty(anchor, TorchNetwork(net, self.updater.linears), self.penalty_cfg)
        self._hook = attach_to_optimizer(self._optimizer(), self.penalty)

    def _check(self) -> str:
        assert self.updater is not None
        self._plans = {}
        status = self.updater.check()
        cert = self.updater.certificate
        self.history.append(
            {
                "timesteps": int(self.num_timesteps),
                "status": status,
                "half_range": half_range(cert) if cert is not None else float("nan"),
            }
        )
        if cert is not None and status != "uncertified":
            assert self.updater.network is not None
            if self.best is None or half_range(cert) > half_range(self.best[1]):
                self.best = (self.updater.network, cert)
            if self.penalty is not None:
                self.penalty.update(cert)
            elif self.penalty_cfg is not None and self._hook is None and self.model is not None:
                self._attach_penalty()  # the first own certificate: the penalty starts now
            self._switch_governors()
        if self.verbose:
            print(f"certified callback @ {self.num_timesteps}: {status} ({self.updater.stats.as_dict()})")
        return status

    def _switch_governors(self) -> None:
        assert self.updater is not None and self.updater.certificate is not None
        net, cert = self.updater.network, self.updater.certificate
        assert net is not None
        if net.sha256() == self._governed_sha:
            return
        wrappers = self._governors()
        plan = self._plans.get(id(cert))
        if plan is None or plan.certificate is not cert or len(plan.governors) != len(wrappers):
            plan = plan_switch(wrappers, cert, self._refreshable(wrappers))
        if plan is None:  # admitted certificates have a plan; this is a bug, not a fallback
            raise RuntimeError("the new certificate cannot be switched to soundly (no plan)")
        rows = observation_rows(self.training_env, self._train_wrappers()) or {}
        for wrapper, gov, again in zip(wrappers, plan.governors, plan.regovern, strict=True):
            switch_governor(wrapper, cert, net, governor=gov)
            if again:
                obs = wrapper.set_requested_reference(wrapper.env.unwrapped.reference_requested)
                if id(wrapper) in rows:
                    refresh_last_obs(self.model, rows[id(wrapper)], obs)
        if not governed_states_inside(wrappers, cert, plan.governors):
            raise RuntimeError("a re-governed pair is outside the new certificate's accepted set")
        self.regoverned += plan.regoverned
        self._governed_sha = net.sha256()

    def _governors(self) -> list[Any]:
        """The governor wrappers of the training env and of :attr:`governed_envs`."""
        return [w for env in (self.training_env, *self.governed_envs) for w in find_governors(env)]

    def save(self, stem: str) -> list[str]:
        """Write ``STEM.zip`` (the model), ``STEM.npz`` and ``STEM.cert.json`` (certified only).

        The model is saved only when its current deterministic policy is the certified
        network (hash check); otherwise only the certified network and its certificate.
        """
        assert self.updater is not None
        paths = list(self.updater.emit(stem + ".npz"))
        if (
            self.updater.network is not None
            and self.updater.export().sha256() == self.updater.network.sha256()
        ):
            self.model.save(stem + ".zip")
            paths.insert(0, stem + ".zip")
        self.files.extend(paths)
        return paths


class CertifiedBestCallback(_sb3_callback_base()):  # type: ignore[misc]
    """``EvalCallback(callback_on_new_best=...)``: write the certificate beside ``best_model.zip``.

    Parameters
    ----------
    certified : CertifiedCallback
        The running certified callback (its certificate is the acting policy's).
    best_model_path : path of ``best_model.zip`` (EvalCallback's ``best_model_save_path``)
    """

    def __init__(self, certified: CertifiedCallback, best_model_path: str | os.PathLike[str]) -> None:
        super().__init__(0)
        self.certified = certified
        self.best_model_path = os.fspath(best_model_path)

    def _on_step(self) -> bool:
        up = self.certified.updater
        if up is None or up.certificate is None or up.network is None:
            return True
        if up.export().sha256() != up.network.sha256():
            return True  # not the certified map: write nothing
        stem, _ = os.path.splitext(self.best_model_path)
        write_certified(up.network, up.certificate, stem + ".npz")
        return True
