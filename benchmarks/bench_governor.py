"""Benchmark of the reference governor against the targets of issue 13, all in one run.

``python benchmarks/bench_governor.py [--steps N] [--repeats K] [--num-envs N]``

Every figure is measured in this run with the threads pinned to one (the machine is shared:
best of ``--repeats`` interleaved repeats). The step times include the policy's forward pass
(the shipped default network, which the certificate covers), as an RL or evaluation loop runs:

1. the bare ``gym_nntrack/PendulumTracking-v0`` step;
2. governed, admissible request ``r = 0.1`` (target <= 1.3x bare);
3. governed, the paper's scenario: ``r = -1`` requested from a state inside the certified set,
   so that the governor intervenes at every step (target <= 2x bare);
4. the native vector env at ``--num-envs`` (1024) sub-envs, bare vs
   :class:`VectorReferenceGovernorWrapper` (target <= 3x), with requests in ``[-0.1, 0.1]`` and
   setpoint jumps, and as well with every sub-env asking for ``r = -1``;
5. the construction of :class:`ReferenceGovernor` (its table included; target <= 50 ms), and
   separately the certificate re-verification it runs.

``--compare-with OLD.py`` times an earlier governor module in the same run (its
``ReferenceGovernorWrapper`` / ``VectorReferenceGovernorWrapper``), e.g. the single-file governor
before issue 13: ``git show 379de46:gym_nntrack/governor.py > /tmp/old_governor.py``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import gym_nntrack  # noqa: E402
from gym_nntrack import certify, default_network, pendulum  # noqa: E402
from gym_nntrack.envs import LinearTrackingVectorEnv  # noqa: E402
from gym_nntrack.governor import ReferenceGovernor, VectorReferenceGovernorWrapper  # noqa: E402

ID = "gym_nntrack/PendulumTracking-v0"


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


def run_single(env: gym.Env, cert: Any, steps: int, seed: int, request: float) -> tuple[float, int]:
    """Seconds per step (policy forward + ``env.step``) and the number of interventions."""
    net = cert.network
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed, options=start_in_set(cert, rng, request))
    n_int = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(net.forward(obs.astype(np.float64)))
        g = info.get("governor")
        n_int += int(bool(g and g["intervened"]))
        if term or trunc:
            obs, _ = env.reset(options=start_in_set(cert, rng, request))
    return (time.perf_counter() - t0) / steps, n_int


def run_vector(env: Any, net: Any, steps: int, request: float | None) -> tuple[float, float, int]:
    """Seconds per vector step (policy forward included), mean projected sub-envs, uncertified."""
    obs, _ = env.reset(seed=0)
    if request is not None:
        obs = env.set_requested_reference(np.array([request]))
    n_int = n_unc = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, *_, info = env.step(net.forward(obs.astype(np.float64)))
        if "governor" in info:
            n_int += int(np.sum(info["governor"]["intervened"]))
            n_unc += int(np.sum(~info["governor"]["certified"]))
    return (time.perf_counter() - t0) / steps, n_int / steps, n_unc


def best(runs: list[tuple[Any, ...]]) -> tuple[Any, ...]:
    return min(runs, key=lambda t: t[0])


def load_old(path: str) -> Any:
    """An earlier governor module, imported from a file."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("old_governor", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["old_governor"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def single_env(cert: Any, steps: int, repeats: int, old: Any = None) -> None:
    bare = gym.make(ID)
    governed = gym_nntrack.ReferenceGovernorWrapper(gym.make(ID), cert, network=cert.network)
    prev = None if old is None else old.ReferenceGovernorWrapper(gym.make(ID), cert, network=cert.network)
    tb, ta, tv, oa, ov = [], [], [], [], []
    for rep in range(repeats):  # interleaved
        tb.append(run_single(bare, cert, steps, rep, 0.1))
        ta.append(run_single(governed, cert, steps, rep, 0.1))
        tv.append(run_single(governed, cert, steps, rep, -1.0))
        if prev is not None:
            oa.append(run_single(prev, cert, steps, rep, 0.1))
            ov.append(run_single(prev, cert, steps, rep, -1.0))
    b, a, v = best(tb), best(ta), best(tv)
    print(f"bare env step (policy forward included): {b[0] * 1e6:.1f} us")
    print(
        f"governed, admissible request r = 0.1:     {a[0] * 1e6:.1f} us = {a[0] / b[0]:.2f}x bare "
        f"(target <= 1.3x; interventions {a[1]}/{steps})"
    )
    print(
        f"governed, r = -1 (paper scenario):        {v[0] * 1e6:.1f} us = {v[0] / b[0]:.2f}x bare "
        f"(target <= 2x; interventions {v[1]}/{steps})"
    )
    if prev is not None:
        a_old, v_old = best(oa), best(ov)
        print(
            f"  old governor: r = 0.1 {a_old[0] * 1e6:.1f} us = {a_old[0] / b[0]:.2f}x bare, "
            f"r = -1 {v_old[0] * 1e6:.1f} us = {v_old[0] / b[0]:.2f}x bare"
        )


