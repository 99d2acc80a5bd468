"""The split-sum BRDF table and its lookup, against independent float64 quadratures and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchenv
from torchenv.light.brdf import BrdfLutSample, _lut_table, brdf_integral, brdf_lut, brdf_lut_sample

SIZE = 64
TOL = 2e-3  # the bound for the table against a much denser quadrature


def _gl(n: int, lo: float, hi: float) -> tuple[torch.Tensor, torch.Tensor]:
    x, w = np.polynomial.legendre.leggauss(n)
    return torch.tensor(lo + (hi - lo) * (x + 1) / 2), torch.tensor(w * (hi - lo) / 2)


def _centres(idx: torch.Tensor, size: int = SIZE) -> torch.Tensor:
    return (idx.double() + 0.5) / size


def _half_vector_reference(nv: torch.Tensor, r: torch.Tensor, n: int = 256, m: int = 128):
    """(A, B) by a dense Gauss-Legendre rule over the half vector, the horizon n.l > 0 as a mask.

    The half vector's polar angle is ``atan(alpha tan(psi))`` (so that ``D (n.h) dh`` is uniform in
    ``sin^2 psi``), its azimuth ``phi`` runs over ``[0, pi]`` (the integrand is even in ``phi``). With
    ``dl = 4 (v.h) dh``: ``f cos dl = G F (v.h) / ((n.v) (n.h)) d(sin^2 psi) dphi / pi``. Written apart from the
    library (no horizon split, another rule, 15 times the nodes).
    """
    a = (r * r).view(-1, 1, 1)
    k = a / 2
    nv = nv.view(-1, 1, 1)
    psi, wpsi = _gl(n, 0.0, math.pi / 2)
    phi, wphi = _gl(m, 0.0, math.pi)
    psi, wpsi = psi.view(1, -1, 1), wpsi.view(1, -1, 1)
    th = torch.atan(a * torch.tan(psi))
    ch, sh = torch.cos(th), torch.sin(th)
    sv = torch.sqrt(1 - nv * nv)
    vh = sv * sh * torch.cos(phi) + nv * ch
    nl = (2 * vh * ch - nv).clamp_min(0)
    g = nl / (nl * (1 - k) + k) * (nv / (nv * (1 - k) + k))
    f = g * vh / (nv * ch) * (2 * torch.sin(psi) * torch.cos(psi) * wpsi * wphi / math.pi)
    fc = (1 - vh).clamp_min(0) ** 5
    return (f * (1 - fc)).sum((1, 2)), (f * fc).sum((1, 2))


def _light_reference(nv: float, r: float, n: int = 256, m: int = 128) -> tuple[float, float]:
    """(A, B) straight from the definition, integrated over the light direction l on the hemisphere.

    ``integral D(h) G(l, v) F(v.h) / (4 (n.v)) dl`` with ``l = (theta, phi)`` about the normal (+Z), Gauss-Legendre
    in both angles (``phi`` over ``[0, pi]``, doubled). Resolves GGX lobes of roughness >= 0.25.
    """
    a = r * r
    k = a / 2
    th, wt = _gl(n, 0.0, math.pi / 2)
    ph, wp = _gl(m, 0.0, math.pi)
    t, p = torch.meshgrid(th, ph, indexing="ij")
    st = torch.sin(t)
    l = torch.stack([st * torch.cos(p), st * torch.sin(p), torch.cos(t)], -1)
    v = torch.tensor([math.sqrt(1 - nv * nv), 0.0, nv], dtype=torch.float64)
    h = l + v
    h = h / h.norm(dim=-1, keepdim=True)
    nh, vh, nl = h[..., 2], (h * v).sum(-1), l[..., 2]
    d = a * a / (math.pi * (nh * nh * (a * a - 1) + 1) ** 2)
    g = nl / (nl * (1 - k) + k) * (nv / (nv * (1 - k) + k))
    f = d * g / (4 * nv) * st * wt[:, None] * wp[None, :] * 2
    fc = (1 - vh) ** 5
    return float((f * (1 - fc)).sum()), float((f * fc).sum())


# ------------------------------------------------------------------------------------------------ accuracy


def test_lut_against_dense_half_vector_quadrature() -> None:
    lut = brdf_lut(SIZE, dtype=torch.float64)
    rows = torch.tensor(sorted({*range(0, SIZE, 4), 1, 2, SIZE - 1}))
    cols = torch.tensor([0, 1, 3, 10, 30, SIZE - 1])
    i, j = (t.reshape(-1) for t in torch.meshgrid(rows, cols, indexing="ij"))
    a, b = _half_vector_reference(_centres(j), _centres(i))
    assert float((lut[0, i, j] - a).abs().max()) <= TOL
    assert float((lut[1, i, j] - b).abs().max()) <= TOL


def test_lut_against_light_direction_quadrature() -> None:
    lut = brdf_lut(SIZE, dtype=torch.float64)
    for row in (16, 24, 32, 45, 63):  # roughness 0.26 to 0.99
        for col in (0, 5, 20, 40, 63):  # n.v from grazing (0.008) to 0.99
            a, b = _light_reference((col + 0.5) / SIZE, (row + 0.5) / SIZE)
            assert abs(float(lut[0, row, col]) - a) <= TOL
            assert abs(float(lut[1, row, col]) - b) <= TOL


def test_mirror_closed_form() -> None:
    """Roughness 0: l is the mirror direction, G = 1 (k = 0), so A + B = 1 and B = (1 - n.v)^5 exactly."""
    nv = torch.tensor([1e-3, 0.05, 0.3, 0.5, 0.9, 1.0], dtype=torch.float64)
    a, b = brdf_integral(nv, 0.0)
    torch.testing.assert_close(a + b, torch.ones_like(nv), rtol=0, atol=1e-9)
    torch.testing.assert_close(b, (1 - nv) ** 5, rtol=0, atol=1e-9)


def test_first_row_is_nearly_the_mirror() -> None:
    """Row 0 (roughness 0.5/64, alpha 6e-5): the mirror's F times the masking G1(n.v)^2 of its tiny k."""
    lut = brdf_lut(SIZE, dtype=torch.float64)
    nv = _centres(torch.arange(SIZE))
    k = ((0.5 / SIZE) ** 2) / 2
    g = (nv / (nv * (1 - k) + k)) ** 2
    fc = (1 - nv) ** 5
    torch.testing.assert_close(lut[0, 0], g * (1 - fc), rtol=0, atol=1e-4)
    torch.testing.assert_close(lut[1, 0], g * fc, rtol=0, atol=1e-4)
    # and the lookup at roughness 0 reads that row: A + B = 1 up to the masking of n.v -> 0
    a, b = brdf_lut_sample(brdf_lut(SIZE, dtype=torch.float64), nv[8:], torch.zeros(SIZE - 8, dtype=torch.float64))
    torch.testing.assert_close(a + b, torch.ones_like(a), rtol=0, atol=2e-3)


