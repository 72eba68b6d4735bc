"""Sweeps on Ray Tune: config validation, a 4-trial sweep, a failing trial, resume after a kill.

One local Ray (``num_cpus=2``) for the whole module (``ray_address``); the resume test drives a
second process against it through ``--address``. Without ray installed the Ray tests skip.
"""

from __future__ import annotations

import glob
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.sweep.config import SweepConfigError, parse_config, trial_from_dict
from agents.sweep.results import pareto_front, select_best
from agents.sweep.runner import TrialRecord

#: a trial of a few seconds: BC on a small MPC data set, 5 evaluation episodes
TINY = {
    "imitation": {"trajectories": 20, "steps": 50, "epochs": 60, "batch_size": 64},
    "evaluate": {"episodes": 5},
}
#: a trial of about a second (resume / failure tests: certification status irrelevant)
TINIER = {
    "imitation": {"trajectories": 4, "steps": 20, "epochs": 3, "horizon": 10},
    "evaluate": {"episodes": 2},
}
ARTIFACTS = ("model.zip", "network.npz", "cert_local.json", "cert_reference-set.json", "evaluation.json",
             "trial.json", "metrics.json")  # fmt: skip


# ------------------------------------------------------------------ config (no Ray)
def test_unknown_keys_are_named() -> None:
    with pytest.raises(SweepConfigError, match=r"^unknown key 'trial.imitation.epoch' \("):
        parse_config({"trial": {"imitation": {"epoch": 3}}})
    with pytest.raises(SweepConfigError, match="unknown key 'resource'"):
        parse_config({"resource": {}})
    with pytest.raises(SweepConfigError, match="unknown space key 'imitation.lr_'"):
        parse_config({"space": {"imitation.lr_": [1e-3]}})
    with pytest.raises(SweepConfigError, match="unknown distribution 'normal'"):
        parse_config({"space": {"imitation.lr": {"normal": [0, 1]}}})
    for bad in ({"trial": {"algo": "dqn"}}, {"trial": {"seed": "one"}}, {"search": {"mode": "bayes"}},
                {"trial": {"rl": {"bc_warm_start": True}}}, {"trial": {"net_arch": [0]}}):  # fmt: skip
        with pytest.raises(SweepConfigError) as info:
            parse_config(bad)
        assert "\n" not in str(info.value)


def test_config_values_and_overrides(tmp_path: Path) -> None:
    cfg = parse_config(
        {"name": "x", "storage": "out", "trial": {"net_arch": [8, 8], "certify": {"optimize_d": "union"}},
         "space": {"seed": [0, 1], "imitation.hidden_l2": {"loguniform": [1e-4, 1e-2]}}},
        base_dir=tmp_path,
    )  # fmt: skip
    assert cfg.storage == str(tmp_path / "out") and cfg.experiment_path == str(tmp_path / "out" / "x")
    assert cfg.trial.net_arch == (8, 8) and cfg.trial.certify.optimize_d == "union"
    t = trial_from_dict(cfg.trial.to_dict(), {"seed": 3, "imitation.hidden_l2": 0.01, "net_arch": [4]})
    assert (t.seed, t.imitation.hidden_l2, t.net_arch, t.certify.optimize_d) == (3, 0.01, (4,), "union")
    with pytest.raises(SweepConfigError, match="trial.activation"):
        trial_from_dict({}, {"activation": 1})


def test_load_config_yaml(tmp_path: Path) -> None:
    pytest.importorskip("yaml")
    from agents.sweep import load_config

    p = tmp_path / "s.yaml"
    p.write_text("name: a\ntrial:\n  algo: ppo\n  rl: {timesteps: 100, hyperparams: {n_steps: 64}}\n")
    cfg = load_config(p)
    assert cfg.trial.algo == "ppo" and cfg.trial.rl.hyperparams == {"n_steps": 64}
    p.write_text("trial: [1, 2\n")
    with pytest.raises(SweepConfigError, match="not valid YAML"):
        load_config(p)
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.yaml")


