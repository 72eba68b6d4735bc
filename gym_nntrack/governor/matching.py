"""Does a certificate describe the loop it is asked to govern? (plant, gains, maps, clip, hash)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["CertificateMismatchError", "check_certificate"]

FloatArray = NDArray[np.float64]


class CertificateMismatchError(ValueError):
    """The certificate does not describe the loop it is asked to govern."""


# ---------------------------------------------------------------------------- certificate match
def _close(a: ArrayLike, b: ArrayLike) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-12, atol=1e-15))


def _network_clip(network: Any) -> tuple[FloatArray, FloatArray] | None:
    """``(low, high)`` of a final clip layer added by ``Network.with_output_clip``, else None."""
    if network.n_hidden_layers == 0 or network.activations[-1].kind != "hardtanh":
        return None
    W, b = network.weights[-1], network.biases[-1]
    if W.shape[0] != W.shape[1] or np.any(W != np.diag(np.diag(W))) or np.any(np.diag(W) <= 0):
        return None
    lo_p, hi_p = network.activations[-1].params
    d = np.diag(W)
    return d * lo_p + b, d * hi_p + b


def check_certificate(certificate: Any, env: Any, network: Any | None = None) -> None:
    """Refuse a certificate that does not describe ``env``'s loop (and ``network``).

    Refuses an env with plant input saturation (``u_max``), which no certificate models, and
    compares plant ``(A, B, C, Ts)``, ``k_xi``, the observation maps ``Hx, Hr`` of the
    certified network with the env's, and the env's action clip ``[-a_max, a_max]`` with the
    certified network's final clip layer (``Network.with_output_clip``). With ``network``
    (the policy the loop runs), its hash - or that of its clipped version - must equal the
    certificate's ``network_sha256``.

    Raises
    ------
    CertificateMismatchError
        Naming the first mismatch.
    """
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    if getattr(base, "u_max", None) is not None:
        raise CertificateMismatchError(
            f"the env saturates the plant input (u_max = {base.u_max}); certificates assume no "
            "plant saturation, so this certificate does not describe the env's loop"
        )
    cplant, eplant = certificate.plant, base.plant
    for name in ("A", "B", "C"):
        if not _close(getattr(cplant, name), getattr(eplant, name)):
            raise CertificateMismatchError(f"certificate plant {name} differs from the env's plant {name}")
    if not np.isclose(float(cplant.Ts), float(eplant.Ts), rtol=1e-12, atol=0.0):
        raise CertificateMismatchError(f"certificate sampling time {cplant.Ts} != env's {eplant.Ts}")
    if not _close(certificate.loop.k_xi, base.k_xi):
        raise CertificateMismatchError(
            f"certificate k_xi {np.asarray(certificate.loop.k_xi).tolist()} "
            f"!= env's {np.asarray(base.k_xi).tolist()}"
        )
    net = certificate.network
    if not net.has_input_maps or not (_close(net.Hx, base.Hx) and _close(net.Hr, base.Hr)):
        raise CertificateMismatchError(
            "the certified network's input maps Hx, Hr differ from the env's observation maps "
            f"(observation mode {getattr(base, 'observation_mode', '?')!r})"
        )
    a_max = getattr(base, "a_max", None)
    clip = _network_clip(net)
    if a_max is not None and np.all(np.isfinite(a_max)):
        a = np.broadcast_to(np.asarray(a_max, dtype=np.float64), (net.n_out,))
        if clip is None or not (_close(clip[0], -a) and _close(clip[1], a)):
            raise CertificateMismatchError(
                f"the env clips actions to [-a_max, a_max] with a_max = {a.tolist()} but the certified "
                "network has no matching final clip layer (certify Network.with_output_clip(-a_max, a_max))"
            )
    elif clip is not None:
        raise CertificateMismatchError(
            "the certified network ends in a clip layer but the env clips no actions"
        )
    if network is not None:
        ok = [network]
        if not network.has_input_maps:
            ok = [network.with_input_maps(base.Hx, base.Hr)]
        if a_max is not None and np.all(np.isfinite(a_max)):
            ok += [n.with_output_clip(-np.asarray(a_max), np.asarray(a_max)) for n in ok]
        want = str(certificate.network_sha256)
        if want not in {n.sha256() for n in ok}:
            raise CertificateMismatchError(
                f"network hash mismatch: the policy network ({ok[0].sha256()[:12]}...) is not the "
                f"certified one ({want[:12]}...)"
            )


def _check_chain(env: gym.Env) -> None:
    """The governed observation comes from the unwrapped env: no observation wrapper below."""
    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.ObservationWrapper):
            raise ValueError(
                f"{type(e).__name__} transforms observations below the governor; put observation "
                "wrappers above ReferenceGovernorWrapper"
            )
        e = e.env
