"""Imitation of the MPC expert by an SB3 ``ActorCriticPolicy``: behaviour cloning and DAgger.

The paper (section 5) obtains its NN controller "using supervised learning ... such that it
approximates an MPC ... For training of the NN, we utilize closed-loop trajectories with
initial conditions sampled from U(-0.5, 0.5)". Here the network is the actor of an SB3
``ActorCriticPolicy`` (tanh, ``net_arch`` [5, 5] by default), so the cloned policy can warm
start PPO and is exported exactly by :mod:`agents.export`.

What is imitated: the NN output is ``u~`` (the env adds ``k_xi xi``), trained as
``kappa(x, r) ~ u_mpc(x, r)`` on states visited by MPC closed loops (and, with DAgger, by the
learner's own closed loops with the integrator). The integrator removes the residual
steady-state offset of the fit (docs/design.md section 2).

Certifiability is a training choice (docs/design.md section 5): plain MSE fits grow the
hidden-to-hidden weights ``W^1 .. W^{l-1}`` and then Thm 2 fails; ``hidden_l2`` adds
``hidden_l2 * sum ||W^i||_F^2`` over those weights to the loss.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.mpc import TrackingMPC, sample_initial_states
from gym_nntrack.model.loop import InputMode, TrackingLoop, input_maps
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant

__all__ = [
    "Dataset",
    "BCResult",
    "observation_space",
    "action_space",
    "make_policy",
    "observations",
    "mpc_dataset",
    "behaviour_cloning",
    "dagger",
    "policy_network",
    "hidden_weights",
    "reference_direction",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Dataset:
    """Imitation data: observations ``w0 = Hx x + Hr r`` and expert actions ``u_mpc``.

    Attributes
    ----------
    obs : (n, n_obs) observations; act : (n, n_u) MPC inputs;
    x : (n, n_x) states; r : (n, n_r) references (kept for DAgger and diagnostics).
    """

    obs: FloatArray
    act: FloatArray
    x: FloatArray
    r: FloatArray

    def __len__(self) -> int:
        return self.obs.shape[0]

    def __add__(self, other: Dataset) -> Dataset:
        pairs = zip(self.astuple(), other.astuple(), strict=True)
        return Dataset(*(np.concatenate([a, b]) for a, b in pairs))

    def astuple(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(obs, act, x, r)``."""
        return self.obs, self.act, self.x, self.r


@dataclass
class BCResult:
    """Outcome of :func:`behaviour_cloning`.

    Attributes
    ----------
    policy : the trained ``ActorCriticPolicy``
    losses : MSE (without penalty) on the whole dataset after every epoch; ``losses[0]`` is
        before training
    dataset_sizes : one entry per (DAgger) round
    """

    policy: Any
    losses: list[float] = field(default_factory=list)
    dataset_sizes: list[int] = field(default_factory=list)

    @property
    def initial_loss(self) -> float:
        """MSE before training."""
        return self.losses[0]

    @property
    def final_loss(self) -> float:
        """MSE after training."""
        return self.losses[-1]


def observation_space(plant: Plant, mode: InputMode) -> Any:
    """Unbounded float32 ``Box`` of the observation ``w0 = Hx x + Hr r`` of ``mode``."""
    from gymnasium import spaces

    n = input_maps(plant, mode)[0].shape[0]
    return spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)


def action_space(plant: Plant, a_max: float = 1.0) -> Any:
    """``Box(-a_max, a_max)`` of ``u~`` (the env's action)."""
    from gymnasium import spaces

    return spaces.Box(-a_max, a_max, shape=(plant.n_r,), dtype=np.float32)


def make_policy(
    observation_space: Any,
    action_space: Any,
    net_arch: Sequence[int] = (5, 5),
    activation: str = "tanh",
    vf_arch: Sequence[int] = (64, 64),
    seed: int | None = 0,
) -> Any:
    """An SB3 ``ActorCriticPolicy`` with actor ``net_arch`` (the paper: [5, 5] tanh).

    The value network (``vf_arch``) is irrelevant for BC and used by PPO after a warm start.
    """
    import torch
    import torch.nn as nn
    from stable_baselines3.common.policies import ActorCriticPolicy

    acts = {"tanh": nn.Tanh, "relu": nn.ReLU}
    if activation not in acts:
        raise ValueError(f"activation must be one of {sorted(acts)}, got {activation!r}")
    if seed is not None:
        torch.manual_seed(seed)
    return ActorCriticPolicy(
        observation_space,
        action_space,
        lr_schedule=lambda _: 3e-4,
        net_arch={"pi": list(net_arch), "vf": list(vf_arch)},
        activation_fn=acts[activation],
    )


