"""Fixtures of the core tests."""

from __future__ import annotations

import pytest
from likelihood_cases import make_world


@pytest.fixture(scope="module")
def world():
    """The likelihood tests' 5x5 world and hidden reward (a module may define its own ``world``)."""
    return make_world()
