"""Certified updates: every policy a trainer emits is certified, with its certificate beside it.

After an update the deterministic policy is exported exactly (:func:`agents.export.export_policy`)
and certified (:func:`gym_nntrack.certify`, Thm 2 or Thm 3; ``"certified"`` means solved
``optimal`` *and* verified independently). When the update breaks certification,
:class:`CertifiedUpdater` line-searches the interpolation ``theta(t) = theta_c + t (theta_new -
theta_c)`` from the last certified parameters ``theta_c``, ``t = 1/2, 1/4, ...``, and keeps the
largest ``t`` that certifies (a *shortened* update) or, when none does, the last certified
parameters (a *rejected* update). The counts are kept in :class:`UpdateStats`.

Only the actor's ``nn.Linear`` layers (:func:`agents.certified.loss.actor_linears`) define the
deterministic policy, so only they are interpolated; the value network, ``log_std`` and the
optimiser state are left as they are.

Files (:meth:`CertifiedUpdater.emit`): ``STEM.npz`` (the network, :meth:`Network.save`) and
``STEM.cert.json`` (:meth:`Certificate.save`), written only for a certified network and read
back (:meth:`Certificate.load` re-verifies a certified file) before the call returns.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gym_nntrack.certify import DEFAULT_D, certify
from gym_nntrack.certify.certificate import Certificate
from gym_nntrack.certify.lmi import DEFAULT_EPS
from gym_nntrack.model.loop import InputMode
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, pendulum

__all__ = [
    "CertifyConfig",
    "CarryConfig",
    "NO_CARRY",
    "UpdateStats",
    "CertifiedUpdater",
    "certify_network",
    "half_range",
    "certificate_path",
    "load_network",
    "write_certified",
]


@dataclass(frozen=True)
class CertifyConfig:
    """Which certificate a certified trainer asks for.

    Attributes
    ----------
    theorem : {"local", "reference-set"}
        Thm 2 (one reference) or Thm 3 (a reference set about ``r_nom = 0``).
    d : float
        First-layer box half-width (default the paper's 0.345).
    objective : {"trace", "range"}
        Objective of the solve (``"range"``: Thm 3 only).
    optimize_d : bool
        Search ``d`` (slower: tens of solves per check).
    target_range : float or None
        Thm 3: the reference half-range the run should reach; reported, used for the "best"
        policy and to steer the penalty.
    mode : observation mode of the policy (:func:`gym_nntrack.model.loop.input_maps`)
    k_xi : float
        Integrator gain of the loop.
    eps : float
        Margin of the strict LMIs in the solves (:func:`gym_nntrack.certify`). A larger margin
        leaves room for the next update to pass with the same multipliers (:mod:`carry
        <agents.certified.carry>`).
    """

    theorem: str = "reference-set"
    d: float = DEFAULT_D
    objective: str = "trace"
    optimize_d: bool = False
    target_range: float | None = None
    mode: InputMode = "state_reference"
    k_xi: float = 1.0
    eps: float = DEFAULT_EPS

    def __post_init__(self) -> None:
        if not (np.isfinite(self.eps) and self.eps > 0):
            raise ValueError(f"eps must be positive, got {self.eps}")
        if self.theorem not in ("local", "reference-set"):
            raise ValueError(f"theorem must be 'local' or 'reference-set', got {self.theorem!r}")
        if self.objective not in ("trace", "range"):
            raise ValueError(f"objective must be 'trace' or 'range', got {self.objective!r}")
        if self.objective == "range" and self.theorem != "reference-set":
            raise ValueError("objective 'range' needs theorem 'reference-set'")
        if not (np.isfinite(self.d) and self.d > 0):
            raise ValueError(f"d must be positive, got {self.d}")
        if self.target_range is not None:
            if self.theorem != "reference-set":
                raise ValueError("a target range needs theorem 'reference-set'")
            if not (np.isfinite(self.target_range) and self.target_range > 0):
                raise ValueError(f"target range must be positive, got {self.target_range}")


def certify_network(net: Network, cfg: CertifyConfig, plant: Plant | None = None) -> Certificate:
    """``certify(net, ...)`` with the settings of ``cfg``."""
    return certify(
        net,
        theorem=cfg.theorem,
        d=cfg.d,
        objective=cfg.objective,
        optimize_d=cfg.optimize_d,
        plant=plant,
        k_xi=cfg.k_xi,
        eps=cfg.eps,
    )


def half_range(cert: Certificate) -> float:
    """Smallest certified reference half-width (Thm 3), 0 for Thm 2, NaN if not certified."""
    if not cert.certified:
        return float("nan")
    lo, hi = cert.reference_range
    return float(np.min(0.5 * (hi - lo)))


def certificate_path(network_path: str | os.PathLike[str]) -> str:
    """``X.npz`` / ``X.zip`` -> ``X.cert.json`` (the certificate file beside a policy file)."""
    stem, _ = os.path.splitext(os.fspath(network_path))
    return stem + ".cert.json"


@dataclass
class UpdateStats:
    """Counts of the certified updates.

    Attributes
    ----------
    checks : updates checked; accepted : certified as they were; shortened : certified after
        a line-search step ``t < 1``; rejected : no step certified, last certified kept;
        uncertified_start : checks before any certified policy existed (nothing to fall back
        to, nothing emitted); certify_time_s : wall time in certification and line search;
        steps : the accepted ``t`` of every shortened update; solves : SDP solves
        (:func:`gym_nntrack.certify` calls); carried : accepted or shortened updates certified
        with the anchor's multipliers (:func:`agents.certified.carry.carry_certificate`, no
        solve); carry_tries : carried checks run; failed : checks that raised (the last
        certified parameters were restored before the exception propagated)
    """

    checks: int = 0
    accepted: int = 0
    shortened: int = 0
    rejected: int = 0
    uncertified_start: int = 0
    certify_time_s: float = 0.0
    steps: list[float] = field(default_factory=list)
    solves: int = 0
    carried: int = 0
    carry_tries: int = 0
    failed: int = 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly copy."""
        return {
            "checks": self.checks,
            "accepted": self.accepted,
            "shortened": self.shortened,
            "rejected": self.rejected,
            "uncertified_start": self.uncertified_start,
            "certify_time_s": round(self.certify_time_s, 3),
            "solves": self.solves,
            "carried": self.carried,
            "carry_tries": self.carry_tries,
            "failed": self.failed,
            "shortened_steps": [round(t, 4) for t in self.steps],
        }


