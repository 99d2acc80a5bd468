"""The one BRDF definition (torchenv.light.microfacet) against closed forms and float64 quadrature."""

from __future__ import annotations

import math

import pytest
import torch

from torchenv.light.microfacet import (
    MASKING,
    check_masking,
    fresnel_schlick,
    ggx_ndf,
    multiple_scattering,
    sample_vndf,
    smith_g1,
    smith_g2,
    smith_lambda,
    visibility,
    vndf_pdf,
)

D64 = torch.float64


def _hemisphere(n: int = 600) -> tuple[torch.Tensor, torch.Tensor]:
    """Midpoint directions over the upper hemisphere (z up) and their solid angles."""
    t = (torch.arange(n, dtype=D64) + 0.5) * (math.pi / 2 / n)
    p = (torch.arange(4 * n, dtype=D64) + 0.5) * (2 * math.pi / (4 * n))
    tt, pp = torch.meshgrid(t, p, indexing="ij")
    d = torch.stack([torch.sin(tt) * torch.cos(pp), torch.sin(tt) * torch.sin(pp), torch.cos(tt)], -1)
    return d, torch.sin(tt) * (math.pi / 2 / n) * (2 * math.pi / (4 * n))


def _view(theta: float) -> torch.Tensor:
    return torch.tensor([math.sin(theta), 0.0, math.cos(theta)], dtype=D64)


def test_hand_values():
    # Smith's G1 = 2 / (1 + sqrt(1 + alpha^2 tan^2)): at n.v = 0.5, alpha = 0.36, tan^2 = 3.
    want = 2 / (1 + math.sqrt(1 + 0.36**2 * 3))
    assert float(smith_g1(torch.tensor(0.5, dtype=D64), 0.36)) == pytest.approx(want, rel=1e-12)
    assert want == pytest.approx(0.918, abs=5e-4)
    assert float(smith_g1(torch.tensor(0.5, dtype=D64), 0.36, "smith-schlick")) == pytest.approx(
        0.5 / (0.5 * 0.82 + 0.18), rel=1e-12)
    # alpha = 1: D is uniform, 1 / pi, over the hemisphere of half vectors.
    c = torch.linspace(0.01, 1, 7, dtype=D64)
    assert torch.allclose(ggx_ndf(c, 1.0), torch.full_like(c, 1 / math.pi))
    assert float(ggx_ndf(torch.tensor(-0.2, dtype=D64), 0.5)) == 0.0
    assert torch.allclose(fresnel_schlick(torch.tensor([1.0, 0.0, 0.5], dtype=D64), 0.04),
                          torch.tensor([0.04, 1.0, 0.04 + 0.96 / 32], dtype=D64))
    # Lambda of a tiny slope without cancellation: alpha^2 tan^2 / 4 to first order.
    lam = smith_lambda(torch.tensor(math.cos(1e-5), dtype=D64), 0.5)
    assert float(lam) == pytest.approx(0.25 * math.tan(1e-5) ** 2 / 4, rel=1e-6)


@pytest.mark.parametrize("alpha", [0.02, 0.1, 0.36, 0.7, 1.0])
def test_ndf_is_normalised(alpha):
    # integral of D(h) (n.h) dh over the hemisphere = 1 (in psi with tan(theta) = alpha tan(psi) for narrow lobes).
    n = 4000
    psi = (torch.arange(n, dtype=D64) + 0.5) * (math.pi / 2 / n)
    theta = torch.atan(alpha * torch.tan(psi))
    dtheta = alpha / torch.cos(psi) ** 2 / (1 + (alpha * torch.tan(psi)) ** 2) * (math.pi / 2 / n)
    total = (ggx_ndf(torch.cos(theta), alpha) * torch.cos(theta) * torch.sin(theta) * dtheta).sum() * 2 * math.pi
    assert float(total) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("masking", MASKING)
def test_visibility_is_g2_over_the_cosines(masking):
    g = torch.Generator().manual_seed(1)
    nl, nv = torch.rand(200, generator=g, dtype=D64) + 1e-3, torch.rand(200, generator=g, dtype=D64) + 1e-3
    alpha = torch.rand(200, generator=g, dtype=D64)
    v = visibility(nl.clamp(max=1), nv.clamp(max=1), alpha, masking)
    ref = smith_g2(nl.clamp(max=1), nv.clamp(max=1), alpha, masking) / (4 * nl.clamp(max=1) * nv.clamp(max=1))
    assert torch.allclose(v, ref, rtol=1e-12, atol=0)
    below = visibility(-nl, nv, alpha, masking)
    assert bool((below == 0).all())


def test_height_correlation_masks_less_than_the_product():
    # 1 / (1 + L1 + L2) >= 1 / ((1 + L1)(1 + L2)): the correlated term is the brighter one, equal at normal incidence.
    c = torch.linspace(0.05, 1, 20, dtype=D64)
    nl, nv = torch.meshgrid(c, c, indexing="ij")
    for alpha in (0.1, 0.5, 1.0):
        corr, sep = smith_g2(nl, nv, alpha), smith_g2(nl, nv, alpha, "smith-separable")
        assert bool((corr >= sep - 1e-15).all())
        assert torch.allclose(corr[-1, -1], sep[-1, -1])