def test_lut_bounds() -> None:
    lut = brdf_lut(SIZE, dtype=torch.float64)
    assert bool((lut >= 0).all()) and bool((lut[0] + lut[1] <= 1 + 1e-9).all())
    # at n.v = 1 the albedo A + B falls with roughness (more of the lobe is masked or leaves the hemisphere)
    assert bool(((lut[0, :, -1] + lut[1, :, -1]).diff() < 0).all())


# ------------------------------------------------------------------------------------------------ the table


def test_lut_shapes_dtypes_and_fresh_copies() -> None:
    for size in (1, 5, 16):
        assert brdf_lut(size).shape == (2, size, size)
    assert brdf_lut(8).dtype == torch.float32
    assert brdf_lut(8, dtype=torch.float64).dtype == torch.float64
    assert brdf_lut(8, dtype=torch.float16).dtype == torch.float16
    first = brdf_lut(8)
    first.zero_()  # the caller's tensor: the cache must not see this
    assert float(brdf_lut(8).sum()) > 0
    torch.testing.assert_close(brdf_lut(8, dtype=torch.float64).float(), brdf_lut(8), rtol=0, atol=0)


def test_lut_texel_centres() -> None:
    """Texel (i, j) is roughness (i + 0.5) / size, n.v = (j + 0.5) / size: rows roughness, columns n.v."""
    size = 6
    lut = brdf_lut(size, dtype=torch.float64)
    for i, j in ((0, 5), (3, 1), (5, 0), (2, 2)):
        a, b = brdf_integral((j + 0.5) / size, (i + 0.5) / size)
        assert float(lut[0, i, j]) == pytest.approx(float(a), abs=1e-15)
        assert float(lut[1, i, j]) == pytest.approx(float(b), abs=1e-15)


