"""Level of detail from the screen: per pixel (arc vs hardware-style uv) and per object; ONNX export."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from torchenv.core.geometry import dir_to_uv
from torchenv.core.lod import MIN_LOD, ObjectMipLevel, PixelLod, pixel_lod
from torchenv.core.mip import pole_aware_pyramid
from torchenv.core.sampling import radial_sample
from torchenv.testing.reference import pinhole_dirs

H = 256  # level-0 map height the levels refer to
TEXEL = math.pi / H
NAN, INF = float("nan"), float("inf")


def lonlat_dirs(lon: Tensor, colat: Tensor) -> Tensor:
    s = torch.sin(colat)
    return torch.stack([s * torch.cos(lon), torch.cos(colat), s * torch.sin(lon)], -1)


# --------------------------------------------------------------------------------------------- per pixel


def test_arc_level_of_known_steps() -> None:
    """Neighbours alpha apart along a great circle: lod = log2(alpha / texel) + bias, borders included."""
    alpha, beta = 0.01, 0.03
    lon = torch.arange(9, dtype=torch.float64) * alpha
    row = lonlat_dirs(lon, torch.full_like(lon, math.pi / 2)).view(1, 1, 9, 3)
    torch.testing.assert_close(pixel_lod(row.float(), H, bias=0.5),
                               torch.full((1, 1, 9), math.log2(alpha / TEXEL) + 0.5))
    colat = 0.4 + torch.arange(7, dtype=torch.float64) * beta  # a meridian: vertical steps of beta
    col = lonlat_dirs(torch.zeros_like(colat), colat).view(1, 7, 1, 3)
    torch.testing.assert_close(pixel_lod(col, H), torch.full((1, 7, 1), math.log2(beta / TEXEL), dtype=torch.float64))
    # Both: the larger footprint wins (as GL's max of the two derivative lengths).
    grid = lonlat_dirs(lon.view(1, -1) * 0.5, colat.view(-1, 1).expand(7, 9)).unsqueeze(0)
    assert (pixel_lod(grid.float(), H) > math.log2(beta / TEXEL) - 0.01).all()


def test_uv_mode_has_the_seam_line_and_arc_has_none() -> None:
    """Looking at +X, where u wraps from 1 to 0: ``uv`` gives a line of very coarse levels, exactly there."""
    d = pinhole_dirs(24, 32, (1.0, 0.0, 0.0))
    arc, uv = pixel_lod(d, H), pixel_lod(d, H, mode="uv")
    u = dir_to_uv(d)[..., 0]
    jump = (u[..., 1:] - u[..., :-1]).abs() > 0.5  # neighbour pairs across the wrap
    line = torch.zeros_like(arc, dtype=torch.bool)
    line[..., 1:] |= jump
    line[..., :-1] |= jump
    assert line.any(dim=-1).all()  # the wrap crosses every row
    seam = uv - arc > 1
    assert torch.equal(seam, line)  # exactly the pixels beside the wrap, nothing else
    assert (uv[line] > math.log2(H) - 0.5).all()  # u jumps by W: a level near log2(W / 2)
    # Elsewhere uv is only coarser by the lat-long stretch 1 / sin(colatitude) (<= 0.3 levels in this view).
    assert ((uv - arc)[~line] > -0.02).all() and ((uv - arc)[~line] < 0.35).all()
    # The arc level is blind to where the view looks: the same view turned to +Z gives the same levels.
    torch.testing.assert_close(arc, pixel_lod(pinhole_dirs(24, 32, (0.0, 0.0, 1.0)), H), rtol=0, atol=1e-4)
    assert (arc[..., 1:] - arc[..., :-1]).abs().max() < 0.1


def test_uv_mode_has_pole_wedges_and_arc_has_none() -> None:
    d = pinhole_dirs(24, 24, (0.0, 1.0, 0.0), up=(0.0, 0.0, 1.0))  # straight up at the north pole
    arc, uv = pixel_lod(d, H), pixel_lod(d, H, mode="uv")
    torch.testing.assert_close(arc, pixel_lod(pinhole_dirs(24, 24, (0.3, 0.0, -1.0)), H), rtol=0, atol=1e-4)
    wedge = uv - arc
    assert (wedge[0, 10:14, 10:14] > 2).all() and wedge.max() > 4  # coarse levels all around the pole
    assert (wedge > -0.02).all()
    assert (arc[..., 1:] - arc[..., :-1]).abs().max() < 0.1 and (arc[:, 1:] - arc[:, :-1]).abs().max() < 0.1


def test_invalid_directions_give_finite_levels() -> None:
    alpha = 0.02
    lon = torch.arange(8, dtype=torch.float64) * alpha
    row = lonlat_dirs(lon, torch.full_like(lon, 1.0)).float().view(1, 1, 8, 3).repeat(1, 3, 1, 1)
    row[0, 1, 3] = torch.tensor([NAN, 0.0, 1.0])
    row[0, 1, 5] = 0.0
    row[0, 2, 0] = torch.tensor([INF, 0.0, 0.0])
    lod = pixel_lod(row, H, bias=1.0)
    assert torch.isfinite(lod).all()
    assert lod[0, 1, 3] == MIN_LOD + 1 and lod[0, 1, 5] == MIN_LOD + 1 and lod[0, 2, 0] == MIN_LOD + 1
    valid = torch.ones_like(lod, dtype=torch.bool)
    valid[0, 1, 3] = valid[0, 1, 5] = valid[0, 2, 0] = False
    # Every valid pixel keeps its footprint from the valid side (pixel (1, 4) has none: it is isolated).
    expect = math.log2(2 * math.asin(math.sin(1.0) * math.sin(alpha / 2)) / TEXEL) + 1
    isolated = torch.zeros_like(valid)
    isolated[0, 1, 4] = True
    assert torch.allclose(lod[valid & ~isolated], torch.tensor(expect, dtype=torch.float32), atol=1e-4)
    assert lod[0, 1, 4] == MIN_LOD + 1
    assert (pixel_lod(torch.zeros(1, 2, 2, 3), H) == MIN_LOD).all()
    assert (pixel_lod(torch.full((1, 2, 2, 3), NAN), H, mode="uv") == MIN_LOD).all()


def test_dtypes_and_module() -> None:
    d = pinhole_dirs(8, 10, (0.2, 0.4, 1.0))
    want = pixel_lod(d, H)
    half = pixel_lod(d.half(), H)
    assert half.dtype == torch.float32
    torch.testing.assert_close(half, want, rtol=0, atol=0.05)
    assert pixel_lod(d.double(), H).dtype == torch.float64
    torch.testing.assert_close(PixelLod(H, 0.5, "uv")(d), pixel_lod(d, H, 0.5, "uv"))
    with pytest.raises(ValueError, match="mode"):
        pixel_lod(d, H, mode="hardware")
    with pytest.raises(ValueError, match=r"\(B, h, w, 3\)"):
        pixel_lod(d[0], H)
    with pytest.raises(ValueError, match="tex_height"):
        PixelLod(0)


@pytest.mark.parametrize("mode", ["arc", "uv"])
def test_gradients_are_finite(mode: str) -> None:
    d = pinhole_dirs(6, 8, (0.0, 1.0, 0.0), up=(0.0, 0.0, 1.0)).double()
    d[0, 0, :4] = torch.tensor([[0.0, 1, 0], [0, 1, 0], [0, -1, 0], [0, 0, 0]], dtype=torch.float64)  # same,
    d[0, 1, :2] = torch.tensor([[-1.0, 0, 0.0], [-1.0, 0, -0.0]], dtype=torch.float64)  # antipodal, zero, seam
    d[0, 2, :2] = torch.tensor([[NAN, 0, 1.0], [INF, 1e30, 0.0]], dtype=torch.float64)  # and non-finite ones
    d.requires_grad_()
    pixel_lod(d, H, mode=mode).sum().backward()
    assert torch.isfinite(d.grad).all()
    assert (d.grad[0, 2, :2] == 0).all()
    n, m = smooth_sphere(8)
    n[0, :, 3, 3] = NAN
    n.requires_grad_()
    ObjectMipLevel(H)(n, m).backward()
    assert torch.isfinite(n.grad).all()


# --------------------------------------------------------------------------------------------- per object


def smooth_sphere(n: int = 64, radius: float = 0.9) -> tuple[Tensor, Tensor]:
    """Orthographic normal buffer ``(1, 3, n, n)`` and mask of a smooth sphere (image plane [-1, 1]^2)."""
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n * 2 - 1
    px, py = torch.meshgrid(c, -c, indexing="xy")
    r2 = (px * px + py * py) / radius**2
    mask = r2 < 1
    nrm = torch.stack([px / radius, py / radius, torch.sqrt((1 - r2).clamp_min(0))], -1) * mask.unsqueeze(-1)
    return nrm.permute(2, 0, 1).unsqueeze(0).float(), mask.view(1, 1, n, n).float()


def flat_icosphere(subdivisions: int, n: int = 64, radius: float = 0.9) -> tuple[Tensor, Tensor]:
    """The same view of a flat-shaded icosphere: orthographic rays along -Z, ray-triangle tests per pixel."""
    trimesh = pytest.importorskip("trimesh")
    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    tri = torch.tensor(tm.vertices, dtype=torch.float64)[torch.tensor(tm.faces)]  # (F, 3, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    face_n = torch.linalg.cross(e1, e2)
    face_n = face_n / face_n.norm(dim=-1, keepdim=True)
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n * 2 - 1
    px, py = torch.meshgrid(c, -c, indexing="xy")
    origin = torch.stack([px, py, torch.full_like(px, 5.0)], -1).reshape(-1, 1, 3)
    ray = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    # Moeller-Trumbore, every pixel against every face; the nearest hit wins.
    p = torch.linalg.cross(ray.expand_as(e2), e2)
    det = (e1 * p).sum(-1)
    t0 = origin - tri[:, 0]
    u = (t0 * p).sum(-1) / det
    q = torch.linalg.cross(t0, e1.expand_as(t0))
    v = (ray * q).sum(-1) / det
    dist = (e2 * q).sum(-1) / det
    dist = torch.where((u >= 0) & (v >= 0) & (u + v <= 1) & (dist > 0), dist, torch.full_like(dist, INF))
    near, face = dist.min(-1)
    mask = torch.isfinite(near)
    nrm = torch.where(mask.unsqueeze(-1), face_n[face], torch.zeros(3, dtype=torch.float64))
    return nrm.view(n, n, 3).permute(2, 0, 1).unsqueeze(0).float(), mask.view(1, 1, n, n).float()


def test_object_level_of_a_uniform_turn() -> None:
    """Normals turning by alpha per pixel across the image, none down it: lod = log2(alpha / texel)."""
    alpha = 0.05
    a = torch.arange(20, dtype=torch.float64) * alpha
    n = torch.stack([a.sin(), torch.zeros_like(a), a.cos()]).view(1, 3, 1, 20).expand(2, 3, 12, 20).float()
    lod = ObjectMipLevel(H, bias=0.25)(n, torch.ones(2, 1, 12, 20))
    torch.testing.assert_close(lod, torch.full((2,), math.log2(alpha / TEXEL) + 0.25))


@pytest.mark.parametrize("subdivisions", [1, 2])
def test_flat_shaded_low_poly_sphere_gets_the_smooth_level(subdivisions: int) -> None:
    """Per pixel, a flat-shaded icosphere shows its facets; ObjectMipLevel gives it the smooth sphere's level."""
    smooth_n, smooth_m = smooth_sphere()
    flat_n, flat_m = flat_icosphere(subdivisions)
    per_pixel = pixel_lod(flat_n[0].permute(1, 2, 0).unsqueeze(0), H)[0][flat_m[0, 0] > 0]
    smooth_pp = pixel_lod(smooth_n[0].permute(1, 2, 0).unsqueeze(0), H)[0][smooth_m[0, 0] > 0]
    level_smooth = ObjectMipLevel(H)(smooth_n, smooth_m).item()
    level_flat = ObjectMipLevel(H)(flat_n, flat_m).item()
    # The failure: inside a facet the derivative is 0 (level floor), on its edges far above the smooth level.
    assert (per_pixel == MIN_LOD).float().mean() > 0.2
    assert (per_pixel > level_smooth + 1.5).float().mean() > 0.1
    assert per_pixel.max() - per_pixel.min() > 15 and smooth_pp.max() - smooth_pp.min() < 3
    # (Why not a median: it lands on the floor, or on the facet edges once they are a large share of the pixels.)
    assert abs(per_pixel.median() - level_smooth) > 0.5
    # One level for the whole object, close to the smooth sphere's.
    assert abs(level_flat - level_smooth) < 0.5, (level_flat, level_smooth)