def vector_env(cert: Any, n: int, steps: int, repeats: int, old: Any = None) -> None:
    net = cert.network
    kw = {"setpoint_change_prob": 0.01, "x0_range": 0.01, "reference_range": (-0.1, 0.1)}
    vb = LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw)
    vg = VectorReferenceGovernorWrapper(
        LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw), cert, network=net
    )
    vo = None
    if old is not None:
        vo = old.VectorReferenceGovernorWrapper(
            LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw), cert, network=net
        )
    tb, tg, tv, to = [], [], [], []
    for _ in range(repeats):
        tb.append(run_vector(vb, net, steps, None))
        tg.append(run_vector(vg, net, steps, None))
        tv.append(run_vector(vg, net, steps, -1.0))
        if vo is not None:
            to.append(run_vector(vo, net, steps, None))
    b, g, v = best(tb), best(tg), best(tv)
    print(f"vector env, {n} envs, bare step:   {b[0] * 1e6:.0f} us ({b[0] / n * 1e9:.0f} ns/env-step)")
    print(
        f"vector env, governed, jumps in [-0.1, 0.1]: {g[0] * 1e6:.0f} us = {g[0] / b[0]:.2f}x bare "
        f"(target <= 3x; {g[1]:.1f} sub-envs projected per step, {g[2]} uncertified)"
    )
    print(
        f"vector env, governed, all r = -1:         {v[0] * 1e6:.0f} us = {v[0] / b[0]:.2f}x bare "
        f"({v[1]:.1f} sub-envs projected per step, {v[2]} uncertified)"
    )
    if vo is not None:
        o = best(to)
        print(f"  old governor, jumps in [-0.1, 0.1]: {o[0] * 1e6:.0f} us = {o[0] / b[0]:.2f}x bare")


def construction(cert: Any, repeats: int) -> None:
    tc, tv = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ReferenceGovernor(cert)
        tc.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        cert.verify()
        tv.append(time.perf_counter() - t0)
    c, v = min(tc), min(tv)
    print(
        f"ReferenceGovernor construction: {c * 1e3:.1f} ms (target <= 50 ms), of which the "
        f"certificate re-verification {v * 1e3:.1f} ms and the rest (table, head-room) "
        f"{(c - v) * 1e3:.1f} ms"
    )


def main() -> None:
    p = argparse.ArgumentParser(description="reference governor benchmark (issue 13 targets)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--compare-with", metavar="OLD.py", help="an earlier governor module to time as well")
    args = p.parse_args()
    old = None if args.compare_with is None else load_old(args.compare_with)
    cert = certificate()
    lo, hi = cert.reference_range
    print(f"certificate: shipped network, Thm 3 range [{lo[0]:+.4f}, {hi[0]:+.4f}]")
    construction(cert, args.repeats)
    single_env(cert, args.steps, args.repeats, old)
    vector_env(cert, args.num_envs, max(args.steps // 20, 50), args.repeats, old)


if __name__ == "__main__":
    main()
