"""Safe model loading (issue 16 item 3): a payload in a model or VecNormalize file never runs
without ``--trust-model``; standard models load to the same exported network either way."""

from __future__ import annotations

import base64
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.export import export_model, load_model, load_vecnormalize
from agents.safe_load import LoadedModel, UntrustedModelError
from gym_nntrack.cli import main


class _Payload:
    """Unpickling this creates the marker file (harmless stand-in for arbitrary code)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return (open, (str(self.marker), "w"))


def _ppo_zip(path: Path) -> Path:
    import stable_baselines3 as sb3

    from agents.rl import make_env, policy_kwargs

    model = sb3.PPO(
        "MlpPolicy", make_env("state"), device="cpu", seed=0, policy_kwargs=policy_kwargs("ppo", [5, 5])
    )
    model.save(path)
    return path


def _vecnormalize(path: Path) -> Path:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.rl import make_env

    vn = VecNormalize(DummyVecEnv([lambda: make_env("state")]), clip_obs=3.0)
    vn.obs_rms.mean = np.array([0.1, -0.2, 0.3])
    vn.obs_rms.var = np.array([2.0, 0.5, 1.5])
    vn.save(path)
    return path


def _with_data(src: Path, dst: Path, edit: Any) -> Path:
    """Copy of the model zip ``src`` with its ``data`` JSON changed by ``edit(data)``."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            blob = zin.read(item.filename)
            if item.filename == "data":
                data = json.loads(blob)
                edit(data)
                blob = json.dumps(data).encode()
            zout.writestr(item, blob)
    return dst


def _payload_b64(marker: Path) -> str:
    return base64.b64encode(pickle.dumps(_Payload(marker))).decode()


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("models")
    ppo = _ppo_zip(root / "ppo.zip")
    marker = root / "PWNED"

    def poison(data: dict[str, Any]) -> None:  # every pickled entry carries the payload
        for val in data.values():
            if isinstance(val, dict) and ":serialized:" in val:
                val[":serialized:"] = _payload_b64(marker)

    def custom(data: dict[str, Any]) -> None:  # a custom policy class: needs its code
        data["policy_class"]["__module__"] = "evil.policies"
        data["policy_class"][":serialized:"] = _payload_b64(marker)

    evil_vn = root / "evil_vn.pkl"
    evil_vn.write_bytes(pickle.dumps(_Payload(marker)))
    return {
        "ppo": ppo,
        "vn": _vecnormalize(root / "vn.pkl"),
        "poisoned": _with_data(ppo, root / "poisoned.zip", poison),
        "custom": _with_data(ppo, root / "custom.zip", custom),
        "evil_vn": evil_vn,
        "marker": marker,
    }


def test_standard_model_loads_without_unpickling_and_matches_sb3(models: dict[str, Path]) -> None:
    safe = load_model(models["ppo"])
    assert isinstance(safe, LoadedModel) and safe.algorithm == "ppo"
    trusted = load_model(models["ppo"], trust=True)
    obs = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    np.testing.assert_array_equal(
        safe.predict(obs, deterministic=True)[0], trusted.predict(obs, deterministic=True)[0]
    )
    a = export_model(models["ppo"], vecnormalize=models["vn"])
    b = export_model(models["ppo"], vecnormalize=models["vn"], trust=True)
    assert a == b


def test_vecnormalize_statistics_read_safely(models: dict[str, Path]) -> None:
    vn = load_vecnormalize(models["vn"])
    np.testing.assert_array_equal(vn.obs_rms.mean, [0.1, -0.2, 0.3])
    np.testing.assert_array_equal(vn.obs_rms.var, [2.0, 0.5, 1.5])
    assert vn.clip_obs == 3.0 and vn.norm_obs is True


