"""The retry ladder (gym_nntrack/certify/attempts.py)."""

from __future__ import annotations

import numpy as np
from _certify_nets import lqr_gains, saturated_net

from gym_nntrack import certify
from gym_nntrack.certify.attempts import LADDER, LOWRANK_EXTRA, Attempt, ladder
from gym_nntrack.certify.backends import get_backend


def test_each_backend_runs_its_rungs_once() -> None:
    assert ladder(get_backend("clarabel")) == LADDER == ladder(get_backend("cvxpy"))
    low = ladder(get_backend("lowrank"))  # no re-centring, no settings: one solve per (scaled, margin)
    assert [(a.scaled, a.margin) for a in low] == [(True, 1.0), (False, 1.0), (True, 30.0), (True, 300.0)]
    assert low[-1] is LOWRANK_EXTRA


def test_a_rung_reads_as_it_is_solved() -> None:
    rung = Attempt(scaled=False, recenter=1e-3, settings={"max_step_fraction": 0.95})
    assert rung.describe(3e-5) == "unscaled eps=3e-05 re-centred max_step_fraction=0.95"
    assert Attempt(scaled=True).describe(1e-6) == "scaled eps=1e-06"


def test_the_first_rung_certifies_an_easy_instance_and_records_it() -> None:
    cert = certify(saturated_net(), theorem="local", d=0.4, k_xi=lqr_gains()[1], solver="clarabel")
    assert cert.certified and cert.solver["attempt"] == 1 and cert.solver["backend"] == "clarabel"
    assert cert.solver["settings"]["tol_feas"] == 1e-7  # the ladder's Clarabel tolerances
    assert np.all(cert.lam >= 0)  # repaired: no negative multiplier


def _claim_infeasible(monkeypatch, status: str) -> list[float]:  # type: ignore[no-untyped-def]
    """Every lowrank solve reports ``status`` and no dual point verifies; the solves' margins."""
    import dataclasses

    from gym_nntrack.certify import attempts
    from gym_nntrack.certify.backends.structure import StructureSDP

    margins: list[float] = []
    solve = StructureSDP.solve

    def claim(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        margins.append(kwargs["eps"])
        return dataclasses.replace(solve(self, *args, **kwargs), status=status, P=None, Q=None, lam=None)

    monkeypatch.setattr(StructureSDP, "solve", claim)
    monkeypatch.setattr(attempts, "farkas_evidence", lambda *args: "stub: no dual point")
    return margins


def test_the_ladder_stops_at_an_unverified_infeasibility_claim(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from gym_nntrack.certify.attempts import STOP_AFTER_INFEASIBLE

    margins = _claim_infeasible(monkeypatch, "infeasible")
    cert = certify(saturated_net(), theorem="local", d=0.4, k_xi=lqr_gains()[1], solver="lowrank")
    assert cert.status == "not_certified" and len(margins) == 1
    assert "no verified dual certificate (stub: no dual point)" in cert.reason
    assert cert.reason.endswith(STOP_AFTER_INFEASIBLE)


def test_an_inaccurate_infeasibility_claim_runs_the_other_rungs(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    margins = _claim_infeasible(monkeypatch, "infeasible_inaccurate")
    cert = certify(saturated_net(), theorem="local", d=0.4, k_xi=lqr_gains()[1], solver="lowrank")
    assert cert.status == "not_certified" and len(margins) == len(ladder(get_backend("lowrank")))
    assert "ladder stopped" not in cert.reason


def test_the_reason_names_neurons_linear_on_their_boxes() -> None:
    """A neuron with ``(beta - alpha)^2 < 16 gamma |alpha beta|`` (a relu on a positive box,
    outward-rounded) is named in the reason of an unverified claim; a real sector and a dead
    neuron (``alpha beta = 0``, the bound says nothing) are not."""
    from types import SimpleNamespace

    from gym_nntrack.certify.attempts import _linear_note

    s = SimpleNamespace(n_xt=3, n=4)
    sec = SimpleNamespace(
        alpha=np.array([1.0 - 1e-16, 0.5, 0.0, 0.3]), beta=np.array([1.0, 0.9, 1e-300, 0.3 + 1e-3])
    )
    note = _linear_note(s, sec)  # type: ignore[arg-type]
    assert note.startswith("; 1 of 4 neurons are linear on their boxes")
    sec.alpha[0] = 0.9
    assert _linear_note(s, sec) == ""  # type: ignore[arg-type]
