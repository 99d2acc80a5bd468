"""Augmentations: rotation exactness and accuracy against closed forms, kornia integration, views, light."""

from __future__ import annotations

import math

import kornia.augmentation as K
import pytest
import torch
from torch import Tensor

from torchenv.augment import (
    EquirectRotation,
    RandomEnvironmentLighting,
    RandomEquirectRotation,
    RandomPerspectiveView,
    perspective_view,
    rotate_equirect,
    rotation_from_angles,
)
from torchenv.core.geometry import equirect_dirs
from torchenv.core.sampling import radial_sample
from torchenv.testing.reference import radial_bilinear_reference, smooth_env


def _angles(*rows: tuple[float, float, float], dtype=torch.float32) -> torch.Tensor:
    yaw, pitch, roll = torch.tensor(rows, dtype=dtype).unbind(1)
    return rotation_from_angles(yaw, pitch, roll)


# Rotations that move the poles onto the equator and the seam across the map: the hard cases.
HARD = ((30.0, 90.0, 0.0), (-120.0, 45.0, 170.0), (181.0, -90.0, 33.0), (7.0, 0.0, -90.0))


def _env(height: int, dtype=torch.float32) -> torch.Tensor:
    """``smooth_env`` at the texel centres: ``(1, 3, H, 2H)``."""
    return smooth_env(equirect_dirs(height, dtype=torch.float64)).permute(2, 0, 1)[None].to(dtype)


def _rotated_truth(height: int, rot: torch.Tensor) -> torch.Tensor:
    """``smooth_env(R^T d)`` at the texel centres: the exactly rotated environment ``(B, 3, H, 2H)``."""
    d = equirect_dirs(height, dtype=torch.float64).view(1, -1, 3) @ rot.double()  # rows (R^T d)^T
    return smooth_env(d).view(rot.shape[0], height, 2 * height, 3).permute(0, 3, 1, 2)


# ------------------------------------------------------------------------------------------ rotate_equirect


def test_rotation_matrices_follow_the_documented_convention():
    # Yaw: +X toward -Z (content moves to smaller u); pitch about +Z lifts the viewer's forward (-X) view up;
    # roll about +X takes up (+Y) toward +Z, i.e. to the viewer's left: counter-clockwise.
    r = _angles((90.0, 0.0, 0.0), (0.0, 90.0, 0.0), (0.0, 0.0, 90.0))
    assert torch.allclose(r[0] @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 0, -1]), atol=1e-6)
    assert torch.allclose(r[1].T @ torch.tensor([-1.0, 0, 0]), torch.tensor([0.0, 1, 0]), atol=1e-6)
    assert torch.allclose(r[2] @ torch.tensor([0.0, 1, 0]), torch.tensor([0.0, 0, 1]), atol=1e-6)
    r = _angles((37.0, -61.0, 23.0))[0]
    assert torch.allclose(r @ r.T, torch.eye(3), atol=1e-6) and torch.det(r) > 0


@pytest.mark.parametrize("sign", [1, -1])
def test_yaw_of_one_texel_is_a_roll_by_one_column(sign):
    x = torch.rand(2, 3, 32, 64, generator=torch.Generator().manual_seed(0))
    rot = _angles((sign * 360 / 64, 0.0, 0.0))
    # float32 grid coordinates round to about W * 6e-8 texels: 4e-6 here on values in [0, 1].
    assert (rotate_equirect(x, rot) - x.roll(-sign, -1)).abs().max() < 1e-5
    rot64 = _angles((sign * 360 / 64, 0.0, 0.0), dtype=torch.float64)
    assert (rotate_equirect(x.double(), rot64) - x.double().roll(-sign, -1)).abs().max() < 1e-12
    aug = RandomEquirectRotation(yaw=(sign * 5.625, sign * 5.625), p=1.0)
    assert (aug(x) - x.roll(-sign, -1)).abs().max() < 1e-5


