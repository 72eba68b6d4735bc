"""Time limit and memory budget of certify (issue 16 item 7)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from gym_nntrack import Network, certify, default_network, limits
from gym_nntrack.limits import ResourceLimitError, check_memory, estimate_memory


def _wide(n: int, layers: int = 2, seed: int = 0) -> Network:
    rng = np.random.default_rng(seed)
    sizes = [3] + [n] * layers + [1]
    Ws = tuple(
        rng.normal(size=(sizes[i + 1], sizes[i])) * 0.3 / np.sqrt(sizes[i]) for i in range(len(sizes) - 1)
    )
    return Network(Ws, tuple(np.zeros(s) for s in sizes[1:]), ("tanh",) * layers)


def test_deadline_context() -> None:
    assert limits.remaining() is None and not limits.expired()
    with limits.deadline(100.0):
        left = limits.remaining()
        assert left is not None and 99.0 < left <= 100.0
        with limits.deadline(1e-9):  # nesting keeps the earlier deadline
            time.sleep(1e-3)
            assert limits.expired()
        assert not limits.expired()
    assert limits.remaining() is None
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="time_limit"), limits.deadline(bad):
            pass


def test_time_limit_gives_not_certified_with_the_reason() -> None:
    net = default_network()
    cert = certify(net, theorem="local", time_limit=1e-9)
    assert cert.status == "not_certified" and cert.reason.startswith("time limit")
    assert certify(net, theorem="local", time_limit=120.0).certified  # a generous limit changes nothing


@pytest.mark.parametrize("solver", ["lowrank", "clarabel"])
def test_time_limit_stops_a_long_solve(solver: str) -> None:
    """A network whose certification takes far longer than the limit ends soon after it."""
    net = _wide(120 if solver == "lowrank" else 40)
    t0 = time.perf_counter()
    cert = certify(net, theorem="local", solver=solver, time_limit=1.0)
    elapsed = time.perf_counter() - t0
    if cert.status == "not_certified":
        assert cert.reason.startswith("time limit"), cert.reason
    # the structure assembly and one iteration are not interrupted: allow slack on a loaded machine
    assert elapsed < 30.0, elapsed


def test_memory_budget_refuses_before_allocating() -> None:
    net = _wide(2048)
    t0 = time.perf_counter()
    with pytest.raises(ResourceLimitError, match="memory budget"):
        certify(net, theorem="local", solver="auto")
    assert time.perf_counter() - t0 < 5.0  # refused up front, nothing of GBs built
    with pytest.raises(ResourceLimitError, match="clarabel"):
        certify(_wide(300, layers=1), theorem="local", solver="clarabel")
    with pytest.raises(ValueError, match="memory budget"):
        check_memory(3, 10, 1, "local", "lowrank", budget=-1)


def test_estimate_grows_and_covers_the_papers_sizes() -> None:
    small = estimate_memory(3, 10, 1, "local", "clarabel")
    assert small < limits.DEFAULT_MEMORY_BUDGET
    assert estimate_memory(3, 2 * 128, 1, "local", "lowrank") < limits.DEFAULT_MEMORY_BUDGET
    assert estimate_memory(3, 2 * 4096, 1, "local", "lowrank") > limits.DEFAULT_MEMORY_BUDGET
    sizes = [estimate_memory(3, n, 1, "reference-set", "clarabel") for n in (10, 20, 40, 80)]
    assert sizes == sorted(sizes)
