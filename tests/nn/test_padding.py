"""Sphere-aware padding (``torchenv.nn.padding``) against exact, independent references.

* ``spherical_pad``: a per-texel loop over the rule of docs/conventions.md (wrap in longitude, over a pole half
  a turn on), and a nearest lookup (``radial_sample``) at the padded texels' directions.
* ``cube_pad``: a per-texel computation in exact rational arithmetic (``fractions``) from the GL face table, and a
  nearest ``cube_sample`` lookup at the padded texels' directions wherever that is defined.
* The backward as the exact adjoint: ``<pad(x), y> = <x, pad^T(y)>`` with ``pad^T`` an explicit float64
  scatter-add loop over the reference's source texels.
* Kornia's battery: smoke and shapes (``B = 0`` included), errors, non-contiguous inputs, dtypes, module ==
  function, float64 ``gradcheck``, ``torch.compile``, ONNX parity (exact) and CUDA where there is one.
"""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import pytest
import torch
from torch import Tensor
from torch.export import Dim

from torchenv.core.geometry import uv_to_dir
from torchenv.core.sampling import cube_sample, radial_sample
from torchenv.nn import CubePad, SphericalPad, cube_pad, spherical_pad

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _map(b: int, c: int, h: int, seed: int = 0, dtype: torch.dtype = F64) -> Tensor:
    return torch.rand(b, c, h, 2 * h, generator=_gen(seed), dtype=F64).to(dtype)


def _cube(b: int, c: int, s: int, seed: int = 0, dtype: torch.dtype = F64) -> Tensor:
    return torch.rand(b, 6, c, s, s, generator=_gen(seed), dtype=F64).to(dtype)


def _ints(shape: tuple[int, ...], seed: int = 1) -> Tensor:
    """Small integer values in float64: sums of them are exact in any order."""
    return torch.randint(-8, 9, shape, generator=_gen(seed)).to(F64)


def _strided(x: Tensor) -> Tensor:
    """``x`` with the same values in a non-contiguous layout (every other element of a wider buffer)."""
    wide = x.new_zeros(*x.shape[:-1], 2 * x.shape[-1])
    wide[..., ::2] = x
    return wide[..., ::2]


# ------------------------------------------------------------------------------- spherical: references


