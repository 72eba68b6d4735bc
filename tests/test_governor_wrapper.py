"""Tests of the governor wrappers (ReferenceGovernorWrapper, VectorReferenceGovernorWrapper)."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from _governor_helpers import closeness, pendulum_certificate, pendulum_network

import gym_nntrack
from gym_nntrack.envs import LinearTrackingEnv, LinearTrackingVectorEnv
from gym_nntrack.governor import CertificateMismatchError, ReferenceGovernor, VectorReferenceGovernorWrapper

ENV_ID = "gym_nntrack/PendulumTracking-v0"


@pytest.fixture(scope="module")
def cert():
    return pendulum_certificate()


def start_in_set(cert, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = cert.reference_range
    r0 = rng.uniform(0.5 * lo, 0.5 * hi)
    rho = 1.0 - float((r0 - cert.r_nom) @ cert.Q @ (r0 - cert.r_nom))
    direction = rng.standard_normal(cert.P.shape[0])
    direction /= np.sqrt(direction @ cert.P @ direction)
    return cert.xt_star(r0) + np.sqrt(0.9 * rho) * direction, r0


def policy(cert):
    net = cert.network
    return lambda obs: net.forward(np.asarray(obs, dtype=np.float64)).astype(np.float32)


def test_paper_scenario(cert):
    """Request r = -1 from a state in the certified set: stays certified, zero offset to the closest."""
    xt0, _ = start_in_set(cert)
    n_x = cert.plant.n_x
    env = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID, max_episode_steps=1500), cert)
    opts = {"x0": xt0[:n_x], "xi0": xt0[n_x:], "reference": np.array([-1.0])}
    obs, info = env.reset(seed=0, options=opts)
    act = policy(cert)
    base = env.unwrapped
    levels = []
    for _ in range(1500):
        r_hat = info["reference_applied"]
        assert np.float32(r_hat[0]) == obs[-1]  # the observation already contains r_hat_k
        levels.append(float(cert.level(base.xt, r_hat)))
        assert info["governor"]["certified"]
        obs, _, term, trunc, info = env.step(act(obs))
        if term or trunc:
            break
    assert max(levels) <= 1.0
    lo, _ = cert.reference_range
    r_final = info["reference_applied"][0]
    assert abs(r_final - lo[0]) < 1e-6  # the admissible reference closest to -1 is the range end
    assert abs(info["y"][0] - r_final) < 1e-6  # zero offset
    assert trunc and info["governor"]["episode_interventions"] > 0
    assert info["governor"]["episode_steps"] == 1500


def test_observation_timing_and_info(cert):
    env = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID), cert)
    xt0, _ = start_in_set(cert, 1)
    obs, info = env.reset(seed=1, options={"x0": xt0[:2], "xi0": xt0[2:], "reference": np.array([0.9])})
    g = info["governor"]
    assert set(g) >= {"requested", "applied", "intervened", "level", "margin", "certified"}
    assert g["intervened"] and g["requested"][0] == 0.9 and g["applied"][0] < 0.9
    assert np.array_equal(env.unwrapped.reference_applied, g["applied"])
    assert obs[-1] == np.float32(g["applied"][0])
    assert g["margin"] == pytest.approx(1.0 - g["level"])
    # the next step applies exactly r_hat_k: the env's transition with that reference
    base = env.unwrapped
    xt, r_hat = base.xt, base.reference_applied
    a = policy(cert)(obs)
    expected = base.loop.step(xt, np.clip(a.astype(np.float64), -1, 1), r_hat)
    env.step(a)
    assert np.allclose(base.xt, expected, rtol=0, atol=1e-12)


def test_fast_path_matches_governor(cert):
    """The wrapper's float fast path gives the governor's own answer, and r_hat = r when admissible."""
    env = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID, setpoint_change_prob=0.05), cert)
    gov = ReferenceGovernor(cert)
    xt0, r0 = start_in_set(cert, 3)
    obs, info = env.reset(seed=3, options={"x0": xt0[:2], "xi0": xt0[2:], "reference": r0})
    act = policy(cert)
    base = env.unwrapped
    fast = 0
    for _ in range(400):
        xt, req, prev = base.xt, base.reference_requested, env._prev
        obs, _, term, trunc, info = env.step(act(obs))
        g = info["governor"]
        ref = gov(base.xt, base.reference_requested, prev)
        assert np.array_equal(g["applied"], ref.applied) and g["intervened"] == ref.intervened
        assert g["certified"] and cert.level(base.xt, g["applied"]) <= 1.0
        assert np.array_equal(info["reference_applied"], base.reference_applied)
        assert obs[-1] == np.float32(g["applied"][0])
        if not g["intervened"]:
            fast += 1
            assert np.array_equal(g["applied"], base.reference_requested)
        del xt, req
        if term or trunc:
            break
    assert fast > 50


def test_set_requested_reference_is_governed(cert):
    env = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID), cert)
    env.reset(seed=0, options={"reference": np.array([0.0])})
    obs = env.set_requested_reference(np.array([-1.0]))
    assert env.last_result.requested[0] == -1.0
    assert obs[-1] == np.float32(env.unwrapped.reference_applied[0])


def test_mismatched_certificates_refused(cert):
    with pytest.raises(CertificateMismatchError, match="k_xi"):
        gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(k_xi=2.0), cert)
    with pytest.raises(CertificateMismatchError, match="input maps"):
        gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(observation="output_error"), cert)
    with pytest.raises(CertificateMismatchError, match="a_max"):
        gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(a_max=2.0), cert)
    with pytest.raises(CertificateMismatchError, match="plant B"):
        gym_nntrack.ReferenceGovernorWrapper(
            LinearTrackingEnv(plant=gym_nntrack.pendulum(input_gain="printed")), cert
        )
    with pytest.raises(CertificateMismatchError, match="hash"):
        gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(), cert, network=pendulum_network(g=0.1))
    with pytest.raises(CertificateMismatchError, match="saturates the plant input"):
        gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(u_max=0.05), cert)
    # the certified network itself, clipped or not, is accepted
    gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(), cert, network=cert.network)
    gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(), cert, network=pendulum_network(a_max=None))


def test_unsound_or_unverified_certificates_refused(cert):
    paper = gym_nntrack.certify(
        cert.network, theorem="reference-set", d=0.3, r_nom=0.0, k_xi=1.0, q_weight=100.0, sectors="paper"
    )
    assert paper.lmis_hold and not paper.certified  # the paper's sectors pass the LMIs, still refused
    with pytest.raises(ValueError, match="not certified|not sound"):
        ReferenceGovernor(paper)
    import dataclasses

    forged = dataclasses.replace(cert, P=cert.P * 1e-4, fingerprint="")
    with pytest.raises(gym_nntrack.CertificateError):
        ReferenceGovernor(forged)


def test_observation_wrapper_below_refused(cert):
    env = gym.wrappers.TransformObservation(gym.make(ENV_ID), lambda o: o, gym.make(ENV_ID).observation_space)
    with pytest.raises(ValueError, match="below the governor"):
        gym_nntrack.ReferenceGovernorWrapper(env, cert)


def test_pickle_and_gymnasium_vector_envs(cert):
    env = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID), cert)
    env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(env))
    assert np.array_equal(clone.unwrapped.xt, env.unwrapped.xt)

    def make():
        return gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID), cert)

    for vec in (gym.vector.SyncVectorEnv([make, make]), gym.vector.AsyncVectorEnv([make, make])):
        obs, info = vec.reset(seed=0)
        assert obs.shape == (2, 3) and "governor" in info
        for _ in range(3):
            obs, _, _, _, info = vec.step(np.zeros((2, 1), np.float32))
        assert np.all(info["governor"]["certified"] | ~info["governor"]["certified"])
        assert np.allclose(obs[:, -1], info["reference_applied"][:, 0].astype(np.float32))
        vec.close()


def test_sb3_vec_envs(cert):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    kwargs = {"certificate": cert}
    for cls in (DummyVecEnv, SubprocVecEnv):
        venv = make_vec_env(
            ENV_ID, n_envs=2, seed=0, vec_env_cls=cls,
            wrapper_class=gym_nntrack.ReferenceGovernorWrapper, wrapper_kwargs=kwargs,
        )  # fmt: skip
        obs = venv.reset()
        assert obs.shape == (2, 3)
        for _ in range(3):
            obs, _, _, infos = venv.step(np.zeros((2, 1), np.float32))
        assert all("governor" in i for i in infos)
        assert all(np.float32(i["reference_applied"][0]) == o[-1] for i, o in zip(infos, obs, strict=True))
        venv.close()


def test_vector_wrapper_matches_single_governor(cert):
    n = 6
    venv = VectorReferenceGovernorWrapper(
        LinearTrackingVectorEnv(num_envs=n, reference_range=(-1.0, 1.0), max_episode_steps=40), cert
    )
    gov = ReferenceGovernor(cert)
    obs, info = venv.reset(seed=3)
    base = venv.unwrapped
    prev = np.full((n, 1), np.nan)
    done = np.zeros(n, bool)
    net = cert.network
    ended = 0
    for _ in range(100):
        res = info["governor"]
        xt, req = base.xt, base.reference_requested
        assert np.allclose(obs[:, -1], res["applied"][:, 0].astype(np.float32))
        for i in range(n):
            p = None if (np.isnan(prev[i, 0])) else prev[i]
            single = gov(xt[i], req[i], p)
            assert single.certified == res["certified"][i]
            assert single.applied[0] == pytest.approx(res["applied"][i, 0], abs=1e-12)
        prev = res["applied"].copy()
        actions = net.forward(obs.astype(np.float64)).astype(np.float32)
        obs, _, term, trunc, info = venv.step(actions)
        prev[done] = np.nan  # those rows were reset inside this step (NEXT_STEP autoreset)
        done = term | trunc
        ended += int(done.sum())
        if trunc.any():
            assert np.all(info["governor"]["episode_steps"][trunc] == 40)
    assert ended > 0


# ------------------------------------------------------------------ issue 16 item 2 and issue 13
def _vector_at(cert, n: int, frac: float = 0.9) -> tuple[VectorReferenceGovernorWrapper, np.ndarray]:
    """A governed native vector env, every sub-env at ``xt*(frac r_max)`` with that request."""
    venv = VectorReferenceGovernorWrapper(LinearTrackingVectorEnv(num_envs=n), cert, network=cert.network)
    r0 = np.array([frac * cert.reference_range[1][0]])
    xs = cert.xt_star(r0)
    n_x = cert.plant.n_x
    obs, _ = venv.reset(seed=0, options={"x0": xs[:n_x], "xi0": xs[n_x:], "reference": r0})
    return venv, obs


def _levels(cert, venv) -> np.ndarray:
    base = venv.unwrapped
    return cert.level(base.xt, base.reference_applied)


@pytest.mark.parametrize("request_", [-1.0, -50.0])
def test_vector_set_requested_reference_is_projected(cert, request_):
    """From xt*(0.9 r_max) a request of -1 (or -50) must be projected, for all and per env."""
    n = 4
    venv, _ = _vector_at(cert, n)
    act = policy(cert)
    obs = venv.set_requested_reference(np.array([request_]))  # all sub-envs
    gov = ReferenceGovernor(cert)
    base = venv.unwrapped
    for i in range(n):
        single = gov(base.xt[i], np.array([request_]))  # the bound's answer: within its resolution
        assert abs(base.reference_applied[i, 0] - single.applied[0]) <= closeness(gov)
    assert np.all(base.reference_requested == request_)
    assert np.all(_levels(cert, venv) <= 1.0)
    obs = venv.set_requested_reference(np.array([[request_], [0.05]]), indices=[1, 3])  # per env
    assert base.reference_requested[:, 0].tolist() == [request_, request_, request_, 0.05]
    for _ in range(30):
        obs, *_ = venv.step(act(obs))
        assert np.all(_levels(cert, venv) <= 1.0)
    assert np.all(base.reference_applied[:3, 0] > cert.reference_range[0][0] - 1e-12)


def test_vector_env_access_never_bypasses_the_governor(cert):
    """call/set_attr through the wrapper and a request set on the inner env are all governed."""
    n = 3
    venv, obs = _vector_at(cert, n)
    act = policy(cert)
    venv.call("set_requested_reference", np.array([-1.0]))
    assert np.all(_levels(cert, venv) <= 1.0) and np.all(venv.unwrapped.reference_applied > -1.0)
    venv.set_attr("reference", np.array([-50.0]))
    assert np.all(_levels(cert, venv) <= 1.0) and np.all(venv.unwrapped.reference_applied > -1.0)
    with pytest.raises(AttributeError, match="set_requested_reference"):
        venv.call("set_applied_reference", np.array([-1.0]))
    # behind the wrapper's back: the inner env would apply -50 raw; the observed r_hat is kept
    obs = venv.set_requested_reference(np.array([0.0]))
    venv.env.set_requested_reference(np.array([-50.0]))
    obs, *_ = venv.step(act(obs))
    assert np.all(_levels(cert, venv) <= 1.0)
    assert np.all(venv.unwrapped.reference_applied > cert.reference_range[0][0] - 1e-12)
    assert np.all(venv.unwrapped.reference_requested == -50.0)
    kept = venv.unwrapped.reference_applied
    venv.env.set_requested_reference(np.array([-50.0]))  # applied = -50 on the env, raw
    venv.call("close")  # any other call: the governed references are put back
    assert np.array_equal(venv.unwrapped.reference_applied, kept)


def test_single_env_reference_set_behind_the_wrapper_is_governed(cert):
    env = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID), cert)
    r0 = np.array([0.9 * cert.reference_range[1][0]])
    xs = cert.xt_star(r0)
    obs, _ = env.reset(seed=0, options={"x0": xs[:2], "xi0": xs[2:], "reference": r0})
    env.unwrapped.set_requested_reference(np.array([-50.0]))  # raw on the env
    obs, *_, info = env.step(policy(cert)(obs))
    base = env.unwrapped
    assert cert.level(base.xt, base.reference_applied) <= 1.0
    assert info["governor"]["certified"]


def test_gymnasium_vector_envs_refused_with_a_clear_error(cert):
    def make():
        return gym.make(ENV_ID)

    vec = gym.vector.SyncVectorEnv([make, make])
    with pytest.raises(TypeError, match="wrap each sub-env in ReferenceGovernorWrapper"):
        VectorReferenceGovernorWrapper(vec, cert)
    vec.close()
    # the documented alternative: the single-env wrapper inside each sub-env
    vec = gym.make_vec(
        ENV_ID,
        2,
        vectorization_mode="sync",
        wrappers=[lambda e: gym_nntrack.ReferenceGovernorWrapper(e, cert)],
    )
    obs, info = vec.reset(seed=0, options={"reference": np.array([-1.0])})
    assert info["governor"]["intervened"].all()
    vec.close()


def test_vector_governor_never_leaves_the_certified_set(cert):
    """64 sub-envs, 200 steps of the certified network with setpoint jumps to [-1, 1] and extra
    requests through set_requested_reference: every (xt, r_applied) has the certificate's level
    <= 1 after every step (states started inside the set)."""
    n = 64
    venv = VectorReferenceGovernorWrapper(
        LinearTrackingVectorEnv(
            num_envs=n, reference_range=(-1.0, 1.0), setpoint_change_prob=0.05, x0_range=0.01
        ),
        cert,
        network=cert.network,
    )
    obs, info = venv.reset(seed=5, options={"reference": np.zeros(1)})
    act = policy(cert)
    rng = np.random.default_rng(5)
    for k in range(200):
        if k % 50 == 25:
            obs = venv.set_requested_reference(rng.uniform(-2.0, 2.0, (n, 1)))
        obs, _, term, trunc, info = venv.step(act(obs))
        assert not term.any()
        assert info["governor"]["certified"].all()
        assert np.all(_levels(cert, venv) <= 1.0), k
    assert info["governor"]["episode_interventions"].sum() > 0


@pytest.mark.parametrize("request_", [-1.0, 0.1, 0.9])
def test_float_path_gives_what_the_array_path_gives(cert, request_):
    """The wrapper's per-step path on Python floats (``env.float_view``, ``step_floats``) returns
    the observations, ``info["reference_applied"]`` and ``info["governor"]`` (values and types)
    of the governor's array call, step by step, and ``last_result`` agrees."""
    fast = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID, max_episode_steps=300), cert)
    slow = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID, max_episode_steps=300), cert)
    slow._fast = False
    assert fast._fast
    xt0, _ = start_in_set(cert, 2)
    opts = {"x0": xt0[:2], "xi0": xt0[2:], "reference": np.array([request_])}
    (o1, i1), (o2, i2) = fast.reset(seed=2, options=opts), slow.reset(seed=2, options=opts)
    act = policy(cert)
    for _ in range(300):
        assert np.array_equal(o1, o2)
        assert i1["reference_applied"].tolist() == i2["reference_applied"].tolist()
        g1, g2 = i1["governor"], i2["governor"]
        assert set(g1) == set(g2)
        for k in g1:
            v1, v2 = g1[k], g2[k]
            assert type(v1) is type(v2) or {type(v1), type(v2)} <= {bool, np.bool_}, k
            assert np.array_equal(v1, v2), (k, v1, v2)
        r1, r2 = fast.last_result, slow.last_result
        assert r1.applied.tolist() == r2.applied.tolist() and r1.level == r2.level
        assert r1.intervened == r2.intervened and r1.certified == r2.certified
        a = act(o1)
        (o1, _, t1, u1, i1), (o2, _, t2, u2, i2) = fast.step(a), slow.step(a)
        assert (t1, u1) == (t2, u2)
        if t1 or u1:
            break


