"""The fused conversions between environment-map formats (``core.projection.convert``): each (format pair,
sizes, mode) precomputed once as sparse rows in float64 and applied by ``te_csr_f32``.

References: the torch path in float64 (the definition, where the float32 rounding of its coordinates does not
blur the comparison: the fused rows are that definition evaluated in float64 and rounded once to float32
weights), constant maps (every row sums to one), and the dispatch rules (what must take the torch path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch

from torchenv._kernels import native
from torchenv.core.projection import PROJECTIONS, convert, get_projection
from torchenv.core.projection import Projection as _Base

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")

NAMES = list(PROJECTIONS)
# float32 rounding of a weighted mean of values in [0, 1): the weights' and the sum's roundings, a few ulp
TOL = 4e-7


def _calls() -> int:
    return native.library().functions["te_csr_f32"].calls


def _map(name: str, size: int, b: int = 2, c: int = 3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, c, *get_projection(name).shape(size), generator=g)


@pytest.mark.parametrize("src", NAMES)
@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_fused_conversion_equals_the_float64_definition(src, mode):
    # Every target, odd and even sizes, finer and coarser than the source: every fold, seam and rim crossed.
    x = _map(src, 9 if src != "equirect" else 7, seed=len(src))
    for dst in NAMES:
        for size in (5, 12):
            before = _calls()
            out = convert(x, src, dst, size, mode)
            assert _calls() > before, (src, dst)
            ref = convert(x.double(), src, dst, size, mode)  # float64: the torch path
            assert out.dtype == torch.float32 and out.shape == ref.shape
            assert float((out.double() - ref).abs().max()) <= TOL, (src, dst, size)


def test_constant_maps_stay_constant_inside_the_region():
    # Area rows merge the taps of 16 sub-texel directions: each still sums to one (to float32 rounding).
    for src, dst in [("equirect", "angular"), ("mirrorball", "octahedral"), ("equal-area", "dual-paraboloid"),
                     ("dual-paraboloid", "equirect")]:
        s = 10 if src != "equirect" else 8
        x = torch.full((1, 2, *get_projection(src).shape(s)), 0.75)
        for mode in ("bilinear", "area"):
            out = convert(x, src, dst, 11, mode)
            valid = get_projection(dst).valid_mask(11)
            assert float((out[..., valid] - 0.75).abs().max()) <= 2e-7, (src, dst, mode)
            assert torch.equal(out[..., ~valid], torch.zeros_like(out[..., ~valid]))


def test_what_takes_the_torch_path():
    x = _map("equirect", 8)
    before = _calls()
    with native.disabled():
        convert(x, "equirect", "octahedral", 9)
    convert(x.double(), "equirect", "octahedral", 9)
    # A gradient: the torch path (the kernel has no backward), and it flows.
    xg = x.clone().requires_grad_(True)
    convert(xg, "equirect", "octahedral", 9).sum().backward()
    assert torch.isfinite(xg.grad).all() and float(xg.grad.abs().sum()) > 0
    # A mask: the torch path renormalises the valid taps per lookup.
    ball = _map("mirrorball", 8)
    convert(ball, "mirrorball", "equirect", 6, mask=torch.ones(8, 8, dtype=torch.bool))
    assert _calls() == before

    @dataclass(frozen=True)
    class Flipped(type(get_projection("octahedral"))):  # a user's own format: no stable key for a plan
        pass

    mine = Flipped("octahedral")
    out = convert(x, "equirect", mine, 9)
    assert _calls() == before
    torch.testing.assert_close(out, convert(x, "equirect", "octahedral", 9), rtol=0, atol=2e-6)
    assert isinstance(mine, _Base)


def test_an_inf_texel_stays_in_its_footprint():
    x = _map("equirect", 16, b=1)
    x[0, :, 5, 7] = math.inf  # a sun
    for dst in ("octahedral", "angular", "dual-paraboloid"):
        for mode in ("bilinear", "area"):
            out = convert(x, "equirect", dst, 20, mode)
            assert not out.isnan().any(), (dst, mode)
            assert out.isinf().any() and out.isinf().float().mean() < 0.05


def test_layouts_and_batches():
    x = _map("equal-area", 12, b=3)
    want = convert(x, "equal-area", "dual-paraboloid", 7)
    # channels-last memory, a broadcast batch of one and a batch item alone give the same maps
    got = convert(x.contiguous(memory_format=torch.channels_last), "equal-area", "dual-paraboloid", 7)
    assert torch.equal(got, want)
    assert torch.equal(convert(x[1:2], "equal-area", "dual-paraboloid", 7)[0], want[1])
    assert torch.equal(convert(x[:1].expand(3, -1, -1, -1), "equal-area", "dual-paraboloid", 7)[2], want[0])
    # one plan serves every channel count: the rows address each plane by its stride, summed alike
    one = convert(x[:, 1:2], "equal-area", "dual-paraboloid", 7)
    assert torch.equal(one[:, 0], want[:, 1])