@dataclass(frozen=True)
class CarryConfig:
    """When :class:`CertifiedUpdater` certifies an update without a solve.

    A *carried* check verifies the new network with the multipliers ``P, Q, Lambda`` of the last
    solved certificate (the *anchor*), the sectors recomputed from the new weights
    (:func:`agents.certified.carry.carry_certificate`: the independent numpy check, milliseconds).

    Attributes
    ----------
    enabled : bool
        Try the carried check before any solve (False: every check solves, the old behaviour).
    resolve_every : int
        After this many carried acceptances in a row, solve again (a fresh anchor for the
        current network, usually a wider range); 0: only when carrying fails.
    max_scale : float
        A carried certificate may scale the anchor's matrices by at most this (its set shrinks
        by ``sqrt(scale)``); above it, solve.
    ladder : tuple of float
        Steps ``t`` of the carried line search, tried in order before any solved line-search
        step (cheap, so finer than the solved halvings).
    solve_gap : int
        Solve only when at least this many checks passed since the last solve (0: whenever
        the carried check fails); in between, a failed carried check goes straight to the
        carried line search.
    solve_at : {"update", "accepted"}
        What a solve certifies when the carried check of the full update fails: the full
        update (``"update"``, then the line search), or, after the carried line search, the
        parameters it kept (``"accepted"``: a fresh anchor with the solve's margin where the
        policy now is, so that the next update has room).
    """

    enabled: bool = True
    resolve_every: int = 0
    max_scale: float = 4.0
    solve_gap: int = 0
    ladder: tuple[float, ...] = (0.75, 0.5, 0.35, 0.25, 0.125, 0.0625, 0.03125, 0.015625)
    solve_at: str = "update"

    def __post_init__(self) -> None:
        if self.solve_at not in ("update", "accepted"):
            raise ValueError(f"solve_at must be 'update' or 'accepted', got {self.solve_at!r}")
        if self.resolve_every < 0 or self.solve_gap < 0:
            raise ValueError(
                f"resolve_every and solve_gap must be >= 0, got {self.resolve_every}, {self.solve_gap}"
            )
        if not self.max_scale >= 1:
            raise ValueError(f"max_scale must be >= 1, got {self.max_scale}")
        if any(not 0 < t < 1 for t in self.ladder):
            raise ValueError(f"line-search steps must lie in (0, 1), got {self.ladder}")