def test_a_lane_that_does_not_settle_runs_once_per_step(cert):
    """When ``step_floats`` returns None because the lane did not settle the state, the wrapper's
    ``__call__`` decides by the other paths without running the lane a second time (review F6);
    the answer is still admissible."""
    env = gym_nntrack.ReferenceGovernorWrapper(gym.make(ENV_ID), cert)
    lane = env.governor.step
    calls = []

    def unsettled(*args):
        calls.append(args[1])
        return None

    lane._side = unsettled  # every request beyond an end: the lane gives up
    xt0, _ = start_in_set(cert, 4)
    obs, info = env.reset(seed=4, options={"x0": xt0[:2], "xi0": xt0[2:], "reference": np.array([-1.0])})
    act = policy(cert)
    for k in range(1, 6):
        obs, _, _, _, info = env.step(act(obs))
        assert len(calls) == k + 1  # the reset's step and one per step
        assert info["governor"]["certified"] and info["governor"]["intervened"]
        xt = env.unwrapped.xt
        assert cert.level(xt, info["reference_applied"]) <= 1.0
    direct = env.governor(xt, np.array([-1.0]), info["reference_applied"])  # no step_floats before
    assert len(calls) == 7 and direct.certified


def test_step_floats_checks_the_state_length(cert):
    gov = ReferenceGovernor(cert)
    with pytest.raises(ValueError, match="3 entries, got 4"):
        gov.step_floats([0.0, 0.0, 0.0, 0.0], 0.0)
    assert gov.step_floats([0.0, 0.0, float("nan")], 0.0) is None  # the caller's __call__ raises
    assert gov.step_floats([0.0, 0.0, 0.0], float("inf")) is None


