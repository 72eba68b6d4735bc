"""Tests of gym_nntrack.model.loop: augmented matrices, steady states, LQR tracking, regulation mode."""

from __future__ import annotations

import numpy as np
import pytest
from _tracking_helpers import independent_matrices, lqr_integral_gains, mimo_plant

from gym_nntrack import Network, Plant, TrackingLoop, input_maps, integral_lqr, pendulum
from gym_nntrack.model.loop import NoEquilibriumError, SingularSteadyStateError

CASES = [(pendulum(), 1.0), (pendulum(), 0.7), (mimo_plant(), np.array([[0.8, 0.1], [-0.2, 0.9]]))]


@pytest.mark.parametrize("plant, k_xi", CASES)
def test_augmented_matrices_equal_independent_construction(plant: Plant, k_xi: object) -> None:
    loop = TrackingLoop(plant, k_xi)
    K = np.asarray(k_xi) * np.eye(plant.n_r) if np.ndim(k_xi) == 0 else np.asarray(k_xi)
    At, Bt, Br = independent_matrices(plant, K)
    assert np.array_equal(loop.At, At) and np.array_equal(loop.Bt, Bt) and np.array_equal(loop.Br, Br)
    assert np.array_equal(loop.Ct, np.hstack([plant.C, np.zeros((plant.n_r, plant.n_r))]))
    assert loop.n_xt == plant.n_x + plant.n_r


