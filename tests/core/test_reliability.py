"""Regression tests of issue 9 in the core layers: directions at any scale, threads, huge sizes, empty batches,
parameter checks, and non-finite texels in the local layers."""

from __future__ import annotations

import contextlib
import math
import threading

import pytest
import torch

import torchenv
from torchenv import (
    CubeSample,
    CubeToEquirect,
    DeferredShading,
    EquirectToCube,
    ObjectMipLevel,
    PixelLod,
    RadialSample,
    cube_sample,
    cube_to_equirect,
    equirect_to_cube,
    pixel_lod,
    radial_sample,
    shade,
)
from torchenv._kernels import native
from torchenv.augment import RandomEquirectRotation, perspective_view, rotate_equirect

PATHS = ["native", "torch"]


def _path(name: str):
    return native.disabled() if name == "torch" else contextlib.nullcontext()


def _unit(d: torch.Tensor) -> torch.Tensor:
    """Exact unit vectors of tiny or huge float vectors (float64 scaling by the largest component)."""
    d64 = d.double()
    m = d64.abs().amax(-1, keepdim=True)
    u = d64 / m
    return (u / u.norm(dim=-1, keepdim=True)).to(d.dtype)


# Finite non-zero directions at extreme scales, each with its unit vector's lookup as the truth.
EXTREME = [
    (1e-40, 0.0, 0.0),  # subnormal major axis: 0.5 / ma overflowed, NaN grid, crash in the backward
    (0.0, 1.0, 1e-20),  # next to the pole: NaN gradients
    (-3e-39, 2e-39, 1e-39),
    (1e-20, -1e-20, 3e-21),  # |d|^2 underflowed: looked up the +Y pole
    (0.0, -1e-25, 0.0),  # the south pole, tiny
    (3e38, -1e38, 2e38),  # |d|^2 overflowed: looked up the +Y pole
    (-1e30, 0.0, -0.0),  # the seam, huge
    (-2e-45, 0.0, 0.0),  # the smallest subnormal
]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_extreme_directions_look_up_their_unit_vector(path, mode):
    g = torch.Generator().manual_seed(1)
    tex = torch.rand(1, 3, 16, 32, generator=g)
    cube = torch.rand(1, 6, 3, 8, 8, generator=g)
    d = torch.tensor(EXTREME).view(1, 1, -1, 3)
    # The texel of the unit vector: exactly (nearest), or to float32 rounding of the position (the float32 unit
    # vector is itself rounded, so its components are not exactly proportional to the given ones).
    def same(a, b):
        assert torch.isfinite(a).all()
        if mode == "nearest":
            assert torch.equal(a, b), (a - b).abs().amax(1)
        else:
            torch.testing.assert_close(a, b, atol=2e-6, rtol=0)

    with _path(path):
        for fn, t in ((radial_sample, tex), (cube_sample, cube)):
            same(fn(t, d, mode), fn(t, _unit(d), mode))
        same(CubeSample(mode)(cube, d), CubeSample(mode)(cube, _unit(d)))
        pyr = torchenv.pole_aware_pyramid(tex)  # a trilinear lookup as well
        torch.testing.assert_close(RadialSample("linear-mipmap-linear")(pyr, d, lod=1.5),
                                   RadialSample("linear-mipmap-linear")(pyr, _unit(d), lod=1.5), atol=2e-6, rtol=0)


def test_extreme_directions_in_the_rotation_kernel():
    # The fused rotation scales before it rotates: a rotation of a map by R equals the lookup at R^T d.
    tex = torch.rand(1, 3, 16, 32, generator=torch.Generator().manual_seed(2))
    r = torchenv.augment.rotation_from_angles(torch.tensor([30.0]), torch.tensor([20.0]), torch.tensor([10.0]))
    out = rotate_equirect(tex, r)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("fn", [radial_sample, cube_sample], ids=["radial", "cube"])
