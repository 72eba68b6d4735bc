"""Resource limits of :func:`gym_nntrack.certify`: a wall-clock time limit and a memory budget.

**Time limit** (``certify(..., time_limit=S)``, ``nntrack certify --time-limit S``). A deadline
is set for the call (:func:`deadline`, a context variable); it is checked before every solve
attempt, passed to Clarabel as its ``time_limit`` setting, and checked at every iteration of
the low-rank primal-dual method. When it passes, ``certify`` returns ``not_certified`` with a
reason starting ``"time limit"`` (a certificate completed before the deadline is kept: it has
been verified). The structure assembly before the first solve is not interrupted; the memory
budget bounds its size.

**Memory budget** (``certify(..., memory_budget=BYTES)``, ``--memory-budget GB``, default
:data:`DEFAULT_MEMORY_BUDGET` = 4 GiB). :func:`estimate_memory` predicts the peak memory of a
certification from the LMI size alone, before anything is built; :func:`check_memory` refuses
(:class:`ResourceLimitError`, a ``ValueError``: exit code 2 on the CLI) when the estimate is
above the budget. The estimate is deliberately pessimistic; it was fitted to peak resident
memory measured on random 2-layer tanh networks (Thm 2, this machine, ``ru_maxrss``; the
interpreter with numpy/scipy alone is 63 MB):

- Clarabel (``clarabel``/``cvxpy``), one dense PSD cone of ``m = n_xt + n`` rows (``+ n_r``
  for Thm 3): its scaling matrices are dense in the ``t = m (m + 1) / 2`` triangle entries,
  ``64 t^2`` bytes (measured: 2x16 169 MB, 2x32 433 MB; estimated 324 MB and 617 MB);
- ``lowrank``: dense ``m x m`` blocks and the dense Newton system of the ``N`` decision
  variables (``P``, ``Q``, ``Lambda``), ``384 max(m, N)^2`` bytes (measured: 2x64 147 MB,
  2x128 166 MB, 2x256 231 MB; estimated 307 MB, 325 MB and 398 MB);

plus a fixed 300 MiB for the interpreter and libraries. With the default budget Clarabel is
refused above about 120 LMI rows and ``lowrank`` above about 3000 (2x1024 runs, 2x2048 is
refused; the audit's 2x4096 crashed with a ``MemoryError``).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import time
from collections.abc import Iterator

__all__ = [
    "DEFAULT_MEMORY_BUDGET",
    "ResourceLimitError",
    "estimate_memory",
    "check_memory",
    "deadline",
    "expired",
    "remaining",
    "TIME_LIMIT_REASON",
]

#: default memory budget of one certification (bytes)
DEFAULT_MEMORY_BUDGET = 4 * 2**30
#: how a reason that ran out of time starts
TIME_LIMIT_REASON = "time limit"
_BASE_BYTES = 300 * 2**20

_DEADLINE: contextvars.ContextVar[float | None] = contextvars.ContextVar("nntrack_deadline", default=None)


class ResourceLimitError(ValueError):
    """A certification refused before it starts: its estimated memory exceeds the budget."""


def estimate_memory(n_xt: int, n_neurons: int, n_r: int, theorem: str, backend: str) -> int:
    """Pessimistic peak memory (bytes) of one certification (module docstring).

    Parameters
    ----------
    n_xt, n_neurons, n_r : int
        Loop state size, hidden neurons, reference size.
    theorem : {"global", "local", "reference-set"}
    backend : {"clarabel", "cvxpy", "lowrank"}
    """
    m = n_xt + n_neurons + (n_r if theorem == "reference-set" else 0)
    n_vars = n_xt * (n_xt + 1) // 2 + n_neurons + (n_r * (n_r + 1) // 2 if theorem == "reference-set" else 0)
    if backend in ("clarabel", "cvxpy"):
        t = m * (m + 1) // 2
        return _BASE_BYTES + 64 * t * t
    return _BASE_BYTES + 384 * max(m, n_vars) ** 2


def check_memory(
    n_xt: int, n_neurons: int, n_r: int, theorem: str, backend: str, budget: float | None = None
) -> int:
    """Raise :class:`ResourceLimitError` when :func:`estimate_memory` exceeds ``budget``.

    Returns the estimate (bytes). ``budget`` defaults to :data:`DEFAULT_MEMORY_BUDGET`.
    """
    limit = DEFAULT_MEMORY_BUDGET if budget is None else float(budget)
    if not (math.isfinite(limit) and limit > 0):
        raise ValueError(f"memory budget must be a positive number of bytes, got {budget!r}")
    need = estimate_memory(n_xt, n_neurons, n_r, theorem, backend)
    if need > limit:
        raise ResourceLimitError(
            f"refused before allocating: certifying {n_neurons} neurons (LMI of "
            f"{n_xt + n_neurons} rows) with solver {backend!r} needs an estimated {need / 2**30:.3g} GiB, "
            f"above the memory budget of {limit / 2**30:.3g} GiB (raise it with memory_budget= or "
            "--memory-budget, or use solver 'lowrank')"
        )
    return need


@contextlib.contextmanager
def deadline(seconds: float | None) -> Iterator[None]:
    """Set a deadline ``seconds`` from now for the block (None: no limit; nesting keeps the earlier)."""
    if seconds is None:
        yield
        return
    s = float(seconds)
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"time_limit must be a positive number of seconds, got {seconds!r}")
    end = time.monotonic() + s
    outer = _DEADLINE.get()
    token = _DEADLINE.set(end if outer is None else min(outer, end))
    try:
        yield
    finally:
        _DEADLINE.reset(token)


def remaining() -> float | None:
    """Seconds left before the current deadline (None without one; may be negative)."""
    end = _DEADLINE.get()
    return None if end is None else end - time.monotonic()


def expired() -> bool:
    """True when a deadline is set and has passed."""
    left = remaining()
    return left is not None and left <= 0
