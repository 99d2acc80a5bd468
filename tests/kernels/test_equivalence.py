"""Every native kernel pinned to its definition: the torch path, on random content.

One matrix: each operator and mode (lookups nearest and bilinear, from the map and from an atlas; both mip
modes over levels of every kind; rotations nearest, bilinear and area; bilinear conversions and area rows in
both directions) x odd sizes x input layouts (contiguous, strided views, a broadcast batch). Every case asserts that
its kernel ran, then compares it with the same call under ``native.disabled()``: within 1e-5, and nearest
lookups pick the same texel, exactly.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable

import pytest
import torch
from torch import Tensor

from torchenv._kernels import native, ops
from torchenv.augment import rotate_equirect, rotation_from_angles
from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
from torchenv.core.sampling import pad_equirect, radial_sample

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")

TOL = 1e-5
LAYOUTS = ["contiguous", "strided", "broadcast"]
# Directions where methods fail: the poles (both zeros), the seam (both zeros of z), the +-X and +-Z axes, zero,
# NaN, inf, tiny and huge vectors.
SPECIAL = torch.tensor([
    [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [-0.0, 1.0, -0.0], [-0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, -0.0],
    [-1.0, 0.3, 0.0], [-1.0, -0.3, -0.0], [1.0, 0.0, 0.0], [1.0, 0.0, -0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0],
    [0.0, 0.0, 0.0], [-0.0, -0.0, -0.0], [math.nan, 0.0, 1.0], [math.inf, 1.0, 0.0], [1e-30, 0.0, 0.0],
    [3e19, 1.0, 0.0], [1e-3, 1.0, 0.0], [-1e-3, -1.0, 1e-3],
])


def _dirs(g: torch.Generator, b: int, h: int, w: int) -> Tensor:
    d = torch.randn(b, h, w, 3, generator=g)
    n = min(len(SPECIAL), b * h * w)
    d.view(-1, 3)[:n] = SPECIAL[:n]
    return d


def _strided(t: Tensor) -> Tensor:
    """The same values in a non-contiguous layout (dims 1 and 2 swapped in memory)."""
    return t.transpose(1, 2).contiguous().transpose(1, 2)


def _layout(t: Tensor, layout: str) -> Tensor:
    """``t`` as the layout names it; ``broadcast`` is its first map expanded over the batch (a stride-0 view)."""
    if layout == "strided":
        return _strided(t)
    if layout == "broadcast":
        return t[:1].expand_as(t)
    return t


# Each case: (rng, layout, size) -> (the call, the kernel it must reach, exact or not). Sizes are odd.


def _lookup(mode: str, atlas: bool = False):
    # atlas: the level-0 block of a padded atlas (what a prepared texture holds), against the plain map's torch
    # path; else the unpadded map (radial_sample).
    def case(g, layout, size):
        h, c = size
        tex = _layout(torch.rand(2, c, h, 2 * h, generator=g), layout)
        d = _layout(_dirs(g, 2, 9, 11), "strided" if layout == "strided" else "contiguous")
        table = torch.tensor([[0.0, 0.0, 2 * h, h]])

        def run() -> Tensor:
            if atlas and native.available():
                return ops.atlas_sample(pad_equirect(tex), table, d, mode, None, 0.0, 0.0)
            return radial_sample(tex, d, mode)

        return run, "te_radial_f32" if atlas else "te_equirect_f32", mode == "nearest"
    return case


def _lods(b: int, h: int, w: int, g: torch.Generator) -> list:
    return [0.0, 1.3, 2.0, 9.0, -3.0, torch.tensor([0.5, 4.2])[:b], torch.rand(b, h, w, generator=g) * 8 - 1,
            torch.rand(1, h, w, generator=g) * 5, torch.tensor(2.5), torch.full((b, h, w), math.nan)]


def _mip(mode: str):
    def case(g, layout, size):
        h, c = size
        pyr = [torch.rand(2, c, max(h >> k, 1), 2 * max(h >> k, 1), generator=g) for k in range(4)]
        pyr = [_layout(t, layout) for t in pyr]
        d = _dirs(g, 2, 7, 9)
        lods = _lods(2, 7, 9, g)

        def run() -> Tensor:
            return torch.stack([radial_sample(pyr, d, mode, lod=lod, bias=0.25) for lod in lods])

        return run, "te_radial_f32", False
    return case


def _rotation(mode: str, k: int = 3):
    def case(g, layout, size):
        h, c = size
        x = _layout(torch.rand(3, c, h, 2 * h, generator=g), layout)
        angles = (torch.rand(3, 3, generator=g) - 0.5) * 300  # general rotations, none about +Y alone
        rot = rotation_from_angles(*angles)
        if layout == "broadcast":
            rot = rot[:1].expand(3, 3, 3)  # the same for the whole batch: one matrix
        return (lambda: rotate_equirect(x, rot, mode, area_samples=k)), "te_equirect_f32", mode == "nearest"
    return case


def _c2e(mode: str):
    def case(g, layout, size):
        s, c = size
        cube = _layout(torch.rand(2, 6, c, s, s, generator=g), layout)
        return (lambda: cube_to_equirect(cube, s - 2, mode)), "te_c2e_f32" if mode == "bilinear" else \
            "te_csr_f32", False
    return case


def _e2c(mode: str):
    def case(g, layout, size):
        h, c = size
        equi = _layout(torch.rand(2, c, h, 2 * h, generator=g), layout)
        return (lambda: equirect_to_cube(equi, h - 2, mode)), "te_e2c_f32" if mode == "bilinear" else \
            "te_csr_f32", False
    return case


CASES: dict[str, Callable] = {
    "equirect_sample-nearest": _lookup("nearest"),
    "equirect_sample-bilinear": _lookup("bilinear"),
    "atlas_sample-nearest": _lookup("nearest", atlas=True),
    "atlas_sample-bilinear": _lookup("bilinear", atlas=True),
    "atlas_sample-linear-mipmap-nearest": _mip("linear-mipmap-nearest"),
    "atlas_sample-linear-mipmap-linear": _mip("linear-mipmap-linear"),
    "equirect_rotate-nearest": _rotation("nearest"),
    "equirect_rotate-bilinear": _rotation("bilinear"),
    "equirect_rotate-area2": _rotation("area", 2),
    "equirect_rotate-area3": _rotation("area", 3),
    "cube_to_equirect-bilinear": _c2e("bilinear"),
    "equirect_to_cube-bilinear": _e2c("bilinear"),
    "convert_rows-cube_to_equirect": _c2e("area"),
    "convert_rows-equirect_to_cube": _e2c("area"),
}
SIZES = [(3, 2), (7, 3), (9, 1), (13, 5)]  # (height or face size, channels): odd sizes, one and several channels;
# 3: conversions to a 1x2 equirect map and to 1x1 faces, where no tap has all its neighbours


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("case", list(CASES))
def test_kernel_equals_torch_path(case, layout, size):
    g = torch.Generator().manual_seed(zlib.crc32(f"{case} {layout} {size}".encode()))
    run, kernel, exact = CASES[case](g, layout, size)
    fn = native.library().functions[kernel]
    before = fn.calls
    out = run()
    assert fn.calls > before, f"{kernel} did not run"
    with native.disabled():
        ref = run()
    assert out.shape == ref.shape and out.dtype == ref.dtype
    assert torch.equal(out.isnan(), ref.isnan()) and not out.isnan().any()
    err = float((out - ref).abs().max())
    assert err == 0.0 if exact else err <= TOL, err


def test_area_rows_equal_the_dense_weights():
    # te_csr_f32 sums the rows of the sparse weights in its own order (sorted rows, SIMD partial sums): against
    # the same weights as a dense float64 matrix, on random content, to float32 rounding of ~100-term sums.
    from torchenv.core.conversion import _area_c2e, _area_e2c

    g = torch.Generator().manual_seed(11)
    cube, equi = torch.rand(2, 6, 3, 9, 9, generator=g), torch.rand(2, 3, 11, 22, generator=g)
    dense = _area_c2e(7, 9, torch.device("cpu"), torch.float32).to_dense().double()  # (7 * 14, 6 * 81)
    want = (cube.double().transpose(1, 2).reshape(6, -1) @ dense.t()).view(2, 3, 7, 14)
    assert float((cube_to_equirect(cube, 7, "area").double() - want).abs().max()) <= 1e-6
    dense = _area_e2c(5, 11, torch.device("cpu"), torch.float32).to_dense().double()  # (6 * 25, 11 * 22)
    want = (equi.double().reshape(6, -1) @ dense.t()).view(2, 3, 6, 5, 5).transpose(1, 2)
    assert float((equirect_to_cube(equi, 5, "area").double() - want).abs().max()) <= 1e-6
