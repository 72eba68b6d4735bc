"""Feed-forward neural-network controllers ``kappa(x, r)`` (the paper's NN, section 2.1).

``w0 = Hx x + Hr r``, ``v^{i+1} = W^i w^i + b^i``, ``w^{i+1} = phi^{i+1}(v^{i+1})`` for the
``l`` hidden layers, ``kappa = W^l w^l + b^l``.

File format (``.npz``): arrays ``W0, b0, W1, b1, ..., Wl, bl``; optional ``activations``
(string array, one per hidden layer, default ``tanh``); optional ``Hx`` and ``Hr``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gym_nntrack._atomic import atomic_write
from gym_nntrack._npzio import NpzFormatError, read_npz
from gym_nntrack.model.activations import Activation, get_activation
from gym_nntrack.model.plant import as_matrix, real_array

__all__ = ["Network", "NetworkFormatError", "default_network", "default_network_path"]

FloatArray = NDArray[np.float64]


class NetworkFormatError(ValueError):
    """A network file or weight list that does not describe a valid feed-forward network."""


@dataclass(frozen=True, eq=False)
class Network:
    """An ``l``-hidden-layer feed-forward network with input maps ``Hx``, ``Hr``.

    Parameters
    ----------
    weights : sequence of (n_{i+1}, n_i) arrays
        ``W^0 ... W^l``; ``len(weights) = l + 1 >= 1``.
    biases : sequence of (n_{i+1},) arrays
        ``b^0 ... b^l``.
    activations : sequence of str or Activation, optional
        One per hidden layer (``l`` entries), default ``tanh``.
    Hx, Hr : arrays, optional
        Input maps, ``w0 = Hx x + Hr r`` (state feedback ``Hx = I, Hr = 0``; output error
        ``Hx = -C, Hr = I``). Both or neither; when absent the network is a plain map of its
        input and a loop must supply them (:func:`gym_nntrack.model.loop.input_maps`).

    Raises
    ------
    NetworkFormatError
        If shapes do not chain, entries are not finite or an activation is unknown.
    """

    weights: tuple[FloatArray, ...]
    biases: tuple[FloatArray, ...]
    activations: tuple[Activation, ...] = ()
    Hx: FloatArray | None = None
    Hr: FloatArray | None = None

    def __post_init__(self) -> None:
        try:
            Ws = tuple(as_matrix(W, f"W{i}") for i, W in enumerate(self.weights))
            bs = tuple(
                as_matrix(np.ravel(real_array(b, f"b{i}")), f"b{i}", ndim=1)
                for i, b in enumerate(self.biases)
            )
        except ValueError as exc:
            raise NetworkFormatError(str(exc)) from exc
        if not Ws:
            raise NetworkFormatError("a network needs at least one layer (W0, b0)")
        if len(bs) != len(Ws):
            raise NetworkFormatError(f"{len(Ws)} weight matrices but {len(bs)} bias vectors")
        for i, (W, b) in enumerate(zip(Ws, bs, strict=True)):
            if W.size == 0:
                raise NetworkFormatError(
                    f"W{i} has shape {W.shape}: every layer needs at least one neuron and one input"
                )
            if b.shape[0] != W.shape[0]:
                raise NetworkFormatError(f"b{i} has {b.shape[0]} entries, W{i} has {W.shape[0]} rows")
            if i > 0 and W.shape[1] != Ws[i - 1].shape[0]:
                raise NetworkFormatError(
                    f"W{i} has {W.shape[1]} columns but layer {i} has {Ws[i - 1].shape[0]} neurons"
                )
        n_hidden = len(Ws) - 1
        acts = tuple(self.activations) if len(self.activations) else ("tanh",) * n_hidden
        if len(acts) != n_hidden:
            raise NetworkFormatError(
                f"{len(acts)} activations given for {n_hidden} hidden layers (one per hidden layer)"
            )
        try:
            acts = tuple(get_activation(a) for a in acts)
        except ValueError as exc:
            raise NetworkFormatError(str(exc)) from exc
        if (self.Hx is None) != (self.Hr is None):
            raise NetworkFormatError("give both Hx and Hr, or neither")
        Hx = Hr = None
        if self.Hx is not None:
            try:
                Hx, Hr = as_matrix(self.Hx, "Hx"), as_matrix(self.Hr, "Hr")
            except ValueError as exc:
                raise NetworkFormatError(str(exc)) from exc
            n_in = Ws[0].shape[1]
            if Hx.shape[0] != n_in or Hr.shape[0] != n_in:
                raise NetworkFormatError(
                    f"Hx {Hx.shape} and Hr {Hr.shape} must have {n_in} rows (the input size of W0)"
                )
            Hx.setflags(write=False)
            Hr.setflags(write=False)
        for arr in (*Ws, *bs):
            arr.setflags(write=False)
        object.__setattr__(self, "weights", Ws)
        object.__setattr__(self, "biases", bs)
        object.__setattr__(self, "activations", acts)
        object.__setattr__(self, "Hx", Hx)
        object.__setattr__(self, "Hr", Hr)

    # ---------------------------------------------------------------- shape
    @property
    def n_hidden_layers(self) -> int:
        """Number ``l`` of hidden layers."""
        return len(self.weights) - 1

    @property
    def layer_sizes(self) -> tuple[int, ...]:
        """Neurons per hidden layer ``(n_1, ..., n_l)``."""
        return tuple(W.shape[0] for W in self.weights[:-1])

    @property
    def n_neurons(self) -> int:
        """Total number ``n`` of hidden neurons."""
        return int(sum(self.layer_sizes))

    @property
    def n_in(self) -> int:
        """Size of the network input ``w0``."""
        return self.weights[0].shape[1]

    @property
    def n_out(self) -> int:
        """Size of the output ``kappa``."""
        return self.weights[-1].shape[0]

    @property
    def has_input_maps(self) -> bool:
        """True when ``Hx`` and ``Hr`` are set."""
        return self.Hx is not None

    def with_input_maps(self, Hx: ArrayLike, Hr: ArrayLike) -> Network:
        """The same network with input maps ``Hx``, ``Hr``."""
        return Network(self.weights, self.biases, self.activations, Hx, Hr)

    # --------------------------------------------------------------- forward
    def forward(self, w0: ArrayLike) -> FloatArray:
        """Output for inputs ``w0`` of shape ``(n_in,)`` or ``(batch, n_in)``."""
        return self.forward_layers(w0)[1][-1]

    __call__ = forward

    def _affine(self, i: int, w: ArrayLike) -> FloatArray:
        return np.asarray(w, dtype=np.float64) @ self.weights[i].T + self.biases[i]

    def forward_layers(self, w0: ArrayLike) -> tuple[list[FloatArray], list[FloatArray]]:
        """Pre-activations ``[v^1..v^l]`` and ``[w^1..w^l, kappa]`` for inputs ``w0``."""
        w = np.asarray(w0, dtype=np.float64)
        if w.shape[-1:] != (self.n_in,):
            raise ValueError(f"network input must have last dimension {self.n_in}, got {w.shape}")
        vs: list[FloatArray] = []
        ws: list[FloatArray] = []
        for i, act in enumerate(self.activations):
            v = self._affine(i, w)
            w = act(v)
            vs.append(v)
            ws.append(w)
        ws.append(self._affine(-1, w))
        return vs, ws

    def input(self, x: ArrayLike, r: ArrayLike) -> FloatArray:
        """``w0 = Hx x + Hr r`` (batched over leading dimensions)."""
        if self.Hx is None or self.Hr is None:
            raise ValueError("this network has no input maps Hx, Hr; use with_input_maps()")
        x = np.asarray(x, dtype=np.float64)
        r = np.asarray(r, dtype=np.float64)
        if x.shape[-1:] != (self.Hx.shape[1],) or r.shape[-1:] != (self.Hr.shape[1],):
            raise ValueError(
                f"x must have last dimension {self.Hx.shape[1]} and r {self.Hr.shape[1]} "
                f"(the input maps Hx, Hr), got {x.shape} and {r.shape}"
            )
        return x @ self.Hx.T + r @ self.Hr.T

    def controller(self, x: ArrayLike, r: ArrayLike) -> FloatArray:
        """``kappa(x, r)`` (batched over leading dimensions)."""
        return self.forward(self.input(x, r))

    # ------------------------------------------------------------- variants
    def with_output_clip(self, low: ArrayLike, high: ArrayLike) -> Network:
        """Append the clip ``u = clip(kappa, low, high)`` as a hardtanh layer.

        This is how an env's action clip (``Box(-a_max, a_max)``) becomes part of the
        certified controller: for equal symmetric bounds the new hidden layer is
        ``hardtanh(-a, a)`` of ``kappa`` followed by the identity; for general bounds it is
        ``hardtanh(0, 1)`` of the affinely normalised output, scaled back.
        """
        low = np.broadcast_to(np.asarray(low, dtype=np.float64), (self.n_out,))
        high = np.broadcast_to(np.asarray(high, dtype=np.float64), (self.n_out,))
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
            raise ValueError("output clip needs finite bounds with low < high")
        Wl, bl = self.weights[-1], self.biases[-1]
        eye = np.eye(self.n_out)
        if np.all(low == -high) and np.all(high == high[0]):
            Ws = (*self.weights[:-1], Wl, eye)
            bs = (*self.biases[:-1], bl, np.zeros(self.n_out))
            act = get_activation(f"hardtanh({-float(high[0])!r},{float(high[0])!r})")
        else:
            span = high - low
            Ws = (*self.weights[:-1], Wl / span[:, None], np.diag(span))
            bs = (*self.biases[:-1], (bl - low) / span, low.copy())
            act = get_activation("hardtanh(0,1)")
        return Network(Ws, bs, (*self.activations, act), self.Hx, self.Hr)

    # -------------------------------------------------------------- hashing
    def sha256(self) -> str:
        """Stable content hash of structure, weights, biases, activations and input maps.

        Hashes the canonical JSON of the layer shapes and activation specs followed by the
        little-endian float64 bytes of every array, so it is the same on every platform and
        changes with any weight.
        """
        h = hashlib.sha256()
        header = {
            "shapes": [list(W.shape) for W in self.weights],
            "activations": [a.spec for a in self.activations],
            "input_maps": None if self.Hx is None else [list(self.Hx.shape), list(self.Hr.shape)],
        }
        h.update(json.dumps(header, sort_keys=True).encode())
        arrays = [*self.weights, *self.biases]
        if self.Hx is not None:
            arrays += [self.Hx, self.Hr]
        for arr in arrays:
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        return h.hexdigest()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Network):
            return NotImplemented
        return self.sha256() == other.sha256()

    def __hash__(self) -> int:
        return hash(self.sha256())

    def __repr__(self) -> str:
        acts = ",".join(a.spec for a in self.activations)
        return f"Network({self.n_in} -> {list(self.layer_sizes)} -> {self.n_out}, [{acts}])"

    # ---------------------------------------------------------------- dicts
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready ``{"weights", "biases", "activations", "Hx", "Hr"}``."""
        return {
            "weights": [W.tolist() for W in self.weights],
            "biases": [b.tolist() for b in self.biases],
            "activations": [a.spec for a in self.activations],
            "Hx": None if self.Hx is None else self.Hx.tolist(),
            "Hr": None if self.Hr is None else self.Hr.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Network:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(data, dict):
            raise NetworkFormatError(f"network data must be an object, got {type(data).__name__}")
        try:
            weights, biases = data["weights"], data["biases"]
        except KeyError as exc:
            raise NetworkFormatError(f"network data lacks {exc.args[0]!r}") from exc
        acts = data.get("activations") or ()
        for name, val in (("weights", weights), ("biases", biases), ("activations", acts)):
            if not isinstance(val, list | tuple):
                raise NetworkFormatError(f"network field {name!r} must be a list, got {type(val).__name__}")
        if not all(isinstance(a, str) for a in acts):
            raise NetworkFormatError("network field 'activations' must hold activation names (strings)")
        try:
            return cls(
                tuple(real_array(W, f"W{i}") for i, W in enumerate(weights)),
                tuple(real_array(b, f"b{i}") for i, b in enumerate(biases)),
                tuple(acts),
                None if data.get("Hx") is None else real_array(data["Hx"], "Hx"),
                None if data.get("Hr") is None else real_array(data["Hr"], "Hr"),
            )
        except NetworkFormatError:
            raise
        except (TypeError, ValueError) as exc:
            raise NetworkFormatError(str(exc)) from exc

    # ----------------------------------------------------------------- files
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the ``.npz`` network file (see module docstring), atomically.

        Like :func:`numpy.savez`, ``.npz`` is appended to a path without that suffix. A failure
        leaves an existing file intact.
        """
        arrays: dict[str, np.ndarray] = {}
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"W{i}"] = W
            arrays[f"b{i}"] = b
        arrays["activations"] = np.array([a.spec for a in self.activations], dtype=str)
        if self.Hx is not None:
            arrays["Hx"], arrays["Hr"] = self.Hx, self.Hr
        target = os.fspath(path)
        if not target.endswith(".npz"):
            target += ".npz"
        with atomic_write(target, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str], max_bytes: int | None = None) -> Network:
        """Read and validate an ``.npz`` network file.

        The array headers are checked before any data is read (:func:`gym_nntrack._npzio.read_npz`):
        real dtypes only (text for ``activations``), declared sizes within ``max_bytes``
        (default :data:`gym_nntrack._npzio.DEFAULT_MAX_BYTES`, 256 MiB).

        Raises
        ------
        NetworkFormatError
            No such file; unreadable, truncated or corrupt file, a non-real or oversized array,
            missing or extra layers, shapes that do not chain, non-finite values, unknown activations.
        """
        try:
            files = read_npz(path, "network", max_bytes, text_arrays=("activations",))
        except (NpzFormatError, FileNotFoundError) as exc:
            raise NetworkFormatError(str(exc)) from exc
        n_layers = 0
        while f"W{n_layers}" in files:
            n_layers += 1
        if n_layers == 0:
            raise NetworkFormatError(f"{os.fspath(path)!r}: no W0 array (not a network file?)")
        missing = [f"b{i}" for i in range(n_layers) if f"b{i}" not in files]
        if missing:
            raise NetworkFormatError(f"{os.fspath(path)!r}: missing {', '.join(missing)}")
        known = {f"W{i}" for i in range(n_layers)} | {f"b{i}" for i in range(n_layers)}
        known |= {"activations", "Hx", "Hr"}
        extra = sorted(set(files) - known)
        if extra:
            raise NetworkFormatError(f"{os.fspath(path)!r}: unexpected arrays {extra}")
        acts: Sequence[str] = ()
        if "activations" in files:
            acts = [str(a) for a in np.atleast_1d(files["activations"])]
        try:
            return cls(
                tuple(files[f"W{i}"] for i in range(n_layers)),
                tuple(files[f"b{i}"] for i in range(n_layers)),
                tuple(acts),
                files.get("Hx"),
                files.get("Hr"),
            )
        except NetworkFormatError as exc:
            raise NetworkFormatError(f"{os.fspath(path)!r}: {exc}") from exc

    # ---------------------------------------------------------------- torch
    @classmethod
    def from_torch(cls, module: Any, Hx: ArrayLike | None = None, Hr: ArrayLike | None = None) -> Network:
        """Build from a PyTorch ``nn.Sequential`` of ``Linear`` and activation modules.

        Supported activations: ``Tanh``, ``ReLU``, ``Sigmoid``, ``LeakyReLU``, ``Hardtanh``
        (and ``ReLU6`` as ``hardtanh(0,6)``), ``Identity``. Consecutive ``Linear`` layers are
        multiplied out; an activation after the last ``Linear`` becomes a hidden layer
        followed by the identity, so the map is reproduced exactly.
        """
        import torch.nn as nn

        mods = list(module) if isinstance(module, nn.Sequential) else [module]
        flat: list[Any] = []
        for m in mods:  # flatten nested Sequentials
            flat.extend(list(m) if isinstance(m, nn.Sequential) else [m])
        Ws: list[FloatArray] = []
        bs: list[FloatArray] = []
        acts: list[str] = []
        pending: tuple[FloatArray, FloatArray] | None = None
        for m in flat:
            if isinstance(m, nn.Linear):
                W = m.weight.detach().cpu().double().numpy().copy()
                b = (
                    m.bias.detach().cpu().double().numpy().copy()
                    if m.bias is not None
                    else np.zeros(W.shape[0])
                )
                pending = (W, b) if pending is None else (W @ pending[0], W @ pending[1] + b)
                continue
            if isinstance(m, nn.Identity | nn.Flatten | nn.Dropout):
                continue
            spec = _torch_activation_spec(m)
            if pending is None:
                raise NetworkFormatError(f"activation {m} must follow a Linear layer")
            Ws.append(pending[0])
            bs.append(pending[1])
            acts.append(spec)
            pending = None
        if pending is None:
            if not Ws:
                raise NetworkFormatError("the Sequential holds no Linear layer")
            n = Ws[-1].shape[0]
            pending = (np.eye(n), np.zeros(n))
        Ws.append(pending[0])
        bs.append(pending[1])
        return cls(tuple(Ws), tuple(bs), tuple(acts), Hx, Hr)


def _torch_activation_spec(m: Any) -> str:
    import torch.nn as nn

    if isinstance(m, nn.Tanh):
        return "tanh"
    if isinstance(m, nn.ReLU):
        return "relu"
    if isinstance(m, nn.Sigmoid):
        return "sigmoid"
    if isinstance(m, nn.LeakyReLU):
        return f"leaky_relu({float(m.negative_slope)!r})"
    if isinstance(m, nn.ReLU6):
        return "hardtanh(0.0,6.0)"
    if isinstance(m, nn.Hardtanh):
        return f"hardtanh({float(m.min_val)!r},{float(m.max_val)!r})"
    raise NetworkFormatError(
        f"unsupported module {type(m).__name__} (Linear and slope-restricted activations only)"
    )


def default_network_path() -> str:
    """Path of the shipped default network ``gym_nntrack/data/default_network.npz``.

    Raises
    ------
    FileNotFoundError
        When the package was built without it.
    """
    from importlib.resources import files

    path = files("gym_nntrack") / "data" / "default_network.npz"
    if not path.is_file():
        raise FileNotFoundError("the default network is not shipped in this installation")
    return str(path)


def default_network() -> Network:
    """The shipped default network (recipe: ``python -m agents.default_network``)."""
    return Network.load(default_network_path())
