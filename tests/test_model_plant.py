"""Tests of gym_nntrack.model.plant: the pendulum of docs/design.md section 1 and Plant validation."""

from __future__ import annotations

import numpy as np
import pytest
from _tracking_helpers import mimo_plant
from scipy.linalg import expm

from gym_nntrack import Plant, pendulum
from gym_nntrack.model.plant import PlantTypeError, as_plant


def _zoh(Ac: np.ndarray, Bc: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold by the block-matrix exponential (independent of control.c2d)."""
    n, m = Bc.shape
    E = expm(np.block([[Ac, Bc], [np.zeros((m, n)), np.zeros((m, m))]]) * Ts)
    return E[:n, :n], E[:n, n:]


def test_pendulum_matches_design_numbers() -> None:
    p = pendulum()
    # docs/design.md section 1, printed to 6 digits
    assert np.allclose(p.A, [[1.003600, 0.017578], [0.344887, 0.769222]], atol=5e-7)
    assert np.allclose(p.B, [[0.004892], [0.468755]], atol=5e-7)
    assert np.array_equal(p.C, [[1.0, 0.0]]) and p.Ts == 0.02
    assert np.allclose(sorted(np.linalg.eigvals(p.A).real), [0.7457, 1.0271], atol=1e-4)
    assert (p.n_x, p.n_u, p.n_r) == (2, 1, 1)


@pytest.mark.parametrize("m, L, mu, g, Ts", [(0.15, 0.5, 0.5, 9.81, 0.02), (0.3, 0.8, 0.1, 9.81, 0.05)])
def test_pendulum_is_the_zoh_of_the_physics(m: float, L: float, mu: float, g: float, Ts: float) -> None:
    Ac = np.array([[0.0, 1.0], [g / L, -mu / (m * L**2)]])
    A, B = _zoh(Ac, np.array([[0.0], [1.0 / (m * L**2)]]), Ts)
    p = pendulum(m=m, L=L, mu=mu, g=g, Ts=Ts)
    assert np.allclose(p.A, A, rtol=1e-10, atol=1e-12) and np.allclose(p.B, B, rtol=1e-10, atol=1e-12)
    _, B_printed = _zoh(Ac, np.array([[0.0], [g / L]]), Ts)
    assert np.allclose(pendulum(m=m, L=L, mu=mu, g=g, Ts=Ts, input_gain="printed").B, B_printed, rtol=1e-10)
    assert np.array_equal(pendulum(output="printed").C, [[0.0, 1.0]])


def test_pendulum_bad_arguments() -> None:
    for kwargs in ({"m": -1.0}, {"L": 0.0}, {"Ts": np.nan}, {"g": np.inf}):
        with pytest.raises(ValueError, match="pendulum"):
            pendulum(**kwargs)
    with pytest.raises(ValueError, match="input_gain"):
        pendulum(input_gain="paper")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="output"):
        pendulum(output="velocity")  # type: ignore[arg-type]


def test_mimo_plant() -> None:
    p = mimo_plant()
    assert (p.n_x, p.n_u, p.n_r) == (3, 2, 2)
    assert p == Plant(p.A, p.B, p.C, p.Ts) and p.allclose(Plant(p.A + 1e-14, p.B, p.C, p.Ts))
    assert p != pendulum()


@pytest.mark.parametrize(
    "A, B, C, Ts, match",
    [
        (np.ones((2, 3)), np.ones((2, 1)), np.ones((1, 2)), 1.0, "square"),
        (np.eye(2), np.ones((3, 1)), np.ones((1, 2)), 1.0, "rows"),
        (np.eye(2), np.ones((2, 1)), np.ones((1, 3)), 1.0, "columns"),
        (np.eye(2), np.ones((2, 2)), np.ones((1, 2)), 1.0, "n_u = n_r"),
        (np.eye(2), np.ones((2, 1)), np.ones((2, 2)), 1.0, "n_u = n_r"),
        ([[np.nan, 0], [0, 1]], np.ones((2, 1)), np.ones((1, 2)), 1.0, "NaN"),
        (np.eye(2), np.ones((2, 1)), np.ones((1, 2)), 0.0, "Ts"),
        (np.eye(2), np.ones((2, 1)), np.ones((1, 2)), -1.0, "Ts"),
        ("abc", np.ones((2, 1)), np.ones((1, 2)), 1.0, "numeric"),
        (np.ones((2, 2, 2)), np.ones((2, 1)), np.ones((1, 2)), 1.0, "2-D"),
    ],
)
def test_plant_validation(A: object, B: object, C: object, Ts: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Plant(A, B, C, Ts)


def test_plant_is_read_only_and_round_trips(tmp_path) -> None:
    p = mimo_plant()
    with pytest.raises(ValueError):
        p.A[0, 0] = 2.0
    assert Plant.from_dict(p.to_dict()) == p
    path = tmp_path / "plant.npz"
    p.save(str(path))
    assert Plant.load(str(path)) == p
    with pytest.raises(ValueError, match="lacks"):
        Plant.from_dict({"A": p.A})
    with pytest.raises(ValueError, match="plant file not found"):
        Plant.load(str(tmp_path / "missing.npz"))
    np.savez(tmp_path / "no_ts.npz", A=p.A, B=p.B, C=p.C)
    with pytest.raises(ValueError, match="lacks Ts"):
        Plant.load(str(tmp_path / "no_ts.npz"))
    np.savez(tmp_path / "vector_ts.npz", A=p.A, B=p.B, C=p.C, Ts=np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="scalar"):
        Plant.load(str(tmp_path / "vector_ts.npz"))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read plant file"):
        Plant.load(str(tmp_path / "bad.npz"))
    np.save(tmp_path / "single.npy", np.eye(2))
    with pytest.raises(ValueError, match="single array"):
        Plant.load(str(tmp_path / "single.npy"))
    # a single-input B given as a row is accepted as the column it means
    assert Plant(np.eye(2), [[0.0, 1.0]], [[1.0, 0.0]]).B.shape == (2, 1)


# ------------------------------------------------------------------ python-control interop
def test_from_statespace_round_trip() -> None:
    import control

    p = pendulum()
    q = Plant.from_statespace(control.ss(p.A, p.B, p.C, 0, p.Ts))
    assert q == p
    back = p.to_statespace()
    assert control.isdtime(back, strict=True) and back.dt == p.Ts
    np.testing.assert_array_equal(back.D, np.zeros((1, 1)))
    assert Plant.from_statespace(back) == p
    m = mimo_plant()
    assert Plant.from_statespace(m.to_statespace()) == m


def test_from_statespace_clear_errors() -> None:
    import control

    p = pendulum()
    with pytest.raises(ValueError, match="direct feedthrough D"):
        Plant.from_statespace(control.ss(p.A, p.B, p.C, 0.1, p.Ts))
    with pytest.raises(ValueError, match="continuous-time.*c2d"):
        Plant.from_statespace(control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0]], 0))
    with pytest.raises(ValueError, match="without a sampling time"):
        Plant.from_statespace(control.ss(p.A, p.B, p.C, 0, True))
    with pytest.raises(TypeError, match="control.StateSpace"):
        Plant.from_statespace(control.tf([1], [1, 2], 0.1))
    with pytest.raises(ValueError, match="n_u = n_r"):  # Plant's own checks still apply
        Plant.from_statespace(control.ss(p.A, np.hstack([p.B, p.B]), p.C, 0, p.Ts))


def test_as_plant() -> None:
    import control

    p = pendulum()
    assert as_plant(p) is p
    assert as_plant(control.ss(p.A, p.B, p.C, 0, p.Ts)) == p
    for bad in ("pendulum", np.eye(2), control.tf([1], [1, 2], 0.1)):
        with pytest.raises(PlantTypeError, match="plant must be a gym_nntrack.Plant or a discrete"):
            as_plant(bad)
    assert issubclass(PlantTypeError, TypeError) and issubclass(PlantTypeError, ValueError)


def test_statespace_accepted_wherever_a_plant_is_taken() -> None:
    """certify, TrackingLoop, input_maps, integral_lqr and the env take a discrete StateSpace."""
    import control

    from gym_nntrack import (
        LinearTrackingEnv,
        TrackingLoop,
        certify,
        default_network,
        input_maps,
        integral_lqr,
    )

    p = pendulum()
    ss = control.ss(p.A, p.B, p.C, 0, p.Ts)
    cert = certify(default_network(), plant=ss, theorem="local", d=0.345)
    ref = certify(default_network(), plant=p, theorem="local", d=0.345)
    assert cert.certified and cert.plant == p and cert.trace_P == pytest.approx(ref.trace_P, rel=1e-9)
    assert TrackingLoop(ss).plant == p
    for a, b in zip(input_maps(ss, "state_reference"), input_maps(p, "state_reference"), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(
        integral_lqr(ss, np.eye(3), np.eye(1)), integral_lqr(p, np.eye(3), np.eye(1)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert LinearTrackingEnv(plant=ss).plant == p
    with pytest.raises(ValueError, match="direct feedthrough"):
        certify(default_network(), plant=control.ss(p.A, p.B, p.C, 1.0, p.Ts))
    with pytest.raises(ValueError, match="continuous-time"):
        LinearTrackingEnv(plant=control.ss(p.A, p.B, p.C, 0))
