
import pytest
import torch

import torchenv.core.conversion as conv
from torchenv._kernels import native
from torchenv.core.conversion import CubeToEquirect, EquirectToCube, cube_to_equirect, equirect_to_cube
from torchenv.core.geometry import cube_dirs, equirect_dirs
from torchenv.testing.reference import (
    caps_env,
    cube_area_truth,
    equirect_area_truth,
    equirect_bands,
    psnr,
    smooth_env,
)


def _cube(env, s):
    return env(cube_dirs(s, dtype=torch.float64)).permute(0, 3, 1, 2).unsqueeze(0)


def _equi(env, h):
    return env(equirect_dirs(h, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0)


def test_shapes_channels_batch():
    for c in (1, 3, 5):
        assert cube_to_equirect(torch.rand(2, 6, c, 8, 8), 6).shape == (2, c, 6, 12)
        assert equirect_to_cube(torch.rand(2, c, 8, 16), 5).shape == (2, 6, c, 5, 5)
        assert cube_to_equirect(torch.rand(2, 6, c, 8, 8), 3, "area").shape == (2, c, 3, 6)
        assert equirect_to_cube(torch.rand(2, c, 8, 16), 2, "area").shape == (2, 6, c, 2, 2)


def test_bilinear_matches_closed_form_point_truth():
    out = cube_to_equirect(_cube(smooth_env, 64), 48)
    assert (out - _equi(smooth_env, 48)).abs().max() < 2e-3
    out = equirect_to_cube(_equi(smooth_env, 128), 24)
    assert (out - _cube(smooth_env, 24)).abs().max() < 2e-3


def test_face_content_lands_where_the_conventions_put_it():
    # Distinct constant faces: the equirect texel at +Z (u = 0.25, equator) shows +Z, etc.
    cube = torch.arange(6.0).view(1, 6, 1, 1, 1).expand(1, 6, 1, 16, 16).contiguous()
    e = cube_to_equirect(cube, 32)[0, 0]
    got = torch.stack([e[16, 0], e[16, 16], e[16, 32], e[16, 48], e[0, 5], e[-1, 7]])
    assert torch.allclose(got, torch.tensor([0.0, 4, 1, 5, 2, 3]), atol=1e-5)
    back = equirect_to_cube(e.view(1, 1, 32, 64), 8)
    assert torch.allclose(back[0, :, 0, 4, 4], torch.arange(6.0), atol=1e-5)


def test_area_preserves_constants_and_is_a_weighted_mean():
    assert torch.allclose(cube_to_equirect(torch.full((1, 6, 2, 16, 16), 3.0), 4, "area"), torch.tensor(3.0))
    assert torch.allclose(equirect_to_cube(torch.full((1, 2, 16, 32), 3.0), 4, "area"), torch.tensor(3.0))
    x = torch.rand(1, 6, 1, 16, 16)
    out = cube_to_equirect(x, 4, "area")
    assert out.min() >= x.min() - 1e-6 and out.max() <= x.max() + 1e-6


@pytest.mark.parametrize("direction", ["c2e", "e2c"])
def test_area_against_area_truth_on_sharp_content(direction):
    # Sources are area-sampled (a texel is the mean radiance over it), truth is the dense supersampled mean.
    if direction == "c2e":
        src, h = cube_area_truth(caps_env, 64, 4), 16
        truth = equirect_area_truth(caps_env, h, 16)
        area, bil = cube_to_equirect(src, h, "area"), cube_to_equirect(src, h)
        for name, m in equirect_bands(h).items():
            assert psnr(area, truth, m) > 38, name
            assert psnr(area, truth, m) > psnr(bil, truth, m) + 10, name
    else:
        src = equirect_area_truth(caps_env, 128, 4)
        truth = cube_area_truth(caps_env, 8, 16)
        area, bil = equirect_to_cube(src, 8, "area"), equirect_to_cube(src, 8)
        assert psnr(area, truth) > 40
        assert psnr(area, truth) > psnr(bil, truth) + 10


def test_round_trip_smooth():
    e = _equi(smooth_env, 64)
    back = cube_to_equirect(equirect_to_cube(e, 64), 64)
    assert (back - e).abs().max() < 5e-3


def test_module_equals_function_non_contiguous_and_dtypes():
    cube = torch.rand(2, 6, 8, 8, 3).permute(0, 1, 4, 2, 3)
    assert not cube.is_contiguous()
    for mode in ("bilinear", "area"):
        assert torch.equal(CubeToEquirect(4, mode)(cube), cube_to_equirect(cube, 4, mode))
        assert torch.allclose(cube_to_equirect(cube, 4, mode), cube_to_equirect(cube.contiguous(), 4, mode))
        e = torch.rand(2, 16, 32, 3).permute(0, 3, 1, 2)
        assert torch.equal(EquirectToCube(4, mode)(e), equirect_to_cube(e, 4, mode))
        assert torch.allclose(equirect_to_cube(e, 4, mode), equirect_to_cube(e.contiguous(), 4, mode))
        for dt in (torch.float64, torch.float16, torch.bfloat16):
            out = cube_to_equirect(cube.to(dt), 4, mode)
            assert out.dtype == dt
            assert (out.float() - cube_to_equirect(cube, 4, mode)).abs().max() < 0.02


def test_gradcheck_both_modes():
    cube = torch.rand(1, 6, 1, 3, 3, dtype=torch.float64, requires_grad=True)
    e = torch.rand(1, 1, 4, 8, dtype=torch.float64, requires_grad=True)
    for mode in ("bilinear", "area"):
        assert torch.autograd.gradcheck(lambda x, m=mode: cube_to_equirect(x, 3, m), (cube,))
        assert torch.autograd.gradcheck(lambda x, m=mode: equirect_to_cube(x, 2, m), (e,))


def test_sampling_state_is_cached_and_reused():
    # The torch path caches its grid; the native kernel keeps nothing (taps on the fly), so it never fills it.
    conv._c2e_grid.cache_clear()
    m = CubeToEquirect(8)
    with native.disabled():
        for _ in range(3):
            m(torch.rand(1, 6, 3, 8, 8))
    info = conv._c2e_grid.cache_info()
    assert info.misses == 1 and info.hits == 2
    if native.available():
        conv._c2e_grid.cache_clear()
        m(torch.rand(1, 6, 3, 8, 8))
        assert conv._c2e_grid.cache_info().misses == 0


def test_chunked_path_equals_cached_path(monkeypatch):
    cube = torch.rand(2, 6, 3, 16, 16)
    with native.disabled():  # the same (torch) arithmetic, cached or in chunks
        ref = cube_to_equirect(cube, 24)
    monkeypatch.setattr(conv, "_CACHE_BYTES", 0)  # force per-chunk grids and a per-channel atlas
    monkeypatch.setattr(conv, "_CHUNK_TEXELS", 48 * 5)
    with native.disabled():
        assert torch.allclose(cube_to_equirect(cube, 24), ref, atol=1e-6)


def test_seamless_output_at_the_wrap_and_poles():
    e = cube_to_equirect(_cube(smooth_env, 32), 64)
    # The last and first columns are neighbours: their difference is like any other column step.
    steps = (e[..., 1:] - e[..., :-1]).abs().amax((0, 1, 2))
    wrap = (e[..., 0] - e[..., -1]).abs().max()
    assert wrap < 2 * steps.max()


@pytest.mark.parametrize(
    "call, exc, match",
    [
        (lambda: cube_to_equirect(torch.rand(1, 5, 3, 4, 4), 4), ValueError, r"\(B, 6, C, S, S\)"),
        (lambda: cube_to_equirect(torch.rand(6, 3, 4, 4), 4), ValueError, r"\(B, 6, C, S, S\)"),
        (lambda: cube_to_equirect(torch.rand(1, 6, 3, 4, 3), 4), ValueError, "square"),
        (lambda: cube_to_equirect(torch.rand(1, 6, 3, 4, 4), 0), ValueError, "height"),
        (lambda: cube_to_equirect(torch.rand(1, 6, 3, 4, 4), 2.5), ValueError, "height"),
        (lambda: cube_to_equirect(torch.rand(1, 6, 3, 4, 4), 4, "bicubic"), ValueError, "mode"),
        (lambda: cube_to_equirect(torch.ones(1, 6, 3, 4, 4, dtype=torch.uint8), 4), TypeError, "floating"),
        (lambda: equirect_to_cube(torch.rand(1, 3, 4, 4), 4), ValueError, r"\(B, C, H, 2H\)"),
        (lambda: equirect_to_cube(torch.rand(1, 3, 4, 8), -1), ValueError, "face_size"),
        (lambda: EquirectToCube(0), ValueError, "face_size"),
        (lambda: CubeToEquirect(4, "nearest"), ValueError, "mode"),
    ],
)
def test_errors(call, exc, match):
    with pytest.raises(exc, match=match):
        call()