@pytest.mark.parametrize("alpha,theta", [(0.05, 0.3), (0.3, 1.0), (0.6, 1.4), (1.0, 0.2)])
def test_vndf_density_is_vndf_pdf(alpha, theta):
    """E[g(l) / pdf(l)] over the sampled directions equals the quadrature of g: the density is the stated pdf."""
    v = _view(theta)
    d, dw = _hemisphere()
    nv = v[2]

    def g(l):  # noqa: E741  a smooth test function on the upper hemisphere, weighted by the lobe
        h = l + v
        h = h / h.norm(dim=-1, keepdim=True)
        return ggx_ndf(h[..., 2], alpha) * visibility(l[..., 2], nv.expand_as(l[..., 2]), alpha) * l[..., 2] \
            * (1 + l[..., 0] ** 2)

    exact = float((g(d) * dw).sum())
    n = 1 << 18
    gen = torch.Generator().manual_seed(7)
    u1, u2 = torch.rand(n, generator=gen, dtype=D64), torch.rand(n, generator=gen, dtype=D64)
    h = sample_vndf(v.expand(n, 3), alpha, u1, u2)
    vh = h @ v
    l = 2 * vh[:, None] * h - v  # noqa: E741
    pdf = vndf_pdf(nv.expand(n), h[:, 2], vh, alpha)
    assert bool((pdf > 0).all()) and bool((h[:, 2] >= 0).all())
    x = torch.where(l[:, 2] > 0, g(l) / pdf, torch.zeros(n, dtype=D64))
    err = float(x.std()) / math.sqrt(n)
    assert abs(float(x.mean()) - exact) < 5 * err + 1e-4 * exact


@pytest.mark.parametrize("alpha,theta", [(0.1, 0.5), (0.5, 1.2), (1.0, 0.0)])
def test_vndf_pdf_integrates_to_one(alpha, theta):
    # pdf(h) = G1(v) max(v.h, 0) D(h) / (n.v) over the hemisphere of h; with pdf(l) = pdf(h) / (4 v.h).
    v = _view(theta)
    h, dw = _hemisphere(800)
    vh = h @ v
    pdf_h = vndf_pdf(v[2].expand_as(vh), h[..., 2], vh, alpha) * 4 * vh
    assert float((pdf_h * dw).sum()) == pytest.approx(1.0, abs=2e-3 if alpha < 0.2 else 1e-4)


@pytest.mark.parametrize("masking", MASKING)
def test_gradients_are_finite_at_the_horizon_and_the_mirror(masking):
    nl = torch.tensor([0.0, 1e-9, 0.3, 1.0], dtype=D64, requires_grad=True)
    nv = torch.tensor([1e-9, 0.0, 1.0, 0.5], dtype=D64, requires_grad=True)
    alpha = torch.tensor([0.0, 1e-8, 0.5, 1.0], dtype=D64, requires_grad=True)
    out = visibility(nl, nv, alpha, masking) + smith_g2(nl, nv, alpha, masking) + ggx_ndf(nl, alpha) \
        + smith_g1(nv, alpha, masking)
    out.sum().backward()
    for t in (nl, nv, alpha):
        assert bool(torch.isfinite(t.grad).all())
    assert bool(torch.isfinite(out).all())


def test_vndf_handles_normal_incidence_and_tiny_alpha():
    n = 64
    u = torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=D64)
    for alpha in (1e-7, 0.5):
        h = sample_vndf(_view(0.0).expand(n, 3), alpha, u, u.flip(0))
        assert bool(torch.isfinite(h).all())
        assert torch.allclose(h.norm(dim=-1), torch.ones(n, dtype=D64))
    # A near-mirror's half vectors hug the normal: tan(theta_h) = alpha tan(psi), psi within the draws' range.
    h = sample_vndf(_view(0.7).expand(n, 3), 1e-7, u, u.flip(0))
    assert bool((h[:, :2].norm(dim=-1) < 100 * 1e-7).all())


def test_multiple_scattering_weights():
    a, b = torch.tensor([0.3, 0.8], dtype=D64), torch.tensor([0.05, 0.1], dtype=D64)
    s, m = multiple_scattering(1.0, a, b)
    assert torch.allclose(s + m, torch.ones(2, dtype=D64))
    s, m = multiple_scattering(0.5, a, b)
    e_ms, f_avg = 1 - a - b, 0.5 + 0.5 / 21
    assert torch.allclose(s, 0.5 * a + b)
    assert torch.allclose(m, (0.5 * a + b) * f_avg / (1 - e_ms * f_avg) * e_ms)


def test_unknown_masking_is_refused():
    with pytest.raises(ValueError, match="masking must be one of"):
        check_masking("beckmann")
    with pytest.raises(ValueError, match="smith-schlick"):
        visibility(torch.tensor(0.5), torch.tensor(0.5), 0.3, "schlick")
