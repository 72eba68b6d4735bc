"""One torch thread for the agents tests: the CI machine has 2 shared cores."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="session")
def _single_torch_thread() -> None:
    import torch

    torch.set_num_threads(1)
