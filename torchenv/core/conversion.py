"""Conversion between cube maps ``(B, 6, C, S, S)`` and equirect maps ``(B, C, H, 2H)``.

Two modes:

* ``"bilinear"``: point sampling at the output texel centres through the seamless padded textures of
  :mod:`torchenv.core.sampling`. The sampling grid depends only on the sizes, so it is computed once per
  (sizes, device, dtype) and cached: converting a batch or a stream of maps costs one ``grid_sample``.
* ``"area"``: each output texel is the solid-angle-weighted mean of the source texels over the texel's
  footprint on the sphere, each source texel weighted by the solid angle it shares with the footprint. The
  footprint is cut into equal-solid-angle strata finer than half a source texel, each stratum credited to the
  source texel it falls in; the weights form one sparse matrix per size pair (cached), so a conversion is one
  sparse-dense product. Where an output texel is smaller than a source texel in both directions (the output is
  finer there) the strata take bilinear taps instead, so magnified regions are not blocky. Use it wherever the
  output is coarser than the source anywhere: equirect rows near the poles are heavily oversampled, and a
  cube-face corner texel covers less solid angle than a centre one. Building the weights costs seconds for
  megapixel maps (once per size pair and device); the product itself costs 2-3x bilinear sampling (it reads
  every source texel).

Each conversion is decided in one place, :func:`_convert`: on the CPU in float32 without gradients a native
kernel of :mod:`torchenv._kernels` runs it, otherwise the torch steps below (the definition): cached grids or
row chunks for bilinear, the sparse product (or, while a graph is captured, a gather and scatter-add) for area.
The bilinear kernels (``torchenv::cube_to_equirect`` / ``equirect_to_cube``) compute each output texel's
source position and taps on the fly, in float64 where the torch grids are (the cube sampling position), with
the same seamless borders: nothing is built, nothing allocated but the output, so the first conversion of a
size costs what later ones do, at any size. The area kernel (``torchenv::convert_rows``) applies the sparse
weights registered here as tables.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor, nn

from torchenv._kernels import dispatch, tables
from torchenv._runtime import capturing_graph, constant_cache, outside_trace
from torchenv.core._checks import check_choice, check_cube, check_equirect, check_memory, check_size, compute_dtype
from torchenv.core.geometry import cube_coords, cube_dirs, cube_to_dir, dir_to_lonlat, uv_to_dir
from torchenv.core.sampling import (
    cube_atlas,
    cube_grid,
    cube_padded_ids,
    equirect_grid,
    grid_sample_parallel,
    pad_equirect,
)

__all__ = ["cube_to_equirect", "equirect_to_cube", "CubeToEquirect", "EquirectToCube", "CONVERSION_MODES"]

CONVERSION_MODES = ("bilinear", "area")
# Above this, the torch path's grids are made per chunk of output rows instead of cached, and the cube atlas per
# channel, so that huge conversions stay within input + output + about 1 GiB (the native kernels allocate only
# the output at any size).
_CACHE_BYTES = dispatch.TABLE_BUDGET
_CHUNK_TEXELS = 1 << 20


# --------------------------------------------------------------------------------------------- dispatch


def _convert(x: Tensor, to: str, mode: str, size: int) -> Tensor:
    """The conversion of the maps ``x`` to ``to`` (``"equirect"`` of height ``size``, or ``"cube"`` of face
    size ``size``): the native kernel where :mod:`torchenv._kernels.dispatch` takes it, else the torch steps."""
    table = f"{'c2e' if to == 'equirect' else 'e2c'}_{mode}"  # the names of the torch steps and native rows
    if mode == "bilinear":
        out = dispatch.convert_bilinear(x, to, size)  # taps on the fly: no table, only the output allocated
    else:
        if to == "equirect":
            key, shape = (size, x.shape[-1], x.shape[2]), (x.shape[2], size, 2 * size)
        else:
            key, shape = (size, x.shape[-2], x.shape[1]), (6, x.shape[1], size, size)
        out = dispatch.convert(x, table, key, shape, budget=_CACHE_BYTES)
    if out is not None:
        return out
    return _TORCH[table](x, size)


def _equirect_texels(lon: Tensor, colat: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Continuous texel coordinates of ``lon, colat`` in the padded ``(height + 2, width + 2)`` equirect map
    (texel ``k`` spans ``[k, k + 1]``; the map's own texels are ``1 .. width`` and ``1 .. height``).

    They are :func:`~torchenv.core.sampling.equirect_grid`'s coordinates in an atlas two texels wide and high,
    where its normalisation ``X * 2 / 2 - 1`` only moves the origin back by the one texel ``x0 = y0 = 1`` adds.
    """
    return equirect_grid(lon, colat, 1, 1, width, height, 2, 2).unbind(-1)


