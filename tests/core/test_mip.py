"""Pole-aware mip pyramids, the baselines, cube mip chains, and lookups through them with a level of detail."""

from __future__ import annotations

import math

import pytest
import torch

import torchenv.core.mip as mip
from torchenv.core.geometry import equirect_dirs
from torchenv.core.mip import (
    CubeMipChain,
    PoleAwareMipPyramid,
    cube_mip_chain,
    naive_pyramid,
    pole_aware_pyramid,
    sin_weighted_pyramid,
)
from torchenv.core.sampling import CubeSample, RadialSample, cube_sample, radial_sample
from torchenv.testing.reference import brute_force_level, caps_env, disc_maps, psnr, second_moment, smooth_env

PYRAMIDS = (pole_aware_pyramid, naive_pyramid, sin_weighted_pyramid)


def env_map(env, height: int, dtype=torch.float64) -> torch.Tensor:
    """``(1, 3, H, 2H)`` closed-form environment at the texel centres."""
    return env(equirect_dirs(height, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0).to(dtype)


def band_psnr(a: torch.Tensor, ref: torch.Tensor) -> dict[str, float]:
    """PSNR over the polar band (|lat| > 60) and the equatorial band (|lat| < 30); NaN where a band is empty."""
    h = ref.shape[-2]
    lat = 90 - (torch.arange(h, dtype=torch.float64) + 0.5) * 180 / h
    out = {}
    for name, rows in (("pole", lat.abs() > 60), ("equator", lat.abs() < 30)):
        out[name] = psnr(a, ref, rows.view(-1, 1).expand(h, 2 * h)) if rows.any() else math.nan
    return out


@pytest.fixture
def small_blocks(monkeypatch):
    """Make an 8-row level use the separable bulk with two matmul blocks (the paths of big maps, in small)."""
    monkeypatch.setattr(mip, "_SMALL", 2)
    monkeypatch.setattr(mip, "_POLE_ROWS", 1)
    monkeypatch.setattr(mip, "_BLOCK", 4)
    monkeypatch.setattr(mip, "_DENSE", 1)
    mip._plan_cpu.cache_clear()
    mip._plan.cache_clear()
    yield
    mip._plan_cpu.cache_clear()
    mip._plan.cache_clear()


# --------------------------------------------------------------------------------------------- shapes, dtypes


@pytest.mark.parametrize("fn", PYRAMIDS)
def test_shapes_down_to_1x2(fn) -> None:
    levels = fn(torch.rand(2, 5, 16, 32))
    assert [tuple(t.shape) for t in levels] == [(2, 5, 16 >> k, 32 >> k) for k in range(5)]
    # the baselines stop at the first odd height; the pole-aware levels go on at ceil(h / 2) rows
    tail = [(2, 4), (1, 2)] if fn is pole_aware_pyramid else []
    assert [tuple(t.shape[-2:]) for t in fn(torch.rand(1, 1, 12, 24))] == [(12, 24), (6, 12), (3, 6), *tail]
    one = torch.rand(1, 3, 1, 2)
    assert len(fn(one)) == 1 and fn(one)[0] is one  # a 1x2 map is its own pyramid
    assert len(fn(torch.rand(1, 3, 16, 32), levels=2)) == 2
    with pytest.raises(ValueError, match="at most 5 levels"):
        fn(torch.rand(1, 3, 16, 32), levels=6)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        pole_aware_pyramid(torch.rand(1, 3, 8, 8))
    with pytest.raises(TypeError, match="floating"):
        pole_aware_pyramid(torch.ones(1, 1, 4, 8, dtype=torch.int64))
    with pytest.raises(ValueError, match="sigma"):
        pole_aware_pyramid(torch.rand(1, 1, 4, 8), sigma=0.0)
    with pytest.raises(ValueError, match=r"\(B, 6, C, S, S\)"):
        cube_mip_chain(torch.rand(1, 5, 3, 4, 4))


def test_module_equals_function_and_batches_are_independent() -> None:
    x = torch.rand(3, 4, 32, 64)
    got = PoleAwareMipPyramid(levels=4)(x)
    want = pole_aware_pyramid(x, levels=4)
    assert len(got) == 4
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)
    single = pole_aware_pyramid(x[1:2, 2:3], levels=4)
    for g, s in zip(got, single, strict=True):
        torch.testing.assert_close(g[1:2, 2:3], s, rtol=1e-5, atol=1e-6)