def _spherical_source(i: int, j: int, h: int, w: int) -> tuple[int, int]:
    """Source texel of padded texel ``(i, j)`` (counted from the map's first texel): the rule, written out."""
    if i < 0:  # over the north pole: row -1 - i, half a turn on
        return -1 - i, (j + w // 2) % w
    if i >= h:  # over the south pole
        return 2 * h - 1 - i, (j + w // 2) % w
    return i, j % w


def _spherical_reference(x: Tensor, pads: tuple[int, int, int, int]) -> Tensor:
    top, bottom, left, right = pads
    h, w = x.shape[-2:]
    out = x.new_zeros(*x.shape[:2], h + top + bottom, w + left + right)
    for r in range(out.shape[2]):
        for c in range(out.shape[3]):
            si, sj = _spherical_source(r - top, c - left, h, w)
            out[:, :, r, c] = x[:, :, si, sj]
    return out


def _spherical_adjoint(y: Tensor, h: int, pads: tuple[int, int, int, int]) -> Tensor:
    """``pad^T(y)``: every padded texel's value added to its source texel (an explicit scatter-add loop)."""
    top, _, left, _ = pads
    y = y.to(F64)
    out = y.new_zeros(*y.shape[:2], h, 2 * h)
    for r in range(y.shape[2]):
        for c in range(y.shape[3]):
            si, sj = _spherical_source(r - top, c - left, h, 2 * h)
            out[:, :, si, sj] += y[:, :, r, c]
    return out


SPHERICAL_CASES = [  # (H, (top, bottom, left, right))
    (1, (1, 1, 1, 1)),
    (1, (1, 0, 2, 2)),
    (2, (1, 1, 1, 1)),
    (3, (2, 1, 0, 3)),
    (4, (4, 4, 8, 8)),  # the limits: a whole hemisphere of rows, a whole turn of columns
    (4, (0, 3, 5, 0)),
    (5, (0, 0, 0, 0)),
]


# ----------------------------------------------------------------------------- spherical: exact values


def test_spherical_hand_values_2x4() -> None:
    x = torch.tensor([[0.0, 1, 2, 3], [10, 11, 12, 13]]).view(1, 1, 2, 4)
    # row -1 = row 0 half a turn on; row 2 = row 1 half a turn on; columns wrap.
    want_1 = torch.tensor(
        [
            [1.0, 2, 3, 0, 1, 2],
            [3.0, 0, 1, 2, 3, 0],
            [13.0, 10, 11, 12, 13, 10],
            [11.0, 12, 13, 10, 11, 12],
        ]
    )
    assert torch.equal(spherical_pad(x, 1)[0, 0], want_1)
    # (top, bottom, left, right) = (2, 1, 0, 2): rows -2, -1 are rows 1, 0 turned; no left columns.
    want_2 = torch.tensor(
        [
            [12.0, 13, 10, 11, 12, 13],
            [2.0, 3, 0, 1, 2, 3],
            [0.0, 1, 2, 3, 0, 1],
            [10.0, 11, 12, 13, 10, 11],
            [12.0, 13, 10, 11, 12, 13],
        ]
    )
    assert torch.equal(spherical_pad(x, (2, 1, 0, 2))[0, 0], want_2)


@pytest.mark.parametrize(("h", "pads"), SPHERICAL_CASES)
def test_spherical_matches_rule_reference(h: int, pads: tuple[int, int, int, int]) -> None:
    x = _map(2, 3, h)
    got = spherical_pad(x, pads)
    assert got.shape == (2, 3, h + pads[0] + pads[1], 2 * h + pads[2] + pads[3])
    assert torch.equal(got, _spherical_reference(x, pads))
    assert torch.equal(got[:, :, pads[0]:pads[0] + h, pads[2]:pads[2] + 2 * h], x)  # the map itself, untouched


@pytest.mark.parametrize(("h", "pads"), SPHERICAL_CASES)
def test_spherical_equals_nearest_lookup_at_padded_directions(h: int, pads: tuple[int, int, int, int]) -> None:
    """Each padded texel is the map's texel at its direction: texel centres with v outside [0, 1] (over a pole)
    and u outside [0, 1) (over the seam) through ``uv_to_dir``, looked up with ``radial_sample("nearest")``."""
    top, bottom, left, right = pads
    w = 2 * h
    x = _map(2, 3, h)
    u = (torch.arange(-left, w + right, dtype=F64) + 0.5) / w
    v = (torch.arange(-top, h + bottom, dtype=F64) + 0.5) / h
    uv = torch.stack(torch.meshgrid(u, v, indexing="xy"), -1)  # (rows, cols, 2)
    dirs = uv_to_dir(uv).expand(2, -1, -1, -1)
    assert torch.equal(spherical_pad(x, pads), radial_sample(x, dirs, mode="nearest"))


@pytest.mark.parametrize(("h", "pads"), SPHERICAL_CASES)
def test_spherical_backward_is_the_exact_adjoint(h: int, pads: tuple[int, int, int, int]) -> None:
    x = _map(2, 2, h, seed=3).requires_grad_()
    y = torch.rand(2, 2, h + pads[0] + pads[1], 2 * h + pads[2] + pads[3], generator=_gen(4), dtype=F64)
    pad_t = _spherical_adjoint(y, h, pads)
    lhs = (spherical_pad(x, pads) * y).sum()
    rhs = (x * pad_t).sum()
    assert abs(lhs.item() - rhs.item()) <= 1e-6
    # The gradient itself is pad^T (integer-valued cotangents: the scatter sums are exact in any order).
    y_int = _ints(tuple(y.shape))
    (grad,) = torch.autograd.grad(spherical_pad(x, pads), x, y_int)
    assert torch.equal(grad, _spherical_adjoint(y_int, h, pads))


def test_spherical_gradcheck() -> None:
    x = _map(2, 2, 3, seed=5).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: spherical_pad(t, (2, 3, 1, 6)), (x,))
    assert torch.autograd.gradgradcheck(lambda t: spherical_pad(t, 1), (x,))


# -------------------------------------------------------------------------------- spherical: battery


@pytest.mark.parametrize(("b", "c", "h", "pad"), [(1, 1, 1, 1), (3, 2, 4, (1, 2, 3, 4)), (2, 5, 8, 0), (1, 3, 6, 6)])
def test_spherical_smoke_shapes(b: int, c: int, h: int, pad) -> None:
    t, bo, le, r = (pad,) * 4 if isinstance(pad, int) else pad
    out = spherical_pad(torch.rand(b, c, h, 2 * h), pad)
    assert out.shape == (b, c, h + t + bo, 2 * h + le + r)
    assert out.is_contiguous()


def test_spherical_batch_and_empty_batch() -> None:
    x = _map(3, 2, 4)
    out = spherical_pad(x, (1, 2, 3, 1))
    for k in range(3):  # batch items are padded independently
        assert torch.equal(out[k:k + 1], spherical_pad(x[k:k + 1], (1, 2, 3, 1)))
    empty = spherical_pad(torch.rand(0, 2, 4, 8), 2)
    assert empty.shape == (0, 2, 8, 12)
    empty_grad = torch.rand(0, 2, 4, 8, dtype=F64, requires_grad=True)
    spherical_pad(empty_grad, 1).sum().backward()
    assert empty_grad.grad.shape == (0, 2, 4, 8)


def test_spherical_non_contiguous_inputs() -> None:
    x = _map(2, 3, 4)
    want = spherical_pad(x, (2, 1, 3, 2))
    views = (_strided(x), x.contiguous(memory_format=torch.channels_last),
             x.transpose(0, 1).contiguous().transpose(0, 1), x[:, :1].expand(-1, 3, -1, -1))
    for k, view in enumerate(views):
        assert not view.is_contiguous()
        want_k = want if k < 3 else spherical_pad(view.contiguous(), (2, 1, 3, 2))
        assert torch.equal(spherical_pad(view, (2, 1, 3, 2)), want_k)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, F64])
