"""``nntrack info``: the pendulum plant and its tracking-loop matrices."""

from __future__ import annotations

import argparse

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: digits printed after the decimal point
PRECISION = 6


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``info`` subcommand."""
    p = sub.add_parser("info", help="print the pendulum plant and tracking-loop matrices")
    p.add_argument("--k-xi", type=float, default=1.0, help="integrator gain (default 1)")
    p.add_argument(
        "--input-gain",
        choices=("physical", "printed"),
        default="physical",
        help="pendulum input gain: physical 1/(m L^2) (default) or the paper's printed g/L",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print A, B, C, At, Bt, Br, A_a, M, M_u."""
    from gym_nntrack.model.loop import TrackingLoop
    from gym_nntrack.model.plant import pendulum

    plant = pendulum(input_gain=args.input_gain)
    loop = TrackingLoop(plant, k_xi=args.k_xi)
    with np.printoptions(precision=PRECISION, suppress=True):
        print(f"linearised inverted pendulum (ZOH, Ts = {plant.Ts} s, B input gain: {args.input_gain})")
        for name, mat in (
            ("A", plant.A),
            ("B", plant.B),
            ("C", plant.C),
            ("At", loop.At),
            ("Bt", loop.Bt),
            ("Br", loop.Br),
            ("A_a", loop.Aa),
            ("M", loop.M),
            ("M_u", loop.M_u),
        ):
            print(f"{name} =\n{for_display(mat)}")
        print(f"eig(A) = {for_display(np.linalg.eigvals(plant.A))}")
    return 0


def for_display(values: ArrayLike) -> NDArray[np.floating] | NDArray[np.complexfloating]:
    """``values`` with every entry that prints as zero at :data:`PRECISION` digits set to ``+0``.

    Rounding noise such as ``M[1] = -4.6e-15`` (from solving ``A_a [x*; u*] = [0; r]``) and IEEE
    ``-0.0`` (e.g. ``-C`` in ``At``) would otherwise print as ``-0.``.
    """
    arr = np.asarray(values)
    if np.iscomplexobj(arr):
        return for_display(arr.real) + 1j * for_display(arr.imag)
    arr = arr.astype(np.float64)
    return np.where(np.abs(arr) < 0.5 * 10.0**-PRECISION, 0.0, arr) + 0.0
