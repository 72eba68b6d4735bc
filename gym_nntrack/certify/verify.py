"""The independent check: "a solver status is not a certificate" (docs/design.md section 3.8).

:func:`check` is what :meth:`gym_nntrack.Certificate.verify` runs, for any status: it rebuilds
the loop, the LMI structure (:func:`~gym_nntrack.certify.lmi.lmi_structure`) and the sectors
(:func:`recompute_sectors`) from the stored plant, network, ``d`` and reference(s), and checks
``P > 0``, ``Lambda >= 0``, the main LMI (largest eigenvalue plus
:func:`~gym_nntrack.certify.lmi.main_lmi_error_bound` below zero) and, for Thm 2/3, ``Q`` and
every region block (:func:`~gym_nntrack.certify.lmi.region_slack` with its error bound), in
numpy, without any solver.

An ``"infeasible"`` verdict is a claim too: :func:`farkas_evidence` asks the primal-dual method
for a dual ray (:func:`gym_nntrack.certify.backends.lowrank.farkas_dual_blocks`) and keeps it
only when :func:`~gym_nntrack.certify.lmi.farkas_check` accepts it with floating-point error
bounds; :func:`check_infeasibility` re-checks a stored one
(:meth:`gym_nntrack.Certificate.verify_infeasibility`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from gym_nntrack.certify.backends.lowrank import farkas_dual_blocks
from gym_nntrack.certify.certificate import _EQ_TOL, Certificate, CertificateError, _dec
from gym_nntrack.certify.lmi import (
    LMIStructure,
    farkas_check,
    lmi_structure,
    main_lmi,
    main_lmi_error_bound,
    region_error_bound,
    region_slack,
)
from gym_nntrack.certify.sectors import Sectors, certificate_sectors
from gym_nntrack.certify.theorems import Theorem, reference_row
from gym_nntrack.model.loop import FloatArray, TrackingLoop

__all__ = [
    "check",
    "recompute_sectors",
    "smallest_eigenvalue",
    "sectors_to_check",
    "check_infeasibility",
    "farkas_evidence",
]


def recompute_sectors(cert: Certificate, loop: TrackingLoop | None = None) -> Sectors:
    """Sectors and boxes from the stored network, plant, ``d`` and reference(s); ``loop``: the
    loop already rebuilt from the same stored plant and gain (:func:`check`'s), else rebuilt here."""
    net = cert.network
    if loop is None:
        loop = TrackingLoop(cert.plant, cert.k_xi, integrator=cert.integrator)
    if cert.theorem == "global":
        return certificate_sectors(net, "global", "global", None, None)
    if cert.d is None:
        raise CertificateError("a local certificate needs d")
    if cert.theorem == "local":
        assert cert.reference is not None
        if cert.integrator:
            v = loop.steady_state(cert.reference, net).v
        else:
            if cert.x_star is None:
                raise CertificateError("a regulation certificate needs its equilibrium x_star")
            res = (cert.plant.A - np.eye(cert.plant.n_x)) @ cert.x_star + cert.plant.B @ net.controller(
                cert.x_star, cert.reference
            )
            if np.max(np.abs(res)) > 1e-9 * (1.0 + np.max(np.abs(cert.x_star))):
                worst = float(np.max(np.abs(res)))
                raise CertificateError(
                    f"x_star is not an equilibrium of the regulation loop (residual {worst:.3g})"
                )
            vs, _ = net.forward_layers(net.input(cert.x_star, cert.reference))
            v = np.concatenate(vs)
        return certificate_sectors(net, cert.theorem, "sound", v, cert.d)
    assert cert.r_nom is not None
    ss = loop.steady_state(cert.r_nom, net)
    G_r = None
    if cert.sectors == "sound-tight":
        if cert.rho is None or not cert.rho > 0:
            raise CertificateError("a sound-tight certificate needs its reference radius rho")
        G_r = reference_row(net, loop)
    return certificate_sectors(net, cert.theorem, cert.sectors, ss.v, cert.d, G_r, cert.rho or 0.0)


def sectors_to_check(cert: Certificate, sec: Sectors) -> Sectors:
    """The sectors the main LMI is checked with (recomputed ones, ``beta`` widened to the stored).

    Boxes and ``alpha`` must match the recomputed ones. The stored ``beta`` may be larger
    than the recomputed tight one (a certificate issued before issue 12, when ``beta`` was
    ``sup phi'`` over the box), never smaller beyond rounding: the quadratic constraint of a
    sector ``[a, b]`` holds for every ``b' >= b``, so checking the main LMI with
    ``max(stored, recomputed)`` is sound whichever rule issued the certificate.
    """
    for name in ("alpha", "beta", "v_lo", "v_hi"):
        stored, fresh = getattr(cert, name), getattr(sec, name)
        if stored is None or stored.shape != fresh.shape:
            raise CertificateError(f"stored {name} do not fit the network ({cert.sectors} rule)")
        if name == "beta":
            ok = bool(np.all(stored >= fresh - (_EQ_TOL * np.abs(fresh) + 1e-12)))
        else:
            ok = bool(np.allclose(stored, fresh, rtol=_EQ_TOL, atol=1e-12))
        if not ok:
            raise CertificateError(
                f"stored {name} do not match the sectors recomputed from the network, plant, d and "
                f"reference ({cert.sectors} rule)"
            )
    assert cert.beta is not None
    return dataclasses.replace(sec, beta=np.maximum(cert.beta, sec.beta))


def check(cert: Certificate) -> dict[str, float]:
    """The solver-independent checks (any status); raises :class:`CertificateError`.

    In order: the stored matrices (:meth:`_check_matrices`), the recomputed sectors, ``P > 0``
    and ``Lambda >= 0``, the main LMI with its error bound (:meth:`_check_main_lmi`), then
    for Thm 2/3 ``Q`` and the region blocks (:meth:`_check_regions`); docs/design.md 3.8.
    """
    s, loop = _check_matrices(cert)
    try:
        sec = recompute_sectors(cert, loop)
    except ValueError as exc:
        raise CertificateError(f"cannot recompute the sectors: {exc}") from exc
    sec = sectors_to_check(cert, sec)
    if np.any(sec.alpha > sec.beta):
        raise CertificateError("recomputed sectors have alpha > beta")
    margins = _check_main_lmi(cert, s, sec)
    if s.H is not None:
        margins.update(_check_regions(cert, s))
    return margins


def _check_matrices(cert: Certificate) -> tuple[LMIStructure, TrackingLoop]:
    """Matrices present, unmodified (fingerprint), of the loop's sizes, finite, ``P`` symmetric;
    returns the rebuilt LMI structure and loop."""
    if cert.P is None or cert.lam is None:
        raise CertificateError(f"the certificate holds no matrices (status {cert.status})")
    if cert.fingerprint != cert._compute_fingerprint():
        raise CertificateError("the certificate was modified after it was issued (fingerprint mismatch)")
    try:
        loop = TrackingLoop(cert.plant, cert.k_xi, integrator=cert.integrator)
        s = lmi_structure(cert.network, loop, cert.theorem)
    except ValueError as exc:
        raise CertificateError(f"cannot rebuild the LMI: {exc}") from exc
    P, lam = cert.P, cert.lam
    if P.shape != (s.n_xt, s.n_xt) or lam.shape != (s.n,):
        raise CertificateError(
            f"P {P.shape} / lambda {lam.shape} do not fit the loop and network ({s.n_xt}, {s.n})"
        )
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(lam))):
        raise CertificateError("P or lambda contains NaN or inf")
    if np.max(np.abs(P - P.T)) > 1e-12 * max(1.0, float(np.max(np.abs(P)))):
        raise CertificateError("P is not symmetric")
    return s, loop


