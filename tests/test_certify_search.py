"""The searches over d and the reference ball (gym_nntrack/certify/search.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _certify_nets import lqr_gains, saturated_net

from gym_nntrack import Certificate, certify
from gym_nntrack.certify.search import D_SCORES, d_score, optimize_d_search, set_score


def test_d_score_per_theorem() -> None:
    assert d_score(False, "local") is None and d_score(True, "global") is None
    assert d_score(True, "local") == D_SCORES["local"][0] == "volume"
    assert d_score(True, "reference-set") == "range" and d_score("union", "reference-set") == "union"
    with pytest.raises(ValueError, match="unknown d score 'size'"):
        d_score("size", "local")
    with pytest.raises(ValueError, match="does not apply to theorem 'local'"):
        d_score("range", "local")
    with pytest.raises(TypeError, match="optimize_d must be a bool or a score name"):
        d_score(1.5, "local")  # type: ignore[arg-type]


def test_the_search_keeps_the_best_d_and_reports_its_gain() -> None:
    """A fake solve whose score peaks at d = 0.5 per neuron: the search finds it from 0.2."""
    net = saturated_net()
    base = certify(net, theorem="local", d=0.3, k_xi=lqr_gains()[1])

    def attempt(d: np.ndarray) -> Certificate:  # the score reads P: volume of E_P, largest at d = 0.5
        c = float(np.exp(-np.sum(np.log(d / 0.5) ** 2)))
        return dataclasses.replace(base, P=base.P / c, fingerprint="")

    d, rep = optimize_d_search(attempt, np.full(3, 0.2), "volume")
    assert rep["n_solves"] > 10 and rep["gain"] > 1.0
    np.testing.assert_allclose(d, 0.5, rtol=0.15)
    assert set_score(attempt(d), "volume") >= set_score(attempt(np.full(3, 0.2)), "volume")
    not_certified = dataclasses.replace(base, status="not_certified", fingerprint="")
    assert set_score(not_certified, "volume") == -np.inf
