"""``torchenv.app.bake``: the files, their contents against the layers that make them, atomic writes, refusals."""

from __future__ import annotations

import json
import math
import threading

import pytest
import torch

from torchenv.app.bake import SH_BASIS, bake, bake_paths, load_bake
from torchenv.core.finite import NonFiniteError
from torchenv.io import read_image
from torchenv.light import brdf_lut, irradiance_sh, sh_project
from torchenv.light.specular import specular_prefilter

ROUGH = (0.0, 0.5, 1.0)


def _env(h: int = 16, seed: int = 0) -> torch.Tensor:
    return torch.rand(1, 3, h, 2 * h, generator=torch.Generator().manual_seed(seed)) * 4


def test_files_and_contents(tmp_path) -> None:
    env = _env()
    paths = bake(env, tmp_path / "out", roughness=ROUGH, lut_size=8, progress=False)
    assert list(paths) == ["sh", "specular_r0", "specular_r0.5", "specular_r1", "brdf_lut"]
    assert all(p.exists() for p in paths.values())
    meta = json.loads(paths["sh"].read_text())
    assert meta["basis"] == SH_BASIS and meta["order"] == 2 and meta["channels"] == 3
    f64 = torch.float64
    assert torch.allclose(torch.tensor(meta["radiance"], dtype=f64), sh_project(env, 2)[0].double(), atol=1e-6)
    assert torch.allclose(torch.tensor(meta["irradiance"], dtype=f64), irradiance_sh(env, 2)[0].double(), atol=1e-6)
    spec = specular_prefilter(env, ROUGH)
    for r, level in zip(ROUGH, spec.levels, strict=True):
        assert torch.allclose(read_image(paths[f"specular_r{r:g}"]), level[0], atol=1e-6)
    lut = read_image(paths["brdf_lut"])
    assert torch.allclose(lut[:2], brdf_lut(8), atol=1e-7) and float(lut[2].abs().max()) == 0
    irr, p, lut2 = load_bake(tmp_path / "out")
    assert p.roughness == ROUGH and irr.shape == (1, 3, 9) and lut2.shape == (2, 8, 8)
    # No temporary files left behind.
    assert sorted(f.name for f in (tmp_path / "out").iterdir()) == sorted(q.name for q in paths.values())


def test_refuses_existing_then_overwrites(tmp_path) -> None:
    bake(_env(), tmp_path, roughness=ROUGH, lut_size=4, progress=False)
    before = (tmp_path / "sh.json").read_text()
    with pytest.raises(FileExistsError):
        bake(_env(seed=1), tmp_path, roughness=ROUGH, lut_size=4, progress=False)
    assert (tmp_path / "sh.json").read_text() == before
    bake(_env(seed=1), tmp_path, roughness=ROUGH, lut_size=4, progress=False, overwrite=True)
    assert (tmp_path / "sh.json").read_text() != before


def test_concurrent_bakes_one_wins(tmp_path) -> None:
    errors: list[BaseException] = []

    def run(seed: int) -> None:
        try:
            bake(_env(seed=seed), tmp_path, roughness=(0.0, 1.0), lut_size=4, progress=False)
        except FileExistsError as e:
            errors.append(e)

    threads = [threading.Thread(target=run, args=(s,)) for s in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(errors) >= 2 or all(p.exists() for p in bake_paths(tmp_path, (0.0, 1.0)).values())
    assert all(p.exists() for p in bake_paths(tmp_path, (0.0, 1.0)).values())
    assert not [f for f in tmp_path.iterdir() if ".tmp-" in f.name]


def test_cube_input_and_progress(tmp_path, capsys) -> None:
    cube = torch.rand(1, 6, 3, 8, 8, generator=torch.Generator().manual_seed(2))
    paths = bake(cube, tmp_path, roughness=(0.0, 1.0), lut_size=4, progress=True)
    assert read_image(paths["specular_r0"]).shape == (3, 8, 16)
    assert "bake" in capsys.readouterr().err  # the tqdm bar


def test_bad_input(tmp_path) -> None:
    bad = _env()
    bad[0, 0, 1, 1] = math.nan
    with pytest.raises(NonFiniteError):
        bake(bad, tmp_path / "a", progress=False)
    assert not (tmp_path / "a" / "sh.json").exists()
    for kw in ({"roughness": (0.5, 0.1)}, {"order": -1}, {"lut_size": 0}, {"window": "box"}):
        with pytest.raises(ValueError):
            bake(_env(), tmp_path / "b", progress=False, **kw)
    with pytest.raises(ValueError, match="one equirect map"):
        bake(torch.rand(2, 3, 8, 16), tmp_path / "c", progress=False)
