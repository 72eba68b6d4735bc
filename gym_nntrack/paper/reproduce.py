"""The paper's numerical example end to end (Pauli et al., section 4): the main job.

On the shipped default network (or a given one) it runs Thm 1; Thm 2 with ``d = 0.345`` at
``r = 0`` and with optimised ``d``; Thm 3 at ``r_nom = 0`` with the paper's sectors and with
the sound default; and the reference-governor scenario (request ``r = -1`` from a state in
the certified set) with and without the governor. It returns the results as a dict (the
content of ``results.json``) and draws the paper's figure.

Every number comes from the run itself: the certificates are solved and verified here,
the trajectories simulated through the Gymnasium environment.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gym_nntrack._atomic import save_figure, write_text
from gym_nntrack.certify import certify
from gym_nntrack.certify.certificate import PAPER_RULE_STATUS, PAPER_RULE_WARNING, Certificate, to_jsonable
from gym_nntrack.model.network import Network

__all__ = ["reproduce", "governor_scenario", "format_table", "figure_title", "union_label", "PAPER_D"]

#: the paper's first-layer box half-width (section 4)
PAPER_D = 0.345


def _row(name: str, sectors: str, cert: Certificate, wall: float) -> dict[str, Any]:
    """One table row (and ``results.json`` entry) of a certificate, as measured."""
    lo, hi = cert.reference_range
    # certified states: the Thm 2 ellipsoid, the union of the Thm 3 ellipses over the references
    volume = cert.state_volume() if cert.lmis_hold and cert.theorem != "global" else None
    d = None if cert.d is None else np.atleast_1d(cert.d).tolist()
    return {
        "theorem": name,
        "sectors": sectors,
        "objective": cert.objective,
        "status": cert.status,
        "certified": bool(cert.certified),
        "lmis_hold": bool(cert.lmis_hold),
        "reason": cert.reason,
        "d": d,
        "trace_P": float(np.trace(cert.P)) if cert.P is not None else None,
        "volume": volume,
        "reference_range": [lo.tolist(), hi.tolist()],
        "solve_time_s": float(cert.solver.get("solve_time_s", float("nan"))),
        "wall_time_s": wall,
    }


def governor_scenario(
    cert: Certificate,
    network: Network,
    request: float = -1.0,
    steps: int = 750,
    seed: int = 0,
    governed: bool = True,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """The paper's governor scenario through ``gym_nntrack/PendulumTracking-v0``.

    The initial state is drawn (seeded) inside the Thm 3 set at a random admissible
    reference; the requested reference is ``request``. With ``governed=True`` the env is
    wrapped in :class:`gym_nntrack.governor.ReferenceGovernorWrapper`.

    Returns
    -------
    dict
        ``xts`` (trajectory), ``y``, ``requested``, ``applied``, ``u``, ``levels`` (the
        certificate's level of (xt_k, applied r_k)), ``final_reference``, ``final_offset``
        (|y - applied r| at the end), ``max_level``, ``diverged`` (the state left the env's
        bound or is not finite), ``converged`` (not diverged and final offset <= 1e-3),
        ``terminated``, ``interventions``.
    """
    import gymnasium as gym

    from gym_nntrack.governor import ReferenceGovernorWrapper

    rng = np.random.default_rng(seed)
    lo, hi = cert.reference_range
    r0 = np.array([rng.uniform(0.5 * lo[0], 0.5 * hi[0])])
    rho = 1.0 - float((r0 - cert.r_nom) @ cert.Q @ (r0 - cert.r_nom))
    direction = rng.standard_normal(cert.P.shape[0])
    direction /= np.sqrt(direction @ cert.P @ direction)
    xt0 = cert.xt_star(r0) + np.sqrt(0.9 * rho) * direction
    n_x = cert.plant.n_x
    env = gym.make("gym_nntrack/PendulumTracking-v0", max_episode_steps=steps)
    if governed:
        env = ReferenceGovernorWrapper(env, cert, network=network)  # hash check
    obs, info = env.reset(
        seed=seed, options={"x0": xt0[:n_x], "xi0": xt0[n_x:], "reference": np.array([request])}
    )
    base = env.unwrapped
    xts, ys, req, app, us, levels = [base.xt], [], [], [], [], []
    terminated = truncated = False
    interventions = 0
    for _ in range(steps):
        r_app = np.array(base.reference_applied)
        levels.append(float(cert.level(base.xt, r_app)))
        action = network.forward(np.asarray(obs, dtype=np.float64)).astype(np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        xts.append(base.xt)
        ys.append(float(np.ravel(info["y"])[0]))
        req.append(float(np.ravel(info["reference_requested"])[0]))
        app.append(float(r_app[0]))
        us.append(float(np.ravel(info["u"])[0]))
        if governed and info.get("governor", {}).get("intervened"):
            interventions += 1
        if progress is not None:
            progress(1)
        if terminated or truncated:
            break
    env.close()
    xts_arr = np.array(xts)
    final_ref = float(np.ravel(base.reference_applied)[0])
    y_end = float(np.ravel(cert.plant.C @ xts_arr[-1, :n_x])[0])
    finite = bool(np.all(np.isfinite(xts_arr)))
    offset = abs(y_end - final_ref) if finite else float("inf")
    diverged = bool(terminated or not finite)  # the env terminates when |x| leaves its bound
    converged = bool(not diverged and offset <= 1e-3)
    return {
        "xts": xts_arr,
        "y": np.array(ys),
        "requested": np.array(req),
        "applied": np.array(app),
        "u": np.array(us),
        "levels": np.array(levels),
        "initial_state": xt0.tolist(),
        "final_reference": final_ref,
        "final_offset": offset,
        "max_level": float(np.max(levels)) if levels else float("nan"),
        "diverged": diverged,
        "converged": converged,
        "terminated": bool(terminated),
        "steps": len(ys),
        "interventions": interventions,
    }


def format_table(rows: list[dict[str, Any]]) -> str:
    """The results table as fixed-width text.

    A row with the paper's (unsound) Thm 3 rule shows its status ``certified_paper_rule`` and
    the values the rule claims, marked ``*``, with :data:`PAPER_RULE_WARNING` below the table.
    """
    head = f"{'theorem':<24}{'sectors':<8}{'objective':<10}{'d':>10}  {'status':<22}"
    head += f"{'trace P':>10}{'volume':>10}  {'reference range':<20}{'solve [s]':>10}"
    lines = [head, "-" * len(head)]
    for row in rows:
        d = row["d"]
        d_txt = "-" if d is None else (f"{d[0]:.3f}" if len(set(np.round(d, 6))) == 1 else "per-neuron")
        shown = row["certified"] or row.get("lmis_hold", False)
        tr = "-" if row["trace_P"] is None or not shown else f"{row['trace_P']:.4g}"
        vol = "-" if row["volume"] is None else f"{row['volume']:.3g}"
        lo, hi = row["reference_range"]
        paper = row["status"] == PAPER_RULE_STATUS
        if not shown:
            rr = "-"
        elif np.isinf(lo[0]):
            rr = "all r"
        else:
            rr = f"[{lo[0]:+.3f}, {hi[0]:+.3f}]"
        lines.append(
            f"{row['theorem']:<24}{row['sectors'] + ('*' if paper else ''):<8}"
            f"{row['objective']:<10}{d_txt:>10}"
            f"  {row['status']:<22}"
            f"{tr:>10}{vol:>10}"
            f"  {rr:<20}{row['solve_time_s']:>10.4f}"
        )
    if any(row["status"] == PAPER_RULE_STATUS for row in rows):
        lines.append(f"* {PAPER_RULE_WARNING}")
    return "\n".join(lines)


def reproduce(
    out_dir: str | Path,
    network: Network | None = None,
    steps: int = 750,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the paper's example and write ``results.json`` and ``figure.png`` to ``out_dir``.

    Parameters
    ----------
    out_dir : path
    network : Network, optional
        Default: the shipped default network (:func:`gym_nntrack.model.network.default_network`).
    steps : int
        Length of the governor scenario (Ts = 0.02 s per step).
    seed : int
        Seed of the scenario's initial state.
    progress : bool
        Show a progress bar.
    """
    from tqdm.auto import tqdm

    from gym_nntrack.model.network import default_network

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    net = default_network() if network is None else network
    jobs: list[tuple[str, str, dict[str, Any]]] = [
        ("Thm 1 (global)", "global", {"theorem": "global"}),
        ("Thm 2 (r = 0)", "sound", {"theorem": "local", "d": PAPER_D, "reference": 0.0}),
        ("Thm 2 (r = 0, opt. d)", "sound", {"theorem": "local", "optimize_d": True, "reference": 0.0}),
        ("Thm 3 (r_nom = 0)", "paper", {"theorem": "reference-set", "d": PAPER_D, "sectors": "paper"}),
        ("Thm 3 (r_nom = 0)", "sound", {"theorem": "reference-set", "d": PAPER_D, "sectors": "sound"}),
        (
            "Thm 3 (range objective)",
            "sound",
            {"theorem": "reference-set", "d": PAPER_D, "sectors": "sound", "objective": "range"},
        ),
        ("Thm 3 (opt. d, union)", "sound", {"theorem": "reference-set", "optimize_d": "union"}),
    ]
    # one unit per task (7 certificates, 2 scenarios): tasks take from milliseconds to seconds,
    # so the bar counts them and shows no ETA (a rate over such units would be meaningless)
    bar = tqdm(
        total=len(jobs) + 2,
        desc="reproduce",
        disable=not progress,
        unit="task",
        bar_format="{desc}: {n_fmt}/{total_fmt} tasks |{bar}| {elapsed}{postfix}",
    )
    rows, certs = [], {}
    for name, sectors, kwargs in jobs:
        bar.set_postfix_str(f"{name} {sectors}")
        t0 = time.perf_counter()
        cert = certify(net, **kwargs)
        rows.append(_row(name, sectors, cert, time.perf_counter() - t0))
        certs[(name, sectors)] = cert
        bar.update(1)
    thm2 = certs[("Thm 2 (r = 0)", "sound")]
    thm3 = certs[("Thm 3 (r_nom = 0)", "sound")]
    results: dict[str, Any] = {
        "network_sha256": net.sha256(),
        "table": rows,
        "theorem1": rows[0],
        "theorem2": rows[1],
        "theorem2_optimized_d": rows[2],
        "theorem3_paper_sectors": rows[3],
        "theorem3": rows[4],
        "theorem3_range_objective": rows[5],
        "theorem3_union_optimized_d": rows[6],
    }
    if not thm3.certified:
        bar.set_postfix_str("governor scenarios skipped")
        bar.update(2)
        bar.close()
        results["governor"] = {"skipped": f"Thm 3 not certified: {thm3.reason}"}
        results["no_governor"] = {"skipped": "no Thm 3 certificate"}
        _write(out, results)
        return results
    bar.set_postfix_str("governor on")
    gov = governor_scenario(thm3, net, steps=steps, seed=seed, governed=True)
    bar.update(1)
    bar.set_postfix_str("governor off")
    free = governor_scenario(thm3, net, steps=steps, seed=seed, governed=False)
    bar.update(1)
    bar.set_postfix_str("done")
    bar.close()
    scalars = ("final_reference", "final_offset", "max_level", "diverged", "converged", "terminated", "steps")
    results["governor"] = {k: gov[k] for k in (*scalars, "interventions", "initial_state")}
    results["no_governor"] = {k: free[k] for k in scalars}
    results["figure"] = str(out / "figure.png")
    _figure(out / "figure.png", thm2, thm3, gov, free)
    _write(out, results)
    return results


def _write(out: Path, results: dict[str, Any]) -> None:
    """Strict JSON (non-finite numbers as strings, like certificate files)."""
    write_text(out / "results.json", json.dumps(to_jsonable(results), indent=2, allow_nan=False))


def figure_title(network: Network, thm3: Certificate, request: float) -> str:
    """The figure's title: which network, which certificate, the request, governor on and off."""
    acts = "/".join(sorted({a.spec for a in network.activations[:-1]} or {"-"}))
    sizes = "x".join(str(n) for n in network.layer_sizes[:-1])
    d = np.atleast_1d(thm3.d)
    d_txt = f"d = {d[0]:.3g}" if np.allclose(d, d[0]) else "per-neuron d"
    r_nom = float(np.ravel(thm3.r_nom)[0])
    return (
        f"network {network.sha256()[:12]} ({sizes} {acts}); Thm 3, {thm3.sectors} sectors, {d_txt}, "
        f"r_nom = {r_nom:g}; request r = {request:g}: governor on (green), off (grey)"
    )


def union_label(thm3: Certificate) -> str:
    """Legend entry of the Thm 3 ellipses, with the certificate's own reference range."""
    lo, hi = thm3.reference_range
    return rf"Thm 3: $\mathcal{{E}}_{{P,Q}}$ at r in [{lo[0]:+.3f}, {hi[0]:+.3f}]"


def _figure(path: Path, thm2: Certificate, thm3: Certificate, gov: dict, free: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    request = float(gov["requested"][0]) if len(gov["requested"]) else float("nan")
    fig = plt.figure(figsize=(15, 5.2))
    grid = fig.add_gridspec(2, 3)
    axes = [fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[:, 1])]
    for ax, dims in zip(axes, ((0, 1), (0, 2)), strict=True):
        _state_panel(ax, dims, thm2, thm3, gov, free)
    axes[0].legend(loc="best", fontsize=7)
    ax_y = fig.add_subplot(grid[0, 2])
    ax_u = fig.add_subplot(grid[1, 2], sharex=ax_y)
    _time_panels(ax_y, ax_u, thm3.plant.Ts, gov, free)
    fig.suptitle(figure_title(thm3.network, thm3, request), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=130)
    plt.close(fig)


def _state_panel(
    ax: Any, dims: tuple[int, int], thm2: Certificate, thm3: Certificate, gov: dict, free: dict
) -> None:
    """Certified sets, steady states and both trajectories projected onto ``dims``."""
    from gym_nntrack.paper import plotting

    plotting.plot_ellipse_union(thm3, dims=dims, ax=ax, label=union_label(thm3))
    if thm2.certified:
        r2 = float(np.ravel(thm2.reference)[0])
        plotting.plot_certified_ellipse(
            thm2, dims=dims, ax=ax, color="tab:blue", lw=1.8, label=rf"Thm 2: $\mathcal{{E}}_P$ at r = {r2:g}"
        )
    plotting.plot_manifold(thm3, dims=dims, ax=ax)
    plotting.plot_trajectory(gov["xts"], dims=dims, ax=ax, color="tab:green", label="governor on")
    plotting.plot_trajectory(free["xts"], dims=dims, ax=ax, color="tab:gray", ls=":", label="governor off")
    ax.set_xlabel(plotting.STATE_LABELS[dims[0]])
    ax.set_ylabel(plotting.STATE_LABELS[dims[1]])
    ax.set_title("projection onto " + ", ".join(plotting.STATE_LABELS[i].split(" ")[0] for i in dims))
    # frame the certified sets and the governed run; the ungoverned one leaves the frame
    box = np.vstack(
        [
            gov["xts"][:, list(dims)],
            *(
                thm3.ellipse_slice(r, dims, kind="projection")
                for r in np.linspace(*thm3.reference_range, 13)[:, 0]
            ),
        ]
    )
    lo, hi = box.min(axis=0), box.max(axis=0)
    pad = 0.15 * (hi - lo)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])


