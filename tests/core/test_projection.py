"""The projection abstraction (``torchenv.core.projection``): every format against exact references.

Solid angles against the sphere (4 pi) and a float64 Gauss-Legendre quadrature of the mapping's own Jacobian
(autograd); mappings against their inverses; lookups against a linear function (reproduced exactly by
bilinear filtering) and against an independent integer statement of the fold rule; round trips against the
closed-form ``smooth_env``; the edges where methods fail (folds, corners, rims, the seam) for continuity,
finiteness and reads outside the valid region.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle
from torchenv.core.projection import (
    PROJECTIONS,
    ProjectionConvert,
    ProjectionSample,
    convert,
    get_projection,
    projection_sample,
    wrap_equal_area_square,
)
from torchenv.testing.reference import psnr, smooth_env

FORMATS = [n for n in PROJECTIONS if n != "equirect"]
DISCS = ["angular", "mirrorball", "dual-paraboloid"]
FOLDS = ["octahedral", "equal-area"]
F64 = torch.float64


def _unit(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=-1)


def _equi(h: int) -> torch.Tensor:
    return smooth_env(equirect_dirs(h, dtype=F64)).permute(2, 0, 1).unsqueeze(0)


def _same_count(name: str, h: int) -> int:
    """The format's size with the texel count of an ``h x 2h`` equirect map (2 h^2)."""
    return h if name == "dual-paraboloid" else round(h * math.sqrt(2))


def _great_circle(axis_a, axis_b, n: int = 20000) -> torch.Tensor:
    a = torch.tensor(axis_a, dtype=F64)
    b = torch.tensor(axis_b, dtype=F64)
    a, b = a / a.norm(), b - (b @ a) / (a @ a) * a
    b = b / b.norm()
    t = torch.linspace(0, 2 * math.pi, n, dtype=F64).unsqueeze(-1)
    return torch.cos(t) * a + torch.sin(t) * b


# --------------------------------------------------------------------------------------- solid angles


@pytest.mark.parametrize("name", list(PROJECTIONS))
@pytest.mark.parametrize("size", [7, 16, 33])
def test_solid_angles_sum_to_the_sphere(name, size):
    om = get_projection(name).texel_solid_angle(size)
    assert om.dtype == F64 and om.shape == get_projection(name).shape(size)
    assert (om >= 0).all()
    assert abs(float(om.sum()) - 4 * math.pi) < 1e-12


