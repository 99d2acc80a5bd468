"""Monte-Carlo shading with MIS: unbiased against closed forms and dense float64 quadratures, an honest error
estimate, gradients, and refused input."""

from __future__ import annotations

import math

import pytest
import torch

from torchenv.light import EnvironmentSampler, brdf_integral, monte_carlo_shade
from torchenv.light import montecarlo as mc
from torchenv.light.microfacet import fresnel_schlick, ggx_ndf, sample_vndf, visibility

F64 = torch.float64
# The masking terms whose split-sum (A, B) brdf_integral provides (multiscatter needs them).
MS_MASKING = ("smith", "smith-separable", "smith-schlick")


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _tilted(k: int, max_deg: float = 80.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(1, 3, 1, k)`` normals tilted away from a view along -z by 0..max_deg degrees, their n.v, and the rays."""
    ang = torch.linspace(0, math.radians(max_deg), k, dtype=F64)
    n = torch.stack([torch.sin(ang), torch.zeros(k, dtype=F64), torch.cos(ang)]).view(1, 3, 1, k)
    rays = torch.tensor([0.0, 0.0, -1.0], dtype=F64).expand(1, 1, k, 3)
    return n, torch.cos(ang), rays


def _albedo_quadrature(nv: torch.Tensor, r: float, masking: str, f0: float = 1.0) -> torch.Tensor:
    """Directional albedo ``integral D V F (n.l) dl`` by a dense float64 midpoint rule over the hemisphere of
    ``n = +z`` (``theta`` in 600 steps, ``phi`` in 300 over the symmetric half; about 1e-5 at r >= 0.5)."""
    t = (torch.arange(600, dtype=F64) + 0.5) * (math.pi / 2 / 600)
    p = (torch.arange(300, dtype=F64) + 0.5) * (math.pi / 300)
    th, ph = torch.meshgrid(t, p, indexing="ij")
    lx, ly, lz = torch.sin(th) * torch.cos(ph), torch.sin(th) * torch.sin(ph), torch.cos(th)
    d_omega = torch.sin(th) * (math.pi / 2 / 600) * (math.pi / 300) * 2  # phi over [0, pi] stands for both halves
    out = []
    for c in nv.tolist():
        s = math.sqrt(1 - c * c)
        h = torch.stack([lx + s, ly, lz + c], -1)
        h = h / h.norm(dim=-1, keepdim=True)
        nh, vh = h[..., 2], (h[..., 0] * s + h[..., 2] * c)
        f = ggx_ndf(nh, r * r) * visibility(lz, torch.tensor(c, dtype=F64), r * r, masking) * fresnel_schlick(vh, f0)
        out.append((f * lz * d_omega).sum())
    return torch.stack(out)


@pytest.mark.parametrize("masking, roughness, independent", [
    ("smith-schlick", 0.5, True), ("smith", 0.5, True), ("smith", 0.5, False), ("smith-separable", 1.0, True)])
def test_constant_map_gives_the_directional_albedo(masking, roughness, independent):
    # Under L = 1: Lo = albedo (1 - metallic) + integral f_spec (n.l) (for Smith-Schlick: F0 A + B of the table).
    # The estimate lies within 4.5 of its own standard errors of the exact value, and those are below 1.5%.
    n, nv, rays = _tilted(5)
    env = torch.ones(1, 3, 8, 16, dtype=F64)
    albedo = torch.tensor([0.9, 0.5, 0.1], dtype=F64).view(1, 3, 1, 1).expand(1, 3, 1, 5)
    metallic = 0.3
    out, err = monte_carlo_shade(EnvironmentSampler(env), env, n, torch.ones(1, 1, 1, 5), rays, albedo, roughness,
                                 metallic, samples=1 << 12, generator=_gen(3), masking=masking,
                                 independent=independent, return_error=True)
    f0 = 0.04 + (albedo[0, :, 0] - 0.04) * metallic  # (3, 5)
    if masking == "smith-schlick":
        a, b = brdf_integral(nv, roughness, masking="smith-schlick")
    else:  # F = F0 (1 - Fc) + Fc: A at F0 = 1 minus B, B at F0 = 0
        e1, b = _albedo_quadrature(nv, roughness, masking, 1.0), _albedo_quadrature(nv, roughness, masking, 0.0)
        a = e1 - b
    want = albedo[0, :, 0] * (1 - metallic) + f0 * a + b
    assert out.dtype == F64 and out.shape == err.shape == (1, 3, 1, 5)
    assert (err[0, :, 0] < 0.015 * want).all()
    z = ((out[0, :, 0] - want) / err[0, :, 0]).abs().max()
    assert z < 4.5, z


@pytest.mark.parametrize("masking", MS_MASKING)
@pytest.mark.parametrize("roughness", [0.3, 0.7, 1.0])
def test_white_furnace_with_multiscatter(masking, roughness):
    # F0 = 1 under a constant white map: with the compensation the surface reflects all the light (within 1%),
    # without it the single-scattering albedo E_ss = A + B < 1 (the known loss, larger at higher roughness).
    n, nv, rays = _tilted(4, 75.0)
    env = torch.ones(1, 3, 8, 16, dtype=F64)
    args = (EnvironmentSampler(env), env, n, torch.ones(1, 1, 1, 4), rays, 1.0, roughness, 1.0)
    on, err = monte_carlo_shade(*args, samples=1 << 12, generator=_gen(1), masking=masking, multiscatter=True,
                                return_error=True)
    assert ((on - 1).abs() < 0.01).all(), on
    assert ((on - 1).abs() < 4.5 * err + 1e-9).all()
    off, off_err = monte_carlo_shade(*args, samples=1 << 12, generator=_gen(1), masking=masking, return_error=True)
    a, b = brdf_integral(nv, roughness, masking=masking)
    loss = 1 - (a + b)
    # Without compensation the estimate is E_ss: at high roughness the loss is many standard errors wide (at
    # r = 0.3 the height-correlated terms lose about 1%, below what 4096 samples resolve).
    assert (loss > 0).all()
    if roughness >= 0.7:
        assert (loss > 10 * off_err[0, 0, 0]).all(), (loss, off_err[0, 0, 0])
    assert ((off[0, 0, 0] - (a + b)).abs() < 4.5 * off_err[0, 0, 0]).all(), (off[0, 0, 0], a + b)


def test_a_sky_dome_gives_the_closed_form_irradiance():
    # L = 1 on the upper half of the sphere, 0 below (rows split at the equator): a white Lambertian with normal
    # tilted by t from +Y receives (1 + cos t) / 2. The map has zero-density texels, where only the cosine draws count.
    env = torch.zeros(1, 3, 8, 16, dtype=F64)
    env[:, :, :4] = 1.0
    t = torch.linspace(0, math.pi, 5, dtype=F64)
    n = torch.stack([torch.sin(t), torch.cos(t), torch.zeros_like(t)]).view(1, 3, 1, 5)
    rays = (-n).permute(0, 2, 3, 1)  # views along the normals
    out, err = monte_carlo_shade(EnvironmentSampler(env), env, n, torch.ones(1, 1, 1, 5), rays, 1.0, 0.5, 0.0,
                                 samples=1 << 12, generator=_gen(2), return_error=True)
    want = (1 + torch.cos(t)) / 2
    diffuse = out[0, 0, 0] - _spec_on_dome(t)
    assert ((diffuse - want).abs() < 4.5 * err[0, 0, 0] + 1e-12).all(), (diffuse, want)


def _spec_on_dome(t: torch.Tensor) -> torch.Tensor:
    """The plastic's specular part (F0 = 0.04, r = 0.5, Smith) on the dome with the view along the normal: by
    symmetry of the lobe about n (n.v = 1) the same dense quadrature, masked to l.y > 0."""
    out = []
    th_n = (torch.arange(500, dtype=F64) + 0.5) * (math.pi / 2 / 500)
    ph_n = (torch.arange(800, dtype=F64) + 0.5) * (2 * math.pi / 800)
    th, ph = torch.meshgrid(th_n, ph_n, indexing="ij")
    local = torch.stack([torch.sin(th) * torch.cos(ph), torch.sin(th) * torch.sin(ph), torch.cos(th)], -1)
    d_omega = torch.sin(th) * (math.pi / 2 / 500) * (2 * math.pi / 800)
    for a in t.tolist():
        n = torch.tensor([math.sin(a), math.cos(a), 0.0], dtype=F64)
        tx = torch.tensor([math.cos(a), -math.sin(a), 0.0], dtype=F64)
        tz = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
        world = local[..., 0:1] * tx + local[..., 1:2] * tz + local[..., 2:3] * n
        nl = local[..., 2]
        h = (local + torch.tensor([0.0, 0.0, 1.0], dtype=F64))
        h = h / h.norm(dim=-1, keepdim=True)
        f = ggx_ndf(h[..., 2], 0.25) * visibility(nl, torch.tensor(1.0, dtype=F64), 0.25) * fresnel_schlick(h[..., 2])
        out.append((f * nl * d_omega * (world[..., 1] > 0)).sum())
    return torch.stack(out)


def test_the_mirror_reflects_the_map_as_stored():
    # r = 0: every visible-normal draw is the mirror direction, so Lo = F(n.v) L(texel of reflect(-v, n)).
    env = torch.rand(1, 3, 8, 16, generator=_gen(5), dtype=F64) + 0.1
    n = torch.nn.functional.normalize(torch.randn(1, 3, 2, 3, generator=_gen(6), dtype=F64), dim=1)
    rays = -n.permute(0, 2, 3, 1) + 0.3 * torch.randn(1, 2, 3, 3, generator=_gen(7), dtype=F64)
    rays = torch.nn.functional.normalize(rays, dim=-1)
    s = EnvironmentSampler(env)
    out = monte_carlo_shade(s, env, n, torch.ones(1, 1, 2, 3), rays, 0.6, 0.0, 1.0, samples=64, generator=_gen(8))
    nn_ = n.permute(0, 2, 3, 1)
    v = -rays
    nv = (nn_ * v).sum(-1, keepdim=True)
    r = 2 * nv * nn_ - v
    texel = s.texel(r)
    want = env.flatten(2)[0][:, texel[0]] * fresnel_schlick(nv[..., 0], 0.6)[0]
    assert torch.allclose(out[0], want, rtol=1e-6, atol=0)


def test_error_estimate_matches_the_spread_over_seeds_and_falls_as_one_over_sqrt_n():
    env = torch.rand(1, 3, 8, 16, generator=_gen(1)) ** 4 * 5
    n = torch.randn(1, 3, 2, 4, generator=_gen(2))
    rays = torch.nn.functional.normalize(-n.permute(0, 2, 3, 1) + 0.5 * torch.randn(1, 2, 4, 3, generator=_gen(3)),
                                         dim=-1)
    s = EnvironmentSampler(env)

    def run(seed, samples):
        return monte_carlo_shade(s, env, n, torch.ones(1, 1, 2, 4), rays, 0.5, 0.4, 0.5, samples=samples,
                                 generator=_gen(seed), return_error=True)

    outs, errs = zip(*(run(seed, 256) for seed in range(16)), strict=True)
    spread = torch.stack(outs).std(0)
    predicted = torch.stack(errs).mean(0)
    ratio = (spread / predicted).mean()  # 8 pixels x 3 channels of 16-seed spreads: about +-5% around 1
    assert 0.85 < ratio < 1.15, ratio
    fall = (predicted / run(99, 1024)[1]).mean()
    assert 1.8 < fall < 2.2, fall  # 4x the samples halves the error


def test_visible_normals_of_a_view_on_the_normal_are_unit():
    # A view within rounding of the normal (|(vx, vy)| ~ 1e-33, as an exactly horizontal normal's frame gives)
    # must still draw unit half vectors spread over the lobe, not collapse onto the normal.
    v = torch.tensor([[-3.7e-33, 1e-34, 1.0]], dtype=F64).expand(256, 3)
    u1, u2 = torch.rand(2, 256, generator=_gen(1), dtype=F64)
    h = sample_vndf(v, 0.5, u1, u2)
    assert torch.allclose(h.norm(dim=-1), torch.ones(256, dtype=F64))
    assert torch.allclose(h, sample_vndf(torch.tensor([[0.0, 0.0, 1.0]], dtype=F64).expand(256, 3), 0.5, u1, u2))


def test_mis_weights_sum_to_one():
    p = torch.tensor([0.0, 1e-30, 0.5, 3.0, 1e30, 0.0, 2.0])
    q = torch.tensor([1.0, 1.0, 0.5, 1e-3, 1.0, 5.0, 0.0])
    total = mc._power(p, q) + mc._power(q, p)
    assert torch.allclose(total, torch.ones_like(total), rtol=0, atol=1e-6)
    assert mc._power(torch.zeros(1), torch.zeros(1)).item() == 0  # no strategy draws there: no weight, no NaN


def test_shared_and_independent_draws_agree_in_expectation_and_the_same_state_gives_the_same_image():
    env = torch.rand(1, 3, 8, 16, generator=_gen(1))
    n = torch.randn(1, 3, 3, 3, generator=_gen(2))
    args = (EnvironmentSampler(env), env, n, torch.ones(1, 1, 3, 3), torch.randn(1, 3, 3, 3, generator=_gen(5)))
    for independent in (True, False):
        assert torch.equal(monte_carlo_shade(*args, samples=32, generator=_gen(7), independent=independent),
                           monte_carlo_shade(*args, samples=32, generator=_gen(7), independent=independent))
    a, ea = monte_carlo_shade(*args, samples=2048, generator=_gen(1), return_error=True)
    b, eb = monte_carlo_shade(*args, samples=2048, generator=_gen(2), independent=False, return_error=True)
    assert ((a - b).abs() <= 4.5 * torch.sqrt(ea**2 + eb**2) + 1e-7).all()


def test_masked_back_facing_and_zero_normals():
    env = torch.rand(2, 3, 8, 16, generator=_gen(1))
    n = torch.randn(2, 3, 4, 5, generator=_gen(2))
    n[0, :, 0, 0] = 0.0
    mask = torch.ones(2, 1, 4, 5)
    mask[1, :, 2] = 0.0
    rays = torch.randn(1, 4, 5, 3, generator=_gen(3))
    out = monte_carlo_shade(EnvironmentSampler(env), env, n, mask, rays, samples=64, generator=_gen(4))
    assert out.shape == (2, 3, 4, 5) and torch.isfinite(out).all() and (out >= 0).all()
    assert (out[0, :, 0, 0] == 0).all() and (out[1, :, 2] == 0).all()
    flipped = monte_carlo_shade(EnvironmentSampler(env), env, -n, mask, rays, samples=64, generator=_gen(4))
    assert torch.equal(out, flipped)  # a back-facing normal is shaded as its flip toward the eye


def test_gradcheck_map_and_materials():
    env = (torch.rand(1, 3, 2, 4, generator=_gen(1), dtype=F64) + 0.2).requires_grad_()
    s = EnvironmentSampler(env.detach())
    n = torch.randn(1, 3, 1, 2, generator=_gen(2), dtype=F64)
    rays = torch.nn.functional.normalize(-n.permute(0, 2, 3, 1) + 0.3, dim=-1)
    albedo = torch.tensor([[0.8, 0.4, 0.2]], dtype=F64).view(1, 3, 1, 1).expand(1, 3, 1, 2).clone().requires_grad_()
    metallic = torch.full((1, 1, 1, 2), 0.4, dtype=F64, requires_grad=True)
    rough = torch.full((1, 1, 1, 2), 0.5, dtype=F64)
    for multiscatter in (False, True):
        def f(e, a, m, ms=multiscatter):
            return monte_carlo_shade(s, e, n, torch.ones(1, 1, 1, 2), rays, a, rough, m, samples=4,
                                     generator=_gen(3), masking=MS_MASKING[0], multiscatter=ms)
        assert torch.autograd.gradcheck(f, (env, albedo, metallic), fast_mode=True)


def test_roughness_gradient_is_that_of_the_integral():
    # The draws are held fixed and the integrand differentiated: under L = 1 the gradient estimates
    # d(F0 A + B)/dr (Smith-Schlick's table, by central differences of the quadrature), within its noise: over
    # seeds its standard deviation at 2^13 samples is about 0.031 here, so 0.14 is 4.5 of them.
    n, nv, rays = _tilted(3, 60.0)
    env = torch.ones(1, 3, 8, 16, dtype=F64)
    r = torch.full((1, 1, 1, 3), 0.5, dtype=F64, requires_grad=True)
    out = monte_carlo_shade(EnvironmentSampler(env), env, n, torch.ones(1, 1, 1, 3), rays, 1.0, r, 1.0,
                            samples=1 << 13, generator=_gen(4), masking="smith-schlick")
    out[:, 0].sum().backward()
    a1, b1 = brdf_integral(nv, 0.5 + 1e-4)
    a0, b0 = brdf_integral(nv, 0.5 - 1e-4)
    want = ((a1 + b1) - (a0 + b0)) / 2e-4
    assert ((r.grad[0, 0, 0] - want).abs() < 0.14).all(), (r.grad, want)


def test_split_sum_terms_gradcheck_in_roughness():
    nv = torch.tensor([0.3, 0.8], dtype=F64)
    r = torch.tensor([0.4, 0.7], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: mc._SplitSum.apply(nv, x, MS_MASKING[0]), (r,))


@pytest.mark.parametrize("kwargs, error, message", [
    ({"roughness": 1.5}, ValueError, "roughness must lie in \\[0, 1\\]"),
    ({"metallic": float("nan")}, ValueError, "metallic must lie in \\[0, 1\\]"),
    ({"albedo": torch.ones(1, 2, 2, 2)}, ValueError, "albedo must be a float or \\(B, 3, 2, 2\\)"),
    ({"samples": 0}, ValueError, "samples must be an int >= 1"),
    ({"masking": "schlick"}, ValueError, "masking must be one of"),
    ({"return_error": True, "samples": 1}, ValueError, "return_error needs samples >= 2"),
    ({"independent": 1}, TypeError, "independent must be a bool"),
    ({"generator": 3}, TypeError, "generator must be a torch.Generator"),
])
def test_bad_materials_and_settings_are_refused(kwargs, error, message):
    env = torch.rand(1, 3, 8, 16)
    args = (EnvironmentSampler(env), env, torch.randn(1, 3, 2, 2), torch.ones(1, 1, 2, 2), torch.randn(1, 2, 2, 3))
    with pytest.raises(error, match=message):
        monte_carlo_shade(*args, **kwargs)


def test_a_map_other_than_the_samplers_is_refused():
    env = torch.rand(1, 3, 8, 16)
    with pytest.raises(ValueError, match="the sampler's map"):
        monte_carlo_shade(EnvironmentSampler(env), torch.rand(1, 3, 4, 8), torch.randn(1, 3, 2, 2),
                          torch.ones(1, 1, 2, 2), torch.randn(1, 2, 2, 3))