def _time_panels(ax_y: Any, ax_u: Any, Ts: float, gov: dict, free: dict) -> None:
    """Output and references (top), the total plant input (bottom), governor on and off."""
    from gym_nntrack.paper import plotting

    t = np.arange(len(gov["y"])) * Ts
    tf = np.arange(len(free["y"])) * Ts
    ax_y.plot(t, gov["y"], color="tab:green", label="y, governor on")
    ax_y.plot(t, gov["applied"], color="tab:red", lw=1, label=r"applied $\hat r$")
    ax_y.plot(t, gov["requested"], "k--", lw=1, label="requested r")
    ax_y.plot(tf, free["y"], color="tab:gray", ls=":", label="y, governor off")
    ax_y.set_ylim(min(-1.2, float(np.min(gov["y"])) - 0.1), 0.3)
    ax_y.set_ylabel(plotting.OUTPUT_LABEL)
    ax_y.set_title("output and references")
    ax_y.legend(loc="best", fontsize=7)
    ax_u.plot(t, gov["u"], color="tab:green", label="governor on")
    ax_u.plot(tf, free["u"], color="tab:gray", ls=":", label="governor off")
    ax_u.set_xlabel("time [s]")
    ax_u.set_ylabel(plotting.INPUT_LABEL, fontsize=8)
    ax_u.legend(loc="best", fontsize=7)
