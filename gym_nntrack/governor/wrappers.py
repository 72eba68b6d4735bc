"""Gymnasium wrappers applying the reference governor: single env and native vector env.

Both use only the envs' public interface: ``xt``, ``reference_requested``,
``reference_applied`` and ``set_applied_reference`` (the hook for the governor's ``r_hat``),
plus ``set_requested_reference``. Before every step they check that the env still applies the
``r_hat`` of the last observation they returned; if anything changed the reference on the env
behind the wrapper (e.g. ``wrapper.env.set_requested_reference(r)``), that ``r_hat`` is put
back for the step (the policy computed its action from that observation, and ``r_hat`` stays
admissible: recursive feasibility), and the new request is governed from the next state on.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.governor.bound import ProjectionConfig
from gym_nntrack.governor.core import GovernorResult, ReferenceGovernor
from gym_nntrack.governor.matching import _check_chain, check_certificate
from gym_nntrack.model.loop import real_array

__all__ = ["ReferenceGovernorWrapper", "VectorReferenceGovernorWrapper"]

FloatArray = NDArray[np.float64]
_HOOKS = (
    "xt",
    "reference_requested",
    "reference_applied",
    "set_applied_reference",
    "set_requested_reference",
)


def _check_hooks(base: Any) -> None:
    missing = [h for h in _HOOKS if not hasattr(type(base), h)]
    if missing:
        raise TypeError(
            f"{type(base).__name__} lacks the governor hooks {missing}; use a LinearTrackingEnv "
            "(or LinearTrackingVectorEnv for the vector wrapper)"
        )


def _reads_floats(cls: type) -> bool:
    """Whether the wrapper may read the env through ``float_view``: the class defining it also
    defines the state and reference properties the class uses (a subclass overriding ``xt``,
    ``reference_requested`` or ``reference_applied`` is read through them instead)."""
    owner = next((c for c in cls.__mro__ if "float_view" in c.__dict__), None)
    if owner is None:
        return False
    names = ("xt", "reference_requested", "reference_applied")
    return all(getattr(cls, n, None) is getattr(owner, n, None) for n in names)


class ReferenceGovernorWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Apply the certified reference governor to a :class:`~gym_nntrack.envs.LinearTrackingEnv`.

    Right after ``reset`` and after every transition the governor computes ``r_hat_k`` from
    ``xt_k`` and the env's requested reference (eq. RG) and sets it with
    ``env.unwrapped.set_applied_reference``; the returned observation therefore already
    contains the ``r_hat_k`` that the next step applies, so a policy equal to the certified
    network computes ``kappa(x_k, r_hat_k)`` - the loop the certificate covers.

    Parameters
    ----------
    env : gymnasium.Env
        A ``LinearTrackingEnv`` (e.g. ``gym.make("gym_nntrack/PendulumTracking-v0")``), with
        no observation-transforming wrapper between it and this wrapper.
    certificate : gym_nntrack.Certificate
        A certified certificate of this env's loop.
    network : gym_nntrack.Network, optional
        The policy network the loop runs; its hash is checked against the certificate.
    grid : int
        Table size of the scalar projection (see :class:`ReferenceGovernor`).
    projection : ProjectionConfig, optional
        Bound first (default) or exact probes only (see :class:`ReferenceGovernor`).

    Raises
    ------
    CertificateMismatchError
        Plant, ``k_xi``, observation maps, action clip or network hash differ.

    Notes
    -----
    ``info["reference_applied"]`` is ``r_hat_k``; ``info["governor"]`` holds ``requested``,
    ``applied``, ``intervened``, ``level``, ``margin``, ``certified`` (see
    :class:`GovernorResult`); on the last step of an episode (terminated or truncated) it also
    holds ``episode_interventions``, ``episode_uncertified`` and ``episode_steps``.
    The guarantee only holds when the actions are the certified network's outputs; with any
    other policy the governor still projects, but a previous ``r_hat`` may stop being
    admissible (then ``certified`` turns False and the previous reference is held).
    Gymnasium's ``SyncVectorEnv`` / ``AsyncVectorEnv`` (and SB3's vec envs) work with this
    wrapper around each sub-env.
    """

    def __init__(
        self,
        env: gym.Env,
        certificate: Any,
        network: Any | None = None,
        grid: int = 129,
        projection: ProjectionConfig | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, certificate=certificate, network=network, grid=grid, projection=projection
        )
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        _check_hooks(base)
        _check_chain(env)
        check_certificate(certificate, base, network)
        self.governor = ReferenceGovernor(certificate, grid=grid, projection=projection)
        self._base = base  # env.unwrapped, looked up once (it walks the wrapper chain)
        #: the per-step path on Python floats (scalar Thm 3 and an env with ``float_view``)
        self._fast = self.governor.step is not None and _reads_floats(type(base))
        self._prev: FloatArray | None = None
        self._prev_l: list[float] | None = None  # self._prev as floats
        self._n_int = self._n_unc = self._n_steps = 0
        self._last: GovernorResult | tuple[list[float], float, float] | None = None

    @property
    def last_result(self) -> GovernorResult | None:
        """The :class:`GovernorResult` of the last governed step (None before the first reset)."""
        last = self._last
        if isinstance(last, tuple):  # the float path: built on demand
            req, a, lev = last
            last = GovernorResult(np.array(req), np.array([a]), a != req[0], lev, 1.0 - lev, True)
            self._last = last
        return last

    @last_result.setter
    def last_result(self, value: GovernorResult | None) -> None:
        self._last = value

    def _govern(self, info: dict[str, Any], obs: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
        """Govern from the env's current state; ``obs`` is the env's own observation, kept when
        the env already applies exactly ``r_hat``."""
        base = self._base
        if self._fast:
            x, req, app = base.float_view()
            got = self.governor.step_floats(x, req[0])
            if got is not None:
                a, lev = got
                applied = self._prev
                if applied is None or self._prev_l != [a]:  # else: the array kept since the last step
                    applied = np.array([a])
                    self._prev, self._prev_l = applied, [a]
                if obs is None or app[0] != a:
                    obs = base.set_applied_reference(applied)
                self._last = (req, a, lev)
                intervened = a != req[0]
                self._n_int += intervened
                info["reference_applied"] = applied.copy()  # fresh arrays (copying is the cheaper way)
                info["governor"] = {
                    "requested": np.array(req) if intervened else applied.copy(),
                    "applied": applied.copy(),
                    "intervened": intervened,
                    "level": lev,
                    "margin": 1.0 - lev,
                    "certified": True,
                }
                return obs
        res = self.governor(base.xt, base.reference_requested, self._prev)
        if obs is None or res.applied.tolist() != base.reference_applied.tolist():
            obs = base.set_applied_reference(res.applied)
        self._prev, self._prev_l = res.applied.copy(), res.applied.tolist()  # not shared with last_result
        self._last = res
        self._n_int += int(res.intervened)
        self._n_unc += int(not res.certified)
        info["reference_applied"] = res.applied.copy()
        info["governor"] = res.info()
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset the env, then govern the initial reference."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._prev = self._prev_l = None
        self._n_int = self._n_unc = self._n_steps = 0
        return self._govern(info, obs), info

    def step(
        self, action: ArrayLike
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Step with the applied ``r_hat_k``, then govern ``r_hat_{k+1}`` from the new state."""
        base = self._base
        prev = self._prev_l
        now = base.float_view()[2] if self._fast else base.reference_applied.tolist()
        if prev is not None and now != prev:
            base.set_applied_reference(self._prev)  # changed behind the wrapper: the observed r_hat
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._n_steps += 1
        obs = self._govern(info, obs)
        if terminated or truncated:
            info["governor"].update(
                episode_interventions=self._n_int,
                episode_uncertified=self._n_unc,
                episode_steps=self._n_steps,
            )
        return obs, reward, terminated, truncated, info

    def set_requested_reference(self, r: ArrayLike) -> NDArray[np.float32]:
        """Change the requested reference now; returns the observation with the governed ``r_hat``."""
        self.env.unwrapped.set_requested_reference(r)
        return self._govern({})


class VectorReferenceGovernorWrapper(gym.vector.VectorWrapper):
    """Batched reference governor for :class:`~gym_nntrack.envs.LinearTrackingVectorEnv`.

    Same semantics as :class:`ReferenceGovernorWrapper` for each sub-env, with one batched
    :meth:`ReferenceGovernor.batch` call per step (one level evaluation for all sub-envs, the
    projection only for the rows whose request is not admissible). Follows the env's
    autoreset: a sub-env that is reset inside ``step`` (``NEXT_STEP``: the step after its end;
    ``SAME_STEP``: the step that ends it) starts without a previous ``r_hat`` and with zero
    episode counters.

    ``info["reference_applied"]`` is ``(num_envs, n_r)``; ``info["governor"]`` holds the
    :class:`GovernorResult` arrays plus ``episode_interventions``, ``episode_uncertified``
    and ``episode_steps`` (running totals per sub-env; on a sub-env's last step they are that
    episode's totals). ``"_reference_applied"`` and ``"_governor"`` are the usual masks.

    References are changed through :meth:`set_requested_reference` (all sub-envs or some);
    :meth:`call` and :meth:`set_attr` route requests there and refuse
    ``set_applied_reference``. A reference changed on the env directly never reaches the loop
    ungoverned: the observed ``r_hat`` is put back for the next step, and the new request is
    governed from the state after it. (A policy fed the env's own, ungoverned observation is
    outside the guarantee.)

    Raises
    ------
    TypeError
        For Gymnasium's ``SyncVectorEnv`` / ``AsyncVectorEnv``: wrap each sub-env in
        :class:`ReferenceGovernorWrapper` instead (``gym.make_vec(id, n, wrappers=[...])``).
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        certificate: Any,
        network: Any | None = None,
        grid: int = 129,
        projection: ProjectionConfig | None = None,
    ):
        super().__init__(env)
        base = env.unwrapped
        if isinstance(base, gym.vector.SyncVectorEnv | gym.vector.AsyncVectorEnv):
            raise TypeError(
                f"VectorReferenceGovernorWrapper needs the native LinearTrackingVectorEnv, not "
                f"{type(base).__name__}; wrap each sub-env in ReferenceGovernorWrapper instead, e.g. "
                "gym.make_vec(env_id, n, vectorization_mode='sync', "
                "wrappers=[lambda e: ReferenceGovernorWrapper(e, certificate, network)])"
            )
        _check_hooks(base)
        check_certificate(certificate, base, network)
        self.governor = ReferenceGovernor(certificate, grid=grid, projection=projection)
        n = self.num_envs
        self._prev = np.full((n, certificate.loop.n_r), np.nan)
        self._done = np.zeros(n, bool)
        self._n_int = np.zeros(n, np.int64)
        self._n_unc = np.zeros(n, np.int64)
        self._n_steps = np.zeros(n, np.int64)
        self._same_step = base.metadata.get("autoreset_mode") == gym.vector.AutoresetMode.SAME_STEP
        self.last_result: GovernorResult | None = None

    def _govern(self, info: dict[str, Any]) -> Any:
        base = self.env.unwrapped
        res = self._batch(base.xt, base.reference_requested)
        obs = base.set_applied_reference(res.applied)
        self._prev = res.applied.copy()
        self.last_result = res
        self._n_int += res.intervened
        self._n_unc += ~res.certified
        gi = res.info()
        gi.update(
            episode_interventions=self._n_int.copy(),
            episode_uncertified=self._n_unc.copy(),
            episode_steps=self._n_steps.copy(),
        )
        mask = np.ones(self.num_envs, bool)
        info["reference_applied"], info["_reference_applied"] = res.applied.copy(), mask
        info["governor"], info["_governor"] = gi, mask.copy()
        return obs

    def _batch(self, xt: FloatArray, req: FloatArray) -> GovernorResult:
        """:meth:`ReferenceGovernor.batch` of the sub-envs' states; a row whose state is not
        finite (a sub-env that diverged: terminated now, reset at the next step in NEXT_STEP
        mode) is held, not governed: ``certified`` False, ``level`` inf, ``applied`` its
        previous applied reference (the request when there is none)."""
        ok = np.isfinite(xt).all(axis=1)
        if ok.all():
            return self.governor.batch(xt, req, self._prev)
        applied = np.where(np.isnan(self._prev).any(axis=1, keepdims=True), req, self._prev)
        level = np.full(len(ok), np.inf)
        certified = np.zeros(len(ok), bool)
        if ok.any():
            sub = self.governor.batch(xt[ok], req[ok], self._prev[ok])
            applied[ok], level[ok], certified[ok] = sub.applied, sub.level, sub.certified
        intervened = (applied != req).any(axis=1)
        return GovernorResult(req.copy(), applied, intervened, level, 1.0 - level, certified)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None) -> Any:
        """Reset all sub-envs, then govern their initial references."""
        _, info = self.env.reset(seed=seed, options=options)
        self._prev[:] = np.nan
        self._done[:] = False
        self._n_int[:] = 0
        self._n_unc[:] = 0
        self._n_steps[:] = 0
        return self._govern(info), info

    def step(self, actions: Any) -> Any:
        """Step all sub-envs, then govern from the new states (autoreset rows start afresh)."""
        self._restore()  # a reference changed behind the wrapper: the observed r_hat for this step
        _, reward, terminated, truncated, info = self.env.step(actions)
        ended = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        # the rows reset inside this step: NEXT_STEP those that ended before, SAME_STEP those ending now
        reset_rows = ended if self._same_step else self._done
        if reset_rows.any():
            self._prev[reset_rows] = np.nan
            self._n_int[reset_rows] = 0
            self._n_unc[reset_rows] = 0
            self._n_steps[reset_rows] = 0
            self._n_steps[~reset_rows] += 1
        else:
            self._n_steps += 1
        obs = self._govern(info)
        self._done = ended & (not self._same_step)
        return obs, reward, terminated, truncated, info

    # ----------------------------------------------------------- references
    def set_requested_reference(self, r: ArrayLike, indices: ArrayLike | None = None) -> Any:
        """Change requested references now, projected like the single env's; returns the observations.

        Parameters
        ----------
        r : (n_r,) or (num_envs, n_r) array, or (len(indices), n_r) with ``indices``
            The new requests (one for all, or one per sub-env).
        indices : sequence of int, optional
            The sub-envs to change (default: all).

        Raises
        ------
        ValueError
            On a bad shape, NaN/inf or an index out of range (nothing changes).
        """
        base = self.env.unwrapped
        n, n_r = self.num_envs, self.governor.n_r
        arr = real_array(r, "reference")
        if arr.ndim == 0 and n_r == 1:
            arr = arr.reshape(1)
        if indices is None:
            new = arr
        else:
            idx = np.asarray(indices, dtype=np.int64).reshape(-1)
            if idx.size and (idx.min() < -n or idx.max() >= n):
                raise ValueError(f"indices must lie in [0, {n}), got {idx.tolist()}")
            rows = np.broadcast_to(arr, (idx.size, n_r)) if arr.shape == (n_r,) else arr
            if rows.shape != (idx.size, n_r):
                raise ValueError(f"r must have shape ({n_r},) or ({idx.size}, {n_r}), got {arr.shape}")
            new = base.reference_requested
            new[idx] = rows
        base.set_requested_reference(new)  # validates; sets applied = requested for all rows
        return self._govern({})

    def _restore(self) -> None:
        """Put back the ``r_hat`` of the last returned observation if the env applies another."""
        base = self.env.unwrapped
        # (both (num_envs, n_r); without NaN in _prev, "any entry differs" is "not array_equal")
        if not np.isnan(self._prev).any() and (base.reference_applied != self._prev).any():
            base.set_applied_reference(self._prev)

    def set_applied_reference(self, r: ArrayLike) -> Any:
        """Refused: the governor sets the applied references."""
        raise AttributeError(
            "the governor sets the applied references; use set_requested_reference (projected)"
        )

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """Call ``name`` on the vector env; ``set_requested_reference`` is projected (see there),
        ``set_applied_reference`` refused, and any other call leaves the governed references."""
        if name == "set_requested_reference":
            return self.set_requested_reference(*args, **kwargs)
        if name == "set_applied_reference":
            return self.set_applied_reference(*args)
        out = getattr(self.env.unwrapped, name)
        out = out(*args, **kwargs) if callable(out) else out
        self._restore()
        return out

    def get_attr(self, name: str) -> Any:
        """An attribute of the vector env."""
        return getattr(self.env.unwrapped, name)

    def set_attr(self, name: str, value: Any) -> None:
        """Set an attribute of the vector env (requested references: projected, applied: refused)."""
        if name in ("reference", "reference_requested"):
            self.set_requested_reference(value)
            return
        if name == "reference_applied":
            self.set_applied_reference(value)
        setattr(self.env.unwrapped, name, value)
        self._restore()
