"""Monte-Carlo shading: converges to the exact BRDF integral (float64 quadrature) under a constant environment."""

from __future__ import annotations

import math

import pytest
import torch

from torchenv.light import EnvironmentSampler, brdf_integral, monte_carlo_shade

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _tilted_normals(k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(1, 3, 1, k)`` normals tilted away from a view along -z by 0..80 degrees, and their n.v."""
    ang = torch.linspace(0, math.radians(80), k, dtype=F64)
    n = torch.stack([torch.sin(ang), torch.zeros(k, dtype=F64), torch.cos(ang)]).view(1, 3, 1, k)
    return n, torch.cos(ang)


@pytest.mark.parametrize("roughness", [0.5, 1.0])
def test_constant_environment_gives_the_split_sum_integral(roughness):
    # Under L = 1: Lo = albedo (1 - metallic) + F0 A + B exactly (the definition of A and B), F0 = lerp(0.04,
    # albedo, metallic). 2^18 uniform samples: the standard error is about 0.4% at r = 0.5; 2% is 5 of them.
    env = torch.ones(1, 3, 16, 32, dtype=F64)
    n, nv = _tilted_normals(6)
    rays = torch.tensor([0.0, 0.0, -1.0], dtype=F64).expand(1, 1, 6, 3)
    albedo = torch.tensor([0.9, 0.5, 0.1], dtype=F64).view(1, 3, 1, 1).expand(1, 3, 1, 6)
    metallic = 0.3
    out = monte_carlo_shade(EnvironmentSampler(env), env, n, torch.ones(1, 1, 1, 6), rays, albedo=albedo,
                            roughness=roughness, metallic=metallic, samples=1 << 18, generator=_gen(3))
    a, b = brdf_integral(nv, roughness)
    f0 = 0.04 + (albedo[0, :, 0] - 0.04) * metallic  # (3, 6)
    want = albedo[0, :, 0] * (1 - metallic) + f0 * a + b
    assert out.dtype == F64 and out.shape == (1, 3, 1, 6)
    rel = ((out[0, :, 0] - want) / want).abs().max()
    assert rel < 0.02, rel


def test_masked_and_zero_normals_are_black_and_the_rest_finite():
    env = torch.rand(1, 3, 8, 16, generator=_gen(1))
    n = torch.randn(2, 3, 4, 5, generator=_gen(2))
    n[0, :, 0, 0] = 0.0
    mask = torch.ones(2, 1, 4, 5)
    mask[1, :, 2] = 0.0
    rays = torch.randn(1, 4, 5, 3, generator=_gen(3))
    out = monte_carlo_shade(EnvironmentSampler(env), env, n, mask, rays, samples=64, generator=_gen(4))
    assert out.shape == (2, 3, 4, 5) and torch.isfinite(out).all()
    assert (out[0, :, 0, 0] == 0).all() and (out[1, :, 2] == 0).all()


def test_the_same_generator_state_gives_the_same_image():
    env = torch.rand(1, 3, 8, 16, generator=_gen(1))
    n = torch.randn(1, 3, 3, 3, generator=_gen(2))
    args = (EnvironmentSampler(env), env, n, torch.ones(1, 1, 3, 3), torch.randn(1, 3, 3, 3, generator=_gen(5)))
    assert torch.equal(monte_carlo_shade(*args, samples=32, generator=_gen(7)),
                       monte_carlo_shade(*args, samples=32, generator=_gen(7)))


@pytest.mark.parametrize("kwargs, message", [
    ({"roughness": 0.0}, "roughness must be > 0"),
    ({"roughness": 1.5}, "roughness must lie in \\[0, 1\\]"),
    ({"metallic": float("nan")}, "metallic must lie in \\[0, 1\\]"),
    ({"albedo": torch.ones(1, 2, 2, 2)}, "albedo must be a float or \\(B, 3, 2, 2\\)"),
    ({"samples": 0}, "samples must be an int >= 1"),
])
def test_bad_materials_and_settings_are_refused(kwargs, message):
    env = torch.rand(1, 3, 8, 16)
    args = (EnvironmentSampler(env), env, torch.randn(1, 3, 2, 2), torch.ones(1, 1, 2, 2), torch.randn(1, 2, 2, 3))
    with pytest.raises(ValueError, match=message):
        monte_carlo_shade(*args, **kwargs)


def test_a_map_other_than_the_samplers_is_refused():
    env = torch.rand(1, 3, 8, 16)
    with pytest.raises(ValueError, match="the sampler's map"):
        monte_carlo_shade(EnvironmentSampler(env), torch.rand(1, 3, 4, 8), torch.randn(1, 3, 2, 2),
                          torch.ones(1, 1, 2, 2), torch.randn(1, 2, 2, 3))
