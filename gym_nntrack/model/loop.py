"""The tracking loop: plant + integrator + NN controller (paper eq. G_tilde, steady_state).

Integrator ``xi+ = xi + r - y``, plant input ``u = k_xi xi + kappa(x, r)``. With the
augmented state ``xt = [x; xi]``::

    At = [[A, B k_xi], [-C, I]],  Bt = [[B], [0]],  Br = [[0], [I]]
    xt+ = At xt + Bt kappa + Br r

Steady state: ``[x*; u*] = A_a^{-1} [0; r]`` with ``A_a = [[A - I, B], [C, 0]]``, so
``x* = M r``, ``u* = M_u r`` and ``xi* = k_xi^{-1} (u* - kappa(x*, r))``. For a network
controller, :class:`SteadyStateMap` is the one evaluation of ``xt*(r)``: the loop's
:meth:`TrackingLoop.steady_state` / :meth:`TrackingLoop.xt_star`, the certificate's level
(:class:`gym_nntrack.governor.level.LevelFunction` extends it) and the reference governor all
run it (issue 13 item 2).

The regulation variant (``integrator=False``, Yin et al.'s setting) has ``xt = x``,
``At = A``, ``Bt = B``, ``Br = 0`` and the equilibrium of ``x+ = A x + B kappa(x, r)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, as_matrix, as_plant
from gym_nntrack.model.steady_state import SteadyState, SteadyStateMap

__all__ = [
    "TrackingLoop",
    "SteadyState",
    "SteadyStateMap",
    "SingularSteadyStateError",
    "NoEquilibriumError",
    "input_maps",
    "integral_lqr",
    "InputMode",
]

FloatArray = NDArray[np.float64]
InputMode = Literal["state", "state_reference", "output_error"]
Controller = Callable[[FloatArray, FloatArray], FloatArray]


class SingularSteadyStateError(ValueError):
    """``A_a = [[A - I, B], [C, 0]]`` is singular: no offset-free steady state exists."""


class NoEquilibriumError(ValueError):
    """No equilibrium of the regulation loop ``x+ = A x + B kappa(x)`` was found."""


def input_maps(plant: Plant, mode: InputMode) -> tuple[FloatArray, FloatArray]:
    """Input maps ``(Hx, Hr)`` with ``w0 = Hx x + Hr r`` for the usual observation modes.

    Parameters
    ----------
    plant : Plant
    mode : {"state", "state_reference", "output_error"}
        ``"state"``: ``w0 = x`` (the paper's state feedback, ``Hx = I``, ``Hr = 0``);
        ``"state_reference"``: ``w0 = [x; r]`` (the state-feedback env's observation);
        ``"output_error"``: ``w0 = r - y`` (``Hx = -C``, ``Hr = I``).
    """
    plant = as_plant(plant)
    n_x, n_r = plant.n_x, plant.n_r
    if mode == "state":
        return np.eye(n_x), np.zeros((n_x, n_r))
    if mode == "state_reference":
        return (
            np.vstack([np.eye(n_x), np.zeros((n_r, n_x))]),
            np.vstack([np.zeros((n_x, n_r)), np.eye(n_r)]),
        )
    if mode == "output_error":
        return -plant.C.copy(), np.eye(n_r)
    raise ValueError(f"unknown input mode {mode!r}; use 'state', 'state_reference' or 'output_error'")


def integral_lqr(plant: Plant, Q: ArrayLike, R: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """LQR with integral action for the tracking loop: ``u = -Kx x + k_xi xi``.

    ``control.dlqr`` on the loop's augmented state ``[x; xi]`` with ``xi+ = xi - C x`` (the
    integrator of paper eq. (3) at ``r = 0``), i.e. ``A_aug = [[A, 0], [-C, I]]``,
    ``B_aug = [B; 0]``. The result is a baseline (and an imitation teacher): the loop's
    integrator gain ``k_xi`` and the state-feedback controller ``kappa(x, r) = -Kx x`` (or
    ``-Kx (x - M r)`` for zero-offset transients), which a network can represent exactly.

    Parameters
    ----------
    plant : Plant
    Q : (n_x + n_r, n_x + n_r) array
        State weight on ``[x; xi]``.
    R : (n_u, n_u) array
        Input weight.

    Returns
    -------
    Kx : (n_u, n_x) array
    k_xi : (n_u, n_r) array
        Pass it as ``TrackingLoop(plant, k_xi)`` / the env's ``k_xi``.
    """
    import control

    plant = as_plant(plant)
    n_x, n_r, n_u = plant.n_x, plant.n_r, plant.n_u
    A = np.block([[plant.A, np.zeros((n_x, n_r))], [-plant.C, np.eye(n_r)]])
    B = np.vstack([plant.B, np.zeros((n_r, n_u))])
    K, _, _ = control.dlqr(A, B, np.asarray(Q, dtype=np.float64), np.asarray(R, dtype=np.float64))
    K = np.asarray(K, dtype=np.float64)
    return K[:, :n_x].copy(), -K[:, n_x:].copy()


def real_array(x: ArrayLike, name: str) -> FloatArray:
    """``x`` as a float64 array; complex values are refused (numpy's conversion would drop the
    imaginary part with only a warning)."""
    if np.iscomplexobj(x):
        raise ValueError(f"{name} must be real, got complex values")
    return np.asarray(x, dtype=np.float64)


class TrackingLoop:
    """Linear plant, integrator with gain ``k_xi`` and the NN input (paper eq. G_tilde).

    Parameters
    ----------
    plant : Plant
    k_xi : float or (n_r, n_r) array
        Integrator gain (invertible). Ignored when ``integrator=False``.
    integrator : bool
        ``False`` gives the regulation loop without integrator.

    Raises
    ------
    SingularSteadyStateError
        With the integrator, when ``A_a`` is singular (e.g. the paper's printed
        ``C = [0 1]``).
    ValueError
        When ``k_xi`` has the wrong shape, is not finite or is singular.
    """

    def __init__(self, plant: Plant, k_xi: ArrayLike = 1.0, integrator: bool = True) -> None:
        plant = as_plant(plant)  # a Plant or a discrete control.StateSpace
        self.plant = plant
        self.integrator = bool(integrator)
        n_x, n_r = plant.n_x, plant.n_r
        K = np.asarray(k_xi, dtype=np.float64)
        if K.ndim == 0:
            K = K * np.eye(n_r)
        K = as_matrix(K, "k_xi")
        if K.shape != (n_r, n_r):
            raise ValueError(f"k_xi must be a scalar or {n_r}x{n_r}, got shape {K.shape}")
        if self.integrator and np.linalg.cond(K) > 1e12:
            raise ValueError("k_xi must be invertible (offset-free tracking needs it)")
        K.setflags(write=False)
        self.k_xi: FloatArray = K
        A, B, C = plant.A, plant.B, plant.C
        Aa = np.block([[A - np.eye(n_x), B], [C, np.zeros((n_r, n_r))]])
        self.Aa: FloatArray = Aa
        cond = np.linalg.cond(Aa)
        self._aa_singular = not np.isfinite(cond) or cond > 1e12
        if self._aa_singular:
            if self.integrator:
                raise SingularSteadyStateError(
                    "the steady-state matrix A_a = [[A - I, B], [C, 0]] is singular "
                    f"(condition number {cond:.3g}): no reference can be tracked offset-free "
                    "(the paper's printed output C = [0 1] does this; the angle output is C = [1 0])"
                )
            self.M = self.M_u = None
        else:
            sol = np.linalg.solve(Aa, np.vstack([np.zeros((n_x, n_r)), np.eye(n_r)]))
            self.M: FloatArray | None = sol[:n_x]
            self.M_u: FloatArray | None = sol[n_x:]
        if self.integrator:
            self.At: FloatArray = np.block([[A, B @ K], [-C, np.eye(n_r)]])
            self.Bt: FloatArray = np.vstack([B, np.zeros((n_r, n_r))])
            self.Br: FloatArray = np.vstack([np.zeros((n_x, n_r)), np.eye(n_r)])
            self.Ct: FloatArray = np.hstack([C, np.zeros((n_r, n_r))])
        else:
            self.At, self.Bt = A.copy(), B.copy()
            self.Br = np.zeros((n_x, n_r))
            self.Ct = C.copy()
        for arr in (self.Aa, self.At, self.Bt, self.Br, self.Ct):
            arr.setflags(write=False)

    @property
    def n_x(self) -> int:
        """Plant states."""
        return self.plant.n_x

    @property
    def n_r(self) -> int:
        """Reference (= input) dimension."""
        return self.plant.n_r

    @property
    def n_xt(self) -> int:
        """Augmented state dimension (``n_x + n_r`` with integrator, else ``n_x``)."""
        return self.At.shape[0]

    def __repr__(self) -> str:
        return f"TrackingLoop({self.plant!r}, integrator={self.integrator})"

    # --------------------------------------------------------------- dynamics
    def reference(self, r: ArrayLike) -> FloatArray:
        """Validate a reference: ``(n_r,)`` or a batch ``(..., n_r)`` (a scalar if ``n_r = 1``), finite."""
        arr = real_array(r, "reference")
        if arr.ndim == 0 and self.n_r == 1:
            arr = arr.reshape(1)
        if arr.shape[-1:] != (self.n_r,):
            raise ValueError(f"reference must have shape ({self.n_r},), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("reference contains NaN or inf")
        return arr

    def step(self, xt: ArrayLike, u_nn: ArrayLike, r: ArrayLike) -> FloatArray:
        """One step ``xt+ = At xt + Bt u_nn + Br r`` (batched over leading dimensions)."""
        xt = np.asarray(xt, dtype=np.float64)
        return xt @ self.At.T + np.asarray(u_nn) @ self.Bt.T + np.asarray(r) @ self.Br.T

    def plant_input(self, xt: ArrayLike, u_nn: ArrayLike) -> FloatArray:
        """Total plant input ``u = k_xi xi + u_nn`` (``u_nn`` alone without integrator)."""
        if not self.integrator:
            return np.asarray(u_nn, dtype=np.float64)
        xi = np.asarray(xt, dtype=np.float64)[..., self.n_x :]
        return xi @ self.k_xi.T + u_nn

    # ---------------------------------------------------------- steady state
    def steady_state(self, r: ArrayLike, controller: Network | Controller) -> SteadyState:
        """Steady state ``xt*(r)`` (paper eq. steady_state; regulation: equilibrium).

        With the integrator and a :class:`Network`, every field comes from one pass of
        :class:`SteadyStateMap` (the evaluation the certificate's level uses); with a callable
        controller from ``kappa(M r, r)``.

        Parameters
        ----------
        r : (n_r,) array
        controller : Network or callable ``kappa(x, r)``
            A :class:`Network` must have its input maps set.

        Raises
        ------
        NoEquilibriumError
            Regulation mode only, when the fixed-point iteration finds no equilibrium.
        ValueError
            A network controller and a batch of references (:meth:`xt_star` takes batches).
        """
        r = self.reference(r)
        kappa = _as_controller(controller)
        if self.integrator and isinstance(controller, Network):
            if r.ndim != 1:
                raise ValueError(
                    f"steady_state takes one reference of shape ({self.n_r},), got {r.shape}; "
                    "xt_star takes a batch"
                )
            return self.steady_state_map(controller).steady_state(r)
        if self.integrator:
            x, u, k, xi = self._integrator_steady_state(r, kappa)
        else:
            x = self._equilibrium(kappa, r)
            k = np.asarray(kappa(x, r), dtype=np.float64)
            u = k
            xi = np.zeros(0)
        v = w = np.zeros(0)
        if isinstance(controller, Network):
            vs, ws = controller.forward_layers(controller.input(x, r))
            v = np.concatenate(vs) if vs else np.zeros(0)
            w = np.concatenate(ws[:-1]) if len(ws) > 1 else np.zeros(0)
        return SteadyState(r, x, xi, np.concatenate([x, xi]), u, k, v, w)

    def xt_star(self, r: ArrayLike, controller: Network | Controller) -> FloatArray:
        """Augmented steady state ``xt*(r)``; with the integrator batched over the leading
        dimensions of ``r`` (``(..., n_r) -> (..., n_xt)``), in regulation mode one ``r``.

        A :class:`Network` goes through :class:`SteadyStateMap` (bit for bit the certificate's
        ``xt_star``); a callable ``kappa`` through ``xi* = k_xi^{-1} (M_u r - kappa(M r, r))``.
        """
        if not self.integrator:
            return self.steady_state(r, controller).xt
        kappa = _as_controller(controller)
        if isinstance(controller, Network):
            return self.steady_state_map(controller).xt_star(self.reference(r))
        x, _, _, xi = self._integrator_steady_state(self.reference(r), kappa)
        return np.concatenate([x, xi], axis=-1)

    def steady_state_map(self, network: Network) -> SteadyStateMap:
        """The :class:`SteadyStateMap` of ``network`` in this loop (integrator and input maps needed)."""
        return SteadyStateMap(self, network)

    def _integrator_steady_state(
        self, r: FloatArray, kappa: Controller
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``x* = M r``, ``u* = M_u r``, ``kappa* = kappa(x*, r)``, ``xi* = k_xi^-1 (u* - kappa*)``
        (paper eq. steady_state) for a callable controller, batched over the leading dimensions of ``r``."""
        assert self.M is not None and self.M_u is not None
        x = r @ self.M.T
        u = r @ self.M_u.T
        k = np.asarray(kappa(x, r), dtype=np.float64)
        rhs = (u - k).reshape(-1, self.n_r).T
        xi = np.linalg.solve(self.k_xi, rhs).T.reshape(u.shape)
        return x, u, k, xi

    def steady_input_map(self, network: Network) -> FloatArray:
        """``Hx M + Hr`` (n_in, n_r): the network input at the steady state, ``w0*(r) = (Hx M + Hr) r``.

        ``W^0 (Hx M + Hr)`` is the reference block of the corrected Thm 3 region row
        (docs/design.md section 3) and the slope of the first layer's steady state in ``r``.

        Raises
        ------
        ValueError
            Without the integrator (regulation mode has no ``M``) or without input maps.
        """
        if not self.integrator or self.M is None:
            raise ValueError("the steady-state input map needs the integrator (tracking mode)")
        if network.Hx is None or network.Hr is None:
            raise ValueError("the network has no input maps Hx, Hr")
        return network.Hx @ self.M + network.Hr

    def _equilibrium(self, kappa: Controller, r: FloatArray) -> FloatArray:
        """Solve ``(A - I) x + B kappa(x, r) = 0`` (scipy root, several starts)."""
        from scipy.optimize import root

        A, B = self.plant.A, self.plant.B
        n_x = self.n_x

        def residual(x: FloatArray) -> FloatArray:
            return (A - np.eye(n_x)) @ x + B @ np.asarray(kappa(x, r), dtype=np.float64)

        starts = [np.zeros(n_x)]
        if self.M is not None:
            starts.append(self.M @ r)
        rng = np.random.default_rng(0)
        starts += [rng.standard_normal(n_x) for _ in range(8)]
        for x0 in starts:
            sol = root(residual, x0, method="hybr", tol=1e-14)
            if sol.success and np.all(np.isfinite(sol.x)):
                x = sol.x
                if np.max(np.abs(residual(x))) <= 1e-10 * (1.0 + np.max(np.abs(x))):
                    return x
        raise NoEquilibriumError(
            "no equilibrium of the regulation loop x+ = A x + B kappa(x) was found "
            "(the controller may not have one)"
        )

    # ------------------------------------------------------------ simulation
    def simulate(
        self,
        controller: Network | Controller,
        xt0: ArrayLike,
        r: ArrayLike | Callable[[int, FloatArray], ArrayLike],
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """Closed-loop rollout from ``xt0`` (batched over leading dimensions of ``xt0``).

        Parameters
        ----------
        controller : Network or callable ``kappa(x, r)``
        xt0 : (..., n_xt) array
        r : constant reference, or ``r(k, xt_k)`` returning the reference applied at step k
        steps : int

        Returns
        -------
        xts : (steps + 1, ..., n_xt) states; refs : (steps, ..., n_r) applied references.
        """
        kappa = _as_controller(controller)
        if int(steps) != steps or steps < 0:
            raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
        xt = np.asarray(xt0, dtype=np.float64)
        if not np.all(np.isfinite(xt)):
            raise ValueError("xt0 contains NaN or inf")
        if xt.shape[-1:] != (self.n_xt,):
            raise ValueError(f"xt0 must have last dimension {self.n_xt}, got {xt.shape}")
        xts = np.empty((steps + 1, *xt.shape))
        refs = np.empty((steps, *xt.shape[:-1], self.n_r))
        xts[0] = xt
        const = None if callable(r) else np.broadcast_to(self.reference(r), refs.shape[1:])
        for k in range(steps):
            rk = const if const is not None else np.broadcast_to(self.reference(r(k, xt)), refs.shape[1:])
            u = kappa(xt[..., : self.n_x], rk)
            xt = self.step(xt, u, rk)
            xts[k + 1] = xt
            refs[k] = rk
        return xts, refs


def _as_controller(controller: Network | Controller) -> Controller:
    if isinstance(controller, Network):
        if not controller.has_input_maps:
            raise ValueError("the network has no input maps Hx, Hr; use with_input_maps()")
        return controller.controller
    if not callable(controller):
        raise TypeError("controller must be a Network or a callable kappa(x, r)")
    return controller
