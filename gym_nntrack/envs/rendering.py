"""Headless ``rgb_array`` frames of a tracking env (matplotlib Agg, imported lazily).

One dial per tracked output: the output drawn as a pendulum rod at angle ``y`` (0 = upright,
positive counter-clockwise), the requested reference as a dashed blue line and the applied one
(e.g. the governor's ``r_hat``) as a dotted green line. A key at the top names the two lines;
the text at the bottom gives ``y``, both references and the plant input ``u = k_xi xi + u~``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["TrackingRenderer"]


class TrackingRenderer:
    """Draws frames of ``size x (n_r * size)`` pixels on a reusable Agg canvas."""

    def __init__(self, n_r: int, size: int = 256) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        dpi = 64
        self.fig = Figure(figsize=(n_r * size / dpi, size / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        self.axes = [self.fig.add_subplot(1, n_r, j + 1) for j in range(n_r)]
        self._artists: list[tuple[Any, Any, Any, Any]] = []
        for ax in self.axes:
            ax.set_xlim(-1.2, 1.2)
            ax.set_ylim(-1.2, 1.2)
            ax.set_aspect("equal")
            ax.axis("off")
            ax.add_patch(_circle(0.05))
            (rod,) = ax.plot([0, 0], [0, 1], color="#cc4d4d", lw=6, solid_capstyle="round")
            (req,) = ax.plot([0, 0], [0, 1.1], color="tab:blue", ls="--", lw=2)
            (app,) = ax.plot([0, 0], [0, 1.1], color="tab:green", ls=":", lw=2)
            ax.text(-1.15, 1.12, "-- requested r", fontsize=8, color="tab:blue", family="monospace")
            ax.text(0.05, 1.12, ".. applied r", fontsize=8, color="tab:green", family="monospace")
            text = ax.text(-1.15, -1.15, "", fontsize=8, family="monospace", va="bottom")
            self._artists.append((rod, req, app, text))

    def draw(
        self,
        y: NDArray[np.float64],
        r_req: NDArray[np.float64],
        r_app: NDArray[np.float64],
        u: NDArray[np.float64],
    ) -> NDArray[np.uint8]:
        """Render one frame and return it as an ``(H, W, 3)`` uint8 array."""
        for j, (rod, req, app, text) in enumerate(self._artists):
            for line, angle, length in ((rod, y[j], 1.0), (req, r_req[j], 1.1), (app, r_app[j], 1.1)):
                line.set_data([0.0, -length * np.sin(angle)], [0.0, length * np.cos(angle)])
            uj = u[j] if j < len(u) else float("nan")
            text.set_text(
                f"y={y[j]:+.3f} u={uj:+.2f}\nr requested={r_req[j]:+.3f}\nr applied  ={r_app[j]:+.3f}"
            )
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        """Drop the figure."""
        self.fig.clear()


def _circle(radius: float) -> Any:
    from matplotlib.patches import Circle

    return Circle((0.0, 0.0), radius, color="black")