def test_lut_cache_cleared_by_clear_caches() -> None:
    brdf_lut(4)
    assert _lut_table.cache_info().currsize >= 1
    torchenv.clear_caches()
    assert _lut_table.cache_info().currsize == 0
    assert brdf_lut(4).shape == (2, 4, 4)


def test_lut_errors() -> None:
    for bad in (0, -3, 2.5, True, "64"):
        with pytest.raises(ValueError, match="size"):
            brdf_lut(bad)
    with pytest.raises(TypeError, match="dtype"):
        brdf_lut(4, dtype=torch.int32)
    with pytest.raises(ValueError, match="n_dot_v"):
        brdf_integral(0.0, 0.5)
    with pytest.raises(ValueError, match="n_dot_v"):
        brdf_integral(float("nan"), 0.5)
    with pytest.raises(ValueError, match="roughness"):
        brdf_integral(0.5, 1.5)


# ------------------------------------------------------------------------------------------------ the lookup


def _bilinear_by_hand(lut: torch.Tensor, nv: float, r: float) -> torch.Tensor:
    h, w = lut.shape[1:]
    x = min(max(nv * w - 0.5, 0.0), w - 1.0)
    y = min(max(r * h - 0.5, 0.0), h - 1.0)
    x0, y0 = min(int(math.floor(x)), max(w - 2, 0)), min(int(math.floor(y)), max(h - 2, 0))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = lut[:, y0, x0] * (1 - fx) + lut[:, y0, x1] * fx
    bottom = lut[:, y1, x0] * (1 - fx) + lut[:, y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def test_lookup_hand_values() -> None:
    lut = torch.rand(2, 3, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    points = [(0.1, 0.5), (0.5, 1 / 6), (0.9, 0.95), (0.3, 0.0), (1.0, 1.0), (0.0, 0.4), (0.77, 0.61)]
    nv = torch.tensor([p[0] for p in points], dtype=torch.float64)
    r = torch.tensor([p[1] for p in points], dtype=torch.float64)
    a, b = brdf_lut_sample(lut, nv, r)
    for k, (x, y) in enumerate(points):
        want = _bilinear_by_hand(lut, x, y)
        assert float(a[k]) == pytest.approx(float(want[0]), abs=1e-14)
        assert float(b[k]) == pytest.approx(float(want[1]), abs=1e-14)
    # at a texel centre: the texel itself
    a, b = brdf_lut_sample(lut, 2.5 / 5, 1.5 / 3)
    assert float(a) == pytest.approx(float(lut[0, 1, 2]), abs=1e-15)
    assert float(b) == pytest.approx(float(lut[1, 1, 2]), abs=1e-15)


def test_lookup_clamps_and_bad_values() -> None:
    lut = brdf_lut(16, dtype=torch.float64)
    nan, inf = float("nan"), float("inf")
    nv = torch.tensor([-1.0, 0.0, 0.5 / 16, 2.0, inf, -inf, nan, 0.5], dtype=torch.float64)
    r = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, nan], dtype=torch.float64)
    a, b = brdf_lut_sample(lut, nv, r)
    assert bool(torch.isfinite(a).all() and torch.isfinite(b).all())
    first, last = brdf_lut_sample(lut, 0.5 / 16, 0.5), brdf_lut_sample(lut, 1.0, 0.5)
    for k in (0, 1, 2, 5, 6):  # n.v <= 0, -inf and NaN read the first column
        assert float(a[k]) == float(first[0]) and float(b[k]) == float(first[1])
    for k in (3, 4):  # n.v >= 1 and inf read the last
        assert float(a[k]) == float(last[0]) and float(b[k]) == float(last[1])
    row0 = brdf_lut_sample(lut, 0.5, 0.0)  # NaN roughness reads roughness 0
    assert float(a[7]) == float(row0[0]) and float(b[7]) == float(row0[1])


