"""PBR deferred shading (split-sum image-based lighting) against exact references.

* the mirror output is unchanged without material buffers (pinned to the bare lookups);
* roughness 0, metallic 1, albedo 1 reproduces the mirror (up to the table's ``A + B`` at roughness ~0);
* a constant environment ``L = c`` has ``E = c`` and ``P_r = c`` exactly, so the image is
  ``c (albedo (1 - metallic) + F0 A + B)`` with ``(A, B)`` from the float64 quadrature ``brdf_integral``;
* each term against its own layer (SH irradiance, prefiltered specular, the split-sum table);
* gradients (float64 gradcheck) with respect to the map and the material buffers; bad materials; ONNX.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchenv.core.sampling import radial_sample
from torchenv.light import brdf_integral, brdf_lut, brdf_lut_sample, diffuse_irradiance
from torchenv.light.specular import specular_sample
from torchenv.render.shading import (
    DeferredShading,
    ImageLighting,
    ShadePbr,
    ShadingEnvironment,
    _lut_lookup,
    image_lighting,
    reflect,
    shade,
)
from torchenv.testing.fixtures import random_equirect, random_gbuffer, random_materials

F64 = torch.float64




# --------------------------------------------------------------------------------------------- the mirror


def test_mirror_unchanged_without_materials() -> None:
    equi = random_equirect()
    n, m, v = random_gbuffer(2, 6, 7, 1)
    got = shade(n, m, v, equi)
    r = reflect(v, n.permute(0, 2, 3, 1))
    want = radial_sample(equi, r) * m + radial_sample(equi, v) * (1 - m)
    assert torch.allclose(got, want, atol=1e-6)  # (bit-for-bit against the pre-PBR code: checked at the change)
    module = DeferredShading(equi)
    assert torch.equal(module(n, m, v), shade(n, m, v, module.prepared))


def test_explicit_mirror_materials_match_mirror() -> None:
    equi = random_equirect(32)
    n, m, v = random_gbuffer(2, 8, 9, 2)
    mirror = shade(n, m, v, equi)
    lit = image_lighting(equi)
    pbr = shade(n, m, v, equi, albedo=torch.ones(2, 3, 8, 9), roughness=torch.zeros(2, 1, 8, 9),
                metallic=torch.ones(2, 1, 8, 9), lighting=lit)
    # A + B of the table's first row (roughness 1/128) is 1 / (1 + 2 Lambda(n.v)) with Lambda = alpha^2 tan^2 / 4 for
    # the height-correlated Smith term: 1 - 3.1e-5 at n.v = 1/128 (where n.v -> 0 is clamped), 1 - 2e-7 at n.v = 0.1.
    assert torch.allclose(pbr, mirror, rtol=4e-5, atol=0)
    nv = (v * n.permute(0, 2, 3, 1)).sum(-1).abs().unsqueeze(1).expand_as(pbr)
    assert torch.allclose(pbr[nv > 0.1], mirror[nv > 0.1], rtol=1e-6, atol=0)
    # Scalars and the defaults of missing buffers (albedo 1, roughness 0, metallic 1) give the same image.
    assert torch.allclose(shade(n, m, v, equi, roughness=0.0, lighting=lit), pbr, atol=1e-6)


# --------------------------------------------------------------------------------------------- exact values


def test_constant_environment_closed_form() -> None:
    c = 1.7
    equi = torch.full((1, 3, 16, 32), c, dtype=F64)
    n, m, v = random_gbuffer(2, 5, 6, 3, F64)
    alb, rough, metal = random_materials(2, 5, 6, 4, F64)
    got = shade(n, m, v, equi, albedo=alb, roughness=rough, metallic=metal, background=False)
    nv = (v * n.permute(0, 2, 3, 1)).sum(-1).abs().clamp(1e-9, 1)
    f0 = 0.04 + (alb - 0.04) * metal
    # E = c and P_r = c exactly: with the table's own (A, B) the image is exact to rounding.
    a, b = brdf_lut_sample(brdf_lut(64, dtype=F64), nv, rough[:, 0])
    want = c * (alb * (1 - metal) + f0 * a.unsqueeze(1) + b.unsqueeze(1)) * m
    assert torch.allclose(got, want, atol=1e-12)
    # Against the float64 quadrature of (A, B): the 64^2 table's bilinear interpolation error (measured over 4e4
    # random points: A and B within 1.3e-2 for n.v >= 1/64 and 8.4e-3 for n.v >= 0.03, largest at low roughness and
    # grazing n.v, where G2 changes fast; 3.2e-4 at these points; grazing n.v reads the first column, clamped).
    a, b = brdf_integral(nv, rough[:, 0])
    want = c * (alb * (1 - metal) + f0 * a.unsqueeze(1) + b.unsqueeze(1)) * m
    sel = (nv >= 1 / 64).unsqueeze(1).expand_as(got)
    assert float((got - want)[sel].abs().max()) <= 1e-3 * c


def _fdez_aguera(f0, a, b):
    """Fdez-Aguera 2019, eq. (written here from the paper): E_ss = A + B, E_ms = 1 - E_ss, F_avg = F0 + (1 - F0) / 21,
    F_ss E_ss = F0 A + B, F_ms = F_ss E_ss F_avg / (1 - E_ms F_avg); Lo = F_ss E_ss P + F_ms E_ms E."""
    fss_ess = f0 * a + b
    e_ms = 1 - (a + b)
    f_avg = f0 + (1 - f0) / 21
    return fss_ess, fss_ess * f_avg / (1 - e_ms * f_avg) * e_ms


def test_multiscatter_constant_environment_closed_form() -> None:
    c = 0.8
    equi = torch.full((1, 3, 16, 32), c, dtype=F64)
    n, m, v = random_gbuffer(2, 5, 6, 23, F64)
    alb, rough, metal = random_materials(2, 5, 6, 24, F64)
    got = shade(n, m, v, equi, albedo=alb, roughness=rough, metallic=metal, background=False, multiscatter=True)
    nv = (v * n.permute(0, 2, 3, 1)).sum(-1).abs().clamp(1e-9, 1)
    f0 = 0.04 + (alb - 0.04) * metal
    a, b = brdf_lut_sample(brdf_lut(64, dtype=F64), nv, rough[:, 0])
    single, multiple = _fdez_aguera(f0, a.unsqueeze(1), b.unsqueeze(1))
    want = c * (alb * (1 - metal) + single + multiple) * m
    assert torch.allclose(got, want, atol=1e-12)
    off = shade(n, m, v, equi, albedo=alb, roughness=rough, metallic=metal, background=False)
    # the compensation only adds light, and never more than single scattering lost (F_ms <= 1)
    gain = (got - off)[m.expand_as(got) > 0]
    assert bool((gain >= 0).all()) and bool((gain <= c * (1 - (a + b)).unsqueeze(1).expand_as(got)[
        m.expand_as(got) > 0] + 1e-12).all())


def test_multiscatter_terms_against_their_layers() -> None:
    """The multiple-scattering lobe reads the diffuse term's SH irradiance E(N), at the normal flipped to the eye."""
    equi = random_equirect(16, 25, F64)
    n, m, v = random_gbuffer(1, 4, 5, 26, F64)
    alb, rough, metal = random_materials(1, 4, 5, 27, F64)
    lit = image_lighting(equi)
    got = shade(n, m, v, equi, albedo=alb, roughness=rough, metallic=metal, lighting=lit, background=False,
                multiscatter=True)
    nn_ = n.permute(0, 2, 3, 1)
    cos = (v * nn_).sum(-1, keepdim=True)
    irr = diffuse_irradiance(equi, torch.where(cos > 0, -nn_, nn_))
    spec = specular_sample(lit.specular, reflect(v, nn_), rough[:, 0])
    a, b = brdf_lut_sample(lit.lut, cos[..., 0].abs(), rough[:, 0])
    single, multiple = _fdez_aguera(0.04 + (alb - 0.04) * metal, a.unsqueeze(1), b.unsqueeze(1))
    want = (alb * (1 - metal) * irr + spec * single + irr * multiple) * m
    assert torch.allclose(got, want, atol=1e-10)


