"""``nntrack train imitation --certified`` end to end (small budget)."""

from __future__ import annotations

from pathlib import Path

import pytest

from gym_nntrack import Certificate, Network
from gym_nntrack.cli import main

SMALL = ["--trajectories", "16", "--steps", "60", "--no-progress", "--init-network", "default"]


def test_certified_imitation_writes_verified_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, net, ck = tmp_path / "bc.zip", tmp_path / "net.npz", tmp_path / "ck"
    ck.mkdir()
    rc = main(["train", "imitation", "--certified", "-o", str(out), "--network", str(net), "--epochs", "20",
               "--checkpoint-dir", str(ck), *SMALL])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "accepted" in text and out.exists()
    for npz in [tmp_path / "bc.npz", net, *sorted(ck.glob("*.npz"))]:
        cert = Certificate.load(str(npz)[:-4] + ".cert.json")
        assert cert.certified and cert.theorem == "reference-set"
        assert cert.network_sha256 == Network.load(npz).sha256()
    from agents.export import export_model

    assert export_model(out).sha256() == Network.load(net).sha256()  # the model is the certified policy


def test_unreachable_target_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bc.zip"
    rc = main(["train", "imitation", "--certified", "-o", str(out), "--epochs", "5", "--target-range", "50",
               *SMALL])  # fmt: skip
    assert rc == 1
    assert "NOT met" in capsys.readouterr().out
    assert Certificate.load(str(tmp_path / "bc.cert.json")).certified  # the best certified one is kept


def test_bad_input_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "bc.zip")
    assert main(["train", "imitation", "--certified", "-o", out, "--dagger-rounds", "2", *SMALL]) == 2
    assert "DAgger" in capsys.readouterr().err
    assert main(["train", "imitation", "--certified", "-o", out, "--theorem", "local", "--target-range", "1",
                 *SMALL]) == 2  # fmt: skip
    assert "target range" in capsys.readouterr().err
    assert not (tmp_path / "bc.zip").exists()


def test_rl_callback_for_the_rl_command() -> None:
    from agents.certified.callback import CertifiedCallback
    from agents.certified.cli import rl_callback
    from gym_nntrack.cli import UsageError

    cb = rl_callback("reference-set", 0.345, "range", 1.0, save_freq=1000)
    assert isinstance(cb, CertifiedCallback) and cb.cfg.target_range == 1.0 and cb.penalty_cfg is None
    assert cb.carry.enabled and cb.cfg.eps == pytest.approx(1e-2)  # carried checks, solved with a margin
    assert rl_callback(penalty=True).penalty_cfg is not None
    with pytest.raises(UsageError, match="target range"):
        rl_callback("local", target_range=1.0)
    with pytest.raises(UsageError, match="does not exist"):
        rl_callback(out_dir="/nonexistent/dir")


def test_a_stale_model_zip_is_never_claimed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """When the certified (best) policy is not the model's final one, ``OUT.zip`` is not this run's:
    an old file there is kept, but not reported as written, and named as not the certified policy."""
    from types import SimpleNamespace

    from agents.cli import _save_certified
    from gym_nntrack import certify, default_network

    best = default_network()
    cert = certify(best, theorem="reference-set")
    final = Network(weights=[w * 0.5 for w in best.weights], biases=best.biases, activations=best.activations,
                    Hx=best.Hx, Hr=best.Hr)  # fmt: skip
    cb = SimpleNamespace(init_message="", result=lambda: (best, cert, "target NOT met: best kept"),
                         updater=SimpleNamespace(export=lambda: final), target_met=False)  # fmt: skip
    out = tmp_path / "m.zip"
    out.write_text("an earlier run")
    capsys.readouterr()
    assert _save_certified(cb, None, str(out)) == (1, False)
    printed = capsys.readouterr()
    assert str(out) not in printed.out and "earlier run" in printed.err
    assert out.read_text() == "an earlier run"
    written = Certificate.load(tmp_path / "m.cert.json")
    assert written.network_sha256 == Network.load(tmp_path / "m.npz").sha256() == best.sha256()


def test_structured_certified_imitation_reaches_its_target(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--structure``: the error-coordinate recipe from its own certified start; the written
    network's Thm 3 half-range (re-certified with the plain trace objective) meets the target."""
    from agents.certified.updates import CertifyConfig, certify_network, half_range

    out = tmp_path / "bc.zip"
    small = SMALL[:-2]  # no --init-network: the structure writes its own start
    rc = main(["train", "imitation", "--certified", "--structure", "--target-range", "0.5", "-o", str(out),
               "--epochs", "10", *small])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0, text
    net = Network.load(tmp_path / "bc.npz")
    cert = Certificate.load(str(tmp_path / "bc.cert.json"))
    assert cert.certified and cert.network_sha256 == net.sha256()
    trace = certify_network(net, CertifyConfig(theorem="reference-set", d=0.345, objective="trace"))
    assert trace.certified and half_range(trace) >= 0.5


def test_structure_needs_its_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "bc.zip")
    small = SMALL[:-2]
    assert main(["train", "imitation", "--structure", "-o", out, *small]) == 2
    assert "--certified" in capsys.readouterr().err
    assert main(["train", "imitation", "--certified", "--structure", "-o", out, *small]) == 2
    assert "--target-range" in capsys.readouterr().err
    assert main(["train", "imitation", "--certified", "--structure", "--target-range", "1", "-o", out,
                 *SMALL]) == 2  # fmt: skip
    assert "--init-network" in capsys.readouterr().err
    assert not (tmp_path / "bc.zip").exists()