def test_extreme_directions_have_finite_gradients_float32(fn):
    tex = torch.rand(1, 3, 16, 32) if fn is radial_sample else torch.rand(1, 6, 3, 8, 8)
    # Scales whose exact gradient (about 1 / |d|) float32 can hold.
    d = torch.tensor([(0.0, 1.0, 1e-20), (1e-30, 2e-30, 0.0), (3e38, -1e38, 2e38), (0.0, 1e-20, 0.0),
                      (-1.0, 0.0, -0.0), (0.0, -1.0, 0.0)]).view(1, 1, -1, 3).requires_grad_()
    fn(tex, d).sum().backward()
    assert torch.isfinite(d.grad).all(), d.grad


@pytest.mark.parametrize("fn", [radial_sample, cube_sample], ids=["radial", "cube"])
@pytest.mark.parametrize("d", [(1.3e-300, -2.1e-300, 0.7e-300), (1.1e300, 3.3e299, -2.3e300), (0.3, -1e-200, 0.5)])
def test_extreme_directions_gradcheck_float64(fn, d):
    g = torch.Generator().manual_seed(3)
    # (Points off texel edges: bilinear filtering has kinks there that finite differences see.)
    tex = torch.rand(1, 2, 8, 16, generator=g, dtype=torch.float64) if fn is radial_sample else \
        torch.rand(1, 6, 2, 4, 4, generator=g, dtype=torch.float64)
    dirs = torch.tensor(d, dtype=torch.float64).view(1, 1, 1, 3)
    scale = dirs.abs().max()
    # gradcheck in the unit scale (finite differences cannot step 1e-300), through the given scale:
    # f(u) = lookup(u * scale), so df/du = scale * df/dd must be the finite, exact derivative.
    u = (dirs / scale).requires_grad_()
    assert torch.autograd.gradcheck(lambda v: fn(tex, v * scale), (u,), atol=1e-6)
    dd = dirs.clone().requires_grad_()
    fn(tex, dd).sum().backward()
    assert torch.isfinite(dd.grad).all()


def test_pixel_lod_and_shading_take_extreme_vectors():
    d = torch.tensor(EXTREME).view(1, 2, 4, 3)
    torch.testing.assert_close(pixel_lod(d, 64), pixel_lod(_unit(d), 64), atol=1e-5, rtol=0)
    n = torch.tensor(EXTREME).view(1, 2, 4, 3).permute(0, 3, 1, 2)
    rays = torch.tensor([0.0, 0.0, -1e-30]).expand(1, 2, 4, 3)
    env = [torch.rand(1, 3, 8, 16)]
    img = shade(n, torch.ones(1, 1, 2, 4), rays, env)
    want = shade(_unit(n.permute(0, 2, 3, 1)).permute(0, 3, 1, 2), torch.ones(1, 1, 2, 4),
                 torch.tensor([0.0, 0.0, -1.0]).expand(1, 2, 4, 3), env)
    assert torch.isfinite(img).all() and torch.allclose(img, want, atol=1e-6)


# --------------------------------------------------------------------------------------------- threads


def _run_threads(work, n_threads: int = 4) -> list:
    errors: list = []

    def run(k: int) -> None:
        try:
            work(k)
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return errors


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("mode", ["bilinear", "linear-mipmap-linear"])
def test_shared_module_is_thread_safe(path, mode):
    # One module shared by 4 threads, each with its own texture: every result must be its own texture's.
    calls = 1000
    # Powers of two: a filtered constant is then exactly the constant.
    textures = [[torch.full((1, 1, 4, 8), 2.0**k), torch.full((1, 1, 2, 4), 2.0**k)] for k in range(4)]
    d = torch.randn(1, 2, 2, 3, generator=torch.Generator().manual_seed(0))
    module = RadialSample(mode)
    cube_module = CubeSample(mode)
    cubes = [[torch.full((1, 6, 1, 4, 4), 2.0**k), torch.full((1, 6, 1, 2, 2), 2.0**k)] for k in range(4)]
    mismatches = [0] * 4

    def work(k: int) -> None:
        with _path(path):
            for _ in range(calls):
                out = module(textures[k], d, lod=0.5)
                out_c = cube_module(cubes[k], d, lod=0.5)
                if not (bool((out == 2.0**k).all()) and bool((out_c == 2.0**k).all())):
                    mismatches[k] += 1

    assert not _run_threads(work)
    assert mismatches == [0, 0, 0, 0]