def test_masking_option_and_environment_settings() -> None:
    equi = random_equirect(16, 28)
    n, m, v = random_gbuffer(1, 4, 5, 29)
    alb, rough, metal = random_materials(1, 4, 5, 30)
    env = ShadingEnvironment(equirect=equi)
    smith, schlick = env.lighting(), env.lighting(masking="smith-schlick")
    assert env.lighting() is smith and env.lighting(masking="smith-schlick") is schlick  # kept per masking
    assert torch.equal(schlick.lut, brdf_lut(64, masking="smith-schlick"))
    assert torch.equal(smith.lut, brdf_lut(64))
    kw = dict(albedo=alb, roughness=rough, metallic=metal)
    # shade's masking makes the lighting's table; the module's goes to the environment's lighting
    made = shade(n, m, v, equi, masking="smith-schlick", **kw)
    assert torch.allclose(made, shade(n, m, v, equi, lighting=image_lighting(equi, masking="smith-schlick"), **kw),
                          atol=1e-6)
    assert torch.allclose(DeferredShading(env, masking="smith-schlick")(n, m, v, **kw),
                          shade(n, m, v, equi, lighting=schlick, **kw), atol=1e-6)
    assert float((made - shade(n, m, v, equi, **kw)).abs().max()) > 1e-3  # Smith-Schlick is darker
    # multiscatter: the module's own setting, else the environment's (read at each forward)
    on = shade(n, m, v, equi, lighting=smith, multiscatter=True, **kw)
    off = shade(n, m, v, equi, lighting=smith, **kw)
    module = DeferredShading(env)
    assert torch.allclose(module(n, m, v, **kw), off, atol=1e-6)
    env.multiscatter = True
    assert torch.allclose(module(n, m, v, **kw), on, atol=1e-6)
    assert torch.allclose(DeferredShading(env, multiscatter=False)(n, m, v, **kw), off, atol=1e-6)
    assert env.to("cpu").multiscatter is True
    assert float((on - off).abs().max()) > 1e-4
    # ShadePbr
    args = (n, m, v, alb, rough, metal, smith.irradiance, list(smith.specular.levels), smith.lut)
    assert torch.allclose(ShadePbr(multiscatter=True)(*args), shade(n, m, v, equi, lighting=smith,
                                                                     multiscatter=True, **kw), atol=1e-6)


