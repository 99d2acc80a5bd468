"""Property-based tests of ``torchenv.light`` on random shapes, content and directions (edge values from
:mod:`torchenv.testing.strategies`): range preservation of the normalised, SH-free filters (exact irradiance,
the specular prefilter and its lookup, the BRDF table lookup), the closed-form density of the environment
sampler, the half-turn symmetry of the SH projection, the documented exactness of SH round trips, finite output
for finite input and module == function.
"""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("hypothesis")
from hypothesis import Phase, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchenv.core.geometry import dir_to_uv, equirect_dirs, equirect_texel_solid_angle  # noqa: E402
from torchenv.light import (  # noqa: E402
    BrdfLutSample,
    DiffuseIrradiance,
    EnvironmentSampler,
    PrefilteredSpecular,
    SpecularPrefilter,
    SpecularSample,
    brdf_integral,
    brdf_lut,
    brdf_lut_sample,
    diffuse_irradiance,
    irradiance_sh,
    luminance,
    monte_carlo_shade,
    sh_basis,
    sh_count,
    sh_eval,
    sh_project,
    specular_prefilter,
    specular_sample,
)
from torchenv.testing import assert_in_range  # noqa: E402
from torchenv.testing.strategies import direction_images, equirect_maps, strided  # noqa: E402

