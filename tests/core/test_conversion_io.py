"""Huge conversions in bounded memory: maps read and written a strip of rows at a time (``torchenv.io``), with
the same pixels as whole-image reads and writes, in every layout; the fused conversion allocates only its output.

The strip size is made tiny here so that small maps cross many strips (and strips cross cube tiles).
"""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

import torchenv.io as tio
from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
from torchenv.core.finite import NonFiniteError


@pytest.fixture
def tiny_strips(monkeypatch):
    monkeypatch.setattr(tio.images, "_STRIP_BYTES", 700)  # a few rows per strip, and every image over one strip


def _whole(path) -> np.ndarray:
    """The file's pixels ``(H, W, C)`` as OIIO reads them in one call (the reference)."""
    inp = oiio.ImageInput.open(str(path), tio.images._alpha_as_stored())  # alpha as stored (PNG), as torchenv reads
    try:
        spec = inp.spec()
        return np.asarray(inp.read_image(0, 0, 0, spec.nchannels, "float")).reshape(spec.height, spec.width, -1)
    finally:
        inp.close()


def test_equirect_round_trip_in_strips(tmp_path, tiny_strips):
    g = torch.Generator().manual_seed(1)
    equi = torch.randn(1, 3, 13, 26, generator=g) * 4  # HDR values, negative ones too
    tio.write_equirect(tmp_path / "e.exr", equi)
    assert np.array_equal(_whole(tmp_path / "e.exr"), equi[0].permute(1, 2, 0).numpy())
    assert torch.equal(tio.read_equirect(tmp_path / "e.exr"), equi)
    kind, back = tio.read_env(tmp_path / "e.exr")
    assert kind == "equirect" and torch.equal(back, equi)


def test_integer_formats_encode_per_strip_as_whole(tmp_path, tiny_strips):
    g = torch.Generator().manual_seed(2)
    img = torch.rand(4, 9, 18, generator=g) * 1.2 - 0.1  # clamped on write
    tio.write_image(tmp_path / "a.png", img, srgb=True)
    want = np.round(tio.linear_to_srgb(img[:3].clamp(0, 1)).numpy() * 255) / 255
    got = _whole(tmp_path / "a.png").transpose(2, 0, 1)
    assert np.abs(got[:3] - want).max() <= 1e-6
    assert np.abs(got[3] - np.round(img[3].clamp(0, 1).numpy() * 255) / 255).max() <= 1e-6


# Where each GL face (+X, -X, +Y, -Y, +Z, -Z) lies in the packed layouts, as (tile row, tile column), and the
# faces stored turned by 180 degrees: written out here, not taken from the module.
CELLS = {
    "hcross": (((1, 2), (1, 0), (0, 1), (2, 1), (1, 1), (1, 3)), ()),
    "vcross": (((1, 2), (1, 0), (0, 1), (2, 1), (1, 1), (3, 1)), (5,)),
    "3x2": (((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)), ()),
}


@pytest.mark.parametrize("layout", list(CELLS))
def test_packed_cube_layouts_in_strips(tmp_path, tiny_strips, layout):
    g = torch.Generator().manual_seed(3)
    s = 7
    cube = torch.randn(1, 6, 3, s, s, generator=g)
    path = tmp_path / f"c_{layout}.exr"
    tio.write_cube(path, cube, layout=layout)
    img = _whole(path).transpose(2, 0, 1)
    cells, rotated = CELLS[layout]
    used = np.zeros(img.shape[1:], bool)
    for f, (r, c) in enumerate(cells):
        tile = img[:, r * s : (r + 1) * s, c * s : (c + 1) * s]
        face = cube[0, f].flip(-2, -1) if f in rotated else cube[0, f]
        assert np.array_equal(tile, face.numpy()), (layout, f)
        used[r * s : (r + 1) * s, c * s : (c + 1) * s] = True
    assert not img[:, ~used].any()  # unused tiles are 0
    assert torch.equal(tio.read_cube(path, layout=layout), cube)
    kind, back = tio.read_env(path, layout=layout)
    assert kind == "cube" and torch.equal(back, cube)


def test_face_files_in_strips(tmp_path, tiny_strips):
    g = torch.Generator().manual_seed(4)
    cube = torch.randn(1, 6, 2, 9, 9, generator=g)
    tio.write_cube(tmp_path / "env_{face}.exr", cube, layout="faces")
    for f, name in enumerate(("px", "nx", "py", "ny", "pz", "nz")):
        assert np.array_equal(_whole(tmp_path / f"env_{name}.exr"), cube[0, f].permute(1, 2, 0).numpy())
    assert torch.equal(tio.read_cube(tmp_path / "env_{face}.exr"), cube)


def test_unequal_face_files_are_refused_before_reading(tmp_path):
    for f, name in enumerate(("px", "nx", "py", "ny", "pz", "nz")):
        tio.write_image(tmp_path / f"e_{name}.exr", torch.ones(3, 4 if f != 3 else 5, 4))
    with pytest.raises(ValueError, match="e_ny.exr.*faces must be square and equal"):
        tio.read_cube(tmp_path / "e_{face}.exr")


def test_non_finite_texels_found_across_check_slices(tmp_path, monkeypatch):
    # The finiteness check runs in slices: a NaN in the last one is still found and named.
    equi = torch.ones(1, 3, 8, 16)
    equi[0, 2, 7, 15] = float("nan")
    tio.write_equirect(tmp_path / "n.exr", equi)
    with pytest.raises(NonFiniteError, match="1 NaN"):
        tio.read_equirect(tmp_path / "n.exr")


def test_cli_conversion_steps_in_strips_match_in_memory(tmp_path, tiny_strips):
    # What `torchenv convert` does (read, convert, write) through strips gives the in-memory conversion exactly.
    g = torch.Generator().manual_seed(5)
    equi = torch.rand(1, 3, 10, 20, generator=g)
    tio.write_equirect(tmp_path / "in.exr", equi)
    kind, env = tio.load_env(tmp_path / "in.exr")
    tio.write_cube(tmp_path / "cube.exr", equirect_to_cube(env, 6))
    assert torch.equal(tio.read_cube(tmp_path / "cube.exr"), equirect_to_cube(equi, 6))
    kind, cube = tio.load_env(tmp_path / "cube.exr")
    assert kind == "cube"
    tio.write_equirect(tmp_path / "back.exr", cube_to_equirect(cube, 10))
    assert torch.equal(tio.read_equirect(tmp_path / "back.exr"), cube_to_equirect(equirect_to_cube(equi, 6), 10))


def test_tiled_files_read_in_rows_of_tiles(tmp_path, tiny_strips):
    # OpenEXR has no scanline access to tiled files: they are read a row of tiles at a time.
    g = torch.Generator().manual_seed(6)
    arr = torch.randn(37, 74, 3, generator=g).numpy()
    out = oiio.ImageOutput.create(str(tmp_path / "t.exr"))
    spec = oiio.ImageSpec(74, 37, 3, "float")
    spec.tile_width = spec.tile_height = 16
    assert out.open(str(tmp_path / "t.exr"), spec) and out.write_image(arr) and out.close()
    assert np.array_equal(tio.read_image(tmp_path / "t.exr").permute(1, 2, 0).numpy(), arr)
