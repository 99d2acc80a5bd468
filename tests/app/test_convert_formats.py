"""Issue 22, the command line: ``torchenv convert`` to and from every format, the format guessed from the shape
and the name or refused, perspective mirror balls (``--ball-fov``) and masks (``--mask``), directory jobs.

References: the closed-form embedded scene (:func:`torchenv.core.procedural.sky`) at each format's texel
directions, the closed-form ``smooth_env`` for round trips (PSNR >= 40 dB at the same texel count, the issue's
target), and the library's conversions for the wiring of each option.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import torch

from torchenv import io
from torchenv.app import convert as app_convert
from torchenv.app.cli import build_parser, main
from torchenv.core.ball import perspective_mirrorball
from torchenv.core.geometry import cube_dirs, equirect_dirs
from torchenv.core.procedural import sky
from torchenv.core.projection import convert, get_projection
from torchenv.testing.reference import psnr, smooth_env

SQUARE = ["angular", "mirrorball", "octahedral", "equal-area"]
PROJ = [*SQUARE, "dual-paraboloid"]
NAMED = {"angular": "sky_probe", "mirrorball": "sky_ball", "octahedral": "sky_oct", "equal-area": "sky_equal-area",
         "dual-paraboloid": "sky_dp", "cube": "sky_cube", "equirect": "sky"}
ROUND_TRIP_DB = 40.0


def _run(capsys, *args: str) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _smooth_equi(h: int) -> torch.Tensor:
    return smooth_env(equirect_dirs(h, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0).float()


def _size_args(fmt: str, size: int) -> list[str]:
    return [{"equirect": "--height", "cube": "--face-size"}.get(fmt, "--size"), str(size)]


def _read(path: Path, fmt: str) -> torch.Tensor:
    got, tex = io.read_map(path, fmt)
    assert got == fmt
    return tex


# --------------------------------------------------------------------------------------------- every format


@pytest.mark.parametrize("fmt", PROJ)
def test_the_embedded_environment_in_every_format_is_the_scene_at_each_texel(fmt, tmp_path: Path, capsys):
    out = tmp_path / f"d_{fmt}.exr"
    code, stdout, err = _run(capsys, "convert", "@default", out, "--to", fmt, "--size", 24)
    assert code == 0, err
    assert "embedded -> " + fmt in stdout
    proj = get_projection(fmt)
    tex = _read(out, fmt)
    assert tex.shape == (1, 3, *proj.shape(24))
    valid = proj.valid_mask(24)
    want = sky(proj.texel_dirs(24, torch.float32)).permute(2, 0, 1).unsqueeze(0).double()  # as baked
    torch.testing.assert_close(tex[..., valid].double(), want[..., valid], rtol=1e-5, atol=1e-5)
    assert (tex[..., ~valid] == 0).all()
    # area: each texel the solid-angle-weighted mean of the scene over 4 x 4 sub-texels
    code, _, err = _run(capsys, "convert", "@default", tmp_path / "a.exr", "--to", fmt, "--size", 6, "--mode", "area")
    assert code == 0, err
    fine = sky(proj.texel_dirs(24, torch.float32)).permute(2, 0, 1).double()
    w = proj.texel_solid_angle(24)
    h6, w6 = proj.shape(6)
    num = (fine * w).reshape(3, h6, 4, w6, 4).sum((2, 4))
    den = w.reshape(h6, 4, w6, 4).sum((1, 3))
    area = _read(tmp_path / "a.exr", fmt)[0].double()
    ok = den > 0
    torch.testing.assert_close(area[:, ok], (num / den.clamp_min(1e-300))[:, ok], rtol=1e-4, atol=1e-4)


def test_the_embedded_environment_as_a_cube_map_is_the_scene_at_each_texel(tmp_path: Path, capsys):
    assert _run(capsys, "convert", "@default", tmp_path / "c.exr", "--to", "cube", "--face-size", 8)[0] == 0
    cube = io.read_cube(tmp_path / "c.exr")
    want = sky(cube_dirs(8)).permute(0, 3, 1, 2)
    torch.testing.assert_close(cube[0], want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("fmt", [*PROJ, "cube"])
@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_every_format_from_an_equirect_file_and_back(fmt, mode, tmp_path: Path, capsys):
    h = 32
    src = tmp_path / "sky.exr"
    equi = _smooth_equi(h)
    io.write_equirect(src, equi)
    mid = tmp_path / f"{NAMED[fmt]}.exr"
    code, _, err = _run(capsys, "convert", src, mid, "--to", fmt, "--mode", mode)
    assert code == 0, err
    # Without a size option the texel count is kept (equirect <-> cube: the face size is the height).
    size = {"dual-paraboloid": h, "cube": h}.get(fmt, round(h * math.sqrt(2)))
    proj = app_convert.CubeStrip() if fmt == "cube" else get_projection(fmt)
    got = _read(mid, fmt)
    assert (got.shape[-2:] if fmt != "cube" else (got.shape[-2], 6 * got.shape[-1])) == proj.shape(size)
    if fmt != "cube":
        torch.testing.assert_close(got, convert(equi, "equirect", fmt, size, mode), rtol=0, atol=0)
    back = tmp_path / "back.exr"
    # The name tells the format (sky_ball.exr, ...): guessed; --from says it for the second round.
    code, _, err = _run(capsys, "convert", mid, back, "--to", "equirect", "--height", h, "--mode", mode)
    assert code == 0, err
    assert psnr(io.read_equirect(back), equi, peak=float(equi.max())) >= ROUND_TRIP_DB
    anon = tmp_path / "anon.exr"
    os.link(mid, anon)
    code, _, err = _run(capsys, "convert", anon, tmp_path / "back2.exr", "--from", fmt, "--height", h,
                        "--mode", mode)
    assert code == 0, err
    assert torch.equal(io.read_equirect(tmp_path / "back2.exr"), io.read_equirect(back))


@pytest.mark.parametrize("pair", [("octahedral", "mirrorball"), ("dual-paraboloid", "cube"), ("cube", "angular")])
def test_between_two_other_formats_directly(pair, tmp_path: Path, capsys):
    a, b = pair
    src = tmp_path / f"{NAMED[a]}.exr"
    _run(capsys, "convert", "@default", src, "--to", a, *_size_args(a, 16))
    code, _, err = _run(capsys, "convert", src, tmp_path / "o.exr", "--to", b, *_size_args(b, 12))
    assert code == 0, err
    x = _read(src, a)
    if a == "cube":
        want = convert(app_convert.to_strip(x), app_convert.CubeStrip(), b, 12)
    else:
        want = convert(x, a, app_convert.CubeStrip() if b == "cube" else b, 12)
        want = app_convert.to_cube(want) if b == "cube" else want
    torch.testing.assert_close(_read(tmp_path / "o.exr", b), want, rtol=0, atol=0)


def test_a_cube_through_the_strip_matches_the_cube_lookup_and_its_solid_angles():
    """The cube's strip form: directions and solid angles are the cube's own, the lookup seamless."""
    strip = app_convert.CubeStrip()
    cube = torch.rand(1, 6, 2, 8, 8, dtype=torch.float64)
    # Through the strip to itself at the same size: every texel centre reads itself.
    out = convert(app_convert.to_strip(cube), strip, strip, 8)
    torch.testing.assert_close(app_convert.to_cube(out), cube, rtol=0, atol=1e-12)
    assert float(strip.texel_solid_angle(8).sum()) == pytest.approx(4 * math.pi, rel=1e-13)
    d = strip.texel_dirs(8)
    torch.testing.assert_close(strip.uv_to_dir(strip.texel_uv(8)), d, rtol=0, atol=1e-12)
    torch.testing.assert_close(strip.dir_to_uv(d), strip.texel_uv(8), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------- guessing


@pytest.mark.parametrize(("name", "w", "h", "fmt"), [
    ("sky.exr", 64, 32, "equirect"),
    ("grace_probe.hdr", 40, 40, "angular"),
    ("studio-Angular.exr", 40, 40, "angular"),
    ("chrome_ball_01.exr", 40, 40, "mirrorball"),
    ("MirrorBall.exr", 40, 40, "mirrorball"),
    ("mirror_ball.png", 40, 40, "mirrorball"),
    ("probe_oct.exr", 40, 40, None),  # two formats named: refused
    ("atlas_oct.exr", 40, 40, "octahedral"),
    ("pbrt_equal-area.exr", 40, 40, "equal-area"),
    ("pbrt_equal_area.exr", 40, 40, "equal-area"),
    ("sky_dp.exr", 64, 32, "dual-paraboloid"),
    ("sky_paraboloid.exr", 64, 32, "dual-paraboloid"),
    ("sky_ball.exr", 64, 32, "equirect"),  # a 2:1 image is no ball, whatever its name
    ("sky_dp.exr", 40, 40, None),  # square, and a dual paraboloid is not
    ("octopus.exr", 40, 40, None),  # a word, not a part of one
    ("sky.exr", 40, 40, None),
    ("sky.exr", 64, 48, "cube"),
    ("sky_px.exr", 16, 16, "cube"),
])
def test_the_format_is_guessed_from_the_shape_and_the_name_or_refused(name, w, h, fmt):
    if fmt is None:
        with pytest.raises(io.AmbiguousFormatError, match=r"--from"):
            io.guess_format(name, w, h)
    else:
        assert io.guess_format(name, w, h) == fmt


def test_an_ambiguous_square_image_is_refused_naming_from_and_the_candidates(tmp_path: Path, capsys):
    src = tmp_path / "photo.exr"
    io.write_image(src, torch.rand(3, 8, 8))
    code, _, err = _run(capsys, "convert", src, tmp_path / "o.exr")
    line = _one_line(err)
    assert code == 2 and "--from" in line and str(src) in line
    assert all(f in line for f in SQUARE)
    assert sorted(os.listdir(tmp_path)) == ["photo.exr"]


@pytest.mark.parametrize(("fmt", "shape", "words"), [
    ("mirrorball", (8, 16), "a mirrorball map must be S x S (square)"),
    ("dual-paraboloid", (8, 8), "a dual-paraboloid map must be 2S x S"),
    ("octahedral", (6, 8), "an octahedral map must be S x S"),
    ("equirect", (8, 8), "an equirect map must be 2:1"),
    ("cube", (8, 16), "fits no cube layout"),
])
def test_a_wrong_aspect_for_from_is_refused_naming_the_expected_shape(fmt, shape, words, tmp_path: Path, capsys):
    src = tmp_path / "x.exr"
    io.write_image(src, torch.rand(3, *shape))
    code, _, err = _run(capsys, "convert", src, tmp_path / "o.exr", "--from", fmt)
    line = _one_line(err)
    assert code == 2 and words in line and f"{shape[1]}x{shape[0]}" in line, line


@pytest.mark.parametrize("option", ["--from", "--to"])
def test_an_unknown_format_is_refused_by_the_parser(option, tmp_path: Path, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["convert", "a.exr", "b.exr", option, "fisheye"])
    assert e.value.code == 2 and "invalid choice: 'fisheye'" in capsys.readouterr().err


def test_size_options_apply_to_their_own_formats_only(tmp_path: Path, capsys):
    src = tmp_path / "sky.exr"
    io.write_equirect(src, _smooth_equi(8))
    oct_ = tmp_path / "m_oct.exr"
    assert _run(capsys, "convert", src, oct_, "--to", "octahedral", "--size", 12)[0] == 0
    refused = [
        ([src, tmp_path / "o1.exr", "--to", "octahedral", "--height", 8], "converts to an octahedral map (use --size"),
        ([src, tmp_path / "o2.exr", "--to", "equirect", "--size", 8], "converts to an equirect map (use --height"),
        ([src, tmp_path / "o3.exr", "--size", 8], "converts to a cube map (use --face-size"),
        ([oct_, tmp_path / "o4.exr", "--to", "octahedral", "--size", 16], "already an octahedral map of side 12"),
        ([src, tmp_path / "o5.exr", "--to", "cube", "--ball-fov", 30], "--ball-fov is for mirror-ball inputs"),
        ([oct_, tmp_path / "o6.exr", "--layout", "hcross", "--from", "octahedral"], "--layout hcross is a cube"),
        ([tmp_path / "m_oct.exr", tmp_path / "o7.exr", "--ball-fov", 180], "--ball-fov must be in (0, 180)"),
        (["@default", tmp_path / "o8.exr", "--from", "mirrorball"], "embedded environment"),
    ]
    for args, words in refused:
        code, _, err = _run(capsys, "convert", *args, "--quiet")
        assert code == 2 and words in _one_line(err), (args, err)
    assert sorted(os.listdir(tmp_path)) == ["m_oct.exr", "sky.exr"]
    # The same size is a copy, not a resize.
    assert _run(capsys, "convert", oct_, tmp_path / "same.exr", "--to", "octahedral", "--size", 12)[0] == 0
    assert torch.equal(_read(tmp_path / "same.exr", "octahedral"), _read(oct_, "octahedral"))


# --------------------------------------------------------------------------------------------- balls and masks


def test_a_perspective_ball_photo_converts_with_its_field_of_view(tmp_path: Path, capsys):
    ball = perspective_mirrorball(35.0)
    s = 48
    photo = smooth_env(ball.texel_dirs(s)).permute(2, 0, 1).unsqueeze(0).float()
    src = tmp_path / "photo_ball.exr"
    io.write_map(src, "mirrorball", photo)
    out = tmp_path / "sky.exr"
    code, _, err = _run(capsys, "convert", src, out, "--ball-fov", 35, "--height", 24)
    assert code == 0, err
    got = io.read_equirect(out)
    torch.testing.assert_close(got, convert(photo, ball, "equirect", 24), rtol=0, atol=0)
    # Against the scene itself over the directions the ball shows (two texels' margin from the hidden cap).
    d = equirect_dirs(24, dtype=torch.float64)
    keep = perspective_mirrorball(35.0 + 4 * 180 / 24).sees(d)
    want = smooth_env(d).permute(2, 0, 1).unsqueeze(0)
    assert psnr(got, want, keep, peak=float(want.max())) >= 38.0
    # The orthographic reading of the same photo is measurably wrong: the fov matters.
    assert _run(capsys, "convert", src, tmp_path / "ortho.exr", "--height", 24)[0] == 0
    assert psnr(io.read_equirect(tmp_path / "ortho.exr"), want, keep, peak=float(want.max())) < 30.0
    # Perspective ball -> orthographic ball is a conversion, at the same size too.
    code, _, err = _run(capsys, "convert", src, tmp_path / "o_ball.exr", "--to", "mirrorball", "--ball-fov", 35)
    assert code == 0, err
    torch.testing.assert_close(_read(tmp_path / "o_ball.exr", "mirrorball"), convert(photo, ball, "mirrorball", s),
                               rtol=0, atol=0)


def test_a_mask_keeps_the_photographer_out(tmp_path: Path, capsys):
    s = 32
    proj = get_projection("mirrorball")
    photo = smooth_env(proj.texel_dirs(s)).permute(2, 0, 1).unsqueeze(0).float()
    valid = torch.ones(s, s, dtype=torch.bool)
    valid[10:20, 12:20] = False
    photo[..., ~valid] = 1e4  # the photographer
    photo[..., ~proj.valid_mask(s)] = float("nan")  # outside the ball: never read, so no error
    src, mask = tmp_path / "shot_ball.exr", tmp_path / "mask.png"
    io.write_map(src, "mirrorball", photo)
    io.write_image(mask, valid.float()[None])
    code, _, err = _run(capsys, "convert", src, tmp_path / "o.exr", "--mask", mask, "--height", 16)
    assert code == 0, err
    got = io.read_equirect(tmp_path / "o.exr")
    clean = torch.where(valid & proj.valid_mask(s), photo, torch.zeros_like(photo))
    torch.testing.assert_close(got, convert(clean, "mirrorball", "equirect", 16, mask=valid), rtol=0, atol=0)
    assert torch.isfinite(got).all() and float(got.max()) < 3


@pytest.mark.parametrize("case", ["empty", "outside", "size", "equirect", "is-output"])
def test_bad_masks_are_refused_before_any_work(case, tmp_path: Path, capsys):
    src, mask, out = tmp_path / "b_ball.exr", tmp_path / "m.png", tmp_path / "o.exr"
    io.write_map(src, "mirrorball", torch.rand(1, 3, 16, 16))
    m = torch.zeros(1, 16, 16)
    words = "no valid pixel"
    if case == "outside":
        m[0, 0, 0] = 1  # a corner, outside the disc
    elif case == "size":
        m, words = torch.ones(1, 8, 8), "a mask has one pixel per pixel"
    elif case == "equirect":
        io.write_equirect(src := tmp_path / "sky.exr", torch.rand(1, 3, 8, 16))
        m, words = torch.ones(1, 8, 16), "--mask is for"
    elif case == "is-output":
        m, out, words = torch.ones(1, 16, 16), mask, "is the input"
    io.write_image(mask, m)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    code, _, err = _run(capsys, "convert", src, out, "--mask", mask, "--overwrite")
    line = _one_line(err)
    assert code == 2 and words in line, line
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


# --------------------------------------------------------------------------------------------- directory jobs


def _maps_dir(root: Path) -> Path:
    d = root / "maps"
    d.mkdir()
    io.write_equirect(d / "a.exr", _smooth_equi(8))
    io.write_equirect(d / "b.exr", _smooth_equi(8) * 2)
    io.write_map(d / "c_ball.exr", "mirrorball", torch.rand(1, 3, 12, 12) + 0.1)
    return d


def test_a_directory_job_to_octahedral_plans_every_output_and_resumes(tmp_path: Path, capsys):
    d = _maps_dir(tmp_path)
    out = tmp_path / "out"
    code, stdout, err = _run(capsys, "convert", d, out, "--to", "octahedral", "--size", 10, "--report",
                             tmp_path / "r.json")
    assert code == 0, err
    assert sorted(os.listdir(out)) == ["a.exr", "b.exr", "c_ball.exr"]
    for name, fmt in (("a.exr", "equirect"), ("c_ball.exr", "mirrorball")):
        _, x = io.read_map(d / name, fmt)
        torch.testing.assert_close(_read(out / name, "octahedral"), convert(x, fmt, "octahedral", 10), rtol=0, atol=0)
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["total"] == 3 and report["failed"] == 0
    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    (out / "b.exr").write_bytes(b"damaged")
    code, stdout, err = _run(capsys, "convert", d, out, "--to", "octahedral", "--size", 10, "--resume")
    assert code == 0 and "converted 3 of 3 (2 already complete)" in stdout, (stdout, err)
    assert (out / "a.exr").stat().st_mtime_ns == stamps["a.exr"]
    # An existing output refuses the job before any work.
    code, _, err = _run(capsys, "convert", d, out, "--to", "octahedral", "--size", 10)
    assert code == 2 and "refusing to overwrite" in _one_line(err)


def test_a_directory_with_an_ambiguous_square_image_is_refused_before_any_work(tmp_path: Path, capsys):
    d = _maps_dir(tmp_path)
    io.write_image(d / "photo.exr", torch.rand(3, 8, 8))
    code, _, err = _run(capsys, "convert", d, tmp_path / "out", "--to", "octahedral")
    assert code == 2 and "photo.exr" in _one_line(err) and "--from" in err
    assert not (tmp_path / "out").exists()


def test_the_tasks_travel_as_json_as_the_ray_engine_sends_them(tmp_path: Path, capsys):
    """The Ray engine sends each task as JSON to a worker that runs ``convert_task``: the same bytes."""
    d = _maps_dir(tmp_path)
    mask = tmp_path / "m.png"
    io.write_image(mask, torch.ones(1, 12, 12))
    local, travelled = tmp_path / "local", tmp_path / "travelled"
    for out in (local, travelled):
        args = build_parser().parse_args(["convert", str(d / "c_ball.exr"), str(out) + ".exr", "--ball-fov", "25",
                                          "--mask", str(mask), "--mode", "area", "--height", "6"])
        plan = app_convert.plan_convert(args)
        task = plan.tasks[0] if out == local else json.loads(json.dumps(plan.tasks[0]))
        app_convert.convert_task(task)
    assert Path(str(local) + ".exr").read_bytes() == Path(str(travelled) + ".exr").read_bytes()