F64 = torch.float64
DTYPES = st.sampled_from([torch.float32, torch.float64])
# Expected failures stop at the first failing example: shrinking it would only cost time (the docstrings give a
# minimal one).
NO_SHRINK = settings(phases=(Phase.explicit, Phase.generate))
# Layers that cost ~0.1 s a call (the exact irradiance, the specular prefilter): half the profile's examples.
HALF = settings(max_examples=max(1, settings().max_examples // 2))
ROUGH = st.lists(st.floats(0.0, 1.0), min_size=1, max_size=4, unique=True).map(sorted)


def slack(x: torch.Tensor, ulps: float = 64.0) -> float:
    """``ulps`` units in the last place of ``x``'s largest magnitude, and as many subnormal spacings."""
    fi = torch.finfo(x.dtype)
    return ulps * fi.eps * float(x.abs().max()) + ulps * fi.smallest_normal * fi.eps


# --------------------------------------------------------------------------------------------- irradiance


@given(equi=equirect_maps(heights=st.integers(1, 8)), n=direction_images(invalid=True), dtype=DTYPES)
@HALF
def test_exact_irradiance_preserves_range(equi, n, dtype):
    """``method="exact"`` is ``(1/pi) integral L max(0, n.w) dw`` over texels constant on their footprints: weights
    that are non-negative and sum to 1 (``L = c`` gives ``E = c``), so ``E`` lies in each ``(b, c)`` slice's range
    for every normal (zero and non-finite ones read as +Y). The weights are quadratures, documented within
    1e-9 of the map's mean (``torchenv.light.irradiance``): that, or float32's rounding, is the slack. Module ==
    function."""
    equi, n = equi.to(dtype), n.to(dtype)
    out = diffuse_irradiance(equi, n, method="exact")
    assert out.shape == (max(equi.shape[0], n.shape[0]), equi.shape[1], *n.shape[1:3])
    assert_in_range(out, [equi], rel=1e-9)
    assert torch.equal(DiffuseIrradiance(method="exact")(equi, n), out)


@given(equi=equirect_maps(), n=direction_images(invalid=True), order=st.integers(0, 4),
       window=st.sampled_from([None, "hanning", "lanczos"]), dtype=DTYPES)
def test_sh_irradiance_is_finite_and_keeps_constants(equi, n, order, window, dtype):
    """The SH path is not range-preserving (ringing), but finite for finite maps, equals
    ``sh_eval(irradiance_sh(...))`` and its module, and keeps a constant map's value (band 0 is kept by every
    window) where the projection is exact for it: ``H >= order + 1`` (degree 0 <= ``H - 1 - l`` for every band
    ``l``; coarser maps alias the constant into the higher bands)."""
    equi, n = equi.to(dtype), n.to(dtype)
    out = diffuse_irradiance(equi, n, order, window)
    assert torch.isfinite(out).all()
    assert torch.equal(DiffuseIrradiance(order, window)(equi, n), out)
    ref = sh_eval(irradiance_sh(equi, order, window), n)
    assert (out - ref).abs().max().item() <= slack(equi)
    if equi.shape[-2] < order + 1:
        return
    c = equi.flatten(2)[..., :1].unsqueeze(-1).expand_as(equi)
    e = diffuse_irradiance(c, n, order, window)
    want = c[..., :1, :1].expand_as(e)
    assert (e - want).abs().max().item() <= slack(c)


# --------------------------------------------------------------------------------------------- SH


@given(equi=equirect_maps(dtype=F64), order=st.integers(0, 5))
def test_sh_projection_of_the_half_turn(equi, order):
    """Rolling the map by ``W / 2`` (a half turn about +Y, ``phi -> phi + pi``) multiplies coefficient ``(l, m)``
    by ``(-1)^m`` (``cos(m (phi + pi)) = (-1)^m cos(m phi)``): the projection sees no seam."""
    c = sh_project(equi, order)
    turned = sh_project(equi.roll(equi.shape[-1] // 2, -1), order)
    m = torch.tensor([mm for ll in range(order + 1) for mm in range(-ll, ll + 1)])
    sign = torch.where(m % 2 == 0, 1.0, -1.0).to(F64)
    assert (turned - c * sign).abs().max().item() <= 1e-13 * max(float(equi.abs().max()), 1e-300)


@given(order=st.integers(0, 4), extra=st.integers(0, 3), seed=st.integers(0, 2**16), dtype=DTYPES)
def test_sh_round_trip_is_exact_when_the_map_resolves_it(order, extra, seed, dtype):
    """A map of degree ``N`` sampled at the texel centres projects back to its coefficients when
    ``H >= 2 N + 1`` (docs/conventions.md): to float rounding."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(1, 2, sh_count(order), generator=g, dtype=F64)
    h = 2 * order + 1 + extra
    equi = sh_eval(c, equirect_dirs(h, dtype=F64).unsqueeze(0)).to(dtype)
    back = sh_project(equi, order)
    assert (back.double() - c).abs().max().item() <= 1e3 * torch.finfo(dtype).eps * float(c.abs().max())


@given(equi=equirect_maps(), d=direction_images(invalid=True), order=st.integers(0, 6), dtype=DTYPES)
def test_sh_layers_are_finite(equi, d, order, dtype):
    """``sh_project``, ``sh_eval`` and ``sh_basis`` give finite values for finite maps and any directions (+Y for
    invalid ones), at any scale."""
    c = sh_project(equi.to(dtype), order)
    assert c.shape == (*equi.shape[:2], sh_count(order)) and torch.isfinite(c).all()
    assert torch.isfinite(sh_eval(c, d.to(dtype))).all()
    basis = sh_basis(d.to(dtype), order)
    assert basis.shape == (*d.shape[:-1], sh_count(order)) and torch.isfinite(basis).all()


# --------------------------------------------------------------------------------------------- specular


@given(equi=equirect_maps(heights=st.sampled_from([2, 4, 8, 16])), rough=ROUGH, dtype=DTYPES)
@NO_SHRINK
def test_specular_prefilter_preserves_range(equi, rough, dtype):
    """Each level ``P_r`` is the GGX lobe's normalised, non-negative average of the map (``integral L D w /
    integral D w``): within each ``(b, c)`` slice's range (levels once overshot it by up to 0.1 on maps in
    ``[0, 1]`` at H = 4 to 16, and reached -613 next to a one-texel sun)."""
    equi = equi.to(dtype)
    p = specular_prefilter(equi, rough)
    assert p.roughness == tuple(rough)
    for lv in p.levels:
        assert_in_range(lv, [equi], ulps=64)


def _check_finite_and_constant(equi: torch.Tensor, rough: list[float]) -> None:
    p = specular_prefilter(equi, rough)
    for a, b in zip(SpecularPrefilter(rough)(equi).levels, p.levels, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)  # module == function, NaN or not
    for r, lv in zip(p.roughness, p.levels, strict=True):
        assert torch.isfinite(lv).all(), f"non-finite level at roughness {r}"
        if r == 0:
            assert torch.equal(lv, equi)
    c = equi.flatten(2)[..., :1].unsqueeze(-1).expand_as(equi).contiguous()
    for lv in specular_prefilter(c, rough).levels:
        want = c[..., :1, :1].expand_as(lv)
        assert (lv - want).abs().max().item() <= slack(c)


MAPS = equirect_maps(heights=st.sampled_from([2, 4, 8, 16]))


@given(equi=MAPS, rough=st.lists(st.one_of(st.just(0.0), st.floats(0.05, 1.0)), min_size=1, max_size=4,
                                 unique=True).map(sorted), dtype=DTYPES)
@HALF
def test_specular_prefilter_is_finite_and_keeps_constants(equi, rough, dtype):
    """Finite levels for a finite map, a constant map stays constant (the kernel is normalised by its own sum,
    docs/conventions.md), roughness 0 is the map itself; ``SpecularPrefilter`` equals the function. Roughness 0 or
    >= 0.05 here; below, the next test."""
    _check_finite_and_constant(equi.to(dtype), rough)


@given(equi=MAPS, rough=st.floats(1e-4, 0.05, exclude_max=True), dtype=st.just(torch.float32))
@NO_SHRINK
def test_specular_prefilter_is_finite_at_small_roughness(equi, rough, dtype):
    """As above for roughness in ``(0, 0.05)`` in float32, where the GGX denominator must keep ``alpha^2`` (once
    ``specular_prefilter(torch.rand(1, 1, 2, 4), (0.01,))`` was all NaN)."""
    _check_finite_and_constant(equi.to(dtype), [rough])


@given(levels=st.lists(equirect_maps(heights=st.sampled_from([4]), batch=1, channels=2), min_size=1, max_size=3),
       shrink=st.lists(st.integers(0, 2), min_size=3, max_size=3), rough=st.data(), d=direction_images(batch=1),
       r_map=st.booleans(), seed=st.integers(0, 2**16), dtype=DTYPES)
def test_specular_sample_preserves_range(levels, shrink, rough, d, r_map, seed, dtype):
    """``specular_sample`` lerps two bilinear lookups: within each ``(b, c)`` slice's range over the stored
    levels, for any roughness in ``[0, 1]`` (a number or a map) and any direction. Module == function."""
    sizes = sorted(shrink[: len(levels)])
    lv = [x[..., :: 2**k, :: 2**k].to(dtype) if k else x.to(dtype) for x, k in zip(levels, sizes, strict=True)]
    values = rough.draw(st.lists(st.floats(0, 1), min_size=len(lv), max_size=len(lv), unique=True).map(sorted))
    p = PrefilteredSpecular(tuple(values), tuple(lv))
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(d.shape[:3], generator=g, dtype=F64).to(dtype) if r_map else float(torch.rand(1, generator=g))
    d = d.to(dtype)
    out = specular_sample(p, d, r)
    assert out.shape == (1, 2, *d.shape[1:3])
    assert_in_range(out, lv)
    assert torch.equal(SpecularSample()(p, d, r), out)


# --------------------------------------------------------------------------------------------- BRDF


@given(nv=st.floats(1e-6, 1.0), r=st.floats(0.0, 1.0))
def test_brdf_integral_is_an_energy_fraction(nv, r):
    """``A, B >= 0`` and ``A + B <= 1``: the GGX lobe with Smith masking reflects at most what arrives (F0 = 1)."""
    a, b = brdf_integral(nv, r)
    assert a.item() >= 0 and b.item() >= 0 and a.item() + b.item() <= 1 + 1e-9


@given(size=st.integers(1, 8), nv=st.lists(st.one_of(st.floats(allow_nan=True), st.floats(-2, 2)), min_size=1,
                                            max_size=6),
       r=st.floats(-2, 2), dtype=DTYPES, contiguous=st.booleans())
def test_brdf_lut_sample_preserves_range(size, nv, r, dtype, contiguous):
    """The clamp-to-edge bilinear lookup stays within each channel's range of the table for any coordinates
    (NaN reads 0, out-of-range values clamp). Module == function."""
    lut = brdf_lut(size, dtype=dtype)
    lut = lut if contiguous else strided(lut)
    x = torch.tensor(nv, dtype=dtype)
    a, b = brdf_lut_sample(lut, x, r)
    for ch, v in ((0, a), (1, b)):
        assert torch.isfinite(v).all()
        assert (v >= lut[ch].min() - 4 * torch.finfo(dtype).eps).all()
        assert (v <= lut[ch].max() + 4 * torch.finfo(dtype).eps).all()
    a2, b2 = BrdfLutSample()(lut, x, torch.full_like(x, r))
    assert torch.equal(a, a2) and torch.equal(b, b2)


# --------------------------------------------------------------------------------------------- sampler


def _check_density(equi: torch.Tensor, d: torch.Tensor, n: int, seed: int) -> None:
    """``pdf(d)`` against the closed form from ``equi``'s values in float64; ``sample``'s outputs."""
    dtype = equi.dtype
    sampler = EnvironmentSampler(equi)
    b, _, h, w = equi.shape
    d = d[:1] if d.shape[0] != b else d  # a batch of 1 broadcasts over the maps
    d = d.to(dtype).double()  # the reference sees the directions the sampler sees
    lum = luminance(equi.double())
    omega = equirect_texel_solid_angle(h).view(1, h, 1)
    total = (lum * omega).sum((1, 2), keepdim=True)
    dens = torch.where(total > 0, lum / torch.where(total > 0, total, 1.0), 1 / (4 * math.pi))
    uv = dir_to_uv(d)
    col, row = uv[..., 0] * w, uv[..., 1] * h
    # Off the texel edges by more than the rounding of the sampler's coordinates (u to a few eps: 16 W eps
    # texels): nearer, either neighbour is right.
    margin = 16 * w * torch.finfo(dtype).eps
    off_edge = ((col - col.round()).abs() > margin) & ((row - row.round()).abs() > margin)
    i = row.floor().long().clamp(max=h - 1)
    j = col.floor().long() % w
    bb = torch.arange(max(b, d.shape[0])).view(-1, 1, 1, 1).expand(-1, *d.shape[1:3], 1).squeeze(-1)
    d_b = d.expand(bb.shape[0], -1, -1, -1)
    want = dens.expand(bb.shape[0], -1, -1)[bb, i.expand_as(bb), j.expand_as(bb)]
    valid = torch.isfinite(d_b).all(-1) & (d_b.abs().amax(-1) > 0)
    want = torch.where(valid, want, 0.0)
    got = sampler.pdf(d.to(dtype)).double()
    mask = off_edge.expand_as(got) | ~valid
    rtol = 64 * torch.finfo(dtype).eps
    worst = ((got - want).abs() / want.clamp_min(1e-300))[mask].max().item() if mask.any() else 0.0
    assert worst <= rtol, f"density off by {worst:.3g} relative"
    dirs, pdf = sampler.sample(n, torch.Generator().manual_seed(seed))
    assert dirs.shape == (b, n, 3) and pdf.shape == (b, n)
    assert ((dirs.double().norm(dim=-1) - 1).abs() <= 8 * torch.finfo(dtype).eps).all()
    assert (pdf > 0).all() and torch.isfinite(pdf).all()


@given(equi=equirect_maps(dtype=F64), d=direction_images(dtype=F64, invalid=True), n=st.integers(0, 16),
       seed=st.integers(0, 2**16), dtype=DTYPES)
def test_sampler_density_is_the_closed_form(equi, d, n, seed, dtype):
    """``pdf(d) = Y_ij / sum(Y omega)`` for the texel ``(i, j)`` holding ``d`` (0 for invalid ``d``; an all-zero map
    ``1 / 4pi``), the density ``sample`` reports is positive, its directions unit vectors. Directions on a texel
    edge (to the rounding of their coordinates) may be given to either neighbour: only those off the edges are
    compared. Float32 maps of tiny values (below 1e-30): the next test."""
    equi = equi.abs().to(dtype)
    assume(dtype == F64 or float(equi.max()) >= 1e-30)
    _check_density(equi, d, n, seed)


@given(equi=equirect_maps(heights=st.integers(1, 8)), d=direction_images(dtype=F64), seed=st.integers(0, 2**16))
@NO_SHRINK
def test_sampler_density_of_tiny_float32_maps(equi, d, seed):
    """As above for float32 maps scaled to subnormal values: the luminance is then summed in float64, so
    ``EnvironmentSampler(x)`` agrees with ``EnvironmentSampler(x.double())`` (the same texel values)."""
    _check_density((equi.abs() / equi.abs().amax().clamp_min(1e-30) * 1e-42).float(), d, 0, seed)


@given(equi=equirect_maps(dtype=F64), scale=st.sampled_from([1e-30, 1e-300, 1e30, 1e300, 2.0**-1070]))
def test_sampler_density_is_scale_free(equi, scale):
    """Scaling the map scales no density: from subnormal to near the largest float64 (the tables are scaled by
    each map's peak). Bound: the rounding of the scaled luminances and of the normalisation."""
    equi = equi.abs() / equi.abs().amax().clamp_min(1e-300)  # at most 1: scale 1e300 stays finite
    d = equirect_dirs(equi.shape[-2], dtype=F64).unsqueeze(0)
    a = EnvironmentSampler(equi).pdf(d)
    scaled = equi * scale
    b = EnvironmentSampler(scaled).pdf(d)
    if scale == 2.0**-1070:  # subnormal: keeps only a few bits of each texel
        lost = (scaled / scale != equi).any()
        if lost:
            return
    assert torch.isfinite(b).all()
    assert ((a - b).abs() <= 1e-12 * a.max()).all()


# --------------------------------------------------------------------------------------------- Monte Carlo


@given(equi=equirect_maps(heights=st.integers(1, 8), channels=3), d=direction_images(batch=1, max_hw=2),
       albedo=st.floats(0, 1), rough=st.floats(0.05, 1.0), metal=st.floats(0, 1), seed=st.integers(0, 2**16))
def test_monte_carlo_shade_is_finite_and_masked(equi, d, albedo, rough, metal, seed):
    """Finite radiance for finite maps and any view rays; 0 outside the mask; non-negative for a non-negative
    map (every term of the estimator is)."""
    equi = equi.abs()[:1]
    g = torch.Generator().manual_seed(seed)
    hw = d.shape[1:3]
    normal = torch.randn(1, 3, *hw, generator=g)
    mask = (torch.rand(1, 1, *hw, generator=g) > 0.3).float()
    out = monte_carlo_shade(EnvironmentSampler(equi), equi, normal, mask, d, albedo, rough, metal, samples=32,
                            generator=g)
    assert out.shape == (1, 3, *hw) and torch.isfinite(out).all()
    assert (out[mask.expand_as(out) <= 0.5] == 0).all()
    assert (out >= 0).all()
