"""``LinearTrackingVectorEnv``: ``num_envs`` tracking loops stepped as one numpy batch.

Same semantics as :class:`~gym_nntrack.envs.tracking.LinearTrackingEnv` wrapped in
``TimeLimit`` and vectorised by ``gymnasium.vector.SyncVectorEnv`` (next-step autoreset):
sub-env ``i`` owns its own generator, seeded ``seed + i`` like ``SyncVectorEnv`` seeds its
sub-envs, and draws from it in the same order, so both agree step by step (up to the last bit
of floating-point rounding: a batched matrix product may round differently from a single one).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils.seeding import np_random
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.envs.task import (
    SETPOINT_CHUNK,
    ObservationMode,
    RewardKind,
    TaskAttributes,
    TrackingTask,
    X0Center,
)
from gym_nntrack.model.loop import real_array
from gym_nntrack.model.plant import Plant

__all__ = ["LinearTrackingVectorEnv"]

FloatArray = NDArray[np.float64]


class LinearTrackingVectorEnv(
    TaskAttributes, VectorEnv[NDArray[np.float32], NDArray[np.float32], NDArray[Any]]
):
    """Native vector version of :class:`~gym_nntrack.envs.tracking.LinearTrackingEnv`.

    Parameters
    ----------
    num_envs : int
        Number of sub-environments.
    max_episode_steps : int or None
        Truncation after this many steps (the registered ids pass 500); None: never.
    **kwargs
        The arguments of :class:`LinearTrackingEnv` (``render_mode`` must be None).

    Notes
    -----
    - Autoreset: ``AutoresetMode.NEXT_STEP`` (Gymnasium 1.x default): the step after a
      sub-env terminated or truncated resets it, ignores its action and returns its reset
      observation with reward 0 and both flags False.
    - ``step`` returns Gymnasium vector infos: every key of the single env's info as an array
      with leading dimension ``num_envs`` plus the boolean mask ``"_key"`` (all True).
    - Batched attributes: ``xt`` ``(num_envs, n_xt)``, ``reference_requested`` and
      ``reference_applied`` ``(num_envs, n_r)``; :meth:`set_applied_reference` takes
      ``(num_envs, n_r)`` (or ``(n_r,)`` for all) and returns the observations.
    - Each new state equals ``loop.step(xt, clip(actions), reference_applied)`` of the batch
      exactly (without input saturation).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    #: the autoreset modes this env implements (``autoreset_mode`` argument)
    AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)

    def __init__(
        self,
        num_envs: int = 1,
        plant: Plant | None = None,
        k_xi: ArrayLike = 1.0,
        observation: ObservationMode = "state",
        a_max: ArrayLike = 1.0,
        reference_range: tuple[ArrayLike, ArrayLike] = (-0.2, 0.2),
        x0_range: ArrayLike = 0.5,
        xi0: ArrayLike = 0.0,
        setpoint_change_prob: float = 0.0,
        u_max: ArrayLike | None = None,
        state_bound: float = 10.0,
        q_y: float = 1.0,
        q_x: float = 0.1,
        rho: float = 0.001,
        termination_penalty: float = 0.0,
        reward: RewardKind = "negative_cost",
        reward_scale: float = 1.0,
        integrator_bound: float = float("inf"),
        x0_center: X0Center = "origin",
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError("LinearTrackingVectorEnv does not render; use the single env for frames")
        if max_episode_steps is not None and (
            not isinstance(max_episode_steps, int | np.integer) or max_episode_steps < 1
        ):
            raise ValueError(
                f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}"
            )
        modes = [m.value for m in self.AUTORESET_MODES]
        if autoreset_mode not in self.AUTORESET_MODES and autoreset_mode not in modes:
            raise ValueError(f"autoreset_mode must be one of {modes}, got {autoreset_mode!r}")
        mode = AutoresetMode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self._same_step = mode == AutoresetMode.SAME_STEP
        task = TrackingTask(
            plant, k_xi, observation, a_max, reference_range, x0_range, xi0,
            setpoint_change_prob, u_max, state_bound, q_y, q_x, rho, termination_penalty,
            reward, reward_scale, integrator_bound, x0_center,
        )  # fmt: skip
        self.task = task
        self.num_envs = int(num_envs)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.render_mode = None
        self.single_action_space = task.action_space()
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = task.observation_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        N = self.num_envs
        self._rows = np.arange(N)
        self._rngs: list[np.random.Generator] | None = None
        self._xt: FloatArray | None = None
        self._r_req = np.zeros((N, task.n_r))
        self._r_app = np.zeros((N, task.n_r))
        self._x_req = np.zeros((N, task.n_x))
        self._u = np.zeros((N, task.n_u))
        self._steps = np.zeros(N, dtype=np.int64)
        self._prev_done = np.zeros(N, dtype=np.bool_)
        self._coins: FloatArray | None = None
        self._cands: FloatArray | None = None
        self._ptr = np.zeros(N, dtype=np.int64)

    # ------------------------------------------------------------ attributes
    # ------------------------------------------------------------ references
    def _batch_reference(self, r: ArrayLike) -> FloatArray:
        arr = real_array(r, "reference")
        n_r = self.task.n_r
        if arr.ndim == 0 and n_r == 1:
            arr = arr.reshape(1)
        if arr.shape not in ((n_r,), (self.num_envs, n_r)):
            raise ValueError(
                f"reference must have shape ({self.num_envs}, {n_r}) or ({n_r},), got {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ValueError("reference contains NaN or inf")
        if arr.ndim == 2:  # (num_envs, n_r): a copy, no broadcast
            return arr.copy()
        return np.broadcast_to(arr, (self.num_envs, n_r)).copy()

    def set_applied_reference(self, r: ArrayLike) -> NDArray[np.float32]:
        """Set the applied references (the governor's ``r_hat``); return the observations.

        Raises
        ------
        ValueError
            On a shape other than ``(num_envs, n_r)`` / ``(n_r,)`` or non-finite values.
        """
        self._require_state()
        return self._apply_reference(self._batch_reference(r))

    def _apply_reference(self, r_app: FloatArray) -> NDArray[np.float32]:
        """:meth:`set_applied_reference` without validation, for a wrapper's own finite
        ``(num_envs, n_r)`` float64 array (kept, not copied)."""
        self._r_app = r_app
        return self.task.observe(self._require_state(), r_app)

    def set_requested_reference(self, r: ArrayLike) -> NDArray[np.float32]:
        """Set the requested references (and the applied ones to them); return the observations."""
        xt = self._require_state()
        r_req = self._batch_reference(r)
        self._r_req, self._r_app = r_req, r_req.copy()
        self._x_req = self.task.x_star(r_req)
        return self.task.observe(xt, self._r_app)

    # ------------------------------------------------------------------ API
    def _seed(self, seed: int | Sequence[int | None] | None) -> None:
        N = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * N
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(N)]
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"need {N} seeds, got {len(seeds)}")
        if self._rngs is None:
            self._rngs = [np_random(s)[0] for s in seeds]
        else:
            self._rngs = [
                rng if s is None else np_random(s)[0] for rng, s in zip(self._rngs, seeds, strict=True)
            ]

    def _draw_starts(self, idx: list[int]) -> tuple[FloatArray, FloatArray]:
        """Reset draws of sub-envs ``idx``, each in the single env's order (start, setpoint chunk)."""
        assert self._rngs is not None
        task, rngs = self.task, self._rngs
        chunks = self._coins is not None and self._cands is not None
        draws = []
        for i in idx:
            draws.append(task.draw_start(rngs[i]))
            if chunks:
                self._coins[i], self._cands[i] = task.sample_setpoints(rngs[i])  # type: ignore[index]
        if chunks:
            self._ptr[idx] = 0
        return task.start(np.array(draws))

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset all sub-envs; ``options`` as the single env (values ``(n,)`` or ``(num_envs, n)``)."""
        task = self.task
        N = self.num_envs
        if options:  # validate before anything changes
            task.apply_options(np.zeros((N, task.n_xt)), np.zeros((N, task.n_r)), options, batch=N)
        if isinstance(seed, int | np.integer):
            super().reset(seed=int(seed))  # VectorEnv.np_random / np_random_seed, like other vector envs
        self._seed(seed)
        if task.setpoint_change_prob > 0:
            self._coins = np.empty((N, SETPOINT_CHUNK))
            self._cands = np.empty((N, SETPOINT_CHUNK, task.n_r))
        xt0, r0 = self._draw_starts(list(range(N)))
        xt0, r0 = task.apply_options(xt0, r0, options, batch=N)
        xt0.flags.writeable = False
        self._xt = xt0
        self._r_req, self._r_app = r0, r0.copy()
        self._x_req = task.x_star(r0)
        self._u = np.zeros((N, task.n_u))
        self._steps[:] = 0
        self._prev_done[:] = False
        sat = np.zeros(N, dtype=np.bool_)
        return task.observe(xt0, self._r_app), self._infos(xt0, sat)

    def step(
        self, actions: ArrayLike
    ) -> tuple[
        NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]
    ]:
        """Step all sub-envs (next-step autoreset of those that ended in the previous step)."""
        xt = self._require_state()
        task = self.task
        N = self.num_envs
        if np.iscomplexobj(actions):
            raise ValueError("actions must be real, got complex values")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (N, task.n_u):
            raise ValueError(f"actions must have shape ({N}, {task.n_u}), got {a.shape}")
        prev_done = self._prev_done
        any_reset = bool(prev_done.any())
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            bad = ~finite & ~prev_done  # actions of sub-envs being reset are ignored, as in SyncVectorEnv
            if bad.any():
                raise ValueError(f"actions contain NaN or inf in sub-env(s) {np.flatnonzero(bad).tolist()}")
            a = np.where(finite[:, None], a, 0.0)
        a = task.clip_action(a)
        with np.errstate(over="ignore", invalid="ignore"):  # rows about to reset may hold inf/NaN
            xt_next, u, saturated, cost = task.transition(xt, a, self._r_app, self._r_req, self._x_req)
            terminated = task.terminated(xt_next)
        rewards = task.rewards(cost, terminated)
        steps = self._steps + 1
        if self.max_episode_steps is not None:
            truncated = steps >= self.max_episode_steps
        else:
            truncated = np.zeros(N, dtype=np.bool_)
        if task.u_max is None:
            saturated = np.zeros(N, dtype=np.bool_)
        if self._coins is not None:
            self._change_setpoints(~prev_done)
        if any_reset:
            idx = np.flatnonzero(prev_done)
            self._reset_rows(idx, xt_next, u, saturated, steps)
            rewards[idx] = 0.0
            terminated[idx] = False
            truncated[idx] = False
        done = terminated | truncated
        if self._same_step and done.any():
            return self._same_step_reset(xt_next, u, saturated, steps, rewards, terminated, truncated, done)
        xt_next.flags.writeable = False  # info["x"], info["xi"] are views of it
        self._xt = xt_next
        self._u = u
        self._steps = steps
        self._prev_done = done  # all False in SAME_STEP mode (ended rows returned above)
        obs = task.observe(xt_next, self._r_app)
        return obs, rewards, terminated, truncated, self._infos(xt_next, saturated)

    def _reset_rows(
        self,
        idx: NDArray[np.intp],
        xt_next: FloatArray,
        u: FloatArray,
        saturated: NDArray[np.bool_],
        steps: NDArray[np.int64],
    ) -> None:
        """Reset sub-envs ``idx`` in place: draw their starts (each from its own generator, in
        the single env's order), set their references and clear their input and step count."""
        xt0, r0 = self._draw_starts(idx.tolist())
        xt_next[idx] = xt0
        r_req, r_app, x_req = self._r_req.copy(), self._r_app.copy(), self._x_req.copy()
        r_req[idx] = r0
        r_app[idx] = r0
        x_req[idx] = self.task.x_star(r0)
        self._r_req, self._r_app, self._x_req = r_req, r_app, x_req
        u[idx] = 0.0
        saturated[idx] = False
        steps[idx] = 0

    def _same_step_reset(
        self,
        xt_next: FloatArray,
        u: FloatArray,
        saturated: NDArray[np.bool_],
        steps: NDArray[np.int64],
        rewards: NDArray[np.float64],
        terminated: NDArray[np.bool_],
        truncated: NDArray[np.bool_],
        done: NDArray[np.bool_],
    ) -> tuple[
        NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]
    ]:
        """``AutoresetMode.SAME_STEP``: the sub-envs that ended are reset within this step.

        As ``SyncVectorEnv(autoreset_mode=SAME_STEP)``: the returned observation and info of an
        ended sub-env are those of its reset; its last observation and info are in
        ``info["final_obs"]`` and ``info["final_info"]`` (masks ``"_final_obs"``, ``"_final_info"``);
        reward and flags are those of the ending step.
        """
        task = self.task
        final_obs = task.observe(xt_next, self._r_app)
        self._u = u
        final_info = self._infos(xt_next, saturated.copy())
        xt_next = xt_next.copy()
        u = u.copy()
        self._reset_rows(np.flatnonzero(done), xt_next, u, saturated, steps)
        xt_next.flags.writeable = False
        self._xt, self._u, self._steps = xt_next, u, steps
        obs = task.observe(xt_next, self._r_app)
        infos = self._infos(xt_next, saturated)
        obs_col = np.empty(self.num_envs, dtype=object)
        for i in np.flatnonzero(done).tolist():
            obs_col[i] = final_obs[i]
        infos["final_obs"], infos["_final_obs"] = obs_col, done.copy()
        infos["final_info"], infos["_final_info"] = final_info, done.copy()
        return obs, rewards, terminated, truncated, infos

    def _change_setpoints(self, active: NDArray[np.bool_]) -> None:
        """Consume one setpoint-change draw per active sub-env (refill used-up chunks)."""
        assert self._coins is not None and self._cands is not None and self._rngs is not None
        rows, ptr = self._rows, self._ptr
        change = active & (self._coins[rows, ptr] < self.task.setpoint_change_prob)
        if change.any():
            new = self._cands[rows, ptr][change]
            r_req = self._r_req.copy()
            r_req[change] = new
            r_app = self._r_app.copy()
            r_app[change] = new
            self._r_req, self._r_app = r_req, r_app
            self._x_req = self.task.x_star(r_req)
        ptr = ptr + active
        full = ptr == self._coins.shape[1]
        if full.any():
            for i in np.flatnonzero(full).tolist():
                self._coins[i], self._cands[i] = self.task.sample_setpoints(self._rngs[i])
            ptr[full] = 0
        self._ptr = ptr

    def _infos(self, xt: FloatArray, saturated: NDArray[np.bool_]) -> dict[str, Any]:
        info = self.task.info(xt, self._r_req.copy(), self._r_app.copy(), self._u, saturated)
        mask = np.ones(self.num_envs, dtype=np.bool_)
        out: dict[str, Any] = {}
        for key, value in info.items():
            out[key] = value
            out["_" + key] = mask.copy()
        return out