def test_spherical_dtypes_are_kept_and_exact(dtype: torch.dtype) -> None:
    x = _map(2, 2, 3, dtype=dtype)
    out = spherical_pad(x, (1, 2, 2, 1))
    assert out.dtype == dtype
    assert torch.equal(out.to(F64), _spherical_reference(x.to(F64), (1, 2, 2, 1)))


def test_spherical_module_equals_function() -> None:
    x = _map(2, 3, 4)
    for pad in (1, (0, 2, 1, 3), [2, 2, 0, 0]):
        module = SphericalPad(pad)
        assert torch.equal(module(x), spherical_pad(x, pad))
    assert "pad=(0, 2, 1, 3)" in repr(SphericalPad((0, 2, 1, 3)))


def test_spherical_compiled_graph_matches_eager() -> None:
    """Graph captures take the slice-and-concatenate path: the same values, the same gradient."""
    x = _map(2, 2, 4).requires_grad_()
    y = _ints((2, 2, 7, 13))
    compiled = torch.compile(lambda t: spherical_pad(t, (1, 2, 3, 2)), backend="eager", fullgraph=True)
    got = compiled(x)
    assert torch.equal(got, spherical_pad(x, (1, 2, 3, 2)))
    (grad,) = torch.autograd.grad(got, x, y)
    assert torch.equal(grad, _spherical_adjoint(y, 4, (1, 2, 3, 2)))