@pytest.mark.parametrize("plant, k_xi", CASES)
def test_step_is_the_affine_map_over_random_rollouts(plant: Plant, k_xi: object) -> None:
    loop = TrackingLoop(plant, k_xi)
    K = np.asarray(k_xi) * np.eye(plant.n_r) if np.ndim(k_xi) == 0 else np.asarray(k_xi)
    At, Bt, Br = independent_matrices(plant, K)
    rng = np.random.default_rng(0)
    xt = rng.standard_normal(loop.n_xt)
    batch = rng.standard_normal((5, loop.n_xt))
    for _ in range(100):
        u, r = rng.standard_normal(plant.n_u), rng.standard_normal(plant.n_r)
        nxt = loop.step(xt, u, r)
        assert np.array_equal(nxt, xt @ At.T + u @ Bt.T + r @ Br.T)
        x, xi = xt[: plant.n_x], xt[plant.n_x :]
        # the same step written as plant + integrator, u_total = k_xi xi + u
        assert np.allclose(nxt[: plant.n_x], plant.A @ x + plant.B @ (K @ xi + u), rtol=1e-12, atol=1e-14)
        assert np.allclose(nxt[plant.n_x :], xi + r - plant.C @ x, rtol=1e-12, atol=1e-14)
        assert np.allclose(loop.plant_input(xt, u), K @ xi + u, rtol=1e-12)
        xt = nxt / max(1.0, np.max(np.abs(nxt)))
        ub, rb = rng.standard_normal((5, plant.n_u)), rng.standard_normal((5, plant.n_r))
        stepped = loop.step(batch, ub, rb)
        for i in range(5):
            assert np.allclose(stepped[i], loop.step(batch[i], ub[i], rb[i]), rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("plant", [pendulum(), mimo_plant()])
def test_steady_state_maps(plant: Plant) -> None:
    loop = TrackingLoop(plant)
    rng = np.random.default_rng(1)
    for _ in range(5):
        r = rng.uniform(-1, 1, plant.n_r)
        x, u = loop.M @ r, loop.M_u @ r
        assert np.allclose(plant.A @ x + plant.B @ u, x, atol=1e-12)  # equilibrium of the plant
        assert np.allclose(plant.C @ x, r, atol=1e-12)  # offset-free
    if plant.n_x == 2:  # the pendulum: x* = [r, 0] (docs/design.md section 2)
        assert np.allclose(loop.M, [[1.0], [0.0]], atol=1e-12)


def test_singular_steady_state_matrix() -> None:
    with pytest.raises(SingularSteadyStateError, match="singular"):
        TrackingLoop(pendulum(output="printed"))
    assert issubclass(SingularSteadyStateError, ValueError)
    reg = TrackingLoop(pendulum(output="printed"), integrator=False)  # regulation needs no A_a inverse
    assert reg.M is None and reg.n_xt == 2 and np.array_equal(reg.Br, np.zeros((2, 1)))


def test_bad_gain_and_reference() -> None:
    for k_xi, match in [(np.eye(2), "k_xi"), (0.0, "invertible"), (np.nan, "NaN")]:
        with pytest.raises(ValueError, match=match):
            TrackingLoop(pendulum(), k_xi)
    loop = TrackingLoop(mimo_plant())
    for r, match in [([0.1], "shape"), (0.2, "shape"), ([0.1, np.inf], "NaN")]:
        with pytest.raises(ValueError, match=match):
            loop.reference(r)
    assert loop.reference([0.1, 0.2]).shape == (2,)


@pytest.mark.parametrize("plant", [pendulum(), mimo_plant()])
def test_lqr_with_integrator_zero_offset(plant: Plant) -> None:
    """control.dlqr on [x; xi]: u = -K_x x - K_i xi; with k_xi = -K_i, kappa(x, r) = -K_x x."""
    K_x, K_i = lqr_integral_gains(plant)
    loop = TrackingLoop(plant, -K_i)
    assert np.max(np.abs(np.linalg.eigvals(loop.At - loop.Bt @ np.hstack([K_x, np.zeros_like(K_i)])))) < 1
    refs = np.array([[-0.2], [0.0], [0.1], [0.6]]) if plant.n_r == 1 else np.array([[0.3, -0.2], [-0.5, 0.1]])
    xt0 = np.zeros((len(refs), loop.n_xt))
    xt0[:, : plant.n_x] = np.random.default_rng(2).uniform(-0.5, 0.5, (len(refs), plant.n_x))
    xts, _ = loop.simulate(lambda x, r: -x @ K_x.T, xt0, refs, 2000)
    y = xts[-1][:, : plant.n_x] @ plant.C.T
    assert np.allclose(y, refs, atol=1e-10)  # zero offset
    ss = [loop.steady_state(r, lambda x, r: -K_x @ x) for r in refs]
    assert np.allclose(xts[-1], np.array([s.xt for s in ss]), atol=1e-9)


def _tanh_network(plant: Plant, seed: int = 0) -> Network:
    rng = np.random.default_rng(seed)
    Hx, Hr = input_maps(plant, "state_reference")
    n_in = plant.n_x + plant.n_r
    Ws = (
        0.5 * rng.standard_normal((5, n_in)),
        0.5 * rng.standard_normal((5, 5)),
        rng.standard_normal((plant.n_u, 5)),
    )
    bs = (0.1 * rng.standard_normal(5), 0.1 * rng.standard_normal(5), 0.1 * rng.standard_normal(plant.n_u))
    return Network(Ws, bs, ("tanh", "tanh"), Hx, Hr)


@pytest.mark.parametrize("plant", [pendulum(), mimo_plant()])
def test_steady_state_is_a_fixed_point_of_the_nn_loop(plant: Plant) -> None:
    net = _tanh_network(plant)
    loop = TrackingLoop(plant, 0.9)
    for r in np.random.default_rng(3).uniform(-0.5, 0.5, (4, plant.n_r)):
        ss = loop.steady_state(r, net)
        kappa = net.controller(ss.x, r)
        assert np.allclose(ss.kappa, kappa) and np.allclose(ss.u, loop.plant_input(ss.xt, kappa))
        assert np.allclose(loop.step(ss.xt, kappa, r), ss.xt, atol=1e-12)
        vs, ws = net.forward_layers(net.input(ss.x, r))
        assert np.allclose(ss.v, np.concatenate(vs)) and np.allclose(ss.w, np.concatenate(ws[:-1]))
        assert np.allclose(loop.xt_star(r, net), ss.xt)
    with pytest.raises(ValueError, match="input maps"):
        loop.steady_state(np.zeros(plant.n_r), Network(net.weights, net.biases))


def test_regulation_equilibrium() -> None:
    plant = pendulum()
    loop = TrackingLoop(plant, integrator=False)
    K = np.array([[7.0, 0.5]])
    ss = loop.steady_state([0.0], lambda x, r: -K @ x + 0.3)
    assert np.allclose(plant.A @ ss.x + plant.B @ ss.u, ss.x, atol=1e-10) and ss.xi.shape == (0,)
    with pytest.raises(NoEquilibriumError):  # x+ = x + 1: no equilibrium at all
        TrackingLoop(Plant([[1.0]], [[1.0]], [[1.0]]), integrator=False).steady_state(
            [0.0], lambda x, r: np.ones(1)
        )


def test_simulate_with_reference_schedule() -> None:
    loop = TrackingLoop(pendulum())
    xts, refs = loop.simulate(lambda x, r: np.zeros(1), np.zeros(3), lambda k, xt: [0.1 * k], 5)
    assert xts.shape == (6, 3) and refs.shape == (5, 1) and np.allclose(refs[:, 0], 0.1 * np.arange(5))
    assert np.allclose(xts[-1, 2], np.sum(refs[:, 0] - xts[:-1, 0]))  # the integrator sums r - y
    with pytest.raises(ValueError, match="xt0"):
        loop.simulate(lambda x, r: np.zeros(1), np.zeros(2), [0.0], 3)


def test_batched_xt_star_and_steady_input_map() -> None:
    """xt_star over a batch of references equals the single steady states; the steady-state
    network input is (Hx M + Hr) r."""
    plant = mimo_plant()
    loop = TrackingLoop(plant, np.array([[0.5, 0.1], [0.0, 0.7]]))
    rng = np.random.default_rng(2)
    n_in = plant.n_x + plant.n_r
    net = Network(
        (rng.standard_normal((4, n_in)), rng.standard_normal((plant.n_u, 4))), (np.zeros(4), np.zeros(2))
    )
    net = net.with_input_maps(*input_maps(plant, "state_reference"))
    refs = rng.uniform(-1, 1, (3, 5, plant.n_r))
    batch = loop.xt_star(refs, net)
    assert batch.shape == (3, 5, loop.n_xt)
    # the steady-state equations themselves: x* = A x* + B u*, C x* = r, u* = k_xi xi* + kappa*
    x, xi = batch[..., : plant.n_x], batch[..., plant.n_x :]
    u = xi @ loop.k_xi.T + net.controller(x, refs)
    np.testing.assert_allclose(x @ plant.A.T + u @ plant.B.T, x, atol=1e-12)
    np.testing.assert_allclose(x @ plant.C.T, refs, atol=1e-12)
    for idx in np.ndindex(3, 5):
        ss = loop.steady_state(refs[idx], net)
        np.testing.assert_allclose(batch[idx], ss.xt, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(
            loop.steady_input_map(net) @ refs[idx], net.input(ss.x, refs[idx]), atol=1e-12
        )
    with pytest.raises(ValueError, match="reference must have shape"):
        loop.xt_star(np.zeros((4, 3)), net)
    with pytest.raises(ValueError, match="NaN"):
        loop.xt_star(np.full((1, 2), np.nan), net)
    with pytest.raises(ValueError, match="integrator"):
        TrackingLoop(plant, integrator=False).steady_input_map(net)


@pytest.mark.parametrize("plant", [pendulum(), mimo_plant()])
def test_one_steady_state_for_a_network(plant: Plant) -> None:
    """Issue 13 item 2: the loop's xt_star, its steady_state and the certificate's level
    evaluator are one evaluation (SteadyStateMap), bit for bit; it agrees with the steady-state
    equations evaluated with the network as a black-box controller up to rounding."""
    from gym_nntrack.governor.level import LevelFunction

    net = _tanh_network(plant)
    loop = TrackingLoop(plant, 0.9)
    refs = np.random.default_rng(5).uniform(-0.5, 0.5, (40, plant.n_r))
    ours = loop.xt_star(refs, net)
    fn = LevelFunction(loop, net, np.eye(loop.n_xt))
    assert np.array_equal(ours, loop.steady_state_map(net).xt_star(refs))
    assert np.array_equal(ours, fn.xt_star(refs))
    # the black-box formula xi* = k_xi^-1 (M_u r - kappa(M r, r)) (a different evaluation order)
    blackbox = loop.xt_star(refs, net.controller)
    np.testing.assert_allclose(ours, blackbox, rtol=1e-12, atol=1e-14)
    assert not np.array_equal(ours[:, plant.n_x :], 0.0 * ours[:, plant.n_x :])  # not trivially zero
    for r, xt in zip(refs[:5], ours[:5], strict=True):
        ss = loop.steady_state(r, net)
        # the same evaluation in the same batch shape (BLAS may round a 1-row product differently)
        assert np.array_equal(ss.xt, fn.xt_star(r[None])[0]) and np.array_equal(ss.xt, loop.xt_star(r, net))
        assert np.array_equal(ss.xt, np.concatenate([ss.x, ss.xi]))
        np.testing.assert_allclose(ss.xt, xt, rtol=1e-14, atol=1e-16)
        assert np.array_equal(ss.kappa, fn.kappa(r[None])[0])
        vs, ws = net.forward_layers(net.input(ss.x, r))
        np.testing.assert_allclose(ss.v, np.concatenate(vs), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ss.w, np.concatenate(ws[:-1]), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ss.u, r @ loop.M_u.T, rtol=0, atol=0)


def test_steady_state_map_needs_the_integrator_and_input_maps() -> None:
    plant = pendulum()
    net = _tanh_network(plant)
    with pytest.raises(ValueError, match="integrator"):
        TrackingLoop(plant, integrator=False).steady_state_map(net)
    with pytest.raises(ValueError, match="input maps"):
        TrackingLoop(plant).steady_state_map(Network(net.weights, net.biases))
    with pytest.raises(ValueError, match="one reference"):
        TrackingLoop(plant).steady_state(np.zeros((3, plant.n_r)), net)


def test_integral_lqr_stabilises_the_augmented_loop_with_zero_offset() -> None:
    """integral_lqr: u = -Kx x + k_xi xi makes At - Bt Kx-feedback Schur stable (SISO and MIMO),
    and the loop with kappa = -Kx (x - M r) tracks r without offset."""
    for plant in (pendulum(), mimo_plant()):
        n_x, n_r = plant.n_x, plant.n_r
        Kx, k_xi = integral_lqr(plant, np.eye(n_x + n_r), np.eye(plant.n_u))
        assert Kx.shape == (plant.n_u, n_x) and k_xi.shape == (plant.n_u, n_r)
        loop = TrackingLoop(plant, k_xi)
        closed = loop.At - loop.Bt @ np.hstack([Kx, np.zeros((plant.n_u, n_r))])
        assert np.max(np.abs(np.linalg.eigvals(closed))) < 1.0
        r = np.linspace(-0.1, 0.1, n_r)
        M = loop.M

        def kappa(x, rr, M=M, Kx=Kx):
            return -(x - rr @ M.T) @ Kx.T

        xts, _ = loop.simulate(kappa, np.zeros((1, loop.n_xt)), r, 3000)
        np.testing.assert_allclose(xts[-1, 0, :n_x] @ plant.C.T, r, atol=1e-8)
    with pytest.raises(ValueError):
        integral_lqr(pendulum(), np.eye(2), np.eye(1))  # Q of the wrong size
