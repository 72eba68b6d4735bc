"""``nntrack certify`` / ``nntrack verify``: exit codes, JSON output, clear one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _certify_nets import coupled_pendulums, saturated_net

from gym_nntrack import Network, certify
from gym_nntrack.cli import main
from gym_nntrack.model.plant import pendulum

AUTHORS = str(Path(__file__).parent / "data" / "authors_2x5_tanh_biasfree.npz")


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_certify_and_verify_round_trip(tmp_path, capsys) -> None:
    cert = tmp_path / "c.json"
    code, out, err = run(capsys, "certify", AUTHORS, "--no-integrator", "--d", "0.345", "-o", str(cert))
    assert code == 0, err
    assert "certified" in out and cert.exists()
    code, out, _ = run(capsys, "verify", str(cert))
    assert code == 0 and "verified" in out
    data = json.loads(cert.read_text())
    data["P"][0][1] *= 1.01
    data["P"][1][0] *= 1.01
    tampered = tmp_path / "t.json"
    tampered.write_text(json.dumps(data))
    code, out, _ = run(capsys, "verify", str(tampered))
    assert code == 1 and "NOT VERIFIED" in out


def test_json_output_is_one_object(tmp_path, capsys) -> None:
    net = tmp_path / "net.npz"
    saturated_net().save(net)
    code, out, _ = run(capsys, "certify", str(net), "--theorem", "reference-set", "--k-xi", "0.768", "--json")
    obj = json.loads(out)  # exactly one JSON object and nothing else
    assert isinstance(obj, dict) and out.count("\n") == 1
    assert code == (0 if obj["status"] == "certified" else 1)
    for key in ("status", "theorem", "P", "Q", "lambda", "d", "r_nom", "reference_range", "network_sha256"):
        assert key in obj
    assert obj["theorem"] == "reference-set" and obj["sectors"] == "sound"


def test_not_certified_exit_1(capsys) -> None:
    code, out, _ = run(capsys, "certify", AUTHORS, "--theorem", "global")
    assert code == 1 and "infeasible" in out


def test_optimize_d_and_plant_file(tmp_path, capsys) -> None:
    p = pendulum()
    plant = tmp_path / "plant.npz"
    np.savez(plant, A=p.A, B=p.B, C=p.C, Ts=p.Ts)
    code, out, err = run(capsys, "certify", AUTHORS, "--no-integrator", "--optimize-d", "--plant", str(plant))
    assert code == 0, err
    assert "d search (volume): gain" in out and "state volume (ellipsoid E_P)" in out


def test_mimo_k_xi_matrix_and_union_score(tmp_path, capsys) -> None:
    """``--k-xi`` as a row-major matrix for a 2-output plant: the same certificate as the API."""
    plant, Kx, kxi = coupled_pendulums()
    plant_file, net_file = tmp_path / "plant.npz", tmp_path / "net.npz"
    np.savez(plant_file, A=plant.A, B=plant.B, C=plant.C, Ts=plant.Ts)
    net = Network((-Kx / 2.0, 2.0 * np.eye(2)), (np.zeros(2), np.zeros(2)))
    net.save(net_file)
    ref = certify(net, theorem="reference-set", d=0.3, plant=plant, k_xi=kxi, objective="range")
    assert ref.certified, ref.reason
    argv = ["certify", str(net_file), "--plant", str(plant_file), "--theorem", "reference-set"]
    argv += ["--d", "0.3", "--objective", "range", "--json", "--k-xi", *map(str, kxi.ravel())]
    code, out, err = run(capsys, *argv)
    assert code == 0, err
    data = json.loads(out)
    np.testing.assert_array_equal(np.array(data["k_xi"]), kxi)
    assert data["trace_P"] == pytest.approx(ref.trace_P, rel=1e-9)
    code, out, err = run(capsys, *argv[:-5], "--k-xi", *map(str, np.diag(kxi)))  # a diagonal
    assert code == 0, err
    np.testing.assert_array_equal(np.array(json.loads(out)["k_xi"]), np.diag(np.diag(kxi)))
    code, _, err = run(capsys, *argv[:-5], "--k-xi", "1", "2", "3")
    assert code == 2 and "--k-xi takes 1, 2 (diagonal) or 4 (matrix) values" in err
    code, out, err = run(capsys, "certify", "default", "--theorem", "reference-set", "--optimize-d", "union")
    assert code == 0, err
    assert "d search (union): gain" in out and "union of the ellipses" in out


def test_optimize_d_from_an_uncertified_start(capsys) -> None:
    """The authors' tracking net: Thm 3 fails at d = 0.345; the search certifies and says the
    gain over the start is not defined."""
    code, out, err = run(capsys, "certify", AUTHORS, "--theorem", "reference-set", "--optimize-d")
    assert code == 0, err
    assert "gain n/a (the start d is not certified)" in out and "Traceback" not in err


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["certify", "/nonexistent/net.npz"], "not found"),
        (["certify", AUTHORS, "--d", "-0.1"], "--d must be"),
        (["certify", AUTHORS, "--theorem", "reference-set", "--no-integrator"], "needs the integrator"),
        (["certify", AUTHORS, "--plant", "/nonexistent/plant.npz"], "plant file not found"),
        (["certify", AUTHORS, "--reference", "0.1", "0.2"], "reference"),
        (["certify", AUTHORS, "--k-xi", "1", "2"], "--k-xi takes 1 value"),
        (["certify", AUTHORS, "--k-xi", "nan"], "--k-xi must be finite"),
        (["certify", AUTHORS, "--optimize-d", "union"], "does not apply"),
        (["verify", "/nonexistent/cert.json"], "not found"),
    ],
)
def test_bad_input_exit_2_one_line(capsys, argv, match: str) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert match in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_bad_files_exit_2(tmp_path, capsys) -> None:
    bad_net = tmp_path / "bad.npz"
    np.savez(bad_net, W0=np.ones((3, 2)), b0=np.zeros(2))
    code, _, err = run(capsys, "certify", str(bad_net))
    assert code == 2 and "b0" in err
    bad_plant = tmp_path / "p.npz"
    np.savez(bad_plant, A=np.eye(2))
    code, _, err = run(capsys, "certify", AUTHORS, "--plant", str(bad_plant))
    assert code == 2 and "lacks" in err
    junk = tmp_path / "junk.json"
    junk.write_text("{not json")
    code, _, err = run(capsys, "verify", str(junk))
    assert code == 2 and "cannot read" in err
    empty = tmp_path / "empty.json"
    empty.write_text("{}")
    code, _, err = run(capsys, "verify", str(empty))
    assert code == 2


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["certify", AUTHORS, "--theorem", "thm9"], "invalid choice: 'thm9'"),
        (["certify", AUTHORS, "--d", "0.3", "--optimize-d"], "not allowed with argument"),
        (["certify", "default", "--optimize-d", "area"], "invalid choice: 'area'"),
        (["certify"], "required: NETWORK"),
        (["certify", AUTHORS, "--k-xi", "one"], "invalid float value"),
    ],
)
def test_bad_flags_exit_2_with_one_line(capsys, argv, match: str) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1, err
    assert "nntrack certify: error:" in err and "--help" in err


def test_default_network(capsys, monkeypatch) -> None:
    code, out, _ = run(capsys, "certify", "default", "--theorem", "local", "--json")
    obj = json.loads(out)
    assert obj["status"] in ("certified", "infeasible", "not_certified")
    assert code == (0 if obj["status"] == "certified" else 1)
    # an installation without the shipped file says so in one line, exit 2
    import gym_nntrack.model.network as network_module

    def missing() -> str:
        raise FileNotFoundError("the default network is not shipped in this installation")

    monkeypatch.setattr(network_module, "default_network_path", missing)
    code, _, err = run(capsys, "certify", "default")
    assert code == 2 and "not shipped" in err and len(err.strip().splitlines()) == 1


def test_extra_rules_need_thm3(capsys) -> None:
    code, _, err = run(capsys, "certify", AUTHORS, "--sectors", "sound-tight")
    assert code == 2 and "reference-set" in err
    code, _, err = run(capsys, "certify", AUTHORS, "--objective", "range")
    assert code == 2 and "reference-set" in err


def test_verify_rechecks_an_infeasibility_claim(tmp_path, capsys) -> None:
    net = tmp_path / "net.npz"
    saturated_net().save(net)
    out_file = tmp_path / "inf.json"
    code, out, _ = run(
        capsys, "certify", str(net), "--theorem", "global", "--k-xi", "0.768", "-o", str(out_file)
    )
    assert code == 1 and "infeasible" in out
    code, out, _ = run(capsys, "verify", str(out_file))
    assert code == 0 and "infeasibility claim" in out
    data = json.loads(out_file.read_text())
    data["solver"]["farkas"]["X"] = (-np.asarray(data["solver"]["farkas"]["X"])).tolist()
    out_file.write_text(json.dumps(data))
    code, out, _ = run(capsys, "verify", str(out_file))
    assert code == 1 and "NOT VERIFIED" in out
