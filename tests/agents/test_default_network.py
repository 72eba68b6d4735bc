"""The shipped default network: its recipe regenerates it, and it meets the paper's example.

Requirements (sound sectors): Thm 1 not certified; Thm 2 certified with d = 0.345 at r = 0;
Thm 3 certified with a reference range containing [-0.2, 0.2].
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.default_network import SHIPPED_SHA256, build, certificates, half_range
from gym_nntrack import input_maps, pendulum
from gym_nntrack.network import default_network


@pytest.fixture(scope="module")
def shipped():  # noqa: ANN201
    return default_network()


def test_shipped_file_is_the_recorded_one(shipped) -> None:  # noqa: ANN001
    assert shipped.sha256() == SHIPPED_SHA256
    Hx, Hr = input_maps(pendulum(), "state_reference")
    np.testing.assert_array_equal(shipped.Hx, Hx)
    np.testing.assert_array_equal(shipped.Hr, Hr)
    assert shipped.layer_sizes == (5, 5, 1)
    assert shipped.activations[-1].spec == "hardtanh(-1.0,1.0)"  # the env's action clip


def test_recipe_regenerates_it(shipped) -> None:  # noqa: ANN001
    net, stats = build()
    assert stats["final_mse"] < 0.01 * stats["initial_mse"]
    for a, b in zip(net.weights + net.biases, shipped.weights + shipped.biases, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)  # bitwise on the machine that made it


def test_certificates(shipped) -> None:  # noqa: ANN001
    c = certificates(shipped, d=0.345)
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
