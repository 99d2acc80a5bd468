"""pytest fixtures (the optional ../shared data) and the hypothesis profiles; helpers live in torchenv.testing."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from torchenv.testing import shared_data_dir

try:
    from hypothesis import settings
except ImportError:  # the property tests skip themselves without it
    settings = None

if settings is not None:
    # Reproducible in CI (derandomize: the same examples every run, no example database written); a few dozen
    # examples per property keeps the property files well under a minute. HYPOTHESIS_PROFILE=thorough explores
    # new, random examples, many more of them.
    settings.register_profile("default", deadline=None, max_examples=20, derandomize=True, database=None,
                              print_blob=True)
    settings.register_profile("thorough", deadline=None, max_examples=400, print_blob=True)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture
def shared_data() -> Path:
    if not shared_data_dir().is_dir():
        pytest.skip("../shared/data is not present beside the checkout")
    return shared_data_dir()