def _jacobian_solid_angle(proj, size: int, rows, cols, nodes: int = 8) -> torch.Tensor:
    """Gauss-Legendre quadrature of ``|d_u dir x d_v dir|`` over texels: the reference for smooth texels."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    x, w = torch.tensor((x + 1) / 2, dtype=F64), torch.tensor(w / 2, dtype=F64)
    h, wd = proj.shape(size)
    out = []
    for i, j in zip(rows, cols, strict=True):
        uu = ((j + x) / wd).view(-1, 1).expand(nodes, nodes)
        vv = ((i + x) / h).view(1, -1).expand(nodes, nodes)
        uv = torch.stack([uu, vv], -1).reshape(-1, 2)
        jac = torch.func.vmap(torch.func.jacfwd(proj.uv_to_dir))(uv)  # (n, 3, 2)
        area = torch.linalg.cross(jac[..., 0], jac[..., 1]).norm(dim=-1)
        out.append(float((area * (w.view(-1, 1) * w.view(1, -1)).reshape(-1)).sum()) / (h * wd))
    return torch.tensor(out, dtype=F64)


@pytest.mark.parametrize("name", DISCS)
def test_disc_solid_angles_match_the_jacobian(name):
    proj, s = get_projection(name), 16
    om = proj.texel_solid_angle(s)
    # Texels wholly inside a disc (their corners' radius <= 1): the Jacobian is analytic over them.
    e = -1 + 2 * torch.arange(s + 1, dtype=F64) / s
    far = torch.maximum(e[:-1].abs(), e[1:].abs())
    inside = (far.view(-1, 1) ** 2 + far.view(1, -1) ** 2) <= 1
    inside = torch.cat([inside] * proj.tiles, 1)
    rows, cols = inside.nonzero().unbind(1)
    pick = torch.arange(0, len(rows), 13)
    ref = _jacobian_solid_angle(proj, s, rows[pick].tolist(), cols[pick].tolist())
    torch.testing.assert_close(om[rows[pick], cols[pick]], ref, rtol=1e-12, atol=0)


def test_equal_area_is_equal_area():
    proj = get_projection("equal-area")
    om = proj.texel_solid_angle(12)
    assert (om == om[0, 0]).all() and abs(float(om[0, 0]) - 4 * math.pi / 144) < 1e-16
    # The mapping itself: |d_u w x d_v w| = 4 pi everywhere (away from the fold lines, where it has kinks).
    g = torch.Generator().manual_seed(1)
    uv = torch.rand(400, 2, generator=g, dtype=F64) * 0.98 + 0.01
    jac = torch.func.vmap(torch.func.jacfwd(proj.uv_to_dir))(uv)
    area = torch.linalg.cross(jac[..., 0], jac[..., 1]).norm(dim=-1)
    torch.testing.assert_close(area, torch.full_like(area, 4 * math.pi), rtol=1e-12, atol=0)


def test_octahedral_solid_angles_match_fine_grids():
    # A texel of size S is exactly four texels of size 2S: the closed form must agree with itself refined.
    proj = get_projection("octahedral")
    for s in (8, 10):
        fine = proj.texel_solid_angle(4 * s).reshape(s, 4, s, 4).sum((1, 3))
        torch.testing.assert_close(proj.texel_solid_angle(s), fine, rtol=1e-12, atol=0)


# --------------------------------------------------------------------------------------- mappings


@pytest.mark.parametrize("name", list(PROJECTIONS))
def test_dir_uv_dir_is_the_identity(name):
    proj = get_projection(name)
    d = _unit(5000)
    uv = proj.dir_to_uv(d)
    assert ((uv >= 0) & (uv <= 1)).all()
    torch.testing.assert_close(proj.uv_to_dir(uv), d, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", FORMATS)
def test_uv_dir_uv_is_the_identity_inside_the_region(name):
    proj = get_projection(name)
    s = 40
    uv = proj.texel_uv(s)
    valid = proj.valid_mask(s)
    if proj.disc:  # texel centres inside the disc (the rim's centres beyond it map to the rim)
        local = torch.stack([(uv[..., 0] * proj.tiles) % 1, uv[..., 1]], -1)
        valid &= ((2 * local - 1) ** 2).sum(-1) < 1
    back = proj.dir_to_uv(proj.uv_to_dir(uv))
    torch.testing.assert_close(back[valid], uv[valid], rtol=0, atol=1e-12)


def test_frames_of_the_formats():
    """The documented frames (docs/conventions.md): which direction each format's landmarks hold."""
    x, y, z = torch.eye(3, dtype=F64)

    def at(name, u, v):
        return get_projection(name).uv_to_dir(torch.tensor([u, v], dtype=F64))

    close = torch.testing.assert_close
    close(at("angular", 0.5, 0.5), -x)  # forward, as the equirect image's centre
    close(at("angular", 1.0, 0.5), x)  # the rim: behind
    close(at("angular", 0.75, 0.5), -z)  # half way right: 90 degrees to the right (-Z)
    close(at("angular", 0.5, 0.25), y)  # half way up: +Y
    close(at("mirrorball", 0.5, 0.5), x)  # the camera looks along -X: the centre reflects +X
    close(at("mirrorball", 0.5 + 0.5 * math.sqrt(0.5), 0.5), -z)  # right of centre: the camera's right
    close(at("mirrorball", 0.5, 0.5 - 0.5 * math.sqrt(0.5)), y)
    close(at("octahedral", 0.5, 0.5), y)
    close(at("octahedral", 0.0, 0.0), -y)
    close(at("octahedral", 1.0, 0.5), x)
    close(at("octahedral", 0.5, 1.0), -z)  # pbrt's +y is our -Z
    close(at("equal-area", 0.5, 0.5), y)
    close(at("equal-area", 1.0, 1.0), -y)
    close(at("equal-area", 1.0, 0.5), x)
    close(at("equal-area", 0.5, 1.0), -z)
    close(at("dual-paraboloid", 0.25, 0.5), -x)  # the left half's centre: forward
    close(at("dual-paraboloid", 0.75, 0.5), x)  # the right half's centre: behind
    close(at("dual-paraboloid", 0.0, 0.5), z)  # the left half's left rim: the seam, at +Z
    close(at("dual-paraboloid", 0.5, 0.5), z)  # the right half's left rim: the same axes, the same point
    close(at("dual-paraboloid", 1.0, 0.5), -z)