@pytest.mark.parametrize(
    ("x", "pad", "error", "match"),
    [
        (torch.rand(1, 1, 4, 8), 5, ValueError, r"top and bottom must be in \[0, H\] = \[0, 4\]"),
        (torch.rand(1, 1, 4, 8), (0, 5, 0, 0), ValueError, r"bottom=5"),
        (torch.rand(1, 1, 4, 8), (0, 0, 9, 0), ValueError, r"left and right must be in \[0, W\] = \[0, 8\]"),
        (torch.rand(1, 1, 4, 8), -1, ValueError, r"int >= 0"),
        (torch.rand(1, 1, 4, 8), (1, 1, -2, 1), ValueError, r"int >= 0"),
        (torch.rand(1, 1, 4, 8), (1, 1, 1), ValueError, r"\(top, bottom, left, right\).*3 values"),
        (torch.rand(1, 1, 4, 8), 1.0, TypeError, r"int >= 0"),
        (torch.rand(1, 1, 4, 8), True, TypeError, r"int >= 0"),
        (torch.rand(1, 1, 4, 8), "1", TypeError, r"int >= 0"),
        (torch.rand(1, 1, 4, 7), 1, ValueError, r"\(B, C, H, 2H\)"),
        (torch.rand(1, 4, 8), 1, ValueError, r"\(B, C, H, 2H\)"),
        (torch.zeros(1, 1, 4, 8, dtype=torch.int64), 1, TypeError, r"floating tensor"),
        ([[0.0]], 1, TypeError, r"torch.Tensor"),
    ],
)
def test_spherical_errors(x, pad, error, match: str) -> None:
    with pytest.raises(error, match=match):
        spherical_pad(x, pad)


def test_spherical_module_checks_pad_at_construction() -> None:
    with pytest.raises(ValueError, match="int >= 0"):
        SphericalPad(-1)
    with pytest.raises(ValueError, match=r"\[0, H\] = \[0, 2\]"):
        SphericalPad(3)(torch.rand(1, 1, 2, 4))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_spherical_cuda_matches_cpu() -> None:
    x = _map(2, 3, 8, dtype=torch.float32)
    assert torch.equal(spherical_pad(x.cuda(), (2, 3, 4, 5)).cpu(), spherical_pad(x, (2, 3, 4, 5)))


# ----------------------------------------------------------------------------------- cube: references

# GL table (docs/conventions.md), written out independently of torchenv.core.geometry:
# face -> ((major axis, sign), (axis, sign) of sc, (axis, sign) of tc); sc = sign * d[axis] / |d[ma]|.
GL = {
    0: ((0, 1), (2, -1), (1, -1)),
    1: ((0, -1), (2, 1), (1, -1)),
    2: ((1, 1), (0, 1), (2, 1)),
    3: ((1, -1), (0, 1), (2, -1)),
    4: ((2, 1), (0, 1), (1, -1)),
    5: ((2, -1), (0, -1), (1, -1)),
}


def _cube_source(f: int, i: int, j: int, s: int) -> tuple[int, int, int, bool]:
    """Source ``(face, row, column)`` of padded texel ``(f, i, j)``, in exact arithmetic, and whether the
    direction is unambiguous (one major axis, not on a line between texels): there any nearest lookup agrees."""
    (ma, ma_sign), (sa, s_sign), (ta, t_sign) = GL[f]
    d = [Fraction(0)] * 3
    d[ma] = Fraction(ma_sign)
    d[sa] = s_sign * (Fraction(2 * j + 1, s) - 1)
    d[ta] = t_sign * (Fraction(2 * i + 1, s) - 1)
    a = [abs(v) for v in d]
    axis = 0 if a[0] >= a[1] and a[0] >= a[2] else (1 if a[1] >= a[2] else 2)  # ties: x, then y
    g = 2 * axis + (0 if d[axis] > 0 else 1)
    (_, _), (sa, s_sign), (ta, t_sign) = GL[g]
    fs = (s_sign * d[sa] / a[axis] + 1) / 2 * s
    ft = (t_sign * d[ta] / a[axis] + 1) / 2 * s
    row, col = min(math.floor(ft), s - 1), min(math.floor(fs), s - 1)
    defined = sorted(a)[1] < a[axis] and fs.denominator != 1 and ft.denominator != 1
    return g, row, col, defined


