import math

import pytest
import torch

from torchenv.core.geometry import (
    cube_coords,
    cube_dirs,
    cube_texel_solid_angle,
    cube_to_dir,
    dir_to_cube,
    dir_to_lonlat,
    dir_to_uv,
    equirect_dirs,
    equirect_texel_solid_angle,
    equirect_uv,
    sanitize_dirs,
    uv_to_dir,
)


def test_hand_computed_uv():
    d = torch.tensor([[1.0, 0, 0], [0, 0, 1], [-1, 0, 0], [0, 0, -1], [0, 2, 0], [0, -3, 0], [1, 1, 0]])
    uv = dir_to_uv(d)
    expect = torch.tensor([[0, 0.5], [0.25, 0.5], [0.5, 0.5], [0.75, 0.5], [0, 0], [0, 1], [0, 0.25]])
    assert torch.allclose(uv, expect, atol=1e-7)


def test_seam_signed_zero_and_wrap():
    d = torch.tensor([[-1.0, 0.3, 0.0], [-1.0, 0.3, -0.0], [1.0, 0.0, -1e-30], [1.0, 0.0, 1e-30]])
    uv = dir_to_uv(d)
    assert uv[0, 0] == uv[1, 0] == 0.5
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] < 1).all()


def test_uv_round_trip_and_texel_centres():
    uv = equirect_uv(16, dtype=torch.float64)
    assert torch.allclose(uv[0, 0], torch.tensor([0.5 / 32, 0.5 / 16], dtype=torch.float64))
    assert torch.allclose(dir_to_uv(uv_to_dir(uv)), uv, atol=1e-12)
    d = equirect_dirs(16, dtype=torch.float64)
    assert d[0, :, 1].min() > d[1, :, 1].max()  # row 0 is at +Y


def test_zero_and_nan_directions_are_sanitised():
    d = torch.tensor([[0.0, 0, 0], [float("nan"), 1, 0], [float("inf"), 0, 0], [1, 2, 3]])
    safe, valid = sanitize_dirs(d)
    assert valid.tolist() == [False, False, False, True]
    assert torch.equal(safe[0], torch.tensor([0.0, 1, 0]))
    assert torch.isfinite(dir_to_uv(d)).all()
    face, st = dir_to_cube(d)
    assert face[:3].tolist() == [2, 2, 2] and torch.allclose(st[:3], torch.full((3, 2), 0.5))


def test_lonlat_gradients_finite_at_poles_seam_and_zero():
    d = torch.tensor(
        [[0.0, 1, 0], [0, -1, 0], [-1, 0, 0.0], [-1, 0, -0.0], [0, 0, 0]],
        dtype=torch.float64,
        requires_grad=True,
    )
    lon, colat = dir_to_lonlat(sanitize_dirs(d)[0])
    (lon.sum() + colat.sum()).backward()
    assert torch.isfinite(d.grad).all()


def test_lonlat_gradcheck_away_from_singularities():
    d = torch.tensor(
        [[0.3, 0.5, 0.7], [-0.6, -0.2, 0.1], [0.1, 0.9, -0.3]], dtype=torch.float64, requires_grad=True
    )
    assert torch.autograd.gradcheck(lambda v: torch.stack(dir_to_lonlat(v), -1), (d,))


@pytest.mark.parametrize(
    "d, face, s, t",
    [
        ((1.0, 0.5, 0.25), 0, 0.375, 0.25),  # +X: sc=-z, tc=-y
        ((-1.0, 0.5, 0.25), 1, 0.625, 0.25),  # -X: sc=+z, tc=-y
        ((0.5, 1.0, 0.25), 2, 0.75, 0.625),  # +Y: sc=+x, tc=+z
        ((0.5, -1.0, 0.25), 3, 0.75, 0.375),  # -Y: sc=+x, tc=-z
        ((0.5, 0.25, 1.0), 4, 0.75, 0.375),  # +Z: sc=+x, tc=-y
        ((0.5, 0.25, -1.0), 5, 0.25, 0.375),  # -Z: sc=-x, tc=-y
    ],
)
def test_gl_cube_table(d, face, s, t):
    f, st = dir_to_cube(torch.tensor([d]))
    assert f.item() == face
    assert torch.allclose(st[0], torch.tensor([s, t]))


def test_cube_round_trip():
    d = cube_dirs(8, dtype=torch.float64)
    f, s, t = cube_coords(d)
    assert torch.equal(f, torch.arange(6).view(6, 1, 1).expand(6, 8, 8))
    c = (torch.arange(8, dtype=torch.float64) + 0.5) / 8
    assert torch.allclose(s, c.view(1, 1, 8).expand(6, 8, 8)) and torch.allclose(
        t, c.view(1, 8, 1).expand(6, 8, 8)
    )
    back = cube_to_dir(f, torch.stack([s, t], -1))
    assert torch.allclose(back / back.norm(dim=-1, keepdim=True), d)


def test_solid_angles_sum_to_sphere():
    assert math.isclose(cube_texel_solid_angle(7).sum().item() * 6, 4 * math.pi, rel_tol=1e-12)
    assert math.isclose(equirect_texel_solid_angle(9).sum().item() * 18, 4 * math.pi, rel_tol=1e-12)
    w = cube_texel_solid_angle(64)
    assert w[32, 32] > 4 * w[0, 0]  # a corner texel covers much less than a centre one
    h = 64
    rows = equirect_texel_solid_angle(h)
    assert torch.allclose(
        rows,
        torch.sin((torch.arange(h, dtype=torch.float64) + 0.5) * math.pi / h)
        * (math.pi / h)
        * (2 * math.pi / (2 * h)),
        rtol=1e-3,
    )


def test_inference_and_autograd_paths_agree_on_edge_cases():
    # dir_to_lonlat skips its gradient guards when no gradient is wanted; both branches must give one answer.
    nan, inf = float("nan"), float("inf")
    d = torch.tensor(
        [
            [0.0, 1, 0],
            [-0.0, -2, -0.0],
            [0.0, 0, 0],
            [-0.0, -0.0, -0.0],
            [-1, 0, 0.0],
            [-1, 0, -0.0],
            [1, 0, -0.0],
            [-0.0, 0.5, 1],
            [nan, 0, 1],
            [inf, 0, 0],
            [1, -inf, 0],
            [0.3, -0.4, 0.5],
        ]
    )
    lon_fast, colat_fast = dir_to_lonlat(d)
    lon_safe, colat_safe = dir_to_lonlat(d.clone().requires_grad_(True))
    assert torch.equal(colat_fast, colat_safe.detach())
    same_lon = torch.isclose(lon_fast, lon_safe.detach()) | torch.isclose(
        (lon_fast - lon_safe.detach()).abs(), torch.tensor(2 * math.pi)
    )
    assert same_lon.all()
    assert colat_fast[[2, 3, 8, 9, 10]].eq(0).all()  # bad input looks up +Y
    assert colat_fast[1] == math.pi and lon_fast[4] == lon_fast[5] == math.pi


def test_package_exports_resolve():
    import torchenv

    for name in torchenv.__all__:
        assert getattr(torchenv, name) is not None, name
