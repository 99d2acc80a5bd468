import math

import pytest
import torch

from torchenv._kernels import native
from torchenv.core.geometry import cube_coords, cube_dirs, equirect_dirs
from torchenv.core.sampling import CubeSample, RadialSample, cube_atlas, cube_sample, radial_sample
from torchenv.testing import smooth_env


def _rand_dirs(b, h, w, dtype=torch.float32):
    return torch.randn(b, h, w, 3, dtype=dtype)


def test_smoke_shapes_and_channels():
    for c in (1, 3, 4, 7):
        out = radial_sample(torch.rand(2, c, 8, 16), _rand_dirs(2, 5, 6))
        assert out.shape == (2, c, 5, 6)
        out = cube_sample(torch.rand(2, 6, c, 4, 4), _rand_dirs(2, 5, 6))
        assert out.shape == (2, c, 5, 6)


def test_hand_computed_values():
    tex = torch.arange(8.0).view(1, 1, 2, 4)
    d = torch.tensor([[[[0.0, 0, 1], [0, 1, 0], [0, -1, 0]]]])
    out = radial_sample(tex, d)[0, 0, 0]
    # +Z: u = 0.25, v = 0.5, halfway between texels (0,0), (0,1), (1,0), (1,1).
    assert out[0].item() == pytest.approx((0 + 1 + 4 + 5) / 4)
    # The poles: the bilinear footprint crosses the pole, so with W = 4 it averages the whole first/last row.
    assert out[1].item() == pytest.approx(1.5)
    assert out[2].item() == pytest.approx(5.5)


def test_texel_centres_reproduce_the_map():
    tex = torch.rand(2, 3, 8, 16, dtype=torch.float64)
    d = equirect_dirs(8, dtype=torch.float64).expand(2, -1, -1, -1)
    for mode in ("bilinear", "nearest"):
        assert torch.allclose(radial_sample(tex, d, mode), tex, atol=1e-12)
    cube = torch.rand(2, 6, 3, 5, 5, dtype=torch.float64)
    cd = cube_dirs(5, dtype=torch.float64).reshape(1, 30, 5, 3)
    for mode in ("bilinear", "nearest"):
        out = cube_sample(cube, cd, mode).view(2, 3, 6, 5, 5).transpose(1, 2)
        assert torch.allclose(out, cube, atol=1e-12)


def test_seam_invariance_roll_half_turn():
    tex = torch.rand(1, 3, 32, 64)
    d = _rand_dirs(1, 40, 40)
    d[0, :4, :, 2] = 0.0  # exactly on the seam plane, both signs of zero
    d[0, 4:8, :, 2] = -0.0
    flipped = d * torch.tensor([-1.0, 1, -1])
    a = radial_sample(tex, d)
    b = radial_sample(torch.roll(tex, 32, -1), flipped)
    assert (a - b).abs().max() < 1e-5


def test_continuous_across_seam_and_pole():
    tex = torch.rand(1, 1, 16, 32, dtype=torch.float64)
    eps = 1e-9
    # across the seam (x < 0, z from -eps to +eps)
    d = torch.tensor([[[[-1.0, 0.2, -eps], [-1.0, 0.2, eps]]]], dtype=torch.float64)
    v = radial_sample(tex, d)[0, 0, 0]
    assert abs(v[0] - v[1]) < 1e-6
    # across the pole along the great circle x = 0
    d = torch.tensor(
        [[[[0.0, 1.0, -eps], [0.0, 1.0, eps]], [[eps, 1.0, 0], [-eps, 1.0, 0]]]], dtype=torch.float64
    )
    v = radial_sample(tex, d)[0, 0]
    assert abs(v[0, 0] - v[0, 1]) < 1e-6 and abs(v[1, 0] - v[1, 1]) < 1e-6


