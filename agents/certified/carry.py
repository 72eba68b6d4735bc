"""Carried certificates: check a new network against the multipliers of an earlier solve.

After a small training update the ``P`` (``Q``) and ``Lambda`` of the last solved certificate
often still satisfy the LMIs of Thm 2 / Thm 3 for the new weights. :func:`carry_certificate`
tries exactly that, without any solver:

1. the steady state of the new network at the certificate's reference (``r_nom`` / ``r``), and
   the sectors and boxes recomputed from the new weights at the same ``d``
   (:func:`gym_nntrack.certify.verify.recompute_sectors`, the same rule);
2. the scale ``c >= 1`` of ``(P, Q, Lambda)`` that brings every region ratio
   ``h_j Z^-1 h_j' / d_j^2`` (with its float error bound) below one: the main LMI is linear
   and homogeneous in ``(P, Lambda)`` (paper eq. LMI), so ``c F`` is negative definite
   exactly when ``F`` is, and the region ratios scale by ``1 / c`` (the certified set
   shrinks by ``sqrt(c)``);
3. the independent numpy check :func:`gym_nntrack.certify.verify.check` of the main LMI, ``Q``
   and the region rows on that draft, then :meth:`Certificate.verify` on the result.

Only a draft that passes both checks is returned with status ``"certified"`` (it is then a
sound certificate of the new network, by the same theorem: the check is the one every
solved certificate passes, docs/design.md section 3.8; carried certificates: section 8);
otherwise the status is ``"not_certified"`` and the reason names the failed check. The
certificate files of a carried certificate load and verify like any other
(:meth:`Certificate.load`).

A carried certificate says what it is: ``objective = "carried"`` and ``solver["name"] =
"carried"`` (no optimisation ran for this network; the anchor's ``eps``, ``objective`` and
``q_weight`` are kept in ``solver`` as ``anchor_*``, with ``anchor_sha256`` and ``scale``),
``q_weight = 0`` and ``eps`` the margin the checked main LMI actually meets
(:func:`met_margin`), never the anchor's requested one.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from gym_nntrack.certify.certificate import Certificate, CertificateError
from gym_nntrack.certify.lmi import lmi_structure, region_error_bound, region_slack
from gym_nntrack.certify.verify import check, recompute_sectors
from gym_nntrack.model.loop import NoEquilibriumError
from gym_nntrack.model.network import Network

__all__ = ["CARRIED", "carry_certificate", "met_margin", "region_scale", "SCALE_MARGIN"]

#: relative margin added to the region scale (rounding of the scaled matrices)
SCALE_MARGIN = 1e-6
#: ``objective`` and ``solver["name"]`` of a carried certificate (no optimisation ran for it)
CARRIED = "carried"


def met_margin(margins: dict[str, float]) -> float:
    """The margin ``eps`` the checked main LMI meets: ``M <= -eps I`` with ``eps`` the distance
    of its largest eigenvalue from zero less the eigenvalue's float error bound, floored at 0
    (:func:`gym_nntrack.certify.verify.check`'s ``main_lmi_max_eig`` and ``main_lmi_error_bound``)."""
    return max(0.0, -(margins["main_lmi_max_eig"] + margins.get("main_lmi_error_bound", 0.0)))


def _with_maps(net: Network, anchor: Certificate) -> Network:
    if net.has_input_maps:
        return net
    assert anchor.network.Hx is not None and anchor.network.Hr is not None
    return net.with_input_maps(anchor.network.Hx, anchor.network.Hr)


def _draft(anchor: Certificate, net: Network) -> Certificate:
    """``anchor``'s fields for ``net``: new steady state and sectors, old matrices, not certified.

    Raises
    ------
    CertificateError
        Regulation certificates (no integrator) and networks without a steady state.
    """
    if not anchor.integrator or anchor.theorem == "global":
        raise CertificateError("carrying needs a Thm 2 / Thm 3 tracking certificate (with integrator)")
    ref = anchor.r_nom if anchor.theorem == "reference-set" else anchor.reference
    try:
        x_star = anchor.loop.steady_state(ref, net).x
    except (NoEquilibriumError, ValueError) as exc:
        raise CertificateError(f"no steady state of the new network: {exc}") from exc
    base = dataclasses.replace(
        anchor, network=net, status="not_certified", reason="", x_star=x_star, margins={}, fingerprint=""
    )
    try:
        sec = recompute_sectors(base)
    except ValueError as exc:
        raise CertificateError(f"cannot recompute the sectors: {exc}") from exc
    return dataclasses.replace(
        base, alpha=sec.alpha, beta=sec.beta, v_lo=sec.v_lo, v_hi=sec.v_hi, fingerprint=""
    )


def region_scale(cert: Certificate) -> float:
    """Smallest ``c >= 1`` with every region ratio of ``(c P, c Q)`` (error bound included) ``<= 1``.

    Raises
    ------
    CertificateError
        When the region matrix ``blkdiag(P, Q)`` is not positive definite.
    """
    s = lmi_structure(cert.network, cert.loop, cert.theorem)
    assert cert.P is not None and cert.d is not None
    try:
        ratio = region_slack(s, cert.P, cert.Q, cert.d)
    except np.linalg.LinAlgError as exc:
        raise CertificateError("region matrix is not positive definite") from exc
    worst = float(np.max(ratio)) * (1.0 + region_error_bound(s, cert.P, cert.Q))
    return max(1.0, worst * (1.0 + SCALE_MARGIN))


def carry_certificate(anchor: Certificate, net: Network, max_scale: float = np.inf) -> Certificate:
    """Certify ``net`` with ``anchor``'s ``P``, ``Q``, ``Lambda`` (scaled), without a solve.

    Parameters
    ----------
    anchor : Certificate
        A certified Thm 2 / Thm 3 tracking certificate (of another network of the same
        structure, typically the one before an update).
    net : Network
        The new network (input maps taken from ``anchor``'s when it has none).
    max_scale : float
        Refuse scales ``c`` above this (``c`` shrinks the certified set by ``sqrt(c)``).

    Returns
    -------
    Certificate
        ``"certified"`` only when :func:`gym_nntrack.certify.verify.check` and
        :meth:`Certificate.verify` confirm it; otherwise ``"not_certified"`` with the reason.
    """
    t0 = time.perf_counter()
    if not anchor.certified:
        raise ValueError(f"cannot carry a certificate with status {anchor.status!r}")
    net = _with_maps(net, anchor)
    if net.layer_sizes != anchor.network.layer_sizes:
        raise ValueError(
            f"network layers {net.layer_sizes} differ from the anchor's {anchor.network.layer_sizes}"
        )
    solver = {
        "name": CARRIED,
        "anchor_sha256": anchor.network_sha256,
        "anchor_eps": anchor.eps,
        "anchor_objective": anchor.objective,
        "anchor_q_weight": anchor.q_weight,
    }
    try:
        draft = _draft(anchor, net)
        c = region_scale(draft)
        solver["scale"] = c
        assert draft.P is not None and draft.lam is not None
        draft = dataclasses.replace(
            draft,
            P=c * draft.P,
            Q=None if draft.Q is None else c * draft.Q,
            lam=c * draft.lam,
            solver=solver,
            fingerprint="",
        )
        if not c <= max_scale:
            raise CertificateError(f"the region rows need the scale {c:.4g} > {max_scale:g}")
        margins = check(draft)
    except CertificateError as exc:
        return _failed(anchor, net, solver, f"carried multipliers fail: {exc}", t0)
    cert = dataclasses.replace(
        draft,
        status="certified",
        objective=CARRIED,
        q_weight=0.0,
        eps=met_margin(margins),
        reason=(
            f"LMIs verified independently with the P, Q, Lambda of the certificate of network "
            f"{anchor.network_sha256[:12]} (scaled by {c:.6g}) and the sectors recomputed from this "
            "network (no solve)"
        ),
        margins=margins,
        time_s=time.perf_counter() - t0,
        fingerprint="",
    )
    cert.verify()  # the certificate's own verification, as for a solved one
    return cert


def _failed(
    anchor: Certificate, net: Network, solver: dict[str, object], reason: str, t0: float
) -> Certificate:
    """A ``"not_certified"`` record for ``net`` (the anchor's matrices are not kept)."""
    return dataclasses.replace(
        anchor,
        network=net,
        status="not_certified",
        reason=reason,
        P=None,
        Q=None,
        lam=None,
        x_star=None,
        alpha=None,
        beta=None,
        v_lo=None,
        v_hi=None,
        solver=dict(solver),
        margins={},
        time_s=time.perf_counter() - t0,
        fingerprint="",
    )
