"""The main job: ``gym_nntrack.paper.reproduce`` and ``nntrack reproduce`` (paper section 4)."""

import json

import numpy as np
import pytest

import gym_nntrack
from gym_nntrack.cli import main
from gym_nntrack.model.network import default_network
from gym_nntrack.paper.reproduce import PAPER_D, figure_title, format_table, reproduce, union_label

REQUIRED = (
    ("theorem1", "status"),
    ("theorem2", "status"),
    ("theorem2", "d"),
    ("theorem3", "status"),
    ("theorem3", "reference_range"),
    ("governor", "final_reference"),
    ("governor", "final_offset"),
    ("governor", "max_level"),
    ("no_governor", "diverged"),
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    results = reproduce(out, steps=400, progress=False)
    return out, results


def test_writes_results_and_figure(run):
    out, results = run
    data = json.loads((out / "results.json").read_text())  # strict JSON
    for group, key in REQUIRED:
        assert key in data[group], f"results.json lacks {group}.{key}"
    assert (out / "figure.png").stat().st_size > 10_000
    assert data["theorem2"]["d"] == [PAPER_D] * 5
    assert data["network_sha256"] == default_network().sha256()


def test_table_matches_fresh_certificates(run):
    _, results = run
    net = default_network()
    thm3 = gym_nntrack.certify(net, theorem="reference-set", d=PAPER_D, sectors="sound")
    assert results["theorem3"]["status"] == thm3.status
    lo, hi = thm3.reference_range
    if thm3.certified:
        assert np.allclose(results["theorem3"]["reference_range"], [lo.tolist(), hi.tolist()])
    thm1 = gym_nntrack.certify(net, theorem="global")
    assert results["theorem1"]["status"] == thm1.status
    text = format_table(results["table"])
    paper = results["theorem3_paper_sectors"]
    assert paper["status"] != "certified" and not paper["certified"]  # the unsound rule never is
    footnote = int(paper["status"] == "certified_paper_rule")
    assert text.count("\n") == len(results["table"]) + 1 + footnote
    assert ("UNSOUND" in text) == bool(footnote)
    for row in results["table"]:
        assert row["status"] in text


def test_union_of_thm3_ellipses_is_larger_than_the_thm2_ellipse(run):
    """docs/design.md section 5: the union of the Thm 3 ellipses is notably larger than the Thm 2
    ellipse; the d search for the union keeps at least the start's union volume."""
    _, results = run
    thm2, thm3, opt = results["theorem2"], results["theorem3"], results["theorem3_union_optimized_d"]
    assert thm2["certified"] and thm3["certified"] and opt["certified"]
    assert thm3["volume"] > 1.5 * thm2["volume"]
    assert opt["volume"] >= thm3["volume"] * (1 - 1e-12)


def test_governor_scenario_stays_certified(run):
    _, results = run
    gov, free = results["governor"], results["no_governor"]
    if "skipped" in gov:
        pytest.fail(f"the governor scenario did not run: {gov['skipped']}")
    lo, hi = results["theorem3"]["reference_range"]
    # the governor never leaves the certified set and ends inside the certified range
    assert gov["max_level"] <= 1.0
    assert lo[0] <= gov["final_reference"] <= hi[0]
    assert not gov["diverged"]
    # the request r = -1 lies outside the certified range, so the governor intervened
    assert gov["interventions"] > 0
    assert free["steps"] >= 1


def test_cli_reproduce(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--steps", "60"]) in (0, 1)
    captured = capsys.readouterr()
    assert "Thm 1" in captured.out and "governor" in captured.out
    assert (tmp_path / "results.json").is_file()
    # the progress bar counts tasks (7 certificates, 2 scenarios), ends full, promises no ETA
    bar = captured.err.replace("\r", "\n").strip().splitlines()
    assert bar[0].startswith("reproduce: 0/9 tasks")
    assert "9/9 tasks" in bar[-1] and "done" in bar[-1]
    assert "<" not in captured.err and "ETA" not in captured.err


def test_figure_title_and_legend_name_what_is_shown():
    net = default_network()
    cert = gym_nntrack.certify(net, theorem="reference-set", d=PAPER_D, sectors="sound")
    title = figure_title(net, cert, -1.0)
    assert net.sha256()[:12] in title and "5x5 tanh" in title
    assert "sound sectors" in title and "d = 0.345" in title and "r = -1" in title
    assert "governor on" in title and "off" in title
    lo, hi = cert.reference_range
    assert f"[{lo[0]:+.3f}, {hi[0]:+.3f}]" in union_label(cert)


def test_cli_reproduce_bad_input(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--steps", "0"]) == 2
    assert "steps" in capsys.readouterr().err
    assert main(["reproduce", "--network", str(tmp_path / "missing.npz")]) == 2
    assert "not found" in capsys.readouterr().err