def test_path_over_the_pole_is_continuous():
    tex = smooth_env(equirect_dirs(32, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0)
    a = torch.linspace(-0.3, 0.3, 601, dtype=torch.float64)  # a meridian path through +Y
    d = torch.stack([torch.sin(a), torch.cos(a), torch.zeros_like(a)], -1).view(1, 1, -1, 3)
    v = radial_sample(tex, d)[0, :, 0]
    assert v.diff(dim=-1).abs().max() < 5 * v.diff(dim=-1).abs().median() + 1e-3


def test_zero_and_nan_directions_give_pole_value_and_finite_grad():
    tex = torch.rand(1, 3, 8, 16, dtype=torch.float64, requires_grad=True)
    d = torch.tensor(
        [[[[0.0, 0, 0], [float("nan"), 0, 1], [0, 5, 0]]]], dtype=torch.float64, requires_grad=True
    )
    out = radial_sample(tex, d)
    assert torch.isfinite(out).all()
    assert torch.allclose(out[..., 0], out[..., 2]) and torch.allclose(out[..., 1], out[..., 2])
    out.sum().backward()
    assert torch.isfinite(d.grad).all() and torch.isfinite(tex.grad).all()
    assert d.grad[0, 0, :2].abs().sum() == 0


@pytest.mark.parametrize("sampler", ["radial", "cube"])
def test_gradients_finite_at_poles_seam_and_edges(sampler):
    d = torch.tensor(
        [[[[0.0, 1, 0], [0, -1, 0], [-1, 0.1, 0.0], [-1, 0.1, -0.0], [1, 1, 0], [1, 1, 1], [0, 0, 0]]]],
        dtype=torch.float64,
        requires_grad=True,
    )
    if sampler == "radial":
        tex = torch.rand(1, 2, 8, 16, dtype=torch.float64, requires_grad=True)
        out = radial_sample(tex, d)
    else:
        tex = torch.rand(1, 6, 2, 4, 4, dtype=torch.float64, requires_grad=True)
        out = cube_sample(tex, d)
    out.square().sum().backward()
    assert torch.isfinite(d.grad).all() and torch.isfinite(tex.grad).all()


def test_gradcheck_radial_and_cube():
    tex = torch.rand(1, 2, 4, 8, dtype=torch.float64, requires_grad=True)
    d = torch.tensor(
        [[[[0.3, 0.5, 0.7], [-0.6, -0.2, 0.15]], [[0.2, -0.9, -0.3], [0.7, 0.1, -0.4]]]],
        dtype=torch.float64,
        requires_grad=True,
    )
    assert torch.autograd.gradcheck(lambda t, v: radial_sample(t, v), (tex, d))
    cube = torch.rand(1, 6, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t, v: cube_sample(t, v), (cube, d))


def test_module_equals_function_and_non_contiguous():
    tex = torch.rand(2, 3, 16, 32).transpose(2, 3).contiguous().transpose(2, 3)  # non-contiguous
    d = torch.randn(2, 3, 7, 5).permute(0, 2, 3, 1)  # non-contiguous (2, 7, 5, 3)
    assert not tex.is_contiguous() and not d.is_contiguous()
    assert torch.equal(RadialSample()(tex, d), radial_sample(tex, d))
    assert torch.allclose(radial_sample(tex, d), radial_sample(tex.contiguous(), d.contiguous()))
    cube = torch.rand(2, 6, 4, 4, 3).permute(0, 1, 4, 2, 3)
    assert torch.equal(CubeSample("nearest")(cube, d), cube_sample(cube, d, "nearest"))
    assert torch.allclose(cube_sample(cube, d), cube_sample(cube.contiguous(), d.contiguous()))


def test_direction_batch_broadcasts():
    tex = torch.rand(3, 2, 8, 16)
    d = _rand_dirs(1, 4, 4)
    out = radial_sample(tex, d)
    for b in range(3):
        assert torch.allclose(out[b : b + 1], radial_sample(tex[b : b + 1], d))


def test_half_precision_inputs():
    tex = torch.rand(1, 3, 16, 32)
    d = _rand_dirs(1, 6, 6)
    ref = radial_sample(tex, d)
    for dt in (torch.float16, torch.bfloat16):
        out = radial_sample(tex.to(dt), d.to(dt))
        assert out.dtype == dt
        assert (out.float() - ref).abs().max() < 0.02


def test_unnormalised_directions():
    tex = torch.rand(1, 3, 8, 16)
    d = _rand_dirs(1, 4, 4)
    assert torch.allclose(radial_sample(tex, d), radial_sample(tex, d * 17.5), atol=1e-6)


def test_smooth_content_accuracy_radial_and_cube():
    h = 64
    d = _rand_dirs(1, 50, 50, torch.float64)
    truth = smooth_env(d / d.norm(dim=-1, keepdim=True)).permute(0, 3, 1, 2)
    tex = smooth_env(equirect_dirs(h, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0)
    assert (radial_sample(tex, d) - truth).abs().max() < 2e-3
    # Cube: within one texel of an edge filtering reads the neighbour face across a 90-degree fold of the
    # texel grid, which about doubles the (second-order) bilinear error there. A border texel from the wrong
    # place (a reversed edge, a one-texel shift) costs a first-order error, over 10x the interior's.
    s = 32
    cube = smooth_env(cube_dirs(s, dtype=torch.float64)).permute(0, 3, 1, 2).unsqueeze(0)
    d = _rand_dirs(1, 200, 200, torch.float64)
    truth = smooth_env(d / d.norm(dim=-1, keepdim=True)).permute(0, 3, 1, 2)
    err = (cube_sample(cube, d) - truth).abs().amax(1)[0]
    _, s_, t_ = cube_coords(d[0])
    near_edge = (torch.minimum(s_, 1 - s_) < 1 / s) | (torch.minimum(t_, 1 - t_) < 1 / s)
    assert near_edge.sum() > 1000
    assert err[near_edge].max() < 3 * err[~near_edge].max()
    assert err.max() < 1e-2


def test_cube_seamless_edges_and_corners():
    cube = smooth_env(cube_dirs(8, dtype=torch.float64)).permute(0, 3, 1, 2).unsqueeze(0)
    eps = 1e-10
    # Each edge and corner approached from every adjacent face gives one value.
    for p in ([1.0, 1.0, 0.3], [1.0, -0.2, -1.0], [-1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [0.2, -1.0, 1.0]):
        p = torch.tensor(p, dtype=torch.float64)
        dirs = [p + eps * torch.eye(3, dtype=torch.float64)[k] * torch.sign(p[k]) for k in range(3)]
        v = cube_sample(cube, torch.stack(dirs).view(1, 1, 3, 3))[0, :, 0]
        assert (v - v[:, :1]).abs().max() < 1e-7


def test_cube_atlas_corner_is_mean_of_three():
    cube = torch.rand(1, 6, 1, 4, 4, dtype=torch.float64)
    atlas = cube_atlas(cube)[0, 0]  # (6 * 6, 6)
    # +Z (face 4) top-left atlas corner: the cube corner (-1, +1, +1) shared by -X, +Y, +Z.
    expect = (cube[0, 4, 0, 0, 0] + cube[0, 1, 0, 0, 3] + cube[0, 2, 0, 3, 0]) / 3
    assert atlas[4 * 6, 0] == pytest.approx(expect.item())
    # The +Z left border column is -X's right column (GL: -X's s = 1 is z = +1).
    assert torch.equal(atlas[4 * 6 + 1 : 4 * 6 + 5, 0], cube[0, 1, 0, :, 3])


def test_mipmap_modes_reduce_to_levels():
    levels = [torch.rand(1, 2, 16, 32, dtype=torch.float64)]
    while levels[-1].shape[-2] > 1:
        levels.append(torch.nn.functional.avg_pool2d(levels[-1], 2))
    d = _rand_dirs(1, 6, 6, torch.float64)
    for k in range(len(levels)):
        ref = radial_sample(levels[k], d)
        assert torch.allclose(radial_sample(levels, d, "linear-mipmap-linear", lod=float(k)), ref)
        lod = torch.full((1, 6, 6), float(k), dtype=torch.float64)
        assert torch.allclose(radial_sample(levels, d, "linear-mipmap-linear", lod=lod), ref)
    mid = radial_sample(levels, d, "linear-mipmap-linear", lod=1.25)
    assert torch.allclose(mid, 0.75 * radial_sample(levels[1], d) + 0.25 * radial_sample(levels[2], d))
    assert torch.allclose(
        radial_sample(levels, d, "linear-mipmap-linear", lod=-3.0), radial_sample(levels[0], d)
    )
    assert torch.allclose(
        radial_sample(levels, d, "linear-mipmap-linear", lod=99.0), radial_sample(levels[-1], d)
    )
    assert torch.allclose(
        radial_sample(levels, d, "linear-mipmap-nearest", lod=1.6), radial_sample(levels[2], d)
    )
    assert torch.allclose(
        radial_sample(levels, d, "linear-mipmap-linear", lod=1.0, bias=1.0), radial_sample(levels[2], d)
    )


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: radial_sample(torch.rand(1, 3, 8, 15), torch.randn(1, 2, 2, 3)), r"\(B, C, H, 2H\)"),
        (lambda: radial_sample(torch.rand(3, 8, 16), torch.randn(1, 2, 2, 3)), r"\(B, C, H, 2H\)"),
        (lambda: radial_sample(torch.rand(2, 3, 8, 16), torch.randn(3, 2, 2, 3)), "batch"),
        (lambda: radial_sample(torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 2)), r"\(B, h, w, 3\)"),
        (lambda: radial_sample(torch.rand(1, 3, 8, 16), torch.randn(2, 2, 3)), r"\(B, h, w, 3\)"),
        (lambda: radial_sample(torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 3), mode="cubic"), "mode"),
        (lambda: radial_sample([], torch.randn(1, 2, 2, 3)), "empty"),
        (lambda: cube_sample(torch.rand(1, 5, 3, 4, 4), torch.randn(1, 2, 2, 3)), r"\(B, 6, C, S, S\)"),
        (lambda: cube_sample(torch.rand(1, 6, 3, 4, 5), torch.randn(1, 2, 2, 3)), "square"),
        (
            lambda: radial_sample(
                torch.rand(1, 3, 8, 16),
                torch.randn(1, 2, 2, 3),
                "linear-mipmap-linear",
                lod=torch.zeros(1, 3, 3),
            ),
            "lod",
        ),
    ],
)
def test_value_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_type_errors():
    with pytest.raises(TypeError, match="floating"):
        radial_sample(torch.zeros(1, 3, 8, 16, dtype=torch.int32), torch.randn(1, 2, 2, 3))
    with pytest.raises(TypeError, match="floating"):
        cube_sample(torch.rand(1, 6, 3, 4, 4), torch.zeros(1, 2, 2, 3, dtype=torch.long))
    with pytest.raises(TypeError, match="Tensor"):
        radial_sample(torch.rand(1, 3, 8, 16), [[0.0, 1.0, 0.0]])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu():
    tex = torch.rand(1, 3, 16, 32)
    d = _rand_dirs(1, 9, 9)
    assert torch.allclose(radial_sample(tex.cuda(), d.cuda()).cpu(), radial_sample(tex, d), atol=1e-5)
    with pytest.raises(ValueError, match="device"):
        radial_sample(tex.cuda(), d)