def test_concurrent_conversions_are_right():
    # The size caches (taps, grids, area weights) are filled by whichever thread comes first.
    cubes = [torch.rand(1, 6, 2, 8, 8, generator=torch.Generator().manual_seed(k)) for k in range(4)]
    want = [(cube_to_equirect(c, 7), cube_to_equirect(c, 5, "area")) for c in cubes]
    bad = [0] * 4

    def work(k: int) -> None:
        for _ in range(50):
            a, b = cube_to_equirect(cubes[k], 7), cube_to_equirect(cubes[k], 5, "area")
            bad[k] += not (torch.equal(a, want[k][0]) and torch.equal(b, want[k][1]))

    assert not _run_threads(work)
    assert bad == [0, 0, 0, 0]


# --------------------------------------------------------------------------------------------- huge sizes


@pytest.mark.parametrize("call", [
    lambda: CubeToEquirect(10**6)(torch.rand(1, 6, 3, 4, 4)),
    lambda: CubeToEquirect(10**6, "area")(torch.rand(1, 6, 3, 4, 4)),
    lambda: EquirectToCube(10**6)(torch.rand(1, 3, 4, 8)),
    lambda: EquirectToCube(10**6, "area")(torch.rand(1, 3, 4, 8)),
    lambda: cube_to_equirect(torch.rand(1, 6, 3, 4, 4), 3 * 10**5),
    lambda: torchenv.default_cube_map(10**6),
    lambda: torchenv.equirect_dirs(10**6),
    lambda: torchenv.cube_dirs(10**6),
    lambda: torchenv.core.geometry.equirect_uv(10**6),
    lambda: perspective_view(torch.rand(1, 3, 4, 8), torch.eye(3)[None], torch.tensor([90.0]), (10**6, 10**6)),
], ids=["c2e", "c2e-area", "e2c", "e2c-area", "c2e-300k", "default-cube", "equirect-dirs", "cube-dirs",
        "equirect-uv", "perspective"])
def test_huge_sizes_are_refused_up_front_with_the_estimate(call):
    with pytest.raises(ValueError, match=r"needs about [0-9.]+ [GM]iB of memory, more than the"):
        call()


def test_huge_raster_is_refused_up_front():
    from torchenv.render.mesh import make_sphere
    from torchenv.render.raster import orbit_cameras, rasterize

    mesh = make_sphere(1)
    cam = orbit_cameras(1)
    with pytest.raises(ValueError, match="needs about"):
        rasterize(mesh.vertices, mesh.faces, cam, 10**6, 10**6)


# --------------------------------------------------------------------------------------------- empty batches


