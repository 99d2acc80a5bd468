"""The split-sum BRDF table and its lookup, against independent float64 quadratures, closed forms and a published
table (the glTF sample viewer's ``lut_ggx``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchenv
from torchenv.light.brdf import BrdfLutSample, _lut_table, brdf_integral, brdf_lut, brdf_lut_sample
from torchenv.light.microfacet import smith_g1

SIZE = 64
TOL = 2e-3  # the bound for the table against a much denser quadrature


def _gl(n: int, lo: float, hi: float) -> tuple[torch.Tensor, torch.Tensor]:
    x, w = np.polynomial.legendre.leggauss(n)
    return torch.tensor(lo + (hi - lo) * (x + 1) / 2), torch.tensor(w * (hi - lo) / 2)


def _centres(idx: torch.Tensor, size: int = SIZE) -> torch.Tensor:
    return (idx.double() + 0.5) / size


def _g2(nl: torch.Tensor, nv: torch.Tensor, a: torch.Tensor | float, masking: str) -> torch.Tensor:
    """The masking-shadowing terms, written here from their papers (not torchenv.light.microfacet): Smith's GGX
    ``Lambda = (sqrt(1 + alpha^2 tan^2) - 1) / 2`` (Walter et al. 2007, Heitz 2014), height-correlated
    ``1 / (1 + Lambda_l + Lambda_v)`` or separable ``1 / ((1 + Lambda_l)(1 + Lambda_v))``; Smith-Schlick
    ``x / (x (1 - k) + k)`` per direction, ``k = alpha / 2`` (Karis 2013). 0 below the horizon."""
    if masking == "smith-schlick":
        k = a / 2
        return nl.clamp_min(0) / (nl.clamp_min(0) * (1 - k) + k) * (nv / (nv * (1 - k) + k))
    c = nl.clamp_min(1e-300)
    lam_l = (torch.sqrt(1 + a * a * (1 - c * c) / (c * c)) - 1) / 2
    lam_v = (torch.sqrt(1 + a * a * (1 - nv * nv) / (nv * nv)) - 1) / 2
    g = 1 / (1 + lam_l + lam_v) if masking == "smith" else 1 / ((1 + lam_l) * (1 + lam_v))
    return torch.where(nl > 0, g, torch.zeros_like(g))


def _half_vector_reference(nv: torch.Tensor, r: torch.Tensor, masking: str = "smith", n: int = 256, m: int = 128):
    """(A, B) by a dense Gauss-Legendre rule over the half vector, the horizon n.l > 0 as a mask.

    The half vector's polar angle is ``atan(alpha tan(psi))`` (so that ``D (n.h) dh`` is uniform in
    ``sin^2 psi``), its azimuth ``phi`` runs over ``[0, pi]`` (the integrand is even in ``phi``). With
    ``dl = 4 (v.h) dh``: ``f cos dl = G F (v.h) / ((n.v) (n.h)) d(sin^2 psi) dphi / pi``. Written apart from the
    library (no horizon split, another rule, 15 times the nodes, its own G).
    """
    a = (r * r).view(-1, 1, 1)
    nv = nv.view(-1, 1, 1)
    psi, wpsi = _gl(n, 0.0, math.pi / 2)
    phi, wphi = _gl(m, 0.0, math.pi)
    psi, wpsi = psi.view(1, -1, 1), wpsi.view(1, -1, 1)
    th = torch.atan(a * torch.tan(psi))
    ch, sh = torch.cos(th), torch.sin(th)
    sv = torch.sqrt(1 - nv * nv)
    vh = sv * sh * torch.cos(phi) + nv * ch
    nl = 2 * vh * ch - nv
    g = _g2(nl, nv, a, masking)
    f = g * vh / (nv * ch) * (2 * torch.sin(psi) * torch.cos(psi) * wpsi * wphi / math.pi)
    fc = (1 - vh).clamp_min(0) ** 5
    return (f * (1 - fc)).sum((1, 2)), (f * fc).sum((1, 2))


def _light_reference(nv: float, r: float, masking: str = "smith", n: int = 256, m: int = 128) -> tuple[float, float]:
    """(A, B) straight from the definition, integrated over the light direction l on the hemisphere.

    ``integral D(h) G(l, v) F(v.h) / (4 (n.v)) dl`` with ``l = (theta, phi)`` about the normal (+Z), Gauss-Legendre
    in both angles (``phi`` over ``[0, pi]``, doubled). Resolves GGX lobes of roughness >= 0.25.
    """
    a = r * r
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
    g = _g2(nl, torch.tensor(nv, dtype=torch.float64), a, masking)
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


@pytest.mark.parametrize("masking", ["smith-separable", "smith-schlick"])
def test_named_options_against_their_quadratures(masking) -> None:
    """The named options (Mitsuba's separable Smith, Karis' Smith-Schlick) against the same dense rule with their
    G: the old Smith-Schlick table is still what ``masking="smith-schlick"`` gives."""
    size = 8
    lut = brdf_lut(size, dtype=torch.float64, masking=masking)
    i, j = (t.reshape(-1) for t in torch.meshgrid(torch.arange(size), torch.tensor([0, 3, 7]), indexing="ij"))
    a, b = _half_vector_reference(_centres(j, size), _centres(i, size), masking)
    assert float((lut[0, i, j] - a).abs().max()) <= TOL
    assert float((lut[1, i, j] - b).abs().max()) <= TOL
    a, b = _light_reference(0.05, 0.9, masking)
    got = brdf_integral(0.05, 0.9, masking)
    assert abs(float(got[0]) - a) <= TOL and abs(float(got[1]) - b) <= TOL


def test_masking_options_differ_as_their_g1() -> None:
    """The issue's hand value: at n.v = 0.5, alpha = 0.36 (r = 0.6), Smith's G1 = 1 / (1 + Lambda) with
    Lambda = (sqrt(1 + 0.1296 * 3) - 1) / 2 is 0.918, Smith-Schlick's 0.5 / (0.5 * 0.82 + 0.18) = 0.847; so the
    Smith-Schlick table is darker, the separable one (G1 G1 <= the correlated G2) too, and at alpha = 1 (where
    k = alpha / 2 makes Schlick's G1 = 2x / (1 + x), Smith's exactly) Schlick and the separable term agree."""
    x = torch.tensor(0.5, dtype=torch.float64)
    assert float(smith_g1(x, 0.36)) == pytest.approx(1 / (1 + (math.sqrt(1 + 0.1296 * 3) - 1) / 2), abs=1e-12)
    assert round(float(smith_g1(x, 0.36)), 3) == 0.918
    assert round(float(smith_g1(x, 0.36, "smith-schlick")), 3) == 0.847
    e = {m: sum(brdf_integral(0.5, 0.6, m)) for m in ("smith", "smith-separable", "smith-schlick")}
    assert float(e["smith-schlick"]) < float(e["smith-separable"]) < float(e["smith"])
    e1 = [brdf_integral(0.4, 1.0, m) for m in ("smith-separable", "smith-schlick")]
    assert float((e1[0][0] - e1[1][0]).abs()) < 1e-12 and float((e1[0][1] - e1[1][1]).abs()) < 1e-12


# The glTF sample viewer's split-sum table ``lut_ggx.png`` (GGX, height-correlated Smith ``V_SmithGGXCorrelated``,
# Schlick; importance sampled; 8-bit RGB, R = A, G = B), 256 x 256 with n.v along x and roughness along y at texel
# centres, row 0 roughness 0. Copied from novorender/ts, core3d/lut_ggx.png, commit
# 5d86eb202529a1ae26abc1801120002343695816 (its "default ibl textures"), as ``PIL.Image.open(...)`` reads it:
# rows 12, 51, 102, 153, 204, 255 (roughness (i + 0.5) / 256), columns 25, 51, 102, 153, 204, 255 (n.v likewise).
_GLTF_ROWS = (12, 51, 102, 153, 204, 255)
_GLTF_COLS = (25, 51, 102, 153, 204, 255)
_GLTF_A = ((104, 172, 235, 252, 255, 255), (116, 173, 233, 251, 254, 255), (171, 183, 217, 237, 244, 247),
           (201, 194, 193, 199, 205, 210), (201, 184, 163, 152, 146, 142), (188, 160, 126, 105, 90, 79))
_GLTF_B = ((151, 83, 20, 3, 0, 0), (119, 75, 20, 3, 0, 0), (54, 38, 14, 3, 0, 0), (24, 16, 7, 2, 0, 0),
           (11, 7, 3, 1, 0, 0), (6, 4, 1, 0, 0, 0))


def test_against_the_gltf_sample_viewer_table() -> None:
    """Measured over these 36 texels, in 8-bit steps (1/255): within 0.6 of a step for n.v >= 0.2 (rounding: half
    a step), 1.4 steps at n.v = 0.1 (their importance sampling's noise at grazing angles, where their value is the
    lower; over the whole 256^2 table at n.v >= 0.05: 1.1e-2 in A at n.v = 0.05, rms 3e-3). The separable and
    Smith-Schlick terms miss it by 0.19 in A."""
    nv = torch.tensor([(j + 0.5) / 256 for j in _GLTF_COLS], dtype=torch.float64).expand(6, 6)
    r = torch.tensor([(i + 0.5) / 256 for i in _GLTF_ROWS], dtype=torch.float64)[:, None].expand(6, 6)
    want_a = torch.tensor(_GLTF_A, dtype=torch.float64) / 255
    want_b = torch.tensor(_GLTF_B, dtype=torch.float64) / 255
    a, b = brdf_integral(nv, r)
    step = 1 / 255
    assert float((a - want_a)[:, 1:].abs().max()) <= step and float((b - want_b)[:, 1:].abs().max()) <= step
    assert float((a - want_a).abs().max()) <= 1.5 * step and float((b - want_b).abs().max()) <= 1.5 * step
    for masking in ("smith-separable", "smith-schlick"):
        a, _ = brdf_integral(nv, r, masking)
        assert float((a - want_a).abs().max()) > 0.1


def test_mirror_closed_form() -> None:
    """Roughness 0: l is the mirror direction and h = n, so A + B = G2(n.v, n.v) and B = G2 (1 - n.v)^5 exactly; G2
    is 1 up to the alpha^2 >= 1e-12 that keeps D finite (Lambda = 1e-12 tan^2 / 4: 5e-7 at n.v = 1e-3)."""
    nv = torch.tensor([1e-3, 0.05, 0.3, 0.5, 0.9, 1.0], dtype=torch.float64)
    a, b = brdf_integral(nv, 0.0)
    lam = 1e-12 * (1 - nv * nv) / (nv * nv) / 4
    g = 1 / (1 + 2 * lam)
    torch.testing.assert_close(a + b, g, rtol=0, atol=1e-9)
    torch.testing.assert_close(b, g * (1 - nv) ** 5, rtol=0, atol=1e-9)
    torch.testing.assert_close(a + b, torch.ones_like(nv), rtol=0, atol=6e-7)


def test_first_row_is_nearly_the_mirror() -> None:
    """Row 0 (roughness 0.5/64, alpha 6e-5): the mirror's F times the masking G2(n.v, n.v) of its tiny alpha."""
    lut = brdf_lut(SIZE, dtype=torch.float64)
    nv = _centres(torch.arange(SIZE))
    a2 = (0.5 / SIZE) ** 4
    lam = (torch.sqrt(1 + a2 * (1 - nv * nv) / (nv * nv)) - 1) / 2
    g = 1 / (1 + 2 * lam)
    fc = (1 - nv) ** 5
    torch.testing.assert_close(lut[0, 0], g * (1 - fc), rtol=0, atol=1e-4)
    torch.testing.assert_close(lut[1, 0], g * fc, rtol=0, atol=1e-4)
    # and the lookup at roughness 0 reads that row: A + B = 1 up to the masking of n.v -> 0 (1.5e-5 at 1/128)
    a, b = brdf_lut_sample(brdf_lut(SIZE, dtype=torch.float64), nv, torch.zeros(SIZE, dtype=torch.float64))
    torch.testing.assert_close(a + b, torch.ones_like(a), rtol=0, atol=1e-4)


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


def test_lut_cache_keys_on_masking() -> None:
    torchenv.clear_caches()
    smith, schlick = brdf_lut(4), brdf_lut(4, masking="smith-schlick")
    assert _lut_table.cache_info().currsize == 2
    assert float((smith - schlick).abs().max()) > 0.01
    torch.testing.assert_close(brdf_lut(4, masking="smith"), smith, rtol=0, atol=0)
    torch.testing.assert_close(brdf_lut(4, masking="smith-schlick"), schlick, rtol=0, atol=0)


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
    with pytest.raises(ValueError, match="masking"):
        brdf_integral(0.5, 0.5, "ggx")
    with pytest.raises(ValueError, match="masking"):
        brdf_lut(4, masking="schlick")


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
