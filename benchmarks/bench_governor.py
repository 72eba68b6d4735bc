"""Benchmark of the reference governor against the targets of issue 13, all in one run.

``python benchmarks/bench_governor.py [--steps N] [--repeats K] [--num-envs N] [--markdown OUT.md]``

Every figure is measured in this run with the threads pinned to one. The machine is shared, so
each scenario is run ``--repeats`` times, interleaved with its baseline, and the table gives the
**median** per clock: wall time (``perf_counter``) and the process's CPU time
(``process_time``, which the other processes' load disturbs less); the ratios are medians of
the per-repeat ratios (governed / bare of the same repeat). The load average is printed before
and after. The step times include the policy's forward pass (the shipped default network, which
the certificate covers), as an RL or evaluation loop runs:

1. the bare ``gym_nntrack/PendulumTracking-v0`` step;
2. governed, admissible request ``r = 0.1`` (target <= 1.3x bare);
3. governed, the paper's scenario: ``r = -1`` requested from a state inside the certified set,
   so that the governor intervenes at every step (target <= 2x bare);
4. the native vector env at ``--num-envs`` (1024) sub-envs, bare vs
   :class:`VectorReferenceGovernorWrapper` (target <= 3x), with requests in ``[-0.1, 0.1]`` and
   setpoint jumps, and as well with every sub-env asking for ``r = -1``;
5. the construction of :class:`ReferenceGovernor` (its table included; target <= 50 ms), and
   separately the certificate re-verification it runs;
6. the floor of an exact intervening step, as fractions of the bare step of the same repeat:
   the policy's forward pass alone, and one call of the certificate's level function on the
   23 probes the exact check runs (rows marked "(floor)"; the default path proves its answer
   with the bound of ``governor.bound`` instead, see the next item);
7. the r = -1 scenario once more with ``ProjectionConfig(exact=True)`` (the exact probes on
   every intervening step), the same-run baseline of the bound.

``--compare-with OLD.py`` times an earlier single-file governor module in the same run (its
``ReferenceGovernorWrapper`` / ``VectorReferenceGovernorWrapper``), e.g. the governor before
issue 13: ``git show 379de46:gym_nntrack/governor.py > /tmp/old_governor.py``. An earlier
*package* is timed by running this script with that tree first on ``PYTHONPATH``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import gym_nntrack  # noqa: E402
from gym_nntrack import certify, default_network, pendulum  # noqa: E402
from gym_nntrack.envs import LinearTrackingVectorEnv  # noqa: E402
from gym_nntrack.governor import ReferenceGovernor, VectorReferenceGovernorWrapper  # noqa: E402

try:  # the per-step bound (issue 13, relaxed exactness); absent on trees before it
    from gym_nntrack.governor import ProjectionConfig  # noqa: E402
except ImportError:  # pragma: no cover - an earlier tree on PYTHONPATH
    ProjectionConfig = None  # noqa: N816

ID = "gym_nntrack/PendulumTracking-v0"


@dataclass
class Timing:
    """Seconds per step of one run on both clocks, and what the governor did."""

    wall: float
    cpu: float
    interventions: float = 0.0
    uncertified: int = 0


@dataclass
class Row:
    """One line of the table: the runs of a scenario and of its baseline (same repeats)."""

    name: str
    target: str
    runs: list[Timing] = field(default_factory=list)
    base: list[Timing] = field(default_factory=list)
    note: str = ""

    def median(self, clock: str) -> float:
        return statistics.median(getattr(t, clock) for t in self.runs)

    def ratio(self, clock: str) -> float:
        pairs = zip(self.runs, self.base, strict=True)
        return statistics.median(getattr(t, clock) / getattr(b, clock) for t, b in pairs)


def certificate() -> Any:
    """Thm 3 certificate of the shipped network (d = 0.345, r_nom = 0, sound sectors)."""
    cert = certify(default_network(), theorem="reference-set", d=0.345, r_nom=0.0, plant=pendulum())
    if not cert.certified:
        raise SystemExit(f"default network not Thm 3 certified: {cert.reason}")
    return cert


def start_in_set(cert: Any, rng: np.random.Generator, request: float) -> dict[str, np.ndarray]:
    """Reset options: a random state at level <= 0.9 of a random certified reference, and ``request``."""
    lo, hi = cert.reference_range
    r0 = rng.uniform(0.5 * lo, 0.5 * hi)
    rho = 1.0 - float((r0 - cert.r_nom) @ cert.Q @ (r0 - cert.r_nom))
    direction = rng.standard_normal(cert.P.shape[0])
    direction /= np.sqrt(direction @ cert.P @ direction)
    xt = cert.xt_star(r0) + np.sqrt(0.9 * rho * rng.uniform()) * direction
    n_x = cert.plant.n_x
    return {"x0": xt[:n_x], "xi0": xt[n_x:], "reference": np.array([request])}


def _clocked(loop: Callable[[], tuple[float, int]], steps: int) -> Timing:
    w0, c0 = time.perf_counter(), time.process_time()
    n_int, n_unc = loop()
    return Timing((time.perf_counter() - w0) / steps, (time.process_time() - c0) / steps, n_int, n_unc)


def run_single(env: gym.Env, cert: Any, steps: int, seed: int, request: float) -> Timing:
    """Per step: policy forward + ``env.step``; interventions counted (whole run)."""
    net = cert.network
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed, options=start_in_set(cert, rng, request))

    def loop() -> tuple[float, int]:
        nonlocal obs
        n_int = 0
        for _ in range(steps):
            obs, _, term, trunc, info = env.step(net.forward(obs.astype(np.float64)))
            g = info.get("governor")
            n_int += int(bool(g and g["intervened"]))
            if term or trunc:
                obs, _ = env.reset(options=start_in_set(cert, rng, request))
        return n_int, 0

    return _clocked(loop, steps)


def run_vector(env: Any, net: Any, steps: int, request: float | None) -> Timing:
    """Per vector step (policy forward included); mean projected sub-envs, uncertified count."""
    obs, _ = env.reset(seed=0)
    if request is not None:
        obs = env.set_requested_reference(np.array([request]))

    def loop() -> tuple[float, int]:
        nonlocal obs
        n_int = n_unc = 0
        for _ in range(steps):
            obs, *_, info = env.step(net.forward(obs.astype(np.float64)))
            if "governor" in info:
                n_int += int(np.sum(info["governor"]["intervened"]))
                n_unc += int(np.sum(~info["governor"]["certified"]))
        return n_int / steps, n_unc

    return _clocked(loop, steps)


def run_parts(cert: Any, steps: int, seed: int) -> tuple[Timing, Timing]:
    """The floor of an exact intervening step, per call: the policy's forward pass alone, and one
    call of the certificate's level function on 23 probes (what the lane runs once per step)."""
    rng = np.random.default_rng(seed)
    opts = start_in_set(cert, rng, -1.0)
    xt = np.concatenate([opts["x0"], opts["xi0"]])[None]
    obs = np.concatenate([opts["x0"], opts["reference"]])
    probes = (float(cert.reference_range[0][0]) + 1e-3 + 1e-16 * np.arange(23.0))[:, None]
    net, fn = cert.network, cert._level_function

    def fwd() -> tuple[float, int]:
        for _ in range(steps):
            net.forward(obs)
        return 0.0, 0

    def lev() -> tuple[float, int]:
        for _ in range(steps):
            fn.level(xt, probes)
        return 0.0, 0

    return _clocked(fwd, steps), _clocked(lev, steps)


