"""ONNX export: the layers run in onnxruntime as in eager torch (max abs difference <= 1e-4).

Directions include the poles, the seam with both signs of zero, ``x = +-0`` and ``y = -0``, zero, NaN and inf
vectors; every export has a dynamic batch (and dynamic direction-image sizes for the samplers) and is run on
other sizes than the example's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.export import Dim

from torchenv.core.conversion import CubeToEquirect, EquirectToCube
from torchenv.core.sampling import CubeSample, RadialSample, _cube_atlas_border, _cube_border_ids
from torchenv.export import MIN_OPSET, export_onnx, run_onnx
from torchenv.light import irradiance
from torchenv.light.irradiance import DiffuseIrradiance, _crossed_bound, _texel_tables
from torchenv.render.shading import DeferredShading, ShadingEnvironment

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

TOL = 1e-4
BATCH, ROWS, COLS = Dim("B"), Dim("h"), Dim("w")
NAN, INF = float("nan"), float("inf")
NORTH = (0.0, 1.0, 0.0)

# (4, 6, 3): where the exported atan2 and signed zeros could go wrong.
RADIAL_EDGES = torch.tensor(
    [
        # poles, scaled, with signed zeros
        [(0, 2, 0), (0, -2, 0), (0, 1e-3, 0), (-0.0, -0.5, -0.0), (0.0, 3, -0.0), (-0.0, -3, 0.0)],
        # the seam: z = +-0 with x < 0 (and the opposite meridian)
        [(-1, 0, 0.0), (-1, 0, -0.0), (-2, 0.7, 0.0), (-2, -0.7, -0.0), (1, 0, 0.0), (1, 0, -0.0)],
        # x = +-0 with z != 0, and y = -0
        [(0, 0, 1), (-0.0, 0, 1), (0.0, 0.5, -1), (-0.0, -0.5, -1), (1, -0.0, 1), (-1, -0.0, -1)],
        # degenerate: zero, NaN and inf vectors
        [(0, 0, 0), (-0.0, -0.0, -0.0), (NAN, 0, 0), (1, NAN, 1), (NAN, NAN, NAN), (INF, 0, 0)],
    ]
)
# (3, 6, 3): cube face edges and corners (ties between axes), face centres, degenerate vectors.
CUBE_EDGES = torch.tensor(
    [
        [(1, 1, 0), (1, 1, 1), (-1, -1, -1), (1, -1, 0), (0, 1, 1), (-1, 0, -1)],
        [(1, 1, -1), (-2, 2, 2), (0.5, -0.5, 0.5), (0, -1, 1), (-1, 1, -0.0), (1, 0, 0)],
        [(0, 0, -1), (0, 0, 0), (NAN, 0, 0), (0, INF, 0), (-0.0, -0.0, -0.0), (0, -1, 0)],
    ]
)
DEGENERATE = RADIAL_EDGES[3]  # the rows of RADIAL_EDGES that must give the north-pole lookup


def _dirs(edges: Tensor, batch: int, rows: int) -> Tensor:
    """Directions ``(batch, len(edges) + rows, 6, 3)``: the edge cases, then random ones."""
    return torch.cat([edges.expand(batch, -1, -1, -1), torch.randn(batch, rows, edges.shape[1], 3)], 1)


def _check(path, module: nn.Module, *inputs) -> np.ndarray:
    """Assert that the ONNX model and eager torch agree on ``inputs``, finitely; return the ONNX output."""
    flat = [t for x in inputs for t in (x if isinstance(x, list) else [x])]
    got = run_onnx(path, *flat)[0]
    with torch.no_grad():
        want = module(*inputs).numpy()
    assert got.shape == want.shape
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    return got


def _cube(batch: int, size: int = 4, channels: int = 3) -> Tensor:
    return torch.rand(batch, 6, channels, size, size)


# --------------------------------------------------------------------------------------------- samplers


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_radial_sample(tmp_path, mode: str) -> None:
    module = RadialSample(mode)
    dyn = ({0: BATCH}, {0: BATCH, 1: ROWS, 2: COLS})
    path = export_onnx(module, (torch.rand(2, 3, 8, 16), _dirs(RADIAL_EDGES, 2, 1)), tmp_path / "r.onnx", dyn)
    # The example's sizes, then other batches and direction images (the edge cases in each).
    for batch, rows, cols in ((2, 1, 6), (3, 3, 5), (1, 0, 6)):
        tex = torch.rand(batch, 3, 8, 16)
        got = _check(path, module, tex, _dirs(RADIAL_EDGES, batch, rows)[..., :cols, :])
        north = module(tex, torch.tensor(NORTH).expand(batch, 1, 1, 3)).numpy()[:, :, 0, 0]
        # Zero and non-finite directions look up the north pole; the seam has one value for both zeros.
        for j in range(cols):
            np.testing.assert_allclose(got[:, :, 3, j], north, rtol=0, atol=TOL)
        np.testing.assert_allclose(got[:, :, 1, 0], got[:, :, 1, 1], rtol=0, atol=TOL)
        np.testing.assert_allclose(got[:, :, 0, 0], got[:, :, 0, 4], rtol=0, atol=TOL)  # both +Y


def test_radial_signed_zeros_in_reference_runtime(tmp_path) -> None:
    """onnxruntime's Where drops the sign of a selected -0; the ONNX reference runtime keeps it.

    The exported atan2 (Atan(y / x) and comparisons) is wrong for x = -0, y = -0 and at the south pole, which
    only the guards in ``dir_to_lonlat`` fix; this checks them where signed zeros reach the atan2 intact.
    """
    reference = pytest.importorskip("onnx.reference")
    module = RadialSample("bilinear")
    tex, dirs = torch.rand(1, 2, 8, 16), RADIAL_EDGES.unsqueeze(0)
    # The reference GridSample knows only the opset-20 mode names.
    path = export_onnx(module, (tex, dirs), tmp_path / "radial20.onnx", opset=20)
    with np.errstate(divide="ignore"):  # the exported atan2 divides by zero on the axis, as intended
        got = reference.ReferenceEvaluator(str(path)).run(None, {"tex": tex.numpy(), "dirs": dirs.numpy()})[0]
    np.testing.assert_allclose(got, module(tex, dirs).numpy(), rtol=0, atol=TOL)
    _check(path, module, tex, dirs)  # and opset 20 in onnxruntime


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_cube_sample(tmp_path, mode: str) -> None:
    module = CubeSample(mode)
    # Export first with cold caches: the index tables must be built as real tensors, not the tracer's fakes.
    _cube_border_ids.cache_clear()
    _cube_atlas_border.cache_clear()
    dyn = ({0: BATCH}, {0: BATCH, 1: ROWS, 2: COLS})
    path = export_onnx(module, (_cube(2), _dirs(CUBE_EDGES, 2, 1)), tmp_path / "cube.onnx", dyn)
    for batch, rows, first in ((2, 1, 0), (3, 4, 1), (1, 0, 1)):
        cube = _cube(batch)
        got = _check(path, module, cube, _dirs(CUBE_EDGES, batch, rows)[..., first:, :])
        north = module(cube, torch.tensor(NORTH).expand(batch, 1, 1, 3)).numpy()[:, :, 0, 0]
        for j in range(1, 5):  # (0, 0, 0), NaN, inf and -0 vectors: the centre of +Y
            np.testing.assert_allclose(got[:, :, 2, j - first], north, rtol=0, atol=TOL)


# --------------------------------------------------------------------------------------------- conversions


@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_cube_to_equirect(tmp_path, mode: str) -> None:
    module = CubeToEquirect(8, mode)
    path = export_onnx(module, (_cube(2, 6),), tmp_path / "c2e.onnx", ({0: BATCH},))
    for batch in (1, 2, 3):
        _check(path, module, _cube(batch, 6))


@pytest.mark.parametrize("mode", ["bilinear", "area"])
def test_equirect_to_cube(tmp_path, mode: str) -> None:
    module = EquirectToCube(4, mode)
    path = export_onnx(module, (torch.rand(2, 3, 8, 16),), tmp_path / "e2c.onnx", ({0: BATCH},))
    for batch in (1, 2, 3):
        _check(path, module, torch.rand(batch, 3, 8, 16))


# --------------------------------------------------------------------------------------------- mipmaps


def _pyramid(level0: Tensor) -> list[Tensor]:
    """Three levels, each the 2x2 mean of the previous (the faces of a cube are pooled as images)."""
    flat = level0.flatten(0, -4)
    levels = [flat, F.avg_pool2d(flat, 2), F.avg_pool2d(flat, 4)]
    return [t.view(*level0.shape[:-2], *t.shape[-2:]) for t in levels]


@pytest.mark.parametrize("kind", ["radial", "cube"])
def test_trilinear_through_the_atlas(tmp_path, kind: str) -> None:
    """``linear-mipmap-linear`` with a per-pixel lod: the packed atlases of a 3-level pyramid."""

    def level0(b: int) -> Tensor:
        return torch.rand(b, 3, 16, 32) if kind == "radial" else _cube(b, 8)

    module = (RadialSample if kind == "radial" else CubeSample)("linear-mipmap-linear")
    edges = RADIAL_EDGES if kind == "radial" else CUBE_EDGES
    dirs = _dirs(edges, 2, 1)
    lod = torch.rand(dirs.shape[:3]) * 3 - 0.5  # clamped below 0 and above the last level too
    dyn = {0: BATCH, 1: ROWS, 2: COLS}
    args = (_pyramid(level0(2)), dirs, lod)
    path = export_onnx(module, args, tmp_path / "mip.onnx", ([{0: BATCH}] * 3, dyn, dyn))
    _check(path, module, *args)
    dirs = _dirs(edges, 3, 2)[..., :5, :]
    lod = torch.rand(dirs.shape[:3]) * 4 - 1
    lod[0, 0, :4] = torch.tensor([NAN, 0.0, 1.0, 2.0])  # NaN falls back to level 0; integer levels
    _check(path, module, _pyramid(level0(3)), dirs, lod)


# --------------------------------------------------------------------------------------------- helpers


class _Double(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return x * 2


def test_export_onnx_file_handling(tmp_path) -> None:
    path = tmp_path / "sub" / "double.onnx"
    module = _Double().train()
    x = torch.rand(2, 3)
    assert export_onnx(module, (x,), path) == path
    assert module.training  # restored after the export in eval mode
    np.testing.assert_allclose(run_onnx(path, x)[0], 2 * x.numpy())
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        export_onnx(module, (x,), path)
    assert path.read_bytes() == before
    export_onnx(module, (torch.rand(4, 3),), path, overwrite=True)
    assert run_onnx(path, torch.rand(4, 3))[0].shape == (4, 3)  # the new, static (4, 3) model
    assert sorted(p.name for p in path.parent.iterdir()) == ["double.onnx"]  # no temporary file left
    with pytest.raises(ValueError, match="opset"):
        export_onnx(module, (x,), tmp_path / "old.onnx", opset=MIN_OPSET - 1)
    with pytest.raises(ValueError, match="takes 1 inputs"):
        run_onnx(path, x, x)


# --------------------------------------------------------------------------------------------- lighting


def test_exact_irradiance(tmp_path) -> None:
    """``method="exact"`` in a graph: a fixed number of texels per normal (no ``nonzero``).

    Checked against eager torch and against the closed form of a lit upper hemisphere, ``E(n) = (1 + n_y) / 2``
    (zero and non-finite normals count as +Y), on other batches and normal images than the example's.
    """
    module = DiffuseIrradiance(method="exact")
    sky = torch.cat([torch.ones(1, 3, 4, 16), torch.zeros(1, 3, 4, 16)], 2)
    dyn = ({0: BATCH}, {0: BATCH, 1: ROWS, 2: COLS})
    path = export_onnx(module, (torch.rand(2, 3, 8, 16), _dirs(RADIAL_EDGES, 2, 1)), tmp_path / "exact.onnx", dyn)
    for batch, rows, cols in ((2, 1, 6), (3, 4, 5), (1, 0, 6)):
        dirs = _dirs(RADIAL_EDGES, batch, rows)[..., :cols, :]
        _check(path, module, torch.rand(batch, 3, 8, 16), dirs)
        lit = _check(path, module, sky.expand(batch, -1, -1, -1), dirs)
        unit = F.normalize(dirs.double(), dim=-1)
        unit_y = torch.where((dirs != 0).any(-1) & dirs.isfinite().all(-1), unit[..., 1], 1.0)
        np.testing.assert_allclose(lit, ((1 + unit_y) / 2).unsqueeze(1).expand(-1, 3, -1, -1), rtol=0, atol=1e-6)


@pytest.mark.parametrize("height", [1, 2, 4, 8, 16])
def test_exact_irradiance_bound_holds_every_crossed_texel(height: int) -> None:
    """The graph integrates ``_crossed_bound`` texels per normal: no normal may have more crossed ones.

    Random normals, and those where the horizon meets the most texels: the poles (the horizon on the equator)
    and the equator (the horizon through both polar rows), on texel centres and between them.
    """
    centre, sin_r, *_ = _texel_tables(height, torch.device("cpu"))
    lon = torch.arange(8 * height + 1, dtype=torch.float64) * (math.pi / (8 * height))
    col = torch.linspace(0, math.pi, 16 * height + 1, dtype=torch.float64)
    col, lon = (t.reshape(-1) for t in torch.meshgrid(col, lon, indexing="ij"))
    normals = torch.cat([torch.stack([col.sin() * lon.cos(), col.cos(), col.sin() * lon.sin()], -1),
                         F.normalize(torch.randn(20000, 3, dtype=torch.float64), dim=-1)])
    most = int(((normals @ centre.T).abs() <= sin_r).sum(1).max())
    bound = _crossed_bound(height)
    assert most <= bound <= max(most + 2, int(most * 1.3))  # holds every normal, and not wastefully loose


def _plain_tensors(value) -> list:
    """Every tensor held by ``value`` (dicts, lists, tuples, dataclass-like objects with ``__slots__``)."""
    if isinstance(value, Tensor):
        return [value]
    if isinstance(value, dict):
        return [t for v in value.values() for t in _plain_tensors(v)]
    if isinstance(value, list | tuple):
        return [t for v in value for t in _plain_tensors(v)]
    if hasattr(value, "__slots__") or hasattr(value, "__dataclass_fields__"):
        names = getattr(value, "__slots__", ()) or tuple(value.__dataclass_fields__)
        return [t for n in names for t in _plain_tensors(getattr(value, n, None))]
    return []


@pytest.mark.parametrize("given", ["equirect", "cube"])
def test_fresh_deferred_shading_with_materials(tmp_path, given: str) -> None:
    """PBR shading of a module never called eagerly: its lighting is made outside the traced graph.

    The environment keeps only real tensors (none of the tracer's), and shades eagerly afterwards exactly as a
    fresh environment does.
    """
    maps = {"equirect": torch.rand(1, 3, 8, 16), "cube": _cube(1, 4)}
    env = ShadingEnvironment(**{given: maps[given]})
    opts = dict(roughness_levels=(0.0, 0.5, 1.0), lut_size=8)
    module = DeferredShading(env, **opts)
    n = F.normalize(torch.randn(2, 3, 4, 5), dim=1)
    n[0, :, 0, :3] = torch.tensor([[0.0, 0, 0], [NAN, 0, 0], [0, 1, 0]]).T  # see-through and the pole
    args = (n, (torch.rand(2, 1, 4, 5) > 0.2).float(), torch.randn(2, 4, 5, 3), torch.rand(2, 3, 4, 5),
            torch.rand(2, 1, 4, 5), torch.rand(2, 1, 4, 5))
    path = export_onnx(module, args, tmp_path / "pbr.onnx")
    held = _plain_tensors([env.equirect, env.cube, env._pyramids, env._prepared, env._lighting])
    assert held and all(type(t) is Tensor for t in held)
    _check(path, module, *args)
    fresh = DeferredShading(ShadingEnvironment(**{given: maps[given]}), **opts)
    with torch.no_grad():
        assert torch.equal(module(*args), fresh(*args))


def test_exact_irradiance_graph_path_values_and_gradients(monkeypatch) -> None:
    """The graph's fixed-count path (topk and scatter) run eagerly: the eager path's values, bit for bit, and
    float64 gradients with respect to the map and the normals (``gradcheck``)."""
    gen = torch.Generator().manual_seed(5)
    lmap = torch.rand(1, 2, 4, 8, generator=gen, dtype=torch.float64, requires_grad=True)
    normals = torch.randn(1, 2, 3, 3, generator=gen, dtype=torch.float64)
    normals[0, 0, 0] = torch.tensor([0.1, 1.0, -0.2])  # near the pole
    normals[0, 0, 1] = torch.tensor([-1.0, 0.0, 0.0])  # on the seam, horizon through the poles
    normals.requires_grad_()
    eager = DiffuseIrradiance(method="exact")(lmap, normals)
    monkeypatch.setattr(irradiance, "capturing_graph", lambda: True)
    assert torch.equal(DiffuseIrradiance(method="exact")(lmap, normals), eager)
    assert torch.autograd.gradcheck(lambda m, n: irradiance.diffuse_irradiance(m, n, method="exact"),
                                    (lmap, normals))
