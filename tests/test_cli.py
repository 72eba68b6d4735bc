"""``gym_nntrack.cli``: the entry point's handling of a reader that closed stdout."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("argv", [["info"], ["certify", "default", "--json"]])
def test_closed_pipe_ends_quietly(argv: list[str]) -> None:
    """``nntrack ... | head``: no "[Errno 32] Broken pipe", the SIGPIPE exit code 141."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "gym_nntrack.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader goes away before reading anything
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert err == ""
