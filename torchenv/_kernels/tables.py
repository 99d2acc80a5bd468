"""The precomputed tables the kernels read: the layout of sparse rows (area conversions), and a registry.

The geometry of the area conversions (which source texels an output texel reads, and with what weights) is
made in :mod:`torchenv.core.conversion`, that of the conversions between the other formats (both modes) in
:mod:`torchenv.core.projection`; this module lays it out for the kernels as memory offsets in one map, in int32
with float32 weights, and checks that every offset lies inside the maps it addresses. (The bilinear equirect <->
cube conversions need no table: their kernels compute each texel's taps on the fly.)

Tables are fetched by name and sizes (:func:`register`, :func:`get`): the area conversions' rows, the
rotations' output directions. A kernel operator takes the name and the sizes, not the tables, so a compiled
or exported graph holds the operator and no constants (megabytes of weights, a grid of directions recomputed on
every call); the tables are made on first use by the eager code of the layer that registered them, cached as
any other constant (``torchenv.clear_caches()`` frees them).

May import: torch only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import torch
from torch import Tensor

__all__ = ["RowTable", "Table", "row_table", "cube_offsets", "register", "get"]

_INT32 = 2**31


def cube_offsets(ids: Tensor, size: int, channels: int) -> Tensor:
    """Offsets in a ``(6, C, S, S)`` cube map (channel 0) of its texel ids ``f S^2 + i S + j``."""
    s2 = size * size
    return (ids // s2) * (channels * s2) + ids % s2


def _map_elements(shape: tuple[int, ...]) -> int:
    n = 1
    for s in shape:
        n *= s
    return n


def _limits(src_shape: tuple[int, ...], src_cs: int, out_shape: tuple[int, ...], out_cs: int,
            channels: int) -> tuple[int, int]:
    """Bounds of channel-0 offsets in a source and an output map: every channel's offset stays inside."""
    n_src, n_out = _map_elements(src_shape), _map_elements(out_shape)
    if n_src >= _INT32 or n_out >= _INT32:
        raise ValueError(f"maps of {n_src} / {n_out} elements are beyond the kernels' int32 offsets")
    return n_src - (channels - 1) * src_cs, n_out - (channels - 1) * out_cs


def _check_offsets(what: str, offsets: Tensor, limit: int) -> None:
    if offsets.numel() and (int(offsets.min()) < 0 or int(offsets.max()) >= limit):
        raise ValueError(f"{what} offsets span [{int(offsets.min())}, {int(offsets.max())}], outside a map of "
                         f"{limit} elements")


@dataclass(frozen=True)
class _Table:
    """What every table addresses: ``channels`` in one source map of ``src_shape`` and one output map of
    ``out_shape``, channel ``c`` at ``c`` times ``src_channel_stride`` / ``out_channel_stride`` from channel 0."""

    channels: int
    src_shape: tuple[int, ...]
    src_channel_stride: int
    out_shape: tuple[int, ...]
    out_channel_stride: int

    @property
    def nbytes(self) -> int:
        """Bytes of its tensors."""
        parts = (getattr(self, f.name) for f in fields(self))
        return sum(t.numel() * t.element_size() for t in parts if isinstance(t, Tensor))


@dataclass(frozen=True)
class RowTable(_Table):
    """Sparse rows in CSR (``te_csr_f32``): output offset ``pos[r]`` is ``sum_k w[k] src[col[k]]`` over
    ``k`` in ``[rowptr[r], rowptr[r + 1])``. ``rowptr`` is int64, ``col`` (source offsets) and ``pos`` int32;
    offsets are those of channel 0 of one map (:class:`_Table`)."""

    rowptr: Tensor
    col: Tensor
    w: Tensor
    pos: Tensor


_TILE = 16  # source texels per side of the tiles that tile_width sorts rows by


def row_table(rowptr: Tensor, col: Tensor, w: Tensor, pos: Tensor, *, channels: int, src_shape: tuple[int, ...],
              src_channel_stride: int, out_shape: tuple[int, ...], out_channel_stride: int,
              tile_width: int | None = None) -> RowTable:
    """Lay out a CSR matrix (``rowptr, col`` source offsets, ``w``; row ``r`` goes to output offset ``pos[r]``)
    with its rows sorted by their first source offset, or with ``tile_width`` (the width of a source plane
    whose offsets are ``i * tile_width + j``) by the 16 x 16 source tile that offset lies in, then within it.

    Sorted, the rows sweep the source once, in memory order: each source texel is fetched while its neighbours
    are still in cache (the sum is memory-bound). By tiles, the rows of one tile also write a compact patch of
    the output (for few taps per row, where the output's traffic is much of the whole: 15% faster for bilinear
    rows of a 1024x2048 equirect map).
    """
    src_limit, out_limit = _limits(src_shape, src_channel_stride, out_shape, out_channel_stride, channels)
    _check_offsets("column", col, src_limit)
    _check_offsets("output", pos, out_limit)
    nnz = col.numel()
    first = col[rowptr[:-1].clamp(max=max(nnz - 1, 0))].long()
    if tile_width is not None:
        i, j = first // tile_width, first % tile_width
        tiles_across = -(-tile_width // _TILE)
        first = ((i // _TILE) * tiles_across + j // _TILE) * (_TILE * _TILE) + (i % _TILE) * _TILE + j % _TILE
    order = torch.argsort(first, stable=True)
    counts = rowptr.diff()[order]
    new_ptr = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(counts, 0)])
    # entry k of sorted row r is entry k - new_ptr[r] of row order[r]
    sel = torch.repeat_interleave(rowptr[:-1][order] - new_ptr[:-1], counts) + torch.arange(nnz)
    return RowTable(channels, tuple(src_shape), src_channel_stride, tuple(out_shape), out_channel_stride,
                    rowptr=new_ptr.contiguous(), col=col[sel].to(torch.int32).contiguous(),
                    w=w[sel].float().contiguous(), pos=pos[order].to(torch.int32).contiguous())


# --------------------------------------------------------------------------------------------- registry

Table = RowTable | Tensor
_SOURCES: dict[str, Callable[..., Table]] = {}


def register(name: str) -> Callable[[Callable[..., Table]], Callable[..., Table]]:
    """Decorator: ``fn(*key)`` makes (or returns its cached) table ``name`` of the sizes ``key``."""

    def decorate(fn: Callable[..., Table]) -> Callable[..., Table]:
        old = _SOURCES.get(name, fn)
        # the same definition imported again (a module loaded twice, as doctest collection may) replaces itself
        def where(f: Callable) -> tuple[str, str]:
            f = getattr(f, "__wrapped__", f)
            return f.__qualname__, f.__code__.co_filename

        same = where(old) == where(fn)
        if old is not fn and not same:
            raise ValueError(f"a table {name!r} is registered already")
        _SOURCES[name] = fn
        return fn

    return decorate


def get(name: str, key: list[int] | tuple[int, ...]) -> Table:
    """The table ``name`` of the sizes ``key`` (made by the function :func:`register`\\ ed under ``name``)."""
    try:
        source = _SOURCES[name]
    except KeyError:
        raise KeyError(f"no table {name!r}; registered: {sorted(_SOURCES)}") from None
    return source(*key)
