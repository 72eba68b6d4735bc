"""Discrete-time LTI plants ``x+ = A x + B u, y = C x`` (the paper's system G).

Includes the linearised inverted pendulum of the paper's numerical example with the
errata of docs/design.md section 1 applied (``C = [1 0]``, ``B_c = [0; 1/(m L^2)]``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack._atomic import atomic_write
from gym_nntrack._npzio import read_npz

__all__ = ["Plant", "PlantTypeError", "pendulum", "as_matrix", "as_plant", "real_array"]

FloatArray = NDArray[np.float64]


def real_array(value: ArrayLike, name: str) -> FloatArray:
    """``value`` as a float64 array, refusing everything that is not real numbers.

    Complex values are refused (never silently made real), as are text, bytes, ``None``,
    objects and ragged nested lists; booleans and integers are converted.

    Raises
    ------
    ValueError
        Naming ``name`` and the problem.
    """
    if isinstance(value, str | bytes):
        raise ValueError(f"{name} must be numeric (real numbers), got text {value!r:.40}")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (rectangular, real) array: {exc}") from exc
    if arr.dtype.kind == "c":
        raise ValueError(f"{name} has complex values; only real numbers are accepted")
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be numeric (real numbers), got dtype {arr.dtype.str} ({_sample(arr)})")
    return np.array(arr, dtype=np.float64)


def _sample(arr: np.ndarray) -> str:
    flat = arr.reshape(-1)
    return "empty" if flat.size == 0 else f"first entry {flat[0]!r:.40}"


def as_matrix(value: ArrayLike, name: str, ndim: int = 2) -> FloatArray:
    """Return ``value`` as a finite float64 array with ``ndim`` dimensions.

    Raises
    ------
    ValueError
        Naming ``name`` when the value is not numeric, has the wrong rank or is not finite.
    """
    arr = real_array(value, name)
    if ndim == 2 and arr.ndim < 2:
        arr = np.atleast_2d(arr)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


class PlantTypeError(TypeError, ValueError):
    """Neither a :class:`Plant` nor a python-control ``StateSpace`` was given as the plant.

    A ``TypeError`` (the wrong kind of object) that is also a ``ValueError``, which is what the
    environments raised for it before they accepted ``StateSpace`` objects.
    """


@dataclass(frozen=True, eq=False)
class Plant:
    """Discrete-time plant ``x_{k+1} = A x_k + B u_k``, ``y_k = C x_k`` (paper, system G).

    Parameters
    ----------
    A : (n_x, n_x) array
    B : (n_x, n_u) array
    C : (n_r, n_x) array
        The tracked output; tracking needs as many outputs as inputs (``n_u = n_r``).
    Ts : float
        Sampling time in seconds (> 0).

    Raises
    ------
    ValueError
        On inconsistent shapes, non-finite entries, ``n_u != n_r`` or ``Ts <= 0``.
    """

    A: FloatArray
    B: FloatArray
    C: FloatArray
    Ts: float = 1.0

    def __post_init__(self) -> None:
        A = as_matrix(self.A, "A")
        B = as_matrix(self.B, "B")
        C = as_matrix(self.C, "C")
        if A.size == 0:
            raise ValueError(f"A has shape {A.shape}: a plant needs at least one state")
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n_x = A.shape[0]
        if B.ndim == 2 and B.shape[0] != n_x and B.shape[1] == n_x and B.shape[0] == 1:
            B = B.T  # a 1-D input vector given as a row
        if B.shape[0] != n_x:
            raise ValueError(f"B must have {n_x} rows (n_x), got shape {B.shape}")
        if C.shape[1] != n_x:
            raise ValueError(f"C must have {n_x} columns (n_x), got shape {C.shape}")
        if B.shape[1] != C.shape[0]:
            raise ValueError(
                f"tracking needs n_u = n_r: B has {B.shape[1]} inputs, C has {C.shape[0]} outputs"
            )
        ts = float(self.Ts)
        if not np.isfinite(ts) or ts <= 0:
            raise ValueError(f"Ts must be a positive finite sampling time, got {self.Ts!r}")
        for name, arr in (("A", A), ("B", B), ("C", C)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "Ts", ts)

    @property
    def n_x(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def n_u(self) -> int:
        """Number of inputs (= number of tracked outputs ``n_r``)."""
        return self.B.shape[1]

    @property
    def n_r(self) -> int:
        """Number of tracked outputs / reference components."""
        return self.C.shape[0]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Plant):
            return NotImplemented
        return (
            self.Ts == other.Ts
            and self.A.shape == other.A.shape
            and self.B.shape == other.B.shape
            and self.C.shape == other.C.shape
            and np.array_equal(self.A, other.A)
            and np.array_equal(self.B, other.B)
            and np.array_equal(self.C, other.C)
        )

    def allclose(self, other: Plant, rtol: float = 1e-9, atol: float = 1e-12) -> bool:
        """True when both plants have the same shapes and numerically equal matrices."""
        return (
            self.A.shape == other.A.shape
            and self.B.shape == other.B.shape
            and self.C.shape == other.C.shape
            and np.isclose(self.Ts, other.Ts, rtol=rtol, atol=atol)
            and all(
                np.allclose(a, b, rtol=rtol, atol=atol)
                for a, b in ((self.A, other.A), (self.B, other.B), (self.C, other.C))
            )
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready ``{"A", "B", "C", "Ts"}`` with nested lists."""
        return {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(), "Ts": self.Ts}

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> Plant:
        """Inverse of :meth:`to_dict` (also accepts the arrays of an ``.npz`` file).

        Raises
        ------
        ValueError
            When ``A``, ``B``, ``C`` or ``Ts`` is missing or ``Ts`` is not a scalar.
        """
        missing = [k for k in ("A", "B", "C", "Ts") if k not in data]
        if missing:
            raise ValueError(f"plant data lacks {', '.join(missing)} (needs A, B, C, Ts)")
        ts = real_array(data["Ts"], "Ts")
        if ts.size != 1:
            raise ValueError(f"plant Ts must be a scalar sampling time, got shape {ts.shape}")
        return cls(data["A"], data["B"], data["C"], float(ts.reshape(())))

    @classmethod
    def load(cls, path: str | os.PathLike[str], max_bytes: int | None = None) -> Plant:
        """Load a plant from an ``.npz`` file with arrays ``A``, ``B``, ``C`` and ``Ts``.

        The headers are checked before reading (:func:`gym_nntrack._npzio.read_npz`: real
        dtypes, declared sizes within ``max_bytes``).

        Raises
        ------
        ValueError
            No such file; an unreadable, corrupt, non-real or oversized file, or an invalid
            plant, naming the array.
        """
        path = os.fspath(path)
        try:
            arrays = read_npz(path, "plant", max_bytes)
        except FileNotFoundError as exc:
            raise ValueError(str(exc)) from exc
        extra = sorted(set(arrays) - {"A", "B", "C", "Ts"})
        if extra:
            raise ValueError(f"plant file {path!r}: unexpected arrays {extra} (needs A, B, C, Ts)")
        try:
            return cls.from_dict(arrays)
        except ValueError as exc:
            raise ValueError(f"plant file {path!r}: {exc}") from exc

    def save(self, path: str) -> None:
        """Write ``A``, ``B``, ``C``, ``Ts`` to an ``.npz`` file, atomically.

        Like :func:`numpy.savez`, ``.npz`` is appended to a path without that suffix. A failure
        leaves an existing file intact.
        """
        target = os.fspath(path)
        if not target.endswith(".npz"):
            target += ".npz"
        with atomic_write(target, "wb") as fh:
            np.savez(fh, A=self.A, B=self.B, C=self.C, Ts=np.array(self.Ts))

    def __repr__(self) -> str:
        return f"Plant(n_x={self.n_x}, n_u={self.n_u}, Ts={self.Ts})"

    @classmethod
    def from_statespace(cls, sys: Any) -> Plant:
        """The plant of a discrete-time python-control ``StateSpace`` ``(A, B, C, D, dt)``.

        Parameters
        ----------
        sys : control.StateSpace
            Discrete time with a sampling time (``dt > 0``) and no direct feedthrough
            (``D = 0``): the loop of paper eq. (1) is ``x+ = A x + B u``, ``y = C x``.

        Raises
        ------
        PlantTypeError
            When ``sys`` is not a ``control.StateSpace``.
        ValueError
            For a continuous-time system (discretise it first, e.g. ``control.c2d(sys, Ts,
            method="zoh")``), a discrete one without a sampling time (``dt=True``) or a
            non-zero ``D``.
        """
        import control

        if not isinstance(sys, control.StateSpace):
            raise PlantTypeError(f"expected a control.StateSpace, got {type(sys).__name__}")
        dt = sys.dt
        if dt is None or dt is False or dt == 0:
            raise ValueError(
                "the StateSpace is continuous-time (dt = 0); the loop is discrete: use "
                'control.c2d(sys, Ts, method="zoh") first'
            )
        if dt is True:
            raise ValueError("the StateSpace is discrete-time without a sampling time (dt=True): give dt")
        D = np.asarray(sys.D, dtype=np.float64)
        if D.size and np.any(D != 0):
            raise ValueError(
                f"the StateSpace has a direct feedthrough D != 0 (max |D| = {np.max(np.abs(D)):.3g}); "
                "the tracking loop models y = C x, i.e. D = 0"
            )
        return cls(np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C), float(dt))

    def to_statespace(self) -> Any:
        """This plant as a discrete-time ``control.StateSpace`` (``D = 0``, ``dt = Ts``)."""
        import control

        return control.ss(self.A, self.B, self.C, np.zeros((self.n_r, self.n_u)), self.Ts)