def test_identity_reproduces_the_input_exactly():
    x = torch.rand(3, 2, 16, 32, generator=torch.Generator().manual_seed(0))
    for mode in ("bilinear", "nearest", "area"):
        assert torch.equal(rotate_equirect(x, torch.eye(3), mode), x)
    assert torch.equal(RandomEquirectRotation(yaw=0.0, p=1.0)(x), x)
    rot = _angles((0.0, 0.0, 0.0), (10.0, 20.0, 30.0), (0.0, 0.0, 0.0))
    out = rotate_equirect(x, rot)
    assert torch.equal(out[0], x[0]) and torch.equal(out[2], x[2]) and not torch.equal(out[1], x[1])
    assert torch.equal(out[1:2], rotate_equirect(x[1:2], rot[1:2]))


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_rotation_is_radial_sample_along_rotated_directions(mode):
    x = torch.rand(6, 3, 16, 32, generator=torch.Generator().manual_seed(0))
    rot = _angles(*HARD, (33.3, 0.0, 0.0), (-100.0, 0.0, 0.0))  # and two about +Y alone: shifted columns
    dirs = (equirect_dirs(16).view(1, -1, 3) @ rot).view(6, 16, 32, 3)
    out = rotate_equirect(x, rot, mode)
    assert (out - radial_sample(x, dirs, mode)).abs().max() < 1e-4
    if mode == "bilinear":  # and an independent reference (explicit index math, float64)
        ref = torch.stack([radial_bilinear_reference(x[b], dirs[b].reshape(-1, 3)) for b in range(6)])
        assert (out.double() - ref.view(6, 3, 16, 32)).abs().max() < 1e-4
    assert torch.equal(out[4:], rotate_equirect(x[4:], rot[4:], mode))  # the same alone as in a mixed batch


@pytest.mark.parametrize("mode", ["bilinear", "nearest", "area"])
def test_fast_and_graph_paths_agree(mode):
    # Eagerly, rotations about +Y alone shift columns; with gradients to R every rotation takes the grid path.
    g = torch.Generator().manual_seed(1)
    x = torch.rand(4, 2, 32, 64, generator=g)
    # and rotations about +Y alone, which have a grid of their own
    rot = torch.cat([_angles(*HARD), rotation_from_angles(*(torch.rand(3, 2, generator=g) * 360 - 180)),
                     _angles((33.3, 0.0, 0.0), (-170.0, 0.0, 0.0))])
    x = x.repeat(2, 1, 1, 1)
    fast, graph = rotate_equirect(x, rot, mode), rotate_equirect(x, rot.clone().requires_grad_(), mode)
    assert (fast - graph).abs().max() < 2e-5


def test_same_result_on_one_thread_under_no_grad_and_inference_mode():
    # The result does not depend on the thread count or the grad mode.
    x = torch.rand(3, 2, 32, 64, generator=torch.Generator().manual_seed(2))
    rot = _angles(*HARD[:3])
    ref = rotate_equirect(x, rot)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = rotate_equirect(x, rot)
    finally:
        torch.set_num_threads(threads)
    with torch.no_grad():
        no_grad = rotate_equirect(x, rot)
    with torch.inference_mode():
        inference = rotate_equirect(x, rot, "area")
    assert torch.equal(single, ref) and torch.equal(no_grad, ref)
    assert torch.allclose(inference, rotate_equirect(x, rot, "area"))


def test_rotation_matches_an_analytically_rotated_environment():
    rot = _angles((37.0, -61.0, 23.0), *HARD)
    errors = []
    for h in (32, 64, 128):
        out = rotate_equirect(_env(h).expand(5, -1, -1, -1), rot)
        err = (out.double() - _rotated_truth(h, rot)).abs().max()
        # Bilinear reconstruction of a smooth map: O(texel^2); about 0.6 (pi / H)^2 for this environment.
        assert err < (math.pi / h) ** 2, (h, err)
        errors.append(float(err))
    assert errors[1] < errors[0] / 3 and errors[2] < errors[1] / 3, errors


