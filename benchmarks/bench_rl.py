"""RL from scratch on the v1 task: PPO, SAC and TD3 over seeds, against the LQR and MPC rows.

Every run trains with the shipped hyperparameters (``agents/hyperparams``), nothing else set,
and is evaluated at checkpoints on the same 50 seeded episodes as the baselines. Runs go to a
process pool (one torch and BLAS thread each); the speed section times PPO with 8 envs on the
native adapter against ``DummyVecEnv`` in the same run. SAC and TD3 train with their files'
privileged critics (``agents/policies.py``) and are evaluated, like PPO, on the plain v1 env,
where the actor sees ``[x, r]`` only. ``--budget td3=20000`` cuts an algorithm's steps.

    python benchmarks/bench_rl.py [--algos ppo,sac,td3] [--seeds 5] [--workers 2] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

EVAL_SEED = 10_000
#: the shipped files' n_timesteps (the targets: PPO within 300k, SAC within 50k steps)
BUDGET = {"ppo": 200_000, "sac": 10_000, "td3": 10_000}
MARKS = {
    "ppo": (50_000, 100_000, 150_000, 200_000),
    "sac": (5_000, 10_000),
    "td3": (5_000, 10_000),
}


def _row(res: Any) -> dict[str, float]:
    return {
        "converged": res.converged_fraction,
        "terminated": res.terminated_fraction,
        "offset": res.mean_offset,
        "return": res.mean_return,
    }


def run_one(algo: str, seed: int, episodes: int, budget: int, marks: tuple[int, ...]) -> dict[str, Any]:
    """Train ``algo`` from scratch with seed ``seed``; evaluate at the step marks."""
    from stable_baselines3.common.callbacks import BaseCallback

    from agents.rl import TrainConfig, evaluate, train

    t0 = time.perf_counter()
    curve: list[dict[str, Any]] = []
    train_time = [0.0]

    class Marks(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.todo = [m for m in marks if m <= budget]

        def _on_step(self) -> bool:
            if self.todo and self.num_timesteps >= self.todo[0]:
                self.todo.pop(0)
                t_eval = time.perf_counter()
                res = evaluate(self.model, n_episodes=episodes, seed=EVAL_SEED)
                train_time[0] -= time.perf_counter() - t_eval
                curve.append({"steps": self.num_timesteps, **_row(res)})
            return True

    model = train(TrainConfig(algo=algo, seed=seed, total_timesteps=budget, callbacks=[Marks()]))
    wall = time.perf_counter() - t0 + train_time[0]
    final = evaluate(model, n_episodes=episodes, seed=EVAL_SEED)
    first95 = next((c["steps"] for c in curve if c["converged"] >= 0.95), None)
    return {
        "algo": algo,
        "seed": seed,
        "train_seconds": wall,
        "first_95": first95,
        "curve": curve,
        **_row(final),
    }


def baselines(episodes: int) -> list[dict[str, Any]]:
    from agents.baselines import lqr_controller, mpc_expert
    from agents.rl import evaluate

    out = []
    for name, ctrl in (("LQR", lqr_controller()), ("MPC", mpc_expert())):
        out.append({"algo": name, **_row(evaluate(ctrl, n_episodes=episodes, seed=EVAL_SEED))})
    return out


def speed(steps: int, repeats: int = 3) -> dict[str, float]:
    """PPO steps/s with 8 envs: the native adapter against DummyVecEnv, one process, same run,
    alternating the two ``repeats`` times (load changes over a run) and taking medians."""
    import numpy as np
    import torch

    from agents.rl import TrainConfig, train

    torch.set_num_threads(1)
    rates: dict[str, list[float]] = {"native": [], "dummy": []}
    for vec in ("native", "dummy"):  # warm-up, untimed (imports, first allocations)
        train(TrainConfig(total_timesteps=2048, n_envs=8, vec_env=vec, seed=0))
    for _ in range(repeats):
        for vec in ("native", "dummy"):
            t0 = time.perf_counter()
            train(TrainConfig(total_timesteps=steps, n_envs=8, vec_env=vec, seed=0))
            rates[vec].append(steps / (time.perf_counter() - t0))
    out = {k: float(np.median(v)) for k, v in rates.items()}
    out["ratio"] = out["native"] / out["dummy"]
    out["ratios_per_repeat"] = [a / b for a, b in zip(rates["native"], rates["dummy"], strict=True)]
    out.update(env_step_us(repeats))
    return out


def env_step_us(repeats: int) -> dict[str, float]:
    """The vector step alone (zero actions, ``VecMonitor`` on both), median microseconds per
    step of all envs, at 8 and 256 envs, alternating native and DummyVecEnv."""
    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from agents.rl import DEFAULT_ENV_ID
    from agents.vec_env import make_native_vec_env

    out: dict[str, float] = {}
    for n_envs, steps in ((8, 2000), (256, 200)):
        times: dict[str, list[float]] = {"native": [], "dummy": []}
        for _ in range(repeats):
            for vec in ("native", "dummy"):
                if vec == "native":
                    venv = VecMonitor(make_native_vec_env(DEFAULT_ENV_ID, n_envs, seed=0))
                else:
                    venv = VecMonitor(DummyVecEnv([lambda: gym.make(DEFAULT_ENV_ID)] * n_envs))
                    venv.seed(0)
                venv.reset()
                a = np.zeros((n_envs, 1), np.float32)
                t0 = time.perf_counter()
                for _ in range(steps):
                    venv.step_async(a)
                    venv.step_wait()
                times[vec].append((time.perf_counter() - t0) / steps * 1e6)
        for vec, v in times.items():
            out[f"env_step_us_{vec}_{n_envs}"] = float(np.median(v))
    return out


def table(runs: list[dict[str, Any]], base: list[dict[str, Any]]) -> str:
    lines = [
        "| algo | seed | steps | train wall [s] | first eval >= 95 % | converged | offset | return |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        steps = r["curve"][-1]["steps"] if r["curve"] else "-"
        lines.append(
            f"| {r['algo'].upper()} | {r['seed']} | {steps} | {r['train_seconds']:.0f} | "
            f"{r['first_95'] or '-'} | {100 * r['converged']:.0f} % | {r['offset']:.2e} | {r['return']:.1f} |"
        )
    for b in base:
        lines.append(
            f"| {b['algo']} | - | - | - | - | {100 * b['converged']:.0f} % | {b['offset']:.2e} | "
            f"{b['return']:.1f} |"
        )
    return "\n".join(lines)


def print_speed(s: dict[str, Any]) -> None:
    """The speed section's lines."""
    per = ", ".join(f"{r:.2f}" for r in s["ratios_per_repeat"])
    print(
        f"PPO, 8 envs: native {s['native']:.0f} steps/s, DummyVecEnv {s['dummy']:.0f} steps/s, "
        f"ratio {s['ratio']:.2f} (per repeat: {per})"
    )
    for n in (8, 256):
        nat, dum = s[f"env_step_us_native_{n}"], s[f"env_step_us_dummy_{n}"]
        print(f"vector step alone, {n} envs: native {nat:.0f} us, DummyVecEnv {dum:.0f} us, {dum / nat:.1f}x")