def test_equal_area_follows_pbrt_reference_values():
    """pbrt-v4's EqualAreaSquareToSphere in its own frame, spelled out independently for fixed points."""
    def pbrt(u, v):  # the published formulas, scalar float64
        u, v = 2 * u - 1, 2 * v - 1
        up, vp = abs(u), abs(v)
        sd = 1 - (up + vp)
        r = 1 - abs(sd)
        phi = (1 if r == 0 else (vp - up) / r + 1) * math.pi / 4
        zz = math.copysign(1 - r * r, sd)
        k = r * math.sqrt(2 - r * r)
        return math.copysign(math.cos(phi), u) * k, math.copysign(math.sin(phi), v) * k, zz

    proj = get_projection("equal-area")
    for u, v in ((0.1, 0.2), (0.7, 0.35), (0.9, 0.95), (0.3, 0.8), (0.5, 0.1)):
        wx, wy, wz = pbrt(u, v)
        want = torch.tensor([wx, wz, -wy], dtype=F64)  # (x, y, z)_pbrt = (X, -Z, Y)
        torch.testing.assert_close(proj.uv_to_dir(torch.tensor([u, v], dtype=F64)), want, rtol=0, atol=1e-15)


def test_wrap_equal_area_square():
    u = torch.tensor([-0.1, 1.2, 0.3, 0.4, -0.2], dtype=F64)
    v = torch.tensor([0.3, 0.6, -0.25, 1.1, -0.3], dtype=F64)
    wu, wv = wrap_equal_area_square(u, v)
    torch.testing.assert_close(wu, torch.tensor([0.1, 0.8, 0.7, 0.6, 0.8], dtype=F64))
    torch.testing.assert_close(wv, torch.tensor([0.7, 0.4, 0.25, 0.9, 0.7], dtype=F64))
    # The wrapped point is the same direction as the point beyond the edge, continued.
    for name in FOLDS:
        proj = get_projection(name)
        eps = 1e-7
        for uv_in, uv_out in (((eps, 0.3), (-eps, 0.3)), ((0.6, 1 - eps), (0.6, 1 + eps)),
                              ((eps, eps), (-eps, -eps))):
            a = proj.uv_to_dir(torch.tensor(uv_in, dtype=F64))
            b = proj.uv_to_dir(torch.tensor(uv_out, dtype=F64))
            assert float((a - b).norm()) < 1e-5


# --------------------------------------------------------------------------------------- lookups


