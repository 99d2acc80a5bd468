"""The perspective mirror ball (``torchenv.core.ball``) against closed forms and an independent ray tracer.

References: the ray-sphere intersection and the mirror reflection computed as vectors in float64 (no angles),
the silhouette and hidden-cap angles ``asin(1 / d)``, the covered solid angle ``2 pi (1 + cos alpha)``, a polar
quadrature of each texel's solid angle, the orthographic ball in the limit ``d -> inf``, and the closed-form
``smooth_env`` for lookups and conversions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from torchenv.core.ball import PerspectiveMirrorBall, perspective_mirrorball
from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle
from torchenv.core.projection import PROJECTIONS, ProjectionConvert, convert, projection_sample
from torchenv.testing.reference import psnr, smooth_env

F64 = torch.float64
FOVS = [2.0, 20.0, 40.0, 90.0, 150.0]


def _disc_uv(n: int, seed: int = 0, rmax: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    r = rmax * torch.sqrt(torch.rand(n, generator=g, dtype=F64))
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=F64)
    s, t = r * torch.cos(phi), r * torch.sin(phi)
    return torch.stack([(s + 1) / 2, (1 - t) / 2], -1)


def _traced(ball: PerspectiveMirrorBall, uv: torch.Tensor) -> torch.Tensor:
    """World directions seen at ``uv``: the camera ray through the pixel, hit on the unit sphere, reflected.

    Camera frame (right, up, towards the camera) = (-Z, +Y, +X); the camera at ``d`` on +X, the square image
    spanning the silhouette: ``tan`` of the ray's angle is ``rho tan(alpha)``.
    """
    d = 1 / math.sin(math.radians(ball.fov_deg) / 2)
    k = 1 / math.sqrt(d * d - 1)  # tan(alpha)
    s, t = 2 * uv[..., 0] - 1, 1 - 2 * uv[..., 1]
    v = torch.stack([k * s, k * t, -torch.ones_like(s)], -1)
    v = v / v.norm(dim=-1, keepdim=True)
    cam = torch.tensor([0.0, 0.0, d], dtype=F64)
    b = (cam * v).sum(-1)
    # The near root of |cam + lam v| = 1; b^2 - (d^2 - 1) = 1 - d^2 |v_lateral|^2, without cancellation.
    lam = -b - torch.sqrt((1 - d * d * (v[..., 0] ** 2 + v[..., 1] ** 2)).clamp_min(0))
    n = cam + lam.unsqueeze(-1) * v
    r = v - 2 * (v * n).sum(-1, keepdim=True) * n
    return torch.stack([r[..., 2], r[..., 1], -r[..., 0]], -1)  # (right, up, back) -> (x, y, z)


def _angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.linalg.cross(a, b).norm(dim=-1), (a * b).sum(-1))


def _equi(h: int) -> torch.Tensor:
    return smooth_env(equirect_dirs(h, dtype=F64)).permute(2, 0, 1).unsqueeze(0)


# --------------------------------------------------------------------------------------- the mapping


@pytest.mark.parametrize("fov", FOVS)
def test_each_pixel_sees_the_traced_reflection(fov):
    ball = perspective_mirrorball(fov)
    uv = _disc_uv(4000, rmax=1 - 1e-9)
    torch.testing.assert_close(ball.uv_to_dir(uv), _traced(ball, uv), atol=1e-12, rtol=0)
    assert float((ball.uv_to_dir(uv).norm(dim=-1) - 1).abs().max()) < 1e-14


@pytest.mark.parametrize("fov", FOVS)
def test_centre_rim_silhouette_and_hidden_cap(fov):
    ball = perspective_mirrorball(fov)
    alpha = math.radians(fov) / 2
    assert ball.distance == pytest.approx(1 / math.sin(alpha), rel=1e-15)
    centre = ball.uv_to_dir(torch.tensor([0.5, 0.5], dtype=F64))
    torch.testing.assert_close(centre, torch.tensor([1.0, 0.0, 0.0], dtype=F64), atol=0, rtol=0)  # straight back
    assert torch.allclose(ball.dir_to_uv(torch.tensor([1.0, 0.0, 0.0], dtype=F64)), torch.tensor([0.5, 0.5], dtype=F64))
    # The rim grazes the sphere: it sees the camera ray itself, at the silhouette's angle alpha from -X, and
    # the rays through opposite rim pixels span the ball's angular diameter, 2 asin(1 / d).
    phi = torch.linspace(0, 2 * math.pi, 97, dtype=F64)
    rim = torch.stack([(1 + torch.cos(phi)) / 2, (1 - torch.sin(phi)) / 2], -1)
    seen = ball.uv_to_dir(rim)
    minus_x = torch.tensor([-1.0, 0.0, 0.0], dtype=F64)
    torch.testing.assert_close(_angle(seen, minus_x.expand_as(seen)), torch.full((97,), alpha, dtype=F64),
                               atol=1e-7, rtol=0)  # sqrt(1 - rho^2) at rho = 1: float64 rounding, square-rooted
    torch.testing.assert_close(_angle(seen[0], seen[48]), torch.tensor(2 * math.asin(1 / ball.distance),
                               dtype=F64), atol=1e-7, rtol=0)
    # Hidden: the cap of half-angle alpha around -X; every direction there reads the rim.
    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.randn(5000, 3, generator=g, dtype=F64), dim=-1)
    hidden = _angle(d, minus_x.expand_as(d)) < alpha
    assert torch.equal(ball.sees(d), ~hidden)
    uv = ball.dir_to_uv(d[hidden])
    rho = torch.hypot(2 * uv[:, 0] - 1, 1 - 2 * uv[:, 1])
    torch.testing.assert_close(rho, torch.ones_like(rho), atol=1e-12, rtol=0)


@pytest.mark.parametrize("fov", FOVS)
def test_the_mapping_and_its_inverse_round_trip(fov):
    ball = perspective_mirrorball(fov)
    uv = _disc_uv(4000, seed=2, rmax=1 - 1e-6)
    torch.testing.assert_close(ball.dir_to_uv(ball.uv_to_dir(uv)), uv, atol=1e-12, rtol=0)
    g = torch.Generator().manual_seed(3)
    d = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g, dtype=F64), dim=-1)
    d = d[ball.sees(d)]
    torch.testing.assert_close(ball.uv_to_dir(ball.dir_to_uv(d)), d, atol=1e-9, rtol=0)
    d32 = d.float()
    torch.testing.assert_close(ball.dir_to_uv(d32).double(), ball.dir_to_uv(d), atol=2e-6, rtol=0)


def test_orthographic_is_the_limit_of_a_distant_camera():
    ortho = PROJECTIONS["mirrorball"]
    uv = _disc_uv(2000, seed=4, rmax=1 - 1e-3)
    errs = []
    for fov in (1e-2, 1e-3):
        ball = perspective_mirrorball(fov)
        e = math.sin(math.radians(fov) / 2)
        err = float((ball.uv_to_dir(uv) - ortho.uv_to_dir(uv)).abs().max())
        assert err < 10 * e
        errs.append(err)
        d = ortho.uv_to_dir(uv)
        assert float((ball.dir_to_uv(d) - uv).abs().max()) < 10 * e
        sa, sa0 = ball.texel_solid_angle(16), ortho.texel_solid_angle(16)
        assert float((sa - sa0).abs().max() / sa0.max()) < 10 * e
    assert errs[1] < errs[0] / 5  # first order in e = 1 / d


# --------------------------------------------------------------------------------------- solid angles


def ortho_valid(size: int) -> torch.Tensor:
    return PROJECTIONS["mirrorball"].valid_mask(size)


def _polar_solid_angle(ball: PerspectiveMirrorBall, size: int, i: int, j: int, n: int = 20000) -> float:
    """A texel's solid angle by a polar midpoint rule over its angular range: the integral of
    ``G(rho_out) - G(rho_in)`` with ``G = 1 - cos(theta)`` from the traced directions (origin outside it)."""
    x0, x1 = -1 + 2 * j / size, -1 + 2 * (j + 1) / size
    y1, y0 = 1 - 2 * i / size, 1 - 2 * (i + 1) / size
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    ang = np.arctan2(corners[:, 1], corners[:, 0])
    lo, hi = ang.min(), ang.max()
    if hi - lo > math.pi:  # straddles the negative x axis
        ang = np.where(ang < 0, ang + 2 * math.pi, ang)
        lo, hi = ang.min(), ang.max()
    phi = lo + (np.arange(n) + 0.5) / n * (hi - lo)
    c, s = np.cos(phi), np.sin(phi)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.stack([x0 / c, x1 / c]), np.stack([y0 / s, y1 / s])
    tin = np.maximum(np.nanmin(tx[0], 0), np.nanmin(tx[1], 0))
    tout = np.minimum(np.nanmax(tx[0], 0), np.nanmax(tx[1], 0))
    tout = np.minimum(tout, 1.0)
    ok = tout > tin

    def G(rho):
        uv = torch.from_numpy(np.stack([(1 + rho * c) / 2, (1 - rho * s) / 2], -1))
        d = _traced(ball, uv)
        return 1 - d[:, 0].numpy()  # 1 - cos(angle from +X)

    return float(np.sum(np.where(ok, G(np.clip(tout, 0, 1)) - G(np.clip(tin, 0, 1)), 0)) * (hi - lo) / n)


@pytest.mark.parametrize("fov", [20.0, 90.0])
def test_texel_solid_angles_are_exact(fov):
    ball, s = perspective_mirrorball(fov), 16
    sa = ball.texel_solid_angle(s)
    assert float(sa.sum()) == pytest.approx(ball.covered_solid_angle, rel=1e-13)
    assert float(sa.sum()) == pytest.approx(2 * math.pi * (1 + math.cos(math.radians(fov) / 2)), rel=1e-13)
    assert (sa >= 0).all() and torch.allclose(sa, sa.flip(0), rtol=1e-13, atol=0)
    assert torch.allclose(sa, sa.T, rtol=1e-13, atol=0)
    # Rim texels (cut by the circle), a texel beside the rim and one near the centre, off the axes.
    for i, j in ((0, 6), (1, 3), (2, 2), (3, 1), (5, 0), (1, 5), (6, 6)):
        assert float(sa[i, j]) == pytest.approx(_polar_solid_angle(ball, s, i, j), rel=2e-7), (i, j)
    assert float(sa[0, 0]) == 0  # the corner texel lies outside the disc
    assert torch.equal(ball.valid_mask(s), sa > 0) and torch.equal(ball.valid_mask(s), ortho_valid(s))
    # The rim ring holds more of the back than the orthographic ball's ring does.
    ortho = PROJECTIONS["mirrorball"].texel_solid_angle(s)
    assert float(sa[0, 7]) > float(ortho[0, 7])


# --------------------------------------------------------------------------------------- lookups, edges


def test_lookups_are_continuous_and_finite_up_to_and_across_the_rim():
    ball, s = perspective_mirrorball(40.0), 64
    uv = ball.texel_uv(s)
    tex = smooth_env(ball.uv_to_dir(uv)).permute(2, 0, 1).unsqueeze(0)
    alpha = ball.half_angle
    # A path from +X, through the seen region, over the hidden cap's boundary (alpha from -X) and across it.
    ang = torch.linspace(0.0, math.pi, 4001, dtype=F64)
    d = torch.stack([torch.cos(ang), torch.sin(ang) * 0.6, torch.sin(ang) * 0.8], -1).view(1, 1, -1, 3)
    d.requires_grad_(True)
    out = projection_sample(tex, d, ball)
    assert torch.isfinite(out).all()
    steps = out.detach().diff(dim=-1).abs().max()
    assert float(steps) < 0.02  # smooth_env's gradient over a 8e-4 rad step plus a texel's interpolation
    # Accurate up to three texels from the rim (the outermost rings hold tens of degrees of the back each).
    inner = ang <= ball._theta(torch.tensor((1 - 6 / s) ** 2, dtype=F64))
    want = smooth_env(d.detach().view(-1, 3)).T.unsqueeze(0).unsqueeze(2)
    assert float((out.detach() - want)[..., inner].abs().max()) < 5e-3
    # The hidden cap (this path's azimuth is fixed) reads one rim point: constant beyond pi - alpha.
    hidden = out.detach()[..., ang > math.pi - alpha]
    assert hidden.shape[-1] > 100 and float((hidden - hidden[..., :1]).abs().max()) < 1e-12
    out.sum().backward()
    assert torch.isfinite(d.grad).all()


def test_no_texel_outside_the_disc_is_read():
    ball, s = perspective_mirrorball(60.0), 16
    tex = torch.rand(1, 2, s, s, dtype=F64, requires_grad=True)
    g = torch.Generator().manual_seed(5)
    d = torch.randn(1, 30, 30, 3, generator=g, dtype=F64)
    projection_sample(tex, d, ball).sum().backward()
    valid = ball.valid_mask(s)
    assert (tex.grad[..., ~valid] == 0).all() and (tex.grad[..., valid] != 0).any()
    poisoned = tex.detach().clone()
    poisoned[..., ~valid] = float("nan")
    assert torch.isfinite(projection_sample(poisoned, d, ball)).all()


def test_gradcheck_lookup_and_area_conversion():
    ball = perspective_mirrorball(50.0)
    tex = torch.rand(1, 1, 6, 6, dtype=F64, requires_grad=True)
    d = torch.nn.functional.normalize(torch.randn(1, 3, 4, 3, dtype=F64, generator=torch.Generator().manual_seed(6)),
                                      dim=-1)
    d = d.requires_grad_(True)
    assert gradcheck(lambda t, x: projection_sample(t, x, ball), (tex, d))
    assert gradcheck(lambda t: convert(t, ball, "equirect", 3, mode="area", supersampling=2), (tex,))
    src = torch.rand(1, 1, 4, 8, dtype=F64, requires_grad=True)
    assert gradcheck(lambda t: convert(t, "equirect", ball, 5), (src,))


# --------------------------------------------------------------------------------------- conversions, masks


@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_round_trip_of_smooth_content_over_the_seen_region(mode):
    ball, h = perspective_mirrorball(30.0), 32
    equi = _equi(h)
    back = convert(convert(equi, "equirect", ball, round(h * math.sqrt(2)), mode), ball, "equirect", h, mode)
    seen = ball.sees(equirect_dirs(h, dtype=F64))
    # The hidden cap reads the rim; the ring of texels beside it is blended with it: a texel's margin left out.
    margin = perspective_mirrorball(30.0 + 2 * math.degrees(math.pi / h) * 2)
    keep = margin.sees(equirect_dirs(h, dtype=F64)) & seen
    assert psnr(back, equi, keep, peak=float(equi.max())) >= 40.0


def test_area_conversion_keeps_the_integral_over_the_seen_region():
    ball, s = perspective_mirrorball(40.0), 32
    out = convert(_equi(64), "equirect", ball, s, mode="area")
    got = (out * ball.texel_solid_angle(s)).sum((-2, -1))
    h = 256  # dense reference over the seen region, float64
    d = equirect_dirs(h, dtype=F64)
    w = equirect_texel_solid_angle(h).view(-1, 1).expand(h, 2 * h) * ball.sees(d)
    want = (smooth_env(d) * w.unsqueeze(-1)).sum((0, 1))
    torch.testing.assert_close(got[0], want, rtol=1e-3, atol=0)


def test_a_mask_keeps_masked_pixels_out_and_an_empty_one_is_refused():
    ball, s = perspective_mirrorball(30.0), 32
    tex = smooth_env(ball.texel_dirs(s)).permute(2, 0, 1).unsqueeze(0)
    mask = torch.ones(s, s, dtype=torch.bool)
    mask[12:20, 14:18] = False  # the photographer
    bad = tex.clone()
    bad[..., ~mask] = 1e6
    out = convert(bad, ball, "equirect", 16, mask=mask)
    assert float(out.max()) < 3 and torch.isfinite(out).all()
    clean = convert(tex, ball, "equirect", 16)
    far = ~convert(torch.ones(1, 1, s, s, dtype=F64) * (~mask), ball, "equirect", 16).bool()[0, 0]
    torch.testing.assert_close(out[..., far], clean[..., far], atol=1e-12, rtol=0)  # untouched away from it
    outside = torch.zeros(s, s, dtype=torch.bool)
    outside[0, 0] = True  # only a corner, outside the disc
    with pytest.raises(ValueError, match="no valid pixel"):
        convert(tex, ball, "equirect", 16, mask=outside)
    assert ProjectionConvert(ball, "equirect", 8)(tex).shape == (1, 3, 8, 16)


@pytest.mark.parametrize("kwargs", [{}, {"fov_deg": 40.0, "distance": 3.0}, {"fov_deg": 0.0}, {"fov_deg": 180.0},
                                    {"fov_deg": float("nan")}, {"fov_deg": True}, {"distance": 1.0},
                                    {"distance": float("inf")}, {"fov_deg": "40"}])
def test_bad_parameters_are_refused(kwargs):
    with pytest.raises(ValueError, match="fov_deg|distance"):
        perspective_mirrorball(**kwargs)


def test_distance_and_fov_name_the_same_ball():
    a, b = perspective_mirrorball(distance=3.0), perspective_mirrorball(math.degrees(2 * math.asin(1 / 3)))
    assert a.distance == pytest.approx(3.0, rel=1e-14) and a.fov_deg == pytest.approx(b.fov_deg, rel=1e-14)
    with pytest.raises(ValueError, match=r"must be \(B, C, S, S\), got a 8 x 16 image"):
        projection_sample(torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 3), a)
