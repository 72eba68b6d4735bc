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
* ``cert-range``: the same with the range objective and target range 1.0;
* ``cert-steer``: ``cert-trace`` with the trace-range steering (:data:`STEER`: the region rows
  move only the reference block ``W^0 (Hx M + Hr)``, continuation 1.6x, an LMI step every 5
  epochs, heuristic penalties 3e-3 before the first certificate).

* ``cert-struct``: certified BC in error coordinates (:data:`STRUCT`,
  :mod:`agents.certified.structure`): the certified LQR + reference-path start, the first layer
  projected on the structure (feedback neurons blind to ``r``, one reference neuron with
  ``|c| <= d / (1.05 x 0.5)``), the clip-box penalty, no certificate penalty, an LMI step every
  5 epochs with 4 halvings, training continued from the unrepaired parameters;
  ``cert-struct-fast`` / ``cert-struct-lean``: an LMI step every 10 epochs with 1 / 0
  halvings (cheaper); ``cert-struct-range``: the range objective with target 1.0
  (``|c| <= d / 1.05``) and the LQR path at scale margin 4 (its share of the clip's box 1/4:
  the reference path takes ~0.72 of it); ``cert-struct-range-m1.8``: the same at the default
  margin 1.8 (its start does not certify: the clip's box exceeds the clip).

``--bc-methods`` picks the certified rows (``today`` always runs: the baseline of the ratios).

For each row: full-data MSE, the Thm 3 sound half-range at d = 0.345 of the reported network
with the trace and with the range objective (``-`` = not certified), wall time (training,
certification) and the overhead against ``today``'s wall time on the same seed, and the
certified-update counts.

``--ppo``: plain PPO vs certified PPO **from scratch** on the v1 task, one row per (seed,
method), both through ``agents.rl.train(TrainConfig(...))`` with the shipped ``ppo.yml`` and
``--ppo-steps`` steps; the certified run adds exactly what ``nntrack train rl --certified`` adds
(:func:`agents.certified.cli.rl_callback` with its defaults: Thm 3, d = 0.345, trace objective,
the model-based certified start of :mod:`agents.certified.init`, the penalty). Columns: return,
converged fraction and offset of the reported policy (the certified one for ``cert-ppo``; 50
episodes from seed 10000), Thm 3 range at d = 0.345 and at optimised d (search cut at
``OPT_D_LIMIT_S``), wall and CPU time of the training (certification included), the overhead
against the plain run of the same seed, the certified-update counts; the curves (training
return per rollout, certified range per check; for plain PPO the range of weight snapshots
every 20k steps, certified after training) go to the JSON for ``--figure``. ``--methods`` picks
one of the two (to run them as separate processes), ``--save-dir`` keeps each run's policy
(``METHOD_seedS.npz``, ``.cert.json``, ``.zip``; ``benchmarks/bench_agents_table.py`` loads them),
``--report ROWS.json ... [--figure OUT.png]`` prints the table of saved rows.

``--ppo-warm``: PPO (SB3 defaults, [5, 5] tanh actor) warm-started from the shipped certified
network on the current ``agents.rl.make_env("state")`` task, plain vs certified: the same
columns, with the certified-update counts.

Usage: ``python benchmarks/bench_certified.py [--seeds 0 1 2 3 4] [--epochs 200] [--skip-bc]
[--ppo [--methods ppo cert-ppo] [--save-dir DIR]] [--ppo-warm] [--ppo-steps 200000]
[--json OUT.json]``, ``python benchmarks/bench_certified.py --report ROWS.json ... [--figure
OUT.png]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np

from agents.certified.structure import STRUCTURED_BC

MODE = "state_reference"
#: wall-clock limit of the d search of one reported policy (an uncertifiable network runs the
#: whole ladder for minutes); when it passes the row says "-" (not certified within the limit)
OPT_D_LIMIT_S = 120.0


#: ``cert-steer``'s settings (benchmarks/results_certified.md, "trace-range steering")
STEER: dict[str, Any] = {
    "reference_only": True, "range_step": 1.6, "check_every": 5, "warmup_l2": 3e-3,
}  # fmt: skip
#: ``cert-struct``'s settings (benchmarks/results_certified.md, "error coordinates"): the
#: structured start and projection, no certificate penalty (``mu0 = 0``), an LMI step every 5
#: epochs, training continued from the unrepaired parameters (the best certified one is kept)
STRUCT: dict[str, Any] = {"structure": "default", **STRUCTURED_BC}
#: the certified BC rows: (name, objective, target range, CertifiedBCConfig overrides)
BC_METHODS: dict[str, tuple[str, float | None, dict[str, Any]]] = {
    "cert": ("trace", None, {}),
    "cert-trace": ("trace", 0.5, {}),
    "cert-range": ("range", 1.0, {}),
    "cert-steer": ("trace", 0.5, STEER),
    "cert-struct": ("trace", 0.5, STRUCT),
    "cert-struct-fast": ("trace", 0.5, {**STRUCT, "check_every": 10, "halvings": 1}),
    "cert-struct-lean": ("trace", 0.5, {**STRUCT, "check_every": 10, "halvings": 0}),
    "cert-struct-range": ("range", 1.0, {**STRUCT, "structure": {"feedback_margin": 4.0}}),
    "cert-struct-range-m1.8": ("range", 1.0, STRUCT),
}


def _overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """A ``"structure"`` entry (``"default"`` or a dict of its fields) as a ``StructureConfig``."""
    from agents.certified.structure import StructureConfig

    out = dict(overrides)
    if out.get("structure") == "default":
        out["structure"] = StructureConfig()
    elif isinstance(out.get("structure"), dict):
        out["structure"] = StructureConfig(**out["structure"])
    return out


def _ranges(net: Any) -> tuple[float, float]:
    from agents.certified.updates import CertifyConfig, certify_network, half_range

    out = []
    for obj in ("trace", "range"):
        c = certify_network(net, CertifyConfig(objective=obj))
        out.append(half_range(c))
    return out[0], out[1]


def bench_bc_seed(
    seed: int, epochs: int, methods: tuple[str, ...] = tuple(BC_METHODS)
) -> list[dict[str, Any]]:
    """``today`` and the certified rows ``methods`` of one seed."""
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
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    res = im.behaviour_cloning(pol, data, epochs=epochs, hidden_l2=1e-3, reference_l2=1e-3,
                               reference_direction=im.reference_direction(plant, MODE), seed=seed,
                               progress=False)  # fmt: skip
    t_today, c_today = time.perf_counter() - t0, time.process_time() - c0
    tr, rg = _ranges(im.policy_network(pol, plant, MODE))
    rows.append({"seed": seed, "method": "today", "mse": res.final_loss, "range_trace": tr, "range_range": rg,
                 "wall_s": t_today, "train_s": t_today, "certify_s": 0.0, "cpu_s": c_today,
                 "load_avg": (load0, os.getloadavg()[0])})  # fmt: skip
    for name in methods:
        obj, target, overrides = BC_METHODS[name]
        pol = policy()
        load0 = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            r = certified_behaviour_cloning(
                pol,
                data,
                CertifyConfig(objective=obj, target_range=target),
                CertifiedBCConfig(epochs=epochs, seed=seed, **_overrides(overrides)),
            )
        except NotCertifiedError as exc:
            rows.append({"seed": seed, "method": name, "error": str(exc), "wall_s": time.perf_counter() - t0})
            continue
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        tr, rg = _ranges(r.best_network)
        first = next((h["epoch"] for h in r.history if h["status"] != "uncertified"), None)
        rows.append({"seed": seed, "method": name, "mse": r.best_mse, "range_trace": tr, "range_range": rg,
                     "wall_s": wall, "train_s": r.train_time_s, "certify_s": r.certify_time_s,
                     "overhead": wall / t_today - 1.0, "cpu_s": cpu, "cpu_overhead": cpu / c_today - 1.0,
                     "stats": r.stats, "first_certified_epoch": first,
                     "target_met": r.target_met, "mse_ratio": r.best_mse / res.final_loss,
                     "load_avg": (load0, os.getloadavg()[0])})  # fmt: skip
    return rows


def _fmt(x: Any, spec: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return format(x, spec)


def print_bc(rows: list[dict[str, Any]]) -> None:
    head = ["seed", "method", "MSE", "Thm 3 range (trace)", "Thm 3 range (range obj.)",
            "wall [s] (train + certify)", "overhead vs today", "CPU [s], overhead", "first certified epoch",
            "accepted/shortened/rejected", "MSE / today's", "load avg (start, end)"]  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        if "error" in r:
            print(
                f"| {r['seed']} | {r['method']} | not certified: {r['error']} | | "
                f"| {r['wall_s']:.1f} | | | | | | |"
            )
            continue
        st = r.get("stats")
        counts = f"{st['accepted']}/{st['shortened']}/{st['rejected']}" if st else ""
        ov = f"{100 * r['overhead']:+.0f} %" if "overhead" in r else ""
        cpu = f"{r['cpu_s']:.1f}" if "cpu_s" in r else ""
        if "cpu_overhead" in r:
            cpu += f", {100 * r['cpu_overhead']:+.0f} %"
        print(
            f"| {r['seed']} | {r['method']} | {r['mse']:.3g} | {_fmt(r['range_trace'])} "
            f"| {_fmt(r['range_range'])} "
            f"| {r['wall_s']:.1f} ({r['train_s']:.1f} + {r['certify_s']:.1f}) | {ov} | {cpu} "
            f"| {r.get('first_certified_epoch', '') if r['method'] != 'today' else ''} | {counts} "
            f"| {_fmt(r.get('mse_ratio'), '.2f')} | {'{:.1f}, {:.1f}'.format(*r['load_avg'])} |"
        )


class _Curve:
    """SB3 callback: per rollout, the mean return of the last training episodes (stochastic
    policy, ``ep_info_buffer``) and, every ``snap_every`` steps, a copy of the actor's weights
    (certified after training, so that the plain run's wall time holds no certification)."""

    def __new__(cls, snap_every: int) -> Any:
        from stable_baselines3.common.callbacks import BaseCallback

        class Curve(BaseCallback):  # type: ignore[misc]
            def __init__(self) -> None:
                super().__init__(0)
                self.returns: list[tuple[int, float]] = []
                self.snaps: list[tuple[int, Any]] = []

            def _snap(self) -> None:
                import copy

                self.snaps.append((int(self.num_timesteps), copy.deepcopy(self.model.policy.state_dict())))

            def _on_training_start(self) -> None:
                self._snap()

            def _on_step(self) -> bool:
                return True

            def _on_rollout_end(self) -> None:
                buf = [ep["r"] for ep in self.model.ep_info_buffer]
                if buf:
                    self.returns.append((int(self.num_timesteps), float(np.mean(buf))))
                if self.num_timesteps - self.snaps[-1][0] >= snap_every:
                    self._snap()

            def _on_training_end(self) -> None:
                self._snap()

        return Curve()


def _range_curve(model: Any, snaps: list[tuple[int, Any]]) -> list[tuple[int, float]]:
    """Thm 3 half-range at d = 0.345 of each snapshot's deterministic policy (NaN: not certified)."""
    from agents.certified.updates import CertifyConfig, certify_network, half_range
    from agents.export import export_policy

    keep = model.policy.state_dict()
    out = []
    for steps, sd in snaps:
        model.policy.load_state_dict(sd)
        out.append(
            (steps, half_range(certify_network(export_policy(model.policy, mode=MODE), CertifyConfig())))
        )
    model.policy.load_state_dict(keep)
    return out


def bench_ppo_run(
    seed: int, method: str, steps: int, save_dir: str | None = None, opt_d_limit: float = OPT_D_LIMIT_S
) -> dict[str, Any]:
    """One row: plain PPO (``ppo``) or certified PPO from scratch (``cert-ppo``) on the v1 task.

    Both through ``agents.rl.train(TrainConfig(...))`` with the shipped ``ppo.yml``; the
    certified run adds exactly what ``nntrack train rl --certified`` adds
    (:func:`agents.certified.cli.rl_callback` with its defaults: Thm 3, d = 0.345, trace
    objective, the model-based certified start, the penalty). The reported policy is the
    certified one of the callback (the model's own when the last update was certified).
    """
    from agents import rl
    from agents.certified.cli import rl_callback
    from agents.certified.updates import CertifyConfig, certify_network, half_range, write_certified
    from agents.export import export_policy
    from gym_nntrack import certify

    cb = rl_callback() if method == "cert-ppo" else None
    curve = _Curve(20_000)
    cfg = rl.TrainConfig(algo="ppo", total_timesteps=steps, seed=seed, certified=cb, callbacks=[curve])
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    model = rl.train(cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    net = export_policy(model.policy, mode=MODE)
    row: dict[str, Any] = {"seed": seed, "method": method, "steps": steps, "wall_s": wall, "cpu_s": cpu,
                           "load_avg": (load0, os.getloadavg()[0])}  # fmt: skip
    if cb is not None:
        up = cb.updater
        row["stats"] = up.stats.as_dict()
        row["init"] = cb.init_message
        row["range_curve"] = [(h["timesteps"], h["half_range"]) for h in cb.history]
        if up.certificate is None:
            row.update(status_345="none certified", range_345=float("nan"), range_opt_d=float("nan"))
            return row
        net = up.network
    else:
        row["range_curve"] = _range_curve(model, curve.snaps)
    row["return_curve"] = curve.returns
    ev = rl.evaluate(net, 50, "state", seed=10_000)
    c345 = certify_network(net, CertifyConfig())
    copt = (
        certify(net, theorem="reference-set", optimize_d=True, time_limit=opt_d_limit)
        if opt_d_limit > 0
        else c345
    )
    row.update(return_=float(ev.mean_return), converged=float(ev.converged_fraction),
               offset=float(ev.mean_offset), status_345=c345.status, range_345=half_range(c345),
               range_opt_d=half_range(copt), d_opt=float(np.min(copt.d)) if copt.d is not None else None,
               sha256=net.sha256())  # fmt: skip
    row["return"] = row.pop("return_")
    if save_dir is not None:
        stem = os.path.join(save_dir, f"{method}_seed{seed}")
        if cb is not None:
            write_certified(net, cb.updater.certificate, stem + ".npz")
        else:
            net.save(stem + ".npz")
        if net.sha256() == export_policy(model.policy, mode=MODE).sha256():
            model.save(stem + ".zip")
    return row


def bench_ppo(
    seeds: list[int], steps: int, methods: list[str], save_dir: str | None, opt_d_limit: float = OPT_D_LIMIT_S
) -> list[dict[str, Any]]:
    """Plain vs certified PPO from scratch, one row per (seed, method)."""
    rows = []
    for seed in seeds:
        for method in methods:
            row = bench_ppo_run(seed, method, steps, save_dir, opt_d_limit)
            rows.append(row)
            print(
                json.dumps({k: v for k, v in row.items() if not k.endswith("curve")}, default=float),
                flush=True,
            )
    return rows


def ppo_table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of the PPO rows (overhead against the plain run of the same seed)."""
    plain = {r["seed"]: r for r in rows if r["method"] == "ppo"}
    lines = [
        "| seed | method | return | converged | offset | Thm 3 at d = 0.345 | range at optimised d (d) "
        "| wall [s] (of which certify) | CPU [s] | overhead vs PPO: wall, CPU "
        "| checks: accepted/shortened/rejected | solves, carried | load avg (start, end) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r["seed"], r["method"] != "ppo")):
        st = r.get("stats")
        cert_s = f" ({st['certify_time_s']:.1f})" if st else ""
        over = ""
        if st and r["seed"] in plain:
            p = plain[r["seed"]]
            over = f"{100 * (r['wall_s'] / p['wall_s'] - 1):+.0f} %"
            if "cpu_s" in r and "cpu_s" in p:
                over += f", {100 * (r['cpu_s'] / p['cpu_s'] - 1):+.0f} %"
        counts = f"{st['checks']}: {st['accepted']}/{st['shortened']}/{st['rejected']}" if st else ""
        solves = f"{st['solves']}, {st['carried']}" if st and "solves" in st else ""
        load = "{:.1f}, {:.1f}".format(*r["load_avg"]) if r.get("load_avg") else ""
        s345 = r["status_345"] if not np.isfinite(r["range_345"]) else f"certified, {r['range_345']:.3f}"
        dopt = f" ({r['d_opt']:.3f})" if r.get("d_opt") is not None else ""
        lines.append(
            f"| {r['seed']} | {r['method']} | {_fmt(r.get('return'), '.2f')} | "
            f"{100 * r.get('converged', float('nan')):.0f} % | {_fmt(r.get('offset'), '.2e')} | {s345} | "
            f"{_fmt(r['range_opt_d'])}{dopt} | {r['wall_s']:.1f}{cert_s} | {_fmt(r.get('cpu_s'), '.1f')} "
            f"| {over} | {counts} | {solves} | {load} |"
        )
    return "\n".join(lines)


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


def ppo_figure(rows: list[dict[str, Any]], path: str) -> None:
    """Training return and certified Thm 3 half-range (d = 0.345) against steps, per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_c) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    colour = {"ppo": "tab:grey", "cert-ppo": "tab:blue"}
    name = {"ppo": "PPO", "cert-ppo": "certified PPO"}
    seen: set[str] = set()
    for r in sorted(rows, key=lambda r: r["method"]):
        m = r["method"]
        label = None if m in seen else name[m]
        seen.add(m)
        if r.get("return_curve"):
            t, v = np.array(r["return_curve"]).T
            ax_r.plot(t, v, color=colour[m], alpha=0.7, label=label)
        t, h = np.array(r["range_curve"], dtype=float).T
        ok = np.isfinite(h)
        ax_c.plot(t[ok], h[ok], ".-", color=colour[m], alpha=0.7, label=label)
        ax_c.plot(t[~ok], np.full((~ok).sum(), 0.02), "x", color=colour[m], alpha=0.7)
    ax_r.set_ylabel("training return (last episodes)")
    ax_r.legend()
    ax_c.set_yscale("log")
    ax_c.axhline(0.5, color="k", lw=0.8, ls="--")
    ax_c.set_ylabel("Thm 3 half-range, d = 0.345\n(x at 0.02: not certified)")
    ax_c.set_xlabel("environment steps")
    fig.suptitle("Certified vs plain PPO on the v1 task (one line per seed)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--skip-bc", action="store_true")
    ap.add_argument("--ppo", action="store_true")
    ap.add_argument(
        "--ppo-warm", action="store_true", help="PPO from the shipped network, plain vs certified"
    )
    ap.add_argument("--ppo-steps", type=int, default=200_000)
    ap.add_argument("--bc-methods", nargs="+", choices=tuple(BC_METHODS), default=list(BC_METHODS))
    ap.add_argument("--methods", nargs="+", choices=("ppo", "cert-ppo"), default=["ppo", "cert-ppo"])
    ap.add_argument(
        "--save-dir", metavar="DIR", help="--ppo: write each run's policy (NET.npz, MODEL.zip) here"
    )
    ap.add_argument(
        "--report", nargs="+", metavar="ROWS.json", help="print the PPO table of these JSON files"
    )
    ap.add_argument("--figure", metavar="OUT.png", help="with --report: the curves figure")
    ap.add_argument(
        "--opt-d-limit", type=float, default=OPT_D_LIMIT_S,
        help="--ppo: time limit of the optimised-d search after each run (0: skip it, report d = 0.345)",
    )  # fmt: skip
    ap.add_argument("--json", metavar="OUT.json")
    args = ap.parse_args(argv)
    out: dict[str, Any] = {}
    if args.report:
        rows = [r for path in args.report for r in json.load(open(path, encoding="utf-8")).get("ppo", [])]
        print(ppo_table(rows))
        if args.figure:
            ppo_figure(rows, args.figure)
        return 0
    if not args.skip_bc:
        rows = []
        for seed in args.seeds:
            rows += bench_bc_seed(seed, args.epochs, tuple(args.bc_methods))
            print(f"seed {seed} done", flush=True)
        print_bc(rows)
        out["bc"] = rows
    if args.ppo:
        out["ppo"] = bench_ppo(args.seeds, args.ppo_steps, args.methods, args.save_dir, args.opt_d_limit)
    if args.ppo_warm:
        out["ppo_warm"] = bench_ppo_warm(args.seeds, args.ppo_steps)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
