"""Antialiased perspective views (``torchenv.nn.perspective``) against exact, independent references.

* Cameras: each pixel shows the map along ``R_wc^T K^{-1} (x, y, 1)`` (OpenCV, the convention of
  ``RandomPerspectiveView``), checked against a closed-form environment and the bilinear lookup.
* Antialiasing: a 64 x 64 view, fov 90, of a 2048 x 4096 map with detail finer than the view's pixels, against
  the mean of 16 x 16 closed-form samples at the exact sub-pixel rays: >= 6 dB better than point sampling; a
  view finer than the map equals the plain bilinear lookup exactly.
* Map / pyramid / prepared inputs agree; batch broadcasting; float64 ``gradcheck``; ONNX parity; errors.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from torchenv.core.geometry import rotation_from_angles, uv_to_dir
from torchenv.core.mip import pole_aware_pyramid
from torchenv.core.sampling import prepare_texture, radial_sample
from torchenv.nn.perspective import (
    EquirectToPerspective,
    equirect_to_perspective,
    perspective_cameras,
    view_lod,
)
from torchenv.testing import assert_same_lookup
from torchenv.testing.reference import psnr, smooth_env

F64 = torch.float64

# Three plane waves: one the 64-pixel view resolves (40 rad^-1), two far finer than its pixels (300, 550 rad^-1)
# that a 2048-row map still holds (>= 6 texels a period).
_AXES = torch.nn.functional.normalize(torch.tensor([[0.3, 0.8, 0.5], [0.9, -0.2, 0.4], [-0.4, 0.5, 0.77]], dtype=F64),
                                      dim=-1)


def _detail(d: Tensor) -> Tensor:
    t = d @ _AXES.T.to(d.dtype)
    return 0.5 + 0.15 * torch.sin(40 * t[..., 0]) + 0.15 * torch.sin(300 * t[..., 1]) + 0.1 * torch.sin(550 * t[..., 2])


def _map_of(env, height: int, dtype=torch.float32, rows: int = 256) -> Tensor:
    """``env`` at the texel centres, ``(1, C, H, 2H)``, computed in bands of rows."""
    u = (torch.arange(2 * height, dtype=dtype) + 0.5) / (2 * height)
    bands = []
    for r0 in range(0, height, rows):
        v = (torch.arange(r0, min(r0 + rows, height), dtype=dtype) + 0.5) / height
        vals = env(uv_to_dir(torch.stack(torch.meshgrid(u, v, indexing="xy"), -1)))
        bands.append(vals if vals.dim() == 3 else vals.unsqueeze(-1))
    return torch.cat(bands).permute(2, 0, 1).unsqueeze(0).contiguous()


def _rays(rot: Tensor, fov: float, size: tuple[int, int], n: int = 1) -> Tensor:
    """``(B, h n, w n, 3)`` unit rays ``R_wc^T K^{-1} (x, y, 1)`` at ``n x n`` sub-pixel points of each pixel
    (their centres for ``n = 1``), from the documented cameras, in float64."""
    K, r_wc = perspective_cameras(rot.double(), fov, size)
    h, w = size
    s = (torch.arange(n, dtype=F64) + 0.5) / n - 0.5
    xs = (torch.arange(w, dtype=F64).view(-1, 1) + s).reshape(-1)
    ys = (torch.arange(h, dtype=F64).view(-1, 1) + s).reshape(-1)
    pix = torch.stack(torch.broadcast_tensors(xs.view(1, -1), ys.view(-1, 1), torch.ones(1, 1, dtype=F64)), -1)
    rays = pix.view(1, -1, 3) @ (r_wc.transpose(1, 2) @ torch.linalg.inv(K)).transpose(1, 2)
    return torch.nn.functional.normalize(rays, dim=-1).view(-1, h * n, w * n, 3)


def _angles(yaw: tuple[float, ...], pitch: tuple[float, ...], roll: tuple[float, ...], dtype=torch.float32
            ) -> Tensor:
    """Rotations of the views with these yaws, pitches and rolls (degrees)."""
    return rotation_from_angles(*(torch.tensor(v, dtype=dtype) for v in (yaw, pitch, roll)))


# --------------------------------------------------------------------------------------------- cameras


def test_rotations_and_cameras_follow_the_documented_convention():
    g = torch.Generator().manual_seed(0)
    yaw, pitch, roll = (torch.rand(5, generator=g, dtype=F64) * 300 - 150 for _ in range(3))
    rot = rotation_from_angles(yaw, pitch, roll)
    K, r_wc = perspective_cameras(rot, 70.0, (30, 40))
    assert torch.allclose(K[:, 0, 0], torch.tensor(20.0 / math.tan(math.radians(35)), dtype=F64))
    assert K[0, 0, 2] == 19.5 and K[0, 1, 2] == 14.5
    # rows right, down, forward; forward is the viewer's -X turned by R
    assert torch.allclose(r_wc[:, 2], rot.transpose(1, 2) @ torch.tensor([-1.0, 0, 0], dtype=F64))
    assert torch.allclose(r_wc @ r_wc.transpose(1, 2), torch.eye(3, dtype=F64).expand(5, 3, 3))
    assert torch.allclose(torch.linalg.det(r_wc), torch.ones(5, dtype=F64))
    # angles give the same cameras and views as their matrices
    angles_k, angles_r = perspective_cameras((yaw, pitch, roll), 70.0, (30, 40))
    assert torch.allclose(angles_k, K) and torch.allclose(angles_r, r_wc)


def test_each_pixel_shows_the_map_along_its_ray():
    env = _map_of(smooth_env, 64, F64)
    rot = _angles((40.0, -100.0), (25.0, -60.0), (15.0, 0.0), dtype=F64)
    rays = _rays(rot, 80.0, (21, 33))
    for mode in ("bilinear", "antialiased"):
        views = equirect_to_perspective(env, rot, 80.0, (21, 33), mode)
        # the closed form along the rays, to the map's interpolation error
        assert (views - smooth_env(rays).permute(0, 3, 1, 2)).abs().max() < 5e-3
    # point sampling is the bilinear lookup along exactly those rays
    want = radial_sample(env, rays, "bilinear")
    assert torch.allclose(equirect_to_perspective(env, rot, 80.0, (21, 33), "bilinear"), want, rtol=0, atol=1e-12)
    nearest = equirect_to_perspective(env, rot, 80.0, (21, 33), "nearest")
    assert torch.allclose(nearest, radial_sample(env, rays, "nearest"), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------- antialiasing


@pytest.fixture(scope="module")
def detail_pyramid() -> list[Tensor]:
    return pole_aware_pyramid(_map_of(_detail, 2048), 6)


def _truth(rot: Tensor, fov: float, size: tuple[int, int], n: int = 16) -> Tensor:
    """The mean of the closed form over ``n x n`` sub-pixel rays of each pixel (float64)."""
    h, w = size
    vals = _detail(_rays(rot, fov, size, n))  # (B, h n, w n)
    return vals.view(-1, h, n, w, n).mean((2, 4)).unsqueeze(1)


def test_a_wide_small_view_of_a_detailed_map_does_not_alias(detail_pyramid):
    rot = _angles((0.0, 70.0, -120.0), (0.0, 50.0, -75.0), (0.0, 20.0, 0.0))
    truth = _truth(rot, 90.0, (64, 64))
    point = equirect_to_perspective(detail_pyramid[0], rot, 90.0, (64, 64), "bilinear")
    ours = equirect_to_perspective(prepare_texture(detail_pyramid), rot, 90.0, (64, 64))
    for k in range(3):
        p_point, p_ours = psnr(point[k], truth[k]), psnr(ours[k], truth[k])
        assert p_ours >= p_point + 6.0, (k, p_point, p_ours)
    # per-pixel levels around log2(2048 / (32 pi)) - 0.75 ~ 3.6 at the centre, smaller toward the corners
    lod = view_lod(torch.tensor([32.0]), (64, 64), 2048, -0.75)
    assert 3.5 < float(lod.max()) < 3.7 and float(lod.min()) < float(lod.max()) - 0.8


def test_a_view_finer_than_the_map_is_the_plain_bilinear_lookup():
    env = _map_of(smooth_env, 32)
    pyr = pole_aware_pyramid(env)
    rot = _angles((10.0, 200.0), (80.0, -30.0), (5.0, 0.0))
    # 1 / f = tan(45 deg) / 64 rad per pixel < pi / 32 rad per texel * 2^0.75: level <= 0 everywhere
    want = equirect_to_perspective(env, rot, 90.0, (128, 128), "bilinear")
    for tex in (env, pyr, prepare_texture(pyr)):  # exactly on the kernels (the torch path: see below)
        assert_same_lookup(equirect_to_perspective(tex, rot, 90.0, (128, 128)), want, ulps=64)
    # a view that is finer than the map near its corners only: there, the bilinear lookup too
    lod = view_lod(torch.tensor([(16 / 2) / math.tan(math.radians(80))]), (16, 16), 32, -0.75)
    fine = (lod <= 0).expand(2, 16, 16)
    assert 0 < fine.float().mean() < 1
    got = equirect_to_perspective(prepare_texture(pyr), rot, 160.0, (16, 16))
    point = equirect_to_perspective(env, rot, 160.0, (16, 16), "bilinear")
    assert torch.allclose(got.permute(0, 2, 3, 1)[fine], point.permute(0, 2, 3, 1)[fine], rtol=0, atol=1e-6)
    assert (got - point).abs().amax(1)[~fine].max() > 1e-3  # and coarser elsewhere


def test_map_pyramid_and_prepared_inputs_agree():
    env = _map_of(_detail, 128)
    pyr = pole_aware_pyramid(env)
    rot = _angles((30.0,), (-20.0,), (10.0,))
    from_map = equirect_to_perspective(env, rot, 110.0, (12, 16))  # builds only the levels it needs
    # Exactly on the kernels; on the torch path grid_sample normalises coordinates over atlases of different
    # sizes (the levels built differ), a few ulps of position (1.1e-6 here, 64 ulps allowed).
    assert_same_lookup(from_map, equirect_to_perspective(pyr, rot, 110.0, (12, 16)), ulps=64)
    assert_same_lookup(from_map, equirect_to_perspective(prepare_texture(pyr), rot, 110.0, (12, 16)), ulps=64)
    module = EquirectToPerspective((12, 16), fov=110.0)
    assert torch.equal(module(env, rot), from_map)
    K, r_wc = module.cameras(rot)
    assert torch.equal(K, perspective_cameras(rot, 110.0, (12, 16))[0]) and r_wc.shape == (1, 3, 3)


def test_batches_broadcast():
    env = _map_of(smooth_env, 32)
    rot = _angles((0.0, 90.0, 200.0), (10.0, -40.0, 85.0), (0.0, 30.0, -10.0))
    fov = torch.tensor([60.0, 100.0, 150.0])
    views = equirect_to_perspective(env, rot, fov, (8, 10))  # one map, three cameras
    assert views.shape == (3, 3, 8, 10)
    for k in range(3):
        one = equirect_to_perspective(env, rot[k : k + 1], float(fov[k]), (8, 10))
        assert torch.allclose(views[k : k + 1], one, rtol=0, atol=1e-6)
    maps = torch.cat([env, 2 * env])
    two = equirect_to_perspective(maps, rot[1], 100.0, (8, 10))  # two maps, one camera ((3, 3) rotation)
    assert torch.allclose(two[1], 2 * two[0], rtol=1e-6, atol=1e-6)
    assert equirect_to_perspective(env[:0], rot[:1], 90.0, (8, 10)).shape == (0, 3, 8, 10)


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(3)
    env = torch.rand(1, 1, 8, 16, generator=g, dtype=F64, requires_grad=True)
    rot = _angles((20.0, 110.0), (15.0, -50.0), (5.0, 0.0), dtype=F64).requires_grad_()
    fov = torch.tensor([100.0, 130.0], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda e, r, f: equirect_to_perspective(e, r, f, (3, 4)), (env, rot, fov),
                                    fast_mode=True)
    pyr = [t.detach().requires_grad_() for t in pole_aware_pyramid(env.detach())]
    assert torch.autograd.gradcheck(lambda *lv: equirect_to_perspective(list(lv), rot.detach(), 120.0, (3, 4)), pyr,
                                    fast_mode=True)


def test_onnx_parity(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    g = torch.Generator().manual_seed(4)
    module = EquirectToPerspective((6, 8), fov=120.0)
    rot = _angles((20.0, 150.0), (60.0, -85.0), (10.0, 0.0))
    pyr = pole_aware_pyramid(torch.rand(2, 3, 16, 32, generator=g))
    path = export_onnx(module, (pyr, rot), tmp_path / "e2p.onnx")
    pyr2 = pole_aware_pyramid(torch.rand(2, 3, 16, 32, generator=g))
    rot2 = _angles((-40.0, 95.0), (5.0, 89.0), (0.0, -20.0))
    got = run_onnx(path, *pyr2, rot2)[0]
    want = module(pyr2, rot2).numpy()
    assert got.shape == want.shape and (abs(got - want)).max() <= 1e-4


# --------------------------------------------------------------------------------------------- errors

_M = torch.rand(2, 3, 8, 16)
_R = torch.eye(3).expand(2, 3, 3)

ERRORS = {
    "fov 180": (lambda: equirect_to_perspective(_M, _R, 180.0, (4, 4)), r"fov must be in \(0, 180\) degrees, got 180"),
    "fov 0 tensor": (lambda: equirect_to_perspective(_M, _R, torch.tensor([90.0, 0.0]), (4, 4)),
                     r"fov must be in \(0, 180\) degrees, got \[90.0, 0.0\]"),
    "fov module": (lambda: EquirectToPerspective((4, 4), fov=-5.0), r"fov must be in \(0, 180\)"),
    "not a rotation": (lambda: equirect_to_perspective(_M, 2 * torch.eye(3), 90.0, (4, 4)),
                       r"rotation must hold rotation matrices \(orthonormal, determinant \+1\)"),
    "reflection": (lambda: equirect_to_perspective(_M, torch.diag(torch.tensor([1.0, 1.0, -1.0])), 90.0, (4, 4)),
                   r"determinant \+1"),
    "rotation shape": (lambda: equirect_to_perspective(_M, torch.eye(4), 90.0, (4, 4)),
                       r"rotation must be \(B, 3, 3\) or \(3, 3\) rotations, or \(yaw, pitch, roll\) angles, "
                       r"got shape \(4, 4\)"),
    "angles": (lambda: equirect_to_perspective(_M, (1.0, 2.0), 90.0, (4, 4)),
               r"rotation angles must be \(yaw, pitch, roll\), got 2 values"),
    "batch": (lambda: equirect_to_perspective(_M, torch.eye(3).expand(3, 3, 3), 90.0, (4, 4)),
              r"batch sizes must match or be 1 \(they broadcast\), got equi 2, rotation 3, fov 1"),
    "map shape": (lambda: equirect_to_perspective(torch.rand(1, 3, 8, 8), _R, 90.0, (4, 4)),
                  r"equi must be \(B, C, H, 2H\)"),
    "size": (lambda: equirect_to_perspective(_M, _R, 90.0, (0, 4)), r"size\[0\] \(h\) must be an int >= 1, got 0"),
    "size shape": (lambda: EquirectToPerspective((4,)), r"size must be \(h, w\), got \(4,\)"),
    "mode": (lambda: equirect_to_perspective(_M, _R, 90.0, (4, 4), "area"),
             "mode must be one of 'antialiased', 'bilinear', 'nearest', got 'area'"),
    "prepared cube": (lambda: equirect_to_perspective(prepare_texture(torch.rand(1, 6, 3, 4, 4), "cube"), _R, 90.0,
                                                      (4, 4)), "equi must be an equirect texture"),
    "huge": (lambda: equirect_to_perspective(_M, _R, 90.0, (1 << 20, 1 << 20)), "needs about .* of memory"),
}


@pytest.mark.parametrize("case", ERRORS)
def test_errors_name_what_was_expected(case):
    call, match = ERRORS[case]
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    env = _map_of(_detail, 128)
    rot = _angles((30.0, 100.0), (-20.0, 45.0), (10.0, 0.0))
    cpu = equirect_to_perspective(env, rot, 110.0, (12, 16))
    gpu = equirect_to_perspective(env.cuda(), rot.cuda(), 110.0, (12, 16))
    assert torch.allclose(gpu.cpu(), cpu, rtol=0, atol=1e-4)


# --------------------------------------------------------------------------------------------- every height


@pytest.fixture(scope="module")
def noise_views() -> dict[int, tuple[Tensor, Tensor, Tensor]]:
    """For each height: 8 x 8 views (fov 90, 96 random directions) of 4 channels of uniform white noise, their
    point-sampled views, and the supersampled truth (the mean of 16 x 16 bilinear lookups of the map at
    sub-pixel rays: the box-filtered pixel)."""
    g = torch.Generator().manual_seed(1)
    yaw = torch.rand(96, generator=g) * 360
    pitch = torch.rad2deg(torch.asin(torch.rand(96, generator=g) * 1.8 - 0.9))
    rot = rotation_from_angles(yaw, pitch, torch.zeros(96))
    sub = _rays(rot, 90.0, (8, 8), 16).float()
    out = {}
    for height in (256, 255, 250, 125, 97):
        x = torch.rand(1, 4, height, 2 * height, generator=torch.Generator().manual_seed(height)) - 0.5
        truth = radial_sample(x, sub, "bilinear").view(96, 4, 8, 16, 8, 16).mean((3, 5))
        out[height] = (equirect_to_perspective(x, rot, 90.0, (8, 8)),
                       equirect_to_perspective(x, rot, 90.0, (8, 8), "bilinear"), truth)
    return out


def test_every_height_is_antialiased_alike(noise_views):
    """Views of 255, 250, 125 or 97 rows were point samples (std 0.19 against 0.015: the pyramid stopped at the
    first odd height); now every height is filtered alike.

    White noise of one variance per texel has a variance per steradian proportional to the texel's solid angle,
    ``1 / H^2``; a pixel of a fixed angular footprint averages it, so its std scales as ``1 / H``: ``std H / 256``
    is the same for every height. Tolerance 8%: the estimate (4 x 96 views of 64 pixels) varies by about 2%
    between seeds, the trilinear blend by a few % with the fractional level (it differs between heights);
    unfiltered views are 13x off.
    """
    scaled = {h: float(v.std()) * h / 256 for h, (v, _, _) in noise_views.items()}
    for h, s in scaled.items():
        assert abs(s / scaled[256] - 1) < 0.08, (h, s, scaled[256])
    for h, (_, point, _) in noise_views.items():  # the failure the tolerance separates
        assert float(point.std()) * h / 256 > 3 * scaled[256]


def test_every_height_is_as_close_to_the_supersampled_view(noise_views):
    """Against the box-filtered truth, the relative RMS error of every height's view is that of H = 256 (0.5:
    the level's Gaussian is not a box, the bias was fitted on smooth detail), within 10% of it; point sampling
    is 4x to 10x off."""
    def rel(v: Tensor, truth: Tensor) -> float:
        return float((v - truth).pow(2).mean().sqrt() / truth.std())

    ref = rel(noise_views[256][0], noise_views[256][2])
    assert 0.3 < ref < 0.7
    for h, (v, point, truth) in noise_views.items():
        assert rel(v, truth) < 1.1 * ref, (h, rel(v, truth), ref)
        assert rel(point, truth) > 3.5, h
