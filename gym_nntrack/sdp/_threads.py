"""BLAS thread limits of the solvers (threadpoolctl, issue 12)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

#: BLAS threads inside the solvers and the checks (issue 12). The factorisations here are of
#: matrices with at most a few hundred rows: a second thread gains little even on an idle machine,
#: and on a loaded one the threads wait for each other (measured: 29 iterations of a 67-row LMI took
#: 8 s on the shared 2-core machine with OpenBLAS's default of 2 threads)
BLAS_THREADS = 1
_F = Callable[..., Any]


@functools.cache
def _threadpools() -> Any:
    """One :class:`threadpoolctl.ThreadpoolController` (its construction scans the loaded
    libraries, ~6 ms; a limit on it afterwards costs ~10 us)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def blas_limited(fn: _F) -> _F:
    """Run ``fn`` with BLAS limited to :data:`BLAS_THREADS` threads (threadpoolctl), restored after."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with _threadpools().limit(limits=BLAS_THREADS, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper
