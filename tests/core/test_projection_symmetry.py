"""Bit-for-bit symmetry of lookups and conversions where a format is symmetric and float arithmetic allows.

What is exact, and tested here:

* fused bilinear conversions (float32, CPU: the precomputed rows) between any two formats but the mirror
  ball and from a dual paraboloid, under every symmetry that maps both maps onto themselves: the flips and
  quarter turns of the octahedral and equal-area squares and of the angular map (the square's group D4 with
  the matching signed permutation of the axes), the equirect flips and half-turn (``u -> u + 1/2``), a
  paraboloid half's flips. The weights are the float64 definition rounded once to float32, so a mirrored
  texel's weights are the same floats; the kernel sums the four taps as two diagonals, a grouping every flip
  and transposition keeps.
* lookups across a fold or a seam: the equirect seam (``z = +0`` and ``-0``, ``u = 0`` and ``1``) in float32,
  the octahedral and equal-area equator (both triangles' formulas meet in the same bits), float32 and float64.

What is not, and why (equal to float32 rounding instead, as tests/kernels/test_projection_plan.py pins):

* lookups along mirrored directions (``projection_sample``, either dtype): grid_sample's weights are
  ``(1 - f, f)``; the mirrored lookup computes ``f' = fl(1 - f)``, whose complement is ``f`` only where ``1 - f``
  is exact (``f >= 1/2`` or few bits); the float64 equirect seam too (core.sampling rounds ``u = 1`` and ``u =
  0`` at different scales);
* area conversions: a row merges the taps of 16 sub-texel directions and sums them in source-memory order,
  which a mirror reverses;
* conversions from a dual paraboloid: eight taps (two halves), whose partial sums a swap of halves regroups;
* conversions to or from the mirror ball: its rim texels hold the singular back direction, where a float64
  rounding of a texel's direction (or of its disc coordinates) moves the taps by more than the float32 rounding
  of the weights absorbs.
"""

from __future__ import annotations

import pytest
import torch

from torchenv._kernels import native
from torchenv.core.projection import PROJECTIONS, convert, get_projection, projection_sample


def flip_w(t):
    return t.flip(-1)


def flip_h(t):
    return t.flip(-2)


def transpose(t):
    return t.transpose(-1, -2)


def rot180(t):
    return t.flip(-1).flip(-2)


def anti(t):  # the anti-diagonal transposition
    return t.flip(-1).flip(-2).transpose(-1, -2)


def rot90(t):
    return t.transpose(-1, -2).flip(-1)


def rot270(t):
    return t.transpose(-1, -2).flip(-2)


def half_turn(t):  # the equirect map turned by pi about +Y: u -> u + 1/2
    return t.roll(t.shape[-1] // 2, -1)


def halves_flip_w(t):  # each paraboloid half mirrored left-right
    s = t.shape[-2]
    return torch.cat([t[..., :s].flip(-1), t[..., s:].flip(-1)], -1)


def swap_halves(t):
    return t.roll(t.shape[-1] // 2, -1)


D4 = [flip_w, flip_h, transpose, rot180, anti, rot90, rot270]
EQUI = [(flip_w, flip_w), (flip_h, flip_h), (half_turn, half_turn), (lambda t: flip_w(half_turn(t)),) * 2,
        (rot180, rot180)]
# (source format, target format, [(source map symmetry, the target map symmetry it becomes)])
CASES = [
    ("octahedral", "octahedral", [(g, g) for g in D4]),
    ("equal-area", "equal-area", [(g, g) for g in D4]),
    ("octahedral", "equal-area", [(g, g) for g in D4]),
    ("equal-area", "octahedral", [(g, g) for g in D4]),
    ("angular", "angular", [(g, g) for g in D4]),
    ("equirect", "equirect", EQUI),
    ("equirect", "octahedral", [(flip_w, flip_h), (half_turn, rot180), (lambda t: flip_w(half_turn(t)), flip_w)]),
    ("equirect", "equal-area", [(flip_w, flip_h), (half_turn, rot180), (lambda t: flip_w(half_turn(t)), flip_w)]),
    ("equirect", "angular", [(flip_w, flip_w), (flip_h, flip_h), (rot180, rot180)]),
    ("equirect", "dual-paraboloid", [(flip_w, halves_flip_w), (flip_h, flip_h), (half_turn, flip_w),
                                     (lambda t: flip_w(half_turn(t)), swap_halves)]),
    ("octahedral", "equirect", [(flip_w, lambda t: flip_w(half_turn(t))), (flip_h, flip_w), (rot180, half_turn)]),
    ("equal-area", "dual-paraboloid", [(flip_w, swap_halves), (flip_h, halves_flip_w), (rot180, flip_w)]),
    ("angular", "equirect", [(flip_w, flip_w), (flip_h, flip_h), (rot180, rot180)]),
]


@pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")
@pytest.mark.parametrize("src, dst, pairs", CASES, ids=[f"{a}-{b}" for a, b, _ in CASES])
def test_fused_bilinear_conversions_are_bit_for_bit_symmetric(src, dst, pairs):
    g = torch.Generator().manual_seed(len(src) * 7 + len(dst))
    for s_src, size in ((12, 10), (9, 13)):  # even and odd sizes: texel centres on and off the mirror lines
        s_src = s_src if src != "equirect" else s_src - 2 * (s_src % 2)  # an even width's half-turn is a roll
        x = torch.rand(2, 3, *get_projection(src).shape(s_src), generator=g)
        base = convert(x, src, dst, size)
        for on_src, on_dst in pairs:
            got = convert(on_src(x).contiguous(), src, dst, size)
            assert torch.equal(got, on_dst(base)), (src, dst, on_src, s_src, size)


def test_one_and_three_channels_sum_alike():
    # the kernel sums one channel as it sums three: a plan's result does not depend on the channel count
    x = torch.rand(1, 3, 12, 12, generator=torch.Generator().manual_seed(3))
    whole = convert(x, "equal-area", "octahedral", 10)
    assert all(torch.equal(convert(x[:, c:c + 1], "equal-area", "octahedral", 10)[:, 0], whole[:, c])
               for c in range(3))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lookups_across_the_octahedral_equator_fold(dtype):
    # The equator (world y = +-0) is where the inner and outer triangles meet: both formulas give the same bits.
    g = torch.Generator().manual_seed(4)
    phi = torch.rand(500, generator=g, dtype=torch.float64) * 6.3
    up = torch.stack([torch.cos(phi), torch.zeros_like(phi), torch.sin(phi)], -1).to(dtype).view(1, 1, -1, 3)
    down = up.clone()
    down[..., 1] = -0.0
    for name in ("octahedral", "equal-area"):
        tex = torch.rand(1, 3, 16, 16, generator=g).to(dtype)
        assert torch.equal(projection_sample(tex, up, name), projection_sample(tex, down, name)), name


def test_lookups_across_the_equirect_seam():
    # u = 0 (z = +0) and u = 1 (z = -0) read the same texels with the same weights (float32: the fused kernel)
    g = torch.Generator().manual_seed(5)
    tex = torch.rand(2, 3, 16, 32, generator=g)
    y = torch.linspace(-0.999, 0.999, 301)
    plus = torch.stack([torch.sqrt(1 - y * y), y, torch.zeros_like(y)], -1).view(1, 1, -1, 3)
    minus = plus.clone()
    minus[..., 2] = -0.0
    assert torch.equal(projection_sample(tex, plus, "equirect"), projection_sample(tex, minus, "equirect"))
    assert set(PROJECTIONS) >= {"equirect", "octahedral", "equal-area"}
