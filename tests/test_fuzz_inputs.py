"""Fuzz suite of malformed inputs (issue 16 items 5, 6 and 8).

A corpus of every malformed-file class of the audit, generated here (no committed binaries),
run through the command line: each bad input gives exactly one line on stderr, no traceback,
exit code 2 (1 for a certificate whose claim fails its check), nothing "certified" or
"verified", and no file changed -- an existing output file included. Hypothesis then mutates
valid network files and certificates at random: loading raises only the documented errors.
"""

from __future__ import annotations

import copy
import io
import json
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gym_nntrack import Network, certify, default_network
from gym_nntrack.certify.certificate import Certificate, CertificateError, CertificateFormatError
from gym_nntrack.cli import main
from gym_nntrack.model.network import NetworkFormatError
from gym_nntrack.model.plant import Plant, pendulum

# ------------------------------------------------------------------ corpus builders


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=True)
    return buf.getvalue()


def _npz(path: Path, members: dict[str, bytes], compress: bool = False) -> Path:
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", mode) as zf:
        for name, blob in members.items():
            zf.writestr(f"{name}.npy", blob)
    return path


def _declared(shape: tuple[int, ...], payload: bytes = b"\0" * 64) -> bytes:
    """An .npy header declaring ``shape`` (float64) followed by only ``payload``."""
    header = repr({"descr": "<f8", "fortran_order": False, "shape": shape}).encode()
    header += b" " * (64 - (10 + len(header) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + payload


def _good_arrays() -> dict[str, np.ndarray]:
    net = default_network()
    out: dict[str, np.ndarray] = {}
    for i, (W, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        out[f"W{i}"], out[f"b{i}"] = W, b
    out["activations"] = np.array([a.spec for a in net.activations])
    out["Hx"], out["Hr"] = net.Hx, net.Hr
    return out


def _network_from(path: Path, **changes: Any) -> Path:
    arrays = _good_arrays()
    for key, val in changes.items():
        if val is None:
            arrays.pop(key)
        else:
            arrays[key] = val
    _npz(path, {k: _npy_bytes(np.asarray(v)) for k, v in arrays.items()})
    return path


def _bad_networks(d: Path) -> dict[str, Path]:
    good = d / "good.npz"
    default_network().save(good)
    blob = good.read_bytes()
    W0 = _good_arrays()["W0"]
    out: dict[str, Path] = {}
    np.save(d / "array.npy", W0)
    (d / "npy_as_npz.npz").write_bytes((d / "array.npy").read_bytes())
    out["npy renamed npz"] = d / "npy_as_npz.npz"
    (d / "truncated.npz").write_bytes(blob[: len(blob) // 2])
    out["truncated"] = d / "truncated.npz"
    crc = bytearray(blob)
    start = blob.index(b"\x93NUMPY") + 200  # a data byte of the first member (stored, not deflated)
    crc[start] ^= 0xFF
    (d / "crc.npz").write_bytes(bytes(crc))
    out["crc corrupt"] = d / "crc.npz"
    method = bytearray(blob)  # an unknown compression method (zipfile: NotImplementedError)
    for sig, off in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):
        at = blob.index(sig)
        method[at + off : at + off + 2] = struct.pack("<H", 99)
    (d / "method.npz").write_bytes(bytes(method))
    out["unknown compression method"] = d / "method.npz"
    out["declares 16384x16384"] = _npz(
        d / "huge.npz", {"W0": _declared((16384, 16384)), "b0": _npy_bytes(np.zeros(1))}
    )
    out["declares more than it holds"] = _npz(
        d / "short.npz", {"W0": _declared((50, 50)), "b0": _npy_bytes(np.zeros(50))}
    )
    out["complex W0"] = _network_from(d / "complex.npz", W0=W0 + 1j)
    out["string W0"] = _network_from(d / "string.npz", W0=np.full(W0.shape, "a"))
    out["bytes b0"] = _network_from(d / "bytes_b0.npz", b0=np.array(b""))
    out["object W0"] = _network_from(d / "object.npz", W0=np.array([None, 1.0], dtype=object))
    out["zero-row W0"] = _network_from(d / "zero_rows.npz", W0=np.zeros((0, 3)), b0=np.zeros(0))
    out["empty b0"] = _network_from(d / "empty_b0.npz", b0=np.zeros(0))
    out["nan W1"] = _network_from(d / "nan.npz", W1=np.full_like(_good_arrays()["W1"], np.nan))
    out["missing b1"] = _network_from(d / "missing.npz", b1=None)
    out["structured W0"] = _network_from(
        d / "structured.npz", W0=np.zeros(3, dtype=[("a", "f8"), ("b", "i4")])
    )
    out["datetime W0"] = _network_from(d / "datetime.npz", W0=np.array(["2020-01-01"], dtype="datetime64[D]"))
    (d / "empty.npz").write_bytes(b"")
    out["empty file"] = d / "empty.npz"
    (d / "noise.npz").write_bytes(np.random.default_rng(0).bytes(3000))
    out["random bytes"] = d / "noise.npz"
    _npz(d / "empty_zip.npz", {})
    out["empty zip"] = d / "empty_zip.npz"
    out["a directory"] = d / "subdir"
    out["a directory"].mkdir()
    return out


def _bad_plants(d: Path) -> dict[str, Path]:
    p = pendulum()
    base = {"A": p.A, "B": p.B, "C": p.C, "Ts": np.array(p.Ts)}

    def plant(name: str, **changes: Any) -> Path:
        arrays = {**base, **changes}
        arrays = {k: v for k, v in arrays.items() if v is not None}
        return _npz(d / name, {k: _npy_bytes(np.asarray(v)) for k, v in arrays.items()})

    good = d / "plant_good.npz"
    p.save(good)
    (d / "plant_truncated.npz").write_bytes(good.read_bytes()[:300])
    np.save(d / "plant.npy", p.A)
    (d / "plant_npy.npz").write_bytes((d / "plant.npy").read_bytes())
    return {
        "complex A": plant("plant_complex.npz", A=p.A + 1j),
        "missing Ts": plant("plant_no_ts.npz", Ts=None),
        "extra array": plant("plant_extra.npz", D=np.zeros(1)),
        "string C": plant("plant_string.npz", C=np.array(["x", "y"])),
        "empty A": plant("plant_empty.npz", A=np.zeros((0, 0))),
        "truncated plant": d / "plant_truncated.npz",
        "npy plant": d / "plant_npy.npz",
        "huge plant": _npz(
            d / "plant_huge.npz",
            {"A": _declared((20000, 20000)), **{k: _npy_bytes(v) for k, v in base.items() if k != "A"}},
        ),
    }


@pytest.fixture(scope="module")
def cert_data() -> dict[str, Any]:
    """A valid Thm 3 certificate of the shipped network, as JSON data."""
    cert = certify(default_network(), theorem="reference-set", d=0.345)
    assert cert.certified, cert.reason
    return json.loads(cert.to_json())


def _refingerprint(data: dict[str, Any]) -> dict[str, Any]:
    """A forger's copy: the fingerprint recomputed for the changed fields (an unkeyed hash)."""
    data = copy.deepcopy(data)
    try:
        cert = Certificate._from_fields(data)
    except (CertificateError, ValueError, TypeError):
        return data
    data["fingerprint_sha256"] = cert._compute_fingerprint()
    return data


def _edit(data: dict[str, Any], fn: Callable[[dict[str, Any]], Any], forge: bool = False) -> dict[str, Any]:
    data = copy.deepcopy(data)
    fn(data)
    return _refingerprint(data) if forge else data


def _bad_certificates(d: Path, good: dict[str, Any]) -> tuple[dict[str, Path], dict[str, Path]]:
    """(malformed files -> exit 2, files whose claim fails its check -> exit 1)."""
    text = json.dumps(good)

    def write(name: str, content: str | bytes | dict[str, Any]) -> Path:
        path = d / name
        if isinstance(content, dict):
            content = json.dumps(content)
        if isinstance(content, str):
            content = content.encode()
        path.write_bytes(content)
        return path

    def setitem(key: str, val: Any) -> Callable[[dict[str, Any]], None]:
        return lambda x: x.__setitem__(key, val)

    malformed = {
        "nested 100000 deep": write("deep.json", "[" * 100_000 + "]" * 100_000),
        "nested object in field": write(
            "deep_field.json", text[:-1] + ', "extra": ' + "[" * 50 + "]" * 50 + "}"
        ),
        "truncated json": write("trunc.json", text[: len(text) // 2]),
        "empty file": write("empty.json", b""),
        "invalid utf-8": write("bin.json", b"\xff\xfe\x00garbage"),
        "json list": write("list.json", "[1, 2, 3]"),
        "NaN literal": write("nan.json", text.replace('"eps": ', '"eps": NaN, "_x": ', 1)),
        "huge integer": write("bigint.json", text[:-1] + ', "time_s": ' + "9" * 5000 + "}"),
        "string weight": write(
            "strw.json", _edit(good, lambda x: x["network"]["weights"][0][0].__setitem__(0, "a"))
        ),
        "empty b0": write("emptyb0.json", _edit(good, lambda x: x["network"]["biases"].__setitem__(0, []))),
        "zero-row W0": write(
            "w0rows.json", _edit(good, lambda x: x["network"]["weights"].__setitem__(0, []))
        ),
        "network not an object": write("netlist.json", _edit(good, setitem("network", [1]))),
        "string in P": write("strP.json", _edit(good, lambda x: x["P"][0].__setitem__(0, "a"), forge=True)),
        "P an object": write("objP.json", _edit(good, setitem("P", {"a": 1}))),
        "integrator a string": write("integ.json", _edit(good, setitem("integrator", "false"))),
        "margins a list": write("marg.json", _edit(good, setitem("margins", [1, 2]))),
        "missing fingerprint": write("nofp.json", _edit(good, lambda x: x.pop("fingerprint_sha256"))),
        "missing plant": write("noplant.json", _edit(good, lambda x: x.pop("plant"))),
        "unknown status": write("status.json", _edit(good, setitem("status", "proven"), forge=True)),
        "format version 2": write("fmt.json", _edit(good, setitem("format_version", 2))),
        "reference_range -5..5": write(
            "range.json", _edit(good, setitem("reference_range", [[-5.0], [5.0]]))
        ),
        "fake margins": write(
            "margins.json", _edit(good, lambda x: x["margins"].__setitem__("main_lmi_max_eig", -10.0))
        ),
        "certified false": write("certfalse.json", _edit(good, setitem("certified", False))),
        "fake trace_P": write("trace.json", _edit(good, setitem("trace_P", 1.0))),
        "Thm 3 without r_nom (forged)": write("nornom.json", _edit(good, setitem("r_nom", None), forge=True)),
        "a margin null": write(
            "marg_null.json", _edit(good, lambda x: x["margins"].__setitem__("P_min_eig", None))
        ),
        "paper rule labelled certified": write(
            "paper.json", _edit(good, setitem("sectors", "paper"), forge=True)
        ),
    }
    fails = {
        "weights changed": write(
            "weights.json", _edit(good, lambda x: x["network"]["weights"][0][0].__setitem__(0, 3.0))
        ),
        "P scaled (fingerprint kept)": write(
            "pscaled.json", _edit(good, setitem("P", (np.array(good["P"]) * 1e-4).tolist()))
        ),
        "P scaled (forged)": write(
            "pforged.json", _edit(good, setitem("P", (np.array(good["P"]) * 1e-4).tolist()), forge=True)
        ),
        "k_xi of the wrong shape (forged)": write(
            "kxi.json", _edit(good, lambda x: x["k_xi"].__setitem__(0, [1.0, 1.0]), forge=True)
        ),
        "Q shrunk (forged)": write(
            "qforged.json", _edit(good, setitem("Q", (np.array(good["Q"]) * 1e-3).tolist()), forge=True)
        ),
    }
    return malformed, fails


# ------------------------------------------------------------------------ helpers


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _assert_one_line_error(rc: int, out: str, err: str, expected_rc: int, what: str) -> None:
    assert rc == expected_rc, f"{what}: exit {rc}, stderr {err!r}, stdout {out[:200]!r}"
    assert "Traceback" not in err + out, what
    if expected_rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "error:" in lines[0], f"{what}: {err!r}"
    assert "verified:" not in out and "certified --" not in out, what


# -------------------------------------------------------------------------- corpus


def test_bad_network_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _bad_networks(tmp_path)
    out = tmp_path / "existing.json"
    out.write_text('{"keep": "me"}\n')
    before = _snapshot(tmp_path)
    for what, path in bad.items():
        rc, so, se = _run(["certify", str(path), "--theorem", "local", "-o", str(out)], capsys)
        _assert_one_line_error(rc, so, se, 2, what)
        with pytest.raises(NetworkFormatError):
            Network.load(path)
    assert _snapshot(tmp_path) == before


def test_size_limit_is_checked_from_headers_and_can_be_raised(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    huge = _npz(tmp_path / "huge.npz", {"W0": _declared((16384, 16384)), "b0": _npy_bytes(np.zeros(1))})
    with pytest.raises(NetworkFormatError, match="size limit"):
        Network.load(huge)  # refused from the header: nothing of 2 GiB is allocated
    with pytest.raises(NetworkFormatError, match="truncated"):
        Network.load(huge, max_bytes=4 * 2**30)  # allowed in size, then found to hold 64 bytes
    big = tmp_path / "big.npz"
    Network((np.ones((600, 3)), np.ones((1, 600))), (np.zeros(600), np.zeros(1)), ("tanh",)).save(big)
    rc, so, se = _run(["certify", str(big), "--max-input-mb", "0.001"], capsys)
    _assert_one_line_error(rc, so, se, 2, "limit")
    assert "--max-input-mb" in se
    assert Network.load(big, max_bytes=10**6).layer_sizes == (600,)


def test_bad_plant_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _bad_plants(tmp_path)
    before = _snapshot(tmp_path)
    for what, path in bad.items():
        rc, so, se = _run(["certify", "default", "--plant", str(path)], capsys)
        _assert_one_line_error(rc, so, se, 2, what)
        with pytest.raises(ValueError):
            Plant.load(path)
    assert _snapshot(tmp_path) == before


def test_bad_certificate_files(
    tmp_path: Path, cert_data: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.json"
    good.write_text(json.dumps(cert_data))
    rc, so, _ = _run(["verify", str(good)], capsys)
    assert rc == 0 and "verified:" in so  # the corpus is built from a file that verifies
    malformed, fails = _bad_certificates(tmp_path, cert_data)
    before = _snapshot(tmp_path)
    for what, path in malformed.items():
        rc, so, se = _run(["verify", str(path)], capsys)
        _assert_one_line_error(rc, so, se, 2, what)
        with pytest.raises(CertificateFormatError):
            Certificate.load(path)
    for what, path in fails.items():
        rc, so, se = _run(["verify", str(path)], capsys)
        _assert_one_line_error(rc, so, se, 1, what)
        assert so.startswith("NOT VERIFIED") and len(so.strip().splitlines()) == 1, what
        with pytest.raises(CertificateError):
            Certificate.load(path)
    assert _snapshot(tmp_path) == before


def test_paper_rule_is_never_certified_on_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "paper.json"
    rc, so, se = _run(
        ["certify", "default", "--theorem", "reference-set", "--sectors", "paper", "-o", str(out)], capsys
    )
    assert rc == 1 and "UNSOUND" in se and "certified_paper_rule" in so
    data = json.loads(out.read_text())
    assert data["status"] == "certified_paper_rule" and data["certified"] is False
    rc, so, se = _run(["verify", str(out)], capsys)
    assert rc == 1 and "UNSOUND" in se and so.startswith("NOT VERIFIED")
    cert = Certificate.load(out)  # its LMIs are re-checked while loading
    assert cert.lmis_hold and not cert.certified and not cert.contains(np.zeros(3), 0.0).any()


def test_time_limit_and_memory_budget_on_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, so, se = _run(["certify", "default", "--time-limit", "1e-9", "--json"], capsys)
    data = json.loads(so)
    assert rc == 1 and data["status"] == "not_certified" and data["reason"].startswith("time limit")
    big = tmp_path / "big.npz"
    Network((np.ones((300, 3)), np.ones((1, 300))), (np.zeros(300), np.zeros(1)), ("tanh",)).save(big)
    rc, so, se = _run(["certify", str(big), "--solver", "clarabel"], capsys)
    _assert_one_line_error(rc, so, se, 2, "memory budget")
    assert "memory budget" in se
    for flag in (["--time-limit", "0"], ["--memory-budget", "-1"], ["--max-input-mb", "nan"]):
        rc, so, se = _run(["certify", "default", *flag], capsys)
        _assert_one_line_error(rc, so, se, 2, str(flag))


def test_complex_env_actions_refused() -> None:
    import gymnasium as gym

    env = gym.make("gym_nntrack/PendulumTracking-v0")
    env.reset(seed=0)
    for action in (np.array([0.1 + 1j]), [0.1 + 0j], 0.5j):
        with pytest.raises(ValueError, match="complex"):
            env.step(action)
    venv = gym.make_vec(
        "gym_nntrack/PendulumTracking-v0", num_envs=2, vectorization_mode="vector_entry_point"
    )
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="complex"):
        venv.step(np.zeros((2, 1)) + 1j)


# ------------------------------------------------------------------------- hypothesis

_SETTINGS = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@_SETTINGS
@given(data=st.data())
def test_mutated_network_files_load_or_raise_network_format_error(
    tmp_path: Path, data: st.DataObject
) -> None:
    path = tmp_path / "net.npz"
    default_network().save(path)
    blob = bytearray(path.read_bytes())
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(blob)))
    path.write_bytes(bytes(blob[:cut]))
    try:
        net = Network.load(path)
    except NetworkFormatError as exc:
        assert "\n" not in str(exc)
        return
    assert all(np.all(np.isfinite(W)) for W in net.weights)


_JSONISH = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=False)
    | st.text(max_size=5),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=4), children, max_size=3)
    ),
    max_leaves=12,
)


@_SETTINGS
@given(data=st.data())
def test_mutated_certificates_never_load_unchecked(cert_data: dict[str, Any], data: st.DataObject) -> None:
    """Replace one field (top level or one level down) by random JSON: a CertificateError, or a
    certificate whose claim still checks out (a change to an informational field)."""
    d = copy.deepcopy(cert_data)
    key = data.draw(st.sampled_from(sorted(d)))
    target, field = d, key
    if isinstance(d[key], dict) and d[key] and data.draw(st.booleans()):
        target, field = d[key], data.draw(st.sampled_from(sorted(d[key])))
    target[field] = data.draw(_JSONISH)
    if data.draw(st.booleans()):
        d = _refingerprint(d)
    try:
        cert = Certificate.from_dict(d)
    except CertificateError as exc:
        assert str(exc)
        return
    if cert.certified:
        cert.verify()  # a loaded "certified" certificate always re-checks
    assert d.get("certified", cert.certified) is cert.certified
