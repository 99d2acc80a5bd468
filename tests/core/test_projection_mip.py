"""Mip pyramids of every format (``projection_pyramid``) and the mip modes of ``projection_sample``.

References: exact sums (a level's integral, radiance times solid angle, is level 0's: each coarse texel's solid
angle is its children's), constants, the bilinear lookup of a level (a whole-number lod reads exactly that
level), the documented clamping, and finite differences (``gradcheck``).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

from torchenv.core.projection import (
    PROJECTIONS,
    ProjectionSample,
    get_projection,
    projection_pyramid,
    projection_sample,
)

NAMES = list(PROJECTIONS)
FORMATS = [n for n in NAMES if n != "equirect"]
F64 = torch.float64


def _map(name: str, size: int, b: int = 1, c: int = 2, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, c, *get_projection(name).shape(size), generator=g, dtype=F64)


def _unit(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=-1)


@pytest.mark.parametrize("name", NAMES)
def test_every_level_keeps_the_integral_and_the_region(name):
    proj = get_projection(name)
    tex = _map(name, 32, b=2)
    levels = projection_pyramid(tex, name)
    assert [t.shape[-2] for t in levels] == [32, 16, 8, 4, 2, 1]
    want = (tex * proj.texel_solid_angle(32)).sum((-2, -1))
    for t in levels[1:]:
        s = t.shape[-2]
        got = (t * proj.texel_solid_angle(s)).sum((-2, -1))
        torch.testing.assert_close(got, want, rtol=1e-13, atol=0)
        assert torch.equal(t[..., ~proj.valid_mask(s)], torch.zeros_like(t[..., ~proj.valid_mask(s)]))
        assert (t[..., proj.valid_mask(s)] > 0).all()  # positive content: every valid texel reads some


@pytest.mark.parametrize("name", NAMES)
def test_a_constant_stays_constant_on_every_level_and_lod(name):
    proj = get_projection(name)
    tex = torch.full((1, 3, *proj.shape(16)), 0.625, dtype=F64)
    levels = projection_pyramid(tex, name)
    for t in levels:
        valid = proj.valid_mask(t.shape[-2])
        torch.testing.assert_close(t[..., valid], torch.full_like(t[..., valid], 0.625), rtol=1e-14, atol=0)
    d = _unit(300, 1).view(1, 1, -1, 3)
    lod = torch.linspace(-1, 6, 300, dtype=F64).view(1, 1, -1)
    for mode in ("trilinear", "linear-mipmap-nearest"):
        out = projection_sample(levels, d, name, mode, lod=lod)
        torch.testing.assert_close(out, torch.full_like(out, 0.625), rtol=1e-13, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_whole_lods_read_their_level_and_fractions_blend(name):
    tex = _map(name, 16, b=2, seed=3)
    levels = projection_pyramid(tex, name)
    d = _unit(200, 4).view(2, 4, 25, 3)
    per_level = [projection_sample(t, d, name) for t in levels]
    # The new formats look levels up as maps of their own (the same arithmetic: equal to rounding of the
    # blend); equirect pyramids are read from radial_sample's packed atlas, whose coordinates round otherwise.
    tol = 1e-13 if name == "equirect" else 1e-15
    for k, want in enumerate(per_level):
        for lod in (float(k), torch.full((2,), float(k), dtype=F64), torch.full((2, 4, 25), float(k), dtype=F64)):
            torch.testing.assert_close(projection_sample(levels, d, name, "trilinear", lod=lod), want,
                                       rtol=0, atol=tol)
    blend = per_level[1] + 0.25 * (per_level[2] - per_level[1])
    torch.testing.assert_close(projection_sample(levels, d, name, "linear-mipmap-linear", lod=1.25), blend,
                               rtol=0, atol=tol)
    per_pixel = torch.tensor([1.25, 1.6], dtype=F64).view(2, 1, 1).expand(2, 4, 25)
    got = projection_sample(levels, d, name, "trilinear", lod=per_pixel)
    torch.testing.assert_close(got[1], (per_level[1] + 0.6 * (per_level[2] - per_level[1]))[1], rtol=0, atol=tol)
    torch.testing.assert_close(got[0], blend[0], rtol=0, atol=tol)
    # linear-mipmap-nearest rounds to the nearest level; a single map is made into its pyramid
    torch.testing.assert_close(projection_sample(levels, d, name, "linear-mipmap-nearest", lod=1.6), per_level[2],
                               rtol=0, atol=tol)
    torch.testing.assert_close(projection_sample(tex, d, name, "trilinear", lod=1.25), blend, rtol=0, atol=tol)


def test_lod_clamping_nan_and_errors():
    tex = _map("octahedral", 8)
    levels = projection_pyramid(tex, "octahedral")
    d = _unit(30, 5).view(1, 1, 30, 3)
    top = projection_sample(levels[-1], d, "octahedral")
    bottom = projection_sample(levels[0], d, "octahedral")
    assert torch.equal(projection_sample(levels, d, "octahedral", "trilinear", lod=99.0), top)
    assert torch.equal(projection_sample(levels, d, "octahedral", "trilinear", lod=-2.0), bottom)
    lod = torch.tensor([math.nan, -math.inf, math.inf], dtype=F64).repeat(10).view(1, 1, 30)
    got = projection_sample(levels, d, "octahedral", "trilinear", lod=lod)
    torch.testing.assert_close(got[..., 0::3], bottom[..., 0::3], rtol=0, atol=0)
    torch.testing.assert_close(got[..., 1::3], bottom[..., 1::3], rtol=0, atol=0)
    torch.testing.assert_close(got[..., 2::3], top[..., 2::3], rtol=0, atol=0)
    with pytest.raises(ValueError, match="lod must be a number, \\(B,\\) or \\(B, h, w\\)"):
        projection_sample(levels, d, "octahedral", "trilinear", lod=torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="lod must be a finite number"):
        projection_sample(levels, d, "octahedral", "trilinear", lod=math.nan)
    with pytest.raises(ValueError, match="lod is for the mip modes"):
        projection_sample(tex, d, "octahedral", "bilinear", lod=1.0)
    with pytest.raises(ValueError, match="mask is not taken by the mip mode"):
        projection_sample(_map("angular", 8), d, "angular", "trilinear", mask=torch.ones(8, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match="tex level 1 must be .* of size 4"):
        projection_sample([tex, tex], d, "octahedral", "trilinear")
    with pytest.raises(ValueError, match="tex level 3 must be .* of size 1.5"):
        projection_sample(projection_pyramid(_map("angular", 12), "angular") + [_map("angular", 1)], d, "angular",
                          "trilinear")
    with pytest.raises(ValueError, match="levels must be <= 3 for a map of size 12"):
        projection_pyramid(_map("equal-area", 12), "equal-area", levels=4)
    with pytest.raises(ValueError, match="empty list"):
        projection_sample([], d, "octahedral", "trilinear")
    with pytest.raises(ValueError, match=r"'equal-area' map must be \(B, C, S, S\)"):
        projection_pyramid(torch.rand(1, 3, 8, 16), "equal-area")
    assert len(projection_pyramid(_map("equal-area", 12), "equal-area", levels=2)) == 2


GREAT_CIRCLES = [((1, 0, 0), (0, 1, 0)), ((0, 0, 1), (0, 1, 0)), ((1, 0, 1), (0, 1, 0)), ((1, 0, 0), (0, 0, 1)),
                 ((1, -1, 0.3), (0.2, 1, 1)), ((1, 0, 0.05), (0, 1, 0))]


@pytest.mark.parametrize("name", FORMATS)
def test_every_level_is_continuous_across_folds_seams_and_rims(name):
    tex = _map(name, 16, c=1, seed=6)
    levels = projection_pyramid(tex, name)
    circles = []
    for a, b in GREAT_CIRCLES:
        u = torch.tensor(a, dtype=F64)
        v = torch.tensor(b, dtype=F64)
        u, v = u / u.norm(), v - (v @ u) / (u @ u) * u
        v = v / v.norm()
        t = torch.linspace(0, 2 * math.pi, 20000, dtype=F64).unsqueeze(-1)
        circles.append(torch.cos(t) * u + torch.sin(t) * v)
    d = torch.cat(circles)
    if name in ("angular", "mirrorball"):  # the rim circle is one direction: keep 2 degrees off it
        back = torch.tensor([1.0, 0, 0] if name == "angular" else [-1.0, 0, 0], dtype=F64)
        d = d[(d @ back) < math.cos(math.radians(2))]
    near = (d[1:] - d[:-1]).norm(dim=-1) < 1e-3  # consecutive points of one circle
    for k in range(len(levels)):
        # lod k + 0.5 blends levels k and k + 1: both continuous, whatever folds they cross
        val = projection_sample(levels, d.view(1, 1, -1, 3), name, "trilinear", lod=k + 0.5).view(-1)
        assert torch.isfinite(val).all()
        step = (val[1:] - val[:-1]).abs()[near]
        assert float(step.max()) < 0.05, (name, k, float(step.max()))


@pytest.mark.parametrize("name", FORMATS)
def test_gradients_of_mip_lookups(name):
    tex = _map(name, 4, c=1, seed=7).requires_grad_(True)
    d = torch.cat([_unit(6, 8), torch.tensor([[1.0, 0.02, 0.01], [0.01, -1.0, 0.02], [0.03, 0.02, -1.0]],
                                                dtype=F64)]).view(1, 1, -1, 3)
    lod = torch.tensor([0.0, 0.3, 0.7, 1.2, 1.9, 2.0, 0.5, 1.5, 2.5], dtype=F64).view(1, 1, -1).requires_grad_(True)

    def f(t, lv):
        return projection_sample(projection_pyramid(t, name), d, name, "trilinear", lod=lv)

    assert gradcheck(f, (tex, lod.detach() + 0.01 * (lod.detach() % 1 == 0)))
    out = f(tex, lod)
    out.square().sum().backward()
    assert torch.isfinite(tex.grad).all() and torch.isfinite(lod.grad).all()
    assert ProjectionSample(name, "trilinear")(tex.detach(), d, lod=0.5).shape == (1, 1, 1, 9)


def test_half_and_float32_pyramids():
    tex = _map("equal-area", 16).float()
    levels = projection_pyramid(tex.half(), "equal-area")
    assert all(t.dtype == torch.float16 for t in levels)
    d = _unit(20, 9).view(1, 1, 20, 3).float()
    out = projection_sample(levels, d, "equal-area", "trilinear", lod=1.5)
    assert out.dtype == torch.float16
    ref = projection_sample(projection_pyramid(tex.double(), "equal-area"), d.double(), "equal-area", "trilinear",
                            lod=1.5)
    assert float((out.double() - ref).abs().max()) < 2e-3
