"""Helpers shared by the tests (and usable by anyone checking results): closed-form environments, the torch path.

Import these from :mod:`torchenv.testing`, not from a ``conftest``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import torch

__all__ = ["smooth_env", "native_off", "shared_data_dir", "assert_same_lookup"]

_F = TypeVar("_F", bound=Callable)


def smooth_env(d: torch.Tensor) -> torch.Tensor:
    """A smooth closed-form environment ``(..., 2)`` of unit directions ``(..., 3)`` (two channels)."""
    x, y, z = d.unbind(-1)
    return torch.stack(
        [1 + 0.5 * x + 0.3 * y * y - 0.2 * z * x, 0.5 + 0.4 * torch.sin(3 * x + 2 * z) * y], -1
    )


def native_off(fn: _F) -> _F:
    """Run ``fn`` on the torch paths only (the fused kernels disabled): for tests of the torch arithmetic."""
    from torchenv._kernels import native

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with native.disabled():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def assert_same_lookup(got: torch.Tensor, want: torch.Tensor, ulps: int = 4) -> None:
    """Assert two computations of one lookup agree: exactly on the fused kernels, to ``ulps`` units in the
    last place of the result's magnitude on the torch path.

    Why not exactly there: torch's vectorised ``atan2``/``acos`` and a loop's scalar tail round differently in
    the last bit, and which elements fall in the tail depends on the tensor's length, so a batch and its items
    (or an expanded and a contiguous input) can differ by float rounding; and ``grid_sample`` sums four
    weighted taps (``w00 a + w01 a + ...``), which need not give ``a`` back exactly for a constant texture,
    where the kernel's lerp ``a + (b - a) t`` does.
    """
    from torchenv._kernels import native

    if native.available():
        assert torch.equal(got, want), f"max difference {(got - want).abs().max().item():.3g}, expected 0"
        return
    eps = torch.finfo(want.dtype).eps
    scale = float(want.abs().max()) if want.numel() else 0.0
    torch.testing.assert_close(got, want, rtol=0, atol=ulps * eps * max(scale, 1.0))


def shared_data_dir() -> Path:
    """``../shared/data`` beside a source checkout (it may not exist: callers skip without it)."""
    return Path(__file__).resolve().parents[3] / "shared" / "data"
