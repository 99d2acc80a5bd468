"""Diffuse irradiance against exact references: Funk-Hecke closed forms of band-limited maps, closed forms of
texel-constant maps (hemispheres, half-spaces, octants), dense supersampling, and onnxruntime.

``E(n) = (1 / pi) integral L(w) max(0, n . w) dw``; the clamped cosine's band factors are computed here by
numpy's Legendre integration, independently of ``cosine_lobe_factors``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from numpy.polynomial import legendre

from torchenv.core.finite import NonFiniteError
from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle, uv_to_dir
from torchenv.light import DiffuseIrradiance, cosine_lobe_factors, diffuse_irradiance, irradiance_sh, sh_eval, sh_window

NAN, INF = float("nan"), float("inf")
# Normals at the poles, on the seam (both zeros), the axes, and tilted ones: (10, 3).
EDGE_NORMALS = torch.tensor(
    [(0, 1, 0), (0, -1, 0), (-1, 0, 0.0), (-1, 0, -0.0), (1, 0, 0), (0, 0, 1), (0, 0, -1), (1, 1, 1),
     (-0.3, 0.2, 0.9), (0.5, -2, 0.1)],
    dtype=torch.float64,
)


def _normals(gen: torch.Generator, n: int = 54) -> torch.Tensor:
    """``(1, 8, (n + 10) / 8, 3)`` unit float64 normals: the edge cases, then random ones."""
    d = torch.cat([EDGE_NORMALS, torch.randn(n, 3, generator=gen, dtype=torch.float64)])
    return (d / d.norm(dim=-1, keepdim=True)).view(1, 8, -1, 3)


def _lobe(l: int) -> float:  # noqa: E741
    """``2 pi integral_0^1 P_l(t) t dt`` by numpy's Legendre algebra."""
    coef = np.zeros(l + 1)
    coef[l] = 1.0
    prim = legendre.legint(legendre.legmul(coef, [0.0, 1.0]))
    return 2 * math.pi * float(legendre.legval(1.0, prim) - legendre.legval(0.0, prim))


def _zonal(l: int, axis: torch.Tensor, d: torch.Tensor) -> torch.Tensor:  # noqa: E741
    coef = np.zeros(l + 1)
    coef[l] = 1.0
    return torch.from_numpy(legendre.legval((d @ axis).numpy(), coef))


