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

Padding (and packing) is a pass over the texture that :func:`radial_sample` and :func:`cube_sample` make on every
call. For many lookups into one environment the caller prepares it once: :func:`prepare_texture` gives an
immutable :class:`PreparedTexture` that holds the atlas and goes wherever a map goes, with the same results. The
samplers keep no state of their own: the modules are the functions with their mode and bias.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv._kernels import dispatch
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
    "KINDS",
    "PreparedTexture",
    "prepare_texture",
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
    atlas = F.pad(cube.transpose(1, 2), (1, 1, 1, 1)).reshape(b, c * 6 * (s + 2) ** 2)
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
            # Not +=: under the legacy ONNX exporter sizes are 0-d tensors, and y0 would move with y.
            y = y + h + 2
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
        x = x + s + 2  # not +=: under the legacy ONNX exporter sizes are 0-d tensors, and x0 would move with x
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

    def gs(t: Tensor, g: Tensor) -> Tensor:
        return F.grid_sample(t, g, mode=mode, padding_mode="border", align_corners=False)

    # Under capture the thread count is not a graph constant (torch.compile would break the graph on it).
    if capturing_graph():
        return gs(tex, grid)
    k = torch.get_num_threads() if tex.device.type == "cpu" else 1
    if b >= k or h * w < 65536:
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


# --------------------------------------------------------------------------------------------- prepared textures

KINDS = ("equirect", "cube")


class PreparedTexture:
    r"""A map or a mip pyramid made ready for lookups: its padded atlas, built once and held by the caller.

    Every lookup samples a *padded* texture (see the module docstring): an equirect level gets its wrapped
    columns and the rows across the poles, a cube level the borders of its neighbouring faces, and a pyramid is
    packed into one atlas. :func:`radial_sample` and :func:`cube_sample` build that atlas on every call; a
    prepared texture builds it once, so a stream of lookups into one environment (the frames of a renderer, the
    batches of a data loader) packs it once. Pass it wherever a map or a pyramid goes: :func:`radial_sample`,
    :class:`RadialSample` (``kind="equirect"``), :func:`cube_sample`, :class:`CubeSample` (``kind="cube"``) and
    :func:`torchenv.render.shading.shade`. Results equal those of the map or pyramid it was made from, exactly,
    in every mode (modes that read level 0 read the atlas's level-0 block through a view).

    It holds the checked levels (the source tensors themselves, no copy, unless half types: those in float32),
    the atlas (a copy) and its layout, what both the torch path and the fused CPU kernel read: the atlas adds
    about the memory of the pyramid.

    * **Immutable.** No attribute can be set, and a lookup only reads it, so one prepared texture serves any
      number of threads with no lock. It is a snapshot of the source: after an in-place change of the source
      tensors some modes would read the new texels (level 0 of the map itself) and others the old ones (the
      atlas), so prepare again.
    * **Gradients.** Made (with grad enabled) from levels that require grad, it keeps the autograd graph from
      the levels to the atlas, and lookups differentiate through it into the levels. That graph is the one of
      the step that made it: when training the map, prepare it again in every step (after the optimiser
      changed the levels), or gradients would flow into a stale graph (and a second backward through it
      fails). Made under ``torch.no_grad()``, it is a constant (its levels are detached).

    Make one with :func:`prepare_texture` (or ``PreparedTexture(tex, kind)``, the same).

    Args:
        tex: an equirect map ``(B, C, H, 2H)`` or a pyramid of them (a list, finest first) for
            ``kind="equirect"``; a cube map ``(B, 6, C, S, S)`` or a mip chain for ``kind="cube"``.
        kind: ``"equirect"`` or ``"cube"``.

    Example:
        >>> pyr = [torch.rand(1, 3, 8, 16), torch.rand(1, 3, 4, 8)]
        >>> env = prepare_texture(pyr)
        >>> env
        PreparedTexture(kind='equirect', levels=2, batch=1, channels=3, size=(8, 16), atlas=(10, 28), dtype=float32)
        >>> d = torch.randn(1, 4, 5, 3)
        >>> torch.equal(radial_sample(env, d, "linear-mipmap-linear", lod=0.5),
        ...             radial_sample(pyr, d, "linear-mipmap-linear", lod=0.5))
        True
    """

    __slots__ = ("kind", "levels", "dtype", "_atlas", "_atlas0")

    kind: str
    levels: tuple[Tensor, ...]
    dtype: torch.dtype

    def __init__(self, tex: Textures, kind: str = "equirect") -> None:
        check_choice(kind, KINDS, "kind")
        cube = kind == "cube"
        levels = _as_levels(tex, check_cube if cube else check_equirect, "cube" if cube else "tex")
        if not (torch.is_grad_enabled() and any(t.requires_grad for t in levels)):
            # A constant: no graph to keep, and the fused kernel may read it.
            levels = [t.detach() for t in levels]
        atlas = (_cube_mip_atlas if cube else _equirect_atlas)(levels)
        # Modes that read level 0 sample its block of the atlas alone (a view): the same texture, size and
        # coordinates as the map by itself, so results equal those of the unprepared lookup exactly.
        _, _, w, h = atlas.rows[0]
        block = atlas.tex[..., : atlas.tex.shape[-2] if cube else h + 2, : w + 2]
        atlas0 = atlas if len(levels) == 1 else _Atlas(block, atlas.table[:1], atlas.rows[:1])
        for name, value in (("kind", kind), ("levels", tuple(levels)), ("dtype", levels_dtype(tex)),
                            ("_atlas", atlas), ("_atlas0", atlas0)):
            object.__setattr__(self, name, value)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("a PreparedTexture is immutable: prepare a new one (prepare_texture) instead")

    def __delattr__(self, name: str) -> None:
        raise AttributeError("a PreparedTexture is immutable")

    @property
    def atlas(self) -> Tensor:
        """The padded atlas ``(B, C, AH, AW)`` of every level (layout: :attr:`layout`)."""
        return self._atlas.tex

    @property
    def layout(self) -> tuple[tuple[int, int, int, int], ...]:
        """``(x0, y0, w, h)`` of each level in :attr:`atlas`, in texels, padding excluded."""
        return tuple(self._atlas.rows)

    @property
    def device(self) -> torch.device:
        return self.levels[0].device

    @property
    def requires_grad(self) -> bool:
        """Whether lookups differentiate into the levels (it was made from levels that require grad)."""
        return self._atlas.tex.requires_grad

    def _read(self, mode: str) -> tuple[list[Tensor], _Atlas]:
        """The levels and the atlas a lookup in ``mode`` reads (level 0 alone for the modes without mips)."""
        if mode in _MIP_MODES:
            return list(self.levels), self._atlas
        return [self.levels[0]], self._atlas0

    def __repr__(self) -> str:
        t = self.levels[0]
        return (f"PreparedTexture(kind={self.kind!r}, levels={len(self.levels)}, batch={t.shape[0]}, "
                f"channels={t.shape[-3]}, size={tuple(t.shape[-2:])}, atlas={tuple(self.atlas.shape[-2:])}, "
                f"dtype={str(self.dtype).removeprefix('torch.')}" + (", requires_grad=True)" if self.requires_grad
                                                                    else ")"))


