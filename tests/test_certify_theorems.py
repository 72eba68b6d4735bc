"""The Theorem type and the per-theorem setup (gym_nntrack/certify/theorems.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _certify_nets import lqr_gains, saturated_net

from gym_nntrack import Theorem, TrackingLoop, pendulum
from gym_nntrack.certify.lmi import lmi_structure
from gym_nntrack.certify.theorems import DEFAULT_D, check_choices, reference_row, region_rows, setup


def test_theorem_is_a_string_type() -> None:
    assert Theorem.parse("local") is Theorem.LOCAL and Theorem.LOCAL == "local"
    assert {"reference-set": 3}[Theorem.REFERENCE_SET] == 3  # hashes as its value
    assert json.dumps({"t": Theorem.GLOBAL}) == '{"t": "global"}' and f"{Theorem.LOCAL}" == "local"
    assert [t.label for t in Theorem] == ["Thm 1", "Thm 2", "Thm 3"]
    with pytest.raises(ValueError, match="unknown theorem 'thm2'; use one of global, local, reference-set"):
        Theorem.parse("thm2")


def _loop(integrator: bool = True) -> TrackingLoop:
    return TrackingLoop(pendulum(), lqr_gains()[1], integrator=integrator)


def test_region_rows_per_theorem() -> None:
    net, loop = saturated_net(gamma=0.7), _loop()
    first = lmi_structure(net, loop, "local").H
    assert region_rows(Theorem.GLOBAL, first, net, loop) is None
    np.testing.assert_array_equal(region_rows(Theorem.LOCAL, first, net, loop), first)
    rows = region_rows(Theorem.REFERENCE_SET, first, net, loop)
    assert rows.shape == (first.shape[0], loop.n_xt + loop.n_r)
    np.testing.assert_allclose(rows[:, loop.n_xt :], reference_row(net, loop))
    assert np.max(np.abs(reference_row(net, loop))) > 1e-3  # gamma != 1: the first layer sees r
    with pytest.raises(ValueError, match="integrator"):
        region_rows(Theorem.REFERENCE_SET, first, net, _loop(integrator=False))


def test_setup_fixes_the_steady_state_d_and_rule() -> None:
    net, loop = saturated_net(gamma=0.7), _loop()
    g = setup(Theorem.GLOBAL, net, loop, d=None, reference=None, r_nom=None, sectors="sound")
    assert g.rule == "global" and g.d is None and g.v_star is None
    loc = setup(Theorem.LOCAL, net, loop, d=None, reference=0.1, r_nom=None, sectors="paper")
    assert loc.rule == "sound"  # Thm 2 chords about its own steady state are sound either way
    np.testing.assert_array_equal(loc.d, np.full(net.layer_sizes[0], DEFAULT_D))
    np.testing.assert_allclose(loc.x_star, loop.steady_state(np.array([0.1]), net).x)
    ref = setup(Theorem.REFERENCE_SET, net, loop, d=0.3, reference=None, r_nom=0.05, sectors="paper")
    assert ref.rule == "paper" and ref.r_nom.tolist() == [0.05] and ref.G_r.shape == (net.layer_sizes[0], 1)
    np.testing.assert_allclose(ref.v_star, loop.steady_state(np.array([0.05]), net).v)
    with pytest.raises(ValueError, match="d must be positive"):
        setup(Theorem.LOCAL, net, loop, d=-0.1, reference=None, r_nom=None, sectors="sound")
    with pytest.raises(ValueError, match="reference must be a scalar or have 1 entries"):
        setup(Theorem.LOCAL, net, loop, d=None, reference=[0.1, 0.2], r_nom=None, sectors="sound")


def test_check_choices_names_what_the_theorem_does_not_take() -> None:
    check_choices(Theorem.REFERENCE_SET, "sound-tight", "range", True)
    with pytest.raises(ValueError, match="'sound-tight' are for theorem='reference-set'"):
        check_choices(Theorem.LOCAL, "sound-tight", "trace", True)
    with pytest.raises(ValueError, match="objective 'range' needs theorem='reference-set'"):
        check_choices(Theorem.GLOBAL, "sound", "range", True)
    with pytest.raises(ValueError, match="needs the integrator"):
        check_choices(Theorem.REFERENCE_SET, "sound", "trace", False)
