"""Agents benchmarks: MPC solve time and rollout throughput; BC time to a certifiable network.

Targets: MPC <= 2 ms per solve; BC (data + training + export) to a network certified by
Thm 2 (d = 0.345) and Thm 3 (range containing [-0.2, 0.2]) in <= 60 s on 2 cores.

Baselines measured in the same run:

* MPC per-solve wall time (direct Clarabel re-solve) vs the same problem solved through
  cvxpy's ``problem.solve`` (DPP, cached canonicalisation) and vs a cold build + first solve
  (Clarabel's own ``solve_time`` is not used: it measured longer than the wall time around it);
* MPC rollout throughput (steps/s) vs the unconstrained LQR closed loop in numpy (the law the
  MPC equals where |u| < 1);
* BC: the recipe of :mod:`agents.default_network`, split into MPC data and training, then
  certification time.

Usage: ``python benchmarks/bench_agents.py [--solves N] [--skip-bc]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def bench_mpc(n_solves: int) -> None:
    from agents.mpc import TrackingMPC, sample_initial_states
    from gym_nntrack import pendulum

    plant = pendulum()
    t0 = time.perf_counter()
    mpc = TrackingMPC(plant)
    mpc.solve([0.1, 0.0], [0.0])
    cold = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    xs = rng.uniform(-0.5, 0.5, size=(n_solves, 2))
    rs = rng.uniform(-0.5, 0.5, size=(n_solves, 1))
    walls, cvx = [], []
    for x, r in zip(xs, rs, strict=True):
        t = time.perf_counter()
        mpc.solve(x, r)
        walls.append(time.perf_counter() - t)
    for x, r in zip(xs[:100], rs[:100], strict=True):
        t = time.perf_counter()
        mpc.solve_cvxpy(x, r)
        cvx.append(time.perf_counter() - t)
    w_med, c_med = statistics.median(walls), statistics.median(cvx)
    print(f"MPC (N = {mpc.horizon}) solve, {n_solves} random (x, r):")
    print(
        f"  wall per solve   median {1e3 * w_med:.3f} ms, "
        f"p90 {1e3 * np.quantile(walls, 0.9):.3f} ms (target <= 2 ms)"
    )
    print(f"  baseline: the same problem through cvxpy's problem.solve (DPP, cached) median "
          f"{1e3 * c_med:.3f} ms -> speed-up {c_med / w_med:.1f}x")  # fmt: skip
    print(f"  cold build + first solve {1e3 * cold:.1f} ms  -> ratio cold/warm {cold / w_med:.0f}")

    batch, steps = 10, 100
    x0 = sample_initial_states(rng, batch, 2)
    t = time.perf_counter()
    ro = mpc.rollout(x0, 0.0, steps, progress=False)
    t_mpc = time.perf_counter() - t
    A, B, K = plant.A, plant.B, mpc.K
    t = time.perf_counter()
    reps = 200
    for _ in range(reps):
        x = x0.copy()
        for _ in range(steps):
            x = x @ A.T + (-(x @ K.T)) @ B.T
    t_lqr = (time.perf_counter() - t) / reps
    print(f"MPC rollouts: {batch} x {steps} steps in {t_mpc:.2f} s = {batch * steps / t_mpc:.0f} steps/s "
          f"({ro.n_failed} failed solves)")  # fmt: skip
    print(
        f"  baseline batched numpy LQR loop: {batch * steps / t_lqr:.0f} steps/s"
        f" -> ratio {t_mpc / t_lqr:.0f}x"
    )


def bench_bc() -> None:
    from agents.default_network import build, certificates, half_range

    t = time.perf_counter()
    net, stats = build()
    t_build = time.perf_counter() - t
    t = time.perf_counter()
    certs = certificates(net)
    t_cert = time.perf_counter() - t
    ok = certs["thm2"].certified and certs["thm3"].certified and half_range(certs["thm3"]) >= 0.2
    print("BC to a certifiable network (agents.default_network recipe):")
    print(f"  MPC data {stats['data_time_s']:.1f} s + training {t_build - stats['data_time_s']:.1f} s "
          f"= {t_build:.1f} s (target <= 60 s); certification {t_cert:.1f} s")  # fmt: skip
    print(f"  Thm 1 certified: {certs['thm1'].certified}, Thm 2: {certs['thm2'].certified}, "
          f"Thm 3 half range {half_range(certs['thm3']):.3f} -> certifiable: {ok}")  # fmt: skip
    print(f"  total {t_build + t_cert:.1f} s = {(t_build + t_cert) / 60:.2f} x the 60 s target")


def main() -> None:
    import torch

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--solves", type=int, default=500)
    p.add_argument("--skip-bc", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    bench_mpc(args.solves)
    if not args.skip_bc:
        bench_bc()


if __name__ == "__main__":
    main()