def test_multiscatter_finite_for_a_degenerate_table() -> None:
    """A table of zeros (A = B = 0: nothing reflected once) at F0 = 1 is 0 / 0 in F_ms: finite values (0: the floor
    of the denominator takes the numerator's 0) and finite gradients."""
    white = torch.ones(1, 3, 8, 16, dtype=F64)
    lit = image_lighting(white, roughness=(0.0, 1.0), lut_size=4)
    zero = torch.zeros(2, 4, 4, dtype=F64, requires_grad=True)
    n, m, v = random_gbuffer(1, 3, 4, 38, F64)
    out = ShadePbr((0.0, 1.0), background=False, multiscatter=True)(
        n, torch.ones_like(m), v, torch.ones(1, 3, 3, 4, dtype=F64), torch.full((1, 1, 3, 4), 0.5, dtype=F64),
        torch.ones(1, 1, 3, 4, dtype=F64), lit.irradiance, list(lit.specular.levels), zero)
    assert torch.isfinite(out).all() and bool((out == 0).all())
    out.sum().backward()
    assert torch.isfinite(zero.grad).all()


def test_multiscatter_and_masking_validation() -> None:
    equi = random_equirect(8)
    n, m, v = random_gbuffer(1, 3, 4, 31)
    lit = image_lighting(equi, lut_size=8)
    with pytest.raises(ValueError, match="masking must be one of"):
        shade(n, m, v, equi, roughness=0.5, masking="ggx")
    with pytest.raises(ValueError, match="masking must be one of"):
        image_lighting(equi, masking="schlick")
    with pytest.raises(ValueError, match="masking must be one of"):
        DeferredShading(equi, masking="beckmann")
    with pytest.raises(ValueError, match="a given lighting has its own"):
        shade(n, m, v, equi, roughness=0.5, lighting=lit, masking="smith")
    with pytest.raises(ValueError, match="material buffers"):
        shade(n, m, v, equi, multiscatter=True)
    with pytest.raises(ValueError, match="material buffers"):
        shade(n, m, v, equi, masking="smith")
    with pytest.raises(TypeError, match="multiscatter"):
        ShadingEnvironment(equirect=equi, multiscatter="yes")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="multiscatter"):
        DeferredShading(equi, multiscatter=1)  # type: ignore[arg-type]


