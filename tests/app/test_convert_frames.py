"""``torchenv convert --frame TOOL`` / ``--from-frame TOOL``: the CLI applies :func:`torchenv.core.frames.convert_frame`
to the output (in its format) and to the input (in its format), refuses a tool that does not read the format."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchenv import io
from torchenv.app.cli import main
from torchenv.core.frames import convert_frame
from torchenv.core.geometry import equirect_dirs
from torchenv.testing.reference import smooth_env


def _equi(path: Path, h: int = 16) -> torch.Tensor:
    tex = smooth_env(equirect_dirs(h, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0).float()
    io.write_image(path, tex[0])
    return io.read_map(path, "equirect")[1]


def _err_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("tool,to", [("blender", "equirect"), ("unreal", "equirect"), ("unity", "cube"),
                                     ("pbrt", "equal-area"), ("threejs", "cube")])
def test_frame_is_the_library_function_on_the_output(tmp_path, capsys, tool, to):
    src = tmp_path / "sky.exr"
    tex = _equi(src)
    plain, turned = tmp_path / "plain.exr", tmp_path / "turned.exr"
    size = ["--height", "16"] if to == "equirect" else (["--face-size", "8"] if to == "cube" else ["--size", "16"])
    if to == "equirect":  # equirect to equirect is a copy, then turned
        assert main(["convert", str(src), str(turned), "--to", to, "--frame", tool, "--quiet"]) == 0
        want = convert_frame(tex, "torchenv", tool, "equirect")
    else:
        assert main(["convert", str(src), str(plain), "--to", to, *size, "--quiet"]) == 0
        assert main(["convert", str(src), str(turned), "--to", to, *size, "--frame", tool, "--quiet"]) == 0
        want = convert_frame(io.read_map(plain, to)[1], "torchenv", tool, to)
    got = io.read_map(turned, to)[1]
    assert got.shape == want.shape
    assert torch.equal(got, want.to(got.dtype))  # the same function; EXR float32 stores it exactly
    capsys.readouterr()


def test_from_frame_undoes_frame(tmp_path):
    src = tmp_path / "sky.exr"
    tex = _equi(src)
    there, back = tmp_path / "for_blender.exr", tmp_path / "back.exr"
    assert main(["convert", str(src), str(there), "--from", "equirect", "--to", "equirect", "--frame", "blender",
                 "--quiet"]) == 0
    assert not torch.equal(io.read_map(there, "equirect")[1], tex)  # the half turn moved texels
    assert main(["convert", str(there), str(back), "--from", "equirect", "--to", "equirect",
                 "--from-frame", "blender", "--quiet"]) == 0
    assert torch.equal(io.read_map(back, "equirect")[1], tex)  # a gather and its inverse: bit for bit


def test_refusals(tmp_path, capsys):
    src = tmp_path / "sky.exr"
    _equi(src)
    out = tmp_path / "out.exr"
    assert main(["convert", str(src), str(out), "--to", "octahedral", "--size", "8", "--frame", "pbrt"]) == 2
    line = _err_line(capsys)
    assert "--frame pbrt" in line and "octahedral" in line and "equal-area" in line
    assert main(["convert", "@default", str(out), "--to", "equirect", "--from-frame", "blender"]) == 2
    assert "embedded" in _err_line(capsys)
    with pytest.raises(SystemExit):
        main(["convert", str(src), str(out), "--frame", "maya"])
    assert "maya" in capsys.readouterr().err
    assert not out.exists()
