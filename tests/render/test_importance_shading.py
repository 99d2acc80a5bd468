"""PBR shading with ``specular="importance"`` (filtered importance sampling) wired into ``shade``,
``DeferredShading`` and the exportable ``ShadeImportance``.

* a constant environment ``L = c``: ``E = c`` and every lookup is ``c``, so the image is
  ``c (albedo (1 - metallic) + F0 S + T)`` with ``(S, T)`` the estimator's sums (whose error against the exact
  directional albedo tests/light/test_importance.py bounds);
* back-facing normals shade as front-facing ones, zero normals show the environment behind;
* the module is the function; float64 gradcheck with respect to the materials and the map; ONNX parity; bad
  input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchenv.core.mip import pole_aware_pyramid
from torchenv.core.sampling import radial_sample
from torchenv.light.importance import importance_specular
from torchenv.light.irradiance import irradiance_sh
from torchenv.render.shading import DeferredShading, ShadeImportance, ShadingEnvironment, shade
from torchenv.testing.fixtures import random_equirect, random_gbuffer, random_materials

F64 = torch.float64




def test_constant_environment() -> None:
    c = 1.7
    equi = torch.full((1, 3, 16, 32), c, dtype=F64)
    pyr = pole_aware_pyramid(equi)
    n, m, v = random_gbuffer(1, 3, 4, 1, F64)
    m[:] = 1
    alb, rough, metal = random_materials(1, 3, 4, 2, F64)
    out = shade(n, m, v, pyr, albedo=alb, roughness=rough, metallic=metal, specular="importance", samples=32)
    nn_ = n.permute(0, 2, 3, 1)
    nf = torch.where(((v * nn_).sum(-1) > 0).unsqueeze(-1), -nn_, nn_)
    s, t = importance_specular(pyr, nf, -v, rough[:, 0], 32)
    f0 = torch.lerp(torch.full_like(alb, 0.04), alb, metal)
    torch.testing.assert_close(out, c * alb * (1 - metal) + f0 * s + t, rtol=1e-10, atol=1e-10)


def test_back_facing_and_zero_normals() -> None:
    equi = random_equirect(8, 3)
    pyr = pole_aware_pyramid(equi)
    n, m, v = random_gbuffer(1, 3, 4, 4)
    alb, rough, metal = random_materials(1, 3, 4, 5)
    kw = dict(albedo=alb, roughness=rough, metallic=metal, specular="importance", samples=8)
    torch.testing.assert_close(shade(n, m, v, pyr, **kw), shade(-n, m, v, pyr, **kw), rtol=1e-5, atol=1e-6)
    n0 = n.clone()
    n0[:, :, 1, 2] = 0
    n0[:, 0, 2, 3] = float("nan")
    out = shade(n0, torch.ones_like(m), v, pyr, **kw)
    assert torch.isfinite(out).all()
    behind = radial_sample(equi, v)
    torch.testing.assert_close(out[..., 1, 2], behind[..., 1, 2])
    torch.testing.assert_close(out[..., 2, 3], behind[..., 2, 3])


def test_modules_equal_the_function() -> None:
    equi = random_equirect(8, 6)
    env = ShadingEnvironment(equirect=equi)
    n, m, v = random_gbuffer(2, 4, 5, 7)
    alb, rough, metal = random_materials(2, 4, 5, 8)
    module = DeferredShading(env, specular="importance", samples=12)
    got = module(n, m, v, albedo=alb, roughness=rough, metallic=metal)
    lit = env.lighting()
    want = shade(n, m, v, env.prepared("radial"), albedo=alb, roughness=rough, metallic=metal, lighting=lit,
                 specular="importance", samples=12)
    assert torch.equal(got, want)
    assert "importance" in repr(module) and "samples=12" in repr(module)
    # The export module, fed the same lighting, and shade with the pyramid as a list.
    pyr = env.pyramid("radial")
    exp = ShadeImportance(12)(n, m, v, alb, rough, metal, lit.irradiance, list(pyr))
    torch.testing.assert_close(exp, want, rtol=1e-5, atol=1e-6)
    # Without the mirror's buffers the module still shades the mirror.
    torch.testing.assert_close(module(n, m, v), shade(n, m, v, env.prepared("radial")))


def test_gradcheck_materials_and_map() -> None:
    n, m, v = random_gbuffer(1, 2, 3, 9, F64)
    alb, rough, metal = random_materials(1, 2, 3, 10, F64)
    alb = alb[:, :1]
    rough = rough * 0.8 + 0.15
    equi = random_equirect(4, 11, F64)[:, :1]  # one channel, 4 x 8: the numerical Jacobian stays small
    pyr = [t.detach() for t in pole_aware_pyramid(equi)]

    def f_mat(a, r, mt):
        return shade(n, m, v, pyr, albedo=a, roughness=r, metallic=mt, specular="importance", samples=4)

    assert torch.autograd.gradcheck(f_mat, tuple(t.clone().requires_grad_() for t in (alb, rough, metal)))

    def f_map(e):  # the pyramid and the SH irradiance made from the map inside
        return shade(n, m, v, pole_aware_pyramid(e), albedo=alb, roughness=rough, metallic=metal,
                     specular="importance", samples=4)

    assert torch.autograd.gradcheck(f_map, (equi.clone().requires_grad_(),))


def test_bad_input() -> None:
    equi = random_equirect(8)
    pyr = pole_aware_pyramid(equi)
    n, m, v = random_gbuffer(1, 2, 3, 12)
    with pytest.raises(ValueError, match="specular"):
        shade(n, m, v, pyr, albedo=0.5, specular="path-traced")
    with pytest.raises(ValueError, match="specular"):
        shade(n, m, v, pyr, specular="importance")  # no material buffers
    with pytest.raises(ValueError, match="specular"):
        DeferredShading(equi, specular="split sum")
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="samples"):
            shade(n, m, v, pyr, albedo=0.5, specular="importance", samples=bad)
        with pytest.raises(ValueError, match="samples"):
            DeferredShading(equi, specular="importance", samples=bad)
        with pytest.raises(ValueError, match="samples"):
            ShadeImportance(bad)
    with pytest.raises(ValueError, match="irradiance"):
        ShadeImportance(4)(n, m, v, torch.rand(1, 3, 2, 3), torch.rand(1, 1, 2, 3), torch.rand(1, 1, 2, 3),
                           torch.rand(1, 2, 9), list(pyr))


def test_onnx_importance(tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    equi = random_equirect(8, 19)
    pyr = pole_aware_pyramid(equi)
    irr = irradiance_sh(equi)
    edges = torch.tensor([(0, 1, 0), (0, -1, 0), (-1, 0, 0.0), (-1, 0, -0.0), (1, 0, 0), (0, 0, 1)])
    n, m, v = random_gbuffer(1, 4, 6, 20)
    n = n.clone()
    n[0, :, 0, :] = edges.T
    v = v.clone()
    v[0, 0] = -edges + torch.tensor([0.0, 0.0, 1e-3])  # R close to N: the poles and the seam
    alb, rough, metal = random_materials(1, 4, 6, 21)
    module = ShadeImportance(8)
    args = (n, m, v, alb, rough, metal, irr, list(pyr))
    path = export_onnx(module, args, tmp_path / "importance.onnx")
    flat = [t for x in args for t in (x if isinstance(x, list) else [x])]
    got = run_onnx(path, *flat)[0]
    with torch.no_grad():
        want = module(*args).numpy()
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    alb2, rough2, metal2 = random_materials(1, 4, 6, 22)
    args2 = (n, m, v, alb2, rough2, metal2, irr, list(pyr))
    flat2 = [t for x in args2 for t in (x if isinstance(x, list) else [x])]
    with torch.no_grad():
        np.testing.assert_allclose(run_onnx(path, *flat2)[0], module(*args2).numpy(), rtol=0, atol=1e-4)
    assert math.isfinite(float(np.abs(got).max()))
