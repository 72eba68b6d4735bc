"""Atomic writes (issue 16 item 4): a failure mid-write leaves the old file intact."""

from __future__ import annotations

import io
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gym_nntrack import _atomic
from gym_nntrack._atomic import atomic_write, save_figure, write_text
from gym_nntrack.model.network import Network
from gym_nntrack.model.plant import Plant, pendulum


def _net() -> Network:
    return Network((np.ones((3, 3)), np.ones((1, 3))), (np.zeros(3), np.zeros(1)), ("tanh",))


def test_write_text_replaces_and_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    target.write_text("old")
    write_text(target, "new content")
    assert target.read_text() == "new content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_exception_in_block_keeps_old_file(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(target) as fh:
        fh.write("partial")
        raise RuntimeError("serialisation failed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_new_file_gets_umask_permissions(tmp_path: Path) -> None:
    target = tmp_path / "p.txt"
    write_text(target, "x")
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask


@pytest.mark.parametrize("kind", ["network", "plant", "certificate_text"])
def test_failing_write_mid_file_keeps_old(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str) -> None:
    """A write that fails after some bytes (a monkeypatched os.fdopen file) leaves the old file."""
    target = tmp_path / ("f.npz" if kind != "certificate_text" else "f.json")
    if kind == "network":
        _net().save(target)
    elif kind == "plant":
        pendulum().save(target)
    else:
        target.write_text('{"old": true}\n')
    before = target.read_bytes()
    real_fdopen = os.fdopen

    class Boom:
        def __init__(self, fh: io.IOBase) -> None:
            self._fh, self._n = fh, 0

        def write(self, data: bytes | str) -> int:
            room = 500 - self._n  # write the first 500 bytes, then fail like a full disk
            if len(data) > room:
                self._fh.write(data[:room])
                raise OSError(28, "No space left on device (simulated)")
            self._n += len(data)
            return self._fh.write(data)

        def __getattr__(self, name: str) -> object:
            return getattr(self._fh, name)

        def __enter__(self) -> Boom:
            return self

        def __exit__(self, *exc: object) -> None:
            self._fh.close()

    monkeypatch.setattr(_atomic.os, "fdopen", lambda *a, **k: Boom(real_fdopen(*a, **k)))
    with pytest.raises(OSError, match="simulated"):
        if kind == "network":
            Network((np.ones((50, 3)), np.ones((1, 50))), (np.zeros(50), np.zeros(1)), ("relu",)).save(target)
        elif kind == "plant":
            Plant(np.eye(40), np.ones((40, 1)), np.ones((1, 40)), 0.1).save(target)
        else:
            write_text(target, '{"new": ' + "1" * 10000 + "}")
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


def test_network_save_appends_suffix_like_numpy(tmp_path: Path) -> None:
    _net().save(tmp_path / "net")
    assert (tmp_path / "net.npz").is_file()
    assert Network.load(tmp_path / "net.npz") == _net()


def test_save_figure(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    out = save_figure(fig, tmp_path / "fig")
    plt.close(fig)
    assert out.endswith("fig.png")
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _limit_fsize() -> None:  # pragma: no cover - runs in the child
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))


def test_rlimit_fsize_certify_keeps_existing_certificate(tmp_path: Path) -> None:
    """The audit's case: `certify -o existing.json` under a 2 KiB file-size limit."""
    out = tmp_path / "cert.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "gym_nntrack.cli", "certify", "default", "--theorem", "local"]
    cmd += ["-o", str(out)]
    first = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    before = out.read_bytes()
    assert len(before) > 2048
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, preexec_fn=_limit_fsize)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cert.json"]
