"""The library without the application: with the app extra's packages absent, ``import torchenv`` and every
layer run, and what does need one of them fails with an error that names the extra.

A fresh interpreter sees a copy of this environment's site-packages without those packages (links to every
other entry, no ``site`` processing), which is what a ``pip install torchenv`` without extras leaves; the
README's set-up is also run in a fresh virtual environment by hand (closing note).
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

# Top-level names of the app extra (and the test and ray extras), as they appear in site-packages.
APP_PACKAGES = ("OpenImageIO", "onnx", "onnxscript", "onnxruntime", "trimesh", "matplotlib", "tqdm", "ray", "scipy")
ROOT = Path(__file__).resolve().parents[1]


def _top(entry: str) -> str:
    """The distribution or package an entry of site-packages belongs to: ``onnx-1.17.dist-info`` -> ``onnx``."""
    name = entry.split(".dist-info")[0].split(".egg-info")[0]
    return name.rsplit("-", 1)[0] if ".dist-info" in entry or ".egg-info" in entry else name.split(".")[0]


@pytest.fixture(scope="module")
def lean_path(tmp_path_factory) -> str:
    shadow = tmp_path_factory.mktemp("lean-site")
    blocked = {p.lower() for p in APP_PACKAGES}
    for site in dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]]):
        for entry in os.listdir(site):
            if _top(entry).lower() in blocked or entry.endswith(".pth") or (shadow / entry).exists():
                continue
            (shadow / entry).symlink_to(os.path.join(site, entry))
    return os.pathsep.join([str(ROOT), str(shadow)])


def _run(lean_path: str, code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": lean_path, "PYTHONNOUSERSITE": "1"}
    head = f"import sys\nBLOCKED = {APP_PACKAGES!r}\n"
    return subprocess.run([sys.executable, "-S", "-c", head + textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=600, env=env, cwd=ROOT)


def test_every_layer_runs_without_the_app_packages(lean_path):
    r = _run(lean_path, """
        for name in BLOCKED:
            try:
                __import__(name)
            except ImportError:
                pass
            else:
                raise AssertionError(f"{name} is importable: the environment is not lean")
        import torch, torchenv
        import torchenv.core, torchenv.light, torchenv.nn, torchenv.render, torchenv.augment
        from torchenv.render.raster import Camera, rasterize
        from torchenv.render.mesh import Mesh, vertex_normals
        from torchenv.augment import RandomEquirectRotation, RandomPerspectiveView, RandomEnvironmentLighting
        torch.manual_seed(0)
        cube = torchenv.default_cube_map(8)
        equi = torchenv.CubeToEquirect(8)(cube)
        assert torchenv.EquirectToCube(8, "area")(equi).shape == (1, 6, 3, 8, 8)
        dirs = torch.randn(1, 5, 7, 3)
        assert torchenv.RadialSample("bilinear")(equi, dirs).shape == (1, 3, 5, 7)
        assert torchenv.CubeSample("bilinear")(cube, dirs).shape == (1, 3, 5, 7)
        pyr = torchenv.PoleAwareMipPyramid()(equi)
        env = torchenv.prepare_texture(pyr)
        assert torchenv.RadialSample("linear-mipmap-linear")(env, dirs, lod=1.5).isfinite().all()
        n = torch.nn.functional.normalize(torch.randn(1, 3, 6, 6), dim=1)
        mask = torch.ones(1, 1, 6, 6)
        assert torchenv.ObjectMipLevel(8)(n, mask).shape == (1,)
        normals = n.permute(0, 2, 3, 1)
        assert torchenv.DiffuseIrradiance(order=2)(equi, normals).shape == (1, 3, 6, 6)
        spec = torchenv.SpecularPrefilter()(equi)
        assert torchenv.specular_sample(spec, normals, roughness=0.3).shape == (1, 3, 6, 6)
        d, pdf = torchenv.EnvironmentSampler(equi).sample(16)
        assert d.shape == (1, 16, 3) and pdf.shape == (1, 16)
        assert torchenv.brdf_lut(8).shape == (2, 8, 8)
        assert torchenv.SphericalConv2d(3, 4, 3)(equi).shape == (1, 4, 8, 16)
        assert torchenv.CubePad(1)(cube).shape[-1] == 10
        assert torchenv.EquirectToPerspective((6, 6), fov=90)(equi, torch.eye(3)[None]).shape == (1, 3, 6, 6)
        assert RandomEquirectRotation(p=1.0)(equi).shape == equi.shape
        lit, _ = RandomEnvironmentLighting(equi)(n, mask)
        assert lit.shape == (1, 3, 6, 6)
        assert RandomPerspectiveView((4, 4))(equi).shape == (1, 3, 4, 4)
        cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0)
        v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]])
        mesh = Mesh(v, torch.tensor([[0, 1, 2]]))
        g = rasterize(mesh.vertices, mesh.faces, cam, 16, 16, vertex_normals(mesh))
        shading_env = torchenv.ShadingEnvironment(equirect=equi)
        img = torchenv.DeferredShading(shading_env)(g.normal, g.mask, cam.rays(16, 16))
        assert img.shape == (1, 3, 16, 16) and img.isfinite().all()
        pbr = torchenv.DeferredShading(shading_env)(g.normal, g.mask, cam.rays(16, 16),
                                                    albedo=torch.ones(1, 3, 16, 16), roughness=0.5, metallic=1.0)
        assert pbr.isfinite().all()
        blocked = [m for m in sys.modules if m.split(".")[0] in BLOCKED]
        assert not blocked, blocked
        print("ok")
    """)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]


def test_what_needs_an_app_package_names_the_extra(lean_path):
    r = _run(lean_path, """
        import torch
        for what in ("import torchenv.io", "from torchenv.render.mesh import make_sphere; make_sphere(1)",
                     "from torchenv.export import export_onnx; "
                     "export_onnx(torch.nn.Identity(), (torch.ones(1),), 'x.onnx')",
                     "from torchenv.export import run_onnx; run_onnx('x.onnx')"):
            try:
                exec(what)
            except ImportError as e:
                assert 'pip install "torchenv[app]"' in str(e), (what, str(e))
            else:
                raise AssertionError(f"{what} ran without the app extra")
        print("ok")
    """)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]


def test_the_command_line_without_the_app_extra_says_which_extra(lean_path):
    r = _run(lean_path, """
        import sys
        from torchenv.app.cli import main
        sys.exit(main(["convert", "@default", "sky.exr", "--quiet"]))
    """)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, r.stderr[-3000:]
    assert "not installed" in lines[0] and 'pip install "torchenv[app]"' in lines[0]
