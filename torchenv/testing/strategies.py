"""Hypothesis strategies for property tests: directions with the conventions' edge values, maps, shapes.

Directions are drawn as a unit-scale base vector of one kind times a scale, so the edge cases of
``docs/conventions.md`` come up often instead of by chance: the exact poles ``(+-0, +-1, +-0)`` (every sign of
zero), the branch cut ``x < 0, z = +-0`` and the wrap ``x > 0, z = +-0``, cube-face edges and corners
(``|x| = |y| >= |z|`` and permutations, ties resolved by the GL rule), points a hair off a pole, and generic
vectors; scales from subnormal to near the largest float of the dtype (the conventions make every finite
non-zero vector valid at any scale). Map content comes from a seeded ``torch.Generator`` (hypothesis draws the
seed, the shape and the value scale): shrinking then reduces shapes and seeds, and a failure reproduces from
the values hypothesis prints.

Requires ``hypothesis`` (the test extra).
"""

from __future__ import annotations

import torch
from hypothesis import strategies as st
from torch import Tensor

__all__ = [
    "base_vectors",
    "direction_images",
    "equirect_maps",
    "cube_maps",
    "scales",
    "strided",
    "value_scales",
]

_ZERO = st.sampled_from([0.0, -0.0])
_SIGN = st.sampled_from([1.0, -1.0])
_UNIT = st.floats(0.0, 1.0, allow_nan=False, allow_subnormal=False)


def scales(dtype: torch.dtype) -> st.SearchStrategy[float]:
    """Lengths every finite non-zero direction may have: 1, 1e-30, 1e30, a subnormal of ``dtype`` and a value
    whose vector length overflows ``dtype`` (its components stay finite)."""
    fi = torch.finfo(dtype)
    return st.sampled_from([1.0, 1e-30, 1e30, fi.tiny * 2.0**-10, fi.max / 4])


@st.composite
def base_vectors(draw: st.DrawFn, invalid: bool = False) -> tuple[float, float, float]:
    """One direction of unit scale, of a kind chosen to hit the conventions' edge cases.

    ``invalid=True`` adds the zero vector (with signed zeros), NaN and inf components, which every lookup
    treats as +Y.
    """
    kinds = ["generic", "pole", "near_pole", "seam", "wrap", "edge", "corner"] + (["invalid"] if invalid else [])
    kind = draw(st.sampled_from(kinds))
    if kind == "generic":
        v = draw(st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False, allow_subnormal=False)] * 3))
        if max(abs(c) for c in v) == 0:
            v = (v[0], 1.0, v[2])  # the zero vector is the "invalid" kind's
        return v
    if kind == "pole":
        return draw(_ZERO), draw(_SIGN), draw(_ZERO)
    if kind == "near_pole":
        off = st.sampled_from([1e-20, -1e-20, 1e-7, -3e-12, 0.0])
        return draw(off), draw(_SIGN), draw(off)
    if kind in ("seam", "wrap"):  # z = +-0 at -X (atan2's branch cut) or at +X (u = 0 = 1)
        x = draw(st.floats(0.01, 1.0)) * (-1.0 if kind == "seam" else 1.0)
        return x, draw(st.floats(-1.0, 1.0)), draw(_ZERO)
    if kind == "edge":  # two equal largest magnitudes: a cube edge (the tie rule picks x, then y)
        a, c = 1.0, draw(_UNIT)
        v = [draw(_SIGN) * a, draw(_SIGN) * a, draw(_SIGN) * c]
        perm = draw(st.permutations([0, 1, 2]))
        return v[perm[0]], v[perm[1]], v[perm[2]]
    if kind == "corner":
        return draw(_SIGN), draw(_SIGN), draw(_SIGN)
    return draw(st.sampled_from([(0.0, 0.0, 0.0), (-0.0, -0.0, -0.0), (float("nan"), 1.0, 0.0),
                                 (float("inf"), 0.0, 0.0), (1.0, float("-inf"), float("inf"))]))


@st.composite
def direction_images(draw: st.DrawFn, dtype: torch.dtype = torch.float32, batch: int | None = None,
                     invalid: bool = False, max_hw: int = 3) -> Tensor:
    """Directions ``(B, h, w, 3)`` of ``dtype``: base vectors of every kind times scales, sometimes
    non-contiguous. ``batch`` fixes ``B`` (else 1 or 2)."""
    b = draw(st.integers(1, 2)) if batch is None else batch
    h, w = draw(st.integers(1, max_hw)), draw(st.integers(1, max_hw))
    n = b * h * w
    vecs = draw(st.lists(base_vectors(invalid), min_size=n, max_size=n))
    scale = draw(st.lists(scales(dtype), min_size=n, max_size=n))
    # Scaled in float64 and rounded once: equal components stay equal and zeros keep their sign.
    d = (torch.tensor(vecs, dtype=torch.float64) * torch.tensor(scale, dtype=torch.float64).view(-1, 1))
    d = d.to(dtype).view(b, h, w, 3)
    return strided(d) if draw(st.booleans()) else d


def value_scales() -> st.SearchStrategy[float]:
    """Scales of map content: ordinary, tiny, denormal (in float32), huge HDR."""
    return st.sampled_from([1.0, 1e-30, 1e-40, 1e30])


def _content(draw: st.DrawFn, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    seed = draw(st.integers(0, 2**31 - 1))
    kind = draw(st.sampled_from(["uniform", "signed", "constant", "spike"]))
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(shape, generator=g, dtype=torch.float64)
    if kind == "signed":
        x = 2 * x - 1
    elif kind == "constant":
        x = torch.full(shape, float(x.flatten()[0]) if x.numel() else 0.5, dtype=torch.float64)
    elif kind == "spike":  # one bright texel (a sun) on a dim map
        x = 0.01 * x
        if x.numel():
            x.view(-1)[int(torch.randint(x.numel(), (1,), generator=g))] = 1.0
    return (x * draw(value_scales())).to(dtype)


@st.composite
def equirect_maps(draw: st.DrawFn, dtype: torch.dtype = torch.float32, heights: st.SearchStrategy[int] | None = None,
                  channels: int | None = None, batch: int | None = None) -> Tensor:
    """Equirect maps ``(B, C, H, 2H)`` with ``H`` in 1..16 (or ``heights``), sometimes non-contiguous."""
    b = draw(st.integers(1, 2)) if batch is None else batch
    c = draw(st.integers(1, 3)) if channels is None else channels
    h = draw(heights if heights is not None else st.integers(1, 16))
    x = _content(draw, (b, c, h, 2 * h), dtype)
    return strided(x) if draw(st.booleans()) else x


@st.composite
def cube_maps(draw: st.DrawFn, dtype: torch.dtype = torch.float32, sizes: st.SearchStrategy[int] | None = None,
              channels: int | None = None, batch: int | None = None) -> Tensor:
    """Cube maps ``(B, 6, C, S, S)`` with ``S`` in 1..8 (or ``sizes``), sometimes non-contiguous."""
    b = draw(st.integers(1, 2)) if batch is None else batch
    c = draw(st.integers(1, 3)) if channels is None else channels
    s = draw(sizes if sizes is not None else st.integers(1, 8))
    x = _content(draw, (b, 6, c, s, s), dtype)
    return strided(x) if draw(st.booleans()) else x


def strided(x: Tensor) -> Tensor:
    """``x`` with the same values in a non-contiguous layout (every other element of a wider buffer)."""
    wide = x.new_zeros(*x.shape[:-1], 2 * x.shape[-1])
    wide[..., ::2] = x
    return wide[..., ::2]