class _Kicked(LinearTrackingEnv):
    """A subclass that disturbs its state after the base step (it sets ``_xt``, as
    ``TaskAttributes`` documents for subclasses): the wrapper must govern the kicked state."""

    def step(self, action):
        out = super().step(action)
        self._k += 1
        if self._k % 50 == 0:
            self._xt = self._xt + np.array([0.0, 0.6, 0.0])
        return out

    def reset(self, **kw):
        self._k = 0
        return super().reset(**kw)


class _Shifted(LinearTrackingEnv):
    """A subclass that overrides the state property: the wrapper reads it, not ``float_view``."""

    @property
    def xt(self):
        return super().xt + np.array([0.0, 0.3, 0.0])


def test_the_wrapper_governs_the_state_a_subclass_sets(cert):
    """The session-7 review: the float path read a float copy refreshed only in the base step,
    so a state set after it was governed stale (8 steps labelled certified at level up to 3.5)."""
    env = gym_nntrack.ReferenceGovernorWrapper(_Kicked(reference_range=(-1.0, 1.0)), cert)
    assert env._fast  # the float path is the one under test
    obs, info = env.reset(seed=0, options={"reference": np.array([-1.0]), "x0": np.zeros(2)})
    n_certified = 0
    for _ in range(400):
        a = cert.network.forward(np.asarray(obs, np.float64)).astype(np.float32)
        obs, _, term, trunc, info = env.step(a)
        if info["governor"]["certified"]:
            n_certified += 1
            assert float(cert.level(env.unwrapped.xt, info["reference_applied"])) <= 1.0
        if term or trunc:
            break
    assert n_certified > 100
    shifted = gym_nntrack.ReferenceGovernorWrapper(_Shifted(reference_range=(-1.0, 1.0)), cert)
    assert not shifted._fast


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_vector_wrapper_holds_a_diverged_row(cert, mode: str):
    """A sub-env whose state overflows ends (terminated) and, in NEXT_STEP mode, keeps its
    non-finite state until the next step: that row is held (not certified, level inf, its
    previous reference), the other rows are governed as without it, and the run goes on."""
    env = LinearTrackingVectorEnv(num_envs=4, reference_range=(-1.0, 1.0), x0_range=0.01, autoreset_mode=mode)
    transition, calls = env.task.transition, [0]

    def overflowing(*args, **kwargs):
        out = transition(*args, **kwargs)
        calls[0] += 1
        if calls[0] == 3:
            out[0][1, 0] = np.inf  # sub-env 1 diverges on the third step
        return out

    env.task.transition = overflowing
    venv = VectorReferenceGovernorWrapper(env, cert, network=cert.network)
    obs, _ = venv.reset(seed=0)
    held = False
    for _ in range(6):
        prev = venv._prev.copy()
        action = cert.network.forward(np.asarray(obs, np.float64)).astype(np.float32)
        obs, _, terminated, _, info = venv.step(action)
        xt = env.xt
        bad = ~np.isfinite(xt).all(axis=1)
        gi = info["governor"]
        if bad.any():
            held = True
            assert terminated[bad].all()
            assert not gi["certified"][bad].any() and np.isinf(gi["level"][bad]).all()
            assert np.array_equal(info["reference_applied"][bad], prev[bad])
            ref = venv.governor.batch(xt[~bad], env.reference_requested[~bad], prev[~bad])
            assert np.array_equal(info["reference_applied"][~bad], ref.applied)
            assert np.array_equal(gi["certified"][~bad], ref.certified)
        ok = gi["certified"]
        lv = [cert.level(x, r) for x, r in zip(xt[ok], info["reference_applied"][ok], strict=True)]
        assert all(v <= 1.0 for v in lv)
    assert held == (mode == "NextStep")