def test_documented_example_shows_the_defaults() -> None:
    """docs/sweep.yaml parses and shows every default (except name, storage and the example space)."""
    pytest.importorskip("yaml")
    from agents.sweep import load_config
    from agents.sweep.config import Resources, SearchSettings, SelectSettings, StopSettings, TrialConfig

    cfg = load_config(Path(__file__).parents[2] / "docs" / "sweep.yaml")
    assert cfg.trial == TrialConfig() and cfg.search == SearchSettings() and cfg.resources == Resources()
    assert cfg.stop == StopSettings() and cfg.select == SelectSettings()
    assert cfg.storage == os.path.expanduser("~/nntrack_sweeps") and set(cfg.space) == {
        "seed", "net_arch", "imitation.reference_l2"}  # fmt: skip


def test_pareto_and_best() -> None:
    pts = [(0.1, -10.0), (0.2, -20.0), (0.05, -30.0), (0.2, -10.0), (float("nan"), 0.0)]
    assert pareto_front(pts) == [3]
    recs = [TrialRecord(str(i), {}, {"mean_return": r, "certified": c}) for i, (r, c) in
            enumerate([(-5.0, False), (-7.0, True), (-6.0, True), (float("nan"), True)])]  # fmt: skip
    assert select_best(recs, "mean_return", "max", True).trial_id == "2"  # type: ignore[union-attr]
    assert select_best(recs, "mean_return", "max", False).trial_id == "0"  # type: ignore[union-attr]
    assert select_best(recs, "mean_return", "min", True).trial_id == "1"  # type: ignore[union-attr]
    assert select_best(recs[:1], "mean_return", "max", True) is None


def test_importing_the_package_and_the_sweep_config_does_not_import_ray() -> None:
    code = "import sys, gym_nntrack, agents, agents.sweep, agents.sweep.cli; assert 'ray' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_rl_trial_through_the_adapter(tmp_path: Path) -> None:
    """A PPO trial warm-started from BC runs without Ray: train_rl -> export -> certify -> evaluate."""
    from stable_baselines3 import PPO

    from agents.sweep.trial import run_trial

    hp = {"n_steps": 128, "batch_size": 64, "n_epochs": 1}
    over = {
        "algo": "ppo",
        "rl.timesteps": 256,
        "rl.n_envs": 1,
        "rl.hyperparams": hp,
        "rl.bc_warm_start": True,
    }
    cfg = trial_from_dict(TINIER, over)
    m = run_trial(cfg, str(tmp_path / "t"))
    for name in ARTIFACTS:
        assert (tmp_path / "t" / name).is_file(), name
    model = PPO.load(tmp_path / "t" / "model.zip", device="cpu")
    assert model.num_timesteps >= 256 and model.n_steps == 128 and model.n_envs == 1
    assert list(model.policy.net_arch["pi"]) == [5, 5]  # the trial's net_arch, not the file's [16, 16]
    assert m["bc_samples"] == 4 * 20 and m["thm2_status"] in ("certified", "infeasible", "not_certified")
    assert json.loads((tmp_path / "t" / "trial.json").read_text())["algo"] == "ppo"
    _check_accounting(m)


def _check_accounting(m: dict[str, Any]) -> None:
    """A trial's time accounting: every stage reported, the stages add up to the trial's CPU."""
    from agents.sweep.trial import STAGES

    stages = sum(m[f"{st}_cpu_s"] for st in STAGES)
    assert all(m[f"{st}_s"] >= 0 and m[f"{st}_cpu_s"] >= 0 for st in STAGES)
    assert stages <= m["cpu_s"] + 1e-6 and m["cpu_s"] - stages < 0.5, (stages, m["cpu_s"])
    assert m["cpu_s"] <= m["process_cpu_s"] + 1e-6 and m["ended_at"] - m["started_at"] == m["wall_s"]
    assert m["torch_threads"] >= 1 and m["blas_threads"] >= 1
    assert m["process_cpu_before_s"] >= 0


@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), max_size=30))
def test_pareto_front_property(pts: list[tuple[float, float]]) -> None:
    """Front points are not dominated; every other point is dominated by a front point."""

    def dominates(p: tuple[float, float], q: tuple[float, float]) -> bool:
        return p[0] >= q[0] and p[1] >= q[1] and p != q

    front = pareto_front(pts)
    for i in front:
        assert not any(dominates(q, pts[i]) for q in pts)
    for i in set(range(len(pts))) - set(front):
        assert any(dominates(pts[j], pts[i]) for j in front)


