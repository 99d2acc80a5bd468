"""Sampling: look up equirect and cube maps along directions, with an explicit level of detail.

Both samplers reduce to one ``F.grid_sample`` over a *padded* texture, so the kernel never sees a seam:

* an equirect level ``(H, W)`` gets one wrapped column on each side and, above row 0 and below row H-1, the same
  row shifted by W/2 (the texels on the far side of the pole). Bilinear filtering then wraps in longitude and
  crosses the poles continuously.
* a cube level ``(6, S, S)`` becomes a ``(6 (S+2), S+2)`` atlas: each face with a one-texel border copied from
  its neighbours (corner borders are the mean of the three texels meeting at the cube corner), the seamless
  cube filtering of GPUs.

A mip pyramid (a list of levels, finest first) is packed the same way into one atlas, so a per-pixel level of
detail costs two ``grid_sample`` calls whatever the number of levels.

That is the definition, and what runs for autograd, CUDA, float64 and ONNX export. On the CPU, float32 lookups
that need no gradient take the fused kernel of :mod:`torchenv._kernels.native` instead: the same lookup in one pass per
pixel (reading level 0 straight from the unpadded map, pyramids from the atlas), with equal results to float32
rounding.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv._kernels import native
from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import (
    check_choice,
    check_cube,
    check_dirs,
    check_equirect,
    check_float,
    check_number,
    compute_dtype,
)
from torchenv.core.geometry import TWO_PI, cube_coords, cube_to_dir, dir_to_lonlat, sanitize_dirs

__all__ = [
    "MODES",
    "radial_sample",
    "cube_sample",
    "RadialSample",
    "CubeSample",
    "pad_equirect",
    "cube_atlas",
]

MODES = ("nearest", "linear", "bilinear", "linear-mipmap-nearest", "linear-mipmap-linear")
_MIP_MODES = ("linear-mipmap-nearest", "linear-mipmap-linear")

Textures = Tensor | list[Tensor] | tuple[Tensor, ...]
Lod = float | Tensor | None




# --------------------------------------------------------------------------------------------- padding


def pad_equirect(tex: Tensor) -> Tensor:
    """Pad ``(B, C, H, W)`` to ``(B, C, H+2, W+2)``: wrapped columns, and pole rows from across the pole."""
    h, w = tex.shape[-2:]
    if capturing_graph():  # concatenations export cleanly
        top = torch.roll(tex[:, :, :1], w // 2, -1)
        bottom = torch.roll(tex[:, :, -1:], w // 2, -1)
        t = torch.cat([top, tex, bottom], -2)
        return torch.cat([t[..., -1:], t, t[..., :1]], -1)
    # Eager: one pass over the texture instead of two concatenations.
    out = tex.new_empty(*tex.shape[:-2], h + 2, w + 2)
    out[..., 1:-1, 1:-1] = tex
    half = w // 2
    for row, src in ((0, 0), (h + 1, h - 1)):  # pole rows: the edge row seen from across the pole
        out[..., row, 1 : 1 + w - half] = tex[..., src, half:]
        out[..., row, 1 + w - half : 1 + w] = tex[..., src, :half]
    out[..., 0] = out[..., w]  # wrapped columns (pole rows included)
    out[..., w + 1] = out[..., 1]
    return out


@constant_cache(maxsize=64)
def _cube_border_ids(size: int, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """What the border ring of each padded face ``(S+2, S+2)`` reads.

    Returns ``(border, ids, members)``: the ``(S+2, S+2)`` border mask, the texel ids ``(6, nb)`` of the border
    texels in the mask's row-major order, and the three texels ``(8, 3)`` of each cube corner. A texel id is
    ``f * S * S + i * S + j``; ids ``>= 6 S^2`` name cube corners (``6 S^2 + k``).
    """
    s = size
    border = torch.ones(s + 2, s + 2, dtype=torch.bool)
    border[1:-1, 1:-1] = False
    bi, bj = torch.nonzero(border).unbind(-1)  # the 4 (S + 1) border texels of a face, row-major
    face = torch.arange(6).view(6, 1).expand(6, bi.numel())
    st = torch.stack([(bj - 0.5) / s, (bi - 0.5) / s], -1).double().expand(6, -1, 2)
    # The extended texel centre of a border texel projects into the neighbour's edge texel (the projection
    # shrinks toward the face centre by S/(S+1) < half a texel, so rounding picks the right row).
    cd = cube_to_dir(face, st)
    f2, s2, t2 = cube_coords(cd)
    ids = f2 * s * s + (t2 * s).floor().clamp(0, s - 1).long() * s + (s2 * s).floor().clamp(0, s - 1).long()
    # Cube corners: id from the signs of the corner direction; members are the corner texels of the faces.
    key = (cd[..., 0] > 0).long() * 4 + (cd[..., 1] > 0).long() * 2 + (cd[..., 2] > 0).long()
    at_corner = ((bi == 0) | (bi == s + 1)) & ((bj == 0) | (bj == s + 1))
    ids = torch.where(at_corner, 6 * s * s + key, ids)
    members: list[list[int]] = [[] for _ in range(8)]
    for f in range(6):
        for n in torch.nonzero(at_corner).flatten().tolist():
            i, j = min(max(int(bi[n]) - 1, 0), s - 1), min(max(int(bj[n]) - 1, 0), s - 1)
            members[int(key[f, n])].append(f * s * s + i * s + j)
    members = torch.tensor(members, dtype=torch.long)  # (8, 3): every cube corner touches three faces
    return border.to(device), ids.to(device), members.to(device)


def cube_padded_ids(size: int) -> tuple[Tensor, Tensor]:
    """Texel ids ``(6, S+2, S+2)`` of the padded faces (the atlas as ids) and the cube corners ``(8, 3)``."""
    border, b_ids, members = _cube_border_ids(size, torch.device("cpu"))
    ids = torch.arange(6 * size * size).view(6, size, size)
    ids = torch.nn.functional.pad(ids, (1, 1, 1, 1))
    ids[:, border] = b_ids
    return ids, members


@constant_cache(maxsize=64)
def _cube_atlas_border(size: int, channels: int, device: torch.device) -> tuple[Tensor, ...]:
    """Where the border texels of the ``(C, 6, S+2, S+2)`` atlas go, and what they copy, as flat indices.

    Returns ``(edge_pos, edge_src, corner_pos, corner_src, members)``: edge borders copy an interior texel of
    the atlas itself; corner borders copy entry ``c * 8 + k`` of the ``(C, 8)`` cube-corner values, each the
    mean of the three interior texels ``members (C, 8, 3)``.
    """
    border, ids, members = _cube_border_ids(size, device)
    s2, c, p = size * size, channels, size + 2
    c_idx = torch.arange(c, device=device).view(c, 1, 1)

    def interior(texel_ids: Tensor) -> Tensor:  # texel id f S^2 + i S + j -> flat atlas index, per channel
        f, i, j = texel_ids // s2, (texel_ids % s2) // size, texel_ids % size
        return ((c_idx * 6 + f) * p + i + 1) * p + j + 1

    ids = ids.unsqueeze(0)  # (1, 6, nb): the border texels of each face
    flat_border = torch.nonzero(border.reshape(-1)).reshape(1, 1, -1)
    pos = ((c_idx * 6 + torch.arange(6, device=device).view(1, 6, 1)) * p * p + flat_border).expand(c, -1, -1)
    is_corner = (ids >= 6 * s2).expand(c, -1, -1)
    edge_src = interior(torch.where(ids >= 6 * s2, 0, ids))
    corner_src = (c_idx * 8 + (ids - 6 * s2)).expand(c, -1, -1)
    member_flat = interior(members.view(1, 8, 3))  # (C, 8, 3)
    return (pos[~is_corner], edge_src.expand(c, -1, -1)[~is_corner], pos[is_corner], corner_src[is_corner],
            member_flat.reshape(-1))


def cube_atlas(cube: Tensor) -> Tensor:
    """Padded cube atlas ``(B, C, 6 (S+2), S+2)`` of ``(B, 6, C, S, S)`` (see the module docstring)."""
    b, _, c, s, _ = cube.shape
    edge_pos, edge_src, corner_pos, corner_src, members = _cube_atlas_border(s, c, cube.device)
    # One strided copy for the interior; the (few) border texels are then copied from it in place, so no
    # other copy of the cube is made (huge conversions stay within their memory budget).
    atlas = F.pad(cube.transpose(1, 2), (1, 1, 1, 1)).reshape(b, -1)
    corners = atlas.index_select(1, members).view(b, c * 8, 3).mean(-1)
    atlas.index_copy_(1, edge_pos, atlas.index_select(1, edge_src))
    atlas.index_copy_(1, corner_pos, corners.index_select(1, corner_src))
    return atlas.view(b, c, 6 * (s + 2), s + 2)


# --------------------------------------------------------------------------------------------- atlases


@dataclass
class _Atlas:
    """Padded levels packed in one texture; ``table[l] = (x0, y0, w, h)`` in texels, padding excluded."""

    tex: Tensor
    table: Tensor  # (L, 4) float in the compute dtype
    rows: list[tuple[int, int, int, int]]

    @property
    def levels(self) -> int:
        return len(self.rows)

    @property
    def columns(self) -> tuple[Tensor, ...]:
        """``x0, y0, w, h`` of every level as four contiguous ``(L,)`` tables."""
        return tuple(self.table[:, k].contiguous() for k in range(4))

    def broadcast(self, batch: int) -> _Atlas:
        """The atlas with a batch of 1 expanded (a view) to ``batch``."""
        if self.tex.shape[0] == batch:
            return self
        return _Atlas(self.tex.expand(batch, -1, -1, -1), self.table, self.rows)


def levels_dtype(tex: Textures) -> torch.dtype:
    """The dtype a lookup returns: that of the (first) texture."""
    return tex[0].dtype if isinstance(tex, list | tuple) else tex.dtype


def _pack(padded: list[Tensor], layout: list[tuple[int, int]], height: int, width: int) -> Tensor:
    b, c = padded[0].shape[:2]
    if len(padded) == 1:
        return padded[0]
    out = padded[0].new_zeros(b, c, height, width)
    for p, (x0, y0) in zip(padded, layout, strict=True):
        out[:, :, y0 : y0 + p.shape[-2], x0 : x0 + p.shape[-1]] = p
    return out


def _equirect_atlas(levels: list[Tensor]) -> _Atlas:
    # Level 0 at the left, the coarser levels stacked in a column to its right.
    padded = [pad_equirect(t) for t in levels]
    rows, layout, y = [], [], 0
    for k, t in enumerate(levels):
        h, w = t.shape[-2:]
        x0, y0 = (0, 0) if k == 0 else (levels[0].shape[-1] + 2, y)
        if k > 0:
            y += h + 2
        rows.append((x0, y0, w, h))
        layout.append((x0, y0))
    width = levels[0].shape[-1] + 2 + (levels[1].shape[-1] + 2 if len(levels) > 1 else 0)
    height = max(levels[0].shape[-2] + 2, y)
    return _atlas(_pack(padded, layout, height, width), rows)


def _cube_mip_atlas(levels: list[Tensor]) -> _Atlas:
    # Each level's face column (6 (S+2), S+2) side by side.
    padded = [cube_atlas(t) for t in levels]
    rows, layout, x = [], [], 0
    for t in levels:
        s = t.shape[-1]
        rows.append((x, 0, s, s))
        layout.append((x, 0))
        x += s + 2
    return _atlas(_pack(padded, layout, padded[0].shape[-2], x), rows)


def _atlas(tex: Tensor, rows: list[tuple[int, int, int, int]]) -> _Atlas:
    table = torch.tensor(rows, dtype=compute_dtype(tex), device=tex.device)
    return _Atlas(tex, table, rows)


# --------------------------------------------------------------------------------------------- lookup


def _level_params(atlas: _Atlas, level: Tensor | int) -> tuple:
    """``(x0, y0, w, h, atlas_w, atlas_h)``: Python numbers for a scalar level, else gathered per pixel."""
    aw, ah = atlas.tex.shape[-1], atlas.tex.shape[-2]
    if isinstance(level, int):
        return (*atlas.rows[level], aw, ah)
    # One 1-D gather per field: indexing the (L, 4) table would give strided (..., 4) views, slow downstream.
    return (*(torch.take(col, level) for col in atlas.columns), aw, ah)


def equirect_grid(
    lon: Tensor, colat: Tensor, x0, y0, w, h, aw: int, ah: int, lon_offset: float = 0.0
) -> Tensor:
    """``grid_sample`` coordinates of directions in a padded equirect level ``(x0, y0, w, h)`` of an atlas.

    ``lon + lon_offset`` is the longitude in ``[0, 2pi]`` (see ``dir_to_lonlat(from_minus_x=True)``).
    """
    # align_corners=False normalised coordinates of X = x0 + 1 + u w, Y = y0 + 1 + v h, as one multiply-add
    # each so that float32 rounds once, at the scale of the grid.
    gx = lon * (w * (2.0 / TWO_PI) / aw) + ((x0 + 1 + lon_offset * w / TWO_PI) * (2.0 / aw) - 1.0)
    gy = colat * (h * (2.0 / math.pi) / ah) + ((y0 + 1) * (2.0 / ah) - 1.0)
    return torch.stack([gx, gy], -1)


def cube_grid(face: Tensor, s: Tensor, t: Tensor, x0, y0, size, aw: int, ah: int) -> Tensor:
    """``grid_sample`` coordinates of face coordinates in a padded cube level ``(x0, y0, S)`` of an atlas."""
    gx = (s * size + (x0 + 1)) * (2.0 / aw) - 1.0
    gy = (t * size + face * (size + 2) + (y0 + 1)) * (2.0 / ah) - 1.0
    return torch.stack([gx, gy], -1)


def _cube_grid_lvl(face, s, t, atlas: _Atlas, lvl) -> Tensor:
    x0, y0, size, _, aw, ah = _level_params(atlas, lvl)
    return cube_grid(face, s, t, x0, y0, size, aw, ah)


def grid_sample_parallel(tex: Tensor, grid: Tensor, mode: str) -> Tensor:
    """``F.grid_sample`` (align_corners=False, border padding) that keeps every CPU thread busy.

    The CPU kernel parallelises over the batch only. A single map is therefore split into pseudo-batches that
    share memory: its channels (each a view of the texture, the grid expanded, and the output already in
    place), or for one channel, its output rows.
    """
    b, h, w, _ = grid.shape
    c = tex.shape[1]
    k = torch.get_num_threads() if tex.device.type == "cpu" else 1

    def gs(t: Tensor, g: Tensor) -> Tensor:
        return F.grid_sample(t, g, mode=mode, padding_mode="border", align_corners=False)

    if capturing_graph() or b >= k or h * w < 65536:
        return gs(tex, grid)
    if b == 1 and c % k == 0 and tex.is_contiguous():  # channels share out evenly: no copy of the output
        return gs(tex.view(c, 1, *tex.shape[2:]), grid.expand(c, -1, -1, -1)).view(1, c, h, w)
    if h % k or b > 1:  # a batch of several maps cannot share one view across pseudo-batches
        return gs(tex, grid)
    t = tex.unsqueeze(1).expand(b, k, *tex.shape[1:]).reshape(b * k, *tex.shape[1:])
    out = gs(t, grid.reshape(b * k, h // k, w, 2))
    return out.view(b, k, c, h // k, w).transpose(1, 2).reshape(b, c, h, w)


def _check_lod(lod: Lod, bias: float, b: int, h: int, w: int, device, dtype) -> float | Tensor:
    """``lod`` as a float or a ``(B or 1, h or 1, w or 1)`` tensor, before the bias and clamping."""
    if isinstance(bias, bool) or not isinstance(bias, int | float) or math.isnan(bias):
        raise ValueError(f"bias must be a number (not NaN), got {bias!r}")
    if lod is None:
        lod = 0.0
    if not isinstance(lod, Tensor):
        if isinstance(lod, bool) or not isinstance(lod, int | float):
            raise TypeError(f"lod must be None, a number or a tensor (B,) / (B, h, w), got {type(lod).__name__} "
                            f"{lod!r}")
        if math.isnan(float(lod) + float(bias)):
            raise ValueError("lod + bias is NaN")
        return float(lod)
    lod = check_float(lod, "lod").to(device=device, dtype=dtype)
    if lod.dim() == 0:
        return lod.view(1, 1, 1)
    if lod.dim() == 1:
        if lod.shape[0] not in (1, b):
            raise ValueError(f"lod of shape (B,) must have B = {b} (or 1), got {tuple(lod.shape)}")
        return lod.view(-1, 1, 1)
    if lod.dim() != 3 or lod.shape[0] not in (1, b) or tuple(lod.shape[1:]) != (h, w):
        raise ValueError(f"lod must be a float, (B,) or (B, h, w) = ({b}, {h}, {w}), got {tuple(lod.shape)}")
    return lod


def _resolve_level(lod: float | Tensor, bias: float, levels: int, b: int, h: int, w: int):
    """A checked level of detail plus ``bias``, clamped to the pyramid: a Python float or a ``(B, h, w)`` tensor."""
    if isinstance(lod, Tensor):
        # NaN levels (from NaN footprints) fall back to level 0 rather than poisoning the lookup.
        lod = torch.nan_to_num(lod + bias, nan=0.0, posinf=levels - 1.0, neginf=0.0)
        return lod.clamp(0, levels - 1).expand(b, h, w)
    return min(max(lod + float(bias), 0.0), levels - 1.0)


def _sample(atlas: _Atlas, grid_fn, mode: str, lod: Lod, bias: float, shape, out_dtype) -> Tensor:
    b, h, w = shape
    tex = atlas.tex
    lvl = _resolve_level(lod, bias, atlas.levels, b, h, w)
    if mode not in _MIP_MODES or atlas.levels == 1:
        kernel = "nearest" if mode == "nearest" else "bilinear"
        return grid_sample_parallel(tex, grid_fn(0), kernel).to(out_dtype)
    if not isinstance(lvl, Tensor):
        if mode == "linear-mipmap-nearest":
            return grid_sample_parallel(tex, grid_fn(int(math.floor(lvl + 0.5))), "bilinear").to(out_dtype)
        l0 = int(math.floor(lvl))
        frac = lvl - l0
        s0 = grid_sample_parallel(tex, grid_fn(l0), "bilinear")
        if frac == 0:
            return s0.to(out_dtype)
        s1 = grid_sample_parallel(tex, grid_fn(min(l0 + 1, atlas.levels - 1)), "bilinear")
        return (s0 + frac * (s1 - s0)).to(out_dtype)
    if mode == "linear-mipmap-nearest":
        return grid_sample_parallel(tex, grid_fn(torch.floor(lvl + 0.5).long()), "bilinear").to(out_dtype)
    l0 = torch.floor(lvl).detach()
    frac = (lvl - l0).unsqueeze(1)
    l0 = l0.long()
    s0 = grid_sample_parallel(tex, grid_fn(l0), "bilinear")
    s1 = grid_sample_parallel(tex, grid_fn((l0 + 1).clamp(max=atlas.levels - 1)), "bilinear")
    return (s0 + frac * (s1 - s0)).to(out_dtype)


def _as_levels(tex: Textures, check, name: str) -> list[Tensor]:
    levels = list(tex) if isinstance(tex, list | tuple) else [tex]
    if not levels:
        raise ValueError(f"{name} pyramid is an empty list")
    levels = [check(t, f"{name} level {k}" if len(levels) > 1 else name) for k, t in enumerate(levels)]
    b = levels[0].shape[0]
    for k, t in enumerate(levels[1:], 1):
        if t.shape[0] != b or t.device != levels[0].device:
            raise ValueError(
                f"{name} level {k} has batch/device {t.shape[0]}/{t.device}, level 0 {b}/{levels[0].device}"
            )
        if t.shape[-3] != levels[0].shape[-3]:  # C of (B, C, H, 2H) and of (B, 6, C, S, S)
            raise ValueError(f"{name} level {k} has {t.shape[-3]} channels, level 0 has {levels[0].shape[-3]}: "
                             f"every level of a pyramid must have the same channels")
        if t.shape[-1] > levels[k - 1].shape[-1]:
            raise ValueError(f"{name} levels must go from finest to coarsest; level {k} is larger")
    dtype = compute_dtype(levels[0])
    return [t.to(dtype) for t in levels]


def radial_sample(
    tex: Textures,
    dirs: Tensor,
    mode: str = "bilinear",
    lod: Lod = None,
    bias: float = 0.0,
) -> Tensor:
    r"""Look up an equirect map (or a mip pyramid of one) along directions: the demo's ``RadialLookup``.

    ``u = atan2(z, x) / 2pi`` (wrapped), ``v = acos(y / |d|) / pi``, then ``textureLod(tex, (u, v), lod)``
    with longitude wrapping and bilinear footprints that cross the poles (see the module docstring).

    Args:
        tex: ``(B, C, H, 2H)`` map, or a pyramid: a list of such maps from finest to coarsest
            (e.g. :class:`~torchenv.core.mip.PoleAwareMipPyramid`). Any channel count; HDR values are not clamped.
        dirs: ``(B, h, w, 3)`` directions, need not be normalised; a batch of 1 on either side broadcasts.
            Zero or non-finite directions look up the north pole (+Y) and get a zero gradient.
        mode: ``"nearest"``, ``"linear"`` (alias ``"bilinear"``), ``"linear-mipmap-nearest"`` or
            ``"linear-mipmap-linear"`` (trilinear, like ``textureLod``). Non-mipmap modes read level 0.
        lod: level of detail: a float, or a tensor ``(B,)`` or ``(B, h, w)``; clamped to the pyramid.
        bias: added to ``lod``.

    Returns:
        ``(B, C, h, w)`` in the dtype of ``tex`` (half types are filtered in float32).

    Example:
        >>> tex = torch.rand(1, 3, 8, 16)
        >>> radial_sample(tex, torch.randn(1, 4, 5, 3)).shape
        torch.Size([1, 3, 4, 5])
    """
    check_choice(mode, MODES, "mode")
    levels = _as_levels(tex, check_equirect, "tex")
    dirs = check_dirs(dirs, levels[0].shape[0], levels[0].device)
    levels = levels if mode in _MIP_MODES else levels[:1]
    return _radial(levels, lambda: _equirect_atlas(levels), dirs, mode, lod, bias, levels_dtype(tex))


def _radial(levels: list[Tensor], atlas_fn: Callable[[], _Atlas], dirs: Tensor, mode: str, lod: Lod, bias: float,
            out_dtype: torch.dtype, cached: bool = False) -> Tensor:
    """The lookup; ``atlas_fn()`` gives the padded atlas of ``levels``, kept between calls if ``cached``."""
    b, h, w = dirs.shape[:3]
    tex0 = levels[0]
    lod = _check_lod(lod, bias, b, h, w, tex0.device, tex0.dtype)
    if b * h * w == 0:  # an empty batch or image: a valid, empty result
        return tex0.new_zeros(b, tex0.shape[1], h, w, dtype=out_dtype)
    if mode not in _MIP_MODES or len(levels) == 1:
        mode = "nearest" if mode == "nearest" else "bilinear"
    d = dirs.to(tex0.dtype)
    if native.usable(*levels, d, *([lod] if isinstance(lod, Tensor) else [])):
        # The fused CPU kernel (torchenv._kernels.native): level 0 straight from the map, pyramids from the atlas.
        if mode in ("nearest", "bilinear") and not cached and tex0[0, 0].numel() < 2**31:
            # No padded copy to make: the kernel reads the wrap and the far side of the poles where they are
            # (a kept atlas, as in the modules, is a little faster still).
            return native.equirect(tex0, d, mode == "nearest").to(out_dtype)
        atlas = atlas_fn()
        if atlas.tex[0, 0].numel() < 2**31:
            return native.radial(atlas.tex, atlas.table, d, mode, lod, bias).to(out_dtype)
    atlas = atlas_fn().broadcast(b)
    lon, colat = dir_to_lonlat(d, from_minus_x=True)
    return _sample(
        atlas,
        lambda lvl: equirect_grid(lon, colat, *_level_params(atlas, lvl), lon_offset=math.pi),
        mode,
        lod,
        bias,
        dirs.shape[:3],
        out_dtype,
    )


def cube_sample(
    cube: Textures,
    dirs: Tensor,
    mode: str = "bilinear",
    lod: Lod = None,
    bias: float = 0.0,
) -> Tensor:
    r"""Look up a cube map (or a cube mip chain) along directions, seamlessly across edges and corners.

    The face and ``(s, t)`` follow the GL major-axis table (:func:`torchenv.core.geometry.dir_to_cube`). Filtering
    across a face edge reads the neighbouring face; at a cube corner the missing texel is the mean of the three
    that meet there (as GPUs with seamless cube filtering do).

    Args:
        cube: ``(B, 6, C, S, S)`` or a list of such maps from finest to coarsest (e.g. :func:`cube_mip_chain`).
        dirs: ``(B, h, w, 3)`` directions; zero or non-finite ones look up the centre of +Y.
        mode, lod, bias: as in :func:`radial_sample`.

    Returns:
        ``(B, C, h, w)``.

    Example:
        >>> cube = torch.rand(2, 6, 3, 8, 8)
        >>> cube_sample(cube, torch.randn(2, 4, 4, 3)).shape
        torch.Size([2, 3, 4, 4])
    """
    check_choice(mode, MODES, "mode")
    levels = _as_levels(cube, check_cube, "cube")
    dirs = check_dirs(dirs, levels[0].shape[0], levels[0].device)
    if dirs.numel() == 0:  # an empty batch or image: no atlas to build
        return _cube_empty(levels[0], dirs, lod, bias, levels_dtype(cube))
    atlas = _cube_mip_atlas(levels if mode in _MIP_MODES else levels[:1])
    return _cube(atlas, dirs, mode, lod, bias, levels_dtype(cube))


def _cube_empty(cube: Tensor, dirs: Tensor, lod: Lod, bias: float, out_dtype: torch.dtype) -> Tensor:
    b, h, w = dirs.shape[:3]
    _check_lod(lod, bias, b, h, w, cube.device, cube.dtype)
    return cube.new_zeros(b, cube.shape[2], h, w, dtype=out_dtype)


def _cube(atlas: _Atlas, dirs: Tensor, mode: str, lod: Lod, bias: float, out_dtype: torch.dtype) -> Tensor:
    lod = _check_lod(lod, bias, *dirs.shape[:3], atlas.tex.device, atlas.tex.dtype)
    b = dirs.shape[0]
    atlas = atlas.broadcast(b)
    d, _ = sanitize_dirs(dirs.to(atlas.tex.dtype))
    face, s, t = cube_coords(d)
    return _sample(
        atlas,
        lambda lvl: _cube_grid_lvl(face, s, t, atlas, lvl),
        mode,
        lod,
        bias,
        dirs.shape[:3],
        out_dtype,
    )


class _AtlasCache:
    """The padded atlas of the last textures seen, reused while they are the same tensors, unmodified.

    Only for textures that need no gradient (a cached atlas would carry a stale graph), and never while a
    graph is captured (a traced atlas must not outlive the trace). Thread-safe without a lock: the state is
    one tuple, read once and replaced whole, so a thread only ever returns an atlas built from its own
    textures.
    """

    def __init__(self) -> None:
        # (levels, key, atlas); levels are held so that identity checks cannot be fooled by a reused id.
        self._state: tuple[list[Tensor], tuple, _Atlas] | None = None

    @property
    def atlas(self) -> _Atlas | None:
        """The atlas held now (None before the first cached call)."""
        state = self._state
        return None if state is None else state[2]

    def get(self, levels: list[Tensor], build) -> _Atlas:
        if capturing_graph() or torch.is_inference_mode_enabled() or any(t.is_inference() for t in levels) \
                or (torch.is_grad_enabled() and any(t.requires_grad for t in levels)):
            return build(levels)  # (inference tensors have no version counter to key on)
        key = tuple((t._version, t.shape, t.dtype, t.device) for t in levels)
        state = self._state
        if state is not None:
            held, held_key, atlas = state
            if len(held) == len(levels) and all(a is b for a, b in zip(levels, held, strict=True)) \
                    and held_key == key:
                return atlas
        atlas = build(levels)
        self._state = (list(levels), key, atlas)
        return atlas


class RadialSample(nn.Module):
    """Module form of :func:`radial_sample`: ``forward(tex, dirs, lod=None) -> (B, C, h, w)``.

    The padded texture (or pyramid atlas) is kept and reused while the same texture tensors come back
    unmodified and need no gradient, so shading a stream of frames from one environment pads it once.

    Example:
        >>> RadialSample("linear-mipmap-linear", bias=1.0)([torch.rand(1, 3, 8, 16), torch.rand(1, 3, 4, 8)],
        ...     torch.randn(1, 2, 2, 3), lod=0.5).shape
        torch.Size([1, 3, 2, 2])
    """

    def __init__(self, mode: str = "bilinear", bias: float = 0.0) -> None:
        super().__init__()
        self.mode = check_choice(mode, MODES, "mode")
        self.bias = check_number(bias, "bias")
        self._cache = _AtlasCache()

    def forward(self, tex: Textures, dirs: Tensor, lod: Lod = None) -> Tensor:
        levels = _as_levels(tex, check_equirect, "tex")
        levels = levels if self.mode in _MIP_MODES else levels[:1]
        dirs = check_dirs(dirs, levels[0].shape[0], levels[0].device)
        return _radial(levels, lambda: self._cache.get(levels, _equirect_atlas), dirs, self.mode, lod, self.bias,
                       levels_dtype(tex), cached=True)


class CubeSample(nn.Module):
    """Module form of :func:`cube_sample`: ``forward(cube, dirs, lod=None) -> (B, C, h, w)``.

    Like :class:`RadialSample`, it reuses the padded cube atlas while the same cube tensors come back.
    """

    def __init__(self, mode: str = "bilinear", bias: float = 0.0) -> None:
        super().__init__()
        self.mode = check_choice(mode, MODES, "mode")
        self.bias = check_number(bias, "bias")
        self._cache = _AtlasCache()

    def forward(self, cube: Textures, dirs: Tensor, lod: Lod = None) -> Tensor:
        levels = _as_levels(cube, check_cube, "cube")
        levels = levels if self.mode in _MIP_MODES else levels[:1]
        dirs = check_dirs(dirs, levels[0].shape[0], levels[0].device)
        if dirs.numel() == 0:
            return _cube_empty(levels[0], dirs, lod, self.bias, levels_dtype(cube))
        atlas = self._cache.get(levels, _cube_mip_atlas)
        return _cube(atlas, dirs, self.mode, lod, self.bias, levels_dtype(cube))