def test_complex_references_are_refused(cert):
    """A complex reference is refused with a one-line error at every entry point (numpy's
    float conversion would drop the imaginary part with only a warning); nothing changes."""
    z = np.array([0.1 + 0.5j])
    env = LinearTrackingEnv(reference_range=(-1.0, 1.0))
    env.reset(seed=0)
    wrapped = gym_nntrack.ReferenceGovernorWrapper(LinearTrackingEnv(reference_range=(-1.0, 1.0)), cert)
    wrapped.reset(seed=0)
    venv = LinearTrackingVectorEnv(num_envs=3, reference_range=(-1.0, 1.0))
    venv.reset(seed=0)
    vwrapped = VectorReferenceGovernorWrapper(
        LinearTrackingVectorEnv(num_envs=3, reference_range=(-1.0, 1.0)), cert
    )
    vwrapped.reset(seed=0)
    gov = ReferenceGovernor(cert)
    xt = np.zeros(cert.loop.n_xt)
    calls = [
        lambda: env.set_requested_reference(z),
        lambda: env.set_applied_reference(z),
        lambda: wrapped.set_requested_reference(z),
        lambda: venv.set_requested_reference(z),
        lambda: venv.set_applied_reference(z),
        lambda: vwrapped.set_requested_reference(z),
        lambda: gov(xt, z),
        lambda: gov.batch(np.stack([xt, xt]), np.stack([z, z])),
        lambda: gov.batch(np.stack([xt, xt]), np.zeros((2, 1)), previous=np.stack([z, z])),
        lambda: gov(xt, 0.0, previous=z),
    ]
    before = env.reference_requested.copy(), venv.reference_requested.copy()
    for call in calls:
        with pytest.raises(ValueError, match="must be real"):
            call()
    assert np.array_equal(env.reference_requested, before[0])
    assert np.array_equal(venv.reference_requested, before[1])