@pytest.mark.parametrize("path", PATHS)
def test_empty_batches_give_empty_outputs(path):
    d0 = torch.randn(0, 4, 5, 3)
    with _path(path):
        cases = [
            (radial_sample(torch.rand(0, 3, 8, 16), d0), (0, 3, 4, 5)),
            (radial_sample(torch.rand(1, 3, 8, 16), d0), (0, 3, 4, 5)),  # a texture batch of 1 broadcasts to 0
            (RadialSample("linear-mipmap-linear")(torchenv.pole_aware_pyramid(torch.rand(1, 3, 8, 16)), d0,
                                                  lod=1.0), (0, 3, 4, 5)),
            (radial_sample(torch.rand(2, 3, 8, 16), torch.randn(2, 0, 5, 3)), (2, 3, 0, 5)),
            (cube_sample(torch.rand(0, 6, 3, 4, 4), d0), (0, 3, 4, 5)),
            (CubeSample()(torch.rand(1, 6, 3, 4, 4), d0), (0, 3, 4, 5)),
            (cube_to_equirect(torch.rand(0, 6, 3, 4, 4), 8), (0, 3, 8, 16)),
            (cube_to_equirect(torch.rand(0, 6, 3, 4, 4), 8, "area"), (0, 3, 8, 16)),
            (equirect_to_cube(torch.rand(0, 3, 8, 16), 4), (0, 6, 3, 4, 4)),
            (equirect_to_cube(torch.rand(0, 3, 8, 16), 4, "area"), (0, 6, 3, 4, 4)),
            (rotate_equirect(torch.rand(0, 3, 8, 16), torch.eye(3).expand(0, 3, 3)), (0, 3, 8, 16)),
            (RandomEquirectRotation()(torch.rand(0, 3, 8, 16)), (0, 3, 8, 16)),
            (pixel_lod(d0, 8), (0, 4, 5)),
            *((lvl, (0, 3, 16 >> k, 32 >> k)) for k, lvl in enumerate(torchenv.pole_aware_pyramid(
                torch.rand(0, 3, 16, 32)))),
            *((lvl, (0, 6, 3, 8 >> k, 8 >> k)) for k, lvl in enumerate(torchenv.cube_mip_chain(
                torch.rand(0, 6, 3, 8, 8)))),
            (ObjectMipLevel(8)(torch.randn(0, 3, 4, 5), torch.ones(0, 1, 4, 5)), (0,)),
            (shade(torch.randn(0, 3, 4, 5), torch.ones(0, 1, 4, 5), d0, [torch.rand(1, 3, 8, 16)]), (0, 3, 4, 5)),
        ]
    for out, shape in cases:
        assert tuple(out.shape) == shape


# --------------------------------------------------------------------------------------------- parameters


def test_inference_mode_first_then_autograd():
    # Caches filled under inference_mode hold plain tensors; modules under inference_mode do not key on
    # version counters (inference tensors have none).
    with torch.inference_mode():
        assert RadialSample()(torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 3)).shape == (1, 3, 2, 2)
        assert CubeSample()(torch.rand(1, 6, 3, 4, 4), torch.randn(1, 2, 2, 3)).shape == (1, 3, 2, 2)
        CubeToEquirect(13, "area")(torch.rand(1, 6, 3, 8, 8))
        EquirectToCube(7, "area")(torch.rand(1, 3, 8, 16))
    x = torch.rand(1, 6, 3, 8, 8, requires_grad=True)
    CubeToEquirect(13, "area")(x).sum().backward()
    y = torch.rand(1, 3, 8, 16, requires_grad=True)
    EquirectToCube(7, "area")(y).sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(y.grad).all()


def test_lod_of_the_wrong_type_names_what_is_expected():
    with pytest.raises(TypeError, match="lod must be None, a number or a tensor"):
        RadialSample()(torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 3), lod="abc")
    with pytest.raises(TypeError, match="lod must be None, a number or a tensor"):
        cube_sample(torch.rand(1, 6, 3, 4, 4), torch.randn(1, 2, 2, 3), lod="abc")


@pytest.mark.parametrize("lod", [0.0, torch.zeros(1), torch.zeros(1, 2, 2)], ids=["float", "(B,)", "(B,h,w)"])
def test_nan_bias_is_refused_whatever_the_lod(lod):
    pyr = torchenv.pole_aware_pyramid(torch.rand(1, 3, 8, 16))
    with pytest.raises(ValueError, match="bias"):
        radial_sample(pyr, torch.randn(1, 2, 2, 3), "linear-mipmap-linear", lod=lod, bias=math.nan)
    with pytest.raises(ValueError, match="bias"):
        RadialSample("linear-mipmap-linear", bias=math.nan)


