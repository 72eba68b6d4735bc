"""gym_nntrack: NN tracking controllers with certified stability (Pauli et al., L4DC 2021).

Importing this package registers the Gymnasium environments and does not import torch or
Stable-Baselines3.
"""

from gym_nntrack._version import __version__
from gym_nntrack.certify import certify
from gym_nntrack.certify.certificate import Certificate, CertificateError
from gym_nntrack.certify.theorems import Theorem
from gym_nntrack.envs import LinearTrackingEnv, LinearTrackingVectorEnv
from gym_nntrack.governor import ReferenceGovernor, ReferenceGovernorWrapper, VectorReferenceGovernorWrapper
from gym_nntrack.model import (
    Activation,
    Network,
    NetworkFormatError,
    Plant,
    SteadyState,
    TrackingLoop,
    default_network,
    get_activation,
    input_maps,
    integral_lqr,
    pendulum,
)

__all__ = [
    "Theorem",
    "__version__",
    "Activation",
    "certify",
    "Certificate",
    "CertificateError",
    "get_activation",
    "LinearTrackingEnv",
    "LinearTrackingVectorEnv",
    "Network",
    "NetworkFormatError",
    "default_network",
    "Plant",
    "pendulum",
    "SteadyState",
    "TrackingLoop",
    "input_maps",
    "integral_lqr",
    "ReferenceGovernor",
    "ReferenceGovernorWrapper",
    "VectorReferenceGovernorWrapper",
]