# --------------------------------------------------------------------------------------------- bilinear, torch


def _c2e_grid_rows(height: int, size: int, r0: int, r1: int, device, dtype) -> Tensor:
    w = 2 * height
    u = (torch.arange(w, device=device, dtype=torch.float64) + 0.5) / w
    v = (torch.arange(r0, r1, device=device, dtype=torch.float64) + 0.5) / height
    d = uv_to_dir(torch.stack(torch.meshgrid(u, v, indexing="xy"), -1))
    face, s, t = cube_coords(d)
    return cube_grid(face, s, t, 0, 0, size, size + 2, 6 * (size + 2)).to(dtype).unsqueeze(0)


@constant_cache(maxsize=16)
def _c2e_grid(height: int, size: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    grid = torch.empty(1, height, 2 * height, 2, device=device, dtype=dtype)
    step = max(1, _CHUNK_TEXELS // (2 * height))  # float64 geometry in chunks: transient memory stays small
    for r0 in range(0, height, step):
        grid[:, r0 : r0 + step] = _c2e_grid_rows(height, size, r0, min(height, r0 + step), device, dtype)
    return grid


@constant_cache(maxsize=16)
def _e2c_grid(size: int, height: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    lon, colat = dir_to_lonlat(cube_dirs(size, device, torch.float64))
    return equirect_grid(lon, colat, 0, 0, 2 * height, height, 2 * height + 2, height + 2).to(dtype)


def _c2e_bilinear(cube: Tensor, height: int) -> Tensor:
    """One ``grid_sample`` of the cube atlas with the cached grid; in row chunks beyond the cache budget."""
    b, s = cube.shape[0], cube.shape[-1]
    if height * 2 * height * 2 * cube.element_size() > _CACHE_BYTES:
        return _c2e_bilinear_chunked(cube, height)
    grid = _c2e_grid(height, s, cube.device, cube.dtype).expand(b, -1, -1, -1)
    return grid_sample_parallel(cube_atlas(cube), grid, "bilinear")


def _c2e_bilinear_chunked(cube: Tensor, height: int) -> Tensor:
    """Huge outputs: rows in chunks with their own grids, and the atlas one channel at a time if it is large."""
    b, _, c, s, _ = cube.shape
    out = cube.new_empty(b, c, height, 2 * height)
    step = max(1, _CHUNK_TEXELS // (2 * height))
    per_channel = 6 * (s + 2) ** 2 * c * b * cube.element_size() > 2 * _CACHE_BYTES
    groups = [slice(k, k + 1) for k in range(c)] if per_channel else [slice(0, c)]
    for g in groups:
        atlas = cube_atlas(cube[:, :, g])
        for r0 in range(0, height, step):
            r1 = min(height, r0 + step)
            grid = _c2e_grid_rows(height, s, r0, r1, cube.device, cube.dtype).expand(b, -1, -1, -1)
            out[:, g, r0:r1] = grid_sample_parallel(atlas, grid, "bilinear")
        del atlas
    return out


def _e2c_bilinear(equi: Tensor, size: int) -> Tensor:
    """The six faces' cached grid in the padded map: the faces of each map as a pseudo-batch sharing one view
    of it (the lookups run in parallel), or, while a graph is captured, the faces stacked as rows of one lookup
    (no Python loop over a possibly dynamic batch)."""
    b, c = equi.shape[:2]
    grid = _e2c_grid(size, equi.shape[-2], equi.device, equi.dtype)  # (6, S, S, 2)
    padded = pad_equirect(equi)
    if capturing_graph():
        rows = grid.reshape(1, 6 * size, size, 2).expand(b, -1, -1, -1)
        return grid_sample_parallel(padded, rows, "bilinear").view(b, c, 6, size, size).transpose(1, 2)
    return torch.stack([grid_sample_parallel(p.expand(6, -1, -1, -1), grid, "bilinear") for p in padded.split(1)])


# --------------------------------------------------------------------------------------------- area, weights


def _equirect_padded_ids(height: int) -> Tensor:
    """Source texel ids ``i W + j`` of the padded equirect map ``(H + 2, W + 2)`` (:func:`pad_equirect`)."""
    w = 2 * height
    return pad_equirect(torch.arange(height * w, dtype=torch.float64).view(1, 1, height, w))[0, 0].long()



def _bilinear_taps(px: Tensor, py: Tensor, id_map: Tensor) -> tuple[Tensor, Tensor]:
    """Source texel ids ``(N, 4)`` and weights of bilinear taps at continuous padded coordinates.

    ``px, py`` are in texels of a padded map (texel k spans [k, k+1]); ``id_map`` maps padded texels to ids.
    """
    x, y = px - 0.5, py - 0.5
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    hi_x, hi_y = id_map.shape[-1] - 1, id_map.shape[-2] - 1
    x0l, y0l = x0.long().clamp(0, hi_x), y0.long().clamp(0, hi_y)
    x1l, y1l = (x0l + 1).clamp(max=hi_x), (y0l + 1).clamp(max=hi_y)
    ids = torch.stack([id_map[y0l, x0l], id_map[y0l, x1l], id_map[y1l, x0l], id_map[y1l, x1l]], -1)
    w = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return ids, w


def _coo_block(rows: Tensor, ids: Tensor, w: Tensor, n_out: int, n_in: int) -> Tensor:
    m = torch.sparse_coo_tensor(
        torch.stack([rows.expand_as(ids).reshape(-1), ids.reshape(-1)]),
        w.reshape(-1),
        (n_out, n_in),
        check_invariants=False,
    )
    return m.coalesce()


def _finish(blocks: list[Tensor], n_out: int, n_in: int, device, dtype) -> Tensor:
    idx = torch.cat([b.indices() for b in blocks], 1)
    val = torch.cat([b.values() for b in blocks])
    row_sum = torch.zeros(n_out, dtype=val.dtype).index_add_(0, idx[0], val)
    val = val / row_sum[idx[0]]  # each output texel is a weighted mean: rows sum to one
    m = torch.sparse_coo_tensor(idx, val, (n_out, n_in), check_invariants=False).coalesce()
    with warnings.catch_warnings():  # CSR is "beta" in torch; it is the fast CPU sparse-dense path
        warnings.simplefilter("ignore", UserWarning)
        return m.to_sparse_csr().to(device=device, dtype=dtype)


def _counts(extent: Tensor | float, spacing: float) -> Tensor:
    # Strata per output texel along one axis: finer than half the source texel, capped for cost.
    return torch.as_tensor(extent / spacing).ceil().clamp(1, 48).long()


def _cube_source_ids(s: int, face: Tensor, fs: Tensor, ft: Tensor, box: bool) -> tuple[Tensor, Tensor]:
    """Box (the texel containing the point) or bilinear taps of face coordinates in the seamless cube.

    Bilinear corner borders are expanded to the three texels they average.
    """
    if box:
        ids = (
            face * s * s
            + (ft * s).floor().long().clamp(0, s - 1) * s
            + (fs * s).floor().long().clamp(0, s - 1)
        )
        return ids.unsqueeze(-1), torch.ones(ids.shape[0], 1, dtype=fs.dtype)
    ids_map, members = cube_padded_ids(s)
    flat_map = ids_map.reshape(6 * (s + 2), s + 2)
    ids, w = _bilinear_taps(fs * s + 1, ft * s + 1 + face * (s + 2), flat_map)
    return _expand_corners(ids, w, members, 6 * s * s)


def _expand_corners(ids: Tensor, w: Tensor, members: Tensor, n_src: int) -> tuple[Tensor, Tensor]:
    """Taps ``(N, K)`` with cube-corner ids (``>= n_src``) as ``(N, 3 K)``: a corner border texel is the mean of
    the three texels ``members`` meeting there, so its weight is split over them. Unchanged without corners."""
    corner = ids >= n_src
    if not corner.any():
        return ids, w
    tri = members[torch.where(corner, ids - n_src, 0)]  # (N, K, 3)
    tri = torch.where(corner.unsqueeze(-1), tri, ids.unsqueeze(-1).expand_as(tri))
    first = torch.tensor([1.0, 0.0, 0.0], dtype=w.dtype)
    w3 = torch.where(corner.unsqueeze(-1), w.unsqueeze(-1) / 3, w.unsqueeze(-1) * first)
    return tri.reshape(ids.shape[0], -1), w3.reshape(ids.shape[0], -1)


@constant_cache(maxsize=8)
def _area_c2e(height: int, s: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    w_out, n_in = 2 * height, 6 * s * s
    spacing = 0.5 / s  # half the finest cube texel (about 1/S rad at the face corners)
    edges = torch.arange(height + 1, dtype=torch.float64) * (math.pi / height)
    m_v = int(_counts(math.pi / height, spacing))
    blocks = []
    for i in range(height):
        sin_max = (
            max(math.sin(edges[i]), math.sin(edges[i + 1]))
            if not (edges[i] < math.pi / 2 < edges[i + 1])
            else 1.0
        )
        m_u = int(_counts(2 * math.pi / w_out * sin_max, spacing))
        # Equal-solid-angle strata: uniform in longitude and in cos(colatitude).
        cz = (
            torch.cos(edges[i])
            + (torch.cos(edges[i + 1]) - torch.cos(edges[i]))
            * (torch.arange(m_v, dtype=torch.float64) + 0.5)
            / m_v
        )
        lon = (torch.arange(w_out * m_u, dtype=torch.float64) + 0.5) * (2 * math.pi / (w_out * m_u))
        sz = torch.sqrt((1 - cz * cz).clamp(min=0))
        d = torch.stack(
            [
                sz.view(-1, 1) * torch.cos(lon),
                cz.view(-1, 1).expand(-1, lon.numel()),
                sz.view(-1, 1) * torch.sin(lon),
            ],
            -1,
        ).reshape(-1, 3)
        face, fs, ft = cube_coords(d)
        ids, w = _cube_source_ids(s, face, fs, ft, box=max(m_u, m_v) >= 2)
        col = (torch.arange(w_out * m_u) // m_u).repeat(m_v)
        blocks.append(_coo_block((i * w_out + col).unsqueeze(-1), ids, w, height * w_out, n_in))
    return _finish(blocks, height * w_out, n_in, device, dtype)


@constant_cache(maxsize=8)
def _area_e2c(s: int, height: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    w_in = 2 * height
    n_in, n_out = height * w_in, 6 * s * s
    m = int(_counts(2.0 / s, 0.5 * math.pi / height))  # centre texels subtend 2/S rad
    ids_map = _equirect_padded_ids(height)
    sub = (torch.arange(s * m, dtype=torch.float64) + 0.5) / (s * m)
    ss, tt = torch.meshgrid(sub, sub, indexing="xy")  # (S m, S m)
    a, b = 2 * ss - 1, 2 * tt - 1
    jac = (1 + a * a + b * b) ** -1.5  # solid angle per unit face area
    texel = ((tt * s).floor().long() * s + (ss * s).floor().long()).reshape(-1)
    blocks = []
    for f in range(6):
        d = cube_to_dir(torch.full_like(ss, f, dtype=torch.long), torch.stack([ss, tt], -1)).reshape(-1, 3)
        px, py = _equirect_texels(*dir_to_lonlat(d), w_in, height)
        if m >= 2:  # the texel each stratum falls in (padded coordinates: the map's texel k spans [k + 1, k + 2])
            j = (px - 1).floor().long() % w_in
            ids = ((py - 1).floor().long().clamp(0, height - 1) * w_in + j).unsqueeze(-1)
            w = torch.ones_like(ids, dtype=torch.float64)
        else:
            ids, w = _bilinear_taps(px, py, ids_map)
        blocks.append(_coo_block((f * s * s + texel).unsqueeze(-1), ids, w * jac.reshape(-1, 1), n_out, n_in))
    return _finish(blocks, n_out, n_in, device, dtype)


def _sparse_apply(mat: Tensor, x: Tensor) -> Tensor:
    """``(mat @ x.T).T`` for ``x (K, N_in)`` with contiguous rows, giving ``(K, N_out)``.

    For a few maps, one sparse matrix-vector product per row of ``x`` avoids transposing the input;
    for many, one transposed copy and a sparse-dense product win.
    """
    if x.shape[0] <= 8:
        return torch.stack([torch.mv(mat, row) for row in x])
    return (mat @ x.t().contiguous()).t()


@constant_cache(maxsize=8)
def _area_coo(build, n: int, m: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, ...]:
    """``(rows, cols, values)`` of the cached area matrix ``build(n, m, device, dtype)``."""
    mat = build(n, m, device, dtype)
    counts = mat.crow_indices().diff()
    rows = torch.repeat_interleave(torch.arange(mat.shape[0], device=device), counts)
    return rows, mat.col_indices().clone(), mat.values().clone()  # not views of the sparse tensor


def _area_apply(build, n: int, m: int, x: Tensor, n_out: int) -> Tensor:
    """``(mat @ x.T).T`` for the area matrix ``mat = build(n, m, ...)`` and ``x (K, N_in)``.

    Sparse tensors do not export: while a graph is captured the product is a gather of the source texels, a
    multiply by the weights and a scatter-add into the output texels (the same sums, in another order).
    """
    if not capturing_graph():
        return _sparse_apply(build(n, m, x.device, x.dtype), x)
    args = (build, int(n), int(m), x.device, x.dtype)
    # The jit tracer (the legacy ONNX exporter) would record the sparse build, which does not convert; its state
    # is thread-local, so a fresh thread builds the table as real tensors, constants of the trace.
    rows, cols, values = outside_trace(_area_coo, args) if torch.jit.is_tracing() else _area_coo(*args)
    # scatter_add (ScatterElements), not index_add: the legacy exporter refuses index_add with repeated indices.
    taps = x.index_select(1, cols) * values
    return x.new_zeros(x.shape[0], n_out).scatter_add(1, rows.expand(x.shape[0], -1), taps)



@tables.register("c2e_area")
@constant_cache(maxsize=8)
def _c2e_rows(height: int, size: int, channels: int) -> tables.RowTable:
    """The cube -> equirect area matrix as native rows: columns as offsets in a ``(6, C, S, S)`` map."""
    mat = _area_c2e(height, size, torch.device("cpu"), torch.float32)
    return tables.row_table(mat.crow_indices(), tables.cube_offsets(mat.col_indices(), size, channels),
                            mat.values(), torch.arange(mat.shape[0]), channels=channels,
                            src_shape=(6, channels, size, size), src_channel_stride=size * size,
                            out_shape=(channels, height, 2 * height), out_channel_stride=2 * height * height)


@tables.register("e2c_area")
@constant_cache(maxsize=8)
def _e2c_rows(size: int, height: int, channels: int) -> tables.RowTable:
    """The equirect -> cube area matrix as native rows: each row's output offset in a ``(6, C, S, S)`` map."""
    mat = _area_e2c(size, height, torch.device("cpu"), torch.float32)
    return tables.row_table(mat.crow_indices(), mat.col_indices(), mat.values(),
                            tables.cube_offsets(torch.arange(mat.shape[0]), size, channels), channels=channels,
                            src_shape=(channels, height, 2 * height), src_channel_stride=2 * height * height,
                            out_shape=(6, channels, size, size), out_channel_stride=size * size)


# --------------------------------------------------------------------------------------------- area, torch


def _c2e_area(cube: Tensor, height: int) -> Tensor:
    b, _, c, s, _ = cube.shape
    x = cube.transpose(1, 2).reshape(b * c, 6 * s * s)
    return _area_apply(_area_c2e, height, s, x, 2 * height * height).view(b, c, height, 2 * height)


def _e2c_area(equi: Tensor, size: int) -> Tensor:
    b, c, h, w = equi.shape
    out = _area_apply(_area_e2c, size, h, equi.reshape(b * c, h * w), 6 * size * size)  # (B C, 6 S S)
    return out.view(b, c, 6, size, size).transpose(1, 2).contiguous()


# The torch steps of each conversion (the definition), by the names of their native tables.
_TORCH = {"c2e_bilinear": _c2e_bilinear, "e2c_bilinear": _e2c_bilinear, "c2e_area": _c2e_area,
          "e2c_area": _e2c_area}


# --------------------------------------------------------------------------------------------- public


def _check_work(x: Tensor, n_out: int, n_in: int, mode: str, what: str) -> None:
    """Refuse sizes whose output and working memory cannot be allocated, before any work.

    ``n_out`` / ``n_in``: texels of one output / input channel. The native bilinear kernel needs the output
    only; the torch path also a padded copy of the input and grids (chunked beyond a cache budget); area also
    builds its weights in float64 (about 96 bytes per output and per input texel, the order of what the
    builder holds at its peak).
    """
    planes = x.shape[0] * x.shape[-3 if x.dim() == 4 else 2]
    work = planes * n_out * x.element_size()
    if mode == "area":
        work += planes * n_in * x.element_size() + (n_out + n_in) * 96
    elif not dispatch.use_kernel(x):
        work += planes * n_in * x.element_size() + min(n_out * 16, 1 << 30)
    check_memory(work, what, x.device)



def cube_to_equirect(cube: Tensor, height: int, mode: str = "bilinear") -> Tensor:
    r"""Convert a cube map to an equirect map.

    Output texel ``(i, j)`` looks along ``d(u, v)`` with ``u = (j + 0.5) / 2H``, ``v = (i + 0.5) / H``
    (``docs/conventions.md``); see the module docstring for the modes.

    Args:
        cube: ``(B, 6, C, S, S)`` float cube map (GL face order).
        height: output height ``H >= 1``; the width is ``2H``.
        mode: ``"bilinear"`` or ``"area"``.

    Returns:
        ``(B, C, H, 2H)`` in the input dtype (half types are computed in float32).

    Example:
        >>> cube_to_equirect(torch.ones(1, 6, 3, 16, 16), 8).shape
        torch.Size([1, 3, 8, 16])
    """
    check_cube(cube, "cube")
    check_size(height, "height")
    check_choice(mode, CONVERSION_MODES, "mode")
    if cube.shape[0] == 0:  # an empty batch: a valid, empty result
        return cube.new_zeros(0, cube.shape[2], height, 2 * height)
    x = cube.to(compute_dtype(cube))
    _check_work(x, 2 * height * height, 6 * cube.shape[-1] ** 2, mode,
                f"cube_to_equirect of {tuple(cube.shape)} to height {height} ({mode})")
    return _convert(x, "equirect", mode, height).to(cube.dtype)


def equirect_to_cube(equi: Tensor, face_size: int, mode: str = "bilinear") -> Tensor:
    r"""Convert an equirect map to a cube map (GL face order and orientation).

    Args:
        equi: ``(B, C, H, 2H)`` float equirect map.
        face_size: output face size ``S >= 1``.
        mode: ``"bilinear"`` or ``"area"``.

    Returns:
        ``(B, 6, C, S, S)`` in the input dtype.

    Example:
        >>> equirect_to_cube(torch.ones(2, 3, 16, 32), 8).shape
        torch.Size([2, 6, 3, 8, 8])
    """
    check_equirect(equi, "equi")
    check_size(face_size, "face_size")
    check_choice(mode, CONVERSION_MODES, "mode")
    if equi.shape[0] == 0:  # an empty batch: a valid, empty result
        return equi.new_zeros(0, 6, equi.shape[1], face_size, face_size)
    x = equi.to(compute_dtype(equi))
    _check_work(x, 6 * face_size * face_size, 2 * equi.shape[-2] ** 2, mode,
                f"equirect_to_cube of {tuple(equi.shape)} to face size {face_size} ({mode})")
    return _convert(x, "cube", mode, face_size).to(equi.dtype)


class CubeToEquirect(nn.Module):
    """Module form of :func:`cube_to_equirect`: ``forward(cube (B,6,C,S,S)) -> (B, C, height, 2 height)``.

    Example:
        >>> CubeToEquirect(8, mode="area")(torch.rand(1, 6, 3, 16, 16)).shape
        torch.Size([1, 3, 8, 16])
    """

    def __init__(self, height: int, mode: str = "bilinear") -> None:
        super().__init__()
        self.height = check_size(height, "height")
        self.mode = check_choice(mode, CONVERSION_MODES, "mode")

    def forward(self, cube: Tensor) -> Tensor:
        return cube_to_equirect(cube, self.height, self.mode)


class EquirectToCube(nn.Module):
    """Module form of :func:`equirect_to_cube`: ``forward(equi (B,C,H,2H)) -> (B, 6, C, S, S)``."""

    def __init__(self, face_size: int, mode: str = "bilinear") -> None:
        super().__init__()
        self.face_size = check_size(face_size, "face_size")
        self.mode = check_choice(mode, CONVERSION_MODES, "mode")

    def forward(self, equi: Tensor) -> Tensor:
        return equirect_to_cube(equi, self.face_size, self.mode)
