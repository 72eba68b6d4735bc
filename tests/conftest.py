"""Fixtures shared by the governor's table tests (``test_governor_bound``, ``_scalar``, ``_step``,
``_warm``). A module that defines its own ``cert`` / ``gov`` (e.g. ``test_governor.py``) overrides
these, as pytest does for any closer fixture."""

from __future__ import annotations

import pytest
from _governor_helpers import table_certificate

from gym_nntrack.governor import ReferenceGovernor


@pytest.fixture(scope="module", params=["test", "shipped"])
def cert(request):
    """The two table certificates of :func:`_governor_helpers.table_certificate`."""
    return table_certificate(request.param)


@pytest.fixture(scope="module")
def gov(cert):
    """The default governor of ``cert``."""
    return ReferenceGovernor(cert)
