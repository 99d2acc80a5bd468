import math
import os

import pytest
import torch

import torchenv.io as tio
from torchenv.core.geometry import FACE_NAMES, cube_dirs
from torchenv.io import (
    CUBE_LAYOUTS,
    linear_to_srgb,
    read_cube,
    read_env,
    read_equirect,
    read_image,
    srgb_to_linear,
    write_cube,
    write_equirect,
    write_image,
)
from torchenv.testing import shared_data_dir

DATA = shared_data_dir()
GRID = {"hcross": (4, 3), "vcross": (3, 4), "strip-h": (6, 1), "strip-v": (1, 6), "3x2": (3, 2)}


def _hdr(c=3, h=16, w=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(c, h, w, generator=g) * 10


def _unit(c=3, h=16, w=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(c, h, w, generator=g)


def _cube(c=3, s=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, 6, c, s, s, generator=g)


# --- sRGB ---


def test_srgb_hand_values():
    x = torch.tensor([0.0, 0.04045, 0.5, 1.0], dtype=torch.float64)
    expect = torch.tensor([0.0, 0.04045 / 12.92, 0.21404114048223255, 1.0], dtype=torch.float64)
    torch.testing.assert_close(srgb_to_linear(x), expect, rtol=1e-12, atol=1e-12)
    # The standard's breakpoints (0.04045, 0.0031308) disagree by 3e-8, so the inverse is only that close.
    torch.testing.assert_close(linear_to_srgb(expect), x, rtol=0, atol=1e-7)


def test_srgb_round_trip_and_no_clamp():
    x = torch.linspace(-2.0, 5.0, 1001, dtype=torch.float64)
    torch.testing.assert_close(srgb_to_linear(linear_to_srgb(x)), x, rtol=1e-7, atol=1e-7)
    assert linear_to_srgb(torch.tensor(4.0)) > 1 and srgb_to_linear(torch.tensor(-0.5)) < 0


# --- single images ---


@pytest.mark.parametrize("c", [1, 3, 4, 7])
def test_exr_float_exact(tmp_path, c):
    img = _hdr(c)
    img[0, 0, 0] = 1e30  # far outside half range: float must keep it
    write_image(tmp_path / "a.exr", img)
    out = read_image(tmp_path / "a.exr")
    assert out.dtype == torch.float32 and torch.equal(out, img)


def test_exr_half_precision(tmp_path):
    img = _hdr(3)
    write_image(tmp_path / "a.exr", img, dtype="half")
    torch.testing.assert_close(read_image(tmp_path / "a.exr"), img, rtol=2**-11, atol=2**-24)


def test_tiff_float_and_uint16(tmp_path):
    img = _hdr(5)
    write_image(tmp_path / "a.tif", img)
    assert torch.equal(read_image(tmp_path / "a.tif"), img)
    unit = _unit(3)
    write_image(tmp_path / "b.tiff", unit, dtype="uint16")
    assert (read_image(tmp_path / "b.tiff") - unit).abs().max() <= 0.5 / 65535 + 1e-7


def test_hdr_rgbe_precision(tmp_path):
    img = _hdr(3).abs() + 0.01
    write_image(tmp_path / "a.hdr", img)
    out = read_image(tmp_path / "a.hdr")
    # RGBE shares one exponent per pixel: the error is relative to the pixel's largest channel.
    assert ((out - img).abs() <= img.amax(0, keepdim=True) * 2**-7).all()


@pytest.mark.parametrize("dtype,top", [("uint8", 255), ("uint16", 65535)])
def test_png_quantisation_and_clamp(tmp_path, dtype, top):
    img = _unit(3)
    write_image(tmp_path / "a.png", img, dtype=dtype)
    assert (read_image(tmp_path / "a.png") - img).abs().max() <= 0.5 / top + 1e-7
    special = torch.tensor([-1.0, 2.0, float("nan"), float("inf")]).view(1, 1, 4)
    write_image(tmp_path / "b.png", special, dtype=dtype)
    assert read_image(tmp_path / "b.png").flatten().tolist() == [0.0, 1.0, 0.0, 1.0]


def test_png_srgb_and_alpha(tmp_path):
    img = _unit(4)
    img[3, :, :8] = 0.0  # colour under zero alpha must survive (OIIO would unpremultiply it away)
    write_image(tmp_path / "a.png", img, srgb=True, dtype="uint16")
    raw = read_image(tmp_path / "a.png")
    assert (raw[:3] - linear_to_srgb(img[:3])).abs().max() <= 0.5 / 65535 + 1e-7
    assert (raw[3] - img[3]).abs().max() <= 0.5 / 65535 + 1e-7  # alpha not encoded
    torch.testing.assert_close(read_image(tmp_path / "a.png", srgb=True), img, atol=1e-4, rtol=0)


def test_png_srgb_decode_hand_value(tmp_path):
    write_image(tmp_path / "g.png", torch.full((1, 2, 2), 0.5))  # 8-bit code 128 (0.5 * 255 rounds to even)
    expect = ((128 / 255 + 0.055) / 1.055) ** 2.4
    assert read_image(tmp_path / "g.png", srgb=True)[0, 0, 0].item() == pytest.approx(expect, abs=1e-6)


def test_jpeg_loose(tmp_path):
    y, x = torch.meshgrid(torch.linspace(0, 1, 32), torch.linspace(0, 1, 64), indexing="ij")
    img = torch.stack([x, y, (x + y) / 2])
    write_image(tmp_path / "a.jpg", img)
    assert (read_image(tmp_path / "a.jpg") - img).abs().mean() < 0.02


# --- errors and safety ---


@pytest.mark.parametrize("ext", ["exr", "jpg", "png"])
def test_truncated_file(tmp_path, ext):
    # OIIO returns no pixels for a cut EXR, but a partly decoded array (and only has_error) for a cut JPEG.
    path = tmp_path / f"cut.{ext}"
    write_image(path, _unit(3, 64, 128))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(OSError, match=rf"cut\.{ext}.*(missing|Premature|end of file)"):
        read_image(path)


def test_missing_and_non_image(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.exr"):
        read_image(tmp_path / "nope.exr")
    for name in ("notes.txt", "fake.exr"):
        (tmp_path / name).write_text("not an image\n")
        with pytest.raises(OSError, match=name):
            read_image(tmp_path / name)


def test_refuse_overwrite(tmp_path):
    path = tmp_path / "a.exr"
    write_image(path, _hdr(3))
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="a.exr"):
        write_image(path, _hdr(3, seed=1))
    assert path.read_bytes() == before
    write_image(path, _hdr(3, seed=1), overwrite=True)
    assert torch.equal(read_image(path), _hdr(3, seed=1))
    assert os.listdir(tmp_path) == ["a.exr"]  # no temporary files left behind


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OSError):
        write_image(tmp_path / "file" / "a.exr", _hdr(3))  # parent is a file

    real = tio.images._oiio_write

    def write_then_fail(tmp, *args):
        real(tmp, *args)
        assert os.path.exists(tmp) and os.path.basename(tmp).startswith(".a.tmp-") and tmp.endswith(".exr")
        raise RuntimeError("disk full")

    monkeypatch.setattr(tio.images, "_oiio_write", write_then_fail)
    with pytest.raises(RuntimeError):
        write_image(tmp_path / "a.exr", _hdr(3))
    assert sorted(os.listdir(tmp_path)) == ["file"]

    monkeypatch.setattr(tio.images, "_oiio_write", real)
    write_image(tmp_path / "a.exr", _hdr(3))
    before = (tmp_path / "a.exr").read_bytes()
    monkeypatch.setattr(tio.images, "_oiio_write", write_then_fail)
    with pytest.raises(RuntimeError):
        write_image(tmp_path / "a.exr", _hdr(3, seed=1), overwrite=True)
    assert (tmp_path / "a.exr").read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["a.exr", "file"]


def test_faces_write_all_or_nothing(tmp_path, monkeypatch):
    calls = []
    real = tio.images._oiio_write

    def fail_fourth(tmp, *args):
        calls.append(tmp)
        if len(calls) == 4:
            raise OSError("disk full")
        real(tmp, *args)

    monkeypatch.setattr(tio.images, "_oiio_write", fail_fourth)
    with pytest.raises(OSError, match="disk full"):
        write_cube(tmp_path / "env_{face}.exr", _cube(), layout="faces")
    assert os.listdir(tmp_path) == []
    monkeypatch.setattr(tio.images, "_oiio_write", real)

    (tmp_path / "env_nz.exr").write_text("keep")
    with pytest.raises(FileExistsError, match="env_nz.exr"):
        write_cube(tmp_path / "env.exr", _cube(), layout="faces")
    assert os.listdir(tmp_path) == ["env_nz.exr"] and (tmp_path / "env_nz.exr").read_text() == "keep"


@pytest.mark.parametrize(
    "name,img,kw,err,match",
    [
        ("a.exr", torch.zeros(16, 32), {}, ValueError, r"\(C, H, W\).*\(16, 32\)"),
        ("a.exr", torch.zeros(1, 3, 16, 32), {}, ValueError, r"\(C, H, W\)"),
        ("a.exr", torch.zeros(3, 16, 32, dtype=torch.uint8), {}, TypeError, "floating.*uint8"),
        ("a.exr", [[0.0]], {}, TypeError, "Tensor.*list"),
        ("a.hdr", torch.zeros(4, 16, 32), {}, ValueError, r"C in \(3,\).*\(4, 16, 32\)"),
        ("a.png", torch.zeros(5, 16, 32), {}, ValueError, r"\(5, 16, 32\)"),
        ("a.jpg", torch.zeros(4, 16, 32), {}, ValueError, r"\(4, 16, 32\)"),
        ("a.png", torch.zeros(3, 16, 32), {"dtype": "half"}, ValueError, "uint8 or uint16.*'half'"),
        ("a.xyz", torch.zeros(3, 16, 32), {}, ValueError, "'.xyz'"),
    ],
)
def test_bad_inputs(tmp_path, name, img, kw, err, match):
    with pytest.raises(err, match=match):
        write_image(tmp_path / name, img, **kw)
    assert os.listdir(tmp_path) == []


def test_bad_env_tensors(tmp_path):
    with pytest.raises(ValueError, match=r"\(1, C, H, 2H\).*\(3, 16, 16\)"):
        write_equirect(tmp_path / "e.exr", torch.zeros(3, 16, 16))
    with pytest.raises(ValueError, match=r"\(2, 3, 8, 16\)"):
        write_equirect(tmp_path / "e.exr", torch.zeros(2, 3, 8, 16))
    with pytest.raises(ValueError, match=r"\(1, 6, C, S, S\).*\(1, 5, 3, 8, 8\)"):
        write_cube(tmp_path / "c.exr", torch.zeros(1, 5, 3, 8, 8))
    with pytest.raises(ValueError, match="unknown cube layout 'cross'"):
        write_cube(tmp_path / "c.exr", _cube(), layout="cross")
    assert os.listdir(tmp_path) == []


# --- environment maps ---


def test_equirect_round_trip_and_aspect(tmp_path):
    equi = _hdr(3, 8, 16)[None]
    write_equirect(tmp_path / "e.exr", equi)
    assert torch.equal(read_equirect(tmp_path / "e.exr"), equi)
    write_equirect(tmp_path / "f.exr", equi[0], dtype="half")
    assert read_equirect(tmp_path / "f.exr").shape == (1, 3, 8, 16)
    write_image(tmp_path / "sq.exr", _hdr(3, 8, 8))
    with pytest.raises(ValueError, match=r"sq\.exr.*8x8.*2:1"):
        read_equirect(tmp_path / "sq.exr")


@pytest.mark.parametrize("layout", list(GRID))
def test_cube_layout_round_trip(tmp_path, layout):
    cube = _cube(c=4)
    path = tmp_path / f"{layout}.exr"
    write_cube(path, cube, layout=layout)
    cols, rows = GRID[layout]
    assert read_image(path).shape == (4, rows * 8, cols * 8)
    assert torch.equal(read_cube(path, layout=layout), cube)
    assert torch.equal(read_cube(path), cube)  # detected from the aspect
    assert read_env(path)[0] == "cube" and torch.equal(read_env(path)[1], cube)


def test_cube_faces_round_trip(tmp_path):
    cube = _cube(c=1)
    write_cube(tmp_path / "a_{face}.exr", cube[0], layout="faces")
    write_cube(tmp_path / "b.exr", cube, layout="faces")
    assert sorted(os.listdir(tmp_path)) == sorted(f"{p}_{f}.exr" for p in "ab" for f in FACE_NAMES)
    assert torch.equal(read_image(tmp_path / "b_pz.exr"), cube[0, 4])
    for path in ("a_{face}.exr", "a_px.exr", "b_nz.exr"):
        assert torch.equal(read_cube(tmp_path / path), cube)
        assert torch.equal(read_cube(tmp_path / path, layout="faces"), cube)
        kind, env = read_env(tmp_path / path)
        assert kind == "cube" and torch.equal(env, cube)


def test_cross_tiles_by_hand(tmp_path):
    # Face i holds the constant i, except -Z which holds a ramp so its rotation is visible.
    cube = torch.arange(6.0).view(6, 1, 1, 1).expand(6, 1, 4, 4).clone()
    cube[5, 0] = torch.arange(16.0).view(4, 4) + 100
    write_cube(tmp_path / "h.exr", cube, layout="hcross")
    img = read_image(tmp_path / "h.exr")[0]
    tiles = {(r, c): img[r * 4 : r * 4 + 4, c * 4 : c * 4 + 4] for r in range(3) for c in range(4)}
    assert (tiles[1, 1] == 4).all()  # +Z in the middle
    assert (tiles[1, 0] == 1).all() and (tiles[1, 2] == 0).all() and torch.equal(tiles[1, 3], cube[5, 0])
    assert (tiles[0, 1] == 2).all() and (tiles[2, 1] == 3).all() and (tiles[0, 0] == 0).all()
    write_cube(tmp_path / "v.exr", cube, layout="vcross")
    img = read_image(tmp_path / "v.exr")[0]
    assert img.shape == (16, 12) and (img[4:8, 4:8] == 4).all()
    assert torch.equal(img[12:16, 4:8], cube[5, 0].flip(0, 1))  # -Z rotated by 180 degrees
    assert img[12, 4].item() == 115.0  # its last texel now top left


@pytest.mark.parametrize("layout", ["hcross", "vcross"])
def test_cross_is_continuous(tmp_path, layout):
    """With GL face orientation, neighbouring pixels of a cross point in neighbouring directions."""
    s = 16
    dirs = cube_dirs(s).permute(0, 3, 1, 2)  # (6, 3, S, S) unit direction of every texel
    write_cube(tmp_path / "d.exr", dirs, layout=layout)
    img = read_image(tmp_path / "d.exr")
    filled = img.norm(dim=0) > 0.5
    for dim in (1, 2):
        a, b = img.narrow(dim, 0, img.shape[dim] - 1), img.narrow(dim, 1, img.shape[dim] - 1)
        both = filled.narrow(dim - 1, 0, filled.shape[dim - 1] - 1) & filled.narrow(
            dim - 1, 1, filled.shape[dim - 1] - 1
        )
        angle = torch.acos((a * b).sum(0).clamp(-1, 1))[both]
        assert angle.max() < 3 / s, (dim, angle.max())
    assert math.isclose(img[:, s + s // 2, s + s // 2].tolist()[2], 1.0, abs_tol=0.01)  # +Z at row 1 col 1


def test_layout_detection_errors(tmp_path):
    write_image(tmp_path / "odd.exr", torch.zeros(3, 4, 5))
    with pytest.raises(ValueError, match=r"odd\.exr.*5x4.*4:3.*3:4.*6:1.*1:6.*3:2"):
        read_cube(tmp_path / "odd.exr")
    with pytest.raises(ValueError, match=r"5x4"):
        read_env(tmp_path / "odd.exr")
    write_image(tmp_path / "eq.exr", torch.zeros(3, 4, 8))
    with pytest.raises(ValueError, match=r"8x4.*2:1 is an equirect"):
        read_cube(tmp_path / "eq.exr")
    write_cube(tmp_path / "h.exr", _cube(), layout="hcross")
    with pytest.raises(ValueError, match=r"'strip-h' needs 6S x 1S"):
        read_cube(tmp_path / "h.exr", layout="strip-h")
    with pytest.raises(ValueError, match="unknown cube layout"):
        read_cube(tmp_path / "h.exr", layout="cross")
    with pytest.raises(ValueError, match="'faces' needs"):
        read_cube(tmp_path / "h.exr", layout="faces")
    assert CUBE_LAYOUTS == ("hcross", "vcross", "strip-h", "strip-v", "3x2", "faces")


def test_read_env_kinds(tmp_path):
    equi = _hdr(3, 8, 16)[None]
    write_equirect(tmp_path / "e.exr", equi)
    kind, env = read_env(tmp_path / "e.exr")
    assert kind == "equirect" and torch.equal(env, equi)
    assert read_env(tmp_path / "e.exr", layout="equirect")[0] == "equirect"
    write_cube(tmp_path / "c.exr", _cube(), layout="3x2")
    kind, env = read_env(tmp_path / "c.exr")
    assert kind == "cube" and torch.equal(env, _cube())


def test_shared_hdri():
    files = sorted((DATA / "hdri").glob("*.exr"))
    if not files:
        pytest.skip(f"no sample HDRIs in {DATA / 'hdri'}")
    kind, env = read_env(files[0])
    assert kind == "equirect" and env.shape == (1, 3, 256, 512) and env.dtype == torch.float32
    assert torch.isfinite(env).all() and env.abs().max() > 0


def test_the_same_pixels_give_the_same_file_bytes(tmp_path):
    # No capture time in the header: a job rerun (or run on another engine) writes identical files.
    import time

    img = torch.rand(3, 4, 8, generator=torch.Generator().manual_seed(0))
    exts = ("exr", "png", "tif")
    for ext in exts:
        tio.write_image(tmp_path / f"a.{ext}", img)
    time.sleep(1.1)  # a second later: a clock in the header would differ
    for ext in exts:
        tio.write_image(tmp_path / f"b.{ext}", img)
        assert (tmp_path / f"a.{ext}").read_bytes() == (tmp_path / f"b.{ext}").read_bytes(), ext