def test_non_contiguous_input() -> None:
    x = torch.rand(1, 16, 32, 3).permute(0, 3, 1, 2)
    assert not x.is_contiguous()
    for g, w in zip(pole_aware_pyramid(x), pole_aware_pyramid(x.contiguous()), strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_input_is_filtered_in_float32(dtype) -> None:
    x = torch.rand(1, 3, 64, 128)
    got = pole_aware_pyramid(x.to(dtype))
    want = pole_aware_pyramid(x.to(dtype).float())
    assert all(t.dtype == dtype for t in got)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g.float(), w.to(dtype).float(), rtol=0, atol=0)


@pytest.mark.parametrize("fn", PYRAMIDS)
@pytest.mark.parametrize("height", [8, 64, 128])
def test_constant_map_stays_constant(fn, height: int) -> None:
    """Every level is a normalised weighted mean: a constant (energy) is kept exactly at all levels."""
    for t in fn(torch.full((1, 2, height, 2 * height), 3.25)):
        torch.testing.assert_close(t, torch.full_like(t, 3.25), rtol=0, atol=1e-5)


# --------------------------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("env", [caps_env, smooth_env])
def test_matches_brute_force_and_beats_the_baselines_near_the_poles(env) -> None:
    """64x128: level 1 has the separable bulk and the exact polar rows, level 2 one recursive step."""
    x = env_map(env, 64)
    ours = pole_aware_pyramid(x.float())
    naive, sin_w = naive_pyramid(x), sin_weighted_pyramid(x)
    for k in range(1, len(ours)):
        ref = brute_force_level(x, k)
        o, n, s = band_psnr(ours[k], ref), band_psnr(naive[k], ref), band_psnr(sin_w[k], ref)
        assert psnr(ours[k], ref) > 45, k
        if not math.isnan(o["pole"]):
            assert o["pole"] >= max(n["pole"], s["pole"]) + 6, (k, o, n, s)
        if not math.isnan(o["equator"]):
            assert o["equator"] >= max(n["equator"], s["equator"]) - 0.5, (k, o, n, s)


