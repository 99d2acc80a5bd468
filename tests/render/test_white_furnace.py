"""White furnace: F0 = 1 (metallic 1, albedo 1) under a constant white map.

A constant map has ``E = 1`` and ``P_r = 1`` exactly, so the PBR image is the directional albedo of the BRDF.
With ``multiscatter=True`` that is 1 (Fdez-Aguera's compensation returns what single scattering loses) at every
roughness and view angle; without it the image is ``E_ss = A + B`` and the loss ``1 - E_ss`` is the known
single-scattering loss of GGX, which the float64 quadrature ``brdf_integral`` gives independently of the table.
"""

from __future__ import annotations

import math

import torch

from torchenv.light import brdf_integral
from torchenv.render.raster import orbit_cameras
from torchenv.render.shading import DeferredShading, ShadingEnvironment, image_lighting, shade
from torchenv.testing.reference import sphere_gbuffer

F64 = torch.float64
ROUGH = torch.linspace(0, 1, 41, dtype=F64)  # 40 steps: between the 64-texel table's rows as well as on them
NV = torch.cat([torch.linspace(0.02, 1, 50, dtype=F64), torch.tensor([0.5], dtype=F64)])


def _direct_gbuffer(nv: torch.Tensor, rough: torch.Tensor):
    """``(1, 3, R, V)`` normals +Z, views at the given n.v (the view ray from the eye is ``-(sin, 0, cos)``), and the
    roughness buffer ``(1, 1, R, V)``."""
    r_n, v_n = rough.numel(), nv.numel()
    normal = torch.zeros(1, 3, r_n, v_n, dtype=F64)
    normal[:, 2] = 1
    s = torch.sqrt(1 - nv * nv)
    rays = torch.stack([-s, torch.zeros_like(nv), -nv], -1).view(1, 1, v_n, 3).expand(1, r_n, v_n, 3)
    return normal, torch.ones(1, 1, r_n, v_n, dtype=F64), rays, rough.view(1, 1, r_n, 1).expand(1, 1, r_n, v_n)


def _furnace(multiscatter: bool) -> torch.Tensor:
    white = torch.ones(1, 3, 16, 32, dtype=F64)
    normal, mask, rays, rough = _direct_gbuffer(NV, ROUGH)
    out = shade(normal, mask, rays, white, albedo=1.0, roughness=rough.contiguous(), metallic=1.0,
                lighting=image_lighting(white, lut_size=64), multiscatter=multiscatter, background=False)
    assert out.shape == (1, 3, ROUGH.numel(), NV.numel()) and torch.isfinite(out).all()
    return out[0]


def test_multiscatter_reflects_all_the_light() -> None:
    out = _furnace(True)
    err = float((out - 1).abs().max())
    print(f"white furnace, multiscatter on: max |L - 1| = {err:.2e} over r in [0, 1] (41), n.v in [0.02, 1] (51)")
    assert err <= 1e-2  # the bar: within 1%
    assert err <= 1e-12  # and in fact exact: single + multiple = E_ss + (1 - E_ss) when F0 = 1 (measured 8.9e-16)


def test_single_scattering_loses_the_known_energy() -> None:
    out = _furnace(False)
    loss = 1 - out
    r, nv = torch.meshgrid(ROUGH, NV, indexing="ij")
    a, b = brdf_integral(nv, r)
    want = 1 - (a + b)
    # The 64^2 table's bilinear interpolation error of A + B (measured on a 201 x 197 grid of r in [0, 1] and n.v
    # in [0.02, 1]: 1.03e-2 at n.v = 0.02, r = 0.125, where G2 changes fast; 9.4e-3 at r = n.v = 1, beyond the
    # last texel centres (127.5 / 128), which the clamp-to-edge lookup holds; 1.03e-2 on this grid too).
    err = float((loss - want).abs().max())
    assert err <= 1.1e-2, err
    i_half, i_one = 20, 40  # r = 0.5, 1
    print(f"single-scattering loss at n.v = 1: r = 0.5: {float(loss[0, i_half, -2]):.4f}, "
          f"r = 1: {float(loss[0, i_one, -2]):.4f} (quadrature {float(want[i_half, -2]):.4f}, "
          f"{float(want[i_one, -2]):.4f}); at n.v = 0.5: r = 0.5: {float(loss[0, i_half, -1]):.4f}, "
          f"r = 1: {float(loss[0, i_one, -1]):.4f}")
    # The known figures of height-correlated Smith GGX: 8.4% at r = 0.5 and 69.3% at r = 1, head-on.
    assert abs(float(want[i_half, -2]) - 0.0842) < 5e-4 and abs(float(want[i_one, -2]) - 0.6931) < 5e-4
    assert abs(float(loss[0, i_half, -2] - want[i_half, -2])) <= 1e-3  # inside the table: bilinear error only
    assert bool((loss >= -1e-12).all())  # single scattering never gains energy
    # The loss grows with roughness seen head-on (more of the lobe is masked or leaves the hemisphere).
    assert bool((loss[0, 4:, -2].diff() > 0).all())


def test_sphere_furnace_module_and_environment() -> None:
    """On a sphere's exact G-buffer (every view angle, to the silhouette), through DeferredShading and the
    environment's setting, with roughness varying over the image; float32."""
    cam = orbit_cameras(1, elevation_deg=0.0)
    normal, mask, rays, _ = sphere_gbuffer(cam, 48)
    h = normal.shape[-1]
    rough = torch.linspace(0, 1, h).view(1, 1, 1, h).expand(1, 1, h, h).contiguous()
    white = torch.ones(1, 3, 16, 32)
    env = ShadingEnvironment(equirect=white, multiscatter=True)
    on = DeferredShading(env, background=False)(normal, mask, rays, albedo=1.0, roughness=rough, metallic=1.0)
    inside = mask[0, 0] > 0
    nv = (-(normal.permute(0, 2, 3, 1) * rays).sum(-1))[0][inside]
    assert float(nv.min()) < 0.15  # down to the silhouette (n.v = 0.11 at 48 px; the direct G-buffers go to 0.02)
    assert float((on[0, :, inside] - 1).abs().max()) <= 1e-2
    off = DeferredShading(env, background=False, multiscatter=False)(normal, mask, rays, albedo=1.0,
                                                                     roughness=rough, metallic=1.0)
    assert float((off[0, :, inside] - 1).abs().max()) > 0.3  # the module's own setting wins: the loss is back
    assert math.isclose(float(off[0, :, inside].max()), 1.0, abs_tol=2e-3)  # the mirror's pixels keep it all
