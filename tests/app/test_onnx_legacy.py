"""The legacy exporter, ``torch.onnx.export(..., dynamo=False)`` (the jit tracer), on every public layer.

Each layer either gives a model that onnxruntime loads and that matches eager torch (max abs difference <= 1e-4)
on other inputs than the traced ones, edge-case directions included, or is refused with a message that names
what to export instead. The traced sizes are fixed (no dynamic axes); the exporter's default opset is used, as
callers of ``torch.onnx.export`` get it.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from collections.abc import Callable

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv.augment.lighting import RandomEnvironmentLighting
from torchenv.augment.rotation import EquirectRotation, RandomEquirectRotation
from torchenv.augment.views import RandomPerspectiveView
from torchenv.core.conversion import CubeToEquirect, EquirectToCube
from torchenv.core.geometry import rotation_from_angles
from torchenv.core.lod import ObjectMipLevel, PixelLod
from torchenv.core.mip import CubeMipChain, PoleAwareMipPyramid, pole_aware_pyramid
from torchenv.core.sampling import CubeSample, RadialSample
from torchenv.light.brdf import BrdfLutSample, brdf_lut
from torchenv.light.irradiance import DiffuseIrradiance
from torchenv.light.specular import SpecularPrefilter, SpecularSample, specular_prefilter
from torchenv.nn.padding import CubePad, SphericalPad
from torchenv.nn.perspective import EquirectToPerspective
from torchenv.nn.stitch import PerspectiveToEquirect
from torchenv.render.shading import DeferredShading, ShadePbr, ShadePyramid, image_lighting

ort = pytest.importorskip("onnxruntime")

TOL = 1e-4
NAN, INF = float("nan"), float("inf")
# (2, 6, 3): the poles, the seam with both zeros, x = +-0, zero, NaN and inf vectors.
EDGES = torch.tensor(
    [
        [(0, 2, 0), (0, -2, 0), (-1, 0, 0.0), (-1, 0, -0.0), (-0.0, 0, 1), (1, -0.0, 1)],
        [(1, 1, 1), (-1, -1, 0.3), (0, 0, 0), (NAN, 0, 0), (1, NAN, 1), (INF, 0, 0)],  # no nearest-texel ties
    ]
)


def _dirs(batch: int = 1) -> Tensor:
    """``(batch, 3, 6, 3)``: the edge cases, then a row of random directions."""
    return torch.cat([EDGES.expand(batch, -1, -1, -1), torch.randn(batch, 1, 6, 3)], 1)


def _gbuffer(b: int = 1, h: int = 4, w: int = 5) -> tuple[Tensor, Tensor, Tensor]:
    n = F.normalize(torch.randn(b, 3, h, w), dim=1)
    n[0, :, 0, :3] = torch.tensor([[0.0, 0, 0], [0, 1, 0], [-1, 0, 0]]).T  # see-through, the pole, the seam
    return n, (torch.rand(b, 1, h, w) > 0.2).float(), torch.randn(b, h, w, 3)


def _materials(b: int = 1, h: int = 4, w: int = 5) -> tuple[Tensor, Tensor, Tensor]:
    return torch.rand(b, 3, h, w), torch.rand(b, 1, h, w), torch.rand(b, 1, h, w)


def _rotation() -> Tensor:
    return rotation_from_angles(torch.rand(1) * 360, torch.rand(1) * 60 - 30, torch.rand(1) * 20)


def _lit_args() -> tuple:
    lit = image_lighting(torch.rand(1, 3, 16, 32), roughness=(0.0, 0.5, 1.0), lut_size=8)
    return (*_gbuffer(), *_materials(), lit.irradiance, list(lit.specular.levels), lit.lut)


# name -> (a fresh module, a function drawing its inputs): the trace sees one draw, onnxruntime another.
LAYERS: dict[str, tuple[Callable[[], nn.Module], Callable[[], tuple]]] = {
    "RadialSample": (RadialSample, lambda: (torch.rand(1, 3, 8, 16), _dirs())),
    "RadialSample-nearest": (lambda: RadialSample("nearest"), lambda: (torch.rand(1, 3, 8, 16), _dirs())),
    "RadialSample-trilinear": (lambda: RadialSample("linear-mipmap-linear"),
                               lambda: (pole_aware_pyramid(torch.rand(1, 3, 16, 32)), _dirs(),
                                        torch.rand(1, 3, 6) * 4 - 0.5)),
    "CubeSample": (CubeSample, lambda: (torch.rand(1, 6, 3, 4, 4), _dirs())),
    "CubeSample-trilinear": (lambda: CubeSample("linear-mipmap-linear"),
                             lambda: ([torch.rand(1, 6, 3, 4, 4), torch.rand(1, 6, 3, 2, 2)], _dirs(),
                                      torch.rand(1, 3, 6) * 2)),
    "CubeToEquirect": (lambda: CubeToEquirect(8), lambda: (torch.rand(2, 6, 3, 4, 4),)),
    "CubeToEquirect-area": (lambda: CubeToEquirect(8, "area"), lambda: (torch.rand(2, 6, 3, 4, 4),)),
    "EquirectToCube": (lambda: EquirectToCube(4), lambda: (torch.rand(2, 3, 8, 16),)),
    "EquirectToCube-area": (lambda: EquirectToCube(4, "area"), lambda: (torch.rand(2, 3, 8, 16),)),
    "PixelLod": (lambda: PixelLod(64), lambda: (_dirs(),)),
    "ObjectMipLevel": (lambda: ObjectMipLevel(64), lambda: (torch.randn(1, 3, 6, 6), torch.ones(1, 1, 6, 6))),
    "PoleAwareMipPyramid": (PoleAwareMipPyramid, lambda: (torch.rand(1, 3, 8, 16),)),
    "CubeMipChain": (CubeMipChain, lambda: (torch.rand(1, 6, 3, 4, 4),)),
    "BrdfLutSample": (BrdfLutSample, lambda: (brdf_lut(8), torch.rand(1, 4, 4), torch.rand(1, 4, 4))),
    "DiffuseIrradiance": (DiffuseIrradiance, lambda: (torch.rand(1, 3, 8, 16), _dirs())),
    "DiffuseIrradiance-exact": (lambda: DiffuseIrradiance(method="exact"),
                                lambda: (torch.rand(1, 3, 4, 8), _dirs())),
    "DeferredShading": (lambda: DeferredShading(torch.rand(1, 3, 16, 32), lod="pixel"), _gbuffer),
    "DeferredShading-cube": (lambda: DeferredShading(torch.rand(1, 6, 3, 8, 8), source="cube", lod="pixel"),
                             _gbuffer),
    "DeferredShading-object": (lambda: DeferredShading(torch.rand(1, 3, 16, 32), lod="object", fresnel=True),
                               _gbuffer),
    "DeferredShading-orange-book": (lambda: DeferredShading(torch.rand(1, 3, 16, 32), lookup="orange-book",
                                                            lod="pixel"), _gbuffer),
    "DeferredShading-materials": (lambda: DeferredShading(torch.rand(1, 3, 8, 16), roughness_levels=(0.0, 1.0),
                                                          lut_size=8), lambda: (*_gbuffer(), *_materials())),
    "ShadePyramid": (lambda: ShadePyramid(lod="pixel", background=False),
                     lambda: (*_gbuffer(), pole_aware_pyramid(torch.rand(1, 3, 16, 32)))),
    "ShadePbr": (lambda: ShadePbr((0.0, 0.5, 1.0)), _lit_args),
    "EquirectToPerspective": (lambda: EquirectToPerspective((6, 8), fov=100.0),
                              lambda: (torch.rand(1, 3, 16, 32), _rotation())),
    "PerspectiveToEquirect": (lambda: PerspectiveToEquirect(8),
                              lambda: (torch.rand(1, 2, 3, 8, 8), torch.tensor([[4.0, 0, 3.5], [0, 4, 3.5], [0, 0, 1]])
                                       .expand(1, 2, 3, 3), torch.stack([torch.eye(3), _rotation()[0]])[None])),
    "SphericalPad": (lambda: SphericalPad((1, 1, 2, 2)), lambda: (torch.rand(1, 3, 8, 16),)),
    "CubePad": (lambda: CubePad(2), lambda: (torch.rand(1, 6, 3, 4, 4),)),
    "EquirectRotation": (lambda: EquirectRotation(rotation_from_angles(torch.tensor([30.0]), torch.tensor([10.0]),
                                                                       torch.tensor([5.0]))),
                         lambda: (torch.rand(1, 3, 8, 16),)),
}

# name -> (a fresh module, its inputs, the refusal's message): layers with no graph form.
REFUSED: dict[str, tuple[Callable[[], nn.Module], Callable[[], tuple], str]] = {
    "RandomEquirectRotation": (lambda: RandomEquirectRotation(yaw=180.0, p=1.0), lambda: (torch.rand(1, 3, 8, 16),),
                               r"random.*torchenv\.augment\.EquirectRotation.*torchenv\.export\.export_onnx"),
    "RandomPerspectiveView": (lambda: RandomPerspectiveView((6, 8)), lambda: (torch.rand(1, 3, 16, 32),),
                              r"random.*EquirectToPerspective.*torchenv\.export\.export_onnx"),
    "RandomEnvironmentLighting": (lambda: RandomEnvironmentLighting(torch.rand(2, 3, 8, 16)),
                                  lambda: _gbuffer()[:2], r"random.*ShadePyramid.*torchenv\.export\.export_onnx"),
    "SpecularPrefilter": (lambda: SpecularPrefilter((0.0, 0.5)), lambda: (torch.rand(1, 3, 16, 32),),
                          r"complex FFTs.*ShadePbr.*torchenv\.export\.export_onnx"),
    # A dataclass input: the jit tracer itself refuses it, naming the type, before forward runs.
    "SpecularSample": (SpecularSample, lambda: (specular_prefilter(torch.rand(1, 3, 8, 16), (0.0, 1.0)), _dirs(),
                                                torch.rand(1, 3, 6)), r"unsupported type: PrefilteredSpecular"),
}


def _flat(args) -> list[Tensor]:
    out = []
    for a in args:
        out += _flat(a) if isinstance(a, list | tuple) else [a] if isinstance(a, Tensor) else []
    return out


def _legacy_export(module: nn.Module, args: tuple, path) -> None:
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")  # the tracer's warnings about sizes and Python values fixed in the trace
        torch.onnx.export(module.eval(), args, str(path), dynamo=False)


@pytest.mark.parametrize("name", list(LAYERS))
def test_legacy_export_matches_eager(tmp_path, name: str) -> None:
    make, draw = LAYERS[name]
    torch.manual_seed(sum(map(ord, name)))
    module = make()
    path = tmp_path / "legacy.onnx"
    _legacy_export(module, draw(), path)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    args = draw()  # other values than the traced ones
    inputs = _flat(args)
    names = [i.name for i in session.get_inputs()]
    assert len(names) == len(inputs)
    got = session.run(None, dict(zip(names, (t.numpy() for t in inputs), strict=True)))
    with torch.no_grad():
        want = module(*args)
    want = _flat(want if isinstance(want, list | tuple) else [want])
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.shape == tuple(w.shape)
        assert np.isfinite(g).all()
        np.testing.assert_allclose(g, w.numpy(), rtol=0, atol=TOL)


@pytest.mark.parametrize("name", list(REFUSED))
def test_legacy_export_refuses_layers_without_a_graph(tmp_path, name: str) -> None:
    make, draw, message = REFUSED[name]
    with pytest.raises(RuntimeError, match=message):
        _legacy_export(make(), draw(), tmp_path / "refused.onnx")
    assert not (tmp_path / "refused.onnx").exists()
