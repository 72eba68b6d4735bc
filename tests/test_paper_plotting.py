"""Plot helpers and the ellipse geometry they draw (``certificate.ellipse_points``)."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gym_nntrack
from gym_nntrack.certify.certificate import ellipse_points
from gym_nntrack.model.network import default_network
from gym_nntrack.paper import plotting


def _spd(seed: int, n: int = 3) -> np.ndarray:
    A = np.random.default_rng(seed).standard_normal((n, n))
    return A @ A.T + 0.1 * np.eye(n)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), rho=st.floats(0.05, 3.0))
def test_slice_points_lie_on_the_level_set(seed, rho):
    P = _spd(seed)
    c = np.random.default_rng(seed + 1).standard_normal(3)
    pts = ellipse_points(P, c, rho, (0, 2), "slice", 64)
    d = pts - c[[0, 2]]
    assert np.allclose(np.einsum("ni,ij,nj->n", d, P[np.ix_([0, 2], [0, 2])], d), rho)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), angle=st.floats(0, 2 * np.pi))
def test_projection_has_the_ellipsoid_support_function(seed, angle):
    # the shadow's extent in any direction u equals max over the ellipsoid of u'z
    P = _spd(seed)
    c = np.zeros(3)
    u = np.array([np.cos(angle), np.sin(angle)])
    pts = ellipse_points(P, c, 1.0, (0, 1), "projection", 4000)
    support = np.sqrt(u @ np.linalg.inv(P)[:2, :2] @ u)
    assert np.max(pts @ u) == pytest.approx(support, rel=1e-5)


def test_empty_when_level_exhausted():
    assert ellipse_points(np.eye(2), np.zeros(2), 0.0).shape == (0, 2)
    with pytest.raises(ValueError, match="kind"):
        ellipse_points(np.eye(2), np.zeros(2), 1.0, kind="shadow")


def test_plots_of_a_real_certificate():
    cert = gym_nntrack.certify(default_network(), theorem="reference-set", d=0.345)
    if not cert.certified:
        pytest.fail(f"default network not Thm 3 certified: {cert.reason}")
    fig, ax = plt.subplots()
    plotting.plot_ellipse_union(cert, dims=(0, 2), ax=ax, label="union")
    plotting.plot_certified_ellipse(cert, r=cert.r_nom, ax=ax)
    plotting.plot_manifold(cert, dims=(0, 2), ax=ax)
    xts, _ = cert.loop.simulate(cert.network, cert.xt_star(0.05) + 0.01, 0.05, 50)
    plotting.plot_trajectory(xts, ax=ax)
    lo, hi = cert.reference_range
    nonempty = sum(len(cert.ellipse_slice(r, (0, 2))) > 0 for r in np.linspace(lo[0], hi[0], 13))
    assert len(ax.lines) == nonempty + 1 + 1 + 2  # union, r_nom ellipse, manifold, trajectory + start
    # the manifold is xt*(r): the line's data equal the certificate's steady states
    line = [ln for ln in ax.lines if ln.get_label() == r"$\tilde x_*(r)$"][0]
    r0 = line.get_xdata()[10]
    assert line.get_ydata()[10] == pytest.approx(cert.xt_star(np.array([r0]))[2])
    plt.close(fig)
    axes = plotting.plot_time_series(np.arange(3), [0, 1, 2], [1, 1, 1], [0.5, 1, 1], [0, 0, 0])
    assert len(axes) == 2
    plt.close(axes[0].figure)