# ------------------------------------------------------------------ Ray
@pytest.fixture(scope="module")
def ray_address() -> Any:
    """One local Ray with 2 CPUs for the module; yields its address for other drivers."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("yaml")
    ctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ctx.address_info["address"]
    ray.shutdown()


def _cfg(tmp_path: Path, name: str, trial: dict[str, Any], space: dict[str, Any], **extra: Any) -> Any:
    return parse_config({"name": name, "storage": str(tmp_path), "trial": trial, "space": space,
                         "resources": {"cpus_per_trial": 1}, **extra})  # fmt: skip


def _idle_ray_workers() -> set[int]:
    """Pids of this process's idle Ray workers (``ray::IDLE``, the prestarted ones), from /proc."""
    parent, idle = {}, set()
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        parent[int(entry)] = int(stat[stat.rindex(")") + 2 :].split()[1])
        if cmd.startswith(b"ray::IDLE"):
            idle.add(int(entry))

    def mine(pid: int) -> bool:
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == os.getpid():
                return True
        return False

    return {pid for pid in idle if mine(pid)}


def test_tune_actors_get_the_jobs_runtime_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Inside :func:`_prestarted_workers` Tune registers its actor without its own runtime_env."""
    pytest.importorskip("ray")
    from ray.tune.execution.class_cache import DEFAULT_ENV_VARS, ENV_VARS_TO_PROPAGATE, _ActorClassCache

    from agents.sweep.runner import _prestarted_workers

    for name in ENV_VARS_TO_PROPAGATE:  # set ones (AWS keys, ...) would reach the actor's env anyway
        monkeypatch.delenv(name, raising=False)

    before = dict(DEFAULT_ENV_VARS)
    assert before == {"PL_DISABLE_FORK": "1"}  # what Tune 2.61 sets; this test follows a change
    with _prestarted_workers():
        assert _ActorClassCache().get(type("A", (), {}))._default_options["runtime_env"] == {}
    assert DEFAULT_ENV_VARS == before
    assert _ActorClassCache().get(type("B", (), {}))._default_options["runtime_env"] == {"env_vars": before}


def test_four_trial_sweep(ray_address: str, tmp_path: Path) -> None:
    from agents.sweep import run
    from gym_nntrack import Certificate, Network

    cfg = _cfg(tmp_path, "four", TINY, {"seed": [1, 2], "net_arch": [[5, 5], [4, 4]]},
               select={"require_certified": False})  # fmt: skip
    prestarted = _idle_ray_workers()  # Ray prestarts num_cpus = 2 workers; no test used them yet
    res = run(cfg)
    assert len(res.trials) == 4 and all(t.status == "ok" for t in res.trials), [t.error for t in res.trials]
    assert {(t.params["seed"], tuple(t.params["net_arch"])) for t in res.trials} == {
        (1, (5, 5)), (1, (4, 4)), (2, (5, 5)), (2, (4, 4))}  # fmt: skip
    n_certified = 0
    for t in res.trials:
        assert t.artifacts.startswith(str(tmp_path / "four" / t.trial_id))
        for name in ARTIFACTS:
            assert os.path.isfile(os.path.join(t.artifacts, name)), name
        net = Network.load(os.path.join(t.artifacts, "network.npz"))
        assert net.sha256() == t.metrics["network_sha256"]
        assert list(net.weights[0].shape) == [t.params["net_arch"][0], 3]
        for theorem, key in (("local", "thm2_status"), ("reference-set", "thm3_status")):
            cert = Certificate.load(
                os.path.join(t.artifacts, f"cert_{theorem}.json")
            )  # re-verifies if certified
            assert cert.status == t.metrics[key] and cert.network_sha256 == net.sha256()
            if cert.certified:
                cert.verify()
                n_certified += 1
        ev = json.loads(Path(t.artifacts, "evaluation.json").read_text())
        assert ev["plain"]["episodes"] == 5 and ev["plain"]["mean_return"] == t.metrics["mean_return"]
        assert ("governor" in ev) == (t.metrics["thm3_status"] == "certified")
        assert t.metrics["torch_threads"] == 1
        _check_accounting(t.metrics)
        assert not glob.glob(os.path.join(t.path, "events.out.tfevents*"))  # no TensorBoard logger
        assert os.path.isfile(os.path.join(t.path, "progress.csv"))
    # reuse_actors: at most 2 worker processes, each imports the trial's modules in its first trial only
    by_pid: dict[int, list[dict[str, Any]]] = {}
    for t in res.trials:
        by_pid.setdefault(t.metrics["pid"], []).append(t.metrics)
    assert len(by_pid) <= 2 and max(len(ms) for ms in by_pid.values()) >= 2, sorted(by_pid)
    # the trials ran in the workers Ray prestarted, not in new processes (_prestarted_workers)
    assert len(prestarted) >= 2 and set(by_pid) <= prestarted, (sorted(by_pid), sorted(prestarted))
    for ms in by_pid.values():
        first, *later = sorted(ms, key=lambda m: m["started_at"])
        assert all(m["import_s"] < 0.1 < first["import_s"] for m in later), [m["import_s"] for m in ms]
    assert n_certified >= 1, "no certificate to verify: the tiny budget certifies nothing"
    assert res.best is not None and res.best.metrics["mean_return"] == max(
        t.metrics["mean_return"] for t in res.trials
    )
    marks = [res.marks[k] for k in ("started", "fit_started", "fit_ended", "ended")]
    assert marks == sorted(marks) and marks[1] <= min(t.metrics["started_at"] for t in res.trials)
    text = Path(res.table_path).read_text()
    assert f"*  {res.best.trial_id}" in text and "4 trials: 4 ok" in text
    assert os.path.getsize(res.figure_path) > 1000 and len(Path(res.csv_path).read_text().splitlines()) == 5


def test_failing_trial_is_reported_and_the_sweep_goes_on(
    ray_address: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import yaml

    from agents.sweep.__main__ import main

    space = {"activation": ["softsign", "tanh"]}
    spec = {"name": "fail", "storage": str(tmp_path), "trial": TINIER, "space": space,
            "resources": {"cpus_per_trial": 1, "max_concurrent_trials": 1}}  # fmt: skip
    (tmp_path / "fail.yaml").write_text(yaml.safe_dump(spec))
    capsys.readouterr()
    assert main([str(tmp_path / "fail.yaml"), "--no-figure"]) == 1  # the command: exit 1, a trial failed
    out = capsys.readouterr().out
    failed = [ln for ln in out.splitlines() if ln.startswith("failed: ")]
    assert len(failed) == 1 and "activation must be one of" in failed[0]
    assert "2 trials: 1 ok, 1 failed" in out
    rows = {
        re.search(r"\w{5}_\d{5}", ln).group(0): ln for ln in out.splitlines() if re.match(r"[* ] +\w{5}_", ln)
    }
    ok = [tid for tid, ln in rows.items() if " ok " in ln]
    assert len(rows) == 2 and len(ok) == 1
    assert (tmp_path / "fail" / ok[0] / "checkpoint_000000" / "network.npz").is_file()


def test_search_objective_only_for_qualifying_trials() -> None:
    from agents.sweep.config import SelectSettings
    from agents.sweep.runner import OBJECTIVE, search_objective

    sel = SelectSettings(metric="thm3_range", mode="max", require_certified=True)
    assert search_objective({"thm3_range": 0.7, "certified": True}, sel) == {OBJECTIVE: 0.7}
    assert search_objective({"thm3_range": 0.7, "certified": False}, sel) == {}
    assert search_objective({"thm3_range": float("nan"), "certified": True}, sel) == {}
    assert search_objective({"certified": True}, sel) == {}
    loose = SelectSettings(metric="mean_return", require_certified=False)
    assert search_objective({"mean_return": 12.0, "certified": False}, loose) == {OBJECTIVE: 12.0}
    assert parse_config({"search": {"mode": "optuna", "num_samples": 3}}).search.mode == "optuna"


def test_optuna_search(ray_address: str, tmp_path: Path) -> None:
    pytest.importorskip("optuna")
    from agents.sweep import run
    from agents.sweep.runner import OBJECTIVE

    space = {"imitation.lr": {"loguniform": [1e-3, 3e-2]}, "seed": [0, 1]}
    cfg = _cfg(tmp_path, "optuna", TINIER, space, search={"mode": "optuna", "num_samples": 3, "seed": 1},
               select={"require_certified": False},
               resources={"cpus_per_trial": 1, "max_concurrent_trials": 1})  # fmt: skip
    res = run(cfg, figure=False)
    assert len(res.trials) == 3 and all(t.status == "ok" for t in res.trials), [t.error for t in res.trials]
    lrs = [t.params["imitation.lr"] for t in res.trials]
    assert all(1e-3 <= lr <= 3e-2 for lr in lrs) and len(set(lrs)) == 3
    assert all(t.params["seed"] in (0, 1) for t in res.trials)
    for t in res.trials:  # the searcher saw the selected metric of every trial
        assert t.metrics[OBJECTIVE] == t.metrics["mean_return"]


def test_cli_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("yaml")
    from agents.sweep.__main__ import main

    (tmp_path / "bad.yaml").write_text("trial:\n  imitation: {epochz: 3}\n")
    assert main([str(tmp_path / "bad.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown key 'trial.imitation.epochz'" in err
    assert main([str(tmp_path / "missing.yaml")]) == 2
    with pytest.raises(SystemExit) as info:  # argparse: one line too
        main([str(tmp_path / "bad.yaml"), "--bogus"])
    assert info.value.code == 2
    assert capsys.readouterr().err.strip().count("\n") == 1  # the missing file's line + argparse's


def test_time_budget_stops_the_sweep(ray_address: str, tmp_path: Path) -> None:
    from agents.sweep import run

    cfg = _cfg(tmp_path, "budget", TINIER, {"seed": [0, 1, 2]}, stop={"time_budget_s": 2},
               resources={"cpus_per_trial": 1, "max_concurrent_trials": 1})  # fmt: skip
    res = run(cfg, figure=False)
    # one at a time: Tune generates a configuration when a slot frees, so some never start
    assert len(res.trials) + res.never_started == 3 and not res.complete
    assert {t.status for t in res.trials} <= {"ok", "not_run"}
    assert all(t.params["seed"] in (0, 1, 2) for t in res.trials)
    n_not_run = sum(t.status == "not_run" for t in res.trials)
    assert res.never_started + n_not_run >= 1
    text = Path(res.table_path).read_text()
    assert f"{n_not_run} not run" in text and (
        res.never_started == 0 or "never started (time budget)" in text
    )


def _finished(exp: Path) -> dict[str, float]:
    """Trial id -> ``started_at`` of every trial whose artifacts are persisted."""
    out = {}
    for f in glob.glob(str(exp / "*" / "checkpoint_*" / "metrics.json")):
        out[Path(f).parent.parent.name] = json.loads(Path(f).read_text())["started_at"]
    return out


def test_resume_after_killing_the_driver(ray_address: str, tmp_path: Path) -> None:
    import yaml

    from agents.sweep import run

    spec = {"name": "resume", "storage": str(tmp_path), "trial": TINIER, "space": {"seed": [0, 1, 2, 3]},
            "resources": {"cpus_per_trial": 1, "max_concurrent_trials": 1}}  # fmt: skip
    path = tmp_path / "resume.yaml"
    path.write_text(yaml.safe_dump(spec))
    exp = tmp_path / "resume"
    env = {**os.environ, "RAY_ADDRESS": ""}
    cmd = [sys.executable, "-m", "agents.sweep", str(path), "--address", ray_address, "--no-figure"]
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 300  # a loaded machine: the first trial imports torch, SB3, cvxpy
        while not _finished(exp) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert proc.poll() is None, f"driver ended before the kill: {proc.stderr.read().decode()[-2000:]}"  # type: ignore[union-attr]
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    before = _finished(exp)
    assert 1 <= len(before) < 4, f"kill not mid-sweep: {len(before)} finished"
    res = run(parse_config(spec), resume=True, figure=False)
    assert sorted(t.params["seed"] for t in res.trials) == [0, 1, 2, 3]
    assert all(t.status == "ok" for t in res.trials), [t.error for t in res.trials]
    after = _finished(exp)
    assert set(after) == {t.trial_id for t in res.trials}
    for tid, started in before.items():  # finished before the kill: kept, not trained again
        assert after[tid] == started
    for t in res.trials:
        assert len(glob.glob(str(exp / t.trial_id / "checkpoint_*"))) == 1
        assert t.metrics["started_at"] == after[t.trial_id]
    with pytest.raises(SweepConfigError, match="already holds a sweep"):
        run(parse_config(spec))
    changed = {**spec, "trial": {**TINIER, "seed": 7}}
    with pytest.raises(SweepConfigError, match="'trial.seed' differs"):
        run(parse_config(changed), resume=True)
