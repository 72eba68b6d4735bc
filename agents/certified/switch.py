"""Switching governed envs to a new certificate: the switch check and the re-governed reference.

When the certified network changes, every governor of the training env takes the new
certificate (:class:`agents.certified.callback.CertifiedCallback`). The pair ``(xt, r_hat)``
the next step starts from was only checked against the old certificate (issue 11, the switch
gap). This module decides whether the switch is sound and performs it:

- **inside** -- the pair lies in the set the new governor accepts (level ``<=`` its
  :attr:`~gym_nntrack.governor.ReferenceGovernor.accepted_level`): switch as is;
- **re-governed** -- otherwise, the new governor's own projection of the requested reference
  at the current state (its ``__call__`` / ``batch`` with the old ``r_hat`` as the previous
  value) gives a certified ``r_hat'``: the state is unchanged, so ``(xt, r_hat')`` is inside
  the new set and the invariance argument of the governor (docs/design.md section 8) holds
  from this step on, with the new certificate. The wrapper applies it through its public
  ``set_requested_reference`` (which governs the request again, then sets ``r_hat'`` with the
  env's ``set_applied_reference`` hook), and the observation SB3 holds as the last one
  (``model._last_obs``, through ``VecNormalize`` when present) is replaced by the one with
  ``r_hat'``, so the next action is the certified network's at ``(xt, r_hat')``;
- **refused** -- no certified projection exists, or the observation SB3 holds cannot be
  refreshed (a wrapper between SB3 and the governor that changes observations): the new
  certificate is not admissible (the update counts as breaking).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gym_nntrack.certify.certificate import Certificate

__all__ = [
    "SwitchPlan",
    "candidate_governor",
    "current_pair",
    "governed_states_inside",
    "observation_rows",
    "plan_switch",
    "refresh_last_obs",
]

#: wrappers between SB3 and a governor wrapper that pass observations through unchanged
_PASS_THROUGH = ("Monitor", "TimeLimit", "OrderEnforcing", "PassiveEnvChecker", "RecordEpisodeStatistics")
#: VecEnv wrappers above the base VecEnv whose observations the refresh knows how to rebuild
_VEC_PASS_THROUGH = ("VecMonitor",)


def current_pair(wrapper: Any) -> tuple[Any, Any] | None:
    """``(xt, r_hat)`` the next step of a governed env starts from (2-D rows), None before a reset.

    ``r_hat`` is that of the last observation the wrapper returned (``last_result.applied``;
    the env's applied reference before the first one).
    """
    base = wrapper.env.unwrapped
    try:
        xt = np.atleast_2d(np.asarray(base.xt, dtype=np.float64))
    except RuntimeError:  # not reset yet
        return None
    res = getattr(wrapper, "last_result", None)
    r = base.reference_applied if res is None else res.applied
    return xt, np.asarray(r, dtype=np.float64).reshape(xt.shape[0], -1)


def candidate_governor(wrapper: Any, certificate: Certificate) -> Any:
    """The governor ``wrapper`` would run with ``certificate`` (same grid); None when a governor
    refuses the certificate."""
    from gym_nntrack.governor import ReferenceGovernor

    try:
        return ReferenceGovernor(certificate, grid=getattr(wrapper.governor, "grid", 129))
    except ValueError:
        return None


def _inside(gov: Any, pair: tuple[Any, Any] | None) -> bool:
    return pair is None or bool(np.all(gov.level(*pair) <= gov.accepted_level))


def governed_states_inside(
    wrappers: list[Any], certificate: Certificate, governors: list[Any] | None = None
) -> bool:
    """Whether every governed env's current pair lies in the set the new governor accepts.

    Inside means at a level ``<=`` the new governor's ``accepted_level`` (``1 - h``, the
    head-room for rounding; ``certificate.contains``, level ``<= 1``, is not enough: the
    governor itself would not accept that pair). Envs not reset yet impose nothing.
    ``governors`` are the candidate governors of ``wrappers`` (built when not given).
    """
    govs = governors if governors is not None else [candidate_governor(w, certificate) for w in wrappers]
    return all(g is not None and _inside(g, current_pair(w)) for w, g in zip(wrappers, govs, strict=True))


def _projection(wrapper: Any, gov: Any, pair: tuple[Any, Any]) -> Any:
    """The new governor's ``r_hat`` for the env's current state and request (old ``r_hat`` as
    the previous value; ``pair`` is :func:`current_pair`), as the wrapper's next step would
    compute it."""
    xt, r_hat = pair
    req = np.asarray(wrapper.env.unwrapped.reference_requested, dtype=np.float64)
    from gym_nntrack.governor import VectorReferenceGovernorWrapper

    if isinstance(wrapper, VectorReferenceGovernorWrapper):
        return gov.batch(xt, req.reshape(xt.shape[0], -1), r_hat)
    return gov(xt[0], req.reshape(-1), r_hat[0])


@dataclass
class SwitchPlan:
    """How the governed envs take ``certificate`` (:func:`plan_switch`).

    Attributes
    ----------
    certificate : the new certificate
    governors : the new governor of every wrapper (same order)
    regovern : per wrapper, whether its current pair must be re-governed
    """

    certificate: Certificate
    governors: list[Any]
    regovern: list[bool] = field(default_factory=list)

    @property
    def regoverned(self) -> int:
        """How many wrappers are re-governed by this switch."""
        return sum(self.regovern)


def plan_switch(
    wrappers: list[Any], certificate: Certificate, refreshable: set[int] | None = None
) -> SwitchPlan | None:
    """The switch to ``certificate`` (module docstring), or None when it is refused.

    Parameters
    ----------
    wrappers : governor wrappers
    certificate : the new certificate
    refreshable : ids of the wrappers that may be re-governed (those whose observation the
        caller can refresh); None: all
    """
    govs = [candidate_governor(w, certificate) for w in wrappers]
    if any(g is None for g in govs):
        return None
    regovern = []
    for w, g in zip(wrappers, govs, strict=True):
        pair = current_pair(w)
        if _inside(g, pair):
            regovern.append(False)
            continue
        assert pair is not None  # _inside holds for an env not reset yet
        if refreshable is not None and id(w) not in refreshable:
            return None
        res = _projection(w, g, pair)
        applied = np.asarray(res.applied, dtype=np.float64).reshape(-1, g.n_r)
        if not (bool(np.all(res.certified)) and bool(np.all(g.level(pair[0], applied) <= g.accepted_level))):
            return None
        regovern.append(True)
    return SwitchPlan(certificate, govs, regovern)


def observation_rows(training_env: Any, wrappers: list[Any]) -> dict[int, Any] | None:
    """Where each governor wrapper's observation sits in what SB3 holds (``model._last_obs``).

    Returns ``{id(wrapper): rows}`` (an index array into the batch) for the wrappers reached
    through observation-preserving layers: ``VecMonitor`` / ``VecNormalize`` over a
    ``DummyVecEnv`` whose sub-envs hold the wrapper under ``Monitor`` / ``TimeLimit`` / ...,
    or over :class:`agents.vec_env.NativeVecEnv` whose vector env is the wrapper. Wrappers
    reached otherwise are missing (their observation cannot be refreshed). None when the
    ``VecEnv`` stack holds a layer the refresh does not know.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper, VecNormalize

    env = training_env
    while isinstance(env, VecEnvWrapper):
        if not isinstance(env, VecNormalize) and type(env).__name__ not in _VEC_PASS_THROUGH:
            return None
        env = env.venv
    wanted = {id(w) for w in wrappers}
    rows: dict[int, Any] = {}
    if isinstance(env, DummyVecEnv):
        for i, sub in enumerate(env.envs):
            while id(sub) not in wanted and type(sub).__name__ in _PASS_THROUGH:
                sub = sub.env
            if id(sub) in wanted:
                rows[id(sub)] = np.array([i])
        return rows
    venv = getattr(env, "venv", None)
    if venv is not None and id(venv) in wanted:
        rows[id(venv)] = np.arange(env.num_envs)
    return rows


def refresh_last_obs(model: Any, rows: Any, raw: Any) -> None:
    """Put the raw observations ``raw`` of ``rows`` into what SB3 acts on next.

    ``model._last_obs`` (normalised through the model's ``VecNormalize`` when present, whose
    ``old_obs`` and the model's ``_last_original_obs`` take the raw rows).
    """
    if getattr(model, "_last_obs", None) is None:  # nothing held (before learn's reset)
        return
    raw = np.asarray(raw, dtype=np.float32).reshape(len(rows), -1)
    vn = model.get_vec_normalize_env()
    if vn is not None:
        vn.old_obs[rows] = raw
        if getattr(model, "_last_original_obs", None) is not None:
            model._last_original_obs[rows] = raw
        model._last_obs[rows] = vn.normalize_obs(raw)
    else:
        model._last_obs[rows] = raw