def smallest_eigenvalue(M: FloatArray) -> float:
    """The smallest eigenvalue of ``sym(M) = (M + M') / 2``.

    ``eigvalsh`` reads one triangle only, while the LMIs and the level use ``x' M x =
    x' sym(M) x``: a matrix within the symmetry tolerance whose lower triangle is positive
    definite can have an indefinite ``sym(M)`` (docs/design.md section 3.8).
    """
    return float(np.linalg.eigvalsh(0.5 * (M + M.T)).min())


def _check_main_lmi(cert: Certificate, s: LMIStructure, sec: Sectors) -> dict[str, float]:
    """``P > 0``, ``Lambda >= 0`` and the main LMI: largest eigenvalue + error bound ``< 0``."""
    P, lam = cert.P, cert.lam
    assert P is not None and lam is not None
    margins: dict[str, float] = {}
    p_min = smallest_eigenvalue(P)
    margins["P_min_eig"] = p_min
    if not p_min > 1e-12 * max(1.0, float(np.max(np.abs(P)))):
        raise CertificateError(f"P is not positive definite (smallest eigenvalue {p_min:.3g})")
    margins["lambda_min"] = float(lam.min()) if lam.size else 0.0
    if np.any(lam < 0):
        raise CertificateError(f"Lambda has a negative entry ({lam.min():.3g})")
    F = main_lmi(s, P, lam, sec.alpha, sec.beta)
    f_max = float(np.linalg.eigvalsh(F).max())
    err = main_lmi_error_bound(s, P, lam, sec.alpha, sec.beta)
    margins["main_lmi_max_eig"] = f_max
    margins["main_lmi_error_bound"] = err
    if not f_max + err < 0:
        raise CertificateError(
            f"the main LMI is not negative definite (largest eigenvalue {f_max:.3g}, "
            f"float error bound {err:.2g})"
        )
    return margins


