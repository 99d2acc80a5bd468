"""Issue 9 for the pyramids: ONNX export at every size, caches that never keep the tracer's tensors, and
non-finite texels refused with their counts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.export import Dim

import torchenv.core.mip as mip
from torchenv.core.finite import NonFiniteError, fix_nonfinite
from torchenv.core.mip import (
    PoleAwareMipPyramid,
    cube_mip_chain,
    naive_pyramid,
    pole_aware_pyramid,
    sin_weighted_pyramid,
)
from torchenv.core.sampling import RadialSample

TOL = 1e-4  # as tests/test_onnx.py
# tensors: must stay empty while a graph is captured
DEVICE_CACHES = ("_plan", "_dense", "_graph_plan", "_resample_plan", "_real_dft")
HOST_CACHES = ("_plan_cpu", "_dense_cpu", "_graph_plan_cpu", "_resample_plan_cpu", "_real_dft_cpu")  # numpy


def _caches(names: tuple[str, ...]) -> list:
    return [getattr(mip, n) for n in names if hasattr(mip, n)]


def _clear_caches() -> None:
    for cache in _caches(DEVICE_CACHES + HOST_CACHES):
        cache.cache_clear()


def _stored() -> int:
    return sum(cache.cache_info().currsize for cache in _caches(DEVICE_CACHES))


@pytest.fixture
def graph_mode(monkeypatch):
    """Run the captured-graph path (real DFT matmuls, no device caches) in eager torch."""
    monkeypatch.setattr(mip, "_graph_mode", lambda: True)
    _clear_caches()
    yield
    _clear_caches()


# --------------------------------------------------------------------------------------------- ONNX export


def _export_and_check(tmp_path, height: int, batches: tuple[int, ...], dynamic: bool) -> None:
    from torchenv.export import export_onnx, run_onnx

    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    module = PoleAwareMipPyramid()
    _clear_caches()  # export first, with cold caches
    example = torch.rand(batches[0], 3, height, 2 * height)
    dyn = ({0: Dim("B")},) if dynamic else None
    path = export_onnx(module, (example,), tmp_path / "pyramid.onnx", dyn)
    assert _stored() == 0  # nothing the tracer made was kept
    for batch in batches:
        x = example if batch == batches[0] else torch.rand(batch, 3, height, 2 * height)
        got = run_onnx(path, x)
        with torch.no_grad():
            want = module(x)
        assert len(got) == len(want) == len(mip.level_heights(height))
        for g, w in zip(got, want, strict=True):
            assert type(w) is torch.Tensor and g.shape == tuple(w.shape)
            assert np.isfinite(g).all()
            np.testing.assert_allclose(g, w.numpy(), rtol=0, atol=TOL)


def test_pyramid_exports_at_64x128(tmp_path) -> None:
    """Both row steps (levels 1, 2: the exact rows and the bulk) and the dense small levels, dynamic batch."""
    _export_and_check(tmp_path, 64, (2, 1, 3), dynamic=True)


def test_pyramid_exports_at_an_odd_height(tmp_path) -> None:
    """66 rows: 33 is odd, so level 2 (17 rows, exact pole rows and the bulk) is the resampling step, in real
    DFT matmuls; then the dense small levels."""
    _export_and_check(tmp_path, 66, (1,), dynamic=False)


@pytest.mark.parametrize("height", [75, 33])
def test_odd_steps_graph_path_matches_eager(height: int, graph_mode, monkeypatch) -> None:
    """The resampling step's captured-graph arithmetic (real DFT matmuls) gives the eager FFT path's levels."""
    x = torch.rand(2, 3, height, 2 * height, generator=torch.Generator().manual_seed(height), dtype=torch.float64)
    graph = pole_aware_pyramid(x)
    monkeypatch.setattr(mip, "_graph_mode", lambda: False)
    _clear_caches()
    eager = pole_aware_pyramid(x)
    assert len(graph) == len(mip.level_heights(height))
    for g, e in zip(graph, eager, strict=True):
        assert g.shape == e.shape and (g - e).abs().max() < 1e-12


def test_pyramid_exports_at_512x1024(tmp_path) -> None:
    """Width 1024: the DFT tables of the half rows (512 x 514) keep the model small and the export fast."""
    _export_and_check(tmp_path, 512, (1,), dynamic=False)


@pytest.mark.parametrize("height", [16, 64])
def test_export_before_any_eager_call_leaves_real_caches(height: int) -> None:
    """An export first, then eager calls of that size: real levels, equal to a computation from scratch.

    16 rows is the case that exported before (dense levels only) and then returned fake tensors.
    """
    module = PoleAwareMipPyramid()
    x = torch.rand(1, 3, height, 2 * height)
    _clear_caches()
    torch.export.export(module, (x,))
    assert _stored() == 0
    got = module(x)
    _clear_caches()
    want = module(x)
    assert all(type(t) is torch.Tensor for t in got)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)
    d = torch.nn.functional.normalize(torch.randn(1, 4, 5, 3), dim=-1)
    looked_up = RadialSample("bilinear")(got[2], d)
    torch.testing.assert_close(looked_up, RadialSample("bilinear")(want[2], d), rtol=0, atol=0)
    assert looked_up.abs().min() > 0  # rand() > 0 everywhere: a fake level read back as zeros


def test_a_tracers_tensors_are_never_cached() -> None:
    """Whatever the tracer, a table that is not a plain tensor is returned, never stored."""
    fake = pytest.importorskip("torch._subclasses.fake_tensor")  # only the test reaches into torch's tracer
    kappa = mip.level_kappa(64, 1)
    _clear_caches()
    with fake.FakeTensorMode():
        traced = mip._plan(64, kappa, torch.device("cpu"), torch.float32)
        small = mip._dense(64, 8, kappa, torch.device("cpu"), torch.float32)
    assert type(traced.c1) is not torch.Tensor and type(small) is not torch.Tensor
    assert _stored() == 0
    plan = mip._plan(64, kappa, torch.device("cpu"), torch.float32)
    assert type(plan.c1) is torch.Tensor and type(plan.w_exact) is torch.Tensor
    assert mip._plan(64, kappa, torch.device("cpu"), torch.float32) is plan  # eager calls are cached


# --------------------------------------------------------------------------------------------- the graph path


@pytest.mark.parametrize("height", [32, 64, 96, 256])
def test_graph_path_equals_the_fft_path(graph_mode, monkeypatch, height: int) -> None:
    """The real-valued row filter is the same arithmetic: float64 agreement to rounding, and no cache entry.

    32: every row exact; 64, 256: exact polar rows and the bulk (256: several matmul blocks); 96: padded blocks.
    """
    x = torch.rand(2, 2, height, 2 * height, dtype=torch.float64)
    got, got32 = pole_aware_pyramid(x), pole_aware_pyramid(x.float())
    assert _stored() == 0
    monkeypatch.setattr(mip, "_graph_mode", lambda: False)
    want, want32 = pole_aware_pyramid(x), pole_aware_pyramid(x.float())
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=1e-12)
    for g, w in zip(got32, want32, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=1e-5)


def test_graph_path_with_forced_bulk_blocks(graph_mode, monkeypatch) -> None:
    """The bulk on a small level with two matmul blocks (as tests/test_mip.py's small_blocks), and gradients."""
    monkeypatch.setattr(mip, "_SMALL", 2)
    monkeypatch.setattr(mip, "_POLE_ROWS", 1)
    monkeypatch.setattr(mip, "_BLOCK", 4)
    monkeypatch.setattr(mip, "_DENSE", 1)
    x = torch.rand(1, 2, 16, 32, dtype=torch.float64, requires_grad=True)
    got = pole_aware_pyramid(x, levels=3)
    grad = torch.autograd.grad(sum((t * t).sum() for t in got[1:]), x)[0]
    monkeypatch.setattr(mip, "_graph_mode", lambda: False)
    want = pole_aware_pyramid(x, levels=3)
    want_grad = torch.autograd.grad(sum((t * t).sum() for t in want[1:]), x)[0]
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=1e-12)
    torch.testing.assert_close(grad, want_grad, rtol=0, atol=1e-12)


