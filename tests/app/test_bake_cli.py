"""``torchenv bake`` end to end through ``cli.main``: one map, a directory of maps, and bad usage."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchenv import io
from torchenv.app.bake import load_bake
from torchenv.app.cli import main
from torchenv.light import irradiance_sh, sh_project

FAST = ["--roughness", "0", "1", "--lut-size", "8", "--quiet"]


def _map(path: Path, seed: int) -> torch.Tensor:
    equi = torch.rand(1, 3, 16, 32, generator=torch.Generator().manual_seed(seed))
    io.write_equirect(path, equi)
    return io.read_equirect(path)


def test_bake_one_map_writes_sh_levels_and_table(tmp_path: Path):
    equi = _map(tmp_path / "env.exr", 0)
    assert main(["bake", str(tmp_path / "env.exr"), str(tmp_path / "out"), *FAST]) == 0
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["brdf_lut.exr", "sh.json", "specular_r0.exr", "specular_r1.exr"]
    sh = json.loads((tmp_path / "out" / "sh.json").read_text())
    f64 = torch.float64
    assert torch.allclose(torch.tensor(sh["radiance"], dtype=f64), sh_project(equi, 2)[0].double(), atol=1e-6)
    assert torch.allclose(torch.tensor(sh["irradiance"], dtype=f64), irradiance_sh(equi, 2)[0].double(), atol=1e-6)
    coeffs, spec, lut = load_bake(tmp_path / "out")
    assert torch.equal(spec.levels[0][0].float(), equi[0])  # roughness 0 is the map itself
    assert lut.shape[-2:] == (8, 8)


def test_bake_refuses_existing_outputs_and_resumes(tmp_path: Path, capsys):
    _map(tmp_path / "env.exr", 0)
    args = ["bake", str(tmp_path / "env.exr"), str(tmp_path / "out"), *FAST]
    assert main(args) == 0
    before = (tmp_path / "out" / "sh.json").stat().st_mtime_ns
    assert main(args) == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert main([*args, "--resume"]) == 0  # complete: skipped
    assert (tmp_path / "out" / "sh.json").stat().st_mtime_ns == before
    (tmp_path / "out" / "sh.json").unlink()  # an interrupted bake (sh.json is written last)
    assert main([*args, "--resume"]) == 0
    assert (tmp_path / "out" / "sh.json").exists()


def test_bake_a_directory_one_subdirectory_per_map_and_a_bad_file_fails_alone(tmp_path: Path, capsys):
    src = tmp_path / "maps"
    src.mkdir()
    _map(src / "a.exr", 1)
    _map(src / "b.exr", 2)
    (src / "c.exr").write_bytes(b"not an image")
    assert main(["bake", str(src), str(tmp_path / "out"), *FAST]) == 1
    err = capsys.readouterr().err
    assert "c.exr" in err and "a.exr" not in err
    for stem in ("a", "b"):
        assert (tmp_path / "out" / stem / "sh.json").exists()
    assert not (tmp_path / "out" / "c").exists() or not (tmp_path / "out" / "c" / "sh.json").exists()


@pytest.mark.parametrize("extra, message", [
    (["--roughness", "0.5", "0.2"], "--roughness"),
    (["--order", "-1"], "--order must be >= 0"),
])
def test_bake_bad_settings_are_usage_errors(tmp_path: Path, capsys, extra, message):
    _map(tmp_path / "env.exr", 0)
    assert main(["bake", str(tmp_path / "env.exr"), str(tmp_path / "out"), "--quiet", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bake_refuses_an_output_inside_the_input_directory(tmp_path: Path, capsys):
    src = tmp_path / "maps"
    src.mkdir()
    _map(src / "a.exr", 1)
    assert main(["bake", str(src), str(src / "baked"), *FAST]) == 2
    assert "inside the input directory" in capsys.readouterr().err