def prepare_texture(tex: Textures | PreparedTexture, kind: str = "equirect") -> PreparedTexture:
    """Prepare a map or a mip pyramid for lookups: the :class:`PreparedTexture` of ``tex`` (its padded atlas).

    Make it once per environment and pass it to the lookups in place of ``tex``: they then never pad or pack
    again. Immutable; made from levels that require grad it keeps their graph (prepare it in every training
    step), see :class:`PreparedTexture`. A prepared texture of the same ``kind`` is returned as it is.

    Args:
        tex: ``(B, C, H, 2H)`` or a list of such levels (finest first) for ``kind="equirect"``; ``(B, 6, C, S, S)``
            or a list of such levels for ``kind="cube"``.
        kind: ``"equirect"`` (for :func:`radial_sample`) or ``"cube"`` (for :func:`cube_sample`).

    Example:
        >>> cube = [torch.rand(1, 6, 3, 8, 8), torch.rand(1, 6, 3, 4, 4)]
        >>> env = prepare_texture(cube, "cube")
        >>> CubeSample("linear-mipmap-linear")(env, torch.randn(1, 2, 2, 3), lod=0.5).shape
        torch.Size([1, 3, 2, 2])
    """
    if isinstance(tex, PreparedTexture):
        check_choice(kind, KINDS, "kind")
        if tex.kind != kind:
            raise ValueError(f"tex is a prepared {tex.kind!r} texture, not {kind!r}")
        return tex
    return PreparedTexture(tex, kind)


def _unprepared(tex: object, kind: str, fn: str) -> bool:
    """Whether ``tex`` is a map or a pyramid (not a :class:`PreparedTexture`); refuses one of the other kind."""
    if not isinstance(tex, PreparedTexture):
        return True
    if tex.kind != kind:
        other = "cube_sample" if tex.kind == "cube" else "radial_sample"
        raise ValueError(f"{fn} needs a {kind!r} texture, got a prepared {tex.kind!r} one (for {other})")
    return False