def _check_q(cert: Certificate, s: LMIStructure) -> dict[str, float]:
    """Thm 3: ``Q`` symmetric positive definite; sound-tight: the references inside the ball."""
    if cert.Q is None or cert.Q.shape != (s.n_r, s.n_r) or not np.all(np.isfinite(cert.Q)):
        raise CertificateError("Thm 3 certificate without a valid Q")
    q_min = smallest_eigenvalue(cert.Q)
    margins = {"Q_min_eig": q_min}
    if not q_min > 0 or np.max(np.abs(cert.Q - cert.Q.T)) > 1e-12 * np.max(np.abs(cert.Q)):
        raise CertificateError(f"Q is not symmetric positive definite (smallest eigenvalue {q_min:.3g})")
    if cert.sectors == "sound-tight":
        assert cert.rho is not None
        margins["Q_ball_ratio"] = q_min * cert.rho**2
        if not q_min * cert.rho**2 >= 1.0:
            raise CertificateError(
                f"the certified references leave the ball |r - r_nom| <= rho = {cert.rho:.6g} "
                "the sound-tight sectors were computed for"
            )
    return margins


def _check_regions(cert: Certificate, s: LMIStructure) -> dict[str, float]:
    """Thm 2/3: every region block PSD, ``h_j Z^-1 h_j' / d_j^2 (1 + error bound) <= 1``."""
    margins = _check_q(cert, s) if cert.theorem == "reference-set" else {}
    try:
        ratio = region_slack(s, cert.P, cert.Q, cert.d)  # type: ignore[arg-type]
    except np.linalg.LinAlgError as exc:
        raise CertificateError("region matrix is not positive definite") from exc
    r_err = region_error_bound(s, cert.P, cert.Q)  # type: ignore[arg-type]
    margins["region_max_ratio"] = float(ratio.max())
    margins["region_error_bound"] = r_err
    if not np.all(ratio * (1.0 + r_err) <= 1.0):
        j = int(np.argmax(ratio))
        raise CertificateError(
            f"region LMI of first-layer neuron {j} fails: the ellipsoid leaves the box "
            f"(h P^-1 h' / d^2 = {ratio[j]:.12g}, float error bound {r_err:.2g}, > 1)"
        )
    return margins


def check_infeasibility(cert: Certificate) -> dict[str, float]:
    """Re-check the dual (Farkas) certificate of an ``"infeasible"`` certificate.

    Rebuilds the LMI structure and the sectors from the stored network, plant, ``d`` and
    reference (they must match the stored ones exactly: a claim of infeasibility for other
    sectors says nothing about these), then checks the stored dual point
    (``solver["farkas"]``) with :func:`gym_nntrack.certify.lmi.farkas_check` (floating-point error
    bounds). Returns its margins.

    Raises
    ------
    CertificateError
        If the status is not ``"infeasible"``, no dual certificate is stored, or a check fails.
    """
    if cert.status != "infeasible":
        raise CertificateError(f"not an infeasibility claim: status {cert.status}")
    ev = cert.solver.get("farkas")
    if not isinstance(ev, dict) or "X" not in ev:
        raise CertificateError("the infeasibility claim carries no dual certificate (solver's word only)")
    try:
        loop = TrackingLoop(cert.plant, cert.k_xi, integrator=cert.integrator)
        s = lmi_structure(cert.network, loop, cert.theorem)
        sec = recompute_sectors(cert, loop)
    except ValueError as exc:
        raise CertificateError(f"cannot rebuild the LMI: {exc}") from exc
    for name in ("alpha", "beta", "v_lo", "v_hi"):
        stored, fresh = getattr(cert, name), getattr(sec, name)
        if stored is None or stored.shape != fresh.shape or not np.allclose(stored, fresh, rtol=_EQ_TOL):
            raise CertificateError(f"stored {name} do not match the sectors recomputed ({cert.sectors} rule)")
    try:
        scale = float(_dec(ev["scale"]))
        eps, p_min = float(_dec(ev["eps"])), float(_dec(ev["p_min"]))
        if not (scale > 0 and np.isfinite(scale)):
            raise ValueError("bad scale")
        X = np.asarray(_dec(ev["X"]), dtype=np.float64)
        T = None if ev.get("T") is None else np.asarray(_dec(ev["T"]), dtype=np.float64)
        d = None if cert.d is None or s.H is None else cert.d / np.sqrt(scale)
        margins = farkas_check(s, sec.alpha, sec.beta, d, eps, p_min, X, T)
    except (KeyError, TypeError, ValueError) as exc:
        raise CertificateError(f"the dual certificate does not verify: {exc}") from exc
    return margins


