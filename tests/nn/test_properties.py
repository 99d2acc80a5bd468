"""Property-based tests of ``torchenv.nn`` on random shapes, pads, content, cameras and rotations
(:mod:`torchenv.testing.strategies`): the padding rules of ``docs/conventions.md`` texel by texel (exact rational
references), the column-roll equivariance of the spherical convolution, perspective views as lookups along their
documented rays, range preservation of views and stitching, finite output and module == function.
"""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
import torch

pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchenv.core.sampling import radial_sample  # noqa: E402
from torchenv.nn import (  # noqa: E402
    CubePad,
    EquirectToPerspective,
    PerspectiveToEquirect,
    SphericalConv2d,
    SphericalPad,
    cube_pad,
    equirect_to_perspective,
    perspective_cameras,
    perspective_to_equirect,
    spherical_conv2d,
    spherical_pad,
)
from torchenv.testing import assert_in_range  # noqa: E402
from torchenv.testing.strategies import cube_maps, equirect_maps, strided  # noqa: E402

F64 = torch.float64
DTYPES = st.sampled_from([torch.float32, torch.float64])
ANGLES = st.tuples(st.floats(-360, 360), st.floats(-90, 90), st.floats(-180, 180))


# --------------------------------------------------------------------------------------------- padding


@st.composite
def spherical_pads(draw, h: int) -> tuple[int, int, int, int]:
    return (draw(st.integers(0, h)), draw(st.integers(0, h)), draw(st.integers(0, 2 * h)),
            draw(st.integers(0, 2 * h)))