def test_inverse_round_trip_is_small_and_falls_with_resolution():
    g = torch.Generator().manual_seed(0)
    rot = torch.cat([_angles(*HARD), rotation_from_angles(*(torch.rand(3, 4, generator=g) * 360 - 180))])
    errors = []
    for h in (32, 64, 128):
        env = _env(h).expand(8, -1, -1, -1)
        back = rotate_equirect(rotate_equirect(env, rot), rot.transpose(1, 2))
        errors.append(float((back - env).abs().mean()))
        assert (back - env).abs().max() < 2 * (math.pi / h) ** 2
    assert errors[1] < errors[0] / 3 and errors[2] < errors[1] / 3, errors


def test_area_mode_averages_detail_that_bilinear_aliases():
    # Alternating columns: a pattern that is fine only near the poles. Pitch 90 brings a pole to the output's
    # equator, where an output texel spans many input columns: their mean is 0, point samples are not.
    h = 32
    x = (torch.arange(2 * h) % 2 * 2 - 1.0).expand(1, 1, h, 2 * h)
    rot = _angles((0.0, 90.0, 0.0))
    pole_at = (h // 2 - 2, h // 2 + 2)  # rows around the output's equator, near the rotated pole (u = 0.5)
    def near_pole(out: torch.Tensor) -> torch.Tensor:
        return out[..., pole_at[0]:pole_at[1], h - 4:h + 4].abs().mean()
    bilinear, area = rotate_equirect(x, rot), rotate_equirect(x, rot, "area", 4)
    assert near_pole(area) < 0.5 * near_pole(bilinear)
    # and on a smooth map area is the solid-angle mean: close to the point values
    env = _env(64)
    assert (rotate_equirect(env, rot, "area") - rotate_equirect(env, rot)).abs().max() < 0.01


def test_gradients_flow_to_the_input_and_the_rotation():
    torch.manual_seed(0)
    x = torch.rand(3, 3, 8, 16, dtype=torch.float64, requires_grad=True)
    rot = _angles((30.0, 20.0, 10.0), (-100.0, 80.0, 0.0), (40.0, 0.0, 0.0), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: rotate_equirect(t, rot), (x,))
    x32 = x.detach().float().requires_grad_()
    aug = RandomEquirectRotation(yaw=180.0, pitch=45.0, p=1.0)
    aug(x32).square().sum().backward()
    assert torch.isfinite(x32.grad).all() and x32.grad.abs().sum() > 0
    r = rot.clone().requires_grad_()
    rotate_equirect(x.detach(), r).sum().backward()
    assert torch.isfinite(r.grad).all() and r.grad.abs().sum() > 0


def test_checks_name_what_was_expected():
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\).*\(1, 3, 16, 16\)"):
        rotate_equirect(torch.rand(1, 3, 16, 16), torch.eye(3))
    with pytest.raises(ValueError, match=r"rotation must be .*got \(2, 4, 4\)"):
        rotate_equirect(torch.rand(2, 3, 8, 16), torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match="mode must be one of"):
        rotate_equirect(torch.rand(1, 3, 8, 16), torch.eye(3), "bicubic")
    with pytest.raises(ValueError, match="resample must be one of"):
        RandomEquirectRotation(resample="bicubic")
    with pytest.raises(ValueError, match="out of bounds"):
        RandomEquirectRotation(yaw=400.0)


# ----------------------------------------------------------------------------------------- kornia behaviour


def test_params_replay_seeded_determinism_and_transform_matrix():
    x = _env(16).expand(4, -1, -1, -1)
    aug = RandomEquirectRotation(yaw=180.0, pitch=30.0, roll=30.0, p=1.0)
    torch.manual_seed(3)
    out = aug(x)
    assert torch.equal(aug(x, params=aug._params), out)
    torch.manual_seed(3)
    assert torch.equal(aug(x), out)
    p = aug._params
    assert torch.allclose(aug.transform_matrix, rotation_from_angles(p["yaw"], p["pitch"], p["roll"]))