def hidden_weights(policy: Any) -> list[Any]:
    """The hidden-to-hidden weight tensors ``W^1 .. W^{l-1}`` of the actor."""
    import torch.nn as nn

    lins = [m for m in policy.mlp_extractor.policy_net if isinstance(m, nn.Linear)]
    return [m.weight for m in lins[1:]]


def reference_direction(plant: Plant, mode: InputMode) -> FloatArray:
    """``Hx M + Hr``: how the observation at the steady state ``x*(r) = M r`` moves with ``r``."""
    Hx, Hr = input_maps(plant, mode)
    return Hx @ TrackingLoop(plant).M + Hr


def observations(plant: Plant, mode: InputMode, x: FloatArray, r: FloatArray) -> FloatArray:
    """Env observations ``w0 = Hx x + Hr r`` (batched)."""
    Hx, Hr = input_maps(plant, mode)
    return np.asarray(x) @ Hx.T + np.asarray(r) @ Hr.T


def mpc_dataset(
    mpc: TrackingMPC,
    mode: InputMode = "state_reference",
    n_trajectories: int = 60,
    steps: int = 100,
    r_range: tuple[float, float] = (-0.5, 0.5),
    x0_range: tuple[float, float] = (-0.5, 0.5),
    seed: int = 0,
    progress: bool = True,
) -> Dataset:
    """States and MPC inputs along closed-loop MPC trajectories.

    Each trajectory has a reference ``r ~ U(r_range)`` and starts at
    ``x0 = x*(r) + U(x0_range)^{n_x}`` (for ``r = 0`` the paper's ``x0 ~ U(-0.5, 0.5)^2``).

    Raises
    ------
    agents.mpc.MPCSolveError
        If any MPC solve failed (the failures are counted in the message).
    """
    from agents.mpc import MPCSolveError

    plant = mpc.plant
    rng = np.random.default_rng(seed)
    r = rng.uniform(*r_range, size=(n_trajectories, plant.n_r))
    x0 = r @ mpc.M.T + sample_initial_states(rng, n_trajectories, plant.n_x, *x0_range)
    ro = mpc.rollout(x0, r, steps, progress=progress)
    if ro.n_failed:
        raise MPCSolveError(f"{ro.n_failed} of {ro.status.size} MPC solves failed while building the dataset")
    x = ro.x[:-1].reshape(-1, plant.n_x)
    rr = np.broadcast_to(ro.r, (steps, *ro.r.shape)).reshape(-1, plant.n_r)
    return Dataset(observations(plant, mode, x, rr), ro.u.reshape(-1, plant.n_r), x, rr)


def _mean_action(policy: Any, obs: Any) -> Any:
    """Deterministic action mean of the policy (before SB3's clip)."""
    return policy.get_distribution(obs).mode()