def _write(path: str, result: dict[str, Any]) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(result, fh, indent=2)
    os.replace(tmp, path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", default="ppo,sac")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--speed-steps", type=int, default=20_000)
    p.add_argument("--out", default="benchmarks/results_rl.json")
    p.add_argument("--speed-only", action="store_true", help="only the native-vs-DummyVecEnv PPO speed")
    p.add_argument("--budget", action="append", default=[], metavar="ALGO=STEPS", help="steps of ALGO")
    p.add_argument("--marks", action="append", default=[], metavar="ALGO=S1,S2", help="evaluation marks")
    args = p.parse_args()
    budget = dict(BUDGET)
    for item in args.budget:
        algo, _, steps = item.partition("=")
        if algo not in budget or not steps.isdigit():
            p.error(f"--budget {item!r} must be ALGO=STEPS with ALGO in {sorted(budget)}")
        budget[algo] = int(steps)
    marks = dict(MARKS)
    for item in args.marks:
        algo, _, steps = item.partition("=")
        marks[algo] = tuple(int(x) for x in steps.split(","))
    if args.speed_only:
        print_speed(speed(args.speed_steps))
        return
    algos = [a for a in args.algos.split(",") if a]
    t0 = time.perf_counter()
    runs: list[dict[str, Any]] = []
    base: list[dict[str, Any]] = []
    result: dict[str, Any] = {}
    with ProcessPoolExecutor(args.workers) as pool:
        base_f = pool.submit(baselines, args.episodes)
        futs = [
            pool.submit(run_one, a, s, args.episodes, budget[a], marks.get(a, (budget[a],)))
            for a in algos
            for s in range(args.seeds)
        ]
        for f in as_completed([base_f, *futs]):  # every result on disk as soon as it is in
            if f is base_f:
                base = f.result()
            else:
                runs.append(f.result())
                r = runs[-1]
                print(
                    f"done {r['algo']} seed {r['seed']}: {100 * r['converged']:.0f} % converged, "
                    f"{r['train_seconds']:.0f} s",
                    flush=True,
                )
            runs.sort(key=lambda r: (algos.index(r["algo"]), r["seed"]))
            result = {"runs": runs, "baselines": base, "wall_seconds": time.perf_counter() - t0}
            _write(args.out, result)
    if args.speed_steps:
        result["speed"] = speed(args.speed_steps)
        _write(args.out, result)
    print(table(runs, base))
    for r in runs:
        print(r["algo"], r["seed"], " ".join(f"{c['steps']}:{100 * c['converged']:.0f}%" for c in r["curve"]))
    if "speed" in result:
        print_speed(result["speed"])


if __name__ == "__main__":
    main()
