"""pytest fixtures: the optional ../shared data. Helpers live in :mod:`torchenv.testing`."""

from __future__ import annotations

from pathlib import Path

import pytest

from torchenv.testing import shared_data_dir


@pytest.fixture
def shared_data() -> Path:
    if not shared_data_dir().is_dir():
        pytest.skip("../shared/data is not present beside the checkout")
    return shared_data_dir()