def _band_limited(gen: torch.Generator, order: int):
    """``L = sum_l a_l P_l(u_l . w)`` and its exact irradiance ``sum_l a_l (A_l / pi) P_l(u_l . n)`` (Funk-Hecke)."""
    axes = torch.randn(order + 1, 3, generator=gen, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    amp = torch.rand(order + 1, generator=gen, dtype=torch.float64) + 0.5

    def radiance(d):
        return sum(amp[l] * _zonal(l, axes[l], d) for l in range(order + 1))  # noqa: E741

    def irradiance(n):
        return sum(amp[l] * _lobe(l) / math.pi * _zonal(l, axes[l], n) for l in range(order + 1))  # noqa: E741

    return radiance, irradiance


def _map(radiance, height: int) -> torch.Tensor:
    return radiance(equirect_dirs(height, dtype=torch.float64))[None, None]


# ------------------------------------------------------------------------------------------------ sh method


def test_lobe_factors_and_windows() -> None:
    got = cosine_lobe_factors(12)
    np.testing.assert_allclose(got, [_lobe(l) for l in range(13)], rtol=0, atol=1e-14)  # noqa: E741
    assert got[:3] == pytest.approx([math.pi, 2 * math.pi / 3, math.pi / 4], abs=1e-15)
    assert got[4] == pytest.approx(-math.pi / 24, abs=1e-15)
    assert sh_window(3, None) == [1.0] * 4
    assert sh_window(3, "hanning") == pytest.approx([1.0, (1 + math.cos(math.pi / 4)) / 2, 0.5,
                                                     (1 + math.cos(3 * math.pi / 4)) / 2])
    assert sh_window(1, "lanczos") == pytest.approx([1.0, 2 / math.pi])


@pytest.mark.parametrize("order", [2, 4, 8])
def test_sh_equals_exact_convolution_of_order_limited_map(order: int) -> None:
    """DiffuseIrradiance(order) of a map of degree <= order vs its Funk-Hecke closed form: <= 1e-4 relative."""
    gen = torch.Generator().manual_seed(order)
    radiance, irradiance = _band_limited(gen, order)
    normals = _normals(gen)
    want = irradiance(normals)
    for height in (2 * order + 1, 64):
        got = DiffuseIrradiance(order)(_map(radiance, height), normals)[0, 0]
        assert float((got - want).abs().max() / want.abs().max()) <= 1e-4
        assert float((got - want).abs().max()) < 1e-12  # exact up to rounding
    got32 = DiffuseIrradiance(order)(_map(radiance, 64).float(), normals.float())[0, 0].double()
    assert float((got32 - want).abs().max() / want.abs().max()) <= 1e-4


def test_constant_and_linear_maps() -> None:
    """L = c gives E = c; L = a + b y gives E = a + (2/3) b n_y (hand computed)."""
    normals = _normals(torch.Generator().manual_seed(1))
    for height in (3, 8, 32):
        for method in ("sh", "exact"):
            e = diffuse_irradiance(torch.full((1, 2, height, 2 * height), 1.75, dtype=torch.float64), normals,
                                   method=method)
            assert float((e - 1.75).abs().max()) < 1e-9, (height, method)
        y = equirect_dirs(height, dtype=torch.float64)[..., 1]
        e = diffuse_irradiance((0.5 + 2.0 * y)[None, None], normals, order=1)[0, 0]
        torch.testing.assert_close(e, 0.5 + (4 / 3) * normals[0, ..., 1], rtol=0, atol=1e-13)


def test_max_y_closed_form() -> None:
    """L = max(0, y): E(n) = 2 ((pi - g) cos g + sin g) / (3 pi), g the angle of n from +Y.

    Order 8 truncates the kinked map (2e-4 here); the exact method converges as O(1 / H^2) (the map's point
    samples against its texel-constant reading).
    """
    normals = _normals(torch.Generator().manual_seed(2))
    g = torch.arccos(normals[0, ..., 1].clamp(-1, 1))
    want = 2 * ((math.pi - g) * torch.cos(g) + torch.sin(g)) / (3 * math.pi)
    err_sh, err_exact = [], []
    for height in (32, 64):
        lmap = equirect_dirs(height, dtype=torch.float64)[..., 1].clamp_min(0)[None, None]
        err_sh.append(float((diffuse_irradiance(lmap, normals, order=8)[0, 0] - want).abs().max()))
        err_exact.append(float((diffuse_irradiance(lmap, normals, method="exact")[0, 0] - want).abs().max()))
    assert max(err_sh) < 3e-4
    assert err_exact[1] < 2e-4 and 3.5 < err_exact[0] / err_exact[1] < 4.5


def test_windows_damp_high_bands_keep_the_mean() -> None:
    gen = torch.Generator().manual_seed(3)
    radiance, _ = _band_limited(gen, 4)
    lmap = _map(radiance, 16)
    plain = irradiance_sh(lmap, 4)
    for window in ("hanning", "lanczos"):
        c = irradiance_sh(lmap, 4, window)
        torch.testing.assert_close(c[..., 0], plain[..., 0])
        w = torch.tensor([f for l, f in enumerate(sh_window(4, window)) for _ in range(2 * l + 1)],  # noqa: E741
                         dtype=torch.float64)
        torch.testing.assert_close(c, plain * w)


def test_sh_coefficients_reuse() -> None:
    gen = torch.Generator().manual_seed(4)
    lmap = torch.rand(2, 3, 8, 16, generator=gen)
    normals = torch.randn(2, 5, 6, 3, generator=gen)
    torch.testing.assert_close(sh_eval(irradiance_sh(lmap, 3, "lanczos"), normals),
                               diffuse_irradiance(lmap, normals, 3, "lanczos"))


# --------------------------------------------------------------------------------------------- exact method


def _half_maps(height: int) -> dict[str, tuple[torch.Tensor, object]]:
    """Texel-constant maps with closed-form irradiance: upper hemisphere, z > 0, x > 0 half-spaces."""
    w = 2 * height
    up = torch.zeros(1, 1, height, w, dtype=torch.float64)
    up[..., : height // 2, :] = 1
    zpos = torch.zeros_like(up)
    zpos[..., : w // 2] = 1  # u in (0, 0.5): z = sin(2 pi u) > 0
    xpos = torch.zeros_like(up)
    xpos[..., : w // 4] = 1  # u in (0, 0.25) and (0.75, 1): x > 0
    xpos[..., 3 * w // 4:] = 1
    return {"+y": (up, lambda n: (1 + n[..., 1]) / 2), "+z": (zpos, lambda n: (1 + n[..., 2]) / 2),
            "+x": (xpos, lambda n: (1 + n[..., 0]) / 2)}


@pytest.mark.parametrize("height", [2, 4, 6])
def test_exact_half_spaces_and_octant(height: int) -> None:
    """E of a uniform half-sphere (1 + n . a) / 2; of the octant x, y, z > 0 (n_x + n_y + n_z) / 4 (Lambert's
    polygon formula) for normals that see all of it."""
    normals = _normals(torch.Generator().manual_seed(height))
    for name, (lmap, closed) in _half_maps(height).items():
        got = diffuse_irradiance(lmap, normals, method="exact")[0, 0]
        assert float((got - closed(normals[0])).abs().max()) < 1e-9, name
    octant = torch.zeros(1, 1, height, 2 * height, dtype=torch.float64)
    octant[..., : height // 2, : height // 2] = 1
    pos = torch.rand(1, 4, 4, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64) + 0.05
    got = diffuse_irradiance(octant, pos, method="exact")[0, 0]
    unit = pos[0] / pos[0].norm(dim=-1, keepdim=True)
    assert float((got - unit.sum(-1) / 4).abs().max()) < 1e-9


def test_exact_tiny_maps_constant() -> None:
    """A 1 x 2 map (two texels, each half the sphere) of a constant gives that constant for every normal."""
    normals = _normals(torch.Generator().manual_seed(5))
    for height in (1, 2, 3):
        e = diffuse_irradiance(torch.full((1, 1, height, 2 * height), 3.0, dtype=torch.float64), normals,
                               method="exact")
        assert float((e - 3.0).abs().max()) < 3e-9


def _supersampled_texel(height: int, i: int, j: int, normals: torch.Tensor, s: int = 256) -> torch.Tensor:
    """``(1 / pi) integral_texel max(0, n . w) dw`` by an s x s grid of equal-area strata (midpoint rule)."""
    w = 2 * height
    c0, c1 = math.cos(math.pi * i / height), math.cos(math.pi * (i + 1) / height)
    cz = c0 + (c1 - c0) * (torch.arange(s, dtype=torch.float64) + 0.5) / s
    u = (j + (torch.arange(s, dtype=torch.float64) + 0.5) / s) / w
    uv = torch.stack(torch.meshgrid(u, torch.arccos(cz) / math.pi, indexing="xy"), -1).reshape(-1, 2)
    area = float(equirect_texel_solid_angle(height)[i]) / (s * s)
    return (normals.reshape(-1, 3) @ uv_to_dir(uv).T).clamp_min(0).sum(-1) * area / math.pi


def test_exact_single_texels_vs_supersampling() -> None:
    """One lit texel (a pole cap, the seam, the equator): the per-texel integral of the clamped cosine.

    The supersampled reference has the midpoint rule's error, O((texel / 256)^2) of the texel's weight.
    """
    height = 4
    normals = _normals(torch.Generator().manual_seed(6), 22)
    for i, j in ((0, 0), (0, 7), (1, 0), (2, 7), (3, 3), (1, 4)):
        lmap = torch.zeros(1, 1, height, 2 * height, dtype=torch.float64)
        lmap[..., i, j] = 1
        got = diffuse_irradiance(lmap, normals, method="exact").reshape(-1)
        want = _supersampled_texel(height, i, j, normals)
        scale = float(equirect_texel_solid_angle(height)[i]) / math.pi
        assert float((got - want).abs().max()) < 2e-5 * scale, (i, j)


def test_exact_and_sh_agree_on_a_smooth_map() -> None:
    """A degree-2 map: the SH result is exact, the exact method off by its O(texel^2) reading of point samples."""
    gen = torch.Generator().manual_seed(7)
    radiance, irradiance = _band_limited(gen, 2)
    normals = _normals(gen)
    want = irradiance(normals)
    errs = [float((diffuse_irradiance(_map(radiance, h), normals, method="exact")[0, 0] - want).abs().max())
            for h in (16, 32)]
    assert errs[1] < 1e-3 * float(want.abs().max()) and 3.5 < errs[0] / errs[1] < 4.5


# ------------------------------------------------------------------------------- kornia battery: module, api


def test_smoke_shapes_module_equals_function() -> None:
    gen = torch.Generator().manual_seed(8)
    lmap = torch.rand(2, 3, 8, 16, generator=gen)
    normals = torch.randn(2, 4, 5, 3, generator=gen)
    for kwargs in ({}, {"order": 4, "window": "hanning"}, {"method": "exact"}):
        layer = DiffuseIrradiance(**kwargs)
        out = layer(lmap, normals)
        assert out.shape == (2, 3, 4, 5) and out.dtype == torch.float32 and bool(torch.isfinite(out).all())
        torch.testing.assert_close(out, diffuse_irradiance(lmap, normals, **kwargs))
    assert "order=4, window='hanning', method='sh'" in repr(DiffuseIrradiance(4, "hanning"))


def test_batches_noncontiguous_dtypes_empty() -> None:
    gen = torch.Generator().manual_seed(9)
    lmap = torch.rand(3, 2, 8, 16, generator=gen, dtype=torch.float64)
    normals = torch.randn(3, 4, 5, 3, generator=gen, dtype=torch.float64)
    for method in ("sh", "exact"):
        out = diffuse_irradiance(lmap, normals, method=method)
        for b in range(3):
            torch.testing.assert_close(diffuse_irradiance(lmap[b:b + 1], normals[b:b + 1], method=method)[0], out[b])
            torch.testing.assert_close(diffuse_irradiance(lmap[b:b + 1], normals, method=method)[b], out[b])
            torch.testing.assert_close(diffuse_irradiance(lmap, normals[b:b + 1], method=method)[b], out[b])
        strided = torch.randn(3, 4, 10, 3, generator=gen, dtype=torch.float64)[:, :, ::2]
        torch.testing.assert_close(diffuse_irradiance(lmap.transpose(2, 3).contiguous().transpose(2, 3), strided,
                                                      method=method),
                                   diffuse_irradiance(lmap, strided.contiguous(), method=method))
        assert diffuse_irradiance(lmap[:0], normals[:1], method=method).shape == (0, 2, 4, 5)
        assert diffuse_irradiance(lmap, normals[:, :0], method=method).shape == (3, 2, 0, 5)
        assert diffuse_irradiance(lmap.half(), normals, method=method).dtype == torch.float16


def test_normals_any_length_and_degenerate() -> None:
    gen = torch.Generator().manual_seed(10)
    lmap = torch.rand(1, 3, 8, 16, generator=gen, dtype=torch.float64)
    normals = _normals(gen)
    bad = torch.tensor([[[[0.0, 0, 0], [NAN, 0, 0], [1, INF, 0], [0, 1, 0]]]], dtype=torch.float64)
    for method in ("sh", "exact"):
        ref = diffuse_irradiance(lmap, normals, method=method)
        for scale in (1e-30, 7.0, 1e30):
            torch.testing.assert_close(diffuse_irradiance(lmap, normals * scale, method=method), ref)
        out = diffuse_irradiance(lmap, bad, method=method)  # zero and non-finite normals: +Y
        torch.testing.assert_close(out, out[..., 3:].expand_as(out), rtol=0, atol=1e-14)


def test_negative_texels_linear() -> None:
    gen = torch.Generator().manual_seed(11)
    lmap = torch.randn(1, 2, 6, 12, generator=gen, dtype=torch.float64)
    normals = _normals(gen)
    for method in ("sh", "exact"):
        out = diffuse_irradiance(-lmap, normals, method=method)
        assert bool(torch.isfinite(out).all())
        torch.testing.assert_close(out, -diffuse_irradiance(lmap, normals, method=method))


def test_errors() -> None:
    lmap, normals = torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 3)
    for bad in (-1, 2.0, True, None):
        with pytest.raises(ValueError, match=r"order must be an int in \[0, 1000\]"):
            DiffuseIrradiance(bad)
        with pytest.raises(ValueError, match=r"order must be an int in \[0, 1000\]"):
            diffuse_irradiance(lmap, normals, order=bad)
    with pytest.raises(ValueError, match="window must be one of"):
        DiffuseIrradiance(2, "hann")
    with pytest.raises(ValueError, match="method must be one of"):
        diffuse_irradiance(lmap, normals, method="brute")
    with pytest.raises(ValueError, match="window applies to method='sh' only"):
        DiffuseIrradiance(2, "lanczos", "exact")
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        diffuse_irradiance(torch.rand(1, 3, 8, 8), normals)
    with pytest.raises(ValueError, match=r"normals must be \(B, h, w, 3\)"):
        diffuse_irradiance(lmap, torch.randn(1, 2, 3))
    with pytest.raises(ValueError, match="normals batch 3 does not match"):
        diffuse_irradiance(torch.rand(2, 3, 8, 16), torch.randn(3, 2, 2, 3))
    with pytest.raises(ValueError, match="texels x"):
        diffuse_irradiance(torch.rand(1, 1, 64, 128), torch.randn(1, 128, 128, 3), method="exact")
    for method in ("sh", "exact"):
        x = lmap.clone()
        x[0, 0, 0, 0] = NAN
        with pytest.raises(NonFiniteError, match="1 NaN and 0 inf"):
            diffuse_irradiance(x, normals, method=method)
        x[0, 0, 0, 0] = INF
        with pytest.raises(NonFiniteError, match="0 NaN and 1 inf"):
            diffuse_irradiance(x, normals, method=method)


# ------------------------------------------------------------------------------------------------ gradients


@pytest.mark.parametrize("method", ["sh", "exact"])
def test_gradcheck_map_and_normals(method: str) -> None:
    gen = torch.Generator().manual_seed(12)
    lmap = torch.rand(1, 2, 2, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    normals = torch.randn(1, 2, 3, 3, generator=gen, dtype=torch.float64)
    normals[0, 0, 0] = torch.tensor([0.1, 1.0, -0.2])  # near the pole
    normals[0, 0, 1] = torch.tensor([-1.0, 0.3, 0.0])  # on the seam
    normals.requires_grad_()
    assert torch.autograd.gradcheck(lambda m, n: diffuse_irradiance(m, n, order=3, method=method),
                                    (lmap, normals))


@pytest.mark.parametrize("method", ["sh", "exact"])
def test_gradients_finite_at_poles_and_degenerate_normals(method: str) -> None:
    lmap = torch.rand(1, 1, 4, 8, dtype=torch.float64, requires_grad=True)
    normals = torch.tensor([[[[0, 1.0, 0], [0, -1, 0], [-1, 0, 0.0], [0, 0, 0], [NAN, 0, 0], [1, 0, 0]]]],
                           dtype=torch.float64, requires_grad=True)
    diffuse_irradiance(lmap, normals, method=method).sum().backward()
    assert bool(torch.isfinite(normals.grad).all()) and bool(torch.isfinite(lmap.grad).all())
    assert float(normals.grad[0, 0, 3:5].abs().max()) == 0.0


# -------------------------------------------------------------------------------------------------- ONNX


def test_onnx_export(tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torch.export import Dim

    from torchenv.export import export_onnx, run_onnx

    module = DiffuseIrradiance(2, "lanczos")
    gen = torch.Generator().manual_seed(13)
    edges = torch.tensor([[(0, 1, 0), (0, -1, 0), (0, 2, -0.0), (-0.0, -3, 0.0), (-1, 0, 0.0), (-1, 0, -0.0)],
                          [(-2, 0.7, 0.0), (-2, -0.7, -0.0), (1, 0, -0.0), (0, 0, 0), (NAN, 0, 0), (INF, 1, 0)]])
    batch, rows, cols = Dim("B"), Dim("h"), Dim("w")
    lmap = torch.rand(2, 3, 16, 32, generator=gen)
    normals = torch.cat([edges.expand(2, -1, -1, -1), torch.randn(2, 1, 6, 3, generator=gen)], 1)
    path = export_onnx(module, (lmap, normals), tmp_path / "irr.onnx",
                       ({0: batch}, {0: batch, 1: rows, 2: cols}))
    for b, extra in ((2, 1), (3, 4), (1, 0)):
        lm = torch.rand(b, 3, 16, 32, generator=gen) * 4
        nm = torch.cat([edges.expand(b, -1, -1, -1), torch.randn(b, extra, 6, 3, generator=gen)], 1)
        got = run_onnx(path, lm, nm)[0]
        with torch.no_grad():
            want = module(lm, nm).numpy()
        assert got.shape == want.shape and np.isfinite(got).all()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
        np.testing.assert_allclose(got[:, :, 0, 4], got[:, :, 0, 5], rtol=0, atol=1e-4)  # seam, both zeros
        np.testing.assert_allclose(got[:, :, 1, 3:6], np.repeat(got[:, :, 0, :1], 3, -1), rtol=0, atol=1e-4)
