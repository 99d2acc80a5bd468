"""The native kernels beyond equality with the torch path (tests/kernels/test_equivalence.py): exactness where
the kernel is better than float32 torch, thread independence, HDR values, and the switches (disabled(),
TORCHENV_NATIVE, a failed build)."""

import math
import subprocess
import sys
import threading
import warnings

import pytest
import torch

from torchenv._kernels import native, ops
from torchenv.augment import rotate_equirect, rotation_from_angles
from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
from torchenv.core.sampling import RadialSample, pad_equirect, radial_sample

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")


def _both(fn):
    out = fn()
    with native.disabled():
        ref = fn()
    return out, ref


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_atlas_and_unpadded_kernels_agree_exactly(mode):
    # A padded atlas (what a prepared texture holds) and the unpadded map (the kernel reads the wrap and the
    # rows across the poles in place) give the same taps, to the last bit.
    g = torch.Generator().manual_seed(0)
    tex, d = torch.rand(2, 3, 16, 32, generator=g), torch.randn(2, 20, 30, 3, generator=g)
    atlas = ops.atlas_sample(pad_equirect(tex), torch.tensor([[0.0, 0.0, 32.0, 16.0]]), d, mode, None, 0.0, 0.0)
    assert torch.equal(atlas, ops.equirect_sample(tex, d, mode))


def test_half_input_and_module():
    g = torch.Generator().manual_seed(1)
    tex, d = torch.rand(2, 3, 16, 32, generator=g).half(), torch.randn(2, 4, 4, 3, generator=g).half()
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


def test_threads_do_not_change_results():
    g = torch.Generator().manual_seed(5)
    big = torch.rand(2, 3, 256, 512, generator=g)
    cube = torch.rand(1, 6, 3, 96, 96, generator=g)
    pyr = [big, big[..., ::2, ::2].contiguous()]
    d = torch.randn(2, 192, 192, 3, generator=g)
    rot = rotation_from_angles(torch.tensor([30.0, -100.0]), torch.tensor([20.0, -80.0]), torch.tensor([5.0, 0.0]))
    calls = [lambda: rotate_equirect(big, rot), lambda: radial_sample(big, d),
             lambda: radial_sample(pyr, d, "linear-mipmap-linear", lod=0.3), lambda: cube_to_equirect(cube, 128),
             lambda: cube_to_equirect(cube, 128, "area"), lambda: equirect_to_cube(big, 96, "area")]
    ref = [f() for f in calls]
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = [f() for f in calls]
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(single, ref, strict=True))


@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_one_row_and_one_texel_sources(mode):
    # A 1x2 equirect map (one row: no texel has a row below) and 1x1 faces: every tap crosses an edge, so there
    # are no neighbour taps (whose reads could leave the map): the border path takes every texel.
    g = torch.Generator().manual_seed(9)
    equi, cube = torch.rand(2, 1, 1, 2, generator=g), torch.rand(2, 6, 1, 1, 1, generator=g)
    lib = native.library()
    fns = [lib.te_e2c_f32, lib.te_c2e_f32] if mode == "bilinear" else [lib.te_csr_f32] * 2
    for fn, call in zip(fns, (lambda: equirect_to_cube(equi, 3, mode), lambda: cube_to_equirect(cube, 2, mode)),
                        strict=True):
        before = fn.calls
        out, ref = _both(call)
        assert (out - ref).abs().max() <= 1e-5
        assert fn.calls > before


def test_infinite_texels_stay_infinite():
    # Weighted mixes, not a + f (b - a): inf - inf would turn an infinite (HDR overflow) texel into NaN.
    e = torch.full((1, 3, 8, 16), math.inf)
    cube = torch.full((1, 6, 3, 4, 4), math.inf)
    pyr = [e, e[..., ::2, ::2]]
    d = torch.randn(1, 6, 6, 3, generator=torch.Generator().manual_seed(6))
    rot = rotation_from_angles(torch.tensor([30.0]), torch.tensor([20.0]), torch.tensor([5.0]))
    for out in (radial_sample(e, d), radial_sample(pyr, d, "linear-mipmap-linear", lod=0.5),
                rotate_equirect(e, rot), cube_to_equirect(cube, 4), equirect_to_cube(e, 4),
                cube_to_equirect(cube, 2, "area")):
        assert torch.isposinf(out).all()


def test_level_plus_bias_rounds_like_torch():
    # lod + bias of a level tensor is a float32 sum in torch: the kernel adds in float32 too, so the level
    # nearest to 0.4 + 0.09999999 (0.5 in float32) is the same.
    g = torch.Generator().manual_seed(7)
    pyr = [torch.rand(1, 3, 16, 32, generator=g), torch.rand(1, 3, 8, 16, generator=g)]
    d = torch.randn(1, 5, 5, 3, generator=g)
    out, ref = _both(lambda: radial_sample(pyr, d, "linear-mipmap-nearest", lod=torch.tensor([0.4]), bias=0.09999999))
    assert (out - ref).abs().max() < 1e-5


def test_disabled_is_per_thread():
    seen = []
    with native.disabled():
        t = threading.Thread(target=lambda: seen.append(native.available()))
        t.start()
        t.join()
        assert not native.available()
    assert seen == [True] and native.available()


def test_gradients_take_the_torch_path():
    tex = torch.rand(1, 2, 8, 16, requires_grad=True)
    d = torch.randn(1, 4, 4, 3)
    fn = native.library().te_equirect_f32
    before = fn.calls
    radial_sample(tex, d).sum().backward()
    assert fn.calls == before and tex.grad is not None and torch.isfinite(tex.grad).all()
    with torch.no_grad():
        radial_sample(tex, d)
    assert fn.calls > before


def test_compiled_code_follows_disabled():
    # disabled() is part of the compiled code's guards: inside the block the model is compiled again, on torch
    # (whose grid_sample_parallel asks the thread count: a graph break, so not fullgraph here).
    m = torch.compile(RadialSample(), backend="eager")
    g = torch.Generator().manual_seed(8)
    tex, d = torch.rand(1, 3, 8, 16, generator=g), torch.randn(1, 4, 4, 3, generator=g)
    fn = native.library().te_equirect_f32
    before = fn.calls
    out = m(tex, d)
    assert fn.calls > before
    before = fn.calls
    with native.disabled():
        ref = m(tex, d)
    assert fn.calls == before and (out - ref).abs().max() < 1e-5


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
