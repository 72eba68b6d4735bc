"""Sweeps of train -> export -> certify -> evaluate trials on Ray Tune (issue 15).

``agents.sweep.run(config)`` runs a sweep described by a :class:`SweepConfig` (or the path of
a YAML file, :func:`load_config`); ``nntrack sweep CONFIG.yaml`` is the command
(:mod:`agents.sweep.cli`). Modules:

- :mod:`agents.sweep.config` - the YAML schema as dataclasses (unknown keys rejected);
- :mod:`agents.sweep.trial` - one trial without Ray (train, export, certify, evaluate);
- :mod:`agents.sweep.runner` - Ray Tune: search space, trials, restore, failures;
- :mod:`agents.sweep.results` - the table, the best trial, the Pareto figure;
- :mod:`agents.sweep.cli` - the ``nntrack sweep`` parser (``register(subparsers)``).

Ray is imported only inside the functions that need it (``pip install -e ".[sweep]"``).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

from agents.sweep.config import SweepConfig, SweepConfigError, TrialConfig, load_config, parse_config

if TYPE_CHECKING:
    from agents.sweep.runner import SweepResult

__all__ = ["run", "SweepConfig", "SweepConfigError", "TrialConfig", "load_config", "parse_config"]


def run(
    config: SweepConfig | str | os.PathLike[str],
    address: str | None = None,
    resume: bool = False,
    **kwargs: Any,
) -> SweepResult:
    """Run (or ``resume``) a sweep: :func:`agents.sweep.runner.run` on a config or a YAML path."""
    from agents.sweep.runner import run as _run

    cfg = config if isinstance(config, SweepConfig) else load_config(config)
    return _run(cfg, address=address, resume=resume, **kwargs)