def behaviour_cloning(
    policy: Any,
    data: Dataset,
    epochs: int = 300,
    batch_size: int = 256,
    lr: float = 1e-2,
    hidden_l2: float = 1e-3,
    reference_l2: float = 0.0,
    reference_direction: FloatArray | None = None,
    seed: int = 0,
    progress: bool = True,
    result: BCResult | None = None,
) -> BCResult:
    """Fit the policy's deterministic mean to the expert actions (MSE + penalties).

    Parameters
    ----------
    policy : ActorCriticPolicy
    data : Dataset
    epochs, batch_size, lr : Adam with a cosine-decayed learning rate; minibatches drawn with
        a seeded generator
    hidden_l2 : weight of ``sum_i ||W^i||_F^2`` over the hidden-to-hidden weights (keeps Thm 2
        feasible, docs/design.md section 5)
    reference_l2, reference_direction : weight of ``||W^0 D||_F^2`` with
        ``D = Hx M + Hr`` (``reference_direction``, shape ``(n_obs, n_r)``): how far the
        first-layer steady state ``v^1*(r)`` moves with ``r``, which the Thm 3 region row
        ``[W^0 Hx, 0 | W^0 (Hx M + Hr)]`` charges against ``d`` (larger reference range)
    seed : minibatch order
    progress : tqdm bar over epochs
    result : extend this result (DAgger rounds)

    Returns
    -------
    BCResult
        With the full-data MSE (without penalties) before training and after every epoch.
    """
    import torch
    from tqdm.auto import tqdm

    if len(data) == 0:
        raise ValueError("empty dataset")
    if not (np.all(np.isfinite(data.obs)) and np.all(np.isfinite(data.act))):
        raise ValueError("dataset contains NaN or inf")
    policy.set_training_mode(True)
    obs = torch.as_tensor(data.obs, dtype=torch.float32)
    act = torch.as_tensor(data.act, dtype=torch.float32)
    params = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1))
    gen = torch.Generator().manual_seed(seed)
    if reference_l2 > 0 and reference_direction is None:
        raise ValueError("reference_l2 needs reference_direction (Hx M + Hr)")
    D = None if reference_direction is None else torch.as_tensor(reference_direction, dtype=torch.float32)
    W0 = [m for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)][0].weight
    res = result if result is not None else BCResult(policy)
    res.dataset_sizes.append(len(data))

    def full_loss() -> float:
        with torch.no_grad():
            return float(torch.mean((_mean_action(policy, obs) - act) ** 2))

    if not res.losses:
        res.losses.append(full_loss())
    n = len(data)
    for _ in tqdm(range(epochs), desc="behaviour cloning", disable=not progress, leave=False):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, batch_size):
            idx = perm[i : i + batch_size]
            loss = torch.mean((_mean_action(policy, obs[idx]) - act[idx]) ** 2)
            if hidden_l2 > 0:
                loss = loss + hidden_l2 * sum(torch.sum(W**2) for W in hidden_weights(policy))
            if reference_l2 > 0 and D is not None:
                loss = loss + reference_l2 * torch.sum((W0 @ D) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
        res.losses.append(full_loss())
    policy.set_training_mode(False)
    return res


def policy_network(policy: Any, plant: Plant, mode: InputMode) -> Network:
    """The exported policy (exact, with the action clip): :func:`agents.export.export_policy`."""
    from agents.export import export_policy

    return export_policy(policy, mode=mode, plant=plant)


def dagger(
    policy: Any,
    mpc: TrackingMPC,
    mode: InputMode = "state_reference",
    rounds: int = 3,
    n_trajectories: int = 30,
    steps: int = 100,
    k_xi: float = 1.0,
    r_range: tuple[float, float] = (-0.5, 0.5),
    x0_range: tuple[float, float] = (-0.5, 0.5),
    initial: Dataset | None = None,
    bc_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    progress: bool = True,
) -> tuple[BCResult, Dataset]:
    """DAgger: roll out the learner in the tracking loop, label visited states by the MPC, refit.

    Round 0 is behaviour cloning on ``initial`` (default: :func:`mpc_dataset`). In every
    further round the current (exported, clipped) policy runs the closed loop with the
    integrator, ``u = k_xi xi + clip(kappa(x, r))``; the visited ``(x, r)`` are labelled with
    ``u_mpc(x, r)`` and aggregated. Diverging states (``|x| > 10``) are dropped.

    Raises
    ------
    agents.mpc.MPCSolveError
        If a labelling solve fails.
    """
    bc_kwargs = dict(bc_kwargs or {})
    bc_kwargs.setdefault("progress", progress)
    plant = mpc.plant
    data = (
        initial
        if initial is not None
        else mpc_dataset(mpc, mode, n_trajectories, steps, r_range, x0_range, seed=seed, progress=progress)
    )
    res = behaviour_cloning(policy, data, seed=seed, **bc_kwargs)
    loop = TrackingLoop(plant, k_xi=k_xi)
    rng = np.random.default_rng(seed + 1)
    for _ in range(1, rounds):
        net = policy_network(policy, plant, mode)
        r = rng.uniform(*r_range, size=(n_trajectories, plant.n_r))
        x0 = r @ mpc.M.T + sample_initial_states(rng, n_trajectories, plant.n_x, *x0_range)
        xt0 = np.concatenate([x0, np.zeros((n_trajectories, plant.n_r))], axis=1)
        xts, _ = loop.simulate(net, xt0, r, steps)
        x = xts[:-1, :, : plant.n_x].reshape(-1, plant.n_x)
        rr = np.broadcast_to(r, (steps, *r.shape)).reshape(-1, plant.n_r)
        keep = np.all(np.isfinite(x), axis=1) & (np.max(np.abs(x), axis=1) <= 10.0)
        x, rr = x[keep], rr[keep]
        u = np.array([mpc.solve(xi, ri) for xi, ri in zip(x, rr, strict=True)]).reshape(-1, plant.n_r)
        data = data + Dataset(observations(plant, mode, x, rr), u, x, rr)
        res = behaviour_cloning(policy, data, seed=seed, result=res, **bc_kwargs)
    return res, data
