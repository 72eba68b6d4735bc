"""The sweep's results: the table of every trial (best marked), a CSV and the Pareto figure.

The trade-off a user picks from is tracking return (``mean_return`` of the evaluation
without the governor) against the certified reference range of Thm 3 (``thm3_range``, the
width of ``[r_lo, r_hi]``; 0 when not certified). A trial is Pareto-optimal when no other
trial has a return and a range at least as large, one of them larger. Files are written
atomically (:mod:`agents.sweep.files`) into the experiment directory:
``results.txt`` (the table), ``results.csv`` and ``pareto.png``.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from agents.sweep import files

if TYPE_CHECKING:
    from agents.sweep.runner import SweepResult, TrialRecord

__all__ = ["table", "select_best", "pareto_front", "write", "save_figure", "COLUMNS"]

#: (header, metric key, format) of the table after the sampled parameters
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("return", "mean_return", "{:.2f}"),
    ("conv %", "converged", "pct"),
    ("gov return", "gov_mean_return", "{:.2f}"),
    ("gov conv %", "gov_converged", "pct"),
    ("Thm 2", "thm2_status", "{}"),
    ("Thm 2 vol", "thm2_volume", "{:.3g}"),
    ("Thm 3", "thm3_status", "{}"),
    ("Thm 3 range", "thm3_range", "{:.3f}"),
    ("Thm 3 vol", "thm3_volume", "{:.3g}"),
    ("wall s", "wall_s", "{:.1f}"),
)


def _num(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def _fmt(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if fmt == "pct":
        return f"{100 * float(v):.0f}"
    try:
        return fmt.format(v)
    except (TypeError, ValueError):
        return str(v)


def select_best(
    trials: Sequence[TrialRecord], metric: str, mode: str, require_certified: bool
) -> TrialRecord | None:
    """The trial with the best ``metric`` (``mode`` ``max``/``min``) among the finished ones.

    With ``require_certified`` only trials whose requested certificates all hold compete.
    NaN values never win. None when no trial qualifies.
    """
    pool = [t for t in trials if t.status == "ok" and not math.isnan(_num(t.metrics.get(metric)))]
    if require_certified:
        pool = [t for t in pool if t.metrics.get("certified") is True]
    if not pool:
        return None
    sign = 1.0 if mode == "max" else -1.0
    return max(pool, key=lambda t: sign * _num(t.metrics[metric]))


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points not dominated when maximising both coordinates (NaN excluded)."""
    ok = [i for i, (a, b) in enumerate(points) if not (math.isnan(a) or math.isnan(b))]
    front = []
    for i in ok:
        a, b = points[i]
        dominated = any(
            points[j][0] >= a and points[j][1] >= b and (points[j][0] > a or points[j][1] > b) for j in ok
        )
        if not dominated:
            front.append(i)
    return front


def _param(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "x".join(str(x) for x in v)
    return str(v)


def _rows(result: SweepResult) -> tuple[list[str], list[list[str]]]:
    keys = list(result.config.space)
    header = ["", "trial", *keys, "status", *(h for h, _, _ in COLUMNS)]
    rows = []
    for t in result.trials:
        mark = "*" if result.best is not None and t.trial_id == result.best.trial_id else ""
        cells = [mark, t.trial_id, *(_param(t.params.get(k)) for k in keys), t.status]
        cells += [_fmt(t.metrics.get(key), fmt) for _, key, fmt in COLUMNS]
        rows.append(cells)
    return header, rows


def table(result: SweepResult) -> str:
    """Aligned text table of every trial; ``*`` marks the best; failed trials' errors follow."""
    header, rows = _rows(result)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]
    lines.insert(1, "-" * len(lines[0]))
    sel = result.config.select
    if result.best is None:
        lines.append(f"best: none ({sel.metric}, {sel.mode}, require_certified={sel.require_certified})")
    else:
        value = _fmt(result.best.metrics.get(sel.metric), "{:.4g}")
        lines.append(f"best (*): {result.best.trial_id}, {sel.metric} = {value} ({sel.mode}); "
                     f"artifacts {result.best.artifacts}")  # fmt: skip
    for t in result.failed:
        lines.append(f"failed: {t.trial_id}: {t.error}")
    n = {s: sum(t.status == s for t in result.trials) for s in ("ok", "failed", "not_run")}
    summary = f"{len(result.trials)} trials: {n['ok']} ok, {n['failed']} failed, {n['not_run']} not run"
    if result.never_started:
        summary += f"; {result.never_started} more configurations never started (time budget)"
    lines.append(summary)
    return "\n".join(lines) + "\n"


def _csv(result: SweepResult) -> str:
    keys = list(result.config.space)
    metric_keys = sorted({k for t in result.trials for k in t.metrics})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["best", "trial_id", "status", "error", "artifacts", *keys, *metric_keys])
    for t in result.trials:
        best = result.best is not None and t.trial_id == result.best.trial_id
        params = [_param(t.params.get(k)) for k in keys]
        values = [t.metrics.get(k, "") for k in metric_keys]
        w.writerow([int(best), t.trial_id, t.status, t.error, t.artifacts, *params, *values])
    return buf.getvalue()


def save_figure(result: SweepResult, path: str, title: str | None = None) -> None:
    """Pareto figure: ``mean_return`` against the certified Thm 3 range, front and best marked."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    done = [t for t in result.trials if t.status == "ok"]
    pts = [(_num(t.metrics.get("thm3_range")), _num(t.metrics.get("mean_return"))) for t in done]
    front = set(pareto_front(pts))
    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    cert = [i for i, t in enumerate(done) if t.metrics.get("thm3_status") == "certified"]
    other = [i for i in range(len(done)) if i not in cert]
    for idx, style, label in ((cert, "o", "Thm 3 certified"), (other, "x", "Thm 3 not certified")):
        if idx:
            ax.scatter(
                [pts[i][0] for i in idx], [pts[i][1] for i in idx], marker=style, label=label, alpha=0.7
            )
    fr = sorted((pts[i] for i in front), key=lambda p: p[0])
    if fr:
        ax.plot([p[0] for p in fr], [p[1] for p in fr], "k--", lw=1, label="Pareto front")
    if result.best is not None and result.best in done:
        b = pts[done.index(result.best)]
        ax.scatter([b[0]], [b[1]], s=200, facecolors="none", edgecolors="r", lw=2, label="best")
    ax.set_xlabel("certified reference range of Thm 3 (width)")
    ax.set_ylabel("mean evaluation return (no governor)")
    n_failed = len(result.failed)
    ax.set_title(
        title or f"{result.config.name}: {len(done)} trials" + (f", {n_failed} failed" if n_failed else "")
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    files.save_figure(fig, path, dpi=120)


def write(result: SweepResult, figure: bool = True) -> SweepResult:
    """Select the best trial and write ``results.txt``, ``results.csv`` (and ``pareto.png``)."""
    sel = result.config.select
    result.best = select_best(result.trials, sel.metric, sel.mode, sel.require_certified)
    base = result.experiment_path
    if "://" in base:  # remote storage: the tables stay in memory, the caller prints them
        return result
    result.table_path = os.path.join(base, "results.txt")
    result.csv_path = os.path.join(base, "results.csv")
    files.write_text(result.table_path, table(result))
    files.write_text(result.csv_path, _csv(result))
    if figure:
        result.figure_path = os.path.join(base, "pareto.png")
        save_figure(result, result.figure_path)
    return result