@given(x=equirect_maps(heights=st.integers(1, 8)), data=st.data(), dtype=DTYPES)
def test_spherical_pad_is_the_texel_at_the_same_direction(x, data, dtype):
    """Every padded texel is the map's texel at its direction (docs/conventions.md): columns wrap; row ``-1 - i``
    is row ``i`` half a turn on, row ``H + i`` is row ``H - 1 - i`` half a turn on. Exact (a copy), for any pads
    within the limits and any layout; ``SphericalPad`` equals it."""
    x = x.to(dtype)
    h, w = x.shape[-2:]
    top, bottom, left, right = data.draw(spherical_pads(h))
    out = spherical_pad(x, (top, bottom, left, right))
    assert out.shape == (*x.shape[:2], h + top + bottom, w + left + right) and out.is_contiguous()
    rows = torch.arange(-top, h + bottom)
    cols = torch.arange(-left, w + right)
    over = (rows < 0) | (rows >= h)
    src_row = torch.where(rows < 0, -1 - rows, torch.where(rows >= h, 2 * h - 1 - rows, rows))
    src_col = (cols.view(1, -1) + torch.where(over, w // 2, 0).view(-1, 1)) % w
    want = x[:, :, src_row.view(-1, 1), src_col]
    assert torch.equal(out, want)
    assert torch.equal(SphericalPad((top, bottom, left, right))(x), out)


# GL cube table (docs/conventions.md): face -> (major axis, sign, (sc axis, sign), (tc axis, sign)).
_GL = ((0, 1, (2, -1), (1, -1)), (0, -1, (2, 1), (1, -1)), (1, 1, (0, 1), (2, 1)),
       (1, -1, (0, 1), (2, -1)), (2, 1, (0, 1), (1, -1)), (2, -1, (0, -1), (1, -1)))


def _padded_source(f: int, i: int, j: int, s: int) -> tuple[int, int, int]:
    """The texel ``(face, row, column)`` a padded texel ``(f, i, j)`` takes, in exact rational arithmetic.

    The direction through its centre on face ``f``'s extended plane, times ``S`` (integer components):
    ``S ma + (2j + 1 - S) sc + (2i + 1 - S) tc``; then the face of the largest component (ties to x, then y), and
    ``floor(st S)`` with ``s = 1`` clamped to the last texel.
    """
    ax, sign, (sa, ss), (ta, ts) = _GL[f]
    d = [0, 0, 0]
    d[ax] += sign * s
    d[sa] += ss * (2 * j + 1 - s)
    d[ta] += ts * (2 * i + 1 - s)
    a = [abs(c) for c in d]
    major = 0 if a[0] >= a[1] and a[0] >= a[2] else (1 if a[1] >= a[2] else 2)
    g = 2 * major + (0 if d[major] > 0 else 1)
    _, _, (sa, ss), (ta, ts) = _GL[g]
    ma = Fraction(a[major])
    st_s = (ss * d[sa] / ma + 1) / 2
    st_t = (ts * d[ta] / ma + 1) / 2
    return g, min(math.floor(st_t * s), s - 1), min(math.floor(st_s * s), s - 1)


@given(cube=cube_maps(sizes=st.integers(1, 5)), data=st.data(), dtype=DTYPES)
def test_cube_pad_is_the_texel_hit_through_the_extended_plane(cube, data, dtype):
    """Every padded texel of face ``f`` is the texel the direction through its centre on ``f``'s extended plane
    hits (docs/conventions.md), computed here in exact rationals: edge strips, deeper rings and the corner blocks
    split along their diagonals by the tie rule. Exact (a copy); the first ring is the neighbours' edge texels;
    ``CubePad`` equals it."""
    cube = cube.to(dtype)
    s = cube.shape[-1]
    pad = tuple(data.draw(st.integers(0, s)) for _ in range(4))
    top, bottom, left, right = pad
    out = cube_pad(cube, pad)
    assert out.shape == (*cube.shape[:3], s + top + bottom, s + left + right)
    idx = [_padded_source(f, i, j, s) for f in range(6) for i in range(-top, s + bottom)
           for j in range(-left, s + right)]
    g, r, c = (torch.tensor(v).view(6, s + top + bottom, s + left + right) for v in zip(*idx, strict=True))
    want = cube.permute(1, 3, 4, 0, 2)[g, r, c].permute(3, 0, 4, 1, 2)  # (6, h', w', B, C) -> (B, 6, C, h', w')
    assert torch.equal(out, want)
    assert torch.equal(CubePad(pad)(cube), out)


# --------------------------------------------------------------------------------------------- convolution


@given(x=equirect_maps(dtype=F64, heights=st.sampled_from([2, 4, 6, 8])), k=st.integers(1, 4),
       stride=st.sampled_from([1, 2]), dilation=st.integers(1, 2), cout=st.integers(1, 3), seed=st.integers(0, 99),
       shift=st.integers(-8, 8), dtype=DTYPES)
def test_spherical_conv_commutes_with_column_rolls(x, k, stride, dilation, cout, seed, shift, dtype):
    """``conv(roll(x, s k)) == roll(conv(x), k)`` for stride ``s`` (turns about +Y; the half turn included),
    exactly (docs: the pad makes every window a window of the sphere); the output ``(ceil(H / s), ceil(2H / s))``,
    finite; ``SphericalConv2d`` with the same weights equals the function."""
    if dilation * (k - 1) > x.shape[-2]:
        return
    x = x.to(dtype)
    h, w = x.shape[-2:]
    conv = SphericalConv2d(x.shape[1], cout, k, stride=stride, dilation=dilation, dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        conv.weight.copy_(torch.randn(conv.weight.shape, generator=g, dtype=dtype))
        conv.bias.copy_(torch.randn(cout, generator=g, dtype=dtype))
        out = spherical_conv2d(x, conv.weight, conv.bias, stride, dilation)
        assert out.shape == (x.shape[0], cout, math.ceil(h / stride), math.ceil(w / stride))
        assert torch.isfinite(out).all()
        assert torch.equal(conv(x), out)
        turned = spherical_conv2d(x.roll(stride * shift, -1), conv.weight, conv.bias, stride, dilation)
    assert torch.equal(turned, out.roll(shift, -1))


# --------------------------------------------------------------------------------------------- perspective views


@given(equi=equirect_maps(heights=st.integers(1, 16)), angles=st.lists(ANGLES, min_size=1, max_size=2),
       fov=st.floats(1.0, 179.0), size=st.tuples(st.integers(1, 5), st.integers(1, 5)),
       mode=st.sampled_from(["antialiased", "bilinear", "nearest"]), dtype=DTYPES)
def test_perspective_views_preserve_range(equi, angles, fov, size, mode, dtype):
    """Every mode is a convex combination of the map's texels (antialiased: a trilinear lookup of the pole-aware
    pyramid, whose levels are themselves in range): each ``(b, c)`` within the map's range, finite.
    ``EquirectToPerspective`` equals the function."""
    equi = equi.to(dtype)
    rot = tuple(torch.tensor(a, dtype=dtype) for a in zip(*angles, strict=True))
    if equi.shape[0] != rot[0].shape[0] and 1 not in (equi.shape[0], rot[0].shape[0]):
        equi = equi[:1]
    out = equirect_to_perspective(equi, rot, fov, size, mode)
    assert out.shape == (max(equi.shape[0], len(angles)), equi.shape[1], *size) and out.dtype == dtype
    pyramid_slack = 8 * math.log2(2 * equi.shape[-1])  # the pyramid's FFT rounding (tests/core/test_properties.py)
    assert_in_range(out, equi, ulps=pyramid_slack if mode == "antialiased" else 8)
    assert torch.equal(EquirectToPerspective(size, fov, mode)(equi, rot), out)


@given(equi=equirect_maps(dtype=F64), angles=ANGLES, fov=st.floats(1.0, 179.0),
       size=st.tuples(st.integers(1, 5), st.integers(1, 5)), dtype=DTYPES)
def test_bilinear_view_is_the_lookup_along_the_documented_rays(equi, angles, fov, size, dtype):
    """``mode="bilinear"``: pixel ``(x, y)`` is the bilinear lookup along ``R_wc^T K^-1 (x, y, 1)`` with the
    cameras of ``perspective_cameras`` (``f = (w / 2) / tan(fov / 2)``, centre ``((w - 1) / 2, (h - 1) / 2)``).
    The rays are rebuilt here in float64 from the documented formulas; bound: ``dtype``'s rounding of the
    ray, ~``W eps`` texels of position."""
    equi = equi.to(dtype)
    rot = tuple(torch.tensor([a], dtype=F64) for a in angles)
    out = equirect_to_perspective(equi, tuple(r.to(dtype) for r in rot), fov, size, "bilinear")
    K, R_wc = perspective_cameras(rot, fov, size)
    h, w = size
    f = (w / 2) / math.tan(math.radians(fov) / 2)
    assert torch.allclose(K[0], torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=F64))
    ys, xs = torch.meshgrid(torch.arange(h, dtype=F64), torch.arange(w, dtype=F64), indexing="ij")
    cam = torch.stack([(xs - (w - 1) / 2) / f, (ys - (h - 1) / 2) / f, torch.ones_like(xs)], -1)
    rays = cam @ R_wc[0]  # R_wc^T c for row vectors c
    want = radial_sample(equi.double(), rays.unsqueeze(0).expand(equi.shape[0], -1, -1, -1))
    fi = torch.finfo(dtype)  # and for denormal content, the spacing of each rounded tap and sum
    tol = 64 * equi.shape[-1] * fi.eps * float(equi.abs().max()) + 8 * fi.smallest_normal * fi.eps
    assert (out.double() - want).abs().max().item() <= tol


# --------------------------------------------------------------------------------------------- stitching


@given(views=st.integers(1, 4), height=st.integers(1, 12), size=st.tuples(st.integers(1, 6), st.integers(1, 6)),
       fov=st.floats(20.0, 170.0), seed=st.integers(0, 2**16), masked=st.booleans(), dtype=DTYPES,
       contiguous=st.booleans(), scale=st.sampled_from([1.0, 1e-30, 1e30]))
def test_stitching_preserves_range(views, height, size, fov, seed, masked, dtype, contiguous, scale):
    """``equi = sum w_n v_n / sum w_n``: each ``(b, c)`` within the views' range where ``weight > 0``, 0 where it is
    0, ``weight >= 0`` finite. ``PerspectiveToEquirect`` equals the function."""
    g = torch.Generator().manual_seed(seed)
    angles = (torch.rand(views, 3, generator=g, dtype=F64) * torch.tensor([720.0, 180.0, 360.0])
              - torch.tensor([360.0, 90.0, 180.0]))
    K, R_wc = perspective_cameras(tuple(angles.T), fov, size)
    v = (torch.rand(1, views, 2, *size, generator=g, dtype=F64) * scale).to(dtype)
    v = v if contiguous else strided(v)
    mask = (torch.rand(1, views, 1, *size, generator=g) > 0.7) if masked else None
    K, R_wc = K[None].to(dtype), R_wc[None].to(dtype)
    equi, weight = perspective_to_equirect(v, K, R_wc, height, mask)
    assert equi.shape == (1, 2, height, 2 * height) and weight.shape == (1, 1, height, 2 * height)
    assert torch.isfinite(weight).all() and (weight >= 0).all()
    seen = (weight > 0).expand_as(equi)
    assert (equi[~seen] == 0).all()
    flat = v.movedim(1, 2).reshape(1, 2, -1)
    if seen.any():
        assert_in_range(torch.where(seen, equi, flat.amin(-1)[..., None, None]), flat)
    e2, w2 = PerspectiveToEquirect(height)(v, K, R_wc, mask)
    assert torch.equal(e2, equi) and torch.equal(w2, weight)
