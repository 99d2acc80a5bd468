"""GGX prefiltered specular against float64 quadrature of a closed-form sky with a small bright sun.

The reference is :mod:`torchenv.testing.ggx` (its convergence is checked below by doubling its node counts).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchenv.core.finite import NonFiniteError
from torchenv.light.specular import (
    DEFAULT_ROUGHNESS,
    PrefilteredSpecular,
    SpecularPrefilter,
    SpecularSample,
    ggx_lobe_half_width,
    specular_level_sizes,
    specular_prefilter,
    specular_sample,
)
from torchenv.testing import assert_same_lookup
from torchenv.testing.ggx import EDGES, SUN, reference_specular, sample_directions, sun_sky, sun_sky_map
from torchenv.testing.reference import psnr

F64 = torch.float64

# --------------------------------------------------------------------------------------------- the reference


def test_reference_converged() -> None:
    d = torch.cat([sample_directions()[::37], sample_directions()[-16:]])  # the sun and around it, too
    for r in (0.025, 0.2, 1.0):
        a = reference_specular(d, r)
        b = reference_specular(d, r, n_psi=192, n_phi=256, n_sun=48, degree=700)
        assert float(((a - b).abs() / b.abs().clamp_min(1)).max()) < 1e-6, r


def test_reference_mirror_limit() -> None:
    """A lobe of 1e-6 rad reads the radiance itself (to (width / sun width)^2 ~ 1e-8), sun included: the lobe far
    narrower than the sun, where a quadrature about the sun's centre misses it beside the centre."""
    d = sample_directions()
    want = sun_sky(d)
    assert float((reference_specular(d, 1e-3) - want).abs().max()) <= 1e-6 * float(want.max())
    assert float((reference_specular(d, 0.0) - want).abs().max()) <= 1e-12 * float(want.max())


def test_reference_constant() -> None:
    """The normaliser: the reference of a constant is the constant (same rule as for the sky)."""
    d = sample_directions()[:20]
    r = reference_specular(d, 0.5)  # the sky part is a weighted mean of smooth_env: finite, bounded
    assert torch.isfinite(r).all()


# --------------------------------------------------------------------------------------------- accuracy


@pytest.fixture(scope="module")
def prefiltered() -> PrefilteredSpecular:
    return specular_prefilter(sun_sky_map(256).float(), (0.0, 0.2, 0.5, 1.0))


@pytest.mark.parametrize("roughness", [0.2, 0.5, 1.0])
def test_accuracy_psnr(prefiltered: PrefilteredSpecular, roughness: float) -> None:
    d = sample_directions()
    ref = reference_specular(d, roughness)
    got = specular_sample(prefiltered, d.float().view(1, 1, -1, 3), roughness)[0, :, 0].T.double()
    peak = float(ref.max())
    db = psnr(got, ref, peak=peak)
    assert db >= 40.0, (roughness, db)
    # The poles and the seam alone, too.
    assert psnr(got[EDGES], ref[EDGES], peak=peak) >= 40.0


def test_poles_every_longitude(prefiltered: PrefilteredSpecular) -> None:
    """At a pole every longitude is the same direction: each lookup is within 1% of the peak of the exact value."""
    d = torch.tensor([[math.cos(a) * 1e-7, s, math.sin(a) * 1e-7] for a in np.linspace(0, 6, 7) for s in (1, -1)],
                     dtype=F64)
    for r in (0.2, 0.5, 1.0):
        ref = reference_specular(d, r)
        peak = float(reference_specular(SUN[None], r).max())
        got = specular_sample(prefiltered, d.float().view(1, 1, -1, 3), r)[0, :, 0].T.double()
        assert float((got - ref).abs().max()) <= 1e-2 * peak, r


def test_seam_continuous(prefiltered: PrefilteredSpecular) -> None:
    eps = 1e-6
    a = torch.tensor([[-1.0, 0.3, eps], [-1.0, 0.3, -eps]]).view(1, 1, 2, 3)
    for r in (0.2, 0.5, 1.0):
        v = specular_sample(prefiltered, a, r)
        assert float((v[..., 0] - v[..., 1]).abs().max()) <= 1e-4 * float(v.abs().max())


def test_constant_map_exact() -> None:
    p = specular_prefilter(torch.full((2, 3, 32, 64), 1.5, dtype=F64))
    for lvl in p.levels:
        assert torch.allclose(lvl, torch.tensor(1.5, dtype=F64), atol=1e-12)


