"""Tests of gym_nntrack.envs.rendering: the frame names the requested and the applied reference."""

from __future__ import annotations

import numpy as np

from gym_nntrack.envs.rendering import TrackingRenderer


def _texts(renderer: TrackingRenderer) -> list[str]:
    return [t.get_text() for ax in renderer.axes for t in ax.texts]


def test_frame_text_shows_both_references() -> None:
    rend = TrackingRenderer(n_r=1, size=128)
    frame = rend.draw(np.array([0.1]), np.array([-1.0]), np.array([-0.2]), np.array([0.3]))
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
    texts = "\n".join(_texts(rend))
    assert "requested=-1.000" in texts
    assert "applied  =-0.200" in texts
    assert "-- requested r" in texts and ".. applied r" in texts  # the key of the two lines
    rod, req, app, _ = rend._artists[0]
    assert req.get_linestyle() == "--" and app.get_linestyle() == ":"
    # the applied line points at the applied reference, the requested one at the request
    np.testing.assert_allclose(app.get_xdata()[1], -1.1 * np.sin(-0.2))
    np.testing.assert_allclose(req.get_xdata()[1], -1.1 * np.sin(-1.0))
    rend.close()


def test_one_dial_per_reference() -> None:
    rend = TrackingRenderer(n_r=2, size=64)
    frame = rend.draw(np.zeros(2), np.array([0.5, -0.5]), np.array([0.4, -0.4]), np.zeros(2))
    assert frame.shape == (64, 128, 3)
    texts = _texts(rend)
    assert any("requested=+0.500" in t for t in texts) and any("applied  =-0.400" in t for t in texts)
    rend.close()
