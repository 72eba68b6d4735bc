"""Certified training benchmark (issue 11): certified BC over seeds, optionally certified PPO.

Targets (issue 11, 5 seeds): certified BC reaches a Thm 3 sound range at d = 0.345 of >= +-0.5
with the trace objective and >= +-1.0 with the range objective, with an imitation MSE within 2x
of today's penalised BC; certification in the loop costs <= 50 % of the plain training's wall
time (stated per run).

Rows per seed (MPC data of the CLI defaults: 60 trajectories x 100 steps, data seed = seed,
200 epochs, policy seed = seed):

* ``today``: :func:`agents.imitation.behaviour_cloning` with today's penalties
  (``hidden_l2 = reference_l2 = 1e-3``, the CLI defaults), certified afterwards;
* ``cert``: :func:`agents.certified.imitation.certified_behaviour_cloning`, Thm 3, trace
  objective, no target range (the best certified policy of the run: the lowest MSE);
* ``cert-trace``: the same with the target range 0.5 (steering the region rows; the best
  policy meeting it, else the widest);
* ``cert-range``: the same with the range objective and target range 1.0.

For each row: full-data MSE, the Thm 3 sound half-range at d = 0.345 of the reported network
with the trace and with the range objective (``-`` = not certified), wall time (training,
certification) and the overhead against ``today``'s wall time on the same seed, and the
certified-update counts.

``--ppo``: plain PPO vs PPO with :class:`agents.certified.callback.CertifiedCallback` (and its
penalty) from scratch, through ``agents.rl.train(TrainConfig(...))`` (the issue-10 API; the
rows are skipped with a note when it is not there), ``--ppo-steps`` each: return and converged
fraction (``agents.rl.evaluate``), Thm 3 range at d = 0.345 and at optimised d, wall time.

``--ppo-warm``: PPO (SB3 defaults, [5, 5] tanh actor) warm-started from the shipped certified
network on the current ``agents.rl.make_env("state")`` task, plain vs certified: the same
columns, with the certified-update counts.

Usage: ``python benchmarks/bench_certified.py [--seeds 0 1 2 3 4] [--epochs 200] [--skip-bc]
[--ppo] [--ppo-warm] [--ppo-steps 100000] [--json OUT.json]``.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

MODE = "state_reference"


def _ranges(net: Any) -> tuple[float, float]:
    from agents.certified.updates import CertifyConfig, certify_network, half_range

    out = []
    for obj in ("trace", "range"):
        c = certify_network(net, CertifyConfig(objective=obj))
        out.append(half_range(c))
    return out[0], out[1]


def bench_bc_seed(seed: int, epochs: int) -> list[dict[str, Any]]:
    """The three rows of one seed."""
    import torch

    from agents import imitation as im
    from agents.certified.imitation import CertifiedBCConfig, NotCertifiedError, certified_behaviour_cloning
    from agents.certified.updates import CertifyConfig
    from agents.mpc import TrackingMPC
    from gym_nntrack import pendulum

    torch.set_num_threads(1)
    plant = pendulum()
    data = im.mpc_dataset(TrackingMPC(plant), MODE, 60, 100, seed=seed, progress=False)
    rows: list[dict[str, Any]] = []

    def policy() -> Any:
        return im.make_policy(im.observation_space(plant, MODE), im.action_space(plant), seed=seed)

    pol = policy()
    t0 = time.perf_counter()
    res = im.behaviour_cloning(pol, data, epochs=epochs, hidden_l2=1e-3, reference_l2=1e-3,
                               reference_direction=im.reference_direction(plant, MODE), seed=seed,
                               progress=False)  # fmt: skip
    t_today = time.perf_counter() - t0
    tr, rg = _ranges(im.policy_network(pol, plant, MODE))
    rows.append({"seed": seed, "method": "today", "mse": res.final_loss, "range_trace": tr, "range_range": rg,
                 "wall_s": t_today, "train_s": t_today, "certify_s": 0.0})  # fmt: skip
    for name, obj, target in (
        ("cert", "trace", None),
        ("cert-trace", "trace", 0.5),
        ("cert-range", "range", 1.0),
    ):
        pol = policy()
        t0 = time.perf_counter()
        try:
            r = certified_behaviour_cloning(
                pol,
                data,
                CertifyConfig(objective=obj, target_range=target),
                CertifiedBCConfig(epochs=epochs, seed=seed),
            )
        except NotCertifiedError as exc:
            rows.append({"seed": seed, "method": name, "error": str(exc), "wall_s": time.perf_counter() - t0})
            continue
        wall = time.perf_counter() - t0
        tr, rg = _ranges(r.best_network)
        first = next((h["epoch"] for h in r.history if h["status"] != "uncertified"), None)
        rows.append({"seed": seed, "method": name, "mse": r.best_mse, "range_trace": tr, "range_range": rg,
                     "wall_s": wall, "train_s": r.train_time_s, "certify_s": r.certify_time_s,
                     "overhead": wall / t_today - 1.0, "stats": r.stats, "first_certified_epoch": first,
                     "target_met": r.target_met})  # fmt: skip
    return rows


def _fmt(x: Any, spec: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return format(x, spec)


def print_bc(rows: list[dict[str, Any]]) -> None:
    head = ["seed", "method", "MSE", "Thm 3 range (trace)", "Thm 3 range (range obj.)",
            "wall [s] (train + certify)", "overhead vs today", "first certified epoch",
            "accepted/shortened/rejected"]  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(
                f"| {r['seed']} | {r['method']} | not certified: {r['error']} | | | {r['wall_s']:.1f} | | | |"
            )
            continue
        st = r.get("stats")
        counts = f"{st['accepted']}/{st['shortened']}/{st['rejected']}" if st else ""
        ov = f"{100 * r['overhead']:+.0f} %" if "overhead" in r else ""
        print(
            f"| {r['seed']} | {r['method']} | {r['mse']:.3g} | {_fmt(r['range_trace'])} "
            f"| {_fmt(r['range_range'])} "
            f"| {r['wall_s']:.1f} ({r['train_s']:.1f} + {r['certify_s']:.1f}) | {ov} "
            f"| {r.get('first_certified_epoch', '') if r['method'] != 'today' else ''} | {counts} |"
        )


def bench_ppo(seeds: list[int], steps: int) -> list[dict[str, Any]]:
    """Plain vs certified PPO from scratch through ``agents.rl.train(TrainConfig)``."""
    from agents import rl
    from agents.certified.callback import CertifiedCallback
    from agents.certified.loss import PenaltyConfig
    from agents.certified.updates import CertifyConfig, certify_network, half_range
    from agents.export import export_policy
    from gym_nntrack import certify

    if not hasattr(rl, "TrainConfig"):
        print("PPO rows skipped: agents.rl has no TrainConfig (the issue-10 training API) on this branch")
        return []
    rows = []
    for seed in seeds:
        for certified in (False, True):
            cb = CertifiedCallback(CertifyConfig(), penalty=PenaltyConfig()) if certified else None
            t0 = time.perf_counter()
            model = rl.train(rl.TrainConfig(algo="ppo", total_timesteps=steps, seed=seed,
                                            callbacks=[cb] if cb else []))  # fmt: skip
            wall = time.perf_counter() - t0
            net = export_policy(model.policy, mode=MODE)
            ev = rl.evaluate(model, 50, "state", seed=1000 + seed)
            c345 = certify_network(net, CertifyConfig())
            copt = certify(net, theorem="reference-set", optimize_d=True)
            row = {"seed": seed, "method": "cert-ppo" if certified else "ppo", "wall_s": wall,
                   "return": float(ev.mean_return), "converged": float(ev.converged_fraction),
                   "range_345": half_range(c345), "range_opt_d": half_range(copt)}  # fmt: skip
            if cb is not None and cb.updater is not None:
                row["stats"] = cb.updater.stats.as_dict()
            rows.append(row)
            print(row, flush=True)
    return rows


def bench_ppo_warm(seeds: list[int], steps: int) -> list[dict[str, Any]]:
    """PPO warm-started from the shipped (certified) network, SB3 defaults, plain vs certified."""
    import stable_baselines3 as sb3
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents import rl
    from agents.certified.callback import CertifiedCallback
    from agents.certified.loss import PenaltyConfig
    from agents.certified.updates import CertifyConfig, certify_network, half_range, load_network
    from agents.export import export_policy
    from gym_nntrack import certify, default_network

    torch.set_num_threads(1)
    rows = []
    for seed in seeds:
        for certified in (False, True):
            env = DummyVecEnv([lambda: rl.make_env("state")])
            model = sb3.PPO("MlpPolicy", env, seed=seed, device="cpu", policy_kwargs=rl.policy_kwargs("ppo"))
            load_network(model.policy, default_network())
            cb = CertifiedCallback(CertifyConfig(), penalty=PenaltyConfig()) if certified else None
            t0 = time.perf_counter()
            model.learn(steps, callback=cb)
            wall = time.perf_counter() - t0
            net = export_policy(model.policy, mode=MODE)
            ev = rl.evaluate(model, 20, "state", seed=100 + seed)
            c345 = certify_network(net, CertifyConfig())
            copt = certify(net, theorem="reference-set", optimize_d=True)
            row = {"seed": seed, "method": "cert-ppo-warm" if certified else "ppo-warm", "wall_s": wall,
                   "return": float(ev.mean_return), "converged": float(ev.converged_fraction),
                   "status_345": c345.status, "range_345": half_range(c345),
                   "range_opt_d": half_range(copt)}  # fmt: skip
            if cb is not None and cb.updater is not None:
                row["stats"] = cb.updater.stats.as_dict()
            rows.append(row)
            print(row, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--skip-bc", action="store_true")
    ap.add_argument("--ppo", action="store_true")
    ap.add_argument(
        "--ppo-warm", action="store_true", help="PPO from the shipped network, plain vs certified"
    )
    ap.add_argument("--ppo-steps", type=int, default=100_000)
    ap.add_argument("--json", metavar="OUT.json")
    args = ap.parse_args(argv)
    out: dict[str, Any] = {}
    if not args.skip_bc:
        rows = []
        for seed in args.seeds:
            rows += bench_bc_seed(seed, args.epochs)
            print(f"seed {seed} done", flush=True)
        print_bc(rows)
        out["bc"] = rows
    if args.ppo:
        out["ppo"] = bench_ppo(args.seeds, args.ppo_steps)
    if args.ppo_warm:
        out["ppo_warm"] = bench_ppo_warm(args.seeds, args.ppo_steps)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