@pytest.mark.parametrize("name", FORMATS)
def test_lookup_reproduces_linear_content_exactly(name):
    """Bilinear filtering reproduces a function linear in (u, v) exactly away from edges and rims."""
    proj, s = get_projection(name), 16
    uv = proj.texel_uv(s)
    tex = (0.3 + 2.0 * uv[..., 0] - 1.5 * uv[..., 1]).view(1, 1, *uv.shape[:2])
    d = _unit(3000, seed=3)
    got = projection_sample(tex, d.view(1, 1, -1, 3), name).view(-1)
    duv = proj.dir_to_uv(d)
    local = torch.stack([(duv[:, 0] * proj.tiles) % 1, duv[:, 1]], -1)
    far = (local > 0.5 / s + 1e-9).all(-1) & (local < 1 - 0.5 / s - 1e-9).all(-1)
    if proj.disc:  # every tap a texel inside the disc
        far &= (((2 * local - 1).norm(dim=-1)) < 1 - 2 * math.sqrt(2) / s)
        if name == "dual-paraboloid":  # off the blend band
            far &= (d[:, 0].abs() > 1.0 / s)
    assert far.sum() > 500
    want = 0.3 + 2.0 * duv[:, 0] - 1.5 * duv[:, 1]
    torch.testing.assert_close(got[far], want[far], rtol=0, atol=1e-13)


