"""Helpers shared by the tests (and usable by anyone checking results): closed-form environments, the torch path.

Import these from :mod:`torchenv.testing`, not from a ``conftest``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import torch

__all__ = ["smooth_env", "native_off", "shared_data_dir", "assert_same_lookup", "random_gbuffer", "random_materials",
           "random_equirect"]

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


def assert_in_range(out: torch.Tensor, src: torch.Tensor | Sequence[torch.Tensor], ulps: float = 8.0, *,
                    dims: int = 2, rel: float = 0.0, subnormals: float | None = None) -> None:
    """Assert that each slice of ``out`` (its first ``dims`` dims index it: ``(B, C, ...)``) is finite and lies
    within the range of the same slice over ``src`` (a tensor or several; batch 1 broadcasts), up to the rounding
    of a convex combination: ``max(ulps eps, rel)`` of the largest source magnitude (``rel``: a documented
    relative accuracy of the weights) plus ``subnormals`` subnormal spacings (default ``ulps``; a sum of
    subnormal content may lose up to one per source texel, which a relative slack cannot see)."""
    srcs = [src] if isinstance(src, torch.Tensor) else list(src)
    lo = torch.stack([s.flatten(dims).amin(-1) for s in srcs]).amin(0).unsqueeze(-1)
    hi = torch.stack([s.flatten(dims).amax(-1) for s in srcs]).amax(0).unsqueeze(-1)
    o = out.flatten(dims)
    fi = torch.finfo(srcs[0].dtype)
    scale = max(float(s.abs().max()) if s.numel() else 0.0 for s in srcs)
    tol = max(ulps * fi.eps, rel) * scale + (ulps if subnormals is None else subnormals) * fi.smallest_normal * fi.eps
    assert torch.isfinite(o).all(), "non-finite output from finite input"
    worst = max((lo - o).max().item(), (o - hi).max().item()) if o.numel() else 0.0
    assert worst <= tol, f"out of range by {worst:.3g} (slack {tol:.3g})"


def random_gbuffer(b: int, h: int, w: int, seed: int, dtype: torch.dtype = torch.float32):
    """A random G-buffer of the shading tests: unit normals ``(b, 3, h, w)``, a mask ``(b, 1, h, w)`` with about 80%
    coverage and unit view rays ``(b, h, w, 3)``, reproducible from ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=gen, dtype=dtype), dim=1)
    rays = torch.nn.functional.normalize(torch.randn(b, h, w, 3, generator=gen, dtype=dtype), dim=-1)
    mask = (torch.rand(b, 1, h, w, generator=gen, dtype=dtype) > 0.2).to(dtype)
    return n, mask, rays


def random_materials(b: int, h: int, w: int, seed: int, dtype: torch.dtype = torch.float32):
    """Random material buffers in ``[0, 1)``: albedo ``(b, 3, h, w)``, roughness and metallic ``(b, 1, h, w)``."""
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(b, 3, h, w, generator=gen, dtype=dtype), torch.rand(b, 1, h, w, generator=gen, dtype=dtype),
            torch.rand(b, 1, h, w, generator=gen, dtype=dtype))


def random_equirect(h: int = 16, seed: int = 0, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A random positive equirect map ``(1, 3, h, 2h)`` (values in ``[0.1, 1.1)``)."""
    return torch.rand(1, 3, h, 2 * h, generator=torch.Generator().manual_seed(seed), dtype=dtype) + 0.1