def test_poisoned_model_never_executes_without_trust(models: dict[str, Path], tmp_path: Path) -> None:
    marker = models["marker"]
    marker.unlink(missing_ok=True)
    out = tmp_path / "net.npz"
    # the poisoned entries are never unpickled: the standard policy loads from JSON + weights
    assert main(["export", str(models["poisoned"]), "-o", str(out)]) == 0
    assert main(["evaluate", str(models["poisoned"]), "--episodes", "1"]) == 0
    assert not marker.exists()
    assert Network_equal(out, models["ppo"])


def Network_equal(npz: Path, model: Path) -> bool:  # noqa: N802 - reads as a predicate
    from gym_nntrack.model.network import Network

    return Network.load(npz) == export_model(model)


def test_custom_policy_needs_trust_and_says_so(
    models: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = models["marker"]
    marker.unlink(missing_ok=True)
    out = tmp_path / "net.npz"
    for argv in (["export", str(models["custom"]), "-o", str(out)], ["evaluate", str(models["custom"])]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "--trust-model" in err and len(err.strip().splitlines()) == 1
        assert not marker.exists() and not out.exists()
    with pytest.raises(UntrustedModelError):
        load_model(models["custom"])


def test_vecnormalize_payload_refused_without_trust(
    models: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = models["marker"]
    marker.unlink(missing_ok=True)
    out = tmp_path / "net.npz"
    argv = ["export", str(models["ppo"]), "-o", str(out), "--vecnormalize", str(models["evil_vn"])]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "io.open" in err and "--trust-model" in err
    assert not marker.exists() and not out.exists()


def test_trust_model_does_run_the_payload(models: dict[str, Path], tmp_path: Path) -> None:
    """The flag is the only way in: with it, SB3's unpickling runs (so the tests above can fail)."""
    marker = models["marker"]
    marker.unlink(missing_ok=True)
    with pytest.raises(Exception):  # noqa: B017 - whatever SB3 makes of the payload's result
        load_model(models["poisoned"], trust=True)
    assert marker.exists()
    marker.unlink()


def test_trust_model_in_help(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in ("export", "evaluate"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        assert "--trust-model" in capsys.readouterr().out


@pytest.fixture(scope="module")
def privileged_sac(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from agents.rl import TrainConfig, train

    model = train(TrainConfig(algo="sac", total_timesteps=50, hyperparams={"learning_starts": 10}))
    path = tmp_path_factory.mktemp("priv") / "sac.zip"
    model.save(path)
    return path


def test_privileged_model_loads_without_trust_and_matches_sb3(privileged_sac: Path) -> None:
    """The privileged-critic SAC (agents.policies) is rebuilt without unpickling; its actor
    acts on ``[x, r]`` and equals SB3's trusted load on full and actor-only observations."""
    from agents.policies import PrivilegedSACPolicy

    safe = load_model(privileged_sac)
    trusted = load_model(privileged_sac, trust=True)
    assert isinstance(safe, LoadedModel) and isinstance(safe.policy, PrivilegedSACPolicy)
    assert safe.observation_space.shape == (3,) and trusted.observation_space.shape == (4,)
    obs = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    for o in (obs, obs[:, :3]):
        np.testing.assert_array_equal(
            safe.predict(o, deterministic=True)[0], trusted.predict(o, deterministic=True)[0]
        )
    assert export_model(privileged_sac) == export_model(privileged_sac, trust=True)


def test_privileged_model_tampered_is_refused(
    privileged_sac: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def other_class(data: dict[str, Any]) -> None:  # same module, a class that is not ours
        data["policy_class"]["__init__"] = "<function Evil.__init__ at 0x0>"

    def no_dim(data: dict[str, Any]) -> None:  # our class without its actor input size
        del data["policy_kwargs"]["actor_obs_dim"]

    for edit in (other_class, no_dim):
        bad = _with_data(privileged_sac, tmp_path / f"{edit.__name__}.zip", edit)
        with pytest.raises(UntrustedModelError):
            load_model(bad)
        assert main(["evaluate", str(bad), "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert "--trust-model" in err and len(err.strip().splitlines()) == 1