def test_first_call_in_inference_mode_then_autograd() -> None:
    """A cache filled under ``torch.inference_mode()`` must not hold tensors that autograd cannot save."""
    _clear_caches()
    with torch.inference_mode():
        pole_aware_pyramid(torch.rand(1, 3, 64, 128))
    x = torch.rand(1, 3, 64, 128, requires_grad=True)
    levels = pole_aware_pyramid(x)
    sum(t.sum() for t in levels[1:]).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


# --------------------------------------------------------------------------------------------- non-finite texels


EQUIRECT_PYRAMIDS = (pole_aware_pyramid, naive_pyramid, sin_weighted_pyramid)


@pytest.mark.parametrize("fn", EQUIRECT_PYRAMIDS)
def test_one_inf_texel_is_refused_with_its_count(fn) -> None:
    x = torch.rand(1, 3, 64, 128)
    x[0, 1, 20, 30] = float("inf")  # a clipped sun in a half-float EXR
    x[0, 2, 5, 7] = float("nan")
    x[0, 2, 6, 7] = float("nan")
    before = x.clone()
    with pytest.raises(NonFiniteError, match=r"equi has 2 NaN and 1 inf values .*fix_nonfinite"):
        fn(x)
    torch.testing.assert_close(x, before, equal_nan=True)  # the input is untouched
    fixed, count = fix_nonfinite(x)
    assert count == 3
    levels = fn(fixed)
    assert len(levels) == 7 and all(torch.isfinite(t).all() for t in levels)
    # One level is the map itself: nothing filtered, nothing refused.
    assert fn(x, levels=1)[0] is x


def test_module_and_cube_chain_refuse_too() -> None:
    x = torch.rand(2, 3, 32, 64)
    x[1, 0, 0, 0] = -float("inf")
    with pytest.raises(NonFiniteError, match="0 NaN and 1 inf"):
        PoleAwareMipPyramid()(x)
    cube = torch.rand(1, 6, 3, 8, 8)
    cube[0, 4, 1, 3, 3] = float("nan")
    with pytest.raises(NonFiniteError, match=r"cube has 1 NaN and 0 inf values"):
        cube_mip_chain(cube)
    chain = cube_mip_chain(fix_nonfinite(cube)[0])
    assert len(chain) == 4 and all(torch.isfinite(t).all() for t in chain)


def test_large_finite_hdr_values_are_kept() -> None:
    """Only NaN and inf are refused: a bright (finite) sun passes and stays bright, unclipped."""
    x = torch.rand(1, 1, 32, 64)
    x[0, 0, 10, 20] = 6e4  # near float16's max
    levels = pole_aware_pyramid(x.half())
    assert all(torch.isfinite(t.float()).all() for t in levels)
    assert levels[1].float().max() > 1e3
