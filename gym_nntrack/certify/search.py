"""The searches of :func:`gym_nntrack.certify`: over ``d`` and over the Thm 3 reference ball.

Region-of-attraction optimisation (the paper's future work, docs/design.md section 5): with
``optimize_d`` a search over ``d`` -- a common scale first, then per first-layer neuron --
re-solves the same compiled problem and keeps the ``d`` with the largest certified set,
measured by a score (:data:`D_SCORES`): ``"volume"`` of ``E_P`` (Thm 2, ``-log det P / 2``;
the default for Thm 2), ``"range"``, the reference range (Thm 3, ``sum log`` of the
half-widths; the default for Thm 3), or ``"union"``, the volume of the union of the Thm 3
ellipses over the certified references (:meth:`Certificate.state_volume`; scalar references;
a seeded Monte Carlo estimate whose ~1.5 % noise varies with ``d``, so a reported union gain
below about 1.05 is within it). The gain over the starting ``d`` is recorded in
``certificate.solver["d_search"]``.

With ``sectors="sound-tight"`` (Thm 3), :func:`rho_search` searches the radius ``rho`` of the
reference ball whose chords give the widest certified range (docs/design.md section 3.6).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from gym_nntrack.certify.certificate import Certificate

__all__ = ["D_SCORES", "d_score", "set_score", "optimize_d_search", "rho_search"]

#: scores of the d search per theorem (the first is the default of ``optimize_d=True``)
D_SCORES = {"local": ("volume",), "reference-set": ("range", "union")}


def d_score(optimize_d: bool | str, theorem: str) -> str | None:
    """The score of the d search asked for by ``optimize_d`` (None: no search)."""
    if isinstance(optimize_d, (bool, np.bool_)):
        if not optimize_d or theorem == "global":
            return None
        return D_SCORES[theorem][0]
    if not isinstance(optimize_d, str):
        raise TypeError(f"optimize_d must be a bool or a score name, got {type(optimize_d).__name__}")
    allowed = D_SCORES.get(theorem, ())
    if optimize_d not in allowed:
        known = sorted({x for v in D_SCORES.values() for x in v})
        if optimize_d not in known:
            raise ValueError(f"unknown d score {optimize_d!r}; use one of {', '.join(known)}")
        raise ValueError(
            f"d score {optimize_d!r} does not apply to theorem {theorem!r}"
            + (f" (use {', '.join(allowed)})" if allowed else " (Thm 1 has no d)")
        )
    return optimize_d


def set_score(cert: Certificate, score: str) -> float:
    """Log size of the certified set: ``"volume"`` of E_P (Thm 2), ``"range"`` (log of the
    reference half-widths, Thm 3) or ``"union"`` (log volume of the union of the Thm 3 ellipses)."""
    if not cert.certified or cert.P is None:
        return -np.inf
    if score == "range":
        lo, hi = cert.reference_range
        return float(np.sum(np.log(0.5 * (hi - lo))))
    if score == "union":
        vol = cert.state_volume()
        return float(np.log(vol)) if vol > 0 else -np.inf
    sign, logdet = np.linalg.slogdet(cert.P)
    return -0.5 * float(logdet) if sign > 0 else -np.inf


def optimize_d_search(
    attempt: Callable[[np.ndarray], Certificate], d0: np.ndarray, score: str
) -> tuple[np.ndarray, dict[str, Any]]:
    """Search ``d``: common scale on a log grid, golden refinement, then per-neuron steps.

    Returns the best ``d`` and a report with the score (:data:`D_SCORES`) at ``d0`` and at the
    best ``d``, the gain factor (ratio of volumes, of reference ranges or of union volumes)
    and the number of solves. Every candidate is a full solve + verification of the one
    compiled problem.
    """
    t0 = time.perf_counter()
    evals: dict[bytes, float] = {}

    def f(dd: np.ndarray) -> float:
        key = np.round(dd, 12).tobytes()
        if key not in evals:
            try:
                evals[key] = set_score(attempt(dd), score)
            except ValueError:
                evals[key] = -np.inf
        return evals[key]

    s0 = f(d0)
    scales = np.geomspace(0.05, 4.0, 15)
    vals = [f(d0 * s) for s in scales]
    best_i = int(np.argmax(vals))
    best_d, best = d0.copy(), s0
    if np.isfinite(vals[best_i]) and vals[best_i] > best:
        best_d, best = d0 * scales[best_i], vals[best_i]
    if np.isfinite(vals[best_i]):
        lo = np.log(scales[max(best_i - 1, 0)])
        hi = np.log(scales[min(best_i + 1, len(scales) - 1)])
        g = (np.sqrt(5) - 1) / 2
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        fa, fb = f(d0 * np.exp(a)), f(d0 * np.exp(b))
        for _ in range(8):
            if fa >= fb:
                hi, b, fb = b, a, fa
                a = hi - g * (hi - lo)
                fa = f(d0 * np.exp(a))
            else:
                lo, a, fa = a, b, fb
                b = lo + g * (hi - lo)
                fb = f(d0 * np.exp(b))
        for cand, val in ((d0 * np.exp(a), fa), (d0 * np.exp(b), fb)):
            if val > best:
                best_d, best = cand, val
        # per-neuron coordinate steps
        for step in (1.3, 1.1):
            improved = True
            sweeps = 0
            while improved and sweeps < 2:
                improved, sweeps = False, sweeps + 1
                for j in range(best_d.size):
                    for fac in (step, 1.0 / step):
                        cand = best_d.copy()
                        cand[j] *= fac
                        val = f(cand)
                        if val > best + 1e-9:
                            best_d, best, improved = cand, val, True
    report = {
        "score": score,
        "d_start": d0.tolist(),
        "score_start": s0 if np.isfinite(s0) else None,
        "d_best": best_d.tolist(),
        "score_best": best if np.isfinite(best) else None,
        "gain": float(np.exp(best - s0)) if np.isfinite(best) and np.isfinite(s0) else None,
        "n_solves": len(evals),
        "time_s": time.perf_counter() - t0,
    }
    return best_d, report


def rho_search(
    solve_box: Callable[[], Certificate], solve_ball: Callable[[float], Certificate]
) -> Certificate:
    """Sound-tight Thm 3: the largest reference ball ``rho`` whose tighter sectors certify.

    ``solve_box()`` certifies with the box rule (``"sound"``), ``solve_ball(rho)`` with the
    chords of the reference ball of radius ``rho`` (a ``ValueError`` when the ball misses the
    boxes). Starts from the box-rule certificate's radius (feasible for the tighter sectors too),
    grows ``rho`` by 1.3x while certified, then bisects 5 times; returns the certificate with
    the widest certified reference range. The search is recorded in ``solver["rho_search"]``.
    """
    t0 = time.perf_counter()
    start = solve_box()
    trials: list[tuple[float, Certificate]] = []

    def attempt(rho: float) -> Certificate:
        try:
            cert = solve_ball(rho)
        except ValueError as exc:  # the ball misses the boxes
            cert = dataclasses.replace(start, status="not_certified", reason=str(exc), fingerprint="")
        trials.append((rho, cert))
        return cert

    def width(c: Certificate) -> float:
        return float(np.min(c.reference_range[1] - c.reference_range[0])) if c.certified else -np.inf

    if start.certified:
        assert start.Q is not None
        rho = 1.0 / np.sqrt(np.linalg.eigvalsh(start.Q).min())
    else:
        rho = 1e-3

    def binding(c: Certificate, r: float) -> bool:
        # the ball constraint is active: a larger ball may certify a wider range
        return c.certified and width(c) / 2 >= r * (1 - 1e-3)

    good, bad = None, None
    cert = attempt(rho)
    if not binding(cert, rho):
        rho *= 1.05
        cert = attempt(rho)
    while binding(cert, rho) and len(trials) < 20:
        good = rho
        rho *= 1.3
        cert = attempt(rho)
    if binding(cert, rho):
        good = rho
    else:
        bad = rho
    if good is not None and bad is not None:
        for _ in range(5):
            mid = np.sqrt(good * bad)
            if binding(attempt(mid), mid):
                good = mid
            else:
                bad = mid
    best = max(trials, key=lambda t: width(t[1]))[1]
    note = ""
    if start.certified and width(start) >= width(best):
        best = dataclasses.replace(
            start,
            reason=start.reason + "; the sound-tight search found no wider range, so this is the box-rule "
            "(sound) certificate",
            fingerprint="",
        )
        note = "box rule kept"
    best.solver["rho_search"] = {
        "rho_best": best.rho,
        "n_solves": len(trials) + 1,
        "box_rule_status": start.status,
        "box_rule_range": None if not start.certified else [a.tolist() for a in start.reference_range],
        "note": note,
        "time_s": time.perf_counter() - t0,
    }
    return best