def test_object_level_ignores_the_background_and_clips_occlusion_jumps() -> None:
    n, m = smooth_sphere(32)
    om = ObjectMipLevel(H)
    base = om(n, m)
    junk = torch.where(m > 0, n, torch.randn_like(n))  # anything outside the mask
    torch.testing.assert_close(om(junk, m), base)
    torch.testing.assert_close(om(junk, m > 0), base)  # a bool mask
    # A fold inside the mask (normals flip by pi along one column) adds at most max_jump per pair.
    folded = n.clone()
    folded[:, :2, :, 16:] = -folded[:, :2, :, 16:]
    clipped, unclipped = om(folded, m), ObjectMipLevel(H, max_jump=math.pi)(folded, m)
    assert clipped < unclipped


def test_object_level_edge_cases() -> None:
    n, m = smooth_sphere(16)
    nb = torch.cat([n, n, n])
    mb = torch.cat([m, torch.zeros_like(m), m])
    nb[2, :, 8, 8] = NAN  # an invalid normal counts as outside
    lod = ObjectMipLevel(H)(nb, mb)
    assert torch.isfinite(lod).all()
    assert lod[1] == 0  # empty mask: level 0
    torch.testing.assert_close(lod[0], ObjectMipLevel(H)(n, m)[0])
    assert abs(lod[2] - lod[0]) < 0.1
    flat = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, 8, 8)
    assert ObjectMipLevel(H, bias=2.0)(flat, torch.ones(1, 1, 8, 8)) == MIN_LOD + 2  # no turning at all
    assert ObjectMipLevel(H)(n.half(), m).dtype == torch.float32
    with pytest.raises(ValueError, match=r"\(B, 1, h, w\)"):
        ObjectMipLevel(H)(n, m[0])
    with pytest.raises(ValueError, match=r"\(B, 3, h, w\)"):
        ObjectMipLevel(H)(n[:, :2], m)


