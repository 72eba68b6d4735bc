"""Benchmark of the reference governor (issue 4, item 5): ``python benchmarks/bench_governor.py``.

Prints, measured in this run (best of several interleaved repeats; the machine is shared):

1. per-step time of the bare ``gym_nntrack/PendulumTracking-v0`` env vs the same env wrapped in
   :class:`gym_nntrack.ReferenceGovernorWrapper`, stepped with the certified network as policy
   (only the ``env.step`` calls are timed), every episode starting inside the certified set,
   requests drawn in the env's default range ``[-0.2, 0.2]`` with random setpoint changes
   (probability 0.01 per step); target ratio governed / bare <= 2;
2. the governor call alone: fast path (request admissible) and intervention path (request
   r = -1 from the same states);
3. the native vector env (256 envs) bare vs :class:`VectorReferenceGovernorWrapper` (one
   batched projection per step for all sub-envs whose request is not admissible), with the
   mean number of such sub-envs per step.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import gym_nntrack
from gym_nntrack import certify, pendulum
from gym_nntrack.envs import LinearTrackingVectorEnv
from gym_nntrack.governor import ReferenceGovernor, VectorReferenceGovernorWrapper

ID = "gym_nntrack/PendulumTracking-v0"


def certificate():
    from gym_nntrack.network import default_network

    net = default_network()
    cert = certify(net, theorem="reference-set", d=0.345, r_nom=0.0, plant=pendulum())
    if not cert.certified:
        raise SystemExit(f"default network not Thm 3 certified: {cert.reason}")
    return cert


def start_in_set(cert, rng: np.random.Generator, admissible: bool = False) -> dict[str, np.ndarray]:
    """Reset options: a random state inside the certified set; the request is the reference the
    state is certified for (``admissible``) or drawn from the env range ``[-0.2, 0.2]``."""
    lo, hi = cert.reference_range
    r0 = rng.uniform(0.9 * lo, 0.9 * hi)
    rho = 1.0 - float((r0 - cert.r_nom) @ cert.Q @ (r0 - cert.r_nom))
    direction = rng.standard_normal(cert.P.shape[0])
    direction /= np.sqrt(direction @ cert.P @ direction)
    xt = cert.xt_star(r0) + np.sqrt(0.9 * rho * rng.uniform()) * direction
    n_x = cert.plant.n_x
    return {"x0": xt[:n_x], "xi0": xt[n_x:], "reference": r0 if admissible else rng.uniform(-0.2, 0.2, 1)}


def run_single(env: gym.Env, cert, steps: int, seed: int, admissible: bool) -> tuple[float, int]:
    """Seconds per ``env.step`` (policy time excluded) and the number of interventions."""
    net = cert.network
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed, options=start_in_set(cert, rng, admissible))
    step_time, n_int = 0.0, 0
    for _ in range(steps):
        a = net.forward(obs.astype(np.float64)).astype(np.float32)
        t0 = time.perf_counter()
        obs, _, term, trunc, info = env.step(a)
        step_time += time.perf_counter() - t0
        g = info.get("governor")
        n_int += int(bool(g and g["intervened"]))
        if term or trunc:
            obs, _ = env.reset(options=start_in_set(cert, rng, admissible))
    return step_time / steps, n_int


def run_vector(env, net, steps: int) -> tuple[float, float]:
    """Seconds per vector ``step`` and the mean number of sub-envs the governor moved per step."""
    obs, _ = env.reset(seed=0)
    t, n_int = 0.0, 0
    for _ in range(steps):
        a = net.forward(obs.astype(np.float64)).astype(np.float32)
        t0 = time.perf_counter()
        obs, *_, info = env.step(a)
        t += time.perf_counter() - t0
        if "governor" in info:
            n_int += int(np.sum(info["governor"]["intervened"]))
    return t / steps, n_int / steps


def main() -> None:
    p = argparse.ArgumentParser(description="reference governor benchmark")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=256)
    args = p.parse_args()
    cert = certificate()
    net = cert.network
    print(f"certificate: default network, Thm 3 range [{cert.reference_range[0][0]:+.4f}, "
          f"{cert.reference_range[1][0]:+.4f}]")  # fmt: skip
    for label, prob, admissible_start in (
        ("setpoint jumps p=0.01", 0.01, False),
        ("admissible requests", 0.0, True),
    ):
        bare = gym.make(ID, setpoint_change_prob=prob)
        governed = gym_nntrack.ReferenceGovernorWrapper(gym.make(ID, setpoint_change_prob=prob), cert)
        tb, tg = [], []
        for rep in range(args.repeats):
            tb.append(run_single(bare, cert, args.steps, rep, admissible_start)[0])
            t, n_int = run_single(governed, cert, args.steps, rep, admissible_start)
            tg.append(t)
        b, g = min(tb), min(tg)
        print(f"single env step, {label}: bare {b * 1e6:.1f} us, governed {g * 1e6:.1f} us, "
              f"ratio {g / b:.2f} (target <= 2; interventions {n_int}/{args.steps}, last rep.)")  # fmt: skip

    gov = ReferenceGovernor(cert)
    rng = np.random.default_rng(0)
    states = []
    for _ in range(200):  # states inside the certified set, with an admissible request
        o = start_in_set(cert, rng)
        r = rng.uniform(0.5 * cert.reference_range[0], 0.5 * cert.reference_range[1])
        xt = np.concatenate([o["x0"], o["xi0"]])
        if cert.level(xt, r) <= 1.0:
            states.append((xt, r))
    fast, slow = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for xt, r in states:
            gov(xt, r, r)
        fast.append((time.perf_counter() - t0) / len(states))
        t0 = time.perf_counter()
        for xt, r in states:
            gov(xt, -1.0, r)
        slow.append((time.perf_counter() - t0) / len(states))
    print(
        f"governor call: fast path {min(fast) * 1e6:.1f} us, intervention (r = -1) {min(slow) * 1e6:.1f} us"
    )

    n = args.num_envs
    # small initial states (x0 ~ U(-0.01, 0.01), xi0 = 0): inside the certified set of the default network
    kw = {"setpoint_change_prob": 0.01, "x0_range": 0.01, "reference_range": (-0.1, 0.1)}
    vb = LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw)
    vg = VectorReferenceGovernorWrapper(
        LinearTrackingVectorEnv(num_envs=n, max_episode_steps=500, **kw), cert
    )
    steps = max(args.steps // 20, 50)
    tvb = min(run_vector(vb, net, steps)[0] for _ in range(args.repeats))
    runs = [run_vector(vg, net, steps) for _ in range(args.repeats)]
    tvg, mean_int = min(runs)
    res = vg.last_result
    assert res is not None
    print(f"vector env ({n} envs) step: bare {tvb * 1e6:.1f} us ({tvb / n * 1e9:.0f} ns/env-step), governed "
          f"{tvg * 1e6:.1f} us ({tvg / n * 1e9:.0f} ns/env-step), ratio {tvg / tvb:.2f}; "
          f"{mean_int:.1f} sub-envs projected per step on average; last step: "
          f"{int(res.certified.sum())}/{n} certified")  # fmt: skip


if __name__ == "__main__":
    main()