def farkas_evidence(
    structure: LMIStructure, sec: Sectors, d: np.ndarray | None, eps: float, ray: Any = None
) -> dict[str, Any] | str:
    """A verified dual (Farkas) certificate that the LMIs have no solution, or why there is none.

    The problem is the one ``certify`` solves first (scaled: ``P_s = c P``, ``c = min d_j^2``,
    so that the region blocks read ``[[d_j^2 / c, h_j], [h_j', P_s]]``): no ``P_s >= p_min I``
    (``p_min = 1`` for Thm 1, ``eps`` otherwise), ``Lambda_s >= 0`` with main LMI
    ``<= -eps I``. :func:`gym_nntrack.certify.backends.lowrank.farkas_dual_blocks` proposes the
    dual point and :func:`gym_nntrack.certify.lmi.farkas_check` checks it with floating-point
    error bounds; only a checked point is returned (as ``{"X", "T", "scale", "eps", "p_min",
    "claim", "margins"}``, stored in ``certificate.solver["farkas"]`` and re-checked by
    :meth:`gym_nntrack.Certificate.verify_infeasibility`). ``ray``: the dual ray of the solve
    that claimed infeasibility, on this same scaled problem (a warm start for the search; the
    check is the same whatever proposed the point).
    """
    p_min = 1.0 if structure.theorem == Theorem.GLOBAL else float(eps)
    c = 1.0 if d is None or structure.H is None else float(np.min(d) ** 2)
    d_s = None if d is None or structure.H is None else np.asarray(d, dtype=np.float64) / np.sqrt(c)
    rows = None if structure.H is None else structure.H[:, : structure.n_xt]
    found = farkas_dual_blocks(structure, sec.alpha, sec.beta, rows, d_s, float(eps), p_min, ray)
    if found is None:
        return "the primal-dual method found no dual ray"
    failure, evidence = "the primal-dual method proposed no dual point", None
    for main, regions, run in found:  # the projected ray, then its polished point if it fails
        X = _psd_part(main)
        T = None if regions is None else np.stack([_psd_part(t) for t in regions])
        try:
            margins = farkas_check(structure, sec.alpha, sec.beta, d_s, float(eps), p_min, X, T)
        except ValueError as exc:
            failure = f"dual check failed: {exc}"
            continue
        evidence = X, T, margins, run
        break
    if evidence is None:
        return failure
    X, T, margins, run = evidence
    claim = f"no P >= {p_min / c:.3g} I, Lambda >= 0 with main LMI <= -{eps / c:.3g} I" + (
        "" if rows is None else " and E_P inside the boxes of d"
    )
    return {
        "X": X,
        "T": T,
        "scale": c,
        "eps": float(eps),
        "p_min": p_min,
        "claim": claim,
        "margins": margins,
        "iterations": run.get("iterations"),
        "warm_start": bool(run.get("warm_start", False)),
    }


def _psd_part(M: np.ndarray) -> np.ndarray:
    """``M`` exactly symmetric and shifted by a few ulps of its norm, so that its smallest
    eigenvalue clears the eigenvalue error bound of the check (the shift is part of the evidence:
    the check uses this matrix, nothing else)."""
    S = 0.5 * (M + M.T)
    lo = float(np.linalg.eigvalsh(S)[0])
    shift = max(0.0, -lo) + 16.0 * S.shape[0] * float(np.finfo(np.float64).eps) * float(np.linalg.norm(S))
    return S + shift * np.eye(S.shape[0])
