"""Stitching perspective views into a panorama (``torchenv.nn.stitch``) against exact, independent references.

* Round trip: six or more antialiased views of a smooth closed-form map, stitched back: >= 40 dB against the
  map, every texel covered, and the error along the views' borders within 1 dB of the error elsewhere (the
  border band found by projecting the texel directions with the documented cameras, independently).
* Area: a fine view of detail finer than the panorama's texels gives each texel the mean of the closed form over
  the texel (dense stratified quadrature, ``equirect_area_truth``), far better than point sampling.
* The eager (tiled) and captured-graph (dense) paths agree; masks; batch broadcasting; float64 ``gradcheck``;
  ONNX parity; errors; ``RandomPerspectiveView.inverse`` is this stitch.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

import torchenv.nn.stitch as stitch
from torchenv.augment import RandomPerspectiveView
from torchenv.core.geometry import equirect_dirs
from torchenv.nn.perspective import equirect_to_perspective, perspective_cameras
from torchenv.nn.stitch import PerspectiveToEquirect, perspective_to_equirect
from torchenv.testing.reference import equirect_area_truth, psnr, smooth_env

F64 = torch.float64
# Six cube-like views and two tilted ones: every direction lies inside at least one view's border.
_YAW = (0.0, 90.0, 180.0, 270.0, 0.0, 0.0, 45.0, 225.0)
_PITCH = (0.0, 0.0, 0.0, 0.0, 90.0, -90.0, 35.0, -35.0)
_ROLL = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0, -10.0)


def _rig(n: int = 8, dtype=torch.float32) -> tuple[Tensor, Tensor, Tensor]:
    return tuple(torch.tensor(v[:n], dtype=dtype) for v in (_YAW, _PITCH, _ROLL))


def _env(height: int, dtype=torch.float32) -> Tensor:
    return smooth_env(equirect_dirs(height, dtype=F64)).permute(2, 0, 1).unsqueeze(0).to(dtype)


def _feathers(K: Tensor, r_wc: Tensor, size: tuple[int, int], height: int) -> Tensor:
    """The documented feather ``(1 - |2 s - 1|) (1 - |2 t - 1|)`` of every view at every texel ``(N, H, 2H)``."""
    h, w = size
    q = equirect_dirs(height, dtype=F64).view(-1, 3) @ (K.double() @ r_wc.double()).transpose(1, 2)  # (N, HW, 3)
    z = q[..., 2]
    s = (q[..., 0] / z.clamp_min(1e-12) + 0.5) / w
    t = (q[..., 1] / z.clamp_min(1e-12) + 0.5) / h
    f = (1 - (2 * s - 1).abs()).clamp_min(0) * (1 - (2 * t - 1).abs()).clamp_min(0) * (z > 0)
    return f.view(-1, height, 2 * height)


def test_round_trip_of_a_smooth_map_is_seamless():
    height, size, fov = 64, (64, 64), 100.0
    env = _env(height)
    rig = _rig()
    views = equirect_to_perspective(env, rig, fov, size)  # (8, 3, h, w)
    K, r_wc = perspective_cameras(rig, fov, size)
    equi, weight = perspective_to_equirect(views[None], K[None], r_wc[None], height)
    assert equi.shape == (1, 3, height, 2 * height) and weight.shape == (1, 1, height, 2 * height)
    assert bool((weight > 0).all())  # every texel covered
    assert psnr(equi, env) >= 40.0
    # the weight is the sum of the documented feathers
    feathers = _feathers(K, r_wc, size, height)
    assert torch.allclose(weight[0, 0].double(), feathers.sum(0), rtol=0, atol=2e-3)
    # no seam: the error on texels near some view's border (feather < 0.1, but > 0) as elsewhere
    border = ((feathers > 0) & (feathers < 0.1)).any(0)
    assert 0.05 < border.float().mean() < 0.95
    err = (equi - env).double().pow(2).mean(1)[0]
    gap = 10 * math.log10(float(err[border].mean()) / float(err[~border].mean()))
    assert gap <= 1.0, gap


def test_views_finer_than_the_panorama_average_their_pixels():
    # Detail at 120 rad^-1 (a period of 3 degrees): about the panorama's 2.8-degree texels, 17 view pixels.
    axis = torch.nn.functional.normalize(torch.tensor([0.2, 0.3, -1.0], dtype=F64), dim=0)

    def detail(d: Tensor) -> Tensor:
        return (0.5 + 0.4 * torch.sin(120 * (d @ axis.to(d.dtype)))).unsqueeze(-1)

    def area_truth(height: int, n: int = 16) -> Tensor:
        """Each texel's mean of ``detail`` over ``n x n`` strata, equal in solid angle (uniform in longitude and in
        cos colatitude: ``equirect_area_truth``), evaluated separably: ``axis . d`` is
        ``sin(th) (ax cos(ph) + az sin(ph)) + ay cos(th)``."""
        c = torch.cos(torch.arange(height + 1, dtype=F64) * (math.pi / height))
        cz = (c[:-1].view(-1, 1) + (c[1:] - c[:-1]).view(-1, 1) * (torch.arange(n, dtype=F64) + 0.5) / n).reshape(-1)
        ph = (torch.arange(2 * height * n, dtype=F64) + 0.5) * (math.pi / (height * n))
        sz = (1 - cz * cz).clamp_min(0).sqrt()
        dot = sz.view(-1, 1) * (axis[0] * ph.cos() + axis[2] * ph.sin()).view(1, -1) + axis[1] * cz.view(-1, 1)
        vals = 0.5 + 0.4 * torch.sin(120 * dot)
        return vals.view(height, n, 2 * height, n).mean((1, 3)).float()

    height = 64
    rig = (torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([0.0]))
    K, r_wc = perspective_cameras(rig, 90.0, (512, 512))
    rays = torch.linalg.inv(K.double() @ r_wc.double())[0]
    pix = torch.stack(torch.meshgrid(torch.arange(512, dtype=F64), torch.arange(512, dtype=F64), indexing="xy")
                      + (torch.ones(512, 512, dtype=F64),), -1)
    view = detail(torch.nn.functional.normalize(pix @ rays.T, dim=-1)).permute(2, 0, 1).float()  # (1, h, w)
    equi, weight = perspective_to_equirect(view[None, None], K[None], r_wc[None], height)
    assert torch.allclose(area_truth(8), equirect_area_truth(detail, 8, 16)[0, 0].float(), rtol=0, atol=1e-5)
    truth = area_truth(height)[None, None]
    inside = (_feathers(K, r_wc, (512, 512), height)[0] > 0.3)
    ours = psnr(equi[0, 0], truth[0, 0], inside)
    # point sampling: the view's bilinear lookup at the texel centres
    q = equirect_dirs(height, dtype=F64).view(-1, 3) @ (K.double() @ r_wc.double())[0].T
    grid = torch.stack([(2 * q[:, 0] / q[:, 2] + 1) / 512 - 1, (2 * q[:, 1] / q[:, 2] + 1) / 512 - 1], -1)
    point = torch.nn.functional.grid_sample(view[None], grid.view(1, height, 2 * height, 2).float(),
                                            align_corners=False)
    assert ours >= psnr(point[0, 0], truth[0, 0], inside) + 6.0
    assert ours >= 24.0


def test_tiled_and_dense_paths_agree(monkeypatch):
    g = torch.Generator().manual_seed(1)
    rig = _rig(7)
    views = torch.rand(2, 7, 2, 24, 20, generator=g)
    K, r_wc = perspective_cameras(rig, 120.0, (24, 20))
    K = K * torch.tensor([[1.1, 1, 1], [1, 1, 1], [1, 1, 1]])  # non-square pixels
    mask = torch.rand(2, 7, 1, 24, 20, generator=g) > 0.8
    tiled = perspective_to_equirect(views, K[None], r_wc[None], 40, mask)
    monkeypatch.setattr(stitch, "capturing_graph", lambda: True)
    dense = perspective_to_equirect(views, K[None], r_wc[None], 40, mask)
    # the sums agree to float rounding (their ratio only where the weight is not tiny)
    assert torch.allclose(tiled[1], dense[1], rtol=0, atol=1e-5)
    assert torch.allclose(tiled[0] * tiled[1], dense[0] * dense[1], rtol=0, atol=1e-5)
    assert torch.allclose(tiled[0], dense[0], rtol=0, atol=1e-3) and (tiled[1] > 0.5).float().mean() > 0.3


def test_masks_drop_pixels_and_nan_stays_out():
    height, size = 32, (32, 32)
    env = _env(height)
    rig = _rig(6)
    views = equirect_to_perspective(env, rig, 100.0, size)[None]
    K, r_wc = perspective_cameras(rig, 100.0, size)
    K, r_wc = K[None], r_wc[None]
    mask = torch.zeros(1, 6, 1, *size, dtype=torch.bool)
    mask[0, 0] = True  # all of view 0 invalid: as if it were not there
    full = perspective_to_equirect(views, K, r_wc, height, mask)
    without = perspective_to_equirect(views[:, 1:], K[:, 1:], r_wc[:, 1:], height)
    for a, b in zip(full, without, strict=True):
        assert torch.allclose(a, b, rtol=0, atol=1e-6)
    # NaN in masked pixels never reaches the panorama; a float mask of 0 is no mask
    bad = views.clone()
    half = torch.zeros_like(mask)
    half[0, 2, :, :, :16] = True
    bad[half.expand_as(bad)] = math.nan
    equi, weight = perspective_to_equirect(bad, K, r_wc, height, half.float())
    assert torch.isfinite(equi).all() and torch.isfinite(weight).all()
    assert psnr(equi, env, weight > 0) >= 35.0
    plain = perspective_to_equirect(views, K, r_wc, height)
    zero = perspective_to_equirect(views, K, r_wc, height, torch.zeros(1, 6, 1, *size))
    assert torch.allclose(plain[0], zero[0], rtol=0, atol=1e-6)


def test_batches_broadcast():
    g = torch.Generator().manual_seed(2)
    rig = _rig(6)
    K, r_wc = perspective_cameras(rig, 100.0, (16, 16))
    views = torch.rand(3, 6, 2, 16, 16, generator=g)
    out, weight = perspective_to_equirect(views, K[None], r_wc[None], 16)  # one rig for the batch
    assert out.shape == (3, 2, 16, 32) and weight.shape == (3, 1, 16, 32)
    for k in range(3):
        one = perspective_to_equirect(views[k : k + 1], K[None], r_wc[None], 16)[0]
        assert torch.allclose(out[k : k + 1], one, rtol=0, atol=1e-6)
    rigs = torch.stack([r_wc, r_wc.flip(0)])
    two = perspective_to_equirect(views[:1], K.expand(2, -1, -1, -1), rigs, 16)[0]  # one set of views, two rigs
    assert torch.allclose(two[0], out[0], rtol=0, atol=1e-6)
    assert perspective_to_equirect(views[:0], K[None], r_wc[None], 16)[0].shape == (0, 2, 16, 32)


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(3)
    rig = _rig(2, F64)
    K, r_wc = perspective_cameras(rig, 110.0, (5, 6))
    views = torch.rand(1, 2, 1, 5, 6, generator=g, dtype=F64, requires_grad=True)
    focal = K[:, :2, :].clone().requires_grad_()  # the free rows of K (fx, s, cx; 0, fy, cy)
    r = r_wc[None].clone().requires_grad_()

    def fn(v: Tensor, f: Tensor, r_: Tensor) -> tuple[Tensor, Tensor]:
        k = torch.cat([f, K[:, 2:]], 1) * torch.tensor([[1.0, 1, 1], [0, 1, 1], [1, 1, 1]], dtype=F64)
        return perspective_to_equirect(v, k[None], r_, 6)

    assert torch.autograd.gradcheck(fn, (views, focal, r), fast_mode=True)


def test_onnx_parity(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    g = torch.Generator().manual_seed(4)
    module = PerspectiveToEquirect(16)
    rig = _rig(6)
    K, r_wc = perspective_cameras(rig, 100.0, (16, 16))
    args = (torch.rand(2, 6, 3, 16, 16, generator=g), K[None].expand(2, -1, -1, -1).contiguous(),
            r_wc[None].expand(2, -1, -1, -1).contiguous())
    path = export_onnx(module, args, tmp_path / "p2e.onnx")
    other = _rig(8)[0][2:], _rig(8)[1][2:] + 10, _rig(8)[2][2:]
    K2, r2 = perspective_cameras(other, 110.0, (16, 16))
    args2 = (torch.rand(2, 6, 3, 16, 16, generator=g), K2[None].expand(2, -1, -1, -1).contiguous(),
             r2[None].expand(2, -1, -1, -1).contiguous())
    got = run_onnx(path, *args2)
    want = module(*args2)
    for a, b in zip(got, want, strict=True):
        assert a.shape == tuple(b.shape) and abs(a - b.numpy()).max() <= 1e-4


def test_random_perspective_view_inverse_is_the_stitch():
    pano = _env(32).expand(2, -1, -1, -1).contiguous()
    aug = RandomPerspectiveView((48, 64), fov=90.0)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        views = aug(pano)
    K, r_wc = aug.camera()
    back = aug.inverse(views)
    want, weight = perspective_to_equirect(views[:, None], K[:, None], r_wc[:, None], 32)
    assert torch.allclose(back, want, rtol=0, atol=1e-5)
    assert psnr(back, pano, (weight > 0).expand_as(back)) >= 30.0


# --------------------------------------------------------------------------------------------- errors

_V = torch.rand(2, 3, 1, 4, 4)
_K = torch.tensor([[2.0, 0, 1.5], [0, 2, 1.5], [0, 0, 1]]).expand(2, 3, 3, 3)
_R = torch.eye(3).expand(2, 3, 3, 3)

ERRORS = {
    "views shape": (lambda: perspective_to_equirect(_V[0], _K, _R, 8), r"views must be \(B, N, C, h, w\), got shape "
                    r"\(3, 1, 4, 4\)"),
    "N of K": (lambda: perspective_to_equirect(_V, _K[:, :2], _R, 8),
               r"K must be \(B, N, 3, 3\) = \(2, 3, 3, 3\) like the views \(or a batch of 1\), got shape "
               r"\(2, 2, 3, 3\)"),
    "N of R": (lambda: perspective_to_equirect(_V, _K, _R[:, :1], 8), r"R_wc must be \(B, N, 3, 3\) = \(2, 3, 3, 3\)"),
    "B": (lambda: perspective_to_equirect(_V, torch.cat([_K, _K[:1]]), _R, 8),
          r"batch sizes must match or be 1 \(they broadcast\), got views 2, K 3, R_wc 2"),
    "not a rotation": (lambda: perspective_to_equirect(_V, _K, 1.5 * _R, 8),
                       r"R_wc must hold rotation matrices \(orthonormal, determinant \+1\)"),
    "K last row": (lambda: perspective_to_equirect(_V, _K + 0.5, _R, 8), r"its last row must be \(0, 0, 1\)"),
    "K focal": (lambda: perspective_to_equirect(_V, _K * torch.tensor([-1.0, 1, 1]).view(3, 1), _R, 8),
                r"K must be finite pinhole intrinsics: K\[0, 0\] \(view 0\) has fx = K\[0, 0\] = -\d.*, expected a "
                r"finite number > 0"),
    "mask": (lambda: perspective_to_equirect(_V, _K, _R, 8, torch.zeros(2, 3, 2, 4, 4)),
             r"mask must be \(B, N, 1, h, w\) = \(2, 3, 1, 4, 4\)"),
    "height": (lambda: PerspectiveToEquirect(0), "height must be an int >= 1, got 0"),
}


@pytest.mark.parametrize("case", ERRORS)
def test_errors_name_what_was_expected(case):
    call, match = ERRORS[case]
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    rig = _rig(6)
    K, r_wc = perspective_cameras(rig, 100.0, (16, 16))
    views = torch.rand(1, 6, 3, 16, 16)
    cpu = perspective_to_equirect(views, K[None], r_wc[None], 16)
    gpu = perspective_to_equirect(views.cuda(), K[None].cuda(), r_wc[None].cuda(), 16)
    for a, b in zip(cpu, gpu, strict=True):
        assert torch.allclose(b.cpu(), a, rtol=0, atol=1e-5)


def _bad_entry(i: int, j: int, value: float) -> Tensor:
    k = _K.clone()
    k[1, 2, i, j] = value  # batch 1, view 2: the error must name it
    return k


BAD_INTRINSICS = {
    "NaN cx": ((0, 2, math.nan), r"K\[1, 2\] \(view 2\) has cx = K\[0, 2\] = nan, expected a finite number$"),
    "NaN cy": ((1, 2, math.nan), r"K\[1, 2\] \(view 2\) has cy = K\[1, 2\] = nan, expected a finite number$"),
    "inf fx": ((0, 0, math.inf), r"K\[1, 2\] \(view 2\) has fx = K\[0, 0\] = inf, expected a finite number > 0"),
    "NaN fy": ((1, 1, math.nan), r"K\[1, 2\] \(view 2\) has fy = K\[1, 1\] = nan, expected a finite number > 0"),
    "NaN skew": ((0, 1, math.nan), r"K\[1, 2\] \(view 2\) has the skew s = K\[0, 1\] = nan, expected a finite"),
    "inf skew": ((0, 1, -math.inf), r"K\[1, 2\] \(view 2\) has the skew s = K\[0, 1\] = -inf, expected a finite"),
    "NaN last row": ((2, 2, math.nan), r"its last row must be \(0, 0, 1\) and K\[1, 0\] zero; K\[1, 2\] \(view 2\)"),
}


@pytest.mark.parametrize("case", BAD_INTRINSICS)
def test_nonfinite_intrinsics_are_refused_naming_the_view(case):
    """A NaN or infinite entry of K made its view contribute nothing, silently: now an error naming it."""
    (i, j, value), match = BAD_INTRINSICS[case]
    with pytest.raises(ValueError, match=match):
        perspective_to_equirect(_V, _bad_entry(i, j, value), _R, 8)
    with pytest.raises(ValueError, match=match):
        PerspectiveToEquirect(8)(_V, _bad_entry(i, j, value), _R)


@pytest.mark.parametrize("value", [math.nan, math.inf, -0.5, 1.5])
def test_float_mask_outside_0_1_is_refused_naming_the_view(value):
    """One NaN pixel of a float mask made the whole footprint of its view NaN (237 texels): refused, with the
    view and the expected range; values in [0, 1] (both ends included) are accepted and stay finite."""
    mask = torch.zeros(2, 3, 1, 4, 4)
    mask[1, 2, 0, 1, 3] = value
    n_nan = 1 if math.isnan(value) else 0
    with pytest.raises(ValueError, match=rf"mask\[1, 2\] \(view 2\) has 1 values outside \[0, 1\] \(first: "
                                         rf"{value:g}; {n_nan} NaN\): expected values in \[0, 1\]"):
        perspective_to_equirect(_V, _K, _R, 8, mask)
    mask[1, 2, 0, 1, 3] = 1.0
    mask[0, 0, 0, 0, 0] = 0.25
    equi, weight = perspective_to_equirect(_V, _K, _R, 8, mask)
    assert torch.isfinite(equi).all() and torch.isfinite(weight).all()