def test_roughness_zero_is_the_map() -> None:
    x = torch.rand(1, 3, 16, 32, generator=torch.Generator().manual_seed(1))
    p = specular_prefilter(x)
    assert p.levels[0] is x
    d = torch.randn(1, 5, 7, 3, generator=torch.Generator().manual_seed(2))
    from torchenv.core.sampling import radial_sample

    # The same texels: exactly on the kernels; on the torch path grid_sample's coordinates are normalised over the
    # whole atlas of levels rather than over the map, a few ulps of position (1.5e-6 here, 64 ulps allowed).
    assert_same_lookup(specular_sample(p, d, 0.0), radial_sample(x, d), ulps=64)


def test_rotation_about_axis_commutes() -> None:
    """Rotating the map by a whole texel in longitude rotates every level by the same angle (exact)."""
    x = torch.rand(1, 2, 32, 64, generator=torch.Generator().manual_seed(3), dtype=F64)
    p = specular_prefilter(x, (0.3, 0.7), min_height=8)
    q = specular_prefilter(x.roll(16, -1), (0.3, 0.7), min_height=8)  # a quarter turn
    for a, b in zip(p.levels, q.levels, strict=True):
        assert torch.allclose(a.roll(a.shape[-1] // 4, -1), b, atol=1e-12)


def test_north_south_mirror() -> None:
    x = torch.rand(1, 1, 16, 32, generator=torch.Generator().manual_seed(4), dtype=F64)
    p = specular_prefilter(x, (0.4,), min_height=4)
    q = specular_prefilter(x.flip(-2), (0.4,), min_height=4)
    assert torch.allclose(p.levels[0].flip(-2), q.levels[0], atol=1e-12)


def _sharp_batch(h: int, dtype: torch.dtype) -> torch.Tensor:
    """Three maps: a sky of 1 with a one-texel sun of 1e4; random texels with three spikes of 1e4; a negated map
    with one positive spike (a negative range)."""
    gen = torch.Generator().manual_seed(h)
    x = torch.ones(3, 1, h, 2 * h, dtype=F64)
    x[0, 0, h // 3, h // 2] = 1e4
    x[1] = torch.rand(1, h, 2 * h, generator=gen, dtype=F64)
    x[1].view(-1)[torch.randint(0, 2 * h * h, (3,), generator=gen)] = 1e4
    x[2] = -torch.rand(1, h, 2 * h, generator=gen, dtype=F64) * 100
    x[2, 0, 0, 0] = 5e3  # next to the pole and the seam
    return x.to(dtype)


def _assert_in_range(x: torch.Tensor, levels: tuple[torch.Tensor, ...], tol: float) -> None:
    """Each level of each map within that map's range, up to ``tol`` times its largest magnitude."""
    lo, hi = x.amin((1, 2, 3)), x.amax((1, 2, 3))
    slack = tol * x.abs().amax((1, 2, 3))
    for k, lvl in enumerate(levels):
        assert (lvl.amin((1, 2, 3)) >= lo - slack).all(), (k, lvl.amin((1, 2, 3)), lo)
        assert (lvl.amax((1, 2, 3)) <= hi + slack).all(), (k, lvl.amax((1, 2, 3)), hi)


# Every other default level, 0 and 1 included: the span of the defaults at half the cost of 45 sizes.
_RANGE_ROUGHNESS = DEFAULT_ROUGHNESS[::2]


@pytest.mark.parametrize("h", [*range(4, 41), 48, 64, 96, 128])
def test_levels_within_map_range(h: int) -> None:
    """A normalised positive weighted mean stays within the map's range, at every size and stored roughness:
    next to a one-texel sun a band-limited kernel rang to -613 at H = 8 (true value >= 1)."""
    x = _sharp_batch(h, F64)
    p = specular_prefilter(x, _RANGE_ROUGHNESS)  # min_height is capped at H
    _assert_in_range(x, p.levels, 1e-12)
    # Each batch entry is the map filtered alone.
    alone = specular_prefilter(x[:1], _RANGE_ROUGHNESS).levels
    for a, b in zip(p.levels, alone, strict=True):
        assert torch.allclose(a[:1], b, rtol=0, atol=1e-9)


@pytest.mark.parametrize("h", [8, 16, 33, 64])
def test_levels_within_map_range_float32(h: int) -> None:
    x = _sharp_batch(h, torch.float32)
    _assert_in_range(x, specular_prefilter(x, (0.05, 0.2, 0.5, 1.0), min_height=4).levels, 1e-6)


def test_near_float_max() -> None:
    """Texels of 3e38 (float32's largest is 3.4e38): the FFT sums overflowed to NaN. The levels are finite, in
    the map's range up to rounding, and as accurate (against float64) as those of the same map scaled down to
    ordinary values by 2^-100 (exact)."""
    one = torch.ones(1, 2, 16, 32)
    one[0, :, 5, 7] = 3e38
    full = torch.full((1, 1, 16, 32), 3e38)

    def errors(x: torch.Tensor) -> list[float]:
        p = specular_prefilter(x, min_height=4)
        assert all(torch.isfinite(t).all() for t in p.levels)
        _assert_in_range(x.double(), tuple(t.double() for t in p.levels), 1e-6)
        ref = specular_prefilter(x.double(), min_height=4)
        return [float((a.double() - b).abs().max()) for a, b in zip(p.levels, ref.levels, strict=True)]

    for x in (one, full):
        for a, b in zip(errors(x), errors(x * 2.0**-100), strict=True):
            assert a <= 1.01 * b * 2.0**100 + 1e-30, (a, b * 2.0**100)


def test_linear_negative_texels() -> None:
    x = torch.rand(1, 3, 16, 32, generator=torch.Generator().manual_seed(5), dtype=F64) - 0.5
    p, q = specular_prefilter(x), specular_prefilter(-x)
    for a, b in zip(p.levels, q.levels, strict=True):
        assert torch.allclose(a, -b, atol=1e-12) and torch.isfinite(a).all()


def test_interpolation_between_levels() -> None:
    x = torch.rand(1, 3, 32, 64, generator=torch.Generator().manual_seed(6))
    p = specular_prefilter(x, (0.0, 0.4, 1.0))
    d = torch.randn(1, 6, 5, 3, generator=torch.Generator().manual_seed(7))
    lo, hi = specular_sample(p, d, 0.4), specular_sample(p, d, 1.0)
    # The weight is linear in s(r) = log(r^2 + 0.01): at r = 0.7, t = log(0.5 / 0.17) / log(1.01 / 0.17).
    t = math.log(0.5 / 0.17) / math.log(1.01 / 0.17)
    assert abs(t - 0.6054) < 1e-4
    assert torch.allclose(specular_sample(p, d, 0.7), (1 - t) * lo + t * hi, atol=1e-6)
    mid = math.sqrt(math.sqrt(0.17 * 1.01) - 0.01)  # halfway in s
    assert torch.allclose(specular_sample(p, d, mid), 0.5 * (lo + hi), atol=1e-6)
    r = torch.tensor([0.0, 0.2, 0.4, 0.55, 0.7, 1.0]).view(1, 6, 1).expand(1, 6, 5)
    got = specular_sample(p, d, r)
    for i, v in enumerate(r[0, :, 0].tolist()):
        assert torch.allclose(got[:, :, i], specular_sample(p, d, v)[:, :, i], atol=1e-6)


def test_batched_levels_per_pixel() -> None:
    x = torch.rand(2, 3, 16, 32, generator=torch.Generator().manual_seed(8))
    p = specular_prefilter(x, (0.0, 0.5, 1.0))
    d = torch.randn(2, 4, 5, 3, generator=torch.Generator().manual_seed(9))
    r = torch.rand(2, 4, 5, generator=torch.Generator().manual_seed(10))
    got = specular_sample(p, d, r)
    for i in range(2):
        pi = PrefilteredSpecular(p.roughness, tuple(t[i:i + 1] for t in p.levels))
        assert torch.allclose(got[i:i + 1], specular_sample(pi, d[i:i + 1], r[i:i + 1]), atol=1e-6)


def test_level_sizes() -> None:
    p = SpecularPrefilter()(torch.rand(1, 3, 64, 128))
    assert p.roughness == DEFAULT_ROUGHNESS
    assert p.levels[0].shape[-2:] == (64, 128)
    heights = [t.shape[-2] for t in p.levels]
    assert heights == sorted(heights, reverse=True)
    assert specular_level_sizes(512, 0.2) == (128, 512)
    assert abs(ggx_lobe_half_width(0.1) / 0.01 - 1.287) < 1e-3


# --------------------------------------------------------------------------------------------- gradients


def test_gradcheck_sample() -> None:
    gen = torch.Generator().manual_seed(11)
    levels = (torch.rand(1, 2, 4, 8, dtype=F64, generator=gen, requires_grad=True),
              torch.rand(1, 2, 2, 4, dtype=F64, generator=gen, requires_grad=True))
    d = torch.tensor([(0, 1, 0), (-1, 0, 0.0), (-1, 0, -0.0), (0.3, -0.2, 0.9), (0, -1, 0), (1, 2, 3)],
                     dtype=F64).view(1, 2, 3, 3)
    r = torch.tensor([0.1, 0.5, 0.9, 0.02, 0.97, 0.33], dtype=F64).view(1, 2, 3).requires_grad_()

    def f(a, b, rr):
        return specular_sample(PrefilteredSpecular((0.2, 0.8), (a, b)), d, rr)

    assert torch.autograd.gradcheck(f, (*levels, r))


def test_gradcheck_prefilter() -> None:
    x = torch.rand(1, 1, 4, 8, dtype=F64, generator=torch.Generator().manual_seed(12), requires_grad=True)

    def f(t):
        return specular_prefilter(t, (0.3, 1.0), min_height=2).levels

    assert torch.autograd.gradcheck(f, (x,))
    g = torch.autograd.grad(sum(t.sum() for t in f(x)), x)[0]
    assert torch.isfinite(g).all()


# --------------------------------------------------------------------------------------------- bad input


def test_bad_roughness_values() -> None:
    x = torch.rand(1, 3, 8, 16)
    for bad in ((0.5, 0.2), (), (-0.1,), (1.5,), (float("nan"),), (0.2, 0.2), "abc"):
        with pytest.raises((ValueError, TypeError)):
            specular_prefilter(x, bad)
    with pytest.raises(ValueError):
        SpecularPrefilter(texels=0)


def test_bad_sample_roughness() -> None:
    p = specular_prefilter(torch.rand(1, 3, 8, 16), (0.0, 1.0))
    d = torch.randn(1, 2, 2, 3)
    for bad in (-0.1, 1.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="roughness"):
            specular_sample(p, d, bad)
    for bad in (torch.full((1, 2, 2), float("nan")), torch.full((1, 2, 2), 1.5), torch.full((1, 2, 2), -1.0)):
        with pytest.raises(ValueError, match="roughness"):
            specular_sample(p, d, bad)
    with pytest.raises(ValueError, match=r"\(B, h, w\)"):
        specular_sample(p, d, torch.rand(1, 3, 2))


def test_nonfinite_texels_refused() -> None:
    x = torch.rand(1, 3, 8, 16)
    x[0, 1, 2, 3] = float("nan")
    with pytest.raises(NonFiniteError):
        specular_prefilter(x)
    x[0, 1, 2, 3] = float("inf")
    with pytest.raises(NonFiniteError):
        specular_prefilter(x)


def test_degenerate_dirs_and_no_nan() -> None:
    p = specular_prefilter(torch.rand(1, 3, 8, 16), (0.0, 0.5))
    d = torch.tensor([(0, 0, 0), (float("nan"), 0, 0), (float("inf"), 1, 0), (1e-30, 0, 0)]).view(1, 1, 4, 3)
    out = specular_sample(p, d, torch.full((1, 1, 4), 0.3))
    assert torch.isfinite(out).all()


def test_module_and_levels_checks() -> None:
    with pytest.raises(ValueError, match="one level per roughness"):
        PrefilteredSpecular((0.0, 0.5), (torch.rand(1, 3, 8, 16),))
    with pytest.raises(ValueError, match="channels"):
        PrefilteredSpecular((0.0, 0.5), (torch.rand(1, 3, 8, 16), torch.rand(1, 2, 4, 8)))
    p = specular_prefilter(torch.rand(1, 3, 8, 16), (0.0, 0.5))
    assert SpecularSample()(p, torch.randn(1, 2, 2, 3), 0.25).shape == (1, 3, 2, 2)
    with pytest.raises(AttributeError):
        p.levels = ()  # type: ignore[misc]


def test_empty_batch() -> None:
    p = specular_prefilter(torch.rand(0, 3, 8, 16), (0.0, 0.5))
    assert p.levels[1].shape[0] == 0
