"""The fused bilinear conversions (``te_c2e_f32``, ``te_e2c_f32``): taps computed on the fly, pinned to exact
references, across every border they cross, in bounded memory.

References: the torch path in float64 (the definition, evaluated where float32 rounding of its grid does not
blur the comparison), constant maps (every weight set sums to one, whatever border the taps cross), and the
torch path in float32 at the sizes of the equivalence matrix.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from torchenv._kernels import dispatch, native, ops
from torchenv.core.conversion import cube_to_equirect, equirect_to_cube

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")

TOL = 1e-5
ROOT = Path(__file__).resolve().parents[2]


def _calls(name: str) -> int:
    return native.library().functions[name].calls


@pytest.mark.parametrize("s, c, h", [(1, 1, 1), (2, 3, 5), (5, 2, 4), (8, 1, 17), (11, 3, 11), (32, 2, 63)])
def test_cube_to_equirect_equals_the_float64_definition(s, c, h):
    # Odd and even sizes, outputs finer and coarser than the source, every face edge and cube corner crossed.
    g = torch.Generator().manual_seed(100 * s + h)
    cube = torch.rand(2, 6, c, s, s, generator=g)
    before = _calls("te_c2e_f32")
    out = cube_to_equirect(cube, h)
    assert _calls("te_c2e_f32") > before
    ref = cube_to_equirect(cube.double(), h)  # float64: the torch path (the kernels take float32 only)
    assert out.dtype == torch.float32 and out.shape == (2, c, h, 2 * h)
    assert float((out.double() - ref).abs().max()) <= TOL


@pytest.mark.parametrize("h, c, s", [(1, 1, 1), (2, 3, 3), (5, 2, 4), (9, 1, 7), (16, 3, 9), (31, 2, 16)])
def test_equirect_to_cube_equals_the_float64_definition(h, c, s):
    # Odd face sizes put texel centres exactly on the poles (the +-Y face centres) and on the seam (+X face).
    g = torch.Generator().manual_seed(100 * h + s)
    equi = torch.rand(2, c, h, 2 * h, generator=g)
    before = _calls("te_e2c_f32")
    out = equirect_to_cube(equi, s)
    assert _calls("te_e2c_f32") > before
    ref = equirect_to_cube(equi.double(), s)
    assert out.dtype == torch.float32 and out.shape == (2, 6, c, s, s)
    assert float((out.double() - ref).abs().max()) <= TOL


def test_layouts_give_the_same_maps():
    # Non-contiguous inputs (channels before faces in memory, padded rows, a broadcast batch) read the same texels.
    g = torch.Generator().manual_seed(3)
    cube = torch.rand(2, 6, 3, 7, 7, generator=g)
    equi = torch.rand(2, 3, 6, 12, generator=g)
    want_c2e, want_e2c = ops.cube_to_equirect(cube, 5), ops.equirect_to_cube(equi, 5)
    swapped = cube.transpose(1, 2).contiguous().transpose(1, 2)
    assert torch.equal(ops.cube_to_equirect(swapped, 5), want_c2e)
    padded = torch.zeros(2, 3, 6, 15)
    padded[..., :12] = equi
    assert torch.equal(ops.equirect_to_cube(padded[..., :12], 5), want_e2c)
    assert torch.equal(ops.cube_to_equirect(cube[:1].expand(2, -1, -1, -1, -1), 5), want_c2e[:1].expand(2, -1, -1, -1))
    assert torch.equal(ops.equirect_to_cube(equi[:1].expand(2, -1, -1, -1), 5), want_e2c[:1].expand(2, -1, -1, -1, -1))
    flipped = cube.flip(-1)  # negative strides: a copy, the same values
    assert torch.equal(ops.cube_to_equirect(flipped, 5), ops.cube_to_equirect(flipped.contiguous(), 5))


@pytest.mark.parametrize("s", [1, 2, 3, 6])
def test_constant_maps_stay_constant_across_every_border(s):
    # Each output texel is a convex mix (corner borders: the mean of three texels); a constant map stays constant
    # at face edges, cube corners, the seam and the poles, whatever the sizes.
    cube = torch.full((1, 6, 2, s, s), 0.7)
    equi = torch.full((1, 2, s, 2 * s), 0.7)
    for h in (1, 2, 3, 2 * s + 1):
        assert float((ops.cube_to_equirect(cube, h) - 0.7).abs().max()) <= 1e-6
        assert float((ops.equirect_to_cube(equi, h) - 0.7).abs().max()) <= 1e-6


def test_cube_corner_reads_the_three_faces_meeting_there():
    # One texel set at the +X+Y+Z cube corner of each of its three faces: the equirect texel looking along
    # (1, 1, 1) mixes the border texel that holds their mean, exactly as the padded atlas of the torch path does.
    s = 4
    cube = torch.zeros(1, 6, 1, s, s)
    cube[0, 0, 0, 0, 0] = 3.0  # +X: s = (1 - z) / 2 -> 0 at z = +1, t = (1 - y) / 2 -> 0 at y = +1
    cube[0, 2, 0, s - 1, s - 1] = 3.0  # +Y: s = (x + 1) / 2, t = (z + 1) / 2
    cube[0, 4, 0, 0, s - 1] = 3.0  # +Z: s = (x + 1) / 2, t = (1 - y) / 2
    for h in (4, 9, 24):
        out = ops.cube_to_equirect(cube, h)
        assert float((out.double() - cube_to_equirect(cube.double(), h)).abs().max()) <= TOL


def test_other_dtypes_and_gradients_take_the_torch_path():
    g = torch.Generator().manual_seed(5)
    cube = torch.rand(1, 6, 2, 5, 5, generator=g)
    before = _calls("te_c2e_f32")
    out64 = cube_to_equirect(cube.double(), 4)
    grad = cube_to_equirect(cube.clone().requires_grad_(), 4)
    assert _calls("te_c2e_f32") == before and grad.requires_grad
    assert float((cube_to_equirect(cube, 4).double() - out64).abs().max()) <= TOL
    assert dispatch.convert_bilinear(cube.double(), "equirect", 4) is None


def test_infinite_and_nan_texels_stay_where_they_are():
    # Weighted sums (not a + f (b - a)): an infinite texel gives inf where it is read, never NaN elsewhere.
    cube = torch.rand(1, 6, 1, 6, 6, generator=torch.Generator().manual_seed(8))
    cube[0, 1, 0, 2, 3] = float("inf")
    out = ops.cube_to_equirect(cube, 12)
    assert torch.isposinf(out).any() and not out.isnan().any()
    assert torch.equal(torch.isinf(out), torch.isinf(cube_to_equirect(cube.double(), 12)))


_MEMORY_CHILD = textwrap.dedent("""
    import resource, sys, torch
    sys.path.insert(0, sys.argv[1])
    from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
    to, n = sys.argv[2], int(sys.argv[3])
    torch.set_num_threads(1)
    x = torch.rand(1, 6, 3, n, n) if to == "equirect" else torch.rand(1, 3, n, 2 * n)
    # the first call loads the library: warm up on a tiny map, so that only the conversion itself is measured
    cube_to_equirect(torch.rand(1, 6, 3, 2, 2), 2) if to == "equirect" else equirect_to_cube(torch.rand(1, 3, 2, 4), 2)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    out = cube_to_equirect(x, 2 * n) if to == "equirect" else equirect_to_cube(x, n // 2)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(peak - base, out.numel() * 4)
""")


@pytest.mark.parametrize("to", ["equirect", "cube"])
def test_conversion_allocates_only_its_output(to):
    # 6x512^2 -> 1024x2048 and 1024x2048 -> 6x512^2 (RGB float32, 25 / 19 MB out) in a fresh process: the peak
    # resident memory grows by the output and no more than 16 MiB (no tables, grids or padded copies).
    n = 512 if to == "equirect" else 1024
    r = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(ROOT), to, str(n)], capture_output=True,
                       text=True, timeout=120, check=True)
    grew, out_bytes = map(int, r.stdout.split())
    assert grew <= out_bytes + (16 << 20), (grew, out_bytes)


def _vm_flags(address: int) -> list[str] | None:
    """The VmFlags of this process's mapping that holds ``address`` (Linux ``/proc/self/smaps``)."""
    inside = False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()[0]
        if "-" in head and ":" not in head:  # a mapping's first line: "start-end perms ..."
            lo, hi = (int(x, 16) for x in head.split("-"))
            inside = lo <= address < hi
        elif inside and head == "VmFlags:":
            return line.split()[1:]
    return None


@pytest.mark.skipif(not Path("/sys/kernel/mm/transparent_hugepage/enabled").exists(),
                    reason="no transparent huge pages (Linux with THP only)")
def test_large_outputs_ask_for_huge_pages_small_ones_do_not():
    # te_advise_huge marks a fresh large output MADV_HUGEPAGE ("hg" in its mapping's VmFlags) before the
    # kernel writes it; a small one, which may share its pages with other allocations, is not advised.
    advise = native.library().functions["te_advise_huge"]
    before = advise.calls
    big = ops.cube_to_equirect(torch.rand(1, 6, 3, 64, 64), 2048)  # 3 x 2048 x 4096 floats: 96 MiB, mmapped
    assert advise.calls == before + 1
    flags = _vm_flags(big.data_ptr() + big.numel() * 2)  # the middle of the output
    assert flags is not None and "hg" in flags, flags
    ops.cube_to_equirect(torch.rand(1, 6, 1, 4, 4), 8)
    assert advise.calls == before + 1