def test_terms_against_their_layers() -> None:
    """The composition: diffuse from the SH irradiance at the normal flipped to the eye, specular from the
    prefiltered levels along R, the table at (|N . V|, roughness)."""
    equi = random_equirect(16, 5, F64)
    n, m, v = random_gbuffer(1, 4, 5, 6, F64)
    alb, rough, metal = random_materials(1, 4, 5, 7, F64)
    lit = image_lighting(equi)
    got = shade(n, m, v, equi, albedo=alb, roughness=rough, metallic=metal, lighting=lit, background=False)
    nn_ = n.permute(0, 2, 3, 1)
    cos = (v * nn_).sum(-1, keepdim=True)
    nf = torch.where(cos > 0, -nn_, nn_)
    irr = diffuse_irradiance(equi, nf)
    spec = specular_sample(lit.specular, reflect(v, nn_), rough[:, 0])
    a, b = brdf_lut_sample(lit.lut, cos[..., 0].abs(), rough[:, 0])
    f0 = 0.04 + (alb - 0.04) * metal
    want = (alb * (1 - metal) * irr + spec * (f0 * a.unsqueeze(1) + b.unsqueeze(1))) * m
    assert torch.allclose(got, want, atol=1e-10)


def test_lut_lookup_equals_brdf_lut_sample() -> None:
    lut = brdf_lut(16, dtype=F64)
    gen = torch.Generator().manual_seed(8)
    nv = torch.cat([torch.rand(1, 5, 7, generator=gen, dtype=F64), torch.tensor([0.0, 1.0, 1e-9, 0.5, 1 / 32, 0.999,
                                                                                  0.03]).view(1, 1, 7).to(F64)], 1)
    r = torch.cat([torch.rand(1, 5, 7, generator=gen, dtype=F64), torch.tensor([1.0, 0.0, 0.5, 1e-9, 1 / 32, 0.97,
                                                                                 0.0]).view(1, 1, 7).to(F64)], 1)
    a, b = _lut_lookup(lut, nv, r)
    a0, b0 = brdf_lut_sample(lut, nv, r)
    assert torch.allclose(a[:, 0], a0, atol=1e-12) and torch.allclose(b[:, 0], b0, atol=1e-12)


def test_back_facing_and_zero_normals() -> None:
    equi = random_equirect(16, 9)
    n, m, v = random_gbuffer(1, 4, 4, 10)
    mats = random_materials(1, 4, 4, 11)
    lit = image_lighting(equi)
    front = shade(n, m, v, equi, *(), albedo=mats[0], roughness=mats[1], metallic=mats[2], lighting=lit)
    back = shade(-n, m, v, equi, albedo=mats[0], roughness=mats[1], metallic=mats[2], lighting=lit)
    assert torch.allclose(front, back, atol=1e-6)
    zero = torch.zeros_like(n)
    zero[0, :, 0, 0] = float("nan")
    out = shade(zero, torch.ones_like(m), v, equi, albedo=mats[0], roughness=mats[1], metallic=mats[2],
                lighting=lit)
    assert torch.allclose(out, radial_sample(equi, v), atol=1e-6)  # see-through: the environment behind


def test_deferred_shading_module_and_environment() -> None:
    equi = random_equirect(16, 12)
    env = ShadingEnvironment(equirect=equi)
    module = DeferredShading(env)
    n, m, v = random_gbuffer(2, 5, 5, 13)
    alb, rough, metal = random_materials(2, 5, 5, 14)
    got = module(n, m, v, albedo=alb, roughness=rough, metallic=metal)
    lit = env.lighting()
    assert env.lighting() is lit  # made once, kept
    assert torch.allclose(got, shade(n, m, v, equi, albedo=alb, roughness=rough, metallic=metal, lighting=lit),
                          atol=1e-6)
    # A batch of 1 material broadcasts over the views.
    one = module(n, m, v, albedo=alb[:1], roughness=rough[:1], metallic=metal[:1])
    both = module(n, m, v, albedo=alb[:1].expand(2, -1, -1, -1), roughness=rough[:1].expand(2, -1, -1, -1),
                  metallic=metal[:1].expand(2, -1, -1, -1))
    assert torch.allclose(one, both, atol=1e-6)
    assert torch.isfinite(got).all()