def load_old(path: str) -> Any:
    """An earlier single-file governor module, imported from a file."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("old_governor", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["old_governor"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def single_env(cert: Any, steps: int, repeats: int, old: Any = None) -> list[Row]:
    bare = gym.make(ID)
    governed = gym_nntrack.ReferenceGovernorWrapper(gym.make(ID), cert, network=cert.network)
    rows = [
        Row("bare env step (policy forward included)", ""),
        Row("governed, admissible request r = 0.1", "<= 1.3x"),
        Row("governed, r = -1 (paper scenario, every step intervenes)", "<= 2x"),
    ]
    exact = None
    if ProjectionConfig is not None:
        exact = gym_nntrack.ReferenceGovernorWrapper(
            gym.make(ID), cert, network=cert.network, projection=ProjectionConfig(exact=True)
        )
        rows.append(Row("  same, exact probes on every step (ProjectionConfig(exact=True))", ""))
    prev = None
    if old is not None:
        prev = old.ReferenceGovernorWrapper(gym.make(ID), cert, network=cert.network)
        rows += [Row("old governor, r = 0.1", ""), Row("old governor, r = -1", "")]
    parts = [
        Row("  (floor) the policy's forward pass alone", "", note="part of every step"),
        Row("  (floor) one level() call on 23 probes", "", note="the exact check of an intervening step"),
    ]
    for rep in range(repeats):  # interleaved
        b = run_single(bare, cert, steps, rep, 0.1)
        runs = [b, run_single(governed, cert, steps, rep, 0.1), run_single(governed, cert, steps, rep, -1.0)]
        for row, t in zip(parts, run_parts(cert, steps, rep), strict=True):
            row.runs.append(t)
            row.base.append(b)
        if exact is not None:
            runs.append(run_single(exact, cert, steps, rep, -1.0))
        if prev is not None:
            runs += [run_single(prev, cert, steps, rep, 0.1), run_single(prev, cert, steps, rep, -1.0)]
        for row, t in zip(rows, runs, strict=True):
            row.runs.append(t)
            row.base.append(b)
    for row in rows[1:]:
        row.note = f"interventions {statistics.median(t.interventions for t in row.runs):.0f}/{steps}"
    if ProjectionConfig is not None:
        step = governed.governor.step
        rows[2].note += f"; bound decided {step.bound_steps}, exact probes {step.exact_steps}"
    return rows[:3] + parts + rows[3:]


def vector_env(cert: Any, n: int, steps: int, repeats: int, old: Any = None) -> list[Row]:
    net = cert.network
    kw = {"setpoint_change_prob": 0.01, "x0_range": 0.01, "reference_range": (-0.1, 0.1)}
    vb = LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw)
    vg = VectorReferenceGovernorWrapper(
        LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw), cert, network=net
    )
    rows = [
        Row(f"vector env, {n} envs, bare step", ""),
        Row(f"vector governor, {n} envs, jumps in [-0.1, 0.1]", "<= 3x"),
        Row(f"vector governor, {n} envs, all r = -1", ""),
    ]
    vo = None
    if old is not None:
        vo = old.VectorReferenceGovernorWrapper(
            LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw), cert, network=net
        )
        rows.append(Row("old vector governor, jumps in [-0.1, 0.1]", ""))
    for _ in range(repeats):
        b = run_vector(vb, net, steps, None)
        runs = [b, run_vector(vg, net, steps, None), run_vector(vg, net, steps, -1.0)]
        if vo is not None:
            runs.append(run_vector(vo, net, steps, None))
        for row, t in zip(rows, runs, strict=True):
            row.runs.append(t)
            row.base.append(b)
    for row in rows[1:]:
        proj = statistics.median(t.interventions for t in row.runs)
        unc = max(t.uncertified for t in row.runs)
        row.note = f"{proj:.1f} sub-envs projected per step, {unc} uncertified"
    return rows


def construction(cert: Any, repeats: int) -> Row:
    row = Row("ReferenceGovernor construction (table included)", "<= 50 ms")
    verify = []

    def build() -> tuple[float, int]:
        ReferenceGovernor(cert)
        return 0.0, 0

    def check() -> tuple[float, int]:
        cert.verify()
        return 0.0, 0

    for _ in range(repeats):
        row.runs.append(_clocked(build, 1))
        verify.append(_clocked(check, 1))
    row.base = row.runs
    v = statistics.median(t.wall for t in verify)
    row.note = f"of which the certificate re-verification {v * 1e3:.1f} ms (wall)"
    return row


def table(rows: list[Row], build: Row) -> str:
    lines = [
        "| scenario | wall [us] | CPU [us] | ratio wall | ratio CPU | target | notes |",
        "|---|---:|---:|---:|---:|---|---|",
    ]
    for group in rows:
        for row in group if isinstance(group, list) else [group]:
            is_base = row.target == "" and row is group[0]
            ratio_w = "1x" if is_base else f"{row.ratio('wall'):.2f}x"
            ratio_c = "1x" if is_base else f"{row.ratio('cpu'):.2f}x"
            lines.append(
                f"| {row.name} | {row.median('wall') * 1e6:.1f} | {row.median('cpu') * 1e6:.1f} | "
                f"{ratio_w} | {ratio_c} | {row.target} | {row.note} |"
            )
    lines.append(
        f"| {build.name} | {build.median('wall') * 1e3:.1f} ms | {build.median('cpu') * 1e3:.1f} ms | | | "
        f"{build.target} | {build.note} |"
    )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description="reference governor benchmark (issue 13 targets)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--compare-with", metavar="OLD.py", help="an earlier governor module to time as well")
    p.add_argument("--markdown", metavar="OUT.md", help="also write the table (and the run's context) here")
    args = p.parse_args()
    old = None if args.compare_with is None else load_old(args.compare_with)
    load0 = os.getloadavg()
    cert = certificate()
    lo, hi = cert.reference_range
    build = construction(cert, args.repeats)
    single = single_env(cert, args.steps, args.repeats, old)
    vsteps = max(args.steps // 20, 50)
    vector = vector_env(cert, args.num_envs, vsteps, args.repeats, old)
    load1 = os.getloadavg()
    context = (
        f"certificate: shipped network, Thm 3, reference range [{lo[0]:+.4f}, {hi[0]:+.4f}]; "
        f"{args.repeats} interleaved repeats, medians; {args.steps} single-env steps, {vsteps} vector "
        f"steps per repeat; threads pinned to 1; {os.cpu_count()} CPUs ({platform.processor() or '?'}); "
        f"load average (1, 5, 15 min) before {load0[0]:.2f}, {load0[1]:.2f}, {load0[2]:.2f}, "
        f"after {load1[0]:.2f}, {load1[1]:.2f}, {load1[2]:.2f}"
    )
    out = table([single, vector], build)
    print(context)
    print(out)
    if args.markdown:
        with open(args.markdown, "w", encoding="utf-8") as fh:
            fh.write(f"{context}\n\n{out}\n")


if __name__ == "__main__":
    main()