def _fold_reference(tex: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of a fold-format square with the fold rule on integer texel indices."""
    s = tex.shape[-1]

    def wrap(i, j):
        if j < 0:
            i, j = s - 1 - i, -1 - j
        elif j >= s:
            i, j = s - 1 - i, 2 * s - 1 - j
        if i < 0:
            i, j = -1 - i, s - 1 - j
        elif i >= s:
            i, j = 2 * s - 1 - i, s - 1 - j
        return i, j

    out = []
    for u, v in uv.tolist():
        x, y = u * s - 0.5, v * s - 0.5
        j0, i0 = math.floor(x), math.floor(y)
        fx, fy = x - j0, y - i0
        val = 0.0
        for di, dj, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy),
                            (1, 1, fx * fy)):
            i, j = wrap(i0 + di, j0 + dj)
            val += wgt * float(tex[0, 0, i, j])
        out.append(val)
    return torch.tensor(out, dtype=F64)


@pytest.mark.parametrize("name", FOLDS)
def test_fold_lookups_read_the_mirrored_texels(name):
    s = 8
    tex = torch.rand(1, 1, s, s, dtype=F64, generator=torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(5)
    # Directions whose taps straddle an edge or a corner: uv within half a texel of the border.
    t = torch.rand(400, generator=g, dtype=F64)
    e = torch.rand(400, generator=g, dtype=F64) * (0.5 / s)
    side = torch.arange(400) % 4
    u = torch.where(side == 0, e, torch.where(side == 1, 1 - e, t))
    v = torch.where(side == 2, e, torch.where(side == 3, 1 - e, t))
    u[:8], v[:8] = e[:8], e[8:16]  # corners
    u[8:16], v[8:16] = 1 - e[:8], e[8:16]
    uv = torch.stack([u, v], -1)
    d = get_projection(name).uv_to_dir(uv)
    uv = get_projection(name).dir_to_uv(d)  # the coordinate the lookup sees
    got = projection_sample(tex, d.view(1, 1, -1, 3), name).view(-1)
    torch.testing.assert_close(got, _fold_reference(tex, uv), rtol=0, atol=1e-13)


# Great circles through folds, corners, rims and the seam; the largest step of a lookup along them, with
# random texels in [0, 1], stays at the bilinear slope (a few texels' worth of 1 / S per step); a fold read
# from the wrong texel jumps by the random difference of two texels (about 1/3 on average, near 1 at worst).
CIRCLES = [((1, 0, 0), (0, 1, 0)), ((0, 0, 1), (0, 1, 0)), ((1, 0, 1), (0, 1, 0)), ((1, 0, 0), (0, 0, 1)),
           ((1, -1, 0.3), (0.2, 1, 1)), ((1, 0, 0.05), (0, 1, 0))]


@pytest.mark.parametrize("name", FORMATS)
def test_lookups_are_continuous_and_finite_across_every_edge(name):
    s = 16
    shape = get_projection(name).shape(s)
    tex = torch.rand(1, 1, *shape, dtype=F64, generator=torch.Generator().manual_seed(6))
    for a, b in CIRCLES:
        d = _great_circle(a, b)
        if name in ("angular", "mirrorball"):
            # The singular direction (behind / along the camera) is the whole rim circle: keep 2 degrees off.
            back = torch.tensor([1.0, 0, 0] if name == "angular" else [-1.0, 0, 0], dtype=F64)
            d = d[(d @ back) < math.cos(math.radians(2))]
        val = projection_sample(tex, d.view(1, 1, -1, 3), name).view(-1)
        assert torch.isfinite(val).all()
        gap = (d[1:] - d[:-1]).norm(dim=-1)
        step = (val[1:] - val[:-1]).abs()[gap < 1e-3]  # consecutive points (not the removed stretch)
        assert float(step.max()) < 0.05, (name, a, b, float(step.max()))


@pytest.mark.parametrize("name", DISCS)
def test_disc_lookups_never_read_outside_the_valid_region(name):
    proj, s = get_projection(name), 12
    valid = proj.valid_mask(s)
    tex = torch.rand(1, 2, *proj.shape(s), dtype=F64, generator=torch.Generator().manual_seed(7))
    poisoned = tex.clone()
    poisoned[:, :, ~valid] = float("nan")
    d = torch.cat([_unit(4000, 8)] + [_great_circle(a, b, 2000) for a, b in CIRCLES]).view(1, 1, -1, 3)
    clean = projection_sample(torch.where(valid, tex, 0.0), d, name)
    got = projection_sample(poisoned, d, name)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, clean, rtol=0, atol=0)
    t = tex.clone().requires_grad_(True)
    projection_sample(t, d, name).sum().backward()
    assert (t.grad[:, :, ~valid] == 0).all() and (t.grad[:, :, valid] != 0).any()


def test_mirror_ball_rim_holds_the_documented_cap():
    """The outermost ring (rho > 1 - 2/S) is exactly the cap within pi - 2 asin(1 - 2/S) of -X."""
    proj = get_projection("mirrorball")
    d = _unit(20000, 12)
    uv = proj.dir_to_uv(d)
    for s in (16, 256, 2048):
        rho = ((2 * uv - 1) ** 2).sum(-1).sqrt()
        angle = torch.acos((-d[:, 0]).clamp(-1, 1))
        cap = math.pi - 2 * math.asin(1 - 2 / s)
        clear = (angle - cap).abs() > 1e-9
        assert ((rho > 1 - 2 / s) == (angle < cap))[clear].all()
    assert abs(math.degrees(math.pi - 2 * math.asin(1 - 2 / 256)) - 14.33) < 0.01


def test_dual_paraboloid_seam_is_continuous():
    s = 16
    tex = torch.rand(1, 3, s, 2 * s, dtype=F64, generator=torch.Generator().manual_seed(9))
    g = torch.Generator().manual_seed(10)
    phi = torch.rand(200, generator=g, dtype=F64) * 2 * math.pi
    for eps in (1e-9, 1e-6):
        plus = torch.stack([torch.full_like(phi, -eps), torch.cos(phi), torch.sin(phi)], -1)  # front: c > 0
        minus = torch.stack([torch.full_like(phi, eps), torch.cos(phi), torch.sin(phi)], -1)
        a = projection_sample(tex, plus.view(1, 1, -1, 3), "dual-paraboloid")
        b = projection_sample(tex, minus.view(1, 1, -1, 3), "dual-paraboloid")
        assert float((a - b).abs().max()) < 100 * eps * s


@pytest.mark.parametrize("name", FORMATS)
def test_gradients_are_finite_at_singular_points(name):
    s = 8
    tex = torch.rand(1, 3, *get_projection(name).shape(s), dtype=F64, requires_grad=True)
    pts = [(0, 1, 0), (0, -1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1), (0, 0, -1), (1, 1e-12, 0), (-1, 1e-9, 1e-9),
           (1, 0, 1), (1, -1, 0), (0, -1, 1e-300), (0.5, 0, -0.5), (0, 0, 0), (float("nan"), 0, 0)]
    d = torch.tensor(pts, dtype=F64).view(1, 1, -1, 3).requires_grad_(True)
    out = projection_sample(tex, d, name)
    assert torch.isfinite(out).all()
    out.square().sum().backward()
    assert torch.isfinite(tex.grad).all() and torch.isfinite(d.grad).all()


@pytest.mark.parametrize("name", FORMATS)
def test_gradcheck_lookup(name):
    s = 6
    tex = torch.rand(1, 2, *get_projection(name).shape(s), dtype=F64, requires_grad=True)
    d = torch.cat([_unit(10, 11), torch.tensor([[1.0, 0.02, 0.01], [0.01, -1.0, 0.02], [0.03, 0.02, -1.0]],
                                                dtype=F64)]).view(1, 1, -1, 3)
    assert gradcheck(lambda t: projection_sample(t, d, name), (tex,))
    dd = d.clone().requires_grad_(True)
    assert gradcheck(lambda x: projection_sample(tex.detach(), x, name), (dd,), atol=1e-5)


@pytest.mark.parametrize("name", FORMATS)
def test_gradcheck_bilinear_conversion(name):
    src = torch.rand(1, 1, 4, 8, dtype=F64, requires_grad=True)
    assert gradcheck(lambda t: convert(t, "equirect", name, 5), (src,))
    m = torch.rand(1, 1, *get_projection(name).shape(5), dtype=F64, requires_grad=True)
    assert gradcheck(lambda t: convert(t, name, "equirect", 3), (m,))


# --------------------------------------------------------------------------------------- conversions

ROUND_TRIP_DB = 40.0


@pytest.mark.parametrize("name", FORMATS)
@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_round_trip_of_smooth_content(name, mode):
    h = 32
    equi = _equi(h)
    back = convert(convert(equi, "equirect", name, _same_count(name, h), mode), name, "equirect", h, mode)
    assert psnr(back, equi, peak=float(equi.max())) >= ROUND_TRIP_DB


@pytest.mark.parametrize("name", FORMATS)
def test_bilinear_conversion_matches_the_closed_form(name):
    proj, s = get_projection(name), 48
    out = convert(_equi(96), "equirect", name, s)
    want = smooth_env(proj.texel_dirs(s)).permute(2, 0, 1).unsqueeze(0)
    valid = proj.valid_mask(s)
    assert float((out - want)[..., valid].abs().max()) < 2e-3
    assert (out[..., ~valid] == 0).all()


def _integral(x: torch.Tensor, name: str) -> torch.Tensor:
    proj = get_projection(name)
    size = x.shape[-2]
    if name == "equirect":
        om = equirect_texel_solid_angle(size).view(-1, 1).expand(size, 2 * size)
    else:
        om = proj.texel_solid_angle(size)
    return (x * om).sum((-2, -1))


@pytest.mark.parametrize("name", FORMATS)
def test_area_conversion_conserves_the_integral(name):
    equi = _equi(32)
    ref = _integral(equi, "equirect")
    out = convert(equi, "equirect", name, 40, "area")
    assert float(((_integral(out, name) - ref) / ref).abs().max()) < 1e-3
    back = convert(out, name, "equirect", 24, "area")
    assert float(((_integral(back, "equirect") - ref) / ref).abs().max()) < 1e-3


def test_area_conversion_of_a_constant_is_the_constant():
    for name in FORMATS:
        const = torch.full((2, 1, 8, 16), 0.7, dtype=F64)
        out = convert(const, "equirect", name, 9, "area")
        valid = get_projection(name).valid_mask(9)
        torch.testing.assert_close(out[..., valid], torch.full_like(out[..., valid], 0.7), rtol=1e-14, atol=0)


@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_an_inf_texel_stays_in_its_footprint(mode):
    equi = _equi(16).clone()
    equi[0, :, 5, 7] = math.inf  # a sun
    for name in FORMATS:
        out = convert(equi, "equirect", name, 20, mode)
        assert not out.isnan().any()
        assert out.isinf().any() and out.isinf().float().mean() < 0.05
        assert not convert(out, name, "equirect", 16, mode).isnan().any()


def test_conversion_between_two_new_formats_and_batches():
    equi = torch.cat([_equi(96), 2 * _equi(96)])
    halves = convert(equi, "equirect", "dual-paraboloid", 64)
    ball = ProjectionConvert("dual-paraboloid", "mirrorball", 48)(halves)
    assert ball.shape == (2, 3, 48, 48)
    torch.testing.assert_close(ball[1], 2 * ball[0], rtol=1e-12, atol=0)  # batch items independent, linear
    # Against the closed form, off the rim (where the ball's back compresses a hemisphere into one ring).
    proj = get_projection("mirrorball")
    uv = proj.texel_uv(48)
    core = ((2 * uv - 1) ** 2).sum(-1) < 0.9 ** 2
    want = smooth_env(proj.texel_dirs(48)).permute(2, 0, 1)
    assert float((ball[0] - want)[:, core].abs().max()) < 2e-3


def test_modules_and_dtypes():
    tex = torch.rand(2, 3, 10, 10)
    d = torch.randn(2, 4, 5, 3)
    out = ProjectionSample("equal-area")(tex, d)
    assert out.shape == (2, 3, 4, 5) and out.dtype == torch.float32
    torch.testing.assert_close(out.double(), projection_sample(tex.double(), d.double(), "equal-area"),
                               rtol=0, atol=1e-5)
    assert projection_sample(tex.half(), d, "octahedral").dtype == torch.float16
    assert projection_sample(tex[:0], d[:0], "angular").shape == (0, 3, 4, 5)
    assert "angular" in repr(ProjectionSample("angular"))


def test_mask_of_valid_pixels():
    s = 16
    tex = torch.rand(1, 1, s, s, dtype=F64)
    keep = torch.ones(s, s, dtype=torch.bool)
    keep[:, : s // 2] = False  # e.g. the photographer's half of a ball photo
    tex_bad = tex.clone()
    tex_bad[..., ~keep] = float("nan")
    d = _unit(500).view(1, 1, -1, 3)
    got = projection_sample(tex_bad, d, "mirrorball", mask=keep)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, projection_sample(torch.where(keep, tex, 0.0), d, "mirrorball", mask=keep))


# --------------------------------------------------------------------------------------- bad input


def test_bad_input_errors():
    with pytest.raises(ValueError, match="unknown projection 'fisheye'"):
        projection_sample(torch.rand(1, 3, 8, 8), torch.randn(1, 2, 2, 3), "fisheye")
    with pytest.raises(ValueError, match=r"'octahedral' map must be \(B, C, S, S\)"):
        projection_sample(torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 3), "octahedral")
    with pytest.raises(ValueError, match=r"'dual-paraboloid' map must be \(B, C, S, 2S\)"):
        convert(torch.rand(1, 3, 8, 8), "dual-paraboloid", "equirect", 4)
    with pytest.raises(ValueError, match=r"'equirect' map must be \(B, C, H, 2H\)"):
        convert(torch.rand(1, 3, 8, 8), "equirect", "angular", 4)
    with pytest.raises(ValueError, match="mode must be one of"):
        convert(torch.rand(1, 3, 8, 16), "equirect", "angular", 4, mode="bicubic")
    with pytest.raises(ValueError, match="size must be an int"):
        convert(torch.rand(1, 3, 8, 16), "equirect", "angular", 0)
    with pytest.raises(ValueError, match="mask has no valid pixel"):
        projection_sample(torch.rand(1, 3, 8, 8), torch.randn(1, 2, 2, 3), "mirrorball",
                          mask=torch.zeros(8, 8, dtype=torch.bool))
    corners = torch.zeros(8, 8, dtype=torch.bool)
    corners[0, 0] = corners[7, 7] = True  # outside the ball's disc
    with pytest.raises(ValueError, match="mask has no valid pixel"):
        convert(torch.rand(1, 3, 8, 8), "mirrorball", "equirect", 4, mask=corners)
    with pytest.raises(ValueError, match="mask must be"):
        projection_sample(torch.rand(1, 3, 8, 8), torch.randn(1, 2, 2, 3), "angular",
                          mask=torch.ones(4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="needs about .* of memory"):
        convert(torch.rand(1, 3, 8, 16), "equirect", "equal-area", 10**7, mode="area")
    with pytest.raises(TypeError, match="floating"):
        projection_sample(torch.ones(1, 3, 8, 8, dtype=torch.long), torch.randn(1, 2, 2, 3), "angular")


# --------------------------------------------------------------------------------------- ONNX


def test_onnx_lookup_parity(tmp_path):
    """One exported graph holding one bilinear lookup per format, static shapes (exports are slow; the
    dynamic-shape machinery is the exporter's and is covered in tests/app/test_onnx.py)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    s = 8

    class Lookups(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lookups = torch.nn.ModuleList(ProjectionSample(n) for n in FORMATS)

        def forward(self, dirs, t0, t1, t2, t3, t4):
            return tuple(m(t, dirs) for m, t in zip(self.lookups, (t0, t1, t2, t3, t4), strict=True))

    def maps(b):
        return [torch.rand(b, 3, *get_projection(n).shape(s)) for n in FORMATS]

    edges = torch.tensor([[(0, 1, 0), (0, -1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1), (0, 0, -1)],
                          [(1, 1e-7, 0), (-1, 0, 1e-7), (1, 0, 1), (1, -1, 0), (0, -1, 1), (0, 0, 0)],
                          [(-0.0, -1, 0.0), (1, -0.0, 0), (0, 0, -0.0), (-1, 0, -0.0), (0.5, 0.5, 1e-8),
                           (float("nan"), 0, 0)]])
    module = Lookups()
    d = torch.cat([edges.expand(3, -1, -1, -1), torch.randn(3, 4, 6, 3)], 1)
    path = export_onnx(module, (d, *maps(3)), tmp_path / "p.onnx")
    tex = maps(3)
    got = run_onnx(path, d, *tex)
    with torch.no_grad():
        want = module(d, *tex)
    for name, g, w in zip(FORMATS, got, want, strict=True):
        assert np.isfinite(g).all(), name
        np.testing.assert_allclose(g, w.numpy(), rtol=0, atol=1e-4, err_msg=name)


def test_onnx_conversion_parity(tmp_path):
    """Conversions export through the torch path (the fused rows are an eager CPU kernel): one graph holding a
    bilinear and an area conversion between two new formats, against eager float32 (the fused path)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    class Conversions(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.bilinear = ProjectionConvert("equal-area", "dual-paraboloid", 6)
            self.area = ProjectionConvert("dual-paraboloid", "mirrorball", 7, mode="area", supersampling=2)

        def forward(self, tex):
            halves = self.bilinear(tex)
            return halves, self.area(halves)

    module = Conversions()
    path = export_onnx(module, (torch.rand(2, 3, 8, 8),), tmp_path / "c.onnx")
    tex = torch.rand(2, 3, 8, 8)
    got = run_onnx(path, tex)
    with torch.no_grad():
        want = module(tex)
    for g, w in zip(got, want, strict=True):
        assert np.isfinite(g).all()
        np.testing.assert_allclose(g, w.numpy(), rtol=0, atol=1e-5)