def test_one_texel_feature_lands_on_its_texel():
    s = 16
    cube = torch.zeros(1, 6, 1, s, s, dtype=torch.float64)
    cube[0, 4, 0, 5, 11] = 1.0  # +Z, row 5, column 11
    centre = cube_dirs(s, dtype=torch.float64)[4, 5, 11]
    out = cube_sample(cube, centre.view(1, 1, 1, 3))
    assert out.item() == pytest.approx(1.0)
    # Half a texel to the right (+x on +Z) the weight halves.
    st_dir = torch.tensor([(2 * (12.0 / s) - 1), -(2 * (5.5 / s) - 1), 1.0], dtype=torch.float64)
    assert cube_sample(cube, st_dir.view(1, 1, 1, 3)).item() == pytest.approx(0.5)
    assert math.isfinite(out.item())


def test_matches_independent_reference_implementations():
    from torchenv.testing.reference import cube_bilinear_reference, radial_bilinear_reference

    g = torch.Generator().manual_seed(3)
    d = torch.randn(600, 3, generator=g, dtype=torch.float64)
    special = [
        [0, 1, 0],
        [0, -1, 0],
        [-1, 0, 0.0],
        [-1, 0, -0.0],
        [1, 1, 1],
        [-1, 1, -1],
        [1, 1, 0],
        [0, 1, -1],
    ]
    d[: len(special)] = torch.tensor(special, dtype=torch.float64)
    d[len(special) : 200] /= d[len(special) : 200].abs().amax(-1, keepdim=True)  # on the cube: many edge taps
    tex = torch.rand(3, 8, 16, generator=g, dtype=torch.float64)
    assert torch.allclose(
        radial_sample(tex[None], d.view(1, 1, -1, 3))[0, :, 0], radial_bilinear_reference(tex, d), atol=1e-12
    )
    cube = torch.rand(6, 3, 4, 4, generator=g, dtype=torch.float64)
    assert torch.allclose(
        cube_sample(cube[None], d.view(1, 1, -1, 3))[0, :, 0], cube_bilinear_reference(cube, d), atol=1e-12
    )