def _cube_sources(s: int, pads: tuple[int, int, int, int]):
    top, bottom, left, right = pads
    for f, r, c in itertools.product(range(6), range(s + top + bottom), range(s + left + right)):
        yield (f, r, c), _cube_source(f, r - top, c - left, s)


def _cube_reference(cube: Tensor, pads: tuple[int, int, int, int]) -> Tensor:
    s = cube.shape[-1]
    out = cube.new_zeros(*cube.shape[:3], s + pads[0] + pads[1], s + pads[2] + pads[3])
    for (f, r, c), (g, i, j, _) in _cube_sources(s, pads):
        out[:, f, :, r, c] = cube[:, g, :, i, j]
    return out


def _cube_adjoint(y: Tensor, s: int, pads: tuple[int, int, int, int]) -> Tensor:
    y = y.to(F64)
    out = y.new_zeros(*y.shape[:3], s, s)
    for (f, r, c), (g, i, j, _) in _cube_sources(s, pads):
        out[:, g, :, i, j] += y[:, f, :, r, c]
    return out


CUBE_CASES = [  # (S, (top, bottom, left, right))
    (1, (1, 1, 1, 1)),
    (2, (1, 1, 1, 1)),
    (3, (2, 0, 1, 3)),
    (4, (4, 4, 4, 4)),  # the limit p = S
    (5, (2, 2, 2, 2)),
    (6, (3, 1, 0, 2)),  # S = 6, p >= 2: some directions fall on lines between texels
]


# ------------------------------------------------------------------------------------- cube: exact values


def test_cube_hand_values_face_px() -> None:
    """S = 2, pad 1, texel (f, i, j) holding 100 f + 10 i + j. Worked out from the GL table for +X:
    row -1 looks at +Y's last column (x = +1), reversed; row 2 at -Y's last column; column -1 at +Z's last
    column; column 2 at -Z's first. Corners look along a cube edge (a tie of y with z): y wins, the edge texel
    of +Y (top) or -Y (bottom)."""
    f, i, j = torch.meshgrid(torch.arange(6), torch.arange(2), torch.arange(2), indexing="ij")
    cube = (100 * f + 10 * i + j).to(F64).view(1, 6, 1, 2, 2)
    want = torch.tensor(
        [
            [211.0, 211, 201, 201],
            [401.0, 0, 1, 500],
            [411.0, 10, 11, 510],
            [301.0, 301, 311, 311],
        ]
    )
    out = cube_pad(cube, 1)
    assert torch.equal(out[0, 0, 0], want)
    # +Y: its top edge (z = -1) meets -Z's top row, its right edge (x = +1) meets +X's top row.
    assert torch.equal(out[0, 2, 0, 0, 1:3], torch.tensor([501.0, 500]))
    assert torch.equal(out[0, 2, 0, 1:3, 3], torch.tensor([1.0, 0]))


@pytest.mark.parametrize(("s", "pads"), CUBE_CASES)
def test_cube_matches_exact_reference(s: int, pads: tuple[int, int, int, int]) -> None:
    cube = _cube(2, 3, s)
    got = cube_pad(cube, pads)
    assert got.shape == (2, 6, 3, s + pads[0] + pads[1], s + pads[2] + pads[3])
    assert torch.equal(got, _cube_reference(cube, pads))
    assert torch.equal(got[..., pads[0]:pads[0] + s, pads[2]:pads[2] + s], cube)


