r"""Sphere-aware padding: equirect maps padded over the seam and the poles, cube faces with their neighbours.

A zero- or replicate-padded convolution over a panorama sees a seam at the longitude wrap and a tear at each
pole. Here every padded texel holds the texel of the map *at the same direction* (see ``docs/conventions.md``):

* :func:`spherical_pad` (equirect ``(B, C, H, W = 2H)``): with padded row ``i`` and column ``j`` counted from the
  map's first texel (negative above and left of it),

  .. math::

      \text{out}(i, j) = \begin{cases}
          x(i,\ j \bmod W) & 0 \le i < H \\
          x(-1 - i,\ (j + W/2) \bmod W) & i < 0 \quad\text{(over the north pole)} \\
          x(2H - 1 - i,\ (j + W/2) \bmod W) & i \ge H \quad\text{(over the south pole)}
      \end{cases}

  The texel centre ``((j + 0.5) / W, (i + 0.5) / H)`` of a padded texel, taken as the direction
  ``(sin(pi v) cos(2pi u), cos(pi v), sin(pi v) sin(2pi u))`` of :func:`torchenv.core.geometry.uv_to_dir` with
  ``v`` outside ``[0, 1]``, is exactly the centre of that source texel.
* :func:`cube_pad` (cube ``(B, 6, C, S, S)``): the texel that the direction through the padded texel's centre on
  the face's extended plane hits (GL face table, :func:`torchenv.core.geometry.cube_to_dir` and
  :func:`~torchenv.core.geometry.dir_to_cube`); rules for corners and ties in its docstring.

Both are copies of texels (no interpolation): exact for every dtype, with the exact adjoint as backward (the
gradient of a padded texel is added to its source texel), ONNX-exportable (slices and concatenations for the
equirect pad, one ``Gather`` with a constant index map for the cube pad), device-agnostic.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_cube, check_equirect, check_memory
from torchenv.core.geometry import cube_to_dir, dir_to_cube

__all__ = ["spherical_pad", "SphericalPad", "cube_pad", "CubePad"]

Pad = int | Sequence[int]


def _pads(pad: object, name: str = "pad") -> tuple[int, int, int, int]:
    """``pad`` as ``(top, bottom, left, right)`` ints >= 0; an int pads all four sides."""
    what = f"{name} must be an int >= 0 or a sequence (top, bottom, left, right) of 4 ints >= 0"
    if isinstance(pad, Sequence) and not isinstance(pad, str):
        if len(pad) != 4:
            raise ValueError(f"{what}, got {len(pad)} values: {pad!r}")
        values = tuple(pad)
    else:
        values = (pad,) * 4
    out = []
    for v in values:
        if isinstance(v, bool):
            raise TypeError(f"{what}, got {pad!r}")
        try:
            v = operator.index(v)
        except TypeError:
            raise TypeError(f"{what}, got {pad!r}") from None
        if v < 0:
            raise ValueError(f"{what}, got {pad!r}")
        out.append(v)
    return out[0], out[1], out[2], out[3]


# ------------------------------------------------------------------------------------------ spherical_pad


def spherical_pad(x: Tensor, pad: Pad) -> Tensor:
    r"""Pad equirect maps with the texels beyond their border on the sphere: over the seam and the poles.

    Columns wrap (``j mod W``); rows beyond a pole continue over it half a turn on: row ``-1 - i`` (above the
    north pole) is row ``i`` shifted by ``W / 2`` columns, and row ``H + i`` (below the south pole) is row
    ``H - 1 - i`` shifted likewise (the formula is in the module docstring). Every padded texel is thus the
    map's texel at the padded texel's direction, and a convolution over the padded map sees no seam and no
    tear at the poles.

    Limits: ``top, bottom <= H`` (a pole strip reaches at most to the other pole) and ``left, right <= W``
    (one turn). A pure copy: exact for every dtype; the backward adds each padded texel's gradient to its
    source texel (the exact adjoint). Eager calls fill one preallocated output with slice copies (about the
    cost of ``F.pad(..., mode="circular")``); graph captures (``torch.compile``, ``torch.export``, ONNX) use
    slices and concatenations, with the same values.

    Args:
        x: ``(B, C, H, 2H)`` maps, any floating dtype, any batch (``B = 0`` too), any layout.
        pad: an int (all four sides) or ``(top, bottom, left, right)`` -- note the order: rows first, unlike
            ``F.pad``'s ``(left, right, top, bottom)``.

    Returns:
        ``(B, C, H + top + bottom, 2H + left + right)``, contiguous, in the dtype of ``x``.

    Raises:
        TypeError: ``x`` is not a floating tensor, or ``pad`` is not an int or a sequence of 4 ints.
        ValueError: ``x`` is not ``(B, C, H, 2H)``, a pad is negative, or beyond the limits above.

    Example:
        >>> x = torch.tensor([[0.0, 1, 2, 3], [10, 11, 12, 13]]).view(1, 1, 2, 4)
        >>> spherical_pad(x, 1)[0, 0]
        tensor([[ 1.,  2.,  3.,  0.,  1.,  2.],
                [ 3.,  0.,  1.,  2.,  3.,  0.],
                [13., 10., 11., 12., 13., 10.],
                [11., 12., 13., 10., 11., 12.]])
    """
    x = check_equirect(x, "x")
    top, bottom, left, right = _pads(pad)
    _check_spherical_limits(x, top, bottom, left, right)
    if capturing_graph():
        return _spherical_pad_cat(x, top, bottom, left, right)
    return _spherical_pad_copy(x, top, bottom, left, right)


def _check_spherical_limits(x: Tensor, top: int, bottom: int, left: int, right: int) -> None:
    h, w = x.shape[-2:]
    if top > h or bottom > h:
        raise ValueError(f"spherical_pad: top and bottom must be in [0, H] = [0, {h}] (rows continue over a pole "
                         f"to the other one at most), got top={top}, bottom={bottom} for x of shape {tuple(x.shape)}")
    if left > w or right > w:
        raise ValueError(f"spherical_pad: left and right must be in [0, W] = [0, {w}] (one turn at most), got "
                         f"left={left}, right={right} for x of shape {tuple(x.shape)}")


def _spherical_pad_copy(x: Tensor, top: int, bottom: int, left: int, right: int) -> Tensor:
    """Eager path: one output, each texel written once (the pole strips and the wrapped columns copied in)."""
    b, c, h, w = x.shape
    half = w // 2
    out = x.new_empty(b, c, h + top + bottom, w + left + right)
    band = out[..., left:left + w]  # the map's own columns, all rows
    band[:, :, top:top + h] = x
    if top:
        _half_turn_into(band[:, :, :top], x[:, :, :top].flip(2), half)
    if bottom:
        _half_turn_into(band[:, :, top + h:], x[:, :, h - bottom:].flip(2), half)
    # Wrapped columns from the band just written (pole rows included); the two ranges never overlap (pad <= W).
    if left:
        out[..., :left] = out[..., w:w + left]
    if right:
        out[..., left + w:] = out[..., left:left + right]
    return out


def _half_turn_into(dst: Tensor, src: Tensor, half: int) -> None:
    """``dst[..., j] = src[..., (j + half) mod W]``: the strip beyond a pole lies half a turn round."""
    dst[..., :half] = src[..., half:]
    dst[..., half:] = src[..., :half]


def _half_turn(src: Tensor, half: int) -> Tensor:
    return torch.cat([src[..., half:], src[..., :half]], -1)


def _spherical_pad_cat(x: Tensor, top: int, bottom: int, left: int, right: int) -> Tensor:
    """Graph path (no in-place writes, which exporters turn into scatters): concatenations of slices."""
    h, w = x.shape[-2:]
    half = w // 2
    rows = [x]
    if top:
        rows.insert(0, _half_turn(x[:, :, :top].flip(2), half))
    if bottom:
        rows.append(_half_turn(x[:, :, h - bottom:].flip(2), half))
    y = torch.cat(rows, 2) if len(rows) > 1 else x
    cols = [y]
    if left:
        cols.insert(0, y[..., w - left:])
    if right:
        cols.append(y[..., :right])
    return torch.cat(cols, 3) if len(cols) > 1 else y.clone()  # a new tensor, as in eager mode


class SphericalPad(nn.Module):
    """Module form of :func:`spherical_pad`: ``(B, C, H, 2H) -> (B, C, H + top + bottom, 2H + left + right)``.

    Args:
        pad: an int or ``(top, bottom, left, right)``, checked here (ints >= 0) and against each map's size
            (``top, bottom <= H``, ``left, right <= W``) in ``forward``.

    Example:
        >>> SphericalPad((1, 1, 2, 2))(torch.rand(2, 3, 8, 16)).shape
        torch.Size([2, 3, 10, 20])
    """

    def __init__(self, pad: Pad) -> None:
        super().__init__()
        self.pad = _pads(pad)

    def forward(self, x: Tensor) -> Tensor:
        return spherical_pad(x, self.pad)

    def extra_repr(self) -> str:
        return f"pad={self.pad}"


# ------------------------------------------------------------------------------------------------ cube_pad


def cube_pad(cube: Tensor, pad: Pad) -> Tensor:
    r"""Pad each face of cube maps with the texels of its neighbours across the edges (GL orientation).

    The padded texel ``(f, i, j)`` (``i`` or ``j`` outside ``[0, S)``) has its centre at
    ``(s, t) = ((j + 0.5) / S, (i + 0.5) / S)`` on the *extended* plane of face ``f``; it takes the texel that the
    direction through that point hits (:func:`~torchenv.core.geometry.cube_to_dir`, then
    :func:`~torchenv.core.geometry.dir_to_cube` and ``floor(st * S)``):

    * Edge strips (one of ``i``, ``j`` outside): the neighbouring face across that edge, in its own
      orientation. The first padded row or column is exactly the neighbour's edge row or column, texel for
      texel. Deeper ones hold the neighbour's texels at the same directions, which lie closer together on the
      neighbour's plane than on ``f``'s extended one (and nearer its centre line): in a deep pad a neighbour
      texel may repeat, and the strip is not the neighbour's rows copied one to one.
    * Corner blocks (both outside): the same rule. Beyond a cube corner the extended plane is covered by the two
      other faces meeting at that corner, split along the block's diagonal; a texel on the diagonal looks
      exactly along the cube edge between them and takes the face of ``dir_to_cube``'s tie rule (x before y
      before z), at that face's edge texel. The corner block thus holds the two neighbour faces' texels near
      the corner, never a blend.
    * A direction exactly on the line between two texels of the face it hits (this happens for a few texels of
      deep pads) takes the texel of larger index (``floor``; ``s = 1`` clamps to the last texel).

    Computed exactly (the directions through texel centres, times ``S``, have integer components), once per
    size and pad (an index map cached per device), then one gather. ``pad <= S`` on each side.

    Args:
        cube: ``(B, 6, C, S, S)`` cube maps in GL face order (+X, -X, +Y, -Y, +Z, -Z), any floating dtype, any
            batch (``B = 0`` too), any layout.
        pad: an int (all four sides of every face) or ``(top, bottom, left, right)``: rows above ``t = 0``,
            below ``t = 1``, columns left of ``s = 0``, right of ``s = 1`` of each face.

    Returns:
        ``(B, 6, C, S + top + bottom, S + left + right)``, contiguous, in the dtype of ``cube``.

    Raises:
        TypeError: ``cube`` is not a floating tensor, or ``pad`` is not an int or a sequence of 4 ints.
        ValueError: ``cube`` is not ``(B, 6, C, S, S)``, a pad is negative or larger than ``S``.

    Example:
        >>> cube = torch.arange(6.0).view(1, 6, 1, 1, 1).expand(1, 6, 1, 2, 2)
        >>> cube_pad(cube, 1)[0, 0, 0]  # +X: +Y above, -Y below, +Z left, -Z right
        tensor([[2., 2., 2., 2.],
                [4., 0., 0., 5.],
                [4., 0., 0., 5.],
                [3., 3., 3., 3.]])
    """
    cube = check_cube(cube, "cube")
    top, bottom, left, right = _pads(pad)
    b, _, c, s, _ = cube.shape
    if max(top, bottom, left, right) > s:
        raise ValueError(f"cube_pad: each pad must be in [0, S] = [0, {s}], got (top, bottom, left, right) = "
                         f"{(top, bottom, left, right)} for cube of shape {tuple(cube.shape)}")
    hp, wp = s + top + bottom, s + left + right
    # The output, and the int64 index of one batch item's output built per call.
    check_memory(6 * c * hp * wp * (8 + b * cube.element_size()), f"cube_pad of shape {tuple(cube.shape)}",
                 cube.device)
    face, texel = _cube_sources(s, top, bottom, left, right, cube.device)
    # One gather over (face, channel, texel) of the flattened batch item. The channel offset is added per call
    # so that the cached maps stay (6, hp, wp) whatever the channel count.
    area = s * s
    channel = torch.arange(c, device=cube.device) * area
    index = (face * (c * area) + texel).view(6, 1, hp * wp) + channel.view(1, c, 1)
    return cube.reshape(b, 6 * c * area).index_select(1, index.view(-1)).view(b, 6, c, hp, wp)


@constant_cache(maxsize=32)
def _cube_sources(size: int, top: int, bottom: int, left: int, right: int,
                  device: torch.device) -> tuple[Tensor, Tensor]:
    """Source face ``(6, hp, wp)`` and texel ``i * S + j`` ``(6, hp, wp)`` of every texel of the padded faces."""
    s = size
    rows = (torch.arange(-top, s + bottom, dtype=torch.float64) + 0.5) / s
    cols = (torch.arange(-left, s + right, dtype=torch.float64) + 0.5) / s
    st = torch.stack(torch.meshgrid(cols, rows, indexing="xy"), -1)  # (hp, wp, (s, t))
    faces = torch.arange(6).view(6, 1, 1).expand(6, *st.shape[:2])
    # The point on the extended face plane, times S, has integer components (S and 2k + 1 - S): rounding removes
    # the float error, so ties between axes (the diagonals of corner blocks) are exact ties.
    d = torch.round(cube_to_dir(faces, st.expand(6, -1, -1, -1)) * s)
    hit, st_hit = dir_to_cube(d)
    # st * S is a fraction with denominator at most 2 |ma| <= 6 S: an integer, or at least 1 / (6 S) away from
    # one. The nudge makes floor exact on texel lines (float error is ~1e-15 S).
    ij = torch.floor(st_hit * s + 1e-9).clamp_(0, s - 1).to(torch.int64)
    texel = ij[..., 1] * s + ij[..., 0]
    return hit.to(device), texel.to(device)


class CubePad(nn.Module):
    """Module form of :func:`cube_pad`: ``(B, 6, C, S, S) -> (B, 6, C, S + top + bottom, S + left + right)``.

    Args:
        pad: an int or ``(top, bottom, left, right)``, checked here (ints >= 0) and against each cube's face
            size (``<= S``) in ``forward``.

    Example:
        >>> CubePad(2)(torch.rand(1, 6, 3, 8, 8)).shape
        torch.Size([1, 6, 3, 12, 12])
    """

    def __init__(self, pad: Pad) -> None:
        super().__init__()
        self.pad = _pads(pad)

    def forward(self, cube: Tensor) -> Tensor:
        return cube_pad(cube, self.pad)

    def extra_repr(self) -> str:
        return f"pad={self.pad}"
