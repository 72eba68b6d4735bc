"""Activation validation (an invalid activation would make the interval bounds unsound)."""

import numpy as np
import pytest

from gym_nntrack.certify.sectors import propagate_boxes
from gym_nntrack.model.activations import Activation, get_activation
from gym_nntrack.model.network import Network


@pytest.mark.parametrize(
    ("kind", "params", "match"),
    [
        ("leaky_relu", (-2.0,), "slope >= 0"),
        ("hardtanh", (1.0, -1.0), "min < max"),
        ("hardtanh", (0.0, np.inf), "finite"),
        ("tanh", (1.0,), "no parameters"),
        ("swish", (), "unknown activation"),
    ],
)
def test_invalid_activations_are_refused(kind, params, match):
    with pytest.raises(ValueError, match=match):
        Activation(kind, params)


def test_parsing_defaults_and_errors():
    assert get_activation("leaky_relu").params == (0.01,)
    assert get_activation("clip").params == (-1.0, 1.0)
    assert get_activation("hardtanh(-2, 3)") == Activation("hardtanh", (-2.0, 3.0))
    with pytest.raises(ValueError, match="hardtanh"):
        get_activation("hardtanh(2,1)")
    with pytest.raises(ValueError, match="numbers"):
        get_activation("leaky_relu(a)")


def test_overflowing_interval_bounds_name_the_layer():
    net = Network(
        (np.ones((2, 1)), 1e200 * np.ones((2, 2)), np.ones((1, 2))),
        (np.zeros(2),) * 2 + (np.zeros(1),),
        ("relu", "relu"),
    )
    with pytest.raises(ValueError, match="hidden layer 2 overflow"):
        propagate_boxes(net, np.full(2, -1e200), np.full(2, 1e200))
    with pytest.raises(ValueError, match="finite"):
        propagate_boxes(net, np.full(2, -np.inf), np.zeros(2))
