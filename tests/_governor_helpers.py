"""Shared fixtures of the governor tests: small tanh controllers and real certificates.

The controllers are hand-constructed (a smooth saturation of a stabilising linear law plus a
nonlinear reference feed-forward) so the tests need no training; the certificates come from an
actual LMI solve (never hard-coded).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from gym_nntrack import Network, TrackingLoop, certify, default_network, input_maps, pendulum

K_STATE = np.array([[7.0, 0.5]])  # u = xi - K x stabilises the pendulum loop (k_xi = 1)


def pendulum_network(
    g: float = 0.4, scales: tuple[float, ...] = (0.8, 1.6), a_max: float | None = 1.0
) -> Network:
    """``kappa(x, r) = sum_j c_j/m tanh((-K (x - M r) + g r) / c_j)`` on ``w0 = [x; r]``, then the clip.

    ``g != 0`` makes ``kappa(x*(r), r)`` and hence ``xt*(r)`` nonlinear in ``r``.
    """
    plant = pendulum()
    loop = TrackingLoop(plant, 1.0)
    Hx, Hr = input_maps(plant, "state_reference")
    m = len(scales)
    row = np.hstack([-K_STATE, K_STATE @ loop.M + g])  # acts on [x; r]
    W0 = np.vstack([row / c for c in scales])
    W1 = np.array([[c / m for c in scales]])
    net = Network((W0, W1), (np.zeros(m), np.zeros(1)), ("tanh",), Hx, Hr)
    return net if a_max is None else net.with_output_clip(-a_max, a_max)


@lru_cache(maxsize=8)
def pendulum_certificate(g: float = 0.4, d: float = 0.3, a_max: float | None = 1.0, q_weight: float = 100.0):
    """A Thm 3 certificate (r_nom = 0) of :func:`pendulum_network` from ``gym_nntrack.certify``."""
    from gym_nntrack import certify

    net = pendulum_network(g=g, a_max=a_max)
    cert = certify(
        net, theorem="reference-set", d=d, r_nom=0.0, plant=pendulum(), k_xi=1.0, q_weight=q_weight
    )
    assert cert.certified, f"test certificate not certified: {cert.status}"
    return cert


@lru_cache(maxsize=4)
def coupled_pendulums_certificate(linear: bool):
    """Thm 3 certificate of two coupled pendulums (n_r = 2) under LQR-like state feedback.

    ``linear=True``: identity activations, so ``xt*(r)`` is affine in ``r`` (ellipsoid case);
    ``linear=False``: tanh layers and an output clip (nonlinear ``xt*(r)``).
    """
    from _certify_nets import coupled_pendulums

    from gym_nntrack import certify

    plant, Kx, kxi = coupled_pendulums()
    s = 2.0
    if linear:
        net = Network((-Kx, np.eye(2)), (np.zeros(2), np.zeros(2)), ("identity",))
    else:
        net = Network((-Kx / s, s * np.eye(2)), (np.zeros(2), np.zeros(2)), ("tanh",)).with_output_clip(
            -1.5, 1.5
        )
    cert = certify(net, theorem="reference-set", d=0.3, plant=plant, k_xi=kxi, objective="range")
    assert cert.certified, cert.reason
    return cert


@lru_cache(maxsize=2)
def table_certificate(kind: str):
    """The two Thm 3 certificates the table tests run on: ``"test"`` (:func:`pendulum_certificate`)
    and ``"shipped"`` (the shipped network at the paper's ``d = 0.345``)."""
    if kind == "test":
        return pendulum_certificate()
    cert = certify(default_network(), theorem="reference-set", d=0.345, r_nom=0.0, plant=pendulum())
    assert cert.certified, cert.reason
    return cert


def state_in_set(cert, rng: np.random.Generator, shrink: float = 0.98) -> tuple[np.ndarray, np.ndarray]:
    """A random ``(xt, r0)`` with ``level(xt, r0) <= shrink`` at a certified reference ``r0``."""
    lo, hi = cert.reference_range
    r0 = rng.uniform(0.95 * lo, 0.95 * hi)
    rho = 1.0 - float((r0 - cert.r_nom) @ cert.Q @ (r0 - cert.r_nom))
    direction = rng.standard_normal(cert.P.shape[0])
    direction /= np.sqrt(direction @ cert.P @ direction)
    xt = cert.xt_star(r0) + np.sqrt(shrink * rho * rng.uniform()) * direction
    assert cert.level(xt, r0) <= 1.0
    return xt, r0


def dense_closest(cert, xt: np.ndarray, request: float, n: int = 100_001) -> tuple[float, float]:
    """The closest admissible point of a dense grid (the certificate's own level), and the spacing."""
    lo, hi = cert.reference_range
    g = np.linspace(lo[0], hi[0], n)
    adm = g[cert.level(np.broadcast_to(xt, (n, xt.size)), g[:, None]) <= 1.0]
    return float(adm[np.argmin(np.abs(adm - request))]), float(g[1] - g[0])


def closeness(gov) -> float:
    """How far an answer may lie from the exact projection's: ``256 eps s`` (the exact probes'
    rule plus the rounding of the certificate's level) plus, when the per-step bound is on, its
    documented resolution ``delta_max`` (``ProjectionConfig.resolution`` of the range width)."""
    tol = 256 * np.finfo(float).eps * gov.table.scale
    step = gov.step
    return tol + (step.delta_max if step is not None and step.bound is not None else 0.0)
