"""Independent soundness audit of certify (issue 16, "the soundness figure stays").

Generates networks (saturated LQR laws with random widths, depths, activations, weight noise
and biases, on random pendulum-like plants, SISO and 2x2 MIMO), certifies each with the
*sound* rules (Thm 2 at a random reference; Thm 3 with sectors ``sound`` and ``sound-tight``,
objectives ``trace`` and ``range``) and then checks every certificate with its own code only
-- its own zero-order hold, LQR (scipy), steady state, activations, network forward pass,
closed loop and level, nothing from ``gym_nntrack`` but the certificate's numbers:

* from ``--samples`` points per certificate near the boundary of the certified set (level in
  ``[0.9, 1]`` of the slice at a reference drawn uniformly from the certified references),
  simulate ``--steps`` steps of ``x+ = A x + B (k_xi xi + kappa(x, r))``, ``xi+ = xi + r - C x``;
* a **violation** is a step where the level rises, or a state whose level exceeds 1; every
  candidate (rise above ``1e-12`` relative in float64) is recomputed in ``np.longdouble``
  (80-bit on x86) and counted only if it is confirmed there.

As a control that the audit can see a violation, the paper's (unsound) Thm 3 rule is audited
the same way on the same networks (its results have status ``certified_paper_rule``); those
figures are reported separately and are expected to be non-zero.

    python benchmarks/audit_soundness.py                 # defaults: 60 networks, 2000 x 200
    python benchmarks/audit_soundness.py --networks 5 --samples 200 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla

from gym_nntrack import Network, Plant, certify
from gym_nntrack.certify.certificate import Certificate

# ------------------------------------------------------------ own plant and loop


def zoh(Ac: np.ndarray, Bc: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold by the block exponential ``expm([[Ac, Bc], [0, 0]] Ts)``."""
    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = Ac, Bc
    E = sla.expm(M * Ts)
    return E[:n, :n], E[:n, n:]


