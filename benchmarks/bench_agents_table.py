"""The evaluation table of issue 11 (item 4): LQR, MPC, BC, certified BC, PPO, certified PPO, SAC.

``python benchmarks/bench_agents_table.py [--seed 1] [--work-dir DIR] [--episodes 50]
[--ppo-timesteps 100000] [--sac-timesteps 20000] [--out benchmarks/results_agents.md]``
(about 17 min on the loaded 2-core machine; the budgets are cut below the hyperparameter files'
200k / 50k to keep it under 20 min: the PPO budget is the one of the 5-seed certified PPO
benchmark, ``results_certified.md``)

Every agent is trained (or, when ``WORK_DIR/AGENT_seedS.npz`` exists already, loaded: e.g. the
PPO runs that ``benchmarks/bench_certified.py --ppo --save-dir DIR`` wrote) through the CLI,
``nntrack train imitation [--certified]`` and ``nntrack train rl [--certified] --algo ppo|sac``
with their defaults (``nntrack export`` for the plain RL models), and evaluated through the
code of ``nntrack evaluate NET.npz --json`` (:func:`gym_nntrack.cli.main`, stdout parsed), on
the v1 task (``gym_nntrack/PendulumTracking-v1``), ``--episodes`` episodes from ``--eval-seed``.
LQR and MPC are the ``lqr`` / ``mpc`` baselines of ``nntrack evaluate`` (no network: not
certified, "n/a").

Columns: converged %, offset (``mean_offset``: ``|r - y|`` at the last step, mean over the
episodes), return; Thm 2 state volume (:meth:`Certificate.state_volume`) at optimised ``d``;
Thm 3 sound half-range at ``d = 0.345`` and at optimised ``d`` (trace objective, ``-`` = not
certified; a d search is cut at ``--time-limit`` seconds, an uncertifiable network otherwise
runs the whole ladder for minutes); the paper's governor scenario
(:func:`gym_nntrack.paper.reproduce.governor_scenario`, request ``r = -1``, 750 steps, governed with
the agent's Thm 3 certificate at d = 0.345, else at optimised d): the final applied reference
and the number of interventions.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

AGENTS = ("lqr", "mpc", "bc", "cert-bc", "ppo", "cert-ppo", "sac")
LABEL = {
    "lqr": "LQR (model)",
    "mpc": "MPC (expert)",
    "bc": "BC",
    "cert-bc": "certified BC",
    "ppo": "PPO",
    "cert-ppo": "certified PPO",
    "sac": "SAC",
}


def _cli(argv: list[str]) -> tuple[int, str]:
    """``nntrack ARGV`` in this process; exit code and stdout."""
    from gym_nntrack.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    return int(code), buf.getvalue()


def _train(agent: str, seed: int, stem: str, timesteps: dict[str, int | None]) -> dict[str, Any]:
    """Train ``agent`` through the CLI; write ``STEM.npz``. Returns the run's note."""
    common = ["--seed", str(seed), "--no-progress", "-o", stem + ".zip"]
    if agent == "bc":
        argv = ["train", "imitation", "--network", stem + ".npz", *common]
    elif agent == "cert-bc":
        argv = ["train", "imitation", "--certified", *common]
    else:
        n = timesteps.get("sac" if agent == "sac" else "ppo")
        steps = ["--timesteps", str(n)] if n else []
        algo = "sac" if agent == "sac" else "ppo"
        cert = ["--certified", "--theorem", "reference-set"] if agent == "cert-ppo" else []
        argv = ["train", "rl", *cert, "--algo", algo, *steps, *common]
    t0 = time.perf_counter()
    code, out = _cli(argv)
    wall = time.perf_counter() - t0
    if agent in ("ppo", "sac") and code == 0:
        code, _ = _cli(["export", stem + ".zip", "-o", stem + ".npz"])
    return {"cmd": "nntrack " + " ".join(argv), "exit": code, "train_wall_s": round(wall, 1),
            "last_line": out.strip().splitlines()[-1] if out.strip() else ""}  # fmt: skip


def _evaluate(target: str, episodes: int, seed: int) -> dict[str, Any]:
    code, out = _cli(["evaluate", target, "--json", "--episodes", str(episodes), "--seed", str(seed)])
    if code != 0:
        raise RuntimeError(f"nntrack evaluate {target} failed ({code})")
    return dict(json.loads(out.strip().splitlines()[-1]))


def _half(cert: Any) -> float:
    from agents.certified.updates import half_range

    return half_range(cert)


