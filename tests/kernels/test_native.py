"""The native CPU kernels against the torch paths they stand in for (those are the definition)."""

import math
import subprocess
import sys
import warnings

import pytest
import torch

from torchenv import native
from torchenv.augment import rotate_equirect, rotation_from_angles
from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
from torchenv.core.sampling import RadialSample, radial_sample

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")

# Directions where methods fail: poles (both zeros), the seam (both zeros of z), the +-X and +-Z axes, zero,
# NaN, inf and tiny or huge vectors.
SPECIAL = torch.tensor([
    [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [-0.0, 1.0, -0.0], [-0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, -0.0],
    [-1.0, 0.3, 0.0], [-1.0, -0.3, -0.0], [1.0, 0.0, 0.0], [1.0, 0.0, -0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0],
    [0.0, 0.0, 0.0], [-0.0, -0.0, -0.0], [math.nan, 0.0, 1.0], [math.inf, 1.0, 0.0], [1e-30, 0.0, 0.0],
    [3e19, 1.0, 0.0], [1e-3, 1.0, 0.0], [-1e-3, -1.0, 1e-3],
])


def _dirs(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(b, h, w, 3, generator=g)
    n = min(len(SPECIAL), b * h * w)
    d.view(-1, 3)[:n] = SPECIAL[:n]
    return d


def _both(fn):
    out = fn()
    with native.disabled():
        ref = fn()
    return out, ref


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
@pytest.mark.parametrize("shape", [(1, 3, 16, 32), (2, 1, 1, 2), (3, 5, 7, 14)])
def test_level_zero_lookups_match_torch(mode, shape):
    tex = torch.rand(*shape)
    d = _dirs(shape[0], 9, 11)
    out, ref = _both(lambda: radial_sample(tex, d, mode))
    tol = 0.0 if mode == "nearest" else 1e-5  # nearest picks the same texel (ties on the axes included)
    assert torch.isfinite(out).all() and (out - ref).abs().max() <= tol


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_module_atlas_and_unpadded_kernels_agree_exactly(mode):
    # The module keeps a padded atlas and samples it; the function reads the unpadded map: the same taps.
    tex = torch.rand(2, 3, 16, 32)
    d = _dirs(2, 20, 30)
    assert torch.equal(RadialSample(mode)(tex, d), radial_sample(tex, d, mode))


@pytest.mark.parametrize("mode", ["linear-mipmap-nearest", "linear-mipmap-linear"])
def test_pyramid_lookups_match_torch(mode):
    torch.manual_seed(1)
    pyr = [torch.rand(2, 3, 32 >> k, 64 >> k) for k in range(6)]
    d = _dirs(2, 12, 10)
    lods = [0.0, 1.3, 2.0, 9.0, -3.0, torch.tensor([0.5, 4.2]), torch.rand(2, 12, 10) * 8 - 1,
            torch.rand(1, 12, 10) * 5, torch.tensor(2.5), torch.full((2, 12, 10), math.nan)]
    for lod in lods:
        out, ref = _both(lambda lod=lod: radial_sample(pyr, d, mode, lod=lod, bias=0.25))
        assert (out - ref).abs().max() < 1e-5, lod


def test_broadcast_noncontiguous_and_many_channels():
    tex = torch.rand(1, 70, 8, 16)  # more channels than one kernel call takes
    d = _dirs(3, 5, 6).transpose(1, 2)  # non-contiguous, batch broadcast against the texture
    out, ref = _both(lambda: radial_sample(tex, d))
    assert out.shape == (3, 70, 6, 5) and (out - ref).abs().max() < 1e-5
    pyr = [tex.transpose(2, 3).contiguous().transpose(2, 3), tex[..., ::2, ::2]]  # strided levels
    out, ref = _both(lambda: radial_sample(pyr, d, "linear-mipmap-linear", lod=0.4))
    assert (out - ref).abs().max() < 1e-5


def test_half_input_and_module():
    tex = torch.rand(2, 3, 16, 32).half()
    d = _dirs(2, 4, 4).half()
    out, ref = _both(lambda: RadialSample()(tex, d))
    assert out.dtype == ref.dtype == torch.float16 and (out.float() - ref.float()).abs().max() < 1e-3


def test_seam_invariance_is_exact_in_float32():
    # d and (-x, y, -z) land exactly half a turn apart: random content shows no seam even in float32.
    g = torch.Generator().manual_seed(3)
    tex = torch.rand(1, 3, 256, 512, generator=g)
    d = torch.randn(1, 200, 200, 3, generator=g)
    d[0, :40, :, 2] = 0.0
    d[0, 40:80, :, 2] = -0.0
    flip = torch.tensor([-1.0, 1.0, -1.0])
    a = radial_sample(tex, d)
    b = radial_sample(torch.roll(tex, 256, -1), d * flip)
    assert (a - b).abs().max() < 1e-6


def test_position_accuracy_against_float64():
    # A linear ramp in u (and one in v) reads back the coordinate: the kernel's float32 polynomial atan2 is as
    # accurate as the float32 torch path, to a small fraction of a texel.
    h = 1024
    u = (torch.arange(2 * h, dtype=torch.float64) + 0.5) / (2 * h)
    v = (torch.arange(h, dtype=torch.float64) + 0.5) / h
    tex = torch.stack([u.view(1, -1).expand(h, -1), v.view(-1, 1).expand(-1, 2 * h)]).unsqueeze(0)
    g = torch.Generator().manual_seed(4)
    d = torch.randn(1, 300, 300, 3, generator=g, dtype=torch.float64)
    lon = torch.atan2(d[..., 2], d[..., 0]) % (2 * math.pi)
    colat = torch.atan2(d[..., [0, 2]].norm(dim=-1), d[..., 1])
    keep = (lon > 0.01) & (lon < 2 * math.pi - 0.01) & (colat > 0.01) & (colat < math.pi - 0.01)  # no wrap
    out = radial_sample(tex.float(), d.float()).double()
    err_u = ((out[0, 0] - lon / (2 * math.pi)).abs() * 2 * h)[keep].max()
    err_v = ((out[0, 1] - colat / math.pi).abs() * h)[keep].max()
    with native.disabled():
        ref = radial_sample(tex.float(), d.float()).double()
    ref_u = ((ref[0, 0] - lon / (2 * math.pi)).abs() * 2 * h)[keep].max()
    assert err_u < 2e-3 and err_v < 2e-3 and err_u <= 1.5 * ref_u, (err_u, err_v, ref_u)


def test_rotation_matches_torch_and_threads_do_not_change_results():
    torch.manual_seed(5)
    x = torch.rand(3, 2, 16, 32)
    rot = rotation_from_angles(torch.tensor([30.0, -100.0, 7.0]), torch.tensor([20.0, -80.0, 90.0]),
                               torch.tensor([5.0, 0.0, -45.0]))
    for mode in ("bilinear", "nearest", "area"):
        out, ref = _both(lambda m=mode: rotate_equirect(x, rot, m))
        assert (out - ref).abs().max() <= (0.0 if mode == "nearest" else 1e-5), mode
    threads = torch.get_num_threads()
    big = torch.rand(2, 3, 256, 512)
    r2 = rot[:2]
    ref = rotate_equirect(big, r2)
    try:
        torch.set_num_threads(1)
        single = rotate_equirect(big, r2)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(single, ref)


@pytest.mark.parametrize("s,h,c", [(8, 8, 3), (16, 24, 5), (7, 9, 1), (1, 1, 2), (32, 5, 3)])
def test_conversions_match_torch(s, h, c):
    # The torch path rounds positions to its float32 grid: about (atlas size) x 6e-8 texels, a few 1e-5 on
    # random content for the tall (6 (S + 2) rows) cube atlas; the kernel's taps come from float64.
    tol = 1e-5 + 6e-8 * 6 * (s + 2)
    torch.manual_seed(6)
    cube = torch.rand(2, 6, c, s, s)
    equi = torch.rand(2, c, h, 2 * h)
    out, ref = _both(lambda: cube_to_equirect(cube, h))
    assert out.shape == ref.shape and (out - ref).abs().max() < tol
    out, ref = _both(lambda: equirect_to_cube(equi, s))
    assert out.shape == ref.shape and out.is_contiguous() and (out - ref).abs().max() < 1e-5
    out, ref = _both(lambda: cube_to_equirect(cube.transpose(3, 4), h))  # non-contiguous faces
    assert (out - ref).abs().max() < tol


def test_infinite_texels_stay_infinite():
    # Weighted mixes, not a + f (b - a): inf - inf would turn an infinite (HDR overflow) texel into NaN.
    e = torch.full((1, 3, 8, 16), math.inf)
    cube = torch.full((1, 6, 3, 4, 4), math.inf)
    pyr = [e, e[..., ::2, ::2]]
    d = _dirs(1, 6, 6)
    for out in (radial_sample(e, d), RadialSample()(e, d), radial_sample(pyr, d, "linear-mipmap-linear", lod=0.5),
                cube_to_equirect(cube, 4), equirect_to_cube(e, 4), cube_to_equirect(cube, 2, "area")):
        assert torch.isposinf(out).all()


def test_level_plus_bias_rounds_like_torch():
    # lod + bias of a level tensor is a float32 sum in torch: the kernel adds in float32 too, so the level
    # nearest to 0.4 + 0.09999999 (0.5 in float32) is the same.
    pyr = [torch.rand(1, 3, 16, 32), torch.rand(1, 3, 8, 16)]
    d = _dirs(1, 5, 5)
    out, ref = _both(lambda: radial_sample(pyr, d, "linear-mipmap-nearest", lod=torch.tensor([0.4]), bias=0.09999999))
    assert (out - ref).abs().max() < 1e-5


def test_int32_offsets_guard_the_native_path():
    from torchenv.core.conversion import _native_ok

    assert _native_ok(torch.rand(1, 3, 2, 4), 6 * 3 * 70 * 70)
    assert not _native_ok(torch.rand(1, 3, 2, 4), 6 * 1000 * 700 * 700)  # output offsets beyond int32


def test_disabled_is_per_thread():
    import threading

    seen = []
    with native.disabled():
        t = threading.Thread(target=lambda: seen.append(native.available()))
        t.start()
        t.join()
        assert not native.available()
    assert seen == [True] and native.available()


def test_gradients_take_the_torch_path():
    tex = torch.rand(1, 2, 8, 16, requires_grad=True)
    d = _dirs(1, 4, 4)
    radial_sample(tex, d).sum().backward()
    assert tex.grad is not None and torch.isfinite(tex.grad).all()
    assert not native.usable(tex) and native.usable(tex.detach())


def test_disabled_by_environment_variable():
    code = "import torchenv._kernels.native as n, torch; print(n.available())"
    r = subprocess.run([sys.executable, "-c", code], env={"TORCHENV_NATIVE": "0", "PATH": ""},
                       capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "False"


def test_failed_build_warns_and_falls_back(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    monkeypatch.setenv("TORCHENV_CACHE", str(tmp_path))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert native._build() is None
    assert any("fall back to torch" in str(w.message) for w in caught)
    assert not list(tmp_path.iterdir())  # no half-written library left behind