def as_plant(plant: Any, name: str = "plant") -> Plant:
    """``plant`` as a :class:`Plant`: a Plant itself, or a discrete ``control.StateSpace``.

    Raises
    ------
    PlantTypeError
        For any other object (naming ``name``).
    ValueError
        For a StateSpace that is continuous-time or has a ``D`` term
        (:meth:`Plant.from_statespace`).
    """
    if isinstance(plant, Plant):
        return plant
    if type(plant).__module__.split(".")[0] == "control":  # python-control, imported only then
        import control

        if isinstance(plant, control.StateSpace):
            return Plant.from_statespace(plant)
    raise PlantTypeError(
        f"{name} must be a gym_nntrack.Plant or a discrete-time control.StateSpace, "
        f"got {type(plant).__name__}"
    )


def pendulum(
    m: float = 0.15,
    L: float = 0.5,
    mu: float = 0.5,
    g: float = 9.81,
    Ts: float = 0.02,
    input_gain: Literal["physical", "printed"] = "physical",
    output: Literal["angle", "printed"] = "angle",
) -> Plant:
    """Linearised inverted pendulum of the paper's example, sampled with a zero-order hold.

    ``theta_ddot = (g/L) theta - mu/(m L^2) theta_dot + u/(m L^2)``, state
    ``x = [theta, theta_dot]``, output the angle (docs/design.md section 1).

    Parameters
    ----------
    m, L, mu, g : float
        Mass [kg], length [m], friction [Nm/rad], gravity [m/s^2].
    Ts : float
        Sampling time [s] of the zero-order hold (``control.c2d(..., method="zoh")``).
    input_gain : {"physical", "printed"}
        ``"physical"`` (default) uses ``B_c = [0; 1/(m L^2)]``; ``"printed"`` the paper's
        printed ``B_c = [0; g/L]`` (an erratum, kept for reproduction).
    output : {"angle", "printed"}
        ``"angle"`` (default) uses ``C = [1 0]``. ``"printed"`` gives the paper's printed
        ``C = [0 1]``; it makes the steady-state matrix singular, so every tracking loop
        built on it is rejected. It exists to demonstrate the erratum.

    Returns
    -------
    Plant
        For the defaults ``A = [[1.003600, 0.017578], [0.344887, 0.769222]]`` and
        ``B = [[0.004892], [0.468755]]``.
    """
    import control

    for name, val in (("m", m), ("L", L), ("mu", mu), ("g", g), ("Ts", Ts)):
        if not np.isfinite(val) or (name != "g" and name != "mu" and val <= 0):
            raise ValueError(f"pendulum: {name} must be a positive finite number, got {val!r}")
    if input_gain not in ("physical", "printed"):
        raise ValueError(f"input_gain must be 'physical' or 'printed', got {input_gain!r}")
    if output not in ("angle", "printed"):
        raise ValueError(f"output must be 'angle' or 'printed', got {output!r}")
    Ac = np.array([[0.0, 1.0], [g / L, -mu / (m * L**2)]])
    Bc = np.array([[0.0], [1.0 / (m * L**2) if input_gain == "physical" else g / L]])
    C = np.array([[1.0, 0.0]]) if output == "angle" else np.array([[0.0, 1.0]])
    sysd = control.c2d(control.ss(Ac, Bc, C, np.zeros((1, 1))), Ts, method="zoh")
    return Plant(np.asarray(sysd.A), np.asarray(sysd.B), np.asarray(sysd.C), Ts)
