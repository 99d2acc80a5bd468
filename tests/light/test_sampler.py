"""EnvironmentSampler: importance sampling of equirect maps, against exact sums over the texels.

Every reference here is computed from the map itself (texel values times exact texel solid angles, luminance by
the Rec. 709 weights) with the texel of a direction found by the conventions of ``docs/conventions.md`` written
out again in this file (row from ``acos(y)``, column from ``atan2(z, x)`` wrapped), not by the sampler.
"""

from __future__ import annotations

import math
import threading

import pytest
import torch

from torchenv.core.finite import NonFiniteError
from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle
from torchenv.light.sampler import EnvironmentSampler, luminance

REC709 = torch.tensor([0.2126, 0.7152, 0.0722], dtype=torch.float64)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _sun_map(h: int, radius_deg: float = 3.0, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """(1, 3, h, 2h): a smooth positive sky and a small sun of radiance about 4500 (about 90% of the light)."""
    d = equirect_dirs(h, dtype=torch.float64)
    x, y, z = d.unbind(-1)
    sky = torch.stack([0.2 + 0.3 * (1 - y.abs()), 0.3 + 0.3 * y.clamp(min=0) + 0.1 * x, 0.6 + 0.2 * y + 0.1 * z])
    c = torch.tensor([0.3, 0.6, -0.74], dtype=torch.float64)
    inside = d @ (c / c.norm()) > math.cos(math.radians(radius_deg))
    sun = torch.tensor([5000.0, 4500.0, 3500.0], dtype=torch.float64).view(3, 1, 1)
    return torch.where(inside, sun, sky).unsqueeze(0).to(dtype)


def _texel_of(dirs: torch.Tensor, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(row, column) of directions by the conventions: row 0 at +Y, u = atan2(z, x) / 2pi wrapped to [0, 1)."""
    d = dirs.double()
    d = d / d.norm(dim=-1, keepdim=True)
    x, y, z = d.unbind(-1)
    v = torch.acos(y.clamp(-1, 1)) / math.pi
    u = torch.remainder(torch.atan2(z, x) / (2 * math.pi), 1.0)
    w = 2 * h
    return (v * h).floor().clamp(0, h - 1).long(), (u * w).floor().clamp(0, w - 1).long()


def _density(equi: torch.Tensor) -> torch.Tensor:
    """(B, H, W) density per solid angle the sampler must have: Y / sum(Y omega), Y by Rec. 709."""
    y = (equi.double() * REC709.view(1, 3, 1, 1)).sum(1)
    omega = equirect_texel_solid_angle(equi.shape[2]).view(1, -1, 1)
    return y / (y * omega).sum((1, 2), keepdim=True)


# ------------------------------------------------------------------------------------------------ accuracy


def test_pdf_integrates_to_one() -> None:
    """sum of pdf * solid angle over the texel centres of a 4x finer grid: 1 within 1e-4 (a batch of maps)."""
    h = 32
    maps = torch.cat([_sun_map(h), torch.rand(1, 3, h, 2 * h, generator=_gen(0)), torch.zeros(1, 3, h, 2 * h)])
    sampler = EnvironmentSampler(maps)
    fine = 4 * h
    dirs = equirect_dirs(fine, dtype=torch.float64).unsqueeze(0)
    omega = equirect_texel_solid_angle(fine).view(1, -1, 1)
    total = (sampler.pdf(dirs) * omega).sum((1, 2))
    torch.testing.assert_close(total, torch.ones(3, dtype=torch.float64), rtol=0, atol=1e-4)


def test_monte_carlo_estimate_matches_the_integral() -> None:
    """mean(L / pdf) over 10^6 samples equals sum(L * omega) per channel within 0.5% (and the estimate is tight)."""
    h = 128
    equi = _sun_map(h, radius_deg=4.0)
    dirs, pdf = EnvironmentSampler(equi).sample(10**6, generator=_gen(1))
    i, j = _texel_of(dirs[0], h)
    values = equi[0][:, i, j]  # (3, n): L of each sample's texel, per channel
    est = values / pdf[0]
    exact = (equi[0] * equirect_texel_solid_angle(h).view(1, -1, 1)).sum((1, 2))
    rel = (est.mean(1) - exact).abs() / exact
    assert float(rel.max()) <= 5e-3
    # the bound means something: the estimator's standard error is far below it
    assert float((est.std(1) / math.sqrt(est.shape[1]) / exact).max()) <= 1e-3


def test_variance_far_below_uniform_sampling() -> None:
    """On a map with a small sun: at least 100x less variance than uniform sphere sampling (exact and sampled)."""
    h = 64
    equi = _sun_map(h)
    sampler = EnvironmentSampler(equi)
    omega = equirect_texel_solid_angle(h).view(1, -1, 1)
    centres = equirect_dirs(h, dtype=torch.float64).unsqueeze(0)
    p = sampler.pdf(centres)[0]  # constant over each texel
    for c in range(3):  # each channel: L / pdf is not constant, as L is not proportional to luminance
        lc = equi[0, c]
        integral = float((lc * omega).sum())
        var_importance = float((lc * lc / p * omega).sum()) - integral**2
        var_uniform = 4 * math.pi * float((lc * lc * omega).sum()) - integral**2
        assert var_importance > 0 and var_uniform / var_importance >= 100
    # and by sampling (red channel)
    n = 200_000
    dirs, pdf = sampler.sample(n, generator=_gen(2))
    i, j = _texel_of(dirs[0], h)
    est_importance = equi[0, 0, i, j] / pdf[0]
    u = torch.randn(n, 3, generator=_gen(3), dtype=torch.float64)
    iu, ju = _texel_of(u, h)
    est_uniform = equi[0, 0, iu, ju] * (4 * math.pi)
    assert float(est_uniform.var() / est_importance.var()) >= 100


def test_samples_fall_in_the_texels_of_the_cdf() -> None:
    """Histogram of the texels of 2e5 samples against the exact probabilities (chi-square), zeros never drawn."""
    h, w, n = 8, 16, 200_000
    equi = torch.rand(1, 3, h, w, generator=_gen(4), dtype=torch.float64)
    equi[:, :, 2] = 0  # an unlit row
    equi[:, :, :, 0] = 0  # an unlit column (beside the wrap)
    equi[:, :, 5, 7:10] = 0
    equi[:, :, 6, w - 1] = 0  # the last texel of a lit row
    equi[:, :, 0, 0] = 0  # and of the first row
    equi[:, :, 4, 3] = 20.0  # a bright texel
    sampler = EnvironmentSampler(equi)
    dirs, pdf = sampler.sample(n, generator=_gen(5))
    i, j = _texel_of(dirs[0], h)
    counts = torch.bincount(i * w + j, minlength=h * w).double()
    dens = _density(equi)[0]
    prob = (dens * equirect_texel_solid_angle(h).view(-1, 1)).reshape(-1)
    assert float(prob.sum()) == pytest.approx(1.0, abs=1e-12)
    lit = prob > 0
    assert float(counts[~lit].sum()) == 0
    expected = n * prob[lit]
    chi2 = float(((counts[lit] - expected) ** 2 / expected).sum())
    dof = int(lit.sum()) - 1
    assert chi2 <= dof + 6 * math.sqrt(2 * dof)
    # the returned pdf is the density of the texel the sample lies in, and pdf() agrees with it
    torch.testing.assert_close(pdf[0], dens[i, j], rtol=1e-12, atol=0)
    torch.testing.assert_close(sampler.pdf(dirs), pdf, rtol=0, atol=0)


@pytest.mark.parametrize("texel", [(0, 0), (4, 15), (7, 8), (3, 5)])
def test_one_lit_texel(texel: tuple[int, int]) -> None:
    """One non-zero texel: every sample in its solid angle, uniform there, pdf = 1 / omega (poles, seam, inside)."""
    h, w, n = 8, 16, 50_000
    ti, tj = texel
    equi = torch.zeros(1, 3, h, w, dtype=torch.float64)
    equi[0, :, ti, tj] = torch.tensor([0.5, 2.0, 1.0], dtype=torch.float64)
    sampler = EnvironmentSampler(equi)
    dirs, pdf = sampler.sample(n, generator=_gen(6))
    omega = float(equirect_texel_solid_angle(h)[ti])
    torch.testing.assert_close(pdf, torch.full_like(pdf, 1 / omega), rtol=1e-12, atol=0)
    torch.testing.assert_close(dirs.norm(dim=-1), torch.ones_like(pdf), rtol=0, atol=1e-12)
    x, y, z = dirs[0].unbind(-1)
    cos_lo, cos_hi = math.cos(math.pi * (ti + 1) / h), math.cos(math.pi * ti / h)
    assert float(y.min()) >= cos_lo - 1e-12 and float(y.max()) <= cos_hi + 1e-12
    lon = torch.remainder(torch.atan2(z, x), 2 * math.pi) / (2 * math.pi) * w  # in columns
    assert float(lon.min()) >= tj - 1e-9 and float(lon.max()) <= tj + 1 + 1e-9
    # uniform in cos(colatitude) and in longitude inside the texel: means at the middle (5 sigma)
    band = cos_hi - cos_lo
    assert abs(float(y.mean()) - (cos_lo + cos_hi) / 2) <= 5 * band / math.sqrt(12 * n)
    assert abs(float(lon.mean()) - (tj + 0.5)) <= 5 / math.sqrt(12 * n)
    # pdf() of any direction: 1 / omega inside the texel, 0 elsewhere
    centres = equirect_dirs(h, dtype=torch.float64).unsqueeze(0)
    want = torch.zeros(1, h, w, dtype=torch.float64)
    want[0, ti, tj] = 1 / omega
    torch.testing.assert_close(sampler.pdf(centres), want, rtol=1e-12, atol=0)


def test_zero_map_samples_uniformly() -> None:
    n = 200_000
    sampler = EnvironmentSampler(torch.zeros(1, 3, 8, 16))
    dirs, pdf = sampler.sample(n, generator=_gen(7))
    assert bool(torch.isfinite(dirs).all()) and bool(torch.isfinite(pdf).all())
    torch.testing.assert_close(pdf, torch.full_like(pdf, 1 / (4 * math.pi)), rtol=1e-6, atol=0)
    other = sampler.pdf(torch.randn(1, 100, 3, generator=_gen(8)))
    torch.testing.assert_close(other, torch.full_like(other, 1 / (4 * math.pi)), rtol=1e-6, atol=0)
    d = dirs[0].double()
    for k in range(3):  # uniform on the sphere: E[d_k] = 0, E[d_k^2] = 1/3 (Var(d_k^2) = 4/45)
        assert abs(float(d[:, k].mean())) <= 5 / math.sqrt(3 * n)
        assert abs(float((d[:, k] ** 2).mean()) - 1 / 3) <= 5 * math.sqrt(4 / 45 / n)


def test_pdf_follows_the_conventions() -> None:
    """pdf at every texel centre (by the documented inverse map) is that texel's Y / sum(Y omega)."""
    h = 16
    equi = torch.rand(2, 3, h, 2 * h, generator=_gen(9), dtype=torch.float64) + _sun_map(h)
    sampler = EnvironmentSampler(equi)
    j, i = torch.meshgrid(torch.arange(2 * h), torch.arange(h), indexing="xy")
    u, v = (j + 0.5) / (2 * h), (i + 0.5) / h
    centres = torch.stack([torch.sin(math.pi * v) * torch.cos(2 * math.pi * u), torch.cos(math.pi * v),
                           torch.sin(math.pi * v) * torch.sin(2 * math.pi * u)], -1).double()
    torch.testing.assert_close(sampler.pdf(centres.unsqueeze(0)), _density(equi), rtol=1e-12, atol=0)
    dens = _density(equi)
    w = 2 * h
    special = torch.tensor([
        [0.0, 1.0, 0.0],  # +Y: row 0 (longitude 0 on the axis: column 0)
        [0.0, -1.0, 0.0],  # -Y: the last row
        [-1.0, 0.1, 0.0], [-1.0, 0.1, -0.0],  # the -X meridian with both zeros: column W / 2
        [1.0, -0.1, 1e-9],  # just past +X towards +Z: column 0
        [1.0, -0.1, -1e-9],  # just before +X: column W - 1 (the wrap)
        [0.0, 0.0, 1.0],  # +Z: u = 0.25
    ], dtype=torch.float64)
    rows = [0, h - 1, h // 2 - 1, h // 2 - 1, h // 2, h // 2, h // 2]
    cols = [0, 0, w // 2, w // 2, 0, w - 1, w // 4]
    got = sampler.pdf(special.unsqueeze(0))
    for k, (r, c) in enumerate(zip(rows, cols, strict=True)):
        torch.testing.assert_close(got[:, k], dens[:, r, c], rtol=1e-12, atol=0)


def test_pdf_of_degenerate_and_scaled_directions() -> None:
    sampler = EnvironmentSampler(_sun_map(16))
    nan, inf = float("nan"), float("inf")
    bad = torch.tensor([[[0.0, 0.0, 0.0], [-0.0, -0.0, -0.0], [nan, 0, 0], [1, nan, 1], [inf, 0, 0], [0, -inf, 1]]])
    torch.testing.assert_close(sampler.pdf(bad), torch.zeros(1, 6, dtype=torch.float64), rtol=0, atol=0)
    d = torch.randn(1, 50, 3, generator=_gen(10), dtype=torch.float64)
    for scale in (1e-300, 1e-30, 3.0, 1e300):
        torch.testing.assert_close(sampler.pdf(d * scale), sampler.pdf(d), rtol=0, atol=0)
    f = d.float()
    for scale in (1e-40, 1e-20, 1e30):  # float32, subnormal included
        torch.testing.assert_close(sampler.pdf(f * scale), sampler.pdf(f), rtol=0, atol=0)


# ------------------------------------------------------------------------------------------------ the object


def test_batched_maps_are_independent() -> None:
    h = 16
    maps = torch.cat([_sun_map(h, radius_deg=8.0), torch.zeros(1, 3, h, 2 * h),
                      torch.rand(1, 3, h, 2 * h, generator=_gen(11))])
    sampler = EnvironmentSampler(maps)
    dirs, pdf = sampler.sample(5000, generator=_gen(12))
    assert dirs.shape == (3, 5000, 3) and pdf.shape == (3, 5000)
    for b in range(3):
        single = EnvironmentSampler(maps[b : b + 1])
        torch.testing.assert_close(single.pdf(dirs[b : b + 1]), pdf[b : b + 1], rtol=1e-12, atol=0)
    # a batch of one direction set broadcasts over the maps
    probe = torch.randn(1, 7, 3, generator=_gen(13), dtype=torch.float64)
    got = sampler.pdf(probe)
    assert got.shape == (3, 7)
    for b in range(3):
        torch.testing.assert_close(got[b], EnvironmentSampler(maps[b : b + 1]).pdf(probe)[0], rtol=1e-12, atol=0)
    # each map's samples follow its own map: the share of the sun map's brightest texel (5 sigma)
    prob = (_density(maps[:1])[0] * equirect_texel_solid_angle(h).view(-1, 1)).reshape(-1)
    top = int(prob.argmax())
    i, j = _texel_of(dirs[0], h)
    share = float((i * 2 * h + j == top).double().mean())
    p = float(prob[top])
    assert p > 0.3 and abs(share - p) <= 5 * math.sqrt(p * (1 - p) / 5000)


def test_deterministic_and_thread_safe() -> None:
    sampler = EnvironmentSampler(_sun_map(16, dtype=torch.float32))
    first = sampler.sample(20_000, generator=_gen(14))
    again = sampler.sample(20_000, generator=_gen(14))
    for a, b in zip(first, again, strict=True):
        assert torch.equal(a, b)
    seeds = list(range(20, 26))
    alone = {s: sampler.sample(20_000, generator=_gen(s)) for s in seeds}
    shared: dict[int, tuple] = {}

    def work(seed: int) -> None:
        shared[seed] = sampler.sample(20_000, generator=_gen(seed))

    threads = [threading.Thread(target=work, args=(s,)) for s in seeds]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s in seeds:
        for a, b in zip(alone[s], shared[s], strict=True):
            assert torch.equal(a, b)


def test_dtypes_shapes_and_empty() -> None:
    equi = _sun_map(8, dtype=torch.float32)
    for dtype, out in ((torch.float32, torch.float32), (torch.float64, torch.float64),
                       (torch.float16, torch.float32), (torch.bfloat16, torch.float32)):
        sampler = EnvironmentSampler(equi.to(dtype))
        dirs, pdf = sampler.sample(1000, generator=_gen(15))
        assert dirs.dtype == pdf.dtype == out == sampler.dtype
        assert bool((pdf > 0).all()) and bool(torch.isfinite(dirs).all())
        torch.testing.assert_close(dirs.norm(dim=-1).double(), torch.ones(1, 1000, dtype=torch.float64),
                                   rtol=0, atol=1e-6)
        assert sampler.pdf(dirs).dtype == out
    sampler = EnvironmentSampler(equi)
    assert sampler.batch == 1 and sampler.shape == (8, 16) and sampler.device == torch.device("cpu")
    assert "EnvironmentSampler" in repr(sampler)
    assert sampler.sample(0)[0].shape == (1, 0, 3) and sampler.sample(0)[1].shape == (1, 0)
    assert sampler.sample(1, generator=_gen(0))[0].shape == (1, 1, 3)
    empty = EnvironmentSampler(torch.rand(0, 3, 4, 8))
    assert empty.sample(10)[0].shape == (0, 10, 3)
    assert empty.pdf(torch.randn(1, 5, 3)).shape == (0, 5)
    assert sampler.pdf(torch.randn(1, 2, 3, 4, 3)).shape == (1, 2, 3, 4)
    tiny = EnvironmentSampler(torch.tensor([[[[1.0, 3.0]]]]))  # a 1 x 2 map: two hemispheres of 2pi each
    dirs, pdf = tiny.sample(4000, generator=_gen(16))
    z = dirs[0, :, 2]  # column 1 (u in [0.5, 1)) is z < 0
    assert abs(float((z < 0).double().mean()) - 0.75) < 0.03
    torch.testing.assert_close(pdf[0], torch.where(z < 0, 3.0, 1.0) / (8 * math.pi), rtol=1e-6, atol=0)


def test_luminance_weights() -> None:
    rgb = torch.rand(2, 3, 4, 8, generator=_gen(17), dtype=torch.float64)
    torch.testing.assert_close(luminance(rgb), (rgb * REC709.view(1, 3, 1, 1)).sum(1), rtol=1e-12, atol=0)
    for c in (1, 2, 4):  # other channel counts: the mean
        x = torch.rand(1, c, 4, 8, generator=_gen(18))
        torch.testing.assert_close(luminance(x), x.double().mean(1), rtol=1e-6, atol=0)
    two = torch.rand(1, 2, 8, 16, generator=_gen(19), dtype=torch.float64)
    y = two.mean(1)
    omega = equirect_texel_solid_angle(8).view(1, -1, 1)
    dens = EnvironmentSampler(two).pdf(equirect_dirs(8, dtype=torch.float64).unsqueeze(0))
    torch.testing.assert_close(dens, y / (y * omega).sum(), rtol=1e-12, atol=0)


def test_extreme_values() -> None:
    equi = torch.full((1, 3, 8, 16), 1e-30)
    equi[0, :, 3, 3] = 3e38  # near float32's largest: the luminance must not overflow
    dirs, pdf = EnvironmentSampler(equi).sample(1000, generator=_gen(20))
    assert bool(torch.isfinite(pdf).all()) and bool((pdf > 0).all()) and bool(torch.isfinite(dirs).all())
    torch.testing.assert_close(pdf, torch.full_like(pdf, 1 / float(equirect_texel_solid_angle(8)[3])),
                               rtol=1e-5, atol=0)
    tiny = torch.full((1, 1, 4, 8), 1e-300, dtype=torch.float64)  # all-subnormal-scale light is still light
    _, pdf = EnvironmentSampler(tiny).sample(10, generator=_gen(21))
    torch.testing.assert_close(pdf, torch.full_like(pdf, 1 / (4 * math.pi)), rtol=1e-12, atol=0)


def test_float32_samples_agree_with_pdf() -> None:
    """float32 directions: pdf() finds the texel each was drawn in, but for rounding at a texel edge."""
    sampler = EnvironmentSampler(torch.rand(1, 3, 256, 512, generator=_gen(22)))
    dirs, pdf = sampler.sample(100_000, generator=_gen(23))
    assert float((sampler.pdf(dirs) != pdf).double().mean()) <= 1e-3


def test_errors() -> None:
    good = torch.rand(1, 3, 4, 8)
    neg = good.clone()
    neg[0, 1, 2, :3] = -0.5
    with pytest.raises(ValueError, match="3 negative values"):
        EnvironmentSampler(neg)
    bad = good.clone()
    bad[0, 0, 0, 0] = float("nan")
    bad[0, 2, 1, 1:3] = float("inf")
    with pytest.raises(NonFiniteError, match="1 NaN and 2 inf"):
        EnvironmentSampler(bad)
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        EnvironmentSampler(torch.rand(1, 3, 8, 8))
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        EnvironmentSampler(torch.rand(3, 8, 16))
    with pytest.raises(TypeError, match="floating"):
        EnvironmentSampler(torch.ones(1, 3, 4, 8, dtype=torch.int32))
    sampler = EnvironmentSampler(torch.rand(2, 3, 4, 8))
    for n in (-1, 2.0, True, "10"):
        with pytest.raises(ValueError, match="n must be"):
            sampler.sample(n)
    with pytest.raises(TypeError, match="generator"):
        sampler.sample(10, generator=0)
    with pytest.raises(ValueError, match=r"\(B, \.\.\., 3\)"):
        sampler.pdf(torch.randn(2, 5, 2))
    with pytest.raises(ValueError, match="batch"):
        sampler.pdf(torch.randn(3, 5, 3))
    with pytest.raises(TypeError, match="floating"):
        sampler.pdf(torch.ones(2, 5, 3, dtype=torch.int64))


def test_graph_inputs_are_detached() -> None:
    """The sampler keeps values, not graphs: a map that requires grad is accepted and nothing holds its graph."""
    equi = torch.rand(1, 3, 4, 8, dtype=torch.float64, requires_grad=True)
    sampler = EnvironmentSampler(equi * 2)
    dirs, pdf = sampler.sample(10, generator=_gen(24))
    assert not dirs.requires_grad and not pdf.requires_grad
    assert not sampler.pdf(torch.randn(1, 3, 3, dtype=torch.float64, requires_grad=True)).requires_grad


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu_densities() -> None:
    equi = _sun_map(32, dtype=torch.float32)
    cpu, gpu = EnvironmentSampler(equi), EnvironmentSampler(equi.cuda())
    dirs, pdf = gpu.sample(10_000, generator=torch.Generator("cuda").manual_seed(0))
    assert dirs.device.type == "cuda"
    torch.testing.assert_close(cpu.pdf(dirs.cpu()), pdf.cpu(), rtol=1e-5, atol=0)
