"""Filtered importance sampling of the GGX lobe (``torchenv.light.importance``) against exact references.

* the fixed pattern (Hammersley: stratified radii, a permutation of ``k / N`` for the angles);
* under a constant map the estimate is the ``N``-point quadrature of the directional albedo: equal to that
  quadrature (float64, 1e-12), and within the pattern's stated error of the exact albedo (a dense float64
  midpoint rule over the GGX distribution's own parametrisation, independent of the visible-normal sampling);
* convergence on a smooth map towards its exact integral as ``N`` grows (the filter's blur shrinks with ``N``);
* ``r = 0`` is the mirror (level 0 along ``R``); grazing views, zero and non-finite normals stay finite,
  gradients too; float64 ``gradcheck`` with respect to the pyramid and the roughness; the module is the
  function; bad input raises.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from torchenv.core.mip import pole_aware_pyramid
from torchenv.core.sampling import radial_sample
from torchenv.light.importance import ImportanceSpecular, hammersley, importance_specular
from torchenv.light.microfacet import sample_vndf, smith_g1, smith_g2, visibility

F64 = torch.float64
UP = torch.tensor([0.0, 0.0, 1.0], dtype=F64).view(1, 1, 1, 3)


def _view(nv: float) -> torch.Tensor:
    return torch.tensor([math.sqrt(1 - nv * nv), 0.0, nv], dtype=F64).view(1, 1, 1, 3)


def _ndf_quadrature(nv: float, r: float, light=None, m: int = 1024):
    """``(A, B)`` of ``integral D V F n.l dl`` (``F = F0 (1 - Fc) + Fc``) with the normal ``+z`` and ``v`` in the
    xz plane, by the midpoint rule in ``(u, phi)`` of GGX's inverse CDF ``tan^2 theta_h = alpha^2 u / (1 - u)``
    (``D (n.h) dh = du dphi / 2 pi``, ``dl = 4 (v.h) dh``); ``light(l)`` weighs the integrand (default 1)."""
    a = r * r
    u = (torch.arange(m, dtype=F64) + 0.5) / m
    phi = u * 2 * math.pi
    u, phi = torch.meshgrid(u, phi, indexing="ij")
    ch = 1 / torch.sqrt(1 + a * a * u / (1 - u))
    sh = torch.sqrt(1 - ch * ch)
    h = torch.stack([sh * torch.cos(phi), sh * torch.sin(phi), ch], -1)
    v = _view(nv).view(3)
    vh = (h * v).sum(-1)
    l = 2 * vh.unsqueeze(-1) * h - v  # noqa: E741
    nl = l[..., 2]
    g = visibility(nl, torch.full_like(nl, nv), a) * nl.clamp_min(0) * 4 * vh.clamp_min(0) / ch
    if light is not None:
        g = g * light(l)
    fc = (1 - vh.clamp(0, 1)) ** 5
    return float((g * (1 - fc)).mean()), float((g * fc).mean())


def _constant(c: float = 2.0, h: int = 8) -> list[torch.Tensor]:
    return [torch.full((1, 1, h >> k, 2 * (h >> k)), c, dtype=F64) for k in range(4)]


# --------------------------------------------------------------------------------------------- the pattern


def test_hammersley_pattern() -> None:
    u1, u2 = hammersley(16, dtype=F64)
    assert torch.equal(u1, (torch.arange(16, dtype=F64) + 0.5) / 16)
    assert torch.equal(u2.sort().values, torch.arange(16, dtype=F64) / 16)  # one angle per stratum
    assert float(u2[1]) == 0.5 and float(u2[3]) == 0.75
    u1, u2 = hammersley(1)
    assert u1.tolist() == [0.5] and u2.tolist() == [0.0]


# --------------------------------------------------------------------------------------------- constant maps


@pytest.mark.parametrize(("r", "nv"), [(0.3, 0.5), (0.6, 0.2), (1.0, 0.9)])
def test_constant_map_is_the_pattern_quadrature(r: float, nv: float) -> None:
    # The N-point quadrature written out: mean over the pattern of (1 - Fc) G2 / G1 and Fc G2 / G1.
    n = 16
    u1, u2 = hammersley(n, dtype=F64)
    v = _view(nv).view(3)
    h = sample_vndf(v, r * r, u1, u2)
    vh = (h * v).sum(-1)
    nl = 2 * vh * h[:, 2] - nv
    nvt = torch.tensor(nv, dtype=F64)
    ratio = smith_g2(nl, nvt, r * r) / smith_g1(nvt, r * r)
    fc = (1 - vh) ** 5
    s, t = importance_specular(_constant(2.0), UP, _view(nv), r, n)
    torch.testing.assert_close(s.view(()), 2 * (ratio * (1 - fc)).mean(), rtol=0, atol=1e-12)
    torch.testing.assert_close(t.view(()), 2 * (ratio * fc).mean(), rtol=0, atol=1e-12)


# The pattern's error on the directional albedo A + B (max over r in {0.1, 0.3, 0.6, 1}, n.v in {0.1, 0.3, 0.7,
# 1}, measured 3.5e-2, 2.2e-2 and 3.7e-3 for N = 8, 32, 128, against a 2048^2 midpoint rule; the 1024^2 rule
# used here is within 1e-3 of that one).
PATTERN_ERROR = {8: 4e-2, 32: 2.5e-2, 128: 5e-3}


@pytest.mark.parametrize("r", [0.1, 0.3, 0.6, 1.0])
def test_constant_map_directional_albedo(r: float) -> None:
    for nv in (0.1, 0.4, 1.0):
        a, b = _ndf_quadrature(nv, r)
        for n, tol in PATTERN_ERROR.items():
            s, t = importance_specular(_constant(2.0), UP, _view(nv), r, n)
            assert abs(float(s + t) / 2 - (a + b)) < tol, (r, nv, n)
            # F0 = 0.04: F0 A + B, the same sums.
            assert abs(float(0.04 * s + t) / 2 - (0.04 * a + b)) < tol, (r, nv, n)


# --------------------------------------------------------------------------------------------- convergence


def test_converges_on_a_smooth_map() -> None:
    h = 64
    row = (torch.arange(h, dtype=F64) + 0.5) / h * math.pi
    col = (torch.arange(2 * h, dtype=F64) + 0.5) / (2 * h) * 2 * math.pi
    t, p = torch.meshgrid(row, col, indexing="ij")
    x, y, z = torch.sin(t) * torch.cos(p), torch.cos(t), torch.sin(t) * torch.sin(p)

    def light(d):  # the map's function of a direction (+Y up, u = atan2(z, x) / 2 pi)
        return 1 + 0.5 * d[..., 0] + 0.4 * d[..., 1] ** 2 + 0.3 * d[..., 2] * d[..., 1]

    equi = light(torch.stack([x, y, z], -1)).view(1, 1, h, 2 * h)
    pyr = pole_aware_pyramid(equi)
    # The local frame of the quadrature (normal +z, v in the xz plane) turned so that the normal is world +X.
    rot = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=F64)  # local z -> world x, local x -> -z
    errs = {}
    for r, nv in ((0.3, 0.6), (0.6, 0.35)):
        a, b_exact = _ndf_quadrature(nv, r, lambda d: light(d @ rot.T))
        n = (UP.view(3) @ rot.T).view(1, 1, 1, 3)
        v = (_view(nv).view(3) @ rot.T).view(1, 1, 1, 3)
        for samples in (8, 32, 128, 512):
            s, tt = importance_specular(pyr, n, v, r, samples)
            errs[(r, samples)] = abs(float(s + tt) - (a + b_exact)) / (a + b_exact)
    for r in (0.3, 0.6):
        e = [errs[(r, k)] for k in (8, 32, 128, 512)]
        # Measured: 1e-3, 9e-3, 2e-4, 5e-4 (r = 0.3) and 6e-2, 2e-2, 1e-3, 6e-4 (r = 0.6): the fixed pattern's
        # error falls by 10x and more from N <= 32 to N >= 128, down to the floor of the 64-row map's bilinear
        # level 0 (the reference integrates the function itself).
        assert e[3] < 1e-3 and max(e[2], e[3]) < max(e[0], e[1]) / 10, (r, e)


# --------------------------------------------------------------------------------------------- edge cases


def test_mirror_at_zero_roughness() -> None:
    gen = torch.Generator().manual_seed(0)
    equi = torch.rand(1, 3, 16, 32, generator=gen, dtype=F64) + 0.1
    pyr = pole_aware_pyramid(equi)
    n = F.normalize(torch.randn(1, 4, 5, 3, generator=gen, dtype=F64), dim=-1)
    v = F.normalize(n + 0.8 * torch.randn(1, 4, 5, 3, generator=gen, dtype=F64), dim=-1)
    v = torch.where((v * n).sum(-1, keepdim=True) > 0.05, v, n)
    s, t = importance_specular(pyr, n, v, 0.0, 8)
    r_dir = 2 * (v * n).sum(-1, keepdim=True) * n - v
    want = radial_sample(equi, r_dir)  # level 0, bilinear, along R
    fc = ((1 - (v * n).sum(-1)) ** 5).unsqueeze(1)
    torch.testing.assert_close(s, want * (1 - fc), rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(t, want * fc, rtol=1e-6, atol=1e-9)


def test_finite_at_the_edges() -> None:
    pyr = pole_aware_pyramid(torch.rand(1, 3, 8, 16, dtype=F64) + 0.1)
    n = torch.tensor([[0.0, 0, 1], [0, 0, 1], [0, 0, 0], [float("nan"), 0, 1], [0, 0, -1], [0, 1, 0]], dtype=F64)
    v = torch.tensor([[1.0, 0, 0], [1, 0, 1e-7], [0, 0, 1], [0, 0, 1], [0, 0, -1], [0, 1, 0]], dtype=F64)
    v = F.normalize(v, dim=-1)
    rough = torch.tensor([0.5, 0.0, 0.5, 0.5, 1.0, 0.0], dtype=F64, requires_grad=True)
    levels = [t.clone().requires_grad_() for t in pyr]
    s, t = importance_specular(levels, n.view(1, 6, 1, 3), v.view(1, 6, 1, 3), rough.view(1, 6, 1), 8)
    assert torch.isfinite(s).all() and torch.isfinite(t).all()
    (s.sum() + t.sum()).backward()
    assert torch.isfinite(rough.grad).all() and all(torch.isfinite(x.grad).all() for x in levels)


def test_gradcheck_pyramid_and_roughness() -> None:
    gen = torch.Generator().manual_seed(3)
    pyr = [t.detach() for t in pole_aware_pyramid(torch.rand(1, 2, 8, 16, generator=gen, dtype=F64) + 0.1)]
    n = F.normalize(torch.randn(1, 2, 3, 3, generator=gen, dtype=F64), dim=-1)
    v = F.normalize(n + 0.5 * torch.randn(1, 2, 3, 3, generator=gen, dtype=F64), dim=-1)
    v = torch.where((v * n).sum(-1, keepdim=True) > 0.1, v, n)
    rough = torch.rand(1, 2, 3, generator=gen, dtype=F64) * 0.8 + 0.15

    def f(r, *levels):
        s, t = importance_specular(list(levels), n, v, r, 4)
        return s, t

    assert torch.autograd.gradcheck(f, (rough.clone().requires_grad_(), *(t.clone().requires_grad_() for t in pyr)))


def test_module_equals_function_and_batches() -> None:
    gen = torch.Generator().manual_seed(4)
    pyr = pole_aware_pyramid(torch.rand(1, 3, 16, 32, generator=gen) + 0.1)
    n = F.normalize(torch.randn(2, 3, 4, 3, generator=gen), dim=-1)
    v = F.normalize(n + torch.randn(2, 3, 4, 3, generator=gen), dim=-1)
    rough = torch.rand(2, 3, 4, generator=gen)
    want = importance_specular(pyr, n, v, rough, 12, -0.25)
    got = ImportanceSpecular(12, -0.25)(pyr, n, v, rough)
    assert all(torch.equal(a, b) for a, b in zip(want, got, strict=True))
    # A batch of 1 map serves both views as two maps of the same texels do; each view as its own call.
    pyr2 = [t.expand(2, -1, -1, -1).contiguous() for t in pyr]
    for a, b in zip(want, importance_specular(pyr2, n, v, rough, 12, -0.25), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    for k in range(2):
        for a, b in zip(want, importance_specular(pyr, n[k : k + 1], v[k : k + 1], rough[k : k + 1], 12, -0.25),
                        strict=True):
            torch.testing.assert_close(a[k : k + 1], b, rtol=1e-5, atol=1e-6)


def test_bad_input() -> None:
    pyr = pole_aware_pyramid(torch.rand(1, 3, 8, 16))
    n = torch.tensor([0.0, 1, 0]).expand(1, 2, 2, 3)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="samples"):
            importance_specular(pyr, n, n, 0.5, bad)
        with pytest.raises(ValueError, match="samples"):
            ImportanceSpecular(bad)
    with pytest.raises(ValueError, match="masking"):
        importance_specular(pyr, n, n, 0.5, 4, masking="beckmann")
    with pytest.raises(ValueError, match="lod_bias"):
        importance_specular(pyr, n, n, 0.5, 4, lod_bias=float("nan"))
    with pytest.raises(ValueError, match="roughness"):
        importance_specular(pyr, n, n, 1.5, 4)
    with pytest.raises(ValueError, match="roughness"):
        importance_specular(pyr, n, n, torch.rand(1, 3, 2), 4)
    with pytest.raises(ValueError, match="view"):
        importance_specular(pyr, n, n[:, :1], 0.5, 4)
    with pytest.raises(ValueError, match="batch"):
        importance_specular([t.expand(3, -1, -1, -1) for t in pyr], n.expand(2, -1, -1, -1),
                            n.expand(2, -1, -1, -1), 0.5, 4)