#: every check solves (the behaviour before carried checks)
NO_CARRY = CarryConfig(enabled=False)


class CertifiedUpdater:
    """Keeps a policy certified across updates (line search or rollback), and emits it.

    Parameters
    ----------
    policy : SB3 policy (PPO/A2C ``ActorCriticPolicy``, SAC or TD3 policy)
    cfg : CertifyConfig
    plant : Plant, optional (default the pendulum)
    halvings : int
        Line-search steps tried: ``t = 2^-1 .. 2^-halvings`` after ``t = 1`` failed.
    vecnormalize : VecNormalize, optional
        Folded into the exported network (:func:`agents.export.export_policy`).
    range_floor : float, optional
        Thm 3: once the certified policy's half-range reaches this value, a new certificate
        with a narrower range counts as breaking (line search / rollback).
    carry : CarryConfig
        Carried checks (no solve) before the solves; default :data:`NO_CARRY`.
    admissible : callable, optional
        ``admissible(cert) -> bool``: an extra condition a new certificate must meet to be
        taken (the callback's: every governed env's current state and applied reference lie in
        its certified set); a certificate failing it counts as breaking.

    Attributes
    ----------
    certificate : Certificate or None
        Certificate of the last certified parameters (None before the first).
    network : Network or None
        The network it certifies.
    last : Certificate or None
        Result of the latest solve (certified or not; its matrices, if any, can anchor a
        penalty).
    anchor : Certificate or None
        The last solved certified certificate taken (carried checks use its multipliers).
    stats : UpdateStats
    """

    def __init__(
        self,
        policy: Any,
        cfg: CertifyConfig,
        plant: Plant | None = None,
        halvings: int = 4,
        vecnormalize: Any = None,
        range_floor: float | None = None,
        carry: CarryConfig = NO_CARRY,
        admissible: Callable[[Certificate], bool] | None = None,
    ) -> None:
        from agents.certified.loss import actor_linears

        if halvings < 0:
            raise ValueError("halvings must be >= 0")
        self.policy = policy
        self.cfg = cfg
        self.plant = plant or pendulum()
        self.halvings = int(halvings)
        self.vecnormalize = vecnormalize
        self.range_floor = range_floor
        self.carry = carry
        self.admissible = admissible
        self.anchor: Certificate | None = None
        self._carried_in_row = 0
        self._last_solve_check = -(10**9)
        self.linears = actor_linears(policy)
        self.certificate: Certificate | None = None
        self.network: Network | None = None
        self.last: Certificate | None = None
        self._theta_c: list[Any] | None = None
        self._checked = b""
        self.stats = UpdateStats()

    # ----------------------------------------------------------- parameters
    def _params(self) -> list[Any]:
        return [p for lin in self.linears for p in (lin.weight, lin.bias)]

    def _get(self) -> list[Any]:
        return [p.detach().clone() for p in self._params()]

    def _set(self, values: list[Any]) -> None:
        import torch

        with torch.no_grad():
            for p, v in zip(self._params(), values, strict=True):
                p.copy_(v)

    def export(self) -> Network:
        """The current deterministic policy as a Network (exact)."""
        from agents.export import export_policy

        return export_policy(
            self.policy, mode=self.cfg.mode, plant=self.plant, vecnormalize=self.vecnormalize
        )

    def _certify_current(self) -> tuple[Network, Certificate]:
        """Solve for the current parameters (:func:`certify_network`)."""
        net = self.export()
        cert = certify_network(net, self.cfg, self.plant)
        self.stats.solves += 1
        self._last_solve_check = self.stats.checks
        self.last = cert
        if cert.certified and self._acceptable(cert):
            self.anchor = cert
        return net, cert

    def _carry_current(self) -> tuple[Network, Certificate] | None:
        """Carried check of the current parameters; None when carrying is off or has no anchor."""
        if not self.carry.enabled or self.anchor is None:
            return None
        from agents.certified.carry import carry_certificate

        net = self.export()
        self.stats.carry_tries += 1
        return net, carry_certificate(self.anchor, net, self.carry.max_scale)

    def _accept(self, net: Network, cert: Certificate) -> None:
        self.network, self.certificate = net, cert
        self._theta_c = self._get()

    # ----------------------------------------------------------- the update
    def check(self) -> str:
        """Check the policy's current parameters; repair them if they broke certification.

        Returns
        -------
        str
            ``"accepted"``, ``"shortened"``, ``"rejected"``, ``"unchanged"`` (the parameters
            are those of the last check, which certified them) or ``"uncertified"`` (no
            certified policy yet: the parameters are left as they are and nothing can be
            emitted).
            After ``"accepted"`` / ``"shortened"`` / ``"rejected"`` the policy's parameters are
            certified by :attr:`certificate`.
        """
        import time

        t0 = time.perf_counter()
        try:
            return self._check()
        finally:
            self.stats.certify_time_s += time.perf_counter() - t0

    def _fingerprint(self) -> bytes:
        import hashlib

        h = hashlib.sha256()
        for p in self._params():
            h.update(p.detach().cpu().numpy().tobytes())
        return h.digest()

    def _check(self) -> str:
        fp = self._fingerprint()
        if self.certificate is not None and fp == self._checked:
            return "unchanged"
        self.stats.checks += 1
        try:
            status = self._check_changed()
        except BaseException:
            self._restore_after_error()
            raise
        self._checked = self._fingerprint()
        return status

    def _restore_after_error(self) -> None:
        """A check raised (e.g. in the ``admissible`` hook, mid line search): put the last
        certified parameters back, so that the policy never keeps uncertified interpolated
        weights, and leave the fingerprint of the last completed check in place (the next
        check re-checks whatever the parameters then are)."""
        self.stats.failed += 1
        if self._theta_c is not None:
            self._set(self._theta_c)

    def _acceptable(self, cert: Certificate) -> bool:
        """Certified, not below the range floor once the floor was reached, and admissible."""
        if not cert.certified:
            return False
        if self.admissible is not None and not self.admissible(cert):
            return False
        floor, cur = self.range_floor, self.certificate
        if floor is None or cur is None or not half_range(cur) >= floor:
            return True
        return bool(half_range(cert) >= floor)

    def _take(self, found: tuple[Network, Certificate] | None) -> bool:
        """Accept ``found`` when it is acceptable; a carried one counts in ``stats.carried``."""
        if found is None or not self._acceptable(found[1]):
            return False
        net, cert = found
        carried = cert.solver.get("name") == "carried"
        self.stats.carried += int(carried)
        self._carried_in_row = self._carried_in_row + 1 if carried else 0
        self._accept(net, cert)
        return True

    def _may_solve(self) -> bool:
        """A solve is allowed: no anchor yet, carrying off, or ``solve_gap`` checks since the last."""
        if self.anchor is None or not self.carry.enabled:
            return True
        return self.stats.checks - self._last_solve_check >= self.carry.solve_gap

    def _full_step(self) -> bool:
        """Certify the full update: carried first (unless a re-solve is due), then a solve."""
        due = 0 < self.carry.resolve_every <= self._carried_in_row
        carried = None if due else self._carry_current()
        if self._take(carried):
            return True
        solve = self.anchor is None or self.carry.solve_at == "update" or not self.carry.enabled
        if solve and self._may_solve() and self._take(self._certify_current()):
            return True
        return due and self._take(self._carry_current())  # the re-solve failed: the cheap check

    def _line_search(self, new: list[Any]) -> float | None:
        """The largest certified step ``t < 1`` (carried ladder, then solved halvings), or None."""
        assert self._theta_c is not None
        theta_c = self._theta_c
        steps = [(t, self._carry_current) for t in self.carry.ladder] if self.carry.enabled else []
        if self._may_solve():
            steps += [(0.5**k, self._certify_current) for k in range(1, self.halvings + 1)]
        for t, how in steps:
            self._set([c + t * (n - c) for c, n in zip(theta_c, new, strict=True)])
            if self._take(how()):
                return t
        return None

    def _check_changed(self) -> str:
        if self._full_step():
            self.stats.accepted += 1
            return "accepted"
        if self._theta_c is None:
            self.stats.uncertified_start += 1
            return "uncertified"
        t = self._line_search(self._get())
        if t is not None:
            self.stats.shortened += 1
            self.stats.steps.append(t)
            self._refresh()
            return "shortened"
        self._set(self._theta_c)
        self.stats.rejected += 1
        assert self.network is not None
        if self.export().sha256() != self.network.sha256():  # restoring must give the certified map
            raise RuntimeError(
                "restoring the last certified parameters did not reproduce the certified network"
            )
        self._refresh()
        return "rejected"

    def _refresh(self) -> None:
        """``solve_at="accepted"``: solve where the policy now is (a carried certificate's
        network), and take the solve when it certifies (a fresh anchor)."""
        cur = self.certificate
        if self.carry.solve_at != "accepted" or cur is None or cur.solver.get("name") != "carried":
            return
        if self._may_solve():
            self._take(self._certify_current())

    def adopt(self, net: Network, cert: Certificate) -> None:
        """Declare the policy's current parameters certified by ``cert`` (hash-checked)."""
        if not cert.certified:
            raise ValueError(f"cannot adopt a certificate with status {cert.status!r}")
        if self.export().sha256() != cert.network_sha256 or net.sha256() != cert.network_sha256:
            raise ValueError("the certificate is not for the policy's current network (hash mismatch)")
        self._accept(net, cert)
        self.anchor = cert
        self._checked = self._fingerprint()

    # ----------------------------------------------------------- files
    def emit(self, path: str | os.PathLike[str]) -> tuple[str, str]:
        """Write the last certified network to ``path`` (``.npz``) and its certificate beside it.

        Returns ``(network_path, certificate_path)``. The certificate file is read back with
        :meth:`Certificate.load` (which verifies it) and its hash compared with the network's.

        Raises
        ------
        RuntimeError
            When no certified policy exists yet (nothing uncertified is ever written).
        """
        if self.certificate is None or self.network is None:
            raise RuntimeError("no certified policy to emit yet")
        return write_certified(self.network, self.certificate, path)


