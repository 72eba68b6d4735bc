"""The tracking task shared by the single and the vector env: configuration and step math.

One :class:`TrackingTask` holds the validated configuration of a tracking environment (plant,
integrator gain, action clip, reference distribution, reward weights, termination bound) and
the arithmetic of one step written for any leading batch shape, so that
:class:`~gym_nntrack.envs.tracking.LinearTrackingEnv` (shape ``(n,)``) and
:class:`~gym_nntrack.envs.vector.LinearTrackingVectorEnv` (shape ``(num_envs, n)``) share one
implementation of the paper's loop ``xt+ = At xt + Bt u~ + Br r`` (eq. G_tilde).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.model.loop import TrackingLoop, input_maps
from gym_nntrack.model.plant import Plant, as_plant, pendulum

__all__ = ["TrackingTask", "ObservationMode", "RewardKind", "X0Center", "REWARD_KINDS", "SETPOINT_CHUNK"]

FloatArray = NDArray[np.float64]
ObservationMode = Literal["state", "output_error"]
RewardKind = Literal["negative_cost", "exp_cost"]
X0Center = Literal["origin", "steady_state"]

#: Reward kinds: ``-cost`` (v0, Pendulum-v1 style) or ``exp(-cost / reward_scale)`` in (0, 1] (v1).
REWARD_KINDS: tuple[str, ...] = ("negative_cost", "exp_cost")

#: Number of setpoint-change draws taken from a sub-env's generator at once (reset and refill).
SETPOINT_CHUNK = 128

_OPTION_KEYS = ("x0", "xi0", "reference")


def _vector(
    value: ArrayLike, n: int, name: str, *, positive: bool = False, nonneg: bool = False
) -> FloatArray:
    """``value`` (scalar or ``(n,)``) as a finite read-only float64 vector of length ``n``."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {value!r}") from exc
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be positive, got {arr.tolist()}")
    if nonneg and np.any(arr < 0):
        raise ValueError(f"{name} must be nonnegative, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _weight(value: float, name: str) -> float:
    w = float(value)
    if not np.isfinite(w) or w < 0:
        raise ValueError(f"reward weight {name} must be a finite number >= 0, got {value!r}")
    return w


class TrackingTask:
    """Validated configuration and batched step arithmetic of a tracking environment.

    Parameters are those of :class:`~gym_nntrack.envs.tracking.LinearTrackingEnv` (see its
    docstring for their meaning).

    Raises
    ------
    gym_nntrack.model.loop.SingularSteadyStateError
        When the plant's steady-state matrix ``A_a`` is singular.
    ValueError
        On any malformed argument (shape, non-finite, sign, unknown observation mode).
    """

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
    ) -> None:
        if plant is None:
            plant = pendulum()
        plant = as_plant(plant)  # a Plant or a discrete control.StateSpace
        if observation not in ("state", "output_error"):
            raise ValueError(f"observation must be 'state' or 'output_error', got {observation!r}")
        self.plant = plant
        self.loop = TrackingLoop(plant, k_xi, integrator=True)  # raises on singular A_a, bad k_xi
        self.observation_mode: ObservationMode = observation
        n_x, n_r = plant.n_x, plant.n_r
        self.n_x, self.n_r, self.n_u, self.n_xt = n_x, n_r, plant.n_u, n_x + n_r
        self.Hx, self.Hr = input_maps(plant, "state_reference" if observation == "state" else "output_error")
        for arr in (self.Hx, self.Hr):
            arr.setflags(write=False)
        self.n_obs = self.Hx.shape[0]
        self.a_max = _vector(a_max, self.n_u, "a_max", positive=True)
        self.u_max = None if u_max is None else _vector(u_max, self.n_u, "u_max", positive=True)
        try:
            low, high = reference_range  # type: ignore[misc]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reference_range must be a pair (low, high), got {reference_range!r}") from exc
        self.reference_low = _vector(low, n_r, "reference_range low")
        self.reference_high = _vector(high, n_r, "reference_range high")
        if np.any(self.reference_low > self.reference_high):
            raise ValueError(
                f"reference_range needs low <= high, got {self.reference_low.tolist()} > "
                f"{self.reference_high.tolist()}"
            )
        self.x0_range = _vector(x0_range, n_x, "x0_range", nonneg=True)
        self.xi0 = _vector(xi0, n_r, "xi0")
        p = float(setpoint_change_prob)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"setpoint_change_prob must lie in [0, 1], got {setpoint_change_prob!r}")
        self.setpoint_change_prob = p
        bound = float(state_bound)
        if not bound > 0:  # also rejects NaN; inf means "only non-finite states terminate"
            raise ValueError(f"state_bound must be > 0, got {state_bound!r}")
        self.state_bound = bound
        self.q_y, self.q_x, self.rho = _weight(q_y, "q_y"), _weight(q_x, "q_x"), _weight(rho, "rho")
        self.termination_penalty = _weight(termination_penalty, "termination_penalty")
        if reward not in REWARD_KINDS:
            raise ValueError(f"reward must be one of {list(REWARD_KINDS)}, got {reward!r}")
        self.reward_kind: RewardKind = reward
        scale = float(reward_scale)
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"reward_scale must be a finite number > 0, got {reward_scale!r}")
        self.reward_scale = scale
        xi_bound = float(integrator_bound)
        if not xi_bound > 0:  # also rejects NaN; inf means no integrator bound (v0)
            raise ValueError(f"integrator_bound must be > 0, got {integrator_bound!r}")
        self.integrator_bound = xi_bound
        if x0_center not in ("origin", "steady_state"):
            raise ValueError(f"x0_center must be 'origin' or 'steady_state', got {x0_center!r}")
        self.x0_center: X0Center = x0_center

        # Precomputed views used every step (the transposes are the views loop.step uses).
        loop = self.loop
        self._AtT, self._BtT, self._BrT = loop.At.T, loop.Bt.T, loop.Br.T
        self._CT = plant.C.T
        self._KT = loop.k_xi.T
        assert loop.M is not None
        self._MT = loop.M.T
        self._wy = np.full(n_r, self.q_y)
        self._wx = np.full(n_x, self.q_x)
        self._wa = np.full(self.n_u, self.rho)
        self._neg_a_max = -self.a_max
        self._start_low = np.concatenate((-self.x0_range, self.reference_low))
        self._start_width = np.concatenate((self.x0_range, self.reference_high)) - self._start_low
        self._start_dim = n_x + n_r
        self._ones_xt = np.ones(n_x + n_r)
        self._neg_u_max = None if self.u_max is None else -self.u_max

    # ------------------------------------------------------------------ spaces
    def action_space(self) -> spaces.Box:
        """``Box(-a_max, a_max, (n_u,), float32)``: the NN part ``u~`` in plant-input units."""
        return spaces.Box(
            low=(-self.a_max).astype(np.float32), high=self.a_max.astype(np.float32), dtype=np.float32
        )

    def observation_space(self) -> spaces.Box:
        """Float32 Box of the controller input ``Hx x + Hr r``.

        Unbounded unless both ``state_bound`` and ``integrator_bound`` are finite. Then every
        non-terminal state has ``|x|_inf <= state_bound`` and ``|xi|_inf <= integrator_bound``,
        and one more step (the terminating one) reaches at most :meth:`state_reach` in
        ``|x_i|``; the ``x`` entries of a ``"state"`` observation are bounded by it (the
        reference entries stay unbounded: a wrapper may request any reference).
        """
        low = np.full(self.n_obs, -np.inf)
        if self.observation_mode == "state" and np.isfinite(self.state_bound * self.integrator_bound):
            low[: self.n_x] = -self.state_reach()
        low32 = low.astype(np.float32)
        # round the float32 bound outwards so that every float64 state inside rounds inside
        low32 = np.nextafter(low32, np.float32(-np.inf), dtype=np.float32)
        return spaces.Box(low=low32, high=-low32, dtype=np.float32)

    def state_reach(self) -> FloatArray:
        """Bound on ``|x_i|`` one step after a state with ``|x| <= state_bound``, ``|xi| <=
        integrator_bound`` and any action in the box (``|A| b + |B| (|k_xi| b_xi + a_max)``,
        row by row, rounded up by a relative 1e-12)."""
        plant = self.plant
        b = np.full(self.n_x, self.state_bound)
        u_bound = np.abs(self.loop.k_xi) @ np.full(self.n_r, self.integrator_bound) + self.a_max
        reach = np.abs(plant.A) @ b + np.abs(plant.B) @ u_bound
        return np.maximum(reach, b) * (1 + 1e-12)

    def rewards(self, cost: Any, terminated: Any) -> Any:
        """Rewards of the given costs (batched): ``-cost`` or ``exp(-cost / reward_scale)``,
        minus ``termination_penalty`` where ``terminated``."""
        if self.reward_kind == "exp_cost":
            out = np.exp(-np.asarray(cost) / self.reward_scale)
        else:
            out = -np.asarray(cost, dtype=np.float64)
        if self.termination_penalty:
            out = out - np.where(terminated, self.termination_penalty, 0.0)
        return out

    # ------------------------------------------------------------ step pieces
    def observe(self, xt: FloatArray, r_applied: FloatArray) -> NDArray[np.float32]:
        """Controller input ``w0 = Hx x + Hr r_applied`` as float32 (``[x, r]`` or ``r - y``)."""
        x = xt[..., : self.n_x]
        if self.observation_mode == "state":
            return np.concatenate((x, r_applied), axis=-1).astype(np.float32)
        return (r_applied - x @ self._CT).astype(np.float32)

    def x_star(self, r: FloatArray) -> FloatArray:
        """Steady plant state ``x*(r) = M r`` (paper eq. steady_state), the reward's target."""
        return r @ self._MT

    def clip_action(self, a: FloatArray) -> FloatArray:
        """``clip(a, -a_max, a_max)`` in float64 (the clip a certificate models as hardtanh)."""
        return np.minimum(np.maximum(a, self._neg_a_max), self.a_max)

    def transition(
        self, xt: FloatArray, a: FloatArray, r_applied: FloatArray, r_requested: FloatArray, x_req: FloatArray
    ) -> tuple[FloatArray, FloatArray, Any, Any]:
        """One step of the loop for clipped actions ``a`` (any leading batch shape).

        Returns ``(xt_next, u, saturated, cost)``: ``xt_next = At xt + Bt a + Br r_applied``
        computed exactly as :meth:`TrackingLoop.step`; ``u = k_xi xi + a`` the total plant input
        (after the optional saturation ``|u| <= u_max``, which then enters the plant as
        ``a_eff = u_sat - k_xi xi``); ``cost = q_y |r_req - y|^2 + q_x |x - x*(r_req)|^2 +
        rho |a|^2`` of the current state and action.
        """
        n_x = self.n_x
        x = xt[..., :n_x]
        e = r_requested - x @ self._CT
        d = x - x_req
        cost = (e * e) @ self._wy + (d * d) @ self._wx + (a * a) @ self._wa
        kxi = xt[..., n_x:] @ self._KT
        u = kxi + a
        saturated: Any = False
        if self.u_max is not None:
            u_sat = np.minimum(np.maximum(u, self._neg_u_max), self.u_max)
            saturated = (u_sat != u).any(axis=-1)
            if np.any(saturated):  # a_eff = u_sat - k_xi xi only where the saturation acted
                a = np.where(np.expand_dims(saturated, -1), u_sat - kxi, a)
            u = u_sat
        xt_next = xt @ self._AtT + a @ self._BtT + r_applied @ self._BrT
        return xt_next, u, saturated, cost

    def terminated(self, xt: FloatArray) -> Any:
        """True where the state is non-finite or ``max_i |x_i| > state_bound`` (batched)."""
        # 0 * entry is NaN exactly for inf/NaN entries, so the row sum is NaN iff the row is
        # non-finite (no overflow, unlike summing the entries; call under np.errstate(invalid=...)).
        out = np.isnan((xt * 0.0) @ self._ones_xt)
        bound = self.state_bound
        for j in range(self.n_x):  # column by column: faster than a reduction over a short axis
            out |= np.abs(xt[..., j]) > bound
        if self.integrator_bound < np.inf:
            for j in range(self.n_x, self.n_xt):
                out |= np.abs(xt[..., j]) > self.integrator_bound
        return out

    def info(
        self,
        xt: FloatArray,
        r_requested: FloatArray,
        r_applied: FloatArray,
        u: FloatArray,
        saturated: Any,
    ) -> dict[str, Any]:
        """The ``info`` dict of a step or reset (batched arrays for the vector env)."""
        x = xt[..., : self.n_x]
        y = x @ self._CT
        return {
            "x": x,
            "xi": xt[..., self.n_x :],
            "y": y,
            "u": u,
            "reference_requested": r_requested,
            "reference_applied": r_applied,
            "tracking_error": r_requested - y,
            "applied_tracking_error": r_applied - y,
            "input_saturated": saturated,
        }

    # --------------------------------------------------------------- sampling
    def draw_start(self, rng: np.random.Generator) -> FloatArray:
        """The generator draws of one reset: ``n_x + n_r`` standard uniforms (see :meth:`start`)."""
        return rng.random(self._start_dim)

    def start(self, uniforms: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Map reset draws (any leading batch shape) to ``(xt0, r0)``.

        ``x0 ~ c + U(-x0_range, x0_range)`` with ``c = 0`` (``x0_center="origin"``) or
        ``c = x*(r0)`` (``"steady_state"``), ``xi0`` fixed, ``r0 ~ U(reference_range)``: each entry
        is ``low + (high - low) * U`` with ``U ~ U[0, 1)``, computed elementwise, so a batch of
        draws gives bit for bit the starts of the single envs.
        """
        z = self._start_low + self._start_width * uniforms
        n_x = self.n_x
        xt0 = np.empty((*z.shape[:-1], self.n_xt))
        xt0[..., :n_x] = z[..., :n_x]
        if self.x0_center == "steady_state":
            xt0[..., :n_x] += self.x_star(z[..., n_x:])
        xt0[..., n_x:] = self.xi0
        return xt0, z[..., n_x:]

    def sample_setpoints(self, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """Draw the next :data:`SETPOINT_CHUNK` setpoint-change coins and candidate references."""
        coins = rng.random(SETPOINT_CHUNK)
        refs = rng.uniform(self.reference_low, self.reference_high, size=(SETPOINT_CHUNK, self.n_r))
        return coins, refs

    def apply_options(
        self, xt0: FloatArray, r0: FloatArray, options: dict[str, Any] | None, batch: int | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Override a drawn start with ``options`` keys ``x0``, ``xi0``, ``reference`` (validated).

        With ``batch`` set (vector env), each value may have the single-env shape (broadcast to
        all sub-envs) or a leading ``batch`` dimension.
        """
        if not options:
            return xt0, r0
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict, got {type(options).__name__}")
        unknown = sorted(set(options) - set(_OPTION_KEYS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; known: {list(_OPTION_KEYS)}")
        xt0 = xt0.copy()
        n_x = self.n_x
        if "x0" in options:
            xt0[..., :n_x] = self._option(options["x0"], n_x, "x0", batch)
        if "xi0" in options:
            xt0[..., n_x:] = self._option(options["xi0"], self.n_r, "xi0", batch)
        if "reference" in options:
            r0 = np.broadcast_to(self._option(options["reference"], self.n_r, "reference", batch), r0.shape)
            r0 = r0.copy()
        return xt0, r0

    @staticmethod
    def _option(value: Any, n: int, name: str, batch: int | None) -> FloatArray:
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reset option {name!r} must be numeric, got {value!r}") from exc
        if arr.ndim == 0 and n == 1:
            arr = arr.reshape(1)
        ok = arr.shape == (n,) or (batch is not None and arr.shape == (batch, n))
        if not ok:
            want = f"({n},)" if batch is None else f"({n},) or ({batch}, {n})"
            raise ValueError(f"reset option {name!r} must have shape {want}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"reset option {name!r} contains NaN or inf")
        return arr

    def spec_summary(self) -> dict[str, Any]:
        """Plain-Python description (for reprs, logs and certificates)."""
        return {
            "observation": self.observation_mode,
            "a_max": self.a_max.tolist(),
            "u_max": None if self.u_max is None else self.u_max.tolist(),
            "input_saturation": self.u_max is not None,
            "state_bound": self.state_bound,
            "reward_weights": {"q_y": self.q_y, "q_x": self.q_x, "rho": self.rho},
            "termination_penalty": self.termination_penalty,
            "reward": self.reward_kind,
            "reward_scale": self.reward_scale,
            "integrator_bound": self.integrator_bound,
            "x0_center": self.x0_center,
        }


class TaskAttributes:
    """The attributes both envs expose from their :class:`TrackingTask` and state arrays.

    A certificate (and the reference governor) reads from these what the policy sees and
    what the loop does: plant, loop, ``k_xi``, action clip, saturation, observation maps.
    Subclasses set ``task``, ``_xt`` (``None`` before ``reset``), ``_r_req`` and ``_r_app``;
    the state and reference properties are copies (single env: ``(n,)``, vector env:
    ``(num_envs, n)``).
    """

    task: TrackingTask
    _xt: FloatArray | None
    _r_req: FloatArray
    _r_app: FloatArray

    @property
    def plant(self) -> Plant:
        """The plant."""
        return self.task.plant

    @property
    def loop(self) -> TrackingLoop:
        """The tracking loop whose ``step`` the env reproduces exactly."""
        return self.task.loop

    @property
    def k_xi(self) -> FloatArray:
        """Integrator gain ``(n_r, n_r)``."""
        return self.task.loop.k_xi

    @property
    def a_max(self) -> FloatArray:
        """Action clip bound ``(n_u,)``."""
        return self.task.a_max

    @property
    def u_max(self) -> FloatArray | None:
        """Plant input saturation ``(n_u,)`` or None (off, the default)."""
        return self.task.u_max

    @property
    def Hx(self) -> FloatArray:
        """Observation map of the plant state: ``obs = Hx x + Hr r_applied``."""
        return self.task.Hx

    @property
    def Hr(self) -> FloatArray:
        """Observation map of the applied reference."""
        return self.task.Hr

    @property
    def observation_mode(self) -> ObservationMode:
        """``"state"`` or ``"output_error"``."""
        return self.task.observation_mode

    @property
    def xt(self) -> FloatArray:
        """Copy of the augmented state ``[x; xi]``."""
        return self._require_state().copy()

    @property
    def reference_requested(self) -> FloatArray:
        """Copy of the requested reference."""
        return self._r_req.copy()

    @property
    def reference_applied(self) -> FloatArray:
        """Copy of the applied reference (in the loop and the observation)."""
        return self._r_app.copy()

    def _require_state(self) -> FloatArray:
        if self._xt is None:
            raise RuntimeError("call reset() before step() or reading the state")
        return self._xt
