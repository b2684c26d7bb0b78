"""Fixtures for the optexp.scg tests (builders live in scg_cases.py)."""

from __future__ import annotations

import pytest
from scg_cases import CONTINUOUS, Case


@pytest.fixture(params=CONTINUOUS, ids=lambda f: f.__name__)
def continuous_case(request: pytest.FixtureRequest) -> Case:
    return request.param()