def load_network(policy: Any, net: Network) -> None:
    """Copy ``net``'s first layers into the policy's actor (a certified warm start).

    The actor's ``nn.Linear`` layers (:func:`agents.certified.loss.actor_linears`) take
    ``net.weights[i], net.biases[i]`` in order; the remaining layers of ``net`` must be those
    the export adds (action clip), which :func:`agents.export.export_policy` checks below.

    Raises
    ------
    ValueError
        When the shapes differ or the exported policy is not ``net`` afterwards.
    """
    import torch

    from agents.certified.loss import actor_linears
    from agents.export import export_policy

    lins = actor_linears(policy)
    if len(lins) > len(net.weights):
        raise ValueError(f"the actor has {len(lins)} layers, the network {len(net.weights)}")
    with torch.no_grad():
        for lin, W, b in zip(lins, net.weights, net.biases, strict=False):
            if tuple(lin.weight.shape) != W.shape:
                raise ValueError(f"layer shape {tuple(lin.weight.shape)} != network's {W.shape}")
            lin.weight.copy_(torch.tensor(np.array(W)))
            lin.bias.copy_(torch.tensor(np.array(b)))
    assert net.Hx is not None
    out = export_policy(policy, mode="state_reference" if net.Hx.shape[0] == 3 else "output_error")
    if len(out.weights) != len(net.weights) or not all(
        np.allclose(a, b, atol=1e-6) for a, b in zip(out.weights, net.weights, strict=True)
    ):
        raise ValueError("the policy does not reproduce the network after loading (other tail layers)")


def write_certified(net: Network, cert: Certificate, path: str | os.PathLike[str]) -> tuple[str, str]:
    """Write ``net`` to ``path`` and ``cert`` beside it; verify what was written.

    Raises
    ------
    ValueError
        When ``cert`` is not certified or not for ``net``.
    """
    if not cert.certified:
        raise ValueError(f"refusing to write a policy whose certificate is {cert.status!r}")
    if cert.network_sha256 != net.sha256():
        raise ValueError("certificate and network differ (hash mismatch)")
    npath = os.fspath(path)
    if not npath.endswith(".npz"):
        npath += ".npz"
    cpath = certificate_path(npath)
    net.save(npath)
    cert.save(cpath)
    back = Certificate.load(cpath)
    if not back.certified or back.network_sha256 != Network.load(npath).sha256():
        raise RuntimeError(f"written certificate {cpath} does not verify for {npath}")
    return npath, cpath