def test_lookup_shapes_and_dtypes() -> None:
    lut = brdf_lut(8)
    a, b = brdf_lut_sample(lut, torch.rand(2, 1, 4, 5), torch.rand(2, 1, 1, 5))
    assert a.shape == b.shape == (2, 1, 4, 5) and a.dtype == torch.float32
    a, b = brdf_lut_sample(lut, 0.5, torch.rand(3))
    assert a.shape == (3,)
    a, b = brdf_lut_sample(lut.half(), torch.rand(3).half(), 0.2)
    assert a.dtype == torch.float32  # half tables are read in float32
    a, b = brdf_lut_sample(lut, torch.rand(3, dtype=torch.float64), 0.2)
    assert a.dtype == torch.float64
    a, b = brdf_lut_sample(lut, torch.rand(0, 4), torch.rand(0, 4))
    assert a.shape == (0, 4)
    a, b = BrdfLutSample()(lut, torch.rand(2, 3), torch.rand(2, 3))
    assert a.shape == (2, 3)
    one = torch.rand(2, 1, 1)  # a 1 x 1 table is a constant
    a, b = brdf_lut_sample(one, torch.rand(4), torch.rand(4))
    assert bool((a == one[0, 0, 0]).all()) and bool((b == one[1, 0, 0]).all())


def test_lookup_errors() -> None:
    lut = brdf_lut(8)
    with pytest.raises(ValueError, match=r"\(2, H, W\)"):
        brdf_lut_sample(torch.rand(3, 8, 8), 0.5, 0.5)
    with pytest.raises(ValueError, match=r"\(2, H, W\)"):
        brdf_lut_sample(torch.rand(1, 2, 8, 8), 0.5, 0.5)
    with pytest.raises(TypeError, match="lut"):
        brdf_lut_sample(torch.ones(2, 8, 8, dtype=torch.int64), 0.5, 0.5)
    with pytest.raises(TypeError, match="n_dot_v"):
        brdf_lut_sample(lut, torch.ones(3, dtype=torch.int64), 0.5)
    with pytest.raises(TypeError, match="roughness"):
        brdf_lut_sample(lut, 0.5, "rough")
    with pytest.raises(RuntimeError):  # shapes that do not broadcast
        brdf_lut_sample(lut, torch.rand(3), torch.rand(4))


def test_lookup_gradcheck() -> None:
    """float64 gradcheck w.r.t. the table and both coordinates, at points away from the texel-centre kinks."""
    g = torch.Generator().manual_seed(3)
    lut = torch.rand(2, 4, 6, dtype=torch.float64, generator=g, requires_grad=True)
    # between centres: n.v in texel-centre intervals of 6 columns, roughness of 4 rows (kinks at (k + 0.5) / n)
    nv = ((torch.tensor([0, 1, 2, 3, 4, 2]) + 0.5 + torch.rand(6, generator=g, dtype=torch.float64) * 0.8 + 0.1) / 6)
    r = ((torch.tensor([0, 1, 2, 1, 0, 2]) + 0.5 + torch.rand(6, generator=g, dtype=torch.float64) * 0.8 + 0.1) / 4)
    nv, r = nv.requires_grad_(), r.requires_grad_()
    assert torch.autograd.gradcheck(lambda t, x, y: brdf_lut_sample(t, x, y), (lut, nv, r))
    # clamped regions: zero gradient w.r.t. the coordinate, finite everywhere (NaN included)
    x = torch.tensor([-0.5, 0.01, 1.5, float("nan")], dtype=torch.float64, requires_grad=True)
    a, b = brdf_lut_sample(lut, x, torch.full((4,), 0.3, dtype=torch.float64))
    (a + b).sum().backward()
    assert bool(torch.isfinite(x.grad).all()) and bool((x.grad == 0).all())


def test_lookup_onnx(tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torch.export import Dim

    from torchenv.export import export_onnx, run_onnx

    lut = brdf_lut(16)
    n = Dim("n")
    nv = torch.cat([torch.tensor([0.0, 1.0, -0.3, 1.7, 0.5 / 16, float("nan")]), torch.rand(10)])
    r = torch.cat([torch.tensor([0.0, 1.0, 0.5, 0.25, float("nan"), 1.2]), torch.rand(10)])
    path = export_onnx(BrdfLutSample(), (lut, nv, r), tmp_path / "lut.onnx", ({}, {0: n}, {0: n}))
    for k in (16, 7):
        got = run_onnx(path, lut, nv[:k], r[:k])
        want = brdf_lut_sample(lut, nv[:k], r[:k])
        for g_, w_ in zip(got, want, strict=True):
            assert np.isfinite(g_).all()
            np.testing.assert_allclose(g_, w_.numpy(), rtol=0, atol=1e-4)