@pytest.mark.parametrize("make", [
    lambda: PixelLod(8, bias=math.nan),
    lambda: ObjectMipLevel(8, bias=math.nan),
    lambda: pixel_lod(torch.randn(1, 2, 2, 3), 8, bias=math.inf),
    lambda: DeferredShading(torch.rand(1, 3, 8, 16), f0=math.nan),
    lambda: DeferredShading(torch.rand(1, 3, 8, 16), fresnel=True, base_color=(0.5, math.nan, 0.5)),
    lambda: DeferredShading(torch.rand(1, 3, 8, 16), bias=math.nan),
    lambda: DeferredShading(torch.rand(1, 3, 8, 16), f0=1.5),
    lambda: torchenv.augment.RandomEnvironmentLighting(torch.rand(1, 3, 8, 16), f0=math.nan),
    lambda: shade(torch.randn(1, 3, 2, 2), torch.ones(1, 1, 2, 2), torch.randn(1, 2, 2, 3),
                  [torch.rand(1, 3, 8, 16)], fresnel=True, base_color=torch.tensor([0.5, math.nan, 0.5])),
], ids=["PixelLod", "ObjectMipLevel", "pixel_lod", "f0", "base_color", "bias", "f0-range", "lighting", "shade"])
def test_non_finite_parameters_are_refused_when_given(make):
    with pytest.raises(ValueError, match="must be a finite number"):
        make()


def test_rays_that_are_not_a_camera_name_the_expected_types():
    shading = DeferredShading(torch.rand(1, 3, 8, 16))
    with pytest.raises(TypeError, match=r"rays must be a \(B, h, w, 3\) tensor or a torchenv.render.raster.Camera"):
        shading(torch.randn(1, 3, 4, 4), torch.ones(1, 1, 4, 4), "camera")


def test_pyramid_levels_with_different_channels_are_named():
    pyr = [torch.rand(1, 3, 8, 16), torch.rand(1, 4, 4, 8)]
    with pytest.raises(ValueError, match="level 1 has 4 channels, level 0 has 3"):
        radial_sample(pyr, torch.randn(1, 2, 2, 3), "linear-mipmap-linear")
    with pytest.raises(ValueError, match="level 1 has 4 channels, level 0 has 3"):
        cube_sample([torch.rand(1, 6, 3, 4, 4), torch.rand(1, 6, 4, 2, 2)], torch.randn(1, 2, 2, 3),
                    "linear-mipmap-linear")


# --------------------------------------------------------------------------------------------- non-finite texels


@pytest.mark.parametrize("path", PATHS)
def test_area_conversions_keep_a_non_finite_texel_in_its_footprint(path):
    # One inf and one NaN texel: only the outputs whose footprint holds them are non-finite, the inf stays
    # inf (HDR values are never clipped), and the rest of the map equals the conversion of the clean map.
    cube = torch.rand(1, 6, 3, 32, 32, generator=torch.Generator().manual_seed(4))
    clean = cube.clone()
    cube[0, 0, 0, 10, 20] = math.inf
    cube[0, 4, 1, 31, 0] = math.nan  # a face corner
    with _path(path):
        for height in (16, 64):
            out, ref = cube_to_equirect(cube, height, "area"), cube_to_equirect(clean, height, "area")
            bad = ~torch.isfinite(out)
            assert 0 < int(bad.sum()) <= 12
            assert torch.isinf(out[0, 0]).any()
            assert torch.equal(out[~bad], ref[~bad])
        equi = torch.rand(1, 3, 32, 64, generator=torch.Generator().manual_seed(5))
        clean = equi.clone()
        equi[0, 2, 5, 5] = math.inf
        for size in (8, 32):
            out, ref = equirect_to_cube(equi, size, "area"), equirect_to_cube(clean, size, "area")
            bad = ~torch.isfinite(out)
            assert 0 < int(bad.sum()) <= 8
            assert torch.equal(out[~bad], ref[~bad])
