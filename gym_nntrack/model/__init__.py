"""The model of the paper's section 2: the plant, the activations, the network and the loop.

- :mod:`~gym_nntrack.model.plant`: the discrete-time plant ``x+ = A x + B u``, ``y = C x``
  (:class:`Plant`, :func:`pendulum`; docs/design.md section 2);
- :mod:`~gym_nntrack.model.activations`: the activations and their slopes (:class:`Activation`);
- :mod:`~gym_nntrack.model.network`: the feed-forward network ``kappa`` and its ``.npz`` format
  (:class:`Network`);
- :mod:`~gym_nntrack.model.loop`: the tracking loop with the integrator, its steady state
  ``xt*(r)`` and ``v*(r)`` (:class:`TrackingLoop`, :func:`integral_lqr`);
- :mod:`~gym_nntrack.model.steady_state`: the one evaluation of ``xt*(r)`` of a network
  controller (:class:`~gym_nntrack.model.steady_state.SteadyStateMap`).
"""

from gym_nntrack.model.activations import Activation, get_activation
from gym_nntrack.model.loop import SteadyState, TrackingLoop, input_maps, integral_lqr
from gym_nntrack.model.network import Network, NetworkFormatError, default_network
from gym_nntrack.model.plant import Plant, pendulum

__all__ = [
    "Activation",
    "get_activation",
    "Network",
    "NetworkFormatError",
    "default_network",
    "Plant",
    "pendulum",
    "SteadyState",
    "TrackingLoop",
    "input_maps",
    "integral_lqr",
]