def test_texture_batch_broadcasts_over_direction_batch():
    tex = torch.rand(1, 2, 8, 16)
    d = _rand_dirs(3, 4, 4)
    out = radial_sample(tex, d)
    assert out.shape == (3, 2, 4, 4)
    for b in range(3):
        assert torch.allclose(out[b : b + 1], radial_sample(tex, d[b : b + 1]))
    cube = torch.rand(1, 6, 2, 4, 4)
    assert torch.allclose(cube_sample(cube, d)[2:], cube_sample(cube, d[2:]))


@pytest.mark.parametrize("path", ["native", "torch"])
def test_modules_hold_no_state_and_equal_the_functions(path):
    """The modules are the functions with their mode and bias: no hidden atlas, the same path and result."""
    if path == "native" and not native.available():
        pytest.skip("native kernels unavailable")
    g = torch.Generator().manual_seed(3)
    pyr = [torch.rand(1, 3, 8, 16, generator=g), torch.rand(1, 3, 4, 8, generator=g)]
    cubes = [torch.rand(1, 6, 3, 4, 4, generator=g), torch.rand(1, 6, 3, 2, 2, generator=g)]
    d = torch.randn(2, 5, 5, 3, generator=g)
    lod = torch.rand(2, 5, 5, generator=g) * 2
    plain = set(vars(torch.nn.Module()))
    with native.disabled() if path == "torch" else torch.no_grad():
        for mode in ("nearest", "bilinear", "linear-mipmap-linear"):
            r, c = RadialSample(mode, bias=0.5), CubeSample(mode, bias=0.5)
            assert set(vars(r)) - plain == set(vars(c)) - plain == {"mode", "bias"}
            assert torch.equal(r(pyr, d, lod), radial_sample(pyr, d, mode, lod, 0.5))
            assert torch.equal(c(cubes, d, lod), cube_sample(cubes, d, mode, lod, 0.5))
        m = RadialSample()
        first = m(pyr[0], d)
        pyr[0].mul_(2)  # changed in place: the next call sees the new texels (nothing was kept)
        assert torch.equal(m(pyr[0], d), 2 * first)  # (doubling is exact in floating point)
        assert torch.equal(m(pyr[0], d), radial_sample(pyr[0], d))