# --------------------------------------------------------------------------------------------- gradients


def test_gradcheck_materials_and_map() -> None:
    n, m, v = random_gbuffer(1, 2, 3, 15, F64)
    alb, rough, metal = random_materials(1, 2, 3, 16, F64)
    rough = rough * 0.9 + 0.05
    equi = random_equirect(2, 17, F64)
    lit = image_lighting(equi, lut_size=16)

    def f_mat(a, r, mt):
        return shade(n, m, v, equi, albedo=a, roughness=r, metallic=mt, lighting=lit)

    assert torch.autograd.gradcheck(f_mat, tuple(t.clone().requires_grad_() for t in (alb, rough, metal)))

    def f_map(e):  # the lighting made from the map inside: SH, prefilter, background
        return shade(n, m, v, e, albedo=alb, roughness=rough, metallic=metal)

    assert torch.autograd.gradcheck(f_map, (equi.clone().requires_grad_(),))


def test_gradcheck_multiscatter_materials_and_map() -> None:
    n, m, v = random_gbuffer(1, 2, 3, 32, F64)
    alb, rough, metal = random_materials(1, 2, 3, 33, F64)
    rough = rough * 0.9 + 0.05
    equi = random_equirect(2, 34, F64)
    lit = image_lighting(equi, lut_size=16)

    def f_mat(a, r, mt):
        return shade(n, m, v, equi, albedo=a, roughness=r, metallic=mt, lighting=lit, multiscatter=True)

    assert torch.autograd.gradcheck(f_mat, tuple(t.clone().requires_grad_() for t in (alb, rough, metal)))

    def f_map(e):  # the lighting made from the map inside: SH (both lobes read it), prefilter, background
        return shade(n, m, v, e, albedo=alb, roughness=rough, metallic=metal, multiscatter=True)

    assert torch.autograd.gradcheck(f_map, (equi.clone().requires_grad_(),))

    def f_inputs(irr, lut):  # the map-derived inputs of ShadePbr: SH coefficients and the table
        return ShadePbr(multiscatter=True)(n, m, v, alb, rough, metal, irr, list(lit.specular.levels), lut)

    assert torch.autograd.gradcheck(f_inputs, (lit.irradiance.clone().requires_grad_(),
                                               lit.lut.clone().requires_grad_()))


# --------------------------------------------------------------------------------------------- bad input


def test_material_validation() -> None:
    equi = random_equirect(8)
    n, m, v = random_gbuffer(2, 3, 4, 18)
    lit = image_lighting(equi, lut_size=8)
    ok = torch.rand(2, 1, 3, 4)
    for name, bad, match in (
        ("albedo", torch.rand(2, 2, 3, 4), "albedo must be"),
        ("albedo", torch.rand(2, 3, 4, 3), "albedo must be"),
        ("roughness", torch.rand(2, 3, 3, 4), "roughness must be"),
        ("metallic", torch.rand(3, 1, 3, 4), "metallic must be"),
        ("roughness", torch.full((2, 1, 3, 4), 1.5), r"\[0, 1\]"),
        ("metallic", torch.full((2, 1, 3, 4), -0.1), r"\[0, 1\]"),
        ("albedo", torch.full((2, 3, 3, 4), float("nan")), "NaN"),
        ("roughness", torch.full((2, 1, 3, 4), float("nan")), "NaN"),
        ("metallic", 2.0, r"\[0(\.0)?, 1(\.0)?\]"),
        ("roughness", float("nan"), "finite"),
    ):
        kw = {"albedo": torch.rand(2, 3, 3, 4), "roughness": ok, "metallic": ok, name: bad}
        with pytest.raises(ValueError, match=match):
            shade(n, m, v, equi, lighting=lit, **kw)
    with pytest.raises(ValueError, match="material buffers"):
        shade(n, m, v, equi, lighting=lit)
    with pytest.raises(ValueError, match="lod='none'"):
        shade(n, m, v, equi, lod="pixel", roughness=ok, lighting=lit)
    with pytest.raises(TypeError):
        ImageLighting(lit.irradiance, "levels", lit.lut)  # type: ignore[arg-type]