@pytest.mark.parametrize(("s", "pads"), CUBE_CASES)
def test_cube_equals_nearest_cube_sample_where_defined(s: int, pads: tuple[int, int, int, int]) -> None:
    """The padded texel is ``cube_sample(..., "nearest")`` at its direction (through its centre on the extended
    face plane), wherever that lookup is defined (one major axis, not on a line between two texels)."""
    top, bottom, left, right = pads
    cube = _cube(2, 3, s)
    hp, wp = s + top + bottom, s + left + right
    dirs = torch.zeros(6, hp, wp, 3, dtype=F64)
    defined = torch.zeros(6, hp, wp, dtype=torch.bool)
    for f, r, c in itertools.product(range(6), range(hp), range(wp)):
        (ma, ma_sign), (sa, s_sign), (ta, t_sign) = GL[f]
        dirs[f, r, c, ma] = ma_sign
        dirs[f, r, c, sa] = s_sign * ((2 * (c - left) + 1) / s - 1)
        dirs[f, r, c, ta] = t_sign * ((2 * (r - top) + 1) / s - 1)
        defined[f, r, c] = _cube_source(f, r - top, c - left, s)[3]
    looked_up = cube_sample(cube, dirs.view(1, 6 * hp, wp, 3).expand(2, -1, -1, -1), mode="nearest")
    looked_up = looked_up.view(2, 3, 6, hp, wp).transpose(1, 2)
    got = cube_pad(cube, pads)
    # The check covers most texels, and all of the first ring outside the corners (the neighbours' edge texels).
    assert defined.float().mean() > 0.5
    if top and bottom and left and right:
        ring = torch.cat([defined[:, top - 1, left:left + s], defined[:, top + s, left:left + s],
                          defined[:, top:top + s, left - 1], defined[:, top:top + s, left + s]], 1)
        assert ring.all()
    mask = defined.view(1, 6, 1, hp, wp).expand_as(got)
    assert torch.equal(got[mask], looked_up[mask])


@pytest.mark.parametrize(("s", "pads"), CUBE_CASES[:4])
def test_cube_backward_is_the_exact_adjoint(s: int, pads: tuple[int, int, int, int]) -> None:
    cube = _cube(2, 2, s, seed=3).requires_grad_()
    shape = (2, 6, 2, s + pads[0] + pads[1], s + pads[2] + pads[3])
    y = torch.rand(shape, generator=_gen(4), dtype=F64)
    lhs = (cube_pad(cube, pads) * y).sum()
    rhs = (cube * _cube_adjoint(y, s, pads)).sum()
    assert abs(lhs.item() - rhs.item()) <= 1e-6
    y_int = _ints(shape)
    (grad,) = torch.autograd.grad(cube_pad(cube, pads), cube, y_int)
    assert torch.equal(grad, _cube_adjoint(y_int, s, pads))


def test_cube_gradcheck() -> None:
    cube = _cube(2, 2, 3, seed=5).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: cube_pad(t, (2, 1, 3, 0)), (cube,))
    assert torch.autograd.gradgradcheck(lambda t: cube_pad(t, 1), (cube,))


# ------------------------------------------------------------------------------------- cube: battery


@pytest.mark.parametrize(("b", "c", "s", "pad"), [(1, 1, 1, 1), (3, 2, 4, (1, 2, 3, 4)), (2, 5, 8, 0), (1, 3, 6, 6)])
def test_cube_smoke_shapes(b: int, c: int, s: int, pad) -> None:
    t, bo, le, r = (pad,) * 4 if isinstance(pad, int) else pad
    out = cube_pad(torch.rand(b, 6, c, s, s), pad)
    assert out.shape == (b, 6, c, s + t + bo, s + le + r)
    assert out.is_contiguous()


def test_cube_batch_and_empty_batch() -> None:
    cube = _cube(3, 2, 4)
    out = cube_pad(cube, 2)
    for k in range(3):
        assert torch.equal(out[k:k + 1], cube_pad(cube[k:k + 1], 2))
    assert cube_pad(torch.rand(0, 6, 2, 4, 4), 1).shape == (0, 6, 2, 6, 6)
    empty = torch.rand(0, 6, 2, 4, 4, dtype=F64, requires_grad=True)
    cube_pad(empty, 1).sum().backward()
    assert empty.grad.shape == (0, 6, 2, 4, 4)