def test_rendering_across_the_wrap_has_no_seam_with_the_arc_level() -> None:
    """Trilinear lookups of a view across the wrap: the uv level blurs a line of pixels, the arc level not."""
    from torchenv.core.geometry import equirect_dirs
    from torchenv.testing.reference import caps_env

    equi = caps_env(equirect_dirs(64, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0).float()
    equi = equi + 0.3 * torch.sin(torch.arange(128) * 0.7)  # fine detail along every row
    pyr = pole_aware_pyramid(equi)
    d = pinhole_dirs(16, 64, (1.0, 0.05, 0.0), fov_deg=60)
    arc = radial_sample(pyr, d, "linear-mipmap-linear", pixel_lod(d, 64))
    uv = radial_sample(pyr, d, "linear-mipmap-linear", pixel_lod(d, 64, mode="uv"))
    u = dir_to_uv(d)[0, 8, :, 0]
    j = int(((u[1:] - u[:-1]).abs() > 0.5).nonzero()[0])
    # The uv render's seam pixels are far blurrier (the coarsest levels) than their neighbours' levels.
    assert (uv[0, :, 8, j] - arc[0, :, 8, j]).abs().max() > 0.1
    torch.testing.assert_close(uv[0, :, 8, j + 3 :], arc[0, :, 8, j + 3 :], rtol=0, atol=0.05)


# --------------------------------------------------------------------------------------------- ONNX


ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

# Poles, the seam (z = +-0 with x < 0), the wrap (z = +-0 with x > 0), zero, NaN and inf vectors.
EDGES = torch.tensor(
    [
        [(0, 1, 0), (0, -2, 0), (-0.0, 3, 0.0), (-1, 0, 0.0), (-1, 0, -0.0), (-2, 0.5, -0.0), (-1, -0.3, 0.0)],
        [(1, 0, 0.0), (1, 0, -0.0), (2, -0.7, -0.0), (0, 0, 0), (-0.0, -0.0, -0.0), (NAN, 0, 1), (INF, 0, 0)],
    ]
)


def _export_and_run(module: nn.Module, args: tuple, path) -> ort.InferenceSession:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(module, args, dynamo=True, verbose=False)
    program.save(str(path))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess


def _run(sess, *arrays: Tensor) -> np.ndarray:
    return sess.run(None, {i.name: a.numpy() for i, a in zip(sess.get_inputs(), arrays, strict=True)})[0]


class _TrilinearFromScreen(nn.Module):
    """Per-pixel arc level of the direction image, then trilinear lookups in the pyramid."""

    def __init__(self, height: int, bias: float) -> None:
        super().__init__()
        self.height, self.bias = height, bias

    def forward(self, l0: Tensor, l1: Tensor, l2: Tensor, l3: Tensor, dirs: Tensor) -> Tensor:
        lod = pixel_lod(dirs, self.height, self.bias)
        return radial_sample([l0, l1, l2, l3], dirs, "linear-mipmap-linear", lod)


class _TrilinearLod(nn.Module):
    def forward(self, l0: Tensor, l1: Tensor, l2: Tensor, l3: Tensor, dirs: Tensor, lod: Tensor) -> Tensor:
        return radial_sample([l0, l1, l2, l3], dirs, "linear-mipmap-linear", lod)


def _screen_dirs(seed: int) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    near = pinhole_dirs(3, 7, (0.3, 0.2, 1.0), fov_deg=20)  # close neighbours: real footprints
    return torch.cat([EDGES.unsqueeze(0), near, torch.randn(1, 2, 7, 3, generator=g)], 1)


def test_onnx_trilinear_with_per_pixel_lod(tmp_path) -> None:
    pyr = pole_aware_pyramid(torch.rand(1, 3, 16, 32), levels=4)
    dirs = _screen_dirs(0)
    module = _TrilinearFromScreen(16, bias=1.0)
    sess = _export_and_run(module, (*pyr, dirs), tmp_path / "trilinear.onnx")
    for seed in (0, 1):
        pyr = pole_aware_pyramid(torch.rand(1, 3, 16, 32), levels=4)
        dirs = _screen_dirs(seed)
        got = _run(sess, *pyr, dirs)
        assert np.isfinite(got).all()
        np.testing.assert_allclose(got, module(*pyr, dirs).numpy(), rtol=0, atol=1e-4)
    # The lod as an input too (levels below 0, beyond the pyramid, NaN).
    lod = torch.rand(dirs.shape[:3]) * 5 - 1
    lod[0, 0, :3] = torch.tensor([NAN, 1.0, 3.0])
    sess = _export_and_run(_TrilinearLod(), (*pyr, dirs, lod), tmp_path / "trilinear_lod.onnx")
    np.testing.assert_allclose(_run(sess, *pyr, dirs, lod), _TrilinearLod()(*pyr, dirs, lod).numpy(),
                               rtol=0, atol=1e-4)


def test_onnx_object_mip_level(tmp_path) -> None:
    n, m = smooth_sphere(16)
    n = torch.cat([n, n.flip(-1), torch.randn_like(n)])
    m = torch.cat([m, torch.zeros_like(m), m])
    n[0, :, 5, :7] = EDGES[:, :, :].reshape(-1, 3)[:7].T  # poles, seam zeros, zero vectors inside the mask
    n[2, :, 3, :7] = EDGES.reshape(-1, 3)[7:].T
    module = ObjectMipLevel(64, bias=0.5)
    sess = _export_and_run(module, (n, m), tmp_path / "object.onnx")
    for args in ((n, m), (torch.randn_like(n), (torch.rand_like(m) > 0.4).float())):
        got = _run(sess, *args)
        assert np.isfinite(got).all()
        np.testing.assert_allclose(got, module(*args).numpy(), rtol=0, atol=1e-4)