def test_no_nan_from_extreme_g_buffers() -> None:
    equi = random_equirect(8)
    n = torch.tensor([[0.0, 0.0, 0.0], [float("inf"), 0, 0], [1e-30, 0, 0], [0, 1, 0]]).T.reshape(1, 3, 2, 2)
    v = torch.tensor([[0.0, 1, 0], [0, 0, 0], [float("nan"), 0, 1], [0, -1, 0]]).reshape(1, 2, 2, 3)
    out = shade(n, torch.ones(1, 1, 2, 2), v, equi, albedo=0.5, roughness=0.5, metallic=0.5)
    assert torch.isfinite(out).all()


# --------------------------------------------------------------------------------------------- ONNX


def test_onnx_pbr(tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    equi = random_equirect(8, 19)
    levels = (0.0, 0.5, 1.0)
    lit = image_lighting(equi, roughness=levels, lut_size=16)
    # Normals at the poles and on the seam (both zeros), looked at along -N, plus random ones.
    edges = torch.tensor([(0, 1, 0), (0, -1, 0), (-1, 0, 0.0), (-1, 0, -0.0), (1, 0, 0), (0, 0, 1)])
    n, m, v = random_gbuffer(1, 4, 6, 20)
    n = n.clone()
    n[0, :, 0, :] = edges.T
    v = v.clone()
    v[0, 0] = -edges + torch.tensor([0.0, 0.0, 1e-3])  # R close to N: the poles and the seam
    m[:] = 1
    alb, rough, metal = random_materials(1, 4, 6, 21)
    module = ShadePbr(levels)
    args = (n, m, v, alb, rough, metal, lit.irradiance, list(lit.specular.levels), lit.lut)
    path = export_onnx(module, args, tmp_path / "pbr.onnx")
    flat = [t for x in args for t in (x if isinstance(x, list) else [x])]
    got = run_onnx(path, *flat)[0]
    with torch.no_grad():
        want = module(*args).numpy()
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    # Other materials through the same graph.
    alb2, rough2, metal2 = random_materials(1, 4, 6, 22)
    args2 = (n, m, v, alb2, rough2, metal2, lit.irradiance, list(lit.specular.levels), lit.lut)
    flat2 = [t for x in args2 for t in (x if isinstance(x, list) else [x])]
    with torch.no_grad():
        np.testing.assert_allclose(run_onnx(path, *flat2)[0], module(*args2).numpy(), rtol=0, atol=1e-4)
    assert math.isfinite(float(np.abs(got).max()))


def test_onnx_pbr_multiscatter_and_standard_table(tmp_path) -> None:
    """ShadePbr with the standard (height-correlated Smith) table and the multiple-scattering lobe: onnxruntime
    agrees with eager PyTorch, and the graph reads the table it is given (the Smith-Schlick one through the same
    graph gives that table's image)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    equi = random_equirect(8, 35)
    levels = (0.0, 0.5, 1.0)
    lit = image_lighting(equi, roughness=levels, lut_size=16)
    n, m, v = random_gbuffer(1, 4, 6, 36)
    alb, rough, metal = random_materials(1, 4, 6, 37)
    module = ShadePbr(levels, multiscatter=True)
    args = (n, m, v, alb, rough, metal, lit.irradiance, list(lit.specular.levels), lit.lut)
    path = export_onnx(module, args, tmp_path / "pbr_ms.onnx")

    def flat(a):
        return [t for x in a for t in (x if isinstance(x, list) else [x])]

    got = run_onnx(path, *flat(args))[0]
    with torch.no_grad():
        want = module(*args).numpy()
        off = ShadePbr(levels)(*args).numpy()
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    assert float(np.abs(want - off).max()) > 1e-3  # the lobe is in the graph
    schlick = (*args[:-1], brdf_lut(16, masking="smith-schlick"))
    with torch.no_grad():
        np.testing.assert_allclose(run_onnx(path, *flat(schlick))[0], module(*schlick).numpy(), rtol=0, atol=1e-4)
