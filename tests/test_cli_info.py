"""``nntrack info``: the pendulum's matrices, printed without ``-0.``."""

from __future__ import annotations

import re

import numpy as np
import pytest

from gym_nntrack.cli import main
from gym_nntrack.cli.info import for_display


def test_info_prints_the_loop_without_negative_zeros(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    for name in ("A", "B", "C", "At", "Bt", "Br", "A_a", "M", "M_u"):
        assert f"\n{name} =\n" in out
    assert not re.search(r"-0\.(?!\d)", out), out  # "-0." not followed by a digit
    assert "0.004892" in out and "0.468755" in out  # B, DESIGN section 1


def test_for_display() -> None:
    shown = for_display([[-0.0, -4.6e-15, -1e-6], [1.0, -0.5, 3e-7]])
    np.testing.assert_array_equal(shown, [[0.0, 0.0, -1e-6], [1.0, -0.5, 0.0]])
    assert not np.any(np.signbit(shown[np.abs(shown) == 0]))
    z = for_display(np.array([1 - 1e-12j]))
    assert z[0] == 1 and not np.signbit(z[0].imag)


def test_info_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:  # argparse's error, one line, exit code 2
        main(["info", "--input-gain", "unknown"])
    assert exc.value.code == 2
    assert "input-gain" in capsys.readouterr().err