def test_matches_brute_force_on_a_larger_map_rows() -> None:
    """128x256 through the recursion (levels 1-3) and the dense small levels, on a few polar/equator rows."""
    x = env_map(caps_env, 128)
    ours = pole_aware_pyramid(x.float())
    for k in range(1, len(ours)):
        hk = 128 >> k
        rows = sorted({0, 1, 2, 3, hk // 6, hk // 2} & set(range(hk)))
        ref = brute_force_level(x, k, rows=rows)
        assert psnr(ours[k][..., rows, :], ref) > 40, k


def test_float64_matches_brute_force_tightly() -> None:
    x = env_map(smooth_env, 32)
    for k, t in enumerate(pole_aware_pyramid(x)):
        torch.testing.assert_close(t, brute_force_level(x, k), rtol=0, atol=1e-12)


def test_exact_and_bulk_paths_agree(small_blocks) -> None:
    """The separable bulk (forced onto an 8-row level, two matmul blocks) against the brute force.

    Only its row widths are approximate: a map constant along rows comes out exact (to the tap truncation).
    """
    rows = torch.rand(1, 2, 16, 1, dtype=torch.float64).expand(1, 2, 16, 32)
    torch.testing.assert_close(pole_aware_pyramid(rows, levels=2)[1], brute_force_level(rows, 1),
                               rtol=0, atol=1e-6)  # the tap truncation and the row-mass approximation
    x = env_map(smooth_env, 16)
    assert psnr(pole_aware_pyramid(x, levels=2)[1], brute_force_level(x, 1)) > 60


# --------------------------------------------------------------------------------------------- isotropy


def test_isotropy_of_a_disc_at_level_4() -> None:
    """Same angular spread at latitudes 0, 45, 75, 85 (within 10%); the naive chain's shrinks near the pole.

    576 rows: level 4 has 5-degree texels, so all four latitudes sit on a texel edge (same vertical sampling);
    four longitudes spread over one texel average out the horizontal sampling.
    """
    height, radius = 576, math.radians(1.25)
    lons = [0.3 + (j + 0.5) / 4 * math.radians(5) for j in range(4)]
    ours, naive = {}, {}
    for lat in (0, 45, 75, 85):
        maps, centres = disc_maps(height, lat, radius, lons)
        ours[lat] = second_moment(pole_aware_pyramid(maps.float(), levels=5)[4], centres)
        naive[lat] = second_moment(naive_pyramid(maps, levels=5)[4], centres)
    spread = max(abs(m / ours[0] - 1) for m in ours.values())
    assert spread < 0.10, ours
    assert max(abs(m / naive[0] - 1) for m in naive.values()) > 0.15, naive  # the failure we fix


def test_naive_chain_keeps_detail_at_the_pole() -> None:
    """A level's polar row is one footprint wide: ours is nearly constant along it, the naive chain's is not."""
    x = env_map(caps_env, 128).float()[:, :1]
    x = x + 0.5 * torch.sin(torch.arange(256) * (2 * math.pi / 256) * 8)  # 8 cycles per row, everywhere
    for k in (2, 3):
        ours, naive = pole_aware_pyramid(x)[k][0, 0, 0], naive_pyramid(x)[k][0, 0, 0]
        assert ours.std() < 0.02 * naive.std(), k


# --------------------------------------------------------------------------------------------- gradients


def test_gradcheck_float64() -> None:
    x = torch.rand(1, 2, 8, 16, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: tuple(pole_aware_pyramid(t)[1:]), (x,))


def test_gradcheck_float64_bulk_path(small_blocks) -> None:
    x = torch.rand(1, 1, 16, 32, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: pole_aware_pyramid(t, levels=2)[1], (x,), fast_mode=True)


# --------------------------------------------------------------------------------------------- lookups with a lod


def _dirs(b: int = 1, h: int = 6, w: int = 7) -> torch.Tensor:
    d = torch.randn(b, h, w, 3, dtype=torch.float64)
    d[:, 0, :6] = torch.tensor([[0, 1, 0], [0, -1, 0], [-1, 0, 0.0], [-1, 0, -0.0], [1, 0, 0.0], [1, 0, -0.0]])
    return d.float()


@pytest.fixture
def pyramid() -> list[torch.Tensor]:
    return pole_aware_pyramid(torch.rand(2, 3, 16, 32))


def test_trilinear_integer_and_fractional_levels(pyramid) -> None:
    d = _dirs(2)
    per_level = [radial_sample(t, d, "bilinear") for t in pyramid]
    trilinear = RadialSample("linear-mipmap-linear")
    torch.testing.assert_close(trilinear(pyramid, d, 0.0), per_level[0])
    for k in range(len(pyramid)):
        torch.testing.assert_close(trilinear(pyramid, d, float(k)), per_level[k])
    torch.testing.assert_close(trilinear(pyramid, d, 1.25), 0.75 * per_level[1] + 0.25 * per_level[2])
    torch.testing.assert_close(RadialSample("linear-mipmap-linear", bias=1.0)(pyramid, d, 0.25),
                               0.75 * per_level[1] + 0.25 * per_level[2])
    torch.testing.assert_close(radial_sample(pyramid, d, "linear-mipmap-nearest", 1.4), per_level[1])
    # Beyond the pyramid and negative levels clamp.
    torch.testing.assert_close(trilinear(pyramid, d, 100.0), per_level[-1])
    torch.testing.assert_close(trilinear(pyramid, d, -3.0), per_level[0])
    torch.testing.assert_close(trilinear(pyramid, d, torch.tensor([-5.0, 50.0])),
                               torch.stack([per_level[0][0], per_level[-1][1]]))


def test_trilinear_per_pixel_lod_equals_per_level_sampling(pyramid) -> None:
    d = _dirs(2)
    lod = torch.rand(2, 6, 7) * 6 - 1  # below 0 and beyond the last level (4) too
    lod[0, 1, :3] = torch.tensor([0.0, 2.0, 4.0])
    per_level = torch.stack([radial_sample(t, d, "bilinear") for t in pyramid])  # (L, B, C, h, w)
    lv = lod.clamp(0, len(pyramid) - 1)
    l0 = lv.floor().long()
    l1 = (l0 + 1).clamp(max=len(pyramid) - 1)
    pick = lambda idx: per_level.gather(0, idx.unsqueeze(0).unsqueeze(2).expand(1, 2, 3, 6, 7))[0]  # noqa: E731
    want = pick(l0) + (lv - l0).unsqueeze(1) * (pick(l1) - pick(l0))
    torch.testing.assert_close(radial_sample(pyramid, d, "linear-mipmap-linear", lod), want)


def test_lookup_guarantees_through_the_pyramid(pyramid) -> None:
    """Seam (both signed zeros) and poles give one value; gradients are finite there; float16 works."""
    levels = [t.detach().requires_grad_() for t in pyramid]
    d = _dirs(2).requires_grad_()
    lod = torch.full((2, 6, 7), 1.5, requires_grad=True)
    out = radial_sample(levels, d, "linear-mipmap-linear", lod)
    torch.testing.assert_close(out[..., 0, 2], out[..., 0, 3], rtol=0, atol=0)  # seam, z = +0 / -0
    torch.testing.assert_close(out[..., 0, 4], out[..., 0, 5], rtol=0, atol=0)  # the wrap, z = +0 / -0
    out.square().sum().backward()
    assert all(torch.isfinite(t.grad).all() for t in (*levels, d, lod))
    d = d.detach()
    half = radial_sample([t.half() for t in pyramid], d, "linear-mipmap-linear", 1.5)
    assert half.dtype == torch.float16
    torch.testing.assert_close(half.float(), radial_sample(pyramid, d, "linear-mipmap-linear", 1.5),
                               rtol=0, atol=2e-3)


def test_1x2_map_and_nan_zero_directions() -> None:
    one = pole_aware_pyramid(torch.rand(1, 3, 1, 2))
    d = torch.tensor([[[[0.0, 0.0, 0.0], [math.nan, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.2, 0.3]]]])
    out = radial_sample(one, d, "linear-mipmap-linear", 3.0)
    assert out.shape == (1, 3, 1, 4) and torch.isfinite(out).all()
    torch.testing.assert_close(out[..., 0], out[..., 2])  # zero / NaN directions look up +Y
    torch.testing.assert_close(out[..., 1], out[..., 2])


# --------------------------------------------------------------------------------------------- cube maps


def test_cube_mip_chain_and_trilinear_cube_sample() -> None:
    cube = torch.rand(2, 6, 3, 8, 8)
    chain = CubeMipChain()(cube)
    assert [tuple(t.shape) for t in chain] == [(2, 6, 3, s, s) for s in (8, 4, 2, 1)]
    torch.testing.assert_close(chain[1][0, 2, 1, 0, 0], cube[0, 2, 1, :2, :2].mean())
    d = _dirs(2)
    per_level = [cube_sample(t, d, "bilinear") for t in chain]
    for k in range(len(chain)):
        torch.testing.assert_close(CubeSample("linear-mipmap-linear")(chain, d, float(k)), per_level[k])
    torch.testing.assert_close(cube_sample(chain, d, "linear-mipmap-linear", 0.5),
                               0.5 * (per_level[0] + per_level[1]))
    torch.testing.assert_close(cube_sample(chain, d, "linear-mipmap-linear", 9.0), per_level[-1])
    torch.testing.assert_close(cube_sample(chain, d, "linear-mipmap-linear", -1.0), per_level[0])
    for t in cube_mip_chain(torch.full((1, 6, 2, 4, 4), 0.7)):
        torch.testing.assert_close(t, torch.full_like(t, 0.7))
    assert cube_mip_chain(cube.half())[2].dtype == torch.float16


def test_cube_texel_solid_angles_within_a_block_are_close() -> None:
    """The docstring's claim: in a 2x2 block the four texels' solid angles differ by less than 6/S."""
    from torchenv.core.geometry import cube_texel_solid_angle

    for s in (2, 4, 8, 16, 64, 256):
        w = cube_texel_solid_angle(s).view(s // 2, 2, s // 2, 2)
        spread = (w.amax((1, 3)) / w.amin((1, 3)) - 1).max()
        assert spread < 6 / s, (s, spread)


def test_non_power_of_two_height() -> None:
    """96 rows: the bulk's blocks need padding (48 rows); below the odd height 3, levels of ceil(h / 2) rows."""
    x = env_map(caps_env, 96)
    ours = pole_aware_pyramid(x.float())
    assert [t.shape[-2] for t in ours] == [96, 48, 24, 12, 6, 3, 2, 1]
    for k in range(1, len(ours)):
        hk = ours[k].shape[-2]
        rows = sorted({0, 1, 2, hk // 3, hk // 2} & set(range(hk)))
        assert psnr(ours[k][..., rows, :], brute_force_level(x, k, rows=rows)) > 40, k


@pytest.mark.parametrize("height", [97, 75, 45])
def test_odd_heights_get_every_level_of_the_same_kernel(height) -> None:
    """Odd heights used to stop the chain at level 0: their levels are ceil(H / 2^k) rows of the same kernel
    K_k, as accurate against the direct sum as the halving chains (> 40 dB, as above), and a constant map stays
    constant to float64 rounding (each texel divided by its own kernel mass)."""
    x = env_map(caps_env, height)
    ours = pole_aware_pyramid(x)
    assert [t.shape[-2] for t in ours] == mip.level_heights(height)
    assert ours[1].shape[-2] == (height + 1) // 2 and ours[-1].shape[-2:] == (1, 2)
    for k in range(1, len(ours)):
        hk = ours[k].shape[-2]
        rows = sorted({0, 1, 2, hk // 3, hk // 2, hk - 1} & set(range(hk)))
        assert psnr(ours[k][..., rows, :], brute_force_level(x, k, rows=rows)) > 40, k
    ones = pole_aware_pyramid(torch.full((1, 1, height, 2 * height), 3.0, dtype=torch.float64))
    assert all((t - 3).abs().max() < 1e-13 for t in ones)


@pytest.mark.parametrize("hp", [33, 65])
def test_odd_step_is_the_exact_discrete_kernel(hp) -> None:
    """One step from an odd level, against the dense float64 vMF sum over every source texel: exact (1e-9,
    the vertical tail beyond 4.5 sigma) on the rows with per-pair weights, and elsewhere within the separable
    bulk's approximation, as the halving step is on white noise of one row more (the same output rows)."""
    h = (hp + 1) // 2
    kappa = mip._kappa_step(2 * hp, 1, 2, 0.5)
    x = torch.rand(2, hp, 2 * hp, generator=torch.Generator().manual_seed(hp), dtype=torch.float64)
    ref = (x.reshape(2, -1) @ torch.as_tensor(mip._dense_cpu(hp, h, kappa))).view(2, h, 2 * h)
    out = mip._resample_step(x, h, kappa)
    pole = mip._resample_plan_cpu(hp, h, kappa).pole
    assert 1 <= pole < h // 2
    err = (out - ref).abs()
    assert err[:, :pole].max() < 1e-9 and err[:, h - pole :].max() < 1e-9
    even = torch.rand(2, hp + 1, 2 * hp + 2, generator=torch.Generator().manual_seed(hp), dtype=torch.float64)
    halving = (mip._step(even, kappa) - (even.reshape(2, -1) @ torch.as_tensor(
        mip._dense_cpu(hp + 1, h, kappa))).view(2, h, 2 * h)).abs().max()
    assert 1e-4 < err.max() < 1.5 * halving < 0.015


@pytest.mark.parametrize("hp", [9, 33])
def test_odd_step_gradcheck(hp) -> None:
    """float64 gradcheck of the resampling step: all rows exact (9 -> 5), and pole rows with the bulk (33 -> 17)."""
    h = (hp + 1) // 2
    kappa = mip._kappa_step(2 * hp, 1, 2, 0.5)
    x = torch.rand(1, hp, 2 * hp, generator=torch.Generator().manual_seed(2), dtype=torch.float64,
                   requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: mip._resample_step(t, h, kappa), (x,), fast_mode=True)