def test_cube_non_contiguous_inputs() -> None:
    cube = _cube(2, 3, 4)
    want = cube_pad(cube, (1, 2, 2, 1))
    views = (_strided(cube), cube.transpose(1, 2).contiguous().transpose(1, 2),
             cube[:, :, :1].expand(-1, -1, 3, -1, -1))
    for k, view in enumerate(views):
        assert not view.is_contiguous()
        want_k = want if k < 2 else cube_pad(view.contiguous(), (1, 2, 2, 1))
        assert torch.equal(cube_pad(view, (1, 2, 2, 1)), want_k)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, F64])
def test_cube_dtypes_are_kept_and_exact(dtype: torch.dtype) -> None:
    cube = _cube(1, 2, 3, dtype=dtype)
    out = cube_pad(cube, 2)
    assert out.dtype == dtype
    assert torch.equal(out.to(F64), _cube_reference(cube.to(F64), (2, 2, 2, 2)))


def test_cube_module_equals_function() -> None:
    cube = _cube(2, 3, 4)
    for pad in (1, (0, 2, 1, 3)):
        assert torch.equal(CubePad(pad)(cube), cube_pad(cube, pad))
    assert "pad=(1, 1, 1, 1)" in repr(CubePad(1))


def test_cube_compiled_graph_matches_eager() -> None:
    cube = _cube(2, 2, 3)
    compiled = torch.compile(lambda t: cube_pad(t, (1, 2, 0, 3)), backend="eager", fullgraph=True)
    assert torch.equal(compiled(cube), cube_pad(cube, (1, 2, 0, 3)))


@pytest.mark.parametrize(
    ("x", "pad", "error", "match"),
    [
        (torch.rand(1, 6, 1, 4, 4), 5, ValueError, r"each pad must be in \[0, S\] = \[0, 4\]"),
        (torch.rand(1, 6, 1, 4, 4), (0, 0, 0, 5), ValueError, r"\[0, S\] = \[0, 4\]"),
        (torch.rand(1, 6, 1, 4, 4), -2, ValueError, r"int >= 0"),
        (torch.rand(1, 6, 1, 4, 4), (1, 2), ValueError, r"2 values"),
        (torch.rand(1, 6, 1, 4, 4), 0.5, TypeError, r"int >= 0"),
        (torch.rand(1, 5, 1, 4, 4), 1, ValueError, r"\(B, 6, C, S, S\)"),
        (torch.rand(1, 6, 1, 4, 3), 1, ValueError, r"square \(B, 6, C, S, S\)"),
        (torch.rand(6, 1, 4, 4), 1, ValueError, r"\(B, 6, C, S, S\)"),
        (torch.zeros(1, 6, 1, 4, 4, dtype=torch.int32), 1, TypeError, r"floating tensor"),
    ],
)
def test_cube_errors(x, pad, error, match: str) -> None:
    with pytest.raises(error, match=match):
        cube_pad(x, pad)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cube_cuda_matches_cpu() -> None:
    cube = _cube(2, 3, 8, dtype=torch.float32)
    assert torch.equal(cube_pad(cube.cuda(), (2, 3, 4, 5)).cpu(), cube_pad(cube, (2, 3, 4, 5)))


# ------------------------------------------------------------------------------------------------ ONNX


@pytest.mark.parametrize(
    ("module", "example", "other"),
    [
        (SphericalPad((1, 2, 3, 4)), torch.rand(2, 3, 4, 8), torch.rand(5, 3, 4, 8)),
        (SphericalPad(4), torch.rand(1, 2, 4, 8), torch.rand(3, 2, 4, 8)),
        (CubePad((1, 2, 3, 0)), torch.rand(2, 6, 3, 4, 4), torch.rand(5, 6, 3, 4, 4)),
        (CubePad(3), torch.rand(1, 6, 2, 3, 3), torch.rand(4, 6, 2, 3, 3)),
    ],
)
def test_onnx_parity_is_exact(tmp_path, module, example: Tensor, other: Tensor) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    path = export_onnx(module, (example,), tmp_path / "pad.onnx", dynamic_shapes=({0: Dim("B")},))
    got = torch.from_numpy(run_onnx(path, other)[0])
    assert torch.equal(got, module(other))
