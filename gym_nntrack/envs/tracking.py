"""``LinearTrackingEnv``: a Gymnasium env of the paper's tracking loop (plant + integrator + NN).

The action is the NN part ``u~ = kappa(x, r)`` of the plant input, the env adds the integrator
part: ``u = k_xi xi + u~`` (paper eq. G_tilde, ``xt+ = At xt + Bt u~ + Br r``).
"""

from __future__ import annotations

from math import exp, isfinite
from operator import add, mul, sub
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.envs.task import ObservationMode, RewardKind, TaskAttributes, TrackingTask, X0Center
from gym_nntrack.model.plant import Plant

__all__ = ["LinearTrackingEnv"]

FloatArray = NDArray[np.float64]


class LinearTrackingEnv(TaskAttributes, gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """Offset-free setpoint tracking of a linear plant with an integrator (Pauli et al. 2021).

    ## Description

    A discrete-time LTI plant ``x+ = A x + B u, y = C x`` (default: the paper's linearised
    inverted pendulum with the errata of docs/design.md section 1, ``x = [theta, theta_dot]``,
    ``y = theta``, Ts = 0.02 s) is driven by ``u = k_xi xi + u~``, where ``xi`` is the integrator
    ``xi+ = xi + r - y`` and ``u~`` is the agent's action (the paper's NN output ``kappa``).
    With the augmented state ``xt = [x; xi]`` one step is exactly the paper's loop

        xt+ = At xt + Bt u~ + Br r,  At = [[A, B k_xi], [-C, I]], Bt = [[B], [0]], Br = [[0], [I]]

    (``gym_nntrack.model.loop.TrackingLoop.step``). A controller that keeps the loop stable tracks any
    constant reference without offset (the integrator removes it), which is what the paper's
    LMI certificates prove for an NN policy.

    Two references are kept: the *requested* one (the task, drawn from ``reference_range``) and
    the *applied* one (the one in the loop and in the observation). They are equal unless a
    wrapper - e.g. the reference governor - sets the applied one with
    :meth:`set_applied_reference`. Whenever the requested reference changes (reset, a setpoint
    change, :meth:`set_requested_reference`) the applied one is reset to it.

    ## Action Space

    ``Box(-a_max, a_max, (n_u,), float32)``: ``u~`` in plant-input units (N m for the
    pendulum), no hidden scaling. Like ``Pendulum-v1`` the env clips the action to the box (in
    float64, with the float64 ``a_max``); a certificate models that clip as a hardtanh layer
    (``Network.with_output_clip``). NaN/inf or wrong-shape actions raise ``ValueError`` and
    leave the state untouched.

    ## Observation Space

    Exactly the controller input ``w0 = Hx x + Hr r_applied`` (float32), with ``Hx, Hr`` on the
    unwrapped env (``gym_nntrack.model.loop.input_maps``). The Box is unbounded, except where the
    termination bounds imply a bound: with finite ``state_bound`` and ``integrator_bound`` (v1),
    the ``x`` entries of the ``"state"`` observation lie within ``TrackingTask.state_reach()``
    (one step from the bounds with any clipped action; the terminal observation included).

    | observation      | vector            | size      | input_maps mode     |
    |------------------|-------------------|-----------|---------------------|
    | `"state"`        | `[x, r_applied]`  | n_x + n_r | `"state_reference"` |
    | `"output_error"` | `r_applied - y`   | n_r       | `"output_error"`    |

    The integrator state ``xi`` is not observed (the paper's ``kappa`` does not take it).

    ## Rewards

    A quadratic tracking cost of the current state and action,

        cost = q_y |r_req - y|^2 + q_x |x - x*(r_req)|^2 + rho |u~|^2,

    with ``x*(r) = M r`` the offset-free steady state (``TrackingLoop.M``; ``[r, 0]`` for the
    pendulum), defaults ``q_y = 1``, ``q_x = 0.1``, ``rho = 0.001`` (Pendulum-v1's weights),
    gives the reward

    - ``reward="negative_cost"`` (v0): ``-cost``, as ``Pendulum-v1``. Every step costs, so an
      episode that ends early collects *less* cost: this reward pays for falling.
    - ``reward="exp_cost"`` (v1): ``exp(-cost / reward_scale)``, in ``(0, 1]``, 1 exactly at
      the steady state with zero action. **Property:** every step alive earns ``> 0`` and an
      ended episode earns nothing more, so for any trajectory, ending it at step ``t`` never
      returns more than continuing it (tested on random trajectories).

    On the terminating step ``termination_penalty`` (default 0) is subtracted as well.

    ## Starting State

    ``x0 = c + U(-x0_range, x0_range)^n_x`` with ``c = 0`` (``x0_center="origin"``, v0; default
    range 0.5, the paper's training distribution) or ``c = x*(r)`` (``"steady_state"``, v1),
    ``xi0 = 0`` (argument ``xi0``), reference ``r ~ U(reference_range)`` (default
    ``[-0.2, 0.2]``, the paper's certified range). ``reset(options=...)`` overrides any of
    ``"x0"`` (shape ``(n_x,)``), ``"xi0"`` (``(n_r,)``) and ``"reference"`` (``(n_r,)``); values
    are validated (shape, finite) before anything changes. The reference is piecewise constant:
    fixed per episode by default, or with ``setpoint_change_prob = p > 0`` a new requested
    reference is drawn from ``reference_range`` after each step with probability ``p``.

    ## Episode Truncation/Termination

    Terminated when the new state is non-finite, ``max_i |x_i| > state_bound`` (default 10, on
    the plant state ``x``) or ``max_i |xi_i| > integrator_bound`` (default inf: off). The
    registered ids truncate after 500 steps (``TimeLimit``).

    ## Info

    ``x``, ``xi``, ``y`` (of the new state), ``u`` (total plant input of this step, after the
    optional saturation; zeros after reset), ``reference_requested``, ``reference_applied``,
    ``tracking_error = reference_requested - y``, ``applied_tracking_error = reference_applied
    - y``, ``input_saturated`` (whether ``|u| <= u_max`` clipped the input this step).

    ## Arguments

    - `plant`: a :class:`gym_nntrack.Plant` (default ``pendulum()``); ``n_u = n_r`` and a
      non-singular steady-state matrix are required (``SingularSteadyStateError`` otherwise).
    - `k_xi`: integrator gain, scalar or ``(n_r, n_r)`` invertible (default 1).
    - `observation`: ``"state"`` or ``"output_error"``.
    - `a_max`: action bound, scalar or ``(n_u,)`` (default 1).
    - `reference_range`: ``(low, high)``, scalars or ``(n_r,)`` arrays.
    - `x0_range`: half-width of the initial-state box, scalar or ``(n_x,)``.
    - `xi0`: initial integrator state, scalar or ``(n_r,)`` (default 0).
    - `setpoint_change_prob`: per-step probability of a new requested reference (default 0).
    - `u_max`: optional plant input saturation ``|u| <= u_max`` (default None = off; the
      certificates assume no plant saturation, so when on, ``env.unwrapped.u_max`` is set and
      ``info["input_saturated"]`` reports it).
    - `state_bound`: termination bound on ``max_i |x_i|`` (``inf``: only non-finite states).
    - `q_y`, `q_x`, `rho`, `termination_penalty`: reward weights above.
    - `reward`: ``"negative_cost"`` or ``"exp_cost"``; `reward_scale`: the cost scale of
      ``"exp_cost"`` (default 1).
    - `integrator_bound`: termination bound on ``max_i |xi_i|`` (default inf).
    - `x0_center`: ``"origin"`` or ``"steady_state"``: the centre of the start box.
    - `render_mode`: ``None`` or ``"rgb_array"`` (matplotlib Agg drawing of the pendulum angle
      ``y`` and the reference angles; headless).

    ## Version History

    - v1 (``gym_nntrack/PendulumTracking-v1``, ``PendulumTrackingError-v1``; the RL task,
      ``gym_nntrack.envs.V1_KWARGS``): ``reward="exp_cost"`` with ``reward_scale=0.1``;
      starts ``x0 = x*(r) + U(-0.1, 0.1)^2``; ``state_bound=3``, ``integrator_bound=5``, so the
      observation space is bounded. How they were chosen (measured, ``benchmarks/results_rl.md``):
      the v0 reward pays for falling; from v0's starts ``U(-0.5, 0.5)^2`` the MPC expert (the
      shipped network's teacher, acting as ``kappa``) falls in 37 of 60 episodes and still in 4
      of 60 from ``U(-0.1, 0.1)^2``: with ``k_xi = 1`` the integrator adds ``r - y`` to the input
      every step, winds up during a large initial error and topples the pendulum. Around the
      steady state it converged in every episode: 200 of 200 from ``x*(r) + U(-0.1, 0.1)^2``
      and 200 of 200 from ``x*(r) + U(-0.2, 0.2)^2`` (``x0_range=0.2``, an option; PPO needs
      about three times the steps there), with ``max |x| = (0.42, 1.20)`` and ``max |xi| = 1.72``
      on the wider box; the bounds are 2.5 times those.
    - v0: the paper's setting (reward ``-cost``, ``x0 ~ U(-0.5, 0.5)^2``, bound 10 on ``x``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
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
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        task = TrackingTask(
            plant, k_xi, observation, a_max, reference_range, x0_range, xi0,
            setpoint_change_prob, u_max, state_bound, q_y, q_x, rho, termination_penalty,
            reward, reward_scale, integrator_bound, x0_center,
        )  # fmt: skip
        self.task = task
        self.render_mode = render_mode
        self.action_space = task.action_space()
        self.observation_space = task.observation_space()
        self._a_shape = (task.n_u,)
        self._n_x, self._n_r = task.n_x, task.n_r
        self._state_obs = task.observation_mode == "state"
        # Plain-float copies for the per-step bookkeeping (small dimensions: cheaper than numpy).
        self._C_rows = task.plant.C.tolist()
        self._K_rows = task.loop.k_xi.tolist()
        self._a_lo, self._a_hi = (-task.a_max).tolist(), task.a_max.tolist()
        self._u_lo = None if task.u_max is None else (-task.u_max).tolist()
        self._u_hi = None if task.u_max is None else task.u_max.tolist()
        self._bt_col = task.loop.Bt[:, 0].copy() if task.n_u == 1 else None
        self._br_l = task.loop.Br[:, 0].tolist() if task.n_r == 1 else None
        self._AtT = task._AtT  # the view loop.step multiplies with
        self._q_y, self._q_x, self._rho, self._bound = task.q_y, task.q_x, task.rho, task.state_bound
        self._xi_bound = task.integrator_bound if task.integrator_bound < float("inf") else None
        self._exp_reward = task.reward_kind == "exp_cost"
        self._xt: FloatArray | None = None
        self._u = np.zeros(task.n_u)
        self._state_cost = 0.0
        self._kxi_l = [0.0] * task.n_r
        self._r_req_xs: FloatArray | None = None  # the r_req that _xs_l = x*(r_req) belongs to
        self._x_l: list[float] = []
        self._y_l: list[float] = []
        self._set_references(np.zeros(task.n_r), np.zeros(task.n_r))
        self._coins: FloatArray | None = None
        self._cands: FloatArray | None = None
        self._ptr = 0
        self._renderer: Any = None

    # ------------------------------------------------------------ references
    def set_applied_reference(self, r: ArrayLike) -> NDArray[np.float32]:
        """Set the reference applied from the next step on; return the matching observation.

        This is how a wrapper (the reference governor) feeds its ``r_hat``. The requested
        reference is unchanged; the next change of the requested reference resets it.

        Raises
        ------
        ValueError
            When ``r`` does not have shape ``(n_r,)`` or is not finite (nothing changes).
        """
        self._require_state()
        return self._apply_reference(self._reference(r))

    def float_view(self) -> tuple[list[float], list[float], list[float]]:
        """``(xt, reference_requested, reference_applied)`` as fresh lists of Python floats.

        The same values as :attr:`xt`, :attr:`reference_requested` and
        :attr:`reference_applied`, read from the same arrays (so a subclass that sets ``_xt``
        after the base step is seen), without three array copies: the per-step read of the
        reference governor's wrapper (docs/design.md section 4).

        Raises
        ------
        RuntimeError
            Before the first ``reset``.
        """
        return self._require_state().tolist(), self._r_req.tolist(), self._r_app.tolist()

    def _apply_reference(self, r_app: FloatArray) -> NDArray[np.float32]:
        """:meth:`set_applied_reference` without validation, for a wrapper's own ``(n_r,)`` float64
        array (``self._r_req`` itself: apply the request); the array is kept, not copied."""
        self._set_references(self._r_req, r_app)
        e_app = self._r_app_l if self._state_obs else list(map(sub, self._r_app_l, self._y_l))
        return np.array(self._x_l + e_app if self._state_obs else e_app, dtype=np.float32)

    def set_requested_reference(self, r: ArrayLike) -> NDArray[np.float32]:
        """Set the requested reference (and the applied one to it); return the observation."""
        xt = self._require_state()
        r_req = self._reference(r)
        self._set_references(r_req, r_req)
        return self._observe(xt)[0]

    def _reference(self, r: ArrayLike) -> FloatArray:
        """A validated copy of one reference ``(n_r,)`` (``TrackingLoop.reference`` plus no batch)."""
        if (  # a finite float64 (n_r,) array (a governor's r_hat): the same checks, without array calls
            type(r) is np.ndarray
            and r.dtype == np.float64
            and r.shape == (self._n_r,)
            and all(map(isfinite, r.tolist()))
        ):
            return r.copy()
        arr = self.task.loop.reference(r)
        if arr.ndim != 1:
            raise ValueError(f"reference must have shape ({self.task.n_r},), got {arr.shape}")
        return arr.copy()

    def _set_references(self, r_req: FloatArray, r_app: FloatArray) -> None:
        task = self.task
        self._r_req, self._r_app = r_req, r_app
        self._r_req_l = r_req.tolist()
        if r_req is not self._r_req_xs:  # x*(r_req) changes only with the requested reference
            self._xs_l = task.x_star(r_req).tolist()
            self._r_req_xs = r_req
        self._r_app_l = self._r_req_l if r_app is r_req else r_app.tolist()
        # the Br r term of loop.step, constant while r_app is; n_r = 1: the products r_0 Br[j, 0]
        # added to 0.0, bit for bit what the matrix product's sums give (signed zeros included)
        br = self._br_l
        if br is None:
            self._rBr = r_app @ task._BrT
        else:
            r0 = self._r_app_l[0]
            self._rBr = np.array([0.0 + r0 * b for b in br])

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Draw (or take from ``options``) the initial state and reference; see class docstring."""
        super().reset(seed=seed)
        task = self.task
        xt0, r0 = task.start(task.draw_start(self.np_random))
        coins = cands = None
        if task.setpoint_change_prob > 0:
            coins, cands = task.sample_setpoints(self.np_random)
        xt0, r0 = task.apply_options(xt0, r0, options)  # validates before any state changes
        xt0.flags.writeable = False
        self._coins, self._cands, self._ptr = coins, cands, 0
        self._xt = xt0
        self._set_references(r0, r0)
        self._u = np.zeros(task.n_u)
        obs, info = self._observe(xt0)
        info["u"] = self._u
        info["input_saturated"] = False
        return obs, info

    def step(self, action: ArrayLike) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Clip ``action``, apply ``u = k_xi xi + u~`` and advance the loop by one step.

        The new state equals ``self.loop.step(xt, clip(action), reference_applied)`` exactly
        (without input saturation).
        """
        xt = self._xt
        if xt is None:
            raise RuntimeError("call reset() before step()")
        if type(action) is not np.ndarray or action.dtype.kind != "f":
            if np.iscomplexobj(action):
                raise ValueError(f"action must be real, got complex values {action!r}")
            try:
                action = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"action must be numeric with shape {self._a_shape}, got {action!r}"
                ) from exc
        if action.shape != self._a_shape:
            raise ValueError(f"action must have shape {self._a_shape}, got {action.shape}")
        al = action.tolist()  # exact float64 values of float16/32/64 entries
        if not all(map(isfinite, al)):
            raise ValueError(f"action contains NaN or inf: {al}")
        task = self.task
        al = list(map(min, map(max, al, self._a_lo), self._a_hi))  # clip (no NaN here)
        cost = self._state_cost + self._rho * sum(map(mul, al, al))
        reward = exp(-cost / task.reward_scale) if self._exp_reward else -cost
        ul = list(map(add, self._kxi_l, al))
        saturated = False
        if self._u_lo is not None:
            u_sat = list(map(min, map(max, ul, self._u_lo), self._u_hi))
            if u_sat != ul:
                saturated = True
                al = list(map(sub, u_sat, self._kxi_l))  # a_eff = u_sat - k_xi xi
                ul = u_sat
        if self._bt_col is not None:  # n_u = 1: a @ Bt.T is the single product a_0 * Bt[:, 0]
            xt_next = xt @ self._AtT + al[0] * self._bt_col + self._rBr
        else:
            xt_next = xt @ self._AtT + np.array(al) @ task._BtT + self._rBr
        xt_next.flags.writeable = False  # info["x"], info["xi"] are views of it
        self._xt = xt_next
        self._u = u = np.array(ul)
        xl = xt_next.tolist()
        terminated = not all(map(isfinite, xl)) or max(map(abs, xl[: self._n_x])) > self._bound
        if self._xi_bound is not None and not terminated:
            terminated = max(map(abs, xl[self._n_x :])) > self._xi_bound
        if terminated:
            reward -= task.termination_penalty
        if self._coins is not None:
            self._maybe_change_setpoint()
        obs, info = self._observe(xt_next, xl)
        info["u"] = u
        info["input_saturated"] = saturated
        return obs, reward, terminated, False, info

    def _observe(
        self, xt: FloatArray, xl: list[float] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Observation and info of state ``xt``; caches the state's cost and ``k_xi xi``."""
        n_x = self._n_x
        if xl is None:
            xl = xt.tolist()
        x_l = xl[:n_x]
        y = [sum(map(mul, row, x_l)) for row in self._C_rows]
        self._x_l, self._y_l = x_l, y
        r_req, r_app = self._r_req_l, self._r_app_l
        e_req = list(map(sub, r_req, y))
        e_app = e_req if r_app is r_req else list(map(sub, r_app, y))
        d = list(map(sub, x_l, self._xs_l))
        self._state_cost = self._q_y * sum(map(mul, e_req, e_req)) + self._q_x * sum(map(mul, d, d))
        self._kxi_l = [sum(map(mul, row, xl[n_x:])) for row in self._K_rows]
        obs = np.array(x_l + r_app if self._state_obs else e_app, dtype=np.float32)
        array = np.array  # fresh arrays on every call (no object shared between calls)
        info = {
            "x": xt[:n_x],  # read-only views of the (read-only) state
            "xi": xt[n_x:],
            "y": array(y),
            "u": self._u,
            "reference_requested": array(r_req),
            "reference_applied": array(r_app),
            "tracking_error": array(e_req),
            "applied_tracking_error": array(e_app),
            "input_saturated": False,
        }
        return obs, info

    def _maybe_change_setpoint(self) -> None:
        """Consume one setpoint-change draw (refilling the chunk from ``np_random`` when used up)."""
        assert self._coins is not None and self._cands is not None
        i = self._ptr
        if self._coins[i] < self.task.setpoint_change_prob:
            r_req = self._cands[i].copy()
            self._set_references(r_req, r_req)
        i += 1
        if i == len(self._coins):
            self._coins, self._cands = self.task.sample_setpoints(self.np_random)
            i = 0
        self._ptr = i

    def render(self) -> NDArray[np.uint8] | None:
        """``rgb_array``: the pendulum at angle ``y`` with the requested/applied reference angles."""
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; use render_mode='rgb_array'")
            return None
        from gym_nntrack.envs.rendering import TrackingRenderer

        xt = self._require_state()
        if self._renderer is None:
            self._renderer = TrackingRenderer(self.task.n_r)
        y = xt[: self.task.n_x] @ self.task._CT
        return self._renderer.draw(y, self._r_req, self._r_app, self._u)

    def close(self) -> None:
        """Release the matplotlib figure, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # figures are recreated on demand
        return state
