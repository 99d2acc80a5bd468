"""``torchenv demo`` and ``torchenv shade`` end to end through ``cli.main``, and their bad input."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from torchenv import io
from torchenv.app.cli import main
from torchenv.app.demo import (
    DEMO_MODES,
    MONTE_CARLO,
    ORBIT,
    ROUGHNESS_SWEEP,
    demo_camera,
    load_environment,
)
from torchenv.core.procedural import default_cube_map
from torchenv.render.tonemap import tonemap

SMALL = ["--size", "64", "--views", "2", "--env-size", "128"]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "out"
    assert main(["demo", "--out", str(out), *SMALL]) == 0
    return out


def test_demo_writes_frames_sheet_and_summary(demo_dir: Path):
    frames = sorted((demo_dir / "frames").iterdir())
    # every mode, both views, EXR + PNG; and view 0's Monte-Carlo reference
    assert len(frames) == len(DEMO_MODES) * 2 * 2 + 2
    mc = io.read_image(demo_dir / "frames" / f"v0_{MONTE_CARLO}.exr")
    assert mc.shape == (3, 64, 64) and torch.isfinite(mc).all()
    for m in DEMO_MODES:
        exr = io.read_image(demo_dir / "frames" / f"v1_{m.name}.exr")
        png = io.read_image(demo_dir / "frames" / f"v1_{m.name}.png")
        assert exr.shape == (3, 64, 64) and png.shape == (3, 64, 64)
        assert torch.isfinite(exr).all() and exr.max() > 0
    sheet = io.read_image(demo_dir / "contact_sheet.png")
    assert sheet.shape[0] == 3 and sheet.shape[1] > 1000 and sheet.shape[2] > 800
    assert sheet.std() > 0.1  # tiles, not a blank page
    summary = json.loads((demo_dir / "summary.json").read_text())
    assert summary["radial_map"] == [128, 256] and summary["cube_face"] == 128
    assert 15 < summary["stats"]["psnr_cube_vs_radial_object"] < 60
    assert len(summary["stats"]["object_level_bias0"]) == 2
    assert set(summary["seconds"]) >= {"bake", "cube to radial", "pyramids", "rasterize", "shade", "total"}
    assert not list(demo_dir.rglob(".*tmp*"))  # atomic writes leave no temporaries


def test_demo_modes_differ_as_documented(demo_dir: Path):
    def frame(name: str) -> torch.Tensor:
        return io.read_image(demo_dir / "frames" / f"v0_{name}.exr")

    # A larger constant level blurs more: less detail (neighbour differences) on the horse.
    mask = io.read_image(demo_dir / "gbuffer" / "v0_mask.png")[0] > 0.5
    inner = mask[1:, 1:] & mask[:-1, 1:] & mask[1:, :-1]

    def detail(name: str, where: torch.Tensor = inner) -> float:
        img = tonemap(frame(name))
        dx, dy = img[:, 1:, 1:] - img[:, 1:, :-1], img[:, 1:, 1:] - img[:, :-1, 1:]
        return (dx.abs() + dy.abs())[:, where].mean().item()

    levels = [detail(f"flat_const_b{b}") for b in (0, 2, 4)]
    assert levels[0] > levels[1] > levels[2], levels
    # Outside the horse every mode shows the same background (level 0 along V) ...
    bg = frame("radial")[:, ~mask]
    for m in DEMO_MODES:
        if m.options.get("source", "radial") == "radial":
            assert torch.allclose(frame(m.name)[:, ~mask], bg, atol=1e-6), m.name
    # ... and on it the textbook lookup reads other texels than ours.
    assert (frame("orange_book") - frame("ours"))[:, mask].abs().mean() > 0.01
    # A rougher gold horse reflects a blurrier environment: its detail falls along the sweep. Measured 3 pixels
    # inside the silhouette: at the rim the contrast is the BRDF's grazing albedo, not blur (height-correlated
    # Smith keeps grazing views bright, so with the rim in, r = 0.75 has 2% more detail than r = 0.5).
    deep = (-torch.nn.functional.max_pool2d(-mask.float()[None, None], 7, 1, 3))[0, 0, 1:, 1:] > 0.5
    gold = [detail(f"gold_r{round(r * 100)}", inner & deep) for r in ROUGHNESS_SWEEP]
    assert all(a > b for a, b in zip(gold[:-1], gold[1:], strict=True)), gold
    # The Monte-Carlo frame estimates the same integral as the split-sum one (the split-sum's approximation and
    # the order-2 irradiance make the difference), with the same background.
    assert torch.equal(frame(MONTE_CARLO)[:, ~mask], frame("plastic")[:, ~mask])
    summary = json.loads((demo_dir / "summary.json").read_text())
    assert summary["stats"]["psnr_monte_carlo_vs_split_sum_object"] > 20


def test_demo_refuses_to_overwrite(demo_dir: Path, capsys):
    sheet = demo_dir / "contact_sheet.png"
    before = sheet.stat().st_mtime_ns
    assert main(["demo", "--out", str(demo_dir), *SMALL, "--quiet"]) == 2  # refused before any work
    assert "refusing to overwrite" in capsys.readouterr().err
    assert sheet.stat().st_mtime_ns == before


def test_demo_overwrite_and_progress(tmp_path: Path, capsys):
    out = tmp_path / "o"
    args = ["demo", "--out", str(out), "--size", "32", "--views", "1", "--env-size", "32"]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "demo: 100%" in captured.err and "contact_sheet.png" in captured.out  # the bar, then the summary
    assert main([*args, "--overwrite", "--quiet"]) == 0


def test_shade_reproduces_the_demo_frame(demo_dir: Path, tmp_path: Path):
    g = demo_dir / "gbuffer"
    out = tmp_path / "shaded.exr"
    assert main(["shade", "--normals", str(g / "v0_normal.exr"), "--mask", str(g / "v0_mask.png"), "--out", str(out),
                 "--env-size", "128", "--quiet"]) == 0
    want = io.read_image(demo_dir / "frames" / "v0_radial.exr")
    assert torch.allclose(io.read_image(out), want, atol=1e-5)
    # A tone-mapped PNG with another mode; then the refusal to overwrite.
    png = tmp_path / "shaded.png"
    args = ["shade", "--normals", str(g / "v0_normal.exr"), "--mask", str(g / "v0_mask.png"), "--out", str(png),
            "--env-size", "32", "--lod", "pixel", "--bias", "1", "--quiet"]
    assert main(args) == 0
    assert io.read_image(png).shape == (3, 64, 64)
    assert main(args) == 2  # refused before any work


def test_shade_with_an_env_file_and_a_camera(tmp_path: Path):
    from torchenv.render.mesh import make_sphere
    from torchenv.render.raster import Camera, rasterize

    s = make_sphere(3)
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_y_deg=30.0)
    gb = rasterize(s.vertices, s.faces, cam, 40, 40, s.vertices)
    io.write_image(tmp_path / "n.exr", gb.normal[0])
    io.write_image(tmp_path / "m.png", gb.mask[0])
    io.write_cube(tmp_path / "env.exr", default_cube_map(16), layout="vcross")
    out = tmp_path / "o.exr"
    assert main(["shade", "--normals", str(tmp_path / "n.exr"), "--mask", str(tmp_path / "m.png"), "--out", str(out),
                 "--env", str(tmp_path / "env.exr"), "--eye", "0", "0", "3", "--fov", "30", "--source", "cube",
                 "--quiet"]) == 0
    from torchenv.render.shading import shade

    want = shade(gb.normal, gb.mask, cam.rays(40, 40), io.read_cube(tmp_path / "env.exr"), "cube")
    assert torch.allclose(io.read_image(out), want[0], atol=1e-5)


# --------------------------------------------------------------------------------------------- bad input


def _run(capsys, *args) -> tuple[int, str]:
    code = main(list(args))
    return code, capsys.readouterr().err


def test_bad_meshes(tmp_path: Path, capsys):
    base = ["demo", "--size", "16", "--views", "1", "--env-size", "16", "--quiet"]
    code, err = _run(capsys, *base, "--out", str(tmp_path / "a"), "--mesh", str(tmp_path / "missing.obj"))
    assert code == 2 and "--mesh input" in err and "does not exist" in err  # refused before any work
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x01garbage")
    code, err = _run(capsys, *base, "--out", str(tmp_path / "b"), "--mesh", str(junk))
    assert code == 1 and "junk.ply" in err
    points = tmp_path / "points.obj"
    points.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    code, err = _run(capsys, *base, "--out", str(tmp_path / "c"), "--mesh", str(points))
    assert code == 1 and "no triangles" in err
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # only a zero-area triangle
    code, err = _run(capsys, *base, "--out", str(tmp_path / "d"), "--mesh", str(flat))
    assert code == 1 and "zero area" in err
    assert not (tmp_path / "a").exists() or not list((tmp_path / "a").rglob("*.png"))


def test_degenerate_triangles_are_dropped(tmp_path: Path):
    mesh = tmp_path / "tet.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 2 0 0\n"
                    "f 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\nf 1 2 5\n")  # the last one has zero area
    with pytest.warns(UserWarning, match="dropped 1 zero-area"):
        assert main(["demo", "--out", str(tmp_path / "o"), "--size", "24", "--views", "1", "--env-size", "16",
                     "--mesh", str(mesh), "--quiet"]) == 0
    img = io.read_image(tmp_path / "o" / "frames" / "v0_ours.exr")
    assert torch.isfinite(img).all()


def test_environment_layout_that_cannot_be_told(tmp_path: Path, capsys):
    io.write_image(tmp_path / "odd.exr", torch.rand(3, 30, 50))
    code, err = _run(capsys, "demo", "--out", str(tmp_path / "o"), "--size", "16", "--views", "1",
                     "--env", str(tmp_path / "odd.exr"), "--quiet")
    assert code == 1 and "fits no cube layout" in err
    io.write_image(tmp_path / "eq.exr", torch.rand(4, 16, 32))  # RGBA equirect: alpha is dropped
    assert main(["demo", "--out", str(tmp_path / "p"), "--size", "16", "--views", "1",
                 "--env", str(tmp_path / "eq.exr"), "--quiet"]) == 0


def test_shade_gbuffer_sizes_disagree(tmp_path: Path, capsys):
    io.write_image(tmp_path / "n.exr", torch.rand(3, 8, 10))
    io.write_image(tmp_path / "m.png", torch.ones(1, 8, 12))
    code, err = _run(capsys, "shade", "--normals", str(tmp_path / "n.exr"), "--mask", str(tmp_path / "m.png"),
                     "--out", str(tmp_path / "o.exr"), "--env-size", "8")
    assert code == 1 and "(8, 10)" in err and "(8, 12)" in err
    assert not (tmp_path / "o.exr").exists()


def test_shade_zero_and_nan_normals(tmp_path: Path):
    n = torch.zeros(3, 8, 8)
    n[:, :4] = float("nan")
    io.write_image(tmp_path / "n.exr", n)
    io.write_image(tmp_path / "m.png", torch.ones(1, 8, 8))
    assert main(["shade", "--normals", str(tmp_path / "n.exr"), "--mask", str(tmp_path / "m.png"),
                 "--out", str(tmp_path / "o.exr"), "--env-size", "8", "--lod", "pixel", "--quiet"]) == 0
    assert torch.isfinite(io.read_image(tmp_path / "o.exr")).all()


# --------------------------------------------------------------------------------------------- pieces


def test_tonemap_and_cameras():
    assert torch.equal(tonemap(torch.tensor([float("nan"), -1.0])), torch.zeros(2))
    assert tonemap(torch.tensor([1e9])).item() == 1.0
    cam = demo_camera(4)
    assert torch.allclose(cam.eye.norm(dim=-1), torch.full((4,), ORBIT["radius"]))
    assert torch.allclose(demo_camera(1).eye[0], cam.eye[0])  # view 0 is the same for any count
    # View m at azimuth -60 + 90 m degrees from +Z toward +X, 15 degrees up: view 1 at 30 degrees.
    el, az = math.radians(ORBIT["elevation_deg"]), math.radians(30.0)
    want = ORBIT["radius"] * torch.tensor([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
    torch.testing.assert_close(cam.eye[1], want, rtol=0, atol=1e-6)


def test_load_environment_uses_three_channels(tmp_path: Path):
    stages: list[str] = []
    env = load_environment(None, 8, progress=stages.append)
    assert stages == ["bake cube map", "cube -> radial"]
    assert env.cube.shape == (1, 6, 3, 8, 8) and env.equirect.shape == (1, 3, 8, 16)
    grey = torch.rand(1, 4, 8, generator=torch.Generator().manual_seed(0))
    io.write_image(tmp_path / "grey.exr", grey)
    stages.clear()
    env = load_environment(str(tmp_path / "grey.exr"), progress=stages.append)
    assert stages == ["read environment"] and env.cube is None
    assert torch.equal(env.equirect, grey.expand(3, 4, 8)[None])  # one channel: grey RGB
    rgba = torch.rand(4, 4, 8, generator=torch.Generator().manual_seed(1))
    io.write_image(tmp_path / "rgba.exr", rgba)
    assert torch.equal(load_environment(str(tmp_path / "rgba.exr")).equirect, rgba[None, :3])  # alpha dropped


def test_bake_matches_the_procedural_scene():
    from torchenv.core.procedural import sky

    cube = default_cube_map(8)
    from torchenv.core.geometry import cube_dirs

    err = (cube[0].permute(0, 2, 3, 1) - sky(cube_dirs(8, dtype=torch.float64)).float()).abs().amax(-1)
    # float32 directions: only texels whose centre lies on a checker edge of the ground (x / y an integer) flip.
    assert (err < 1e-4).float().mean() > 0.95


def test_scanned_horse(shared_data: Path, tmp_path: Path):
    mesh = shared_data / "mesh" / "horse.ply"
    if not mesh.is_file():
        pytest.skip("no scanned horse")
    assert main(["demo", "--out", str(tmp_path / "o"), "--size", "48", "--views", "1", "--env-size", "16",
                 "--mesh", str(mesh), "--quiet"]) == 0
    mask = io.read_image(tmp_path / "o" / "gbuffer" / "v0_mask.png")
    assert mask.mean() > 0.05
    assert os.path.getsize(tmp_path / "o" / "contact_sheet.png") > 10000
    assert np.isfinite(io.read_image(tmp_path / "o" / "frames" / "v0_flat_pixel_b2.exr").numpy()).all()