def test_same_on_batch_and_p():
    x = _env(16).expand(6, -1, -1, -1)
    aug = RandomEquirectRotation(yaw=180.0, pitch=30.0, same_on_batch=True, p=1.0)
    out = aug(x)
    assert (aug._params["yaw"] == aug._params["yaw"][0]).all()
    assert torch.equal(out, out[:1].expand_as(out))
    # one rotation for the batch: one grid, shared; the same as rotating each map alone
    y = torch.rand(4, 3, 16, 32)
    out = aug(y)
    rot = aug.transform_matrix
    assert (out - torch.cat([rotate_equirect(y[i:i + 1], rot[i:i + 1]) for i in range(4)])).abs().max() < 1e-6
    assert torch.equal(RandomEquirectRotation(yaw=180.0, p=0.0)(x), x)
    torch.manual_seed(0)  # a draw that skips rows 1 and 5
    aug = RandomEquirectRotation(yaw=90.0, p=0.5)
    out = aug(x)
    skipped = aug._params["batch_prob"] < 0.5
    assert skipped.tolist() == [False, True, False, False, False, True]
    assert torch.equal(out[skipped], x[skipped]) and not torch.equal(out[~skipped], x[~skipped])
    assert torch.equal(aug.transform_matrix[skipped], torch.eye(3).expand(2, 3, 3))
    back = aug.inverse(out)
    assert torch.equal(back[skipped], x[skipped]) and (back - x).abs().max() < 0.02


def test_composes_and_inverts_in_augmentation_sequential():
    torch.manual_seed(0)
    x = _env(32).expand(3, -1, -1, -1).contiguous()
    mask = (x[:, :1] > 1.1).float()
    seq = K.AugmentationSequential(
        K.ColorJitter(0.1, 0.1, 0.1, p=1.0),
        RandomEquirectRotation(yaw=180.0, pitch=20.0, roll=10.0, p=1.0),
        K.RandomHorizontalFlip(p=1.0),
        data_keys=["input", "mask"],
    )
    out, out_mask = seq(x, mask)
    assert out.shape == x.shape and set(out_mask.unique().tolist()) <= {0.0, 1.0}  # masks: nearest
    rot = seq[1].transform_matrix
    jittered = seq[0](x, params=seq._params[0].data)
    assert torch.allclose(out, rotate_equirect(jittered, rot).flip(-1), atol=1e-6)
    assert torch.equal(out_mask, rotate_equirect(mask, rot, "nearest").flip(-1))
    # inverse undoes the flip and the rotation, not the colour jitter
    back, back_mask = seq.inverse(out, out_mask)
    assert (back - jittered).abs().mean() < 2e-3 and (back_mask != mask).float().mean() < 0.05
    assert torch.equal(seq(x, mask, params=seq._params)[0], out)


def test_refuses_boxes_and_keypoints_clearly():
    x = torch.rand(2, 3, 16, 32)
    boxes = K.AugmentationSequential(RandomEquirectRotation(p=1.0), data_keys=["input", "bbox_xyxy"])
    with pytest.raises(NotImplementedError, match="3-D rotation.*not a pixel homography"):
        boxes(x, torch.tensor([[[1.0, 1.0, 5.0, 5.0]]]).expand(2, 1, 4))
    points = K.AugmentationSequential(RandomEquirectRotation(p=1.0), data_keys=["input", "keypoints"])
    with pytest.raises(NotImplementedError, match="Keypoints cannot follow a panorama rotation"):
        points(x, torch.tensor([[[1.0, 1.0]]]).expand(2, 1, 2))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_cuda_matches_cpu():
    torch.manual_seed(0)
    x = torch.rand(3, 3, 32, 64)
    aug = RandomEquirectRotation(yaw=180.0, pitch=40.0, roll=20.0, p=1.0)
    out = aug(x)
    out_cuda = aug(x.cuda(), params=aug._params)
    assert out_cuda.is_cuda and (out_cuda.cpu() - out).abs().max() < 1e-4
    for mode in ("nearest", "area"):
        assert (rotate_equirect(x.cuda(), aug.transform_matrix.cuda(), mode).cpu()
                - rotate_equirect(x, aug.transform_matrix, mode)).abs().max() < 1e-4
    xg = x.cuda().requires_grad_()
    aug(xg, params=aug._params).sum().backward()
    assert torch.isfinite(xg.grad).all()


