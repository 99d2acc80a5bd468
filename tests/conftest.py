"""Shared fixtures: closed-form environments (exact references) and the optional ../shared data."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def smooth_env(d: torch.Tensor) -> torch.Tensor:
    """A smooth closed-form environment ``(..., 2)`` of unit directions (two channels)."""
    x, y, z = d.unbind(-1)
    return torch.stack(
        [1 + 0.5 * x + 0.3 * y * y - 0.2 * z * x, 0.5 + 0.4 * torch.sin(3 * x + 2 * z) * y], -1
    )


def native_off(fn):
    """Run a test on the torch paths only (``torchenv.native`` disabled): for tests of the torch arithmetic."""
    import functools

    from torchenv import native

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with native.disabled():
            return fn(*args, **kwargs)

    return wrapper


@pytest.fixture
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared/data is not present beside the checkout")
    return SHARED
