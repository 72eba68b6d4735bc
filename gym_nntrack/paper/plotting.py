"""Plots of certified regions, steady-state manifolds and trajectories (notebook friendly).

Every function draws on a given matplotlib ``Axes`` (or a new one) and returns it, in the
style of ``control``'s plotting helpers. Nothing here is imported by ``gym_nntrack``
itself, so matplotlib is only loaded when plotting.

The certified sets are ellipsoids in the augmented state ``xt`` (paper, Thm 2: E_P; Thm 3:
E_{P,Q}(r_nom) cut at a reference r). In two chosen coordinates they are shown either as a
*slice* through the ellipsoid's centre ``xt*(r)`` (other coordinates fixed at the centre)
or as a *projection* (shadow): a state lies in the ellipsoid only if its projection lies in
the projected ellipse, so trajectories are best compared against projections.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from gym_nntrack.certify.certificate import Certificate

__all__ = [
    "plot_certified_ellipse",
    "plot_ellipse_union",
    "plot_manifold",
    "plot_trajectory",
    "plot_time_series",
    "STATE_LABELS",
    "OUTPUT_LABEL",
    "INPUT_LABEL",
]

#: axis labels of the pendulum's augmented state ``[theta, theta_dot, xi]``; the integrator
#: ``xi+ = xi + r - y`` sums angle errors once per step, so ``xi`` is in rad
STATE_LABELS = (r"$\theta$ [rad]", r"$\dot\theta$ [rad/s]", r"$\xi$ [rad]")
#: the pendulum's output (the angle)
OUTPUT_LABEL = r"angle $y = \theta$ [rad]"
#: the plant input is the total torque, integrator part plus the network's action
INPUT_LABEL = r"plant input $u = k_\xi \xi + \tilde u$ [N m]"


def _axes(ax: Axes | None) -> Axes:
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.figure().add_subplot()


def plot_certified_ellipse(
    cert: Certificate,
    r: ArrayLike | None = None,
    dims: tuple[int, int] = (0, 1),
    kind: Literal["slice", "projection"] = "projection",
    ax: Axes | None = None,
    **style: Any,
) -> Axes:
    """Draw the certified ellipse of ``cert`` at reference ``r`` (Thm 2 or Thm 3).

    For Thm 3 the ellipse at ``r`` is ``{xt: (xt - xt*(r))' P (xt - xt*(r)) <= 1 - (r -
    r_nom)' Q (r - r_nom)}``; for Thm 2, ``r`` must be the certificate's reference (default:
    the certificate's own reference or ``r_nom``). See :meth:`Certificate.ellipse_slice`.
    """
    ax = _axes(ax)
    pts = cert.ellipse_slice(r, dims, kind=kind)
    if len(pts):
        ax.plot(pts[:, 0], pts[:, 1], **style)
    return ax


def plot_ellipse_union(
    cert: Certificate,
    references: Sequence[ArrayLike] | None = None,
    dims: tuple[int, int] = (0, 1),
    kind: Literal["slice", "projection"] = "projection",
    ax: Axes | None = None,
    n_refs: int = 13,
    fill: bool = True,
    **style: Any,
) -> Axes:
    """Draw Thm 3 ellipses for several references and shade their union (paper Fig. 2).

    The union over all admissible ``r`` is the region the reference governor makes
    reachable (paper section 3.4).
    """
    ax = _axes(ax)
    if references is None:
        lo, hi = cert.reference_range
        references = [np.array([v]) for v in np.linspace(lo[0], hi[0], n_refs)]
    style = {"color": "tab:red", "ls": "--", "lw": 0.9} | style
    label = style.pop("label", None)
    for r in references:
        pts = cert.ellipse_slice(r, dims, kind=kind)
        if not len(pts):
            continue
        ax.plot(pts[:, 0], pts[:, 1], label=label, **style)
        label = None
        if fill:
            ax.fill(pts[:, 0], pts[:, 1], color=style.get("color"), alpha=0.06, lw=0)
    return ax


def plot_manifold(
    cert: Certificate,
    dims: tuple[int, int] = (0, 1),
    r_range: tuple[float, float] | None = None,
    ax: Axes | None = None,
    n: int = 101,
    **style: Any,
) -> Axes:
    """Steady-state manifold ``xt*(r)`` over a scalar reference range (paper Fig. 2)."""
    ax = _axes(ax)
    if r_range is None:
        lo, hi = cert.reference_range
        lo0, hi0 = (float(lo[0]), float(hi[0])) if np.isfinite(lo[0]) else (-1.0, 1.0)
        pad = 0.5 * max(hi0 - lo0, 0.2)
        r_range = (lo0 - pad, hi0 + pad)
    rs = np.linspace(r_range[0], r_range[1], n)
    pts = np.array([cert.xt_star(np.array([r]))[list(dims)] for r in rs])
    style = {"color": "k", "lw": 1.2, "label": r"$\tilde x_*(r)$"} | style
    ax.plot(pts[:, 0], pts[:, 1], **style)
    return ax


def plot_trajectory(
    xts: ArrayLike, dims: tuple[int, int] = (0, 1), ax: Axes | None = None, **style: Any
) -> Axes:
    """Trajectory ``xt_k`` (``(steps, n_xt)``) in coordinates ``dims``, start marked."""
    ax = _axes(ax)
    xts = np.asarray(xts, dtype=np.float64)
    finite = np.all(np.isfinite(xts), axis=1)
    xts = xts[finite]
    (line,) = ax.plot(xts[:, dims[0]], xts[:, dims[1]], **style)
    ax.plot(xts[0, dims[0]], xts[0, dims[1]], "o", color=line.get_color(), ms=4)
    return ax


def plot_time_series(
    t: ArrayLike,
    y: ArrayLike,
    requested: ArrayLike,
    applied: ArrayLike,
    u: ArrayLike,
    axes: Sequence[Axes] | None = None,
) -> Sequence[Axes]:
    """Output, requested and applied reference (top) and plant input (bottom) over time.

    ``u`` is the total plant input ``k_xi xi + u~`` (the env's ``info["u"]``), not the action.
    """
    if axes is None:
        import matplotlib.pyplot as plt

        _, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    t = np.asarray(t)
    axes[0].plot(t, np.asarray(y), label="y")
    axes[0].plot(t, np.asarray(requested), "k--", lw=1, label="requested r")
    axes[0].plot(t, np.asarray(applied), "tab:red", lw=1, label=r"applied $\hat r$")
    axes[0].set_ylabel(OUTPUT_LABEL)
    axes[0].legend(loc="best")
    axes[1].plot(t, np.asarray(u), label="u")
    axes[1].set_ylabel(INPUT_LABEL)
    axes[1].set_xlabel("time [s]")
    return axes
