"""Sweep benchmarks (issue 15): Ray Tune against one process, and the largest sweep in 10 minutes.

1. **8 BC trials on 2 cores**, same run: the 8 trials (seeds 0-7, the same trial settings,
   of the size ``--trial``)
   one after another in this process (:func:`agents.sweep.trial.run_trial`, one torch
   thread), then as a sweep on a local Ray with ``num_cpus=2`` and 1 CPU per trial. The Ray
   start-up (``ray.init``) is timed apart from the sweep; the sweep time includes each Ray
   worker's first imports (torch, SB3, cvxpy), which a user pays too.
2. **The largest sweep in a time budget** (``--budget``, default 600 s): a grid larger than
   fits, run with ``stop.time_budget_s``; the trials that finished, the table and the Pareto
   figure (``docs/sweep_pareto.png``) are what the budget bought.

The machine's load average is printed before and after each part (the machine is shared).

Usage: ``python benchmarks/bench_sweep.py [--trial recipe|small] [--skip-compare] [--skip-largest]
[--budget S]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from typing import Any

#: trials of part 1 (``--trial``): ``recipe`` is the shipped network's BC recipe size (60 MPC
#: trajectories x 100 steps, 200 epochs; about 10 s on an idle core), ``small`` a trial of
#: about 2 s (20 x 50, 60 epochs), where Tune's per-trial overhead dominates
COMPARE_TRIALS: dict[str, dict[str, Any]] = {
    "recipe": {"imitation": {"trajectories": 60, "steps": 100, "epochs": 200}, "evaluate": {"episodes": 20}},
    "small": {
        "imitation": {"trajectories": 20, "steps": 50, "epochs": 60, "batch_size": 64},
        "evaluate": {"episodes": 20},
    },
}
#: trial of part 2: the default BC recipe's size (60 x 100 samples, 200 epochs), d optimised
LARGEST_TRIAL: dict[str, Any] = {
    "imitation": {"trajectories": 60, "steps": 100, "epochs": 200},
    "certify": {"optimize_d": True},
    "evaluate": {"episodes": 20},
}
LARGEST_SPACE: dict[str, Any] = {
    "seed": list(range(12)),
    "net_arch": [[5, 5], [8, 8], [16, 16]],
    "imitation.reference_l2": [0.0, 1e-3, 1e-2],
}


def _load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f} (2 cores)"


def compare(n_trials: int, trial: dict[str, Any]) -> None:
    """Part 1: sequential in one process vs Ray Tune on 2 CPUs."""
    import ray
    import torch

    from agents.sweep.config import parse_config, trial_from_dict
    from agents.sweep.runner import run
    from agents.sweep.trial import run_trial

    print(f"== {n_trials} BC trials: sequential (one process) vs Ray Tune (num_cpus=2, 1 CPU per trial)")
    print(_load())
    torch.set_num_threads(1)
    tmp = tempfile.mkdtemp(prefix="bench-sweep-")
    try:
        t0 = time.perf_counter()
        for seed in range(n_trials):
            run_trial(trial_from_dict(trial, {"seed": seed}), os.path.join(tmp, f"seq{seed}"))
        seq = time.perf_counter() - t0
        print(f"sequential: {seq:.1f} s ({seq / n_trials:.2f} s per trial); {_load()}")
        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        start = time.perf_counter() - t0
        try:
            space = {"seed": list(range(n_trials))}
            spec = {"name": "compare", "storage": tmp, "trial": trial, "space": space}
            cfg = parse_config({**spec, "resources": {"cpus_per_trial": 1}})
            t0 = time.perf_counter()
            res = run(cfg, figure=False)
            sweep = time.perf_counter() - t0
        finally:
            ray.shutdown()
        ok = sum(t.status == "ok" for t in res.trials)
        print(f"ray start-up: {start:.1f} s; ray sweep: {sweep:.1f} s ({ok}/{n_trials} ok); {_load()}")
        total = sweep + start
        print(f"speed-up sequential / sweep: {seq / sweep:.2f}x; including start-up: {seq / total:.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def largest(budget: float, figure: str) -> None:
    """Part 2: a grid larger than fits, stopped by ``stop.time_budget_s``."""
    from agents.sweep.config import parse_config
    from agents.sweep.results import save_figure, table
    from agents.sweep.runner import run

    n = 1
    for v in LARGEST_SPACE.values():
        n *= len(v)
    print(f"== the largest sweep in {budget:.0f} s: a grid of {n} trials, num_cpus=2, 1 CPU per trial")
    print(_load())
    tmp = tempfile.mkdtemp(prefix="bench-sweep-")
    try:
        cfg = parse_config({"name": "largest", "storage": tmp, "trial": LARGEST_TRIAL, "space": LARGEST_SPACE,
                            "resources": {"cpus_per_trial": 1, "num_cpus": 2},
                            "stop": {"time_budget_s": budget}})  # fmt: skip
        t0 = time.perf_counter()
        res = run(cfg, figure=False)
        wall = time.perf_counter() - t0
        print(table(res), end="")
        ok = sum(t.status == "ok" for t in res.trials)
        print(f"wall {wall:.0f} s including Ray start-up; {ok} trials finished; {_load()}")
        save_figure(res, figure, title=f"{ok} BC trials in {budget:.0f} s on 2 cores (d optimised)")
        print(f"figure: {figure}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=8, help="trials of part 1 (default 8)")
    ap.add_argument("--trial", choices=sorted(COMPARE_TRIALS), default="recipe", help="trial size of part 1")
    ap.add_argument("--budget", type=float, default=600.0, help="time budget of part 2 in s (default 600)")
    ap.add_argument(
        "--figure", default=os.path.join(os.path.dirname(__file__), "..", "docs", "sweep_pareto.png")
    )
    ap.add_argument("--skip-compare", action="store_true")
    ap.add_argument("--skip-largest", action="store_true")
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if not args.skip_compare:
        compare(args.trials, COMPARE_TRIALS[args.trial])
    if not args.skip_largest:
        largest(args.budget, os.path.abspath(args.figure))


if __name__ == "__main__":
    main()