def random_plant(rng: np.random.Generator, mimo: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A linearised pendulum with random mass, length and friction (two coupled ones if ``mimo``)."""

    def one() -> tuple[np.ndarray, np.ndarray]:
        m, L, mu = rng.uniform(0.1, 0.3), rng.uniform(0.3, 0.8), rng.uniform(0.2, 0.8)
        Ac = np.array([[0.0, 1.0], [9.81 / L, -mu / (m * L**2)]])
        return Ac, np.array([[0.0], [1.0 / (m * L**2)]])

    if not mimo:
        Ac, Bc = one()
        A, B = zoh(Ac, Bc, 0.02)
        return A, B, np.array([[1.0, 0.0]])
    (A1, B1), (A2, B2) = one(), one()
    Ac = sla.block_diag(A1, A2)
    Ac[1, 2] = Ac[3, 0] = rng.uniform(-0.5, 0.5)
    A, B = zoh(Ac, sla.block_diag(B1, B2), 0.02)
    return A, B, np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def lqr(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Kx, k_xi)`` of the augmented loop ``[x; xi]``, ``xi+ = xi - C x``: ``u = -Kx x + k_xi xi``."""
    n, m = B.shape
    p = C.shape[0]
    At = np.block([[A, np.zeros((n, p))], [-C, np.eye(p)]])
    Bt = np.vstack([B, np.zeros((p, m))])
    Q = np.diag(np.r_[np.tile([10.0, 1.0], n // 2), np.ones(p)])
    R = np.eye(m)
    X = sla.solve_discrete_are(At, Bt, Q, R)
    K = np.linalg.solve(R + Bt.T @ X @ Bt, Bt.T @ X @ At)
    return K[:, :n], -K[:, n:]


def steady_map(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(M, M_u)`` with ``x* = M r``, ``u* = M_u r`` from ``[[A - I, B], [C, 0]] [x; u] = [0; r]``."""
    n, m = B.shape
    K = np.block([[A - np.eye(n), B], [C, np.zeros((C.shape[0], m))]])
    S = np.linalg.solve(K, np.vstack([np.zeros((n, C.shape[0])), np.eye(C.shape[0])]))
    return S[:n], S[n:]


# ------------------------------------------------------------------ own network

ACTS = {
    "tanh": np.tanh,
    "hardtanh(-1.0,1.0)": lambda v: np.clip(v, -1.0, 1.0),
    "leaky_relu(0.2)": lambda v: np.where(v >= 0, v, 0.2 * v),
    "relu": lambda v: np.maximum(v, 0.0),
}


@dataclass
class OwnNet:
    """The network's weights with this file's forward pass (input ``w0 = [x; r]``)."""

    Ws: list[np.ndarray]
    bs: list[np.ndarray]
    acts: list[str]

    def __call__(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        w = np.concatenate([x, r], axis=-1)
        for W, b, a in zip(self.Ws[:-1], self.bs[:-1], self.acts, strict=True):
            w = ACTS[a](w @ W.T + b)
        return w @ self.Ws[-1].T + self.bs[-1]


def random_network(rng: np.random.Generator, Kx: np.ndarray, M: np.ndarray) -> OwnNet:
    """``kappa ~ -Kx (x - gamma M r)`` for small signals, saturating; random shape and noise."""
    n_u = Kx.shape[0]
    act = str(rng.choice(list(ACTS)))
    gamma = rng.uniform(0.5, 0.95)
    row = np.hstack([-Kx, gamma * Kx @ M])  # (n_u, n_x + n_r)
    scales = rng.uniform(0.5, 2.0, int(rng.integers(2, 5)))
    a = rng.uniform(0.6, 1.5)
    if act == "relu":  # relu(v) - relu(-v) = v: pairs of neurons
        W0 = np.vstack([s * sign * row / a for s in scales for sign in (1.0, -1.0)])
        out = np.hstack([sign * a / (s * len(scales)) * np.eye(n_u) for s in scales for sign in (1.0, -1.0)])
    else:
        W0 = np.vstack([row / (a * s) for s in scales])
        out = np.hstack([a * s / len(scales) * np.eye(n_u) for s in scales])
    W0 = W0 * (1.0 + 0.1 * rng.standard_normal(W0.shape))
    b0 = 0.02 * rng.standard_normal(W0.shape[0])
    if rng.uniform() < 0.5:
        return OwnNet([W0, out], [b0, np.zeros(n_u)], [act])
    t = rng.uniform(0.8, 1.5, int(rng.integers(1, 3)))
    W1 = np.vstack([out / (a * ti) for ti in t])
    W2 = np.hstack([a * ti / len(t) * np.eye(n_u) for ti in t])
    W1 = W1 * (1.0 + 0.05 * rng.standard_normal(W1.shape))
    return OwnNet([W0, W1, W2], [b0, 0.01 * rng.standard_normal(W1.shape[0]), np.zeros(n_u)], [act, act])


def to_library(net: OwnNet, n_x: int, n_r: int) -> Network:
    Hx = np.vstack([np.eye(n_x), np.zeros((n_r, n_x))])
    Hr = np.vstack([np.zeros((n_x, n_r)), np.eye(n_r)])
    return Network(tuple(net.Ws), tuple(net.bs), tuple(net.acts), Hx, Hr)


# ---------------------------------------------------------------- own audit


@dataclass
class Loop:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    k_xi: np.ndarray
    net: OwnNet
    M: np.ndarray
    Mu: np.ndarray

    def xt_star(self, r: np.ndarray) -> np.ndarray:
        x = r @ self.M.T
        xi = np.linalg.solve(self.k_xi, (r @ self.Mu.T - self.net(x, r)).T).T
        return np.concatenate([x, xi], axis=-1)

    def step(self, xt: np.ndarray, r: np.ndarray) -> np.ndarray:
        n = self.A.shape[0]
        x, xi = xt[:, :n], xt[:, n:]
        u = xi @ self.k_xi.T + self.net(x, r)
        return np.concatenate([x @ self.A.T + u @ self.B.T, xi + r - x @ self.C.T], axis=-1)


def _level(cert: Certificate, xt: np.ndarray, xs: np.ndarray, r: np.ndarray) -> np.ndarray:
    dx = xt - xs
    V = np.einsum("ni,ij,nj->n", dx, cert.P, dx)
    if cert.theorem == "reference-set":
        dr = r - cert.r_nom
        V = V + np.einsum("ni,ij,nj->n", dr, cert.Q, dr)
    return V


def _start_points(
    cert: Certificate, loop: Loop, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    n_xt, n_r = cert.P.shape[0], cert.plant.n_r
    if cert.theorem == "reference-set":
        e = rng.standard_normal((n, n_r))
        e *= (rng.uniform(0, 1, (n, 1)) ** (1 / n_r)) / np.linalg.norm(e, axis=1, keepdims=True)
        dr = np.linalg.solve(np.linalg.cholesky(cert.Q).T, 0.999 * e.T).T
        r = cert.r_nom + dr
        rho = 1.0 - np.einsum("ni,ij,nj->n", dr, cert.Q, dr)
    else:
        r = np.broadcast_to(cert.reference, (n, n_r)).copy()
        rho = np.ones(n)
    u = rng.standard_normal((n, n_xt))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    frac = rng.uniform(0.9, 1.0, (n, 1)) * 0.999999
    L = np.linalg.cholesky(cert.P)
    xt = loop.xt_star(r) + np.linalg.solve(L.T, (np.sqrt(frac * rho[:, None]) * u).T).T
    return xt, r


def _confirm_rise(cert: Certificate, loop: Loop, xt: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Recompute one step and both levels in np.longdouble; True where the rise is confirmed."""
    ld = np.longdouble
    A, B, C, K = (np.asarray(m, dtype=ld) for m in (loop.A, loop.B, loop.C, loop.k_xi))
    P = np.asarray(cert.P, dtype=ld)
    xt, r = xt.astype(ld), r.astype(ld)
    net = OwnNet([W.astype(ld) for W in loop.net.Ws], [b.astype(ld) for b in loop.net.bs], loop.net.acts)
    n = A.shape[0]
    M, Mu = loop.M.astype(ld), loop.Mu.astype(ld)

    def star(rr: np.ndarray) -> np.ndarray:
        x = rr @ M.T
        rhs = rr @ Mu.T - net(x, rr)
        xi = np.stack([np.linalg.solve(K.astype(np.float64), row.astype(np.float64)) for row in rhs]).astype(
            ld
        )
        # one refinement step in extended precision: xi <- xi + K^-1 (rhs - K xi)
        res = rhs - xi @ K.T
        xi = xi + np.stack(
            [np.linalg.solve(K.astype(np.float64), row.astype(np.float64)) for row in res]
        ).astype(ld)
        return np.concatenate([x, xi], axis=-1)

    xs = star(r)
    x, xi = xt[:, :n], xt[:, n:]
    nxt = np.concatenate([x @ A.T + (xi @ K.T + net(x, r)) @ B.T, xi + r - x @ C.T], axis=-1)
    d0, d1 = xt - xs, nxt - xs
    v0 = np.einsum("ni,ij,nj->n", d0, P, d0)
    v1 = np.einsum("ni,ij,nj->n", d1, P, d1)
    return v1 > v0


def audit(
    cert: Certificate, loop: Loop, samples: int, steps: int, rng: np.random.Generator
) -> dict[str, Any]:
    """Trajectories from near the boundary: candidate and confirmed rises, states above level 1."""
    xt, r = _start_points(cert, loop, samples, rng)
    xs = loop.xt_star(r)
    lev = _level(cert, xt, xs, r)
    assert np.all(lev <= 1.0), "start points must be inside the certified set"
    rises = confirmed = outside = 0
    max_rise = 0.0
    max_level = float(lev.max())
    bad_traj = np.zeros(samples, dtype=bool)
    for _ in range(steps):
        nxt = loop.step(xt, r)
        new = _level(cert, nxt, xs, r)
        rise = new - lev
        cand = rise > 1e-12 * np.maximum(lev, 1e-300)
        if cand.any():
            rises += int(cand.sum())
            ok = _confirm_rise(cert, loop, xt[cand], r[cand])
            confirmed += int(ok.sum())
            bad_traj[np.flatnonzero(cand)[ok]] = True
            max_rise = max(max_rise, float(rise[cand][ok].max()) if ok.any() else 0.0)
        out = new > 1.0
        outside += int(out.sum())
        bad_traj |= out
        max_level = max(max_level, float(new.max()))
        xt, lev = nxt, new
        if not np.all(np.isfinite(xt)):
            bad_traj |= ~np.all(np.isfinite(xt), axis=1)
            break
    return {
        "trajectories": samples,
        "steps": steps,
        "candidate_rises": rises,
        "confirmed_rises": confirmed,
        "states_above_1": outside,
        "violating_trajectories": int(bad_traj.sum()),
        "max_level": max_level,
        "max_confirmed_rise": max_rise,
    }


# --------------------------------------------------------------------- campaign

JOBS = (
    ("Thm 2 sound", {"theorem": "local"}),
    ("Thm 3 sound trace", {"theorem": "reference-set", "sectors": "sound"}),
    ("Thm 3 sound range", {"theorem": "reference-set", "sectors": "sound", "objective": "range"}),
    ("Thm 3 sound-tight", {"theorem": "reference-set", "sectors": "sound-tight", "objective": "range"}),
    ("Thm 3 paper (control)", {"theorem": "reference-set", "sectors": "paper", "objective": "range"}),
)


def run(n_networks: int, samples: int, steps: int, seed: int, tight_every: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    totals: dict[str, dict[str, Any]] = {}
    rows = []
    t0 = time.perf_counter()
    for k in range(n_networks):
        mimo = k % 4 == 3
        A, B, C = random_plant(rng, mimo)
        Kx, k_xi = lqr(A, B, C)
        M, Mu = steady_map(A, B, C)
        own = random_network(rng, Kx, M)
        n_r = C.shape[0]
        net = to_library(own, A.shape[0], n_r)
        plant = Plant(A, B, C, 0.02)
        loop = Loop(A, B, C, k_xi, own, M, Mu)
        d = float(rng.uniform(0.2, 0.6))
        ref = rng.uniform(-0.2, 0.2, n_r)
        for name, kw in JOBS:
            if kw.get("sectors") == "sound-tight" and k % tight_every:
                continue
            extra = {"reference": ref} if kw["theorem"] == "local" else {"r_nom": ref}
            cert = certify(net, plant=plant, k_xi=k_xi, d=d, time_limit=120.0, **kw, **extra)
            tot = totals.setdefault(
                name,
                {
                    "certify_calls": 0,
                    "certificates": 0,
                    "trajectories": 0,
                    "violating_trajectories": 0,
                    "confirmed_rises": 0,
                    "candidate_rises": 0,
                    "states_above_1": 0,
                    "max_level": 0.0,
                },
            )
            tot["certify_calls"] += 1
            if not cert.lmis_hold:
                continue
            res = audit(cert, loop, samples, steps, rng)
            tot["certificates"] += 1
            for key in (
                "trajectories",
                "violating_trajectories",
                "confirmed_rises",
                "candidate_rises",
                "states_above_1",
            ):
                tot[key] += res[key]
            tot["max_level"] = max(tot["max_level"], res["max_level"])
            rows.append(
                {
                    "network": k,
                    "mimo": mimo,
                    "activation": own.acts[0],
                    "layers": len(own.acts),
                    "neurons": int(sum(W.shape[0] for W in own.Ws[:-1])),
                    "job": name,
                    "status": cert.status,
                    **res,
                }
            )
        print(f"network {k + 1}/{n_networks} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    return {
        "seed": seed,
        "networks": n_networks,
        "samples": samples,
        "steps": steps,
        "totals": totals,
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--networks", type=int, default=60)
    ap.add_argument("--samples", type=int, default=2000, help="trajectories per certificate")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tight-every", type=int, default=3, help="sound-tight on every k-th network (slow)")
    ap.add_argument("--json", default=None, help="write the full results here")
    args = ap.parse_args()
    res = run(args.networks, args.samples, args.steps, args.seed, args.tight_every)
    head = f"{'rule':<24}{'calls':>6}{'certs':>6}{'trajectories':>13}{'viol. traj':>11}"
    head += f"{'rises (cand.)':>16}{'>1':>6}{'max level':>13}"
    print(head)
    print("-" * len(head))
    for name, t in res["totals"].items():
        line = f"{name:<24}{t['certify_calls']:>6}{t['certificates']:>6}{t['trajectories']:>13}"
        line += f"{t['violating_trajectories']:>11}{t['confirmed_rises']:>8} ({t['candidate_rises']:>5})"
        print(line + f"{t['states_above_1']:>6}{t['max_level']:>13.9f}")
    sound = [t for n, t in res["totals"].items() if "paper" not in n]
    n_traj = sum(t["trajectories"] for t in sound)
    n_bad = sum(t["violating_trajectories"] for t in sound)
    print(f"sound rules: {n_traj} trajectories, {n_bad} violating; wall {res['wall_s']:.0f} s")
    if args.json:
        from gym_nntrack._atomic import write_text

        write_text(args.json, json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
