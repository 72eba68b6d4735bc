"""Sweep benchmarks (issue 15): Ray Tune against one process, and the largest sweep in 10 minutes.

0. **The machine's ceiling**, with work that is neither ours nor Ray's (:func:`ceiling`): a
   pure-Python loop and small numpy products, 4 units in one process against 2 processes x 2
   units started together. The wall ratio is what 2 vCPUs give a perfectly parallel job here;
   a unit's CPU alone against paired shows how much a busy second vCPU slows the first.
1. **8 BC trials on 2 cores**, same run (the 8 trials: seeds 0-7, the same settings, of the size
   ``--trial``), three ways:

   - one after another in one fresh (spawned) process (:func:`agents.sweep.trial.run_trial`;
     the first trial pays the imports of torch, SB3, cvxpy and python-control, as a user's
     script would);
   - the control without Ray: a pool of 2 fresh processes (each pays the imports once);
   - a sweep on a local Ray with ``num_cpus=2`` and 1 CPU per trial. The Ray start-up
     (``import ray``, ``import ray.tune`` and ``ray.init``) is timed apart from the sweep.

   Every trial runs with one torch thread and one BLAS thread (printed). Besides the wall times
   and ratios it prints what does not depend on the machine's load: the trials' CPU time by
   stage (import, train with MPC data and BC fit, save, certify, evaluate), a process's first
   trial against its later ones, and for the sweep the CPU time of every Ray process during it
   (raylet, GCS, dashboard, agents, the workers outside the trials, the driver), sampled from
   ``/proc`` (Linux), against 2 cores x its wall; and per worker process when its first trial
   started, the gaps between its trials and its idle tail.
2. **The largest sweep in a time budget** (``--budget``, default 600 s): a grid larger than
   fits, run with ``stop.time_budget_s``; the trials that finished, the table and the Pareto
   figure (``docs/sweep_pareto.png``) are what the budget bought.

The machine's load average is printed with every figure (the machine may be shared).

Usage: ``python benchmarks/bench_sweep.py [--trial recipe|small] [--trials N] [--repeat N]
[--skip-ceiling] [--skip-compare] [--skip-largest] [--budget S]``; parts 0 and 1:
``--skip-largest`` (about 4 minutes expected on 2 idle cores with the default ``--trial recipe``;
11-22 minutes measured at a load average of 4-13).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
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


# ------------------------------------------------------------------ CPU accounting (Linux /proc)
_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _proc_cpu(pid: int) -> tuple[int, float, str] | None:
    """(parent pid, user + system CPU seconds, command line) of a live process, from /proc."""
    try:
        with open(f"/proc/{pid}/stat", encoding="utf-8") as fh:
            stat = fh.read()
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            cmd = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / _TICK, cmd


def _boot_time() -> float:
    """Epoch seconds of the boot, now: the epoch clock minus ``/proc/uptime``; 0 where unknown.

    Not ``btime`` of ``/proc/stat``: it is in whole seconds, and process start times read
    against it were up to a second early (a worker "started" before the sweep it was born in).
    """
    try:
        with open("/proc/uptime", encoding="utf-8") as fh:
            return time.time() - float(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 0.0


def _born(pid: int) -> float | None:
    """Epoch seconds at which a live process started (``starttime`` of ``/proc/PID/stat``), to a tick."""
    try:
        with open(f"/proc/{pid}/stat", encoding="utf-8") as fh:
            stat = fh.read()
    except OSError:
        return None
    return _boot_time() + int(stat[stat.rindex(")") + 2 :].split()[19]) / _TICK


def _descendants(root: int) -> dict[int, tuple[float, str]]:
    """pid -> (CPU seconds, command line) of every live descendant of ``root`` (Ray's processes)."""
    procs = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            info = _proc_cpu(int(entry))
            if info is not None:
                procs[int(entry)] = info
    children: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    out, todo = {}, list(children.get(root, []))
    while todo:
        pid = todo.pop()
        out[pid] = procs[pid][1:]
        todo.extend(children.get(pid, []))
    return out


#: Ray's processes by a piece of their command line (the first match names the process)
RAY_PROCESSES = (
    ("gcs_server", "gcs_server"),
    ("raylet/raylet", "raylet"),
    ("dashboard/dashboard.py", "dashboard (API server)"),
    ("ray::DashboardAgent", "dashboard agent"),
    ("ray::RuntimeEnvAgent", "runtime env agent"),
    ("log_monitor.py", "log monitor"),
    ("autoscaler/_private/monitor.py", "autoscaler monitor"),
)


def _ray_component(pid: int, cmd: str, trial_pids: set[int]) -> str:
    if pid in trial_pids:
        return "trial workers (outside the trials)"
    for needle, name in RAY_PROCESSES:
        if needle in cmd:
            return name
    return "idle workers" if cmd.startswith("ray::") else f"other ({cmd.split(' ')[0][-30:]})"


class _RaySampler(threading.Thread):
    """The CPU seconds of every descendant of this process (Ray's), sampled every ``period`` s.

    Ray ends a trial worker it no longer needs before the sweep returns, so a snapshot at the end
    would miss it; the last sample of a process that ended is kept (it misses at most ``period``
    s of that process's CPU). The sampler's own CPU (``cpu``) is taken out of the driver's.
    """

    def __init__(self, period: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.period, self.cpu = period, 0.0
        self.before = _descendants(os.getpid())
        self.last = {pid: cpu for pid, (cpu, _) in self.before.items()}
        self.cmds = {pid: cmd for pid, (_, cmd) in self.before.items()}
        self.born: dict[int, float | None] = {}
        self._done = threading.Event()

    def _sample(self) -> None:
        for pid, (cpu, cmd) in _descendants(os.getpid()).items():
            self.last[pid], self.cmds[pid] = cpu, cmd
            if pid not in self.born:
                self.born[pid] = _born(pid)

    def run(self) -> None:
        t0 = time.thread_time()
        while not self._done.wait(self.period):
            self._sample()
        self.cpu = time.thread_time() - t0

    def stop(self) -> dict[int, float]:
        """Stop; CPU seconds of each process since the start (a process born since: all of it)."""
        self._done.set()
        self.join()
        self._sample()
        return {pid: cpu - self.before.get(pid, (0.0, ""))[0] for pid, cpu in self.last.items()}


# ------------------------------------------------------------------ part 0: the machine's ceiling
#: the control's work units, neither ours nor Ray's: a pure-Python loop and small numpy matrix
#: products (one BLAS thread), each about a second of CPU on an idle core
CEILING_UNITS = ("python", "numpy")


def _unit(kind: str) -> tuple[float, float]:
    """One unit of the control's work; (wall s, CPU s of this process) for it alone."""
    import numpy as np

    wall, cpu = time.perf_counter(), time.process_time()
    if kind == "python":
        acc = 0
        for i in range(12_000_000):
            acc += i * i % 7
    else:
        rng = np.random.default_rng(0)
        a, b = rng.standard_normal((64, 64)), rng.standard_normal((64, 64))
        for _ in range(12_000):
            a = np.tanh(a @ b) * 0.5
    return time.perf_counter() - wall, time.process_time() - cpu


def _units(kind: str, n: int, barrier: Any = None) -> list[tuple[float, float]]:
    """``n`` units one after another (after ``barrier``, so that paired processes start together)."""
    if barrier is not None:
        barrier.wait()
    return [_unit(kind) for _ in range(n)]


def ceiling(units: int = 2) -> None:
    """Part 0: what two processes deliver here, with work that is not ours.

    The same ``2 * units`` units of work run once in one process (one after another) and once
    split over two processes that start together (``units`` each). The ratio of the two walls
    is what 2 vCPUs give a perfectly parallel job with no start-up and no imbalance: the
    ceiling of the sweep's speed-up. Each unit's CPU seconds, alone and paired, show whether a
    process gets less done per CPU second when the other vCPU is busy (shared core, cache,
    memory bandwidth, or another tenant).
    """
    from concurrent.futures import ProcessPoolExecutor

    print(f"== the machine's ceiling: {2 * units} units in one process against 2 processes x {units}")
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        for f in [pool.submit(_units, "python", 0) for _ in range(2)]:  # both processes started
            f.result()
        barrier = ctx.Manager().Barrier(2)
        for kind in CEILING_UNITS:
            t0 = time.perf_counter()
            alone = pool.submit(_units, kind, 2 * units).result()
            one = time.perf_counter() - t0
            t0 = time.perf_counter()
            futures = [pool.submit(_units, kind, units, barrier) for _ in range(2)]
            pair = [u for f in futures for u in f.result()]
            two = time.perf_counter() - t0
            cpu_alone = sum(c for _, c in alone) / len(alone)
            cpu_pair = sum(c for _, c in pair) / len(pair)
            print(f"  {kind:6s}: one process {one:.2f} s, two processes {two:.2f} s: {one / two:.2f}x; "
                  f"a unit's CPU alone {cpu_alone:.3f} s, paired {cpu_pair:.3f} s "
                  f"({100 * (cpu_pair / cpu_alone - 1):+.1f} %); {_load()}")  # fmt: skip


# ------------------------------------------------------------------ part 1
@dataclass
class Timed:
    """One way of running the trials: its wall time, when it started, and every trial's metrics.

    ``extra`` holds what only the Ray sweep has: ``start`` (``import ray`` + ``ray.init``),
    ``driver_cpu``, ``sampler_cpu``, ``ray_cpu`` (pid -> CPU s during the sweep) and ``cmds``.
    """

    name: str
    wall: float
    t0: float
    metrics: list[dict[str, Any]]
    extra: dict[str, Any] = field(default_factory=dict)


def _configs(n_trials: int, trial: dict[str, Any]) -> list[Any]:
    from agents.sweep.config import trial_from_dict

    return [trial_from_dict(trial, {"seed": seed}) for seed in range(n_trials)]


def _in_processes(workers: int, n_trials: int, trial: dict[str, Any], tmp: str, name: str) -> Timed:
    """The trials on ``workers`` fresh (spawned) processes; each process pays the imports once.

    With one worker this is the sequential baseline: the trials one after another in one
    process, as a user's script runs them, and fresh in every repeat.
    """
    from concurrent.futures import ProcessPoolExecutor

    from agents.sweep.trial import run_trial

    cfgs = _configs(n_trials, trial)
    t0, epoch0 = time.perf_counter(), time.time()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [
            pool.submit(run_trial, cfg, os.path.join(tmp, f"{workers}-{i}")) for i, cfg in enumerate(cfgs)
        ]
        metrics = [f.result() for f in futures]
    return Timed(name, time.perf_counter() - t0, epoch0, metrics)


def _sequential(n_trials: int, trial: dict[str, Any], tmp: str) -> Timed:
    """The trials one after another in one fresh process."""
    return _in_processes(1, n_trials, trial, tmp, "sequential, one process")


def _pool(n_trials: int, trial: dict[str, Any], tmp: str) -> Timed:
    """The control without Ray: the same trials on a pool of 2 fresh processes."""
    return _in_processes(2, n_trials, trial, tmp, "process pool, 2 processes (no Ray)")


#: modules the driver of a sweep should not need (the trials import them, in the workers)
DRIVER_HEAVY = ("gym_nntrack", "cvxpy", "torch", "stable_baselines3", "control")


RAY_NAME = "Ray Tune sweep, num_cpus=2, 1 CPU per trial"


def _ray(n_trials: int, trial: dict[str, Any], tmp: str, rep: int, prestarted: bool = True) -> Timed:
    """A local Ray (its start-up timed apart), the sweep, and the CPU of every Ray process during it.

    ``prestarted=False`` runs the sweep as before session 7, with Tune's default actor
    ``runtime_env``, so that each trial actor gets a new worker process
    (:func:`agents.sweep.runner._prestarted_workers` off): the control of that change.
    """
    import contextlib

    from agents.sweep import runner
    from agents.sweep.config import parse_config

    t0 = time.perf_counter()
    import ray
    import ray.tune  # noqa: F401 - part of the start-up: Tune's import, once per driver

    t1 = time.perf_counter()
    runner.connect(num_cpus=2)  # the command's own ray.init (dashboard off, no log to the driver)
    start, imports = time.perf_counter() - t0, t1 - t0
    shared = runner._prestarted_workers
    try:
        if not prestarted:
            runner._prestarted_workers = contextlib.nullcontext  # type: ignore[assignment]
        spec = {
            "name": f"compare{rep}{'' if prestarted else 'n'}",
            "storage": tmp,
            "trial": trial,
            "space": {"seed": list(range(n_trials))},
        }
        cfg = parse_config({**spec, "resources": {"cpus_per_trial": 1}})
        sampler, cpu0 = _RaySampler(), time.process_time()
        sampler.start()
        t0, epoch0 = time.perf_counter(), time.time()
        res = runner.run(cfg, figure=False)
        wall = time.perf_counter() - t0
        ray_cpu = sampler.stop()
        driver_cpu = time.process_time() - cpu0 - sampler.cpu
    finally:
        runner._prestarted_workers = shared  # type: ignore[assignment]
        ray.shutdown()
    heavy = [name for name in DRIVER_HEAVY if name in sys.modules]
    extra = {"start": start, "imports": imports, "driver_cpu": driver_cpu, "ray_cpu": ray_cpu,
             "cmds": sampler.cmds, "sampler_cpu": sampler.cpu, "driver_heavy": heavy,
             "born": sampler.born, "marks": res.marks,
             "cpu_at_start": {pid: cpu for pid, (cpu, _) in sampler.before.items()}}  # fmt: skip
    metrics = [t.metrics for t in res.trials if t.status == "ok"]
    name = RAY_NAME + ("" if prestarted else ", Tune's default actor env (a new process per worker)")
    return Timed(name, wall, epoch0, metrics, extra)


def _sum(metrics: list[dict[str, Any]], key: str) -> float:
    return float(sum(m.get(key, 0.0) for m in metrics))


def _cpu_line(run: Timed) -> str:
    """The trials' CPU seconds (the trial threads'), by stage."""
    from agents.sweep.trial import STAGES

    m = run.metrics
    stages = ", ".join(f"{st} {_sum(m, f'{st}_cpu_s'):.1f}" for st in STAGES)
    bc = f"MPC data {_sum(m, 'bc_data_cpu_s'):.1f}, BC fit {_sum(m, 'bc_fit_cpu_s'):.1f}"
    threads = sorted({(x["torch_threads"], x["blas_threads"]) for x in m})
    total, proc = _sum(m, "cpu_s"), _sum(m, "process_cpu_s")
    return (f"  trial CPU {total:.1f} s (processes during the trials {proc:.1f} s): "
            f"{stages} (train: {bc}); torch/BLAS threads {threads}")  # fmt: skip


def _first_vs_later(by_pid: dict[int, list[dict[str, Any]]]) -> str:
    """Mean CPU seconds of a process's first trial against its later ones (the process's warm-up)."""
    first = [min(ms, key=lambda m: m["started_at"]) for ms in by_pid.values()]
    later = [m for ms in by_pid.values() for m in ms if not any(m is f for f in first)]

    def mean(ms: list[dict[str, Any]], key: str) -> float:
        return _sum(ms, key) / max(len(ms), 1)

    imp = "import_cpu_s"
    before = f"; the process's CPU before it {mean(first, 'process_cpu_before_s'):.2f} s"
    head = f"CPU {mean(first, 'cpu_s'):.2f} s (imports {mean(first, imp):.2f} s{before})"
    if not later:
        return head + ", no later trials"
    return head + f", a later one {mean(later, 'cpu_s'):.2f} s (imports {mean(later, imp):.2f} s)"


def _timeline(run: Timed) -> list[str]:
    """Per worker process: when its first trial started, the gaps between its trials, its idle tail."""
    by_pid: dict[int, list[dict[str, Any]]] = {}
    for m in run.metrics:
        by_pid.setdefault(int(m["pid"]), []).append(m)
    lines = [f"  per process: its first trial {_first_vs_later(by_pid)}"]
    for pid, ms in sorted(by_pid.items()):
        ms.sort(key=lambda m: m["started_at"])
        gaps = [b["started_at"] - a["ended_at"] for a, b in zip(ms, ms[1:], strict=False)]
        head, tail = ms[0]["started_at"] - run.t0, run.t0 + run.wall - ms[-1]["ended_at"]
        born = run.extra.get("born", {}).get(pid)
        started = "" if born is None else f"process started at {born - run.t0:+.1f} s, "
        before = ""
        if "cpu_at_start" in run.extra:  # a Ray worker: what it spent in the sweep before its first trial
            cpu = ms[0]["process_cpu_before_s"]
            during = cpu - run.extra["cpu_at_start"].get(pid, 0.0)
            before = f", CPU before its first trial {cpu:.2f} s ({during:.2f} s in the sweep)"
        lines.append(f"  process {pid}: {len(ms)} trials, {started}first starts at +{head:.1f} s{before}, "
                     f"gaps between trials {sum(gaps):.1f} s (max {max(gaps, default=0.0):.1f}), "
                     f"idle after its last trial {tail:.1f} s")  # fmt: skip
    return lines


def _heads(run: Timed) -> list[float]:
    """Seconds from the way's start until each process's first trial began (its start-up)."""
    first: dict[int, float] = {}
    for m in run.metrics:
        pid = int(m["pid"])
        first[pid] = min(first.get(pid, m["started_at"]), m["started_at"])
    return sorted(t - run.t0 for t in first.values())


def _phases(runs: list[Timed]) -> list[str]:
    """Each way's wall as its start-up (until its first trial began) and its trials phase."""
    lines = ["  phases: the way's start until its processes' first trials begin | the trials phase (from the "
             "first trial's start to the end) | wall"]  # fmt: skip
    for run in runs:
        heads = _heads(run)
        lines.append(f"    {run.name[:60]:60s} +{' / +'.join(f'{h:.1f}' for h in heads)} s | "
                     f"{run.wall - heads[0]:.1f} s | {run.wall:.1f} s")  # fmt: skip
    return lines


def _cpu_table(run: Timed) -> list[str]:
    """The Ray sweep's CPU seconds by who spent them, against 2 cores x its wall."""
    ex = run.extra
    pids = {int(m["pid"]) for m in run.metrics}
    by: dict[str, float] = {"trials (the trial threads)": _sum(run.metrics, "cpu_s")}
    by["trial workers (outside the trials)"] = -_sum(run.metrics, "cpu_s")  # + the workers' total, below
    for pid, cpu in ex["ray_cpu"].items():
        name = _ray_component(pid, ex["cmds"][pid], pids)
        by[name] = by.get(name, 0.0) + cpu
    by["driver (Tune, results)"] = ex["driver_cpu"]
    by["this benchmark's /proc sampler"] = ex["sampler_cpu"]
    cap = 2 * run.wall
    lines = [f"  CPU during the sweep, of 2 cores x {run.wall:.1f} s = {cap:.1f} CPU s:"]
    for name, cpu in sorted(by.items(), key=lambda kv: -kv[1]):
        lines.append(f"    {name:38s} {cpu:7.1f} s  {100 * cpu / cap:5.1f} %")
    rest = cap - sum(by.values())
    lines.append(f"    {'not ours (idle, or other users)':38s} {rest:7.1f} s  {100 * rest / cap:5.1f} %")
    return lines


def _report(runs: list[Timed]) -> None:
    seq, pool, *rays = runs
    for run in runs:
        print(f"{run.name}: {run.wall:.1f} s ({len(run.metrics)} trials ok)")
        print(_cpu_line(run))
        print("\n".join(_timeline(run) if run is not seq else _timeline(run)[:1]))
        if run in rays:
            print("\n".join(_ray_lines(run)))
    print("\n".join(_phases(runs)))
    trials = seq.wall - _heads(seq)[0]
    for ray in rays:
        start, phase = ray.extra["start"], ray.wall - _heads(ray)[0]
        print(f"speed-up sequential / sweep: {seq.wall / ray.wall:.2f}x (including the cluster start "
              f"{seq.wall / (ray.wall + start):.2f}x; the trials phases {trials / phase:.2f}x); "
              f"sequential / pool: {seq.wall / pool.wall:.2f}x; pool / sweep: {pool.wall / ray.wall:.2f}x "
              f"[{ray.name[len(RAY_NAME):].strip(', ') or 'prestarted workers'}]; {_load()}")  # fmt: skip


def _ray_lines(ray: Timed) -> list[str]:
    """A Ray sweep's CPU table, the driver's split and the cluster start."""
    lines = _cpu_table(ray)
    start, imports = ray.extra["start"], ray.extra["imports"]
    ideal = max(_sum(ray.metrics, "cpu_s") / 2, max((m["cpu_s"] for m in ray.metrics), default=0.0))
    mk = ray.extra["marks"]
    setup, fit, after = (mk[b] - mk[a] for a, b in (("started", "fit_started"), ("fit_started", "fit_ended"),
                                                    ("fit_ended", "ended")))  # fmt: skip
    lines.append(f"  driver: checks, connect and the Tuner {setup:.1f} s, Tune's fit {fit:.1f} s, "
                 f"records and files {after:.1f} s")
    heavy = ", ".join(ray.extra["driver_heavy"]) or "none"
    lines.append(f"  heavy modules in the driver after the sweep: {heavy}")
    lines.append(f"  ray start-up, the cluster: {start:.1f} s (import ray and ray.tune {imports:.1f} s, cold "
                 f"in the first Ray run; ray.init {start - imports:.1f} s); the sweep's trial CPU / 2 cores: "
                 f"{ideal:.1f} s")  # fmt: skip
    return lines


def compare(n_trials: int, trial: dict[str, Any], repeat: int = 1, control: bool = False) -> None:
    """Part 1: sequential in one process, a 2-process pool and Ray Tune on 2 CPUs, interleaved."""
    print(f"== {n_trials} BC trials: sequential (one process), a 2-process pool, Ray Tune (num_cpus=2)")
    print(_load())
    tmp = tempfile.mkdtemp(prefix="bench-sweep-")
    try:
        for rep in range(repeat):
            print(f"-- run {rep + 1}/{repeat}; {_load()}")
            order = [_sequential, _pool] if rep % 2 == 0 else [_pool, _sequential]
            done = {f.__name__: f(n_trials, trial, os.path.join(tmp, f"r{rep}")) for f in order}
            # with the control (Tune's default actor env), the two sweeps in turn: the control first
            # in even repeats; the report lists them in the order they ran
            ways = [False, True] if control and rep % 2 == 0 else [True, False] if control else [True]
            rays = [_ray(n_trials, trial, tmp, rep, prestarted=p) for p in ways]
            runs = [done["_sequential"], done["_pool"], *rays]
            _report(runs)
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
    ap.add_argument("--repeat", type=int, default=1, help="part 1: sequential, then sweep, this many times")
    ap.add_argument("--budget", type=float, default=600.0, help="time budget of part 2 in s (default 600)")
    ap.add_argument(
        "--figure", default=os.path.join(os.path.dirname(__file__), "..", "docs", "sweep_pareto.png")
    )
    ap.add_argument("--tune-default-workers", action="store_true",
                    help="part 1: also the sweep with Tune's default actor env (a new process per worker)")
    ap.add_argument("--skip-ceiling", action="store_true", help="skip part 0 (the machine's ceiling)")
    ap.add_argument("--skip-compare", action="store_true")
    ap.add_argument("--skip-largest", action="store_true")
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if not args.skip_ceiling:
        ceiling()
    if not args.skip_compare:
        compare(args.trials, COMPARE_TRIALS[args.trial], args.repeat, args.tune_default_workers)
    if not args.skip_largest:
        largest(args.budget, os.path.abspath(args.figure))


if __name__ == "__main__":
    main()