def radial_sample(
    tex: Textures | PreparedTexture,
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
            (e.g. :class:`~torchenv.core.mip.PoleAwareMipPyramid`), or the :class:`PreparedTexture` of one
            (:func:`prepare_texture`: padded and packed once, for many lookups; the same results). Any channel
            count; HDR values are not clamped.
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
    if _unprepared(tex, "equirect", "radial_sample"):
        levels = _as_levels(tex, check_equirect, "tex")
        levels = levels if mode in _MIP_MODES else levels[:1]
        atlas_fn, out_dtype = (lambda: _equirect_atlas(levels)), levels_dtype(tex)
    else:
        levels, atlas = tex._read(mode)
        atlas_fn, out_dtype = (lambda: atlas), tex.dtype
    dirs = check_dirs(dirs, levels[0].shape[0], levels[0].device)
    return _radial(levels, atlas_fn, dirs, mode, lod, bias, out_dtype, cached=isinstance(tex, PreparedTexture))


def _radial(levels: list[Tensor], atlas_fn: Callable[[], _Atlas], dirs: Tensor, mode: str, lod: Lod, bias: float,
            out_dtype: torch.dtype, cached: bool = False) -> Tensor:
    """The lookup; ``atlas_fn()`` gives the padded atlas of ``levels`` (built now, or a prepared texture's)."""
    b, h, w = dirs.shape[:3]
    tex0 = levels[0]
    lod = _check_lod(lod, bias, b, h, w, tex0.device, tex0.dtype)
    if b * h * w == 0:  # an empty batch or image: a valid, empty result
        return tex0.new_zeros(b, tex0.shape[1], h, w, dtype=out_dtype)
    if mode not in _MIP_MODES or len(levels) == 1:
        mode = "nearest" if mode == "nearest" else "bilinear"
    d = dirs.to(tex0.dtype)
    # The fused CPU kernel where torchenv._kernels.dispatch takes the lookup: level 0 straight from the map
    # (no padded copy to make), pyramids and held atlases from the atlas.
    out = dispatch.sample_equirect(levels, d, mode, lod, bias, atlas_fn, atlas_ready=cached)
    if out is not None:
        return out.to(out_dtype)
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
    cube: Textures | PreparedTexture,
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
        cube: ``(B, 6, C, S, S)`` or a list of such maps from finest to coarsest (e.g. :func:`cube_mip_chain`),
            or the :class:`PreparedTexture` of one (``prepare_texture(cube, "cube")``).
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
    prepared = not _unprepared(cube, "cube", "cube_sample")
    levels = list(cube.levels) if prepared else _as_levels(cube, check_cube, "cube")
    out_dtype = cube.dtype if prepared else levels_dtype(cube)
    dirs = check_dirs(dirs, levels[0].shape[0], levels[0].device)
    if dirs.numel() == 0:  # an empty batch or image: no atlas to build
        return _cube_empty(levels[0], dirs, lod, bias, out_dtype)
    atlas = cube._read(mode)[1] if prepared else _cube_mip_atlas(levels if mode in _MIP_MODES else levels[:1])
    return _cube(atlas, dirs, mode, lod, bias, out_dtype)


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
    if mode == "nearest":
        # A direction always lies in a texel of its own face: clamped to the edge texels' centres, one exactly on
        # a face edge or corner takes that texel, not the atlas border (a corner border is the mean of three
        # texels, no texel at all). Elsewhere the nearest texel is unchanged.
        half = 0.5 / atlas.rows[0][2]
        s, t = s.clamp(half, 1 - half), t.clamp(half, 1 - half)
    return _sample(
        atlas,
        lambda lvl: _cube_grid_lvl(face, s, t, atlas, lvl),
        mode,
        lod,
        bias,
        dirs.shape[:3],
        out_dtype,
    )


class RadialSample(nn.Module):
    """Module form of :func:`radial_sample`: ``forward(tex, dirs, lod=None) -> (B, C, h, w)``.

    Holds only its mode and bias: ``RadialSample(mode, bias)(tex, dirs, lod)`` is
    ``radial_sample(tex, dirs, mode, lod, bias)``, with the same work and results. To look up one environment
    many times without padding it every call, pass a :class:`PreparedTexture` as ``tex``.

    Example:
        >>> env = prepare_texture([torch.rand(1, 3, 8, 16), torch.rand(1, 3, 4, 8)])
        >>> RadialSample("linear-mipmap-linear", bias=1.0)(env, torch.randn(1, 2, 2, 3), lod=0.5).shape
        torch.Size([1, 3, 2, 2])
    """

    def __init__(self, mode: str = "bilinear", bias: float = 0.0) -> None:
        super().__init__()
        self.mode = check_choice(mode, MODES, "mode")
        self.bias = check_number(bias, "bias")

    def forward(self, tex: Textures | PreparedTexture, dirs: Tensor, lod: Lod = None) -> Tensor:
        return radial_sample(tex, dirs, self.mode, lod, self.bias)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, bias={self.bias}"


class CubeSample(nn.Module):
    """Module form of :func:`cube_sample`: ``forward(cube, dirs, lod=None) -> (B, C, h, w)``.

    Like :class:`RadialSample`, it holds only its mode and bias; pass ``prepare_texture(cube, "cube")`` to pack
    the cube atlas once for many lookups.

    Example:
        >>> CubeSample()(torch.rand(2, 6, 3, 8, 8), torch.randn(2, 4, 4, 3)).shape
        torch.Size([2, 3, 4, 4])
    """

    def __init__(self, mode: str = "bilinear", bias: float = 0.0) -> None:
        super().__init__()
        self.mode = check_choice(mode, MODES, "mode")
        self.bias = check_number(bias, "bias")

    def forward(self, cube: Textures | PreparedTexture, dirs: Tensor, lod: Lod = None) -> Tensor:
        return cube_sample(cube, dirs, self.mode, lod, self.bias)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, bias={self.bias}"
