"""The shipped default network: its recipe regenerates it, and it meets the paper's example.

Requirements (sound sectors): Thm 1 not certified; Thm 2 certified with d = 0.345 at r = 0;
Thm 3 certified with a reference range containing [-0.2, 0.2].

The recipe trains in float32. Its result depends on the CPU (the summation order of vectorised
kernels): on two machines the regenerated weights differed from the shipped ones by up to
3.1e-6 (about 8 float32 ulps of the largest weight, 3.1). So the regeneration test compares
what matters -- the fit, the controller's outputs and the certificates -- with tolerances far
above that drift and far below what a changed recipe moves.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.default_network import SHIPPED_SHA256, build, certificates, half_range
from gym_nntrack import input_maps, pendulum
from gym_nntrack.model.network import default_network

#: final behaviour-cloning MSE of the shipped network (``agents/default_network.py`` docstring)
SHIPPED_FINAL_MSE = 5.623e-4
#: float32 training drift seen across CPUs: max |weight difference| (largest weight 3.1)
MEASURED_DRIFT = 3.1e-6
#: the controller's outputs may differ by at most this (|u| <= 1): 300x the weight drift,
#: still 20x below the fit's own RMS error (sqrt(5.6e-4) = 0.024)
OUTPUT_TOL = 300 * MEASURED_DRIFT
#: relative tolerance on certificate figures (trace P, Thm 3 half-range). Measured on the
#: shipped network: perturbing every weight by a relative 1e-3 (about 8,000 float32 ulps,
#: 300x the drift) moved Thm 2's trace P by at most 0.2 % and Thm 3's half-range by 0.5 %
CERT_RTOL = 1e-2


@pytest.fixture(scope="module")
def shipped():  # noqa: ANN201
    return default_network()


@pytest.fixture(scope="module")
def shipped_certificates(shipped):  # noqa: ANN001, ANN201
    return certificates(shipped, d=0.345)


def test_shipped_file_is_the_recorded_one(shipped) -> None:  # noqa: ANN001
    assert shipped.sha256() == SHIPPED_SHA256
    Hx, Hr = input_maps(pendulum(), "state_reference")
    np.testing.assert_array_equal(shipped.Hx, Hx)
    np.testing.assert_array_equal(shipped.Hr, Hr)
    assert shipped.layer_sizes == (5, 5, 1)
    assert shipped.activations[-1].spec == "hardtanh(-1.0,1.0)"  # the env's action clip


def _check_paper_example(c: dict) -> None:
    """Thm 1 fails, Thm 2 holds at d = 0.345, Thm 3 (sound) covers [-0.2, 0.2]; both verify."""
    assert not c["thm1"].certified
    assert c["thm2"].certified
    assert c["thm2"].sectors == "sound"
    np.testing.assert_allclose(c["thm2"].d, 0.345)
    assert c["thm3"].certified and c["thm3"].sectors == "sound"
    np.testing.assert_allclose(c["thm3"].d, 0.345)
    lo, hi = c["thm3"].reference_range
    assert lo[0] <= -0.2 and hi[0] >= 0.2
    assert half_range(c["thm3"]) >= 0.2
    c["thm2"].verify()
    c["thm3"].verify()


def test_recipe_regenerates_it(shipped, shipped_certificates) -> None:  # noqa: ANN001
    net, stats = build()
    assert stats["final_mse"] < 0.01 * stats["initial_mse"]
    assert stats["final_mse"] == pytest.approx(SHIPPED_FINAL_MSE, rel=1e-2)
    assert net.layer_sizes == shipped.layer_sizes
    assert [a.spec for a in net.activations] == [a.spec for a in shipped.activations]
    # the same controller on the data's range (x* + [-0.5, 0.5]^2, r in [-0.5, 0.5])
    g = np.linspace(-0.5, 0.5, 11)
    th, om, r = (a.ravel() for a in np.meshgrid(g, g, g, indexing="ij"))
    x = np.stack([th + r, om], axis=1)
    u_new = net.controller(x, r[:, None])
    u_old = shipped.controller(x, r[:, None])
    assert np.max(np.abs(u_new - u_old)) <= OUTPUT_TOL
    # the same certificates, figures within the float32 tolerance
    c = certificates(net, d=0.345)
    _check_paper_example(c)
    ref = shipped_certificates
    assert c["thm3"].objective == ref["thm3"].objective
    assert c["thm2"].trace_P == pytest.approx(ref["thm2"].trace_P, rel=CERT_RTOL)
    assert c["thm3"].trace_P == pytest.approx(ref["thm3"].trace_P, rel=CERT_RTOL)
    assert half_range(c["thm3"]) == pytest.approx(half_range(ref["thm3"]), rel=CERT_RTOL)


def test_certificates(shipped_certificates) -> None:  # noqa: ANN001
    _check_paper_example(shipped_certificates)