def test_onnx_export_of_a_fixed_rotation_matches_onnxruntime(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    g = torch.Generator().manual_seed(0)
    rot = _angles((30.0, 60.0, -20.0), (-150.0, 90.0, 45.0))
    x = torch.rand(2, 3, 16, 32, generator=g)
    for mode in ("bilinear", "area"):
        module = EquirectRotation(rot, mode, area_samples=2)
        path = export_onnx(module, (x,), tmp_path / f"rot_{mode}.onnx")
        y = torch.rand(2, 3, 16, 32, generator=g)  # other values than the example's
        got = torch.from_numpy(run_onnx(path, y)[0])
        assert (got - module(y)).abs().max() <= 1e-4


# --------------------------------------------------------------------------------------------- views


def test_perspective_view_is_the_centre_of_the_rotated_panorama():
    env = _env(64, torch.float64)
    rot = _angles((40.0, 25.0, 15.0), (-90.0, -60.0, 0.0), dtype=torch.float64)
    views, intr, r_wc = perspective_view(env.expand(2, -1, -1, -1), rot, torch.tensor([90.0, 60.0]), (31, 41))
    # camera conventions: rows of R_wc are right, down, forward; K is OpenCV with centred principal point
    assert torch.allclose(r_wc @ r_wc.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert torch.allclose(intr[:, 0, 2], torch.tensor(20.0, dtype=torch.float64)) and intr[0, 1, 2] == 15
    assert torch.allclose(intr[:, 0, 0], 20.5 / torch.tan(torch.deg2rad(torch.tensor([45.0, 30.0]))).double())
    forward = r_wc[:, 2]  # the centre pixel looks along the camera's +z
    assert torch.allclose(forward, (rot.transpose(1, 2) @ torch.tensor([-1.0, 0, 0]).double()))
    # each pixel shows smooth_env along its ray; pixel (x, y) of direction d is (K R_wc d) / z
    d = torch.nn.functional.normalize(torch.randn(2, 50, 3, dtype=torch.float64), dim=-1)
    d = torch.where((d @ forward.unsqueeze(-1)) > 0.9, d, forward.unsqueeze(1).expand_as(d))
    p = d @ (intr @ r_wc).transpose(1, 2)
    px, py = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    inside = (px > 0) & (px < 40) & (py > 0) & (py < 30)
    grid = torch.stack([(2 * px + 1) / 41 - 1, (2 * py + 1) / 31 - 1], -1).unsqueeze(1)
    got = torch.nn.functional.grid_sample(views, grid, align_corners=False)
    want = smooth_env(d).permute(0, 2, 1)
    assert ((got[:, :, 0] - want).abs().amax(1) * inside).max() < 5e-3
    # the centre pixel is the centre texel direction of the rotated panorama
    assert torch.allclose(views[:, :, 15, 20], smooth_env(forward), atol=1e-3)


def test_random_perspective_view_params_camera_and_composition():
    torch.manual_seed(0)
    pano = _env(32).expand(64, -1, -1, -1).contiguous()
    aug = RandomPerspectiveView((12, 16), fov=(50.0, 100.0), roll=10.0)
    views = aug(pano)
    assert views.shape == (64, 3, 12, 16)
    p = aug._params
    assert ((p["fov"] >= 50) & (p["fov"] <= 100)).all() and (p["roll"].abs() <= 10).all()
    assert p["pitch"].abs().max() <= 90 and abs(float(torch.sin(torch.deg2rad(p["pitch"])).mean())) < 0.2
    intr, r_wc = aug.camera()
    assert torch.equal(intr, p["intrinsics"]) and torch.allclose(r_wc, p["rotation"])
    assert torch.equal(aug(pano, params=p), views)
    with_camera = RandomPerspectiveView((12, 16), return_camera=True)(pano[:2])
    assert len(with_camera) == 3 and with_camera[1].shape == (2, 3, 3)
    seq = K.AugmentationSequential(RandomPerspectiveView((12, 16)), K.ColorJitter(0.1, p=1.0))
    assert seq(pano[:4]).shape == (4, 3, 12, 16)
    # inverse projects the views back onto the panorama (zeros outside them)
    aug = RandomPerspectiveView((48, 64), fov=90.0)
    views = aug(pano[:2])
    back = aug.inverse(views)
    seen = aug.inverse(torch.ones_like(views))[:, 0] > 0.999  # well inside the views (bilinear taps)
    assert back.shape == (2, 3, 32, 64) and 0.05 < seen.float().mean() < 0.5
    assert ((back - pano[:2]).abs().amax(1) * seen).max() < 0.05
    with pytest.raises(NotImplementedError, match="Boxes"):
        K.AugmentationSequential(RandomPerspectiveView((8, 8)), data_keys=["input", "bbox_xyxy"])(
            pano[:1], torch.tensor([[[1.0, 1.0, 5.0, 5.0]]]))


# --------------------------------------------------------------------------------------------- lighting


def test_environment_lighting_is_the_rotated_mirror_lookup():
    torch.manual_seed(0)
    bank = torch.cat([_env(64), 2 * _env(64)])
    light = RandomEnvironmentLighting(bank, yaw=180.0)
    normals = torch.nn.functional.normalize(torch.randn(5, 3, 6, 7), dim=1)
    normals[:, 2] = normals[:, 2].abs()  # facing the viewer
    mask = (torch.rand(5, 1, 6, 7) > 0.3).float()
    img, params = light(normals, mask)
    assert img.shape == (5, 3, 6, 7) and params["env_index"].dtype == torch.int64
    n = normals.permute(0, 2, 3, 1).double()
    view = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    r = view - 2 * (n * view).sum(-1, keepdim=True) * n
    zero = torch.zeros(5, dtype=torch.float64)
    rot = rotation_from_angles(params["yaw"].double(), zero, zero)
    d = (r.reshape(5, -1, 3) @ rot).view(5, 6, 7, 3)
    scale = (params["env_index"] + 1).double().view(5, 1, 1, 1)
    want = smooth_env(d).permute(0, 3, 1, 2) * scale * mask
    assert (img.double() - want).abs().max() < 5e-3
    assert torch.equal(light(normals, mask, params=params)[0], img)
    torch.manual_seed(1)
    a = light(normals, mask)[0]
    torch.manual_seed(1)
    assert torch.equal(light(normals, mask)[0], a)
    same = RandomEnvironmentLighting([bank[0], bank[1, :, :16, :32]], same_on_batch=True)
    _, p = same(normals, mask)
    assert (p["env_index"] == p["env_index"][0]).all() and (p["yaw"] == p["yaw"][0]).all()
    ng = normals.clone().requires_grad_()
    light(ng, mask)[0].sum().backward()
    assert torch.isfinite(ng.grad).all() and ng.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"mask must be \(5, 1, 6, 7\)"):
        light(normals, mask[:, :, :3])
    # a mip bias (pole-aware pyramids built once) blurs the reflections; the draw is the same
    blurred = RandomEnvironmentLighting(bank, lod="bias", bias=3.0)(normals, mask, params=params)[0]
    assert blurred.shape == img.shape and 0 < (blurred - img).abs().max() < 1.0
    fres = RandomEnvironmentLighting(bank, fresnel=True)(normals, mask, params=params)[0]
    assert ((fres - img).abs() * mask).max() > 0.1 and torch.equal(fres * (1 - mask), torch.zeros_like(fres))


def _reprojection_cos(views: Tensor, k: Tensor, r_wc: Tensor) -> Tensor:
    """Cosines ``(B, 3)`` between the direction map's values at three pixels of each view and the rays
    ``R_wc^T K^-1 (x, y, 1)`` of those pixels: 1 where the camera is the view's own."""
    pix = torch.tensor([[0.0, 0.0], [4.0, 4.0], [8.0, 2.0]])  # (x, y)
    rays = torch.cat([pix, torch.ones(3, 1)], 1) @ torch.linalg.inv(k).transpose(1, 2) @ r_wc  # (B, 3, 3)
    vals = views[:, :, pix[:, 1].long(), pix[:, 0].long()].transpose(1, 2)  # (B, 3 pixels, 3)
    return torch.nn.functional.cosine_similarity(vals, rays, dim=-1)


def test_random_perspective_view_cameras_belong_to_their_views_across_threads():
    """One module shared by 4 threads: each call's cameras reproject its own views (the camera was read from
    ``self._params`` after the forward, most often another thread's draw). The panorama holds its texel
    directions, so a view's pixel shows the ray it looks along, up to bilinear interpolation (a texel of
    2.8 degrees: cosines above 0.9995; another draw's camera is off by degrees to tens of degrees)."""
    import threading

    pano = equirect_dirs(64).permute(2, 0, 1).unsqueeze(0).expand(4, -1, -1, -1).contiguous()
    aug = RandomPerspectiveView((9, 9), fov=(60.0, 90.0), roll=30.0, return_camera=True, antialias=False)
    start, results, errors = threading.Barrier(4), [], []

    def work() -> None:
        try:
            start.wait()
            for _ in range(8):
                views, k, r_wc = aug(pano)
                back = aug.inverse(torch.ones_like(views), cameras=(k, r_wc), size=(32, 64))
                results.append((views, k, r_wc, back))  # one append per call: atomic
        except Exception as e:  # noqa: BLE001 (reported below)
            errors.append(e)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == 4 * 8
    dirs = equirect_dirs(32).view(-1, 3).T
    for views, k, r_wc, back in results:
        assert _reprojection_cos(views, k, r_wc).min() > 0.9995
        # the inverse used the cameras it was given: it covers the panorama where they look, nowhere behind
        axis_cos = (r_wc[:, 2:3] @ dirs).view(4, 32, 64)
        assert (back[:, 0][axis_cos > 0.99] > 0.5).all() and (back[:, 0][axis_cos < 0] == 0).all()


def test_random_perspective_view_inverse_with_cameras_matches_params_and_checks_them():
    torch.manual_seed(3)
    pano = _env(16).expand(2, -1, -1, -1).contiguous()
    for resample in ("bilinear", "nearest"):
        aug = RandomPerspectiveView((8, 8), fov=80.0, return_camera=True, resample=resample)
        views, k, r_wc = aug(pano)
        params = aug._params
        by_params = aug.inverse(views, params=params)
        by_cameras = aug.inverse(views, cameras=(k, r_wc), size=(16, 32))
        assert torch.allclose(by_cameras, by_params, atol=1e-5), resample
        with pytest.raises(ValueError, match=r"R_wc must hold rotation matrices"):
            aug.inverse(views, cameras=(k, 2 * r_wc), size=(16, 32))
        bad_k = k.clone()
        bad_k[1, 0, 2] = math.nan  # sample 1's cx
        with pytest.raises(ValueError, match=r"K\[1, 0\] \(view 0\) has cx = K\[0, 2\] = nan"):
            aug.inverse(views, cameras=(bad_k, r_wc), size=(16, 32))
    with pytest.raises(ValueError, match=r"size=\(H, 2H\), got \(16, 16\)"):
        aug.inverse(views, cameras=(k, r_wc), size=(16, 16))
    with pytest.raises(ValueError, match=r"each \(2, 3, 3\) like the views"):
        aug.inverse(views, cameras=(k[:1], r_wc[:1]), size=(16, 32))
    with pytest.raises(TypeError, match="cameras or params"):
        aug.inverse(views, params=params, cameras=(k, r_wc), size=(16, 32))