def _certificates(path: str, limit: float) -> dict[str, Any]:
    """Thm 2 volume at optimised d, Thm 3 ranges at d = 0.345 and optimised d, the governor."""
    from gym_nntrack import Network, certify
    from gym_nntrack.paper.reproduce import governor_scenario

    net = Network.load(path)
    t2 = certify(net, theorem="local", optimize_d=True, time_limit=limit)
    t3 = certify(net, theorem="reference-set", d=0.345)
    t3o = certify(net, theorem="reference-set", optimize_d=True, time_limit=limit)
    out: dict[str, Any] = {
        "thm2_status": t2.status,
        "thm2_reason": t2.reason,
        "thm3_reason_opt_d": t3o.reason,
        "thm2_volume_opt_d": t2.state_volume() if t2.certified else float("nan"),
        "thm3_status_345": t3.status,
        "thm3_range_345": _half(t3),
        "thm3_range_opt_d": _half(t3o),
        "thm3_d_opt": float(np.min(t3o.d)) if t3o.certified and t3o.d is not None else float("nan"),
    }
    gov = t3 if t3.certified else (t3o if t3o.certified else None)
    if gov is not None:
        sc = governor_scenario(gov, net, request=-1.0)
        out["gov_cert"] = "d = 0.345" if gov is t3 else "optimised d"
        out["gov_final_reference"] = sc["final_reference"]
        out["gov_interventions"] = sc["interventions"]
        out["gov_converged"] = sc["converged"]
    return out


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    os.makedirs(args.work_dir, exist_ok=True)
    rows = []
    for agent in args.agents:
        t0 = time.perf_counter()
        row: dict[str, Any] = {"agent": agent, "seed": args.seed}
        if agent in ("lqr", "mpc"):
            row["eval"] = _evaluate(agent, args.episodes, args.eval_seed)
        else:
            stem = os.path.join(args.work_dir, f"{agent}_seed{args.seed}")
            if os.path.exists(stem + ".npz"):
                row["run"] = {"loaded": stem + ".npz"}
            else:
                steps = {"ppo": args.ppo_timesteps, "sac": args.sac_timesteps}
                row["run"] = _train(agent, args.seed, stem, steps)
            if not os.path.exists(stem + ".npz"):
                row["eval"] = None  # e.g. certified training that certified nothing (exit 1)
            else:
                row["eval"] = _evaluate(stem + ".npz", args.episodes, args.eval_seed)
                row.update(_certificates(stem + ".npz", args.time_limit))
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        rows.append(row)
        print(json.dumps(row, default=float), flush=True)
    return rows


def _f(x: Any, spec: str) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return format(x, spec)


def _why(row: dict[str, Any], key: str) -> str:
    """`` (time limit)`` when a d search was cut (not certified within the limit)."""
    return " (time limit)" if str(row.get(key, "")).startswith("time limit") else ""


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| agent | converged | offset | return | Thm 2 volume (opt. d) | Thm 3 range d = 0.345 "
        "| Thm 3 range (opt. d) | governor r = -1: final r, interventions |\n"
        "|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        ev = r.get("eval")
        if ev is None:
            lines.append(
                f"| {LABEL[r['agent']]} | (no policy: {r.get('run', {}).get('last_line', '')}) |||||||"
            )
            continue
        base = (
            f"| {LABEL[r['agent']]} | {100 * ev['converged_fraction']:.0f} % | {ev['mean_offset']:.2e} "
            f"| {ev['mean_return']:.2f} "
        )
        if r["agent"] in ("lqr", "mpc"):
            lines.append(base + "| n/a | n/a | n/a | n/a |")
            continue
        d_opt = f" (d {r['thm3_d_opt']:.3f})" if np.isfinite(r.get("thm3_d_opt", float("nan"))) else ""
        gov = "-"
        if "gov_final_reference" in r:
            gov = f"{r['gov_final_reference']:+.3f}, {r['gov_interventions']} ({r['gov_cert']})"
        lines.append(
            base + f"| {_f(r['thm2_volume_opt_d'], '.3g')}{_why(r, 'thm2_reason')} "
            f"| {_f(r['thm3_range_345'], '.3f')} "
            f"| {_f(r['thm3_range_opt_d'], '.3f')}{d_opt}{_why(r, 'thm3_reason_opt_d')} | {gov} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1, help="training seed of every agent (default 1)")
    ap.add_argument("--agents", nargs="+", choices=AGENTS, default=list(AGENTS))
    ap.add_argument(
        "--work-dir", default="/tmp/bench_agents_table", help="trained agents (reused if present)"
    )
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=10_000)
    ap.add_argument(
        "--ppo-timesteps",
        type=int,
        default=100_000,
        help="PPO and certified PPO (default 100k; 0: ppo.yml's)",
    )
    ap.add_argument("--sac-timesteps", type=int, default=20_000, help="SAC (default 20k; 0: sac.yml's)")
    ap.add_argument("--time-limit", type=float, default=60.0, help="seconds per d search (default 60)")
    ap.add_argument("--out", default=None, help="write the table into this markdown file")
    ap.add_argument("--json", default=None, help="raw rows")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = run(args)
    text = table(rows)
    print(text)
    print(f"total wall time {time.perf_counter() - t0:.0f} s")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1, default=float)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(_report(args, rows, text, time.perf_counter() - t0))
    return 0


def _run_note(run: dict[str, Any]) -> str:
    if "cmd" not in run:
        return f"loaded `{run['loaded']}`"
    return f"`{run['cmd']}` (exit {run['exit']}, {run['train_wall_s']} s): {run['last_line']}"


def _report(args: argparse.Namespace, rows: list[dict[str, Any]], text: str, wall: float) -> str:
    runs = "\n".join(f"- {LABEL[r['agent']]}: {_run_note(r['run'])}" for r in rows if "run" in r)
    return (
        "# Agents on the v1 task: tracking and certificates (issue 11, item 4)\n\n"
        f"Written by `python benchmarks/bench_agents_table.py --seed {args.seed} --ppo-timesteps "
        f"{args.ppo_timesteps} --sac-timesteps {args.sac_timesteps} --work-dir {args.work_dir} "
        f"--time-limit {args.time_limit:g} --out {args.out}` "
        f"(total {wall:.0f} s on the shared 2-core machine). "
        f"{args.episodes} episodes `reset(seed={args.eval_seed} + i)` through `nntrack evaluate NET --json`; "
        "certificates of the evaluated network (`.npz`, action clip included), sound sectors, trace "
        f"objective; d searches cut at {args.time_limit:g} s. Governor: the paper's scenario, request "
        "r = -1, 750 steps (`gym_nntrack.paper.reproduce.governor_scenario`).\n\n"
        f"{text}\n\nAgents:\n\n{runs}\n"
    )


if __name__ == "__main__":
    raise SystemExit(main())
