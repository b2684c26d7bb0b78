"""Fixtures for the optexp.scg tests (builders live in scg_cases.py)."""

from __future__ import annotations

import pytest
from scg_cases import CONTINUOUS, Case


@pytest.fixture(params=CONTINUOUS, ids=lambda f: f.__name__)
def continuous_case(request: pytest.FixtureRequest) -> Case:
    return request.param()


@pytest.fixture(autouse=True)
def _one_torch_thread():  # type: ignore[no-untyped-def]
    """The scg tests use small tensors: one thread avoids thread contention on a loaded machine."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
