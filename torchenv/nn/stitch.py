r"""Perspective views stitched back into an equirect panorama: ``PerspectiveToEquirect``.

``N`` pinhole views ``(B, N, C, h, w)`` with OpenCV cameras (``K`` intrinsics in pixels, ``R_wc`` world-to-camera
rotations; the cameras of :mod:`torchenv.nn.perspective`: a direction ``d`` lands on the pixel ``(x, y)`` with
``(x, y, 1) ~ K R_wc d``, pixel centres at integers) become one map ``(B, C, H, 2H)`` and its coverage. For every
texel direction ``d`` (texel centres, ``docs/conventions.md``) and view ``n`` with ``q = K R_wc d``, ``q_z > 0``:

* **Feathered weight**, falling linearly to 0 at the view's border (the outer edges of its border pixels), so
  overlapping views blend without a seam: with ``s = (x + 1/2) / w`` and ``t = (y + 1/2) / h`` in ``[0, 1]``,
  ``w_n(d) = (1 - |2 s - 1|) (1 - |2 t - 1|)``, and 0 outside the view or behind it.
* **Area-correct value**: the view's own mip pyramid (2 x 2 means, ``ceil`` sizes, down to one pixel) sampled
  trilinearly (see the blocks below) at the level of the texel's footprint in view pixels,
  ``lod = log2((pi / H) sqrt(f_x f_y) / c_z^{3/2}) + bias`` with ``c = R_wc d`` (a pixel at ``c`` spans
  ``c_z^{3/2} / sqrt(f_x f_y)`` radians, the square root of its solid angle; ``pi / H`` is the texel's angular
  size, isotropic as in the pole-aware pyramids). Where views are finer than the panorama each texel is then
  the mean of the view pixels in its footprint; where they are coarser (``lod <= 0``), the bilinear lookup.
* **Normalised blend**: ``equi = sum_n w_n v_n / sum_n w_n`` and ``weight = sum_n w_n`` (the coverage, 0 outside
  every view, where ``equi`` is 0). With ``mask`` (1 or True marks an *invalid* pixel) the validity
  ``m = 1 - mask`` is filtered with the values (normalised convolution): ``v_n`` is the pyramid of ``m v``
  divided by that of ``m``, and the weight ``w_n`` times the filtered ``m``; invalid pixels (even NaN ones) never
  reach the output.

The work is done in blocks of ``16 x 16`` texels (fewer for small panoramas). Each block of each view uses one
pair of levels ``l, l + 1``, ``l`` the floor of the smallest level the block can have (from the cap holding it),
and its texels ``frac = clamp(lod - l, 0, 1)``: the trilinear lookup wherever a block's levels lie in
``[l, l + 1]`` (everywhere but thin bands, where the coarser level of the pair is used). Eager calls visit only the
blocks a view can touch (a conservative test of each block's cap against the view's four frustum planes), one
``grid_sample`` per view and level, and scatter-add them; captured graphs (ONNX, ``torch.export``,
``torch.compile``) evaluate every block of every view through one packed atlas of the levels. Both give the same
values (to float rounding).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_float, check_memory, check_number, check_size, compute_dtype
from torchenv.core.geometry import check_rotation

__all__ = ["DEFAULT_STITCH_BIAS", "perspective_to_equirect", "PerspectiveToEquirect"]

DEFAULT_STITCH_BIAS = -0.75
"""Level bias of the views' pyramids (log2 view pixels): see the module docstring."""

_K_TOL = 1e-6  # the third row of K must be (0, 0, 1) and K[1, 0] zero (upper triangular), to this tolerance
_TINY = 1e-12  # blend weights are divided by max(weight, _TINY): no huge gradient where coverage vanishes


# --------------------------------------------------------------------------------------------- checks


def _check_cameras(views: Tensor, k: Tensor, r_wc: Tensor, mask: Tensor | None) -> int:
    """The common batch of ``views (B, N, C, h, w)``, ``K``/``R_wc (B, N, 3, 3)`` and ``mask (B, N, 1, h, w)``."""
    if views.dim() != 5:
        raise ValueError(f"views must be (B, N, C, h, w), got shape {tuple(views.shape)}")
    b, n, c, h, w = views.shape
    if n < 1 or c < 1:
        raise ValueError(f"views must be (B, N, C, h, w) with N >= 1 and C >= 1, got shape {tuple(views.shape)}")
    batches = {"views": b}
    for t, name in ((k, "K"), (r_wc, "R_wc")):
        if t.dim() != 4 or t.shape[1] != n or tuple(t.shape[2:]) != (3, 3):
            raise ValueError(f"{name} must be (B, N, 3, 3) = ({b}, {n}, 3, 3) like the views (or a batch of 1), "
                             f"got shape {tuple(t.shape)}")
        batches[name] = t.shape[0]
    if mask is not None:
        if not isinstance(mask, Tensor) or mask.dim() != 5 or tuple(mask.shape[1:]) != (n, 1, h, w):
            got = tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__
            raise ValueError(f"mask must be (B, N, 1, h, w) = ({b}, {n}, 1, {h}, {w}) like the views (or a batch "
                             f"of 1), got {got}")
        if mask.dtype != torch.bool:
            check_float(mask, "mask")
        batches["mask"] = mask.shape[0]
    for t, name in ((k, "K"), (r_wc, "R_wc"), (mask, "mask")):
        if t is not None and t.device != views.device:
            raise ValueError(f"{name} is on {t.device} but the views are on {views.device}: move them to one device")
    big = {s for s in batches.values() if s != 1}
    if len(big) > 1:
        got = ", ".join(f"{name} {s}" for name, s in batches.items())
        raise ValueError(f"batch sizes must match or be 1 (they broadcast), got {got}")
    if not capturing_graph():
        _check_intrinsics(k)
        if mask is not None and mask.dtype != torch.bool:
            _check_mask(mask)
    check_rotation(r_wc, "R_wc")
    return next(iter(big), 1)


# Entries of K that must be finite numbers, with their names and whether they must also be > 0.
_K_ENTRIES = (((0, 0), "fx", True), ((1, 1), "fy", True), ((0, 2), "cx", False), ((1, 2), "cy", False),
              ((0, 1), "the skew s", False))


def _view(bad: Tensor) -> tuple[int, int]:
    """``(b, n)`` of the first true entry of ``bad (B, N)``: the view an error names."""
    b, n = (int(i) for i in bad.nonzero()[0])
    return b, n


def _check_intrinsics(k: Tensor) -> None:
    """Refuse ``K (B, N, 3, 3)`` that is not finite pinhole intrinsics, naming the first bad view and entry.

    A NaN or infinite entry would make the view's every projection NaN (or every pixel land at infinity), and
    the view would silently contribute nothing.
    """
    if not k.numel():
        return
    kd = k.detach().double()
    last = (kd[..., 2, :] - kd.new_tensor([0.0, 0.0, 1.0])).abs().amax(-1)
    bad = ~((last <= _K_TOL) & (kd[..., 1, 0].abs() <= _K_TOL))  # NaN fails too
    if bool(bad.any()):
        b, n = _view(bad)
        raise ValueError(f"K must be pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: its last row must "
                         f"be (0, 0, 1) and K[1, 0] zero; K[{b}, {n}] (view {n}) is {kd[b, n].tolist()}")
    for (i, j), label, positive in _K_ENTRIES:
        v = kd[..., i, j]
        bad = ~(torch.isfinite(v) & (v > 0)) if positive else ~torch.isfinite(v)
        if bool(bad.any()):
            b, n = _view(bad)
            expected = "a finite number > 0" if positive else "a finite number"
            raise ValueError(f"K must be finite pinhole intrinsics: K[{b}, {n}] (view {n}) has {label} = K[{i}, {j}] "
                             f"= {float(v[b, n]):.6g}, expected {expected}")


def _check_mask(mask: Tensor) -> None:
    """Refuse a float ``mask (B, N, 1, h, w)`` with values outside ``[0, 1]`` (NaN included), naming the view.

    The validity ``1 - mask`` is filtered with the values: one NaN would spread over the view's whole pyramid and
    make its every texel NaN.
    """
    if not mask.numel():
        return
    md = mask.detach()
    bad = ~((md >= 0) & (md <= 1))
    if bool(bad.any()):
        b, n = _view(bad.flatten(2).any(-1))
        values = md[b, n][bad[b, n]]
        raise ValueError(f"mask[{b}, {n}] (view {n}) has {values.numel()} values outside [0, 1] (first: "
                         f"{float(values[0]):.6g}; {int(values.isnan().sum())} NaN): expected values in [0, 1], "
                         f"1 (True) marking an invalid pixel")


# --------------------------------------------------------------------------------------------- view pyramids


def _halve(x: Tensor) -> Tensor:
    """The next mip level: 2 x 2 means (``ceil`` sizes: a last odd row or column is averaged alone)."""
    h, w = x.shape[-2:]
    if h % 2 or w % 2:
        return F.avg_pool2d(x, 2, ceil_mode=True)
    rows = x[..., 0::2, :] + x[..., 1::2, :]  # rows, then columns: the fastest order on the CPU
    return (rows[..., 0::2] + rows[..., 1::2]) * 0.25


def _view_pyramid(x: Tensor) -> list[Tensor]:
    """Mip levels of ``x (V, C, h, w)``: 2 x 2 means, ``ceil`` sizes (pixel ``i`` of level ``l`` covers level-0
    pixels ``[i 2^l, (i + 1) 2^l)``), down to 1 x 1."""
    levels = [x]
    while max(levels[-1].shape[-2:]) > 1:
        levels.append(_halve(levels[-1]))
    return levels


def _view_atlas(levels: list[Tensor]) -> tuple[Tensor, list[tuple[int, int]]]:
    """The levels with a border of one replicated pixel, packed (level 0 at the left, the others in a column
    beside it): ``(V, C, AH, AW)`` and the ``(x0, y0)`` of each level's interior. For captured graphs."""
    padded = [F.pad(t, (1, 1, 1, 1), mode="replicate") for t in levels]
    if len(padded) == 1:
        return padded[0], [(1, 1)]
    h, w = levels[0].shape[-2:]
    wc = padded[1].shape[-1]
    column = torch.cat([F.pad(p, (0, wc - p.shape[-1])) for p in padded[1:]], -2)
    ah = max(h + 2, column.shape[-2])
    atlas = torch.cat([F.pad(padded[0], (0, 0, 0, ah - h - 2)), F.pad(column, (0, 0, 0, ah - column.shape[-2]))],
                      -1)
    origins, y = [(1, 1)], 0
    for p in padded[1:]:
        origins.append((w + 3, y + 1))
        y += p.shape[-2]
    return atlas, origins


def _level_affine(levels: list[Tensor], size: tuple[int, int]) -> list[tuple[float, float, float, float]]:
    """``grid = (ox + kx s, oy + ky t)`` of each level: the view coordinates ``s, t`` in ``[-1, 1]`` (the view's
    outer pixel edges) as ``grid_sample`` coordinates of the level by itself (the identity for power-of-two
    sizes; ``ceil`` sizes reach a little past the view)."""
    h, w = size
    out = []
    for k, t in enumerate(levels):
        ax, ay = w / (2**k * t.shape[-1]), h / (2**k * t.shape[-2])
        out.append((ax - 1, ax, ay - 1, ay))
    return out


# --------------------------------------------------------------------------------------------- panorama tiles


def _tile_size(height: int) -> int:
    return max(4, min(16, height // 32))


@constant_cache(maxsize=16)
def _tiles(height: int, tile: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, ...]:
    """The panorama in ``tile x tile`` blocks (the last row and column of blocks reach past the map: they are
    cropped at the end), row-major.

    Returns ``sin, cos`` of the colatitudes of the block rows ``(nr, tile)``, ``cos, sin`` of the longitudes of
    the block columns ``(nc, tile)``, and for each block ``(nr nc,)``: its row and column of blocks, its centre
    direction ``(nr nc, 3)`` and the chord ``2 sin(rho / 2)`` of a cap of radius ``rho`` around the centre that
    holds every texel direction of the block, ``rho = dtheta / 2 + max(sin theta) dphi / 2`` (half the
    meridian arc, then at most half the parallel's arc, longer than the great circle).
    """
    w = 2 * height
    nr, nc = -(-height // tile), -(-w // tile)
    colat = (torch.arange(nr * tile, dtype=torch.float64) + 0.5) * (math.pi / height)
    lon = (torch.arange(nc * tile, dtype=torch.float64) + 0.5) * (math.pi / height)
    th0 = torch.arange(nr, dtype=torch.float64) * (tile * math.pi / height)
    th1 = (th0 + tile * math.pi / height).clamp(max=math.pi)
    ph0 = torch.arange(nc, dtype=torch.float64) * (tile * math.pi / height)
    ph1 = (ph0 + tile * math.pi / height).clamp(max=2 * math.pi)
    thm, phm = (th0 + th1) / 2, (ph0 + ph1) / 2
    equator = (th0 <= math.pi / 2) & (th1 >= math.pi / 2)
    smax = torch.where(equator, torch.ones_like(th0), torch.maximum(th0.sin(), th1.sin()))
    rho = ((th1 - th0) / 2).view(-1, 1) + smax.view(-1, 1) * ((ph1 - ph0) / 2).view(1, -1)
    chord = 2 * torch.sin(rho.clamp(max=math.pi) / 2) + 1e-4  # slack: the test runs in the compute dtype
    centre = torch.stack([thm.sin().view(-1, 1) * phm.cos().view(1, -1), thm.cos().view(-1, 1).expand(-1, nc),
                          thm.sin().view(-1, 1) * phm.sin().view(1, -1)], -1)
    br, bc = torch.meshgrid(torch.arange(nr), torch.arange(nc), indexing="ij")
    f = [t.view(-1, tile).to(device, dtype) for t in (colat.sin(), colat.cos(), lon.cos(), lon.sin())]
    return (*f, br.reshape(-1).to(device), bc.reshape(-1).to(device), centre.reshape(-1, 3).to(device, dtype),
            rho.reshape(-1).to(device, dtype), chord.reshape(-1).to(device, dtype))


def _frustum_normals(m: Tensor) -> Tensor:
    """Inward unit normals ``(V, 4, 3)`` of the planes bounding each view, ``-1 <= s, t <= 1`` for
    ``(s z, t z, z) = m d``."""
    r0, r1, r2 = m[:, 0], m[:, 1], m[:, 2]
    n = torch.stack([r2 + r0, r2 - r0, r2 + r1, r2 - r1], 1)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def _stitch(levels: list[Tensor], size: tuple[int, int], m: Tensor, lod0: Tensor, batch: int, n: int,
            height: int, masked: bool, channels: int, finite: bool) -> tuple[Tensor, Tensor]:
    """Sums ``sum_n w_n v_n`` ``(B, C, H, 2H)`` and ``sum_n w_n`` ``(B, 1, H, 2H)`` over the views.

    The work is done per block of the panorama (``tile x tile`` texels) and view: eagerly only for the blocks the
    view can touch (a conservative test), grouped by view and level and scatter-added; in captured graphs for
    every block of every view through one packed atlas, and summed. Each block uses one pair of levels
    ``l, l + 1``, ``l`` the floor of a lower bound of its levels (from the cap around it); its texels take
    ``frac = clamp(lod - l, 0, 1)``: the trilinear lookup wherever the block's levels lie in ``[l, l + 1]``.
    """
    device, dtype = m.device, m.dtype
    v, nl, w = m.shape[0], len(levels), 2 * height
    tile = _tile_size(height)
    st, ct, cp, sp, br, bc, centre, rho, chord = _tiles(height, tile, device, dtype)
    nr, nc = st.shape[0], cp.shape[0]
    forward = m[:, 2].detach()  # R_wc's third row: the camera axis (unit)
    dense = capturing_graph()
    if dense:
        view = torch.arange(v, device=device).repeat_interleave(nr * nc)
        block = torch.arange(nr * nc, device=device).repeat(v)
    else:
        hits = ((_frustum_normals(m.detach()) @ centre.t()) >= -chord).all(1)  # (V, blocks): misses no texel
        view, block = torch.nonzero(hits, as_tuple=True)
    with torch.no_grad():
        # The largest z = forward . d over the block's cap gives its smallest level: the floor of it, per block.
        zc = (forward[view] * centre[block]).sum(-1).clamp(-1, 1)
        zmax = torch.cos((torch.acos(zc) - rho[block]).clamp_min(0))
        low = lod0.detach()[view] - 1.5 * torch.log2(zmax.clamp_min(1e-30))
        l0 = low.clamp(0, nl - 1).floor().long()
        if not dense:  # group the blocks by view and level (a stable order: blocks stay row-major within)
            order = torch.argsort(view * nl + l0, stable=True)
            view, block, l0 = view[order], block[order], l0[order]
    mh = m[view]  # (NH, 3, 3)
    # q = (s z, t z, z) = m d with d = (sin th cos ph, cos th, sin th sin ph): separable in rows and columns,
    # planar (NH, 3, tile, tile).
    r, c = br[block], bc[block]
    a = mh[:, :, 0].view(-1, 3, 1, 1) * cp[c].view(-1, 1, 1, tile) \
        + mh[:, :, 2].view(-1, 3, 1, 1) * sp[c].view(-1, 1, 1, tile)  # (NH, 3, 1, tile)
    b = mh[:, :, 1].view(-1, 3, 1, 1) * ct[r].view(-1, 1, tile, 1)  # (NH, 3, tile, 1)
    q = torch.addcmul(b, st[r].view(-1, 1, tile, 1), a)
    z = q[:, 2]
    front = z > 0
    rz = torch.where(front, z, torch.ones_like(z)).reciprocal()
    s_, t_ = q[:, 0] * rz, q[:, 1] * rz  # the view coordinates
    feather = (1 - s_.abs()).clamp_min(0) * (1 - t_.abs()).clamp_min(0)
    feather = torch.where(front, feather, torch.zeros_like(z))  # (NH, tile, tile)
    xy = torch.stack([s_, t_], -1)  # the grid's layout
    # The texel's footprint in view pixels grows as 1 / z^{3/2}.
    lod = torch.add(lod0[view].view(-1, 1, 1), torch.log2(rz), alpha=1.5)
    frac = (lod - l0.to(dtype).view(-1, 1, 1)).clamp(0, 1).unsqueeze(1)
    if dense:
        samples = _atlas_samples(levels, size, l0, xy, v, tile)
        val = torch.lerp(samples[0], samples[1], frac) if nl > 1 else samples[0]
        num, wgt = _weigh(val, feather, masked, finite)
        num = num.reshape(batch, n, nr * nc, channels, tile, tile).sum(1)
        den = wgt.reshape(batch, n, nr * nc, 1, tile, tile).sum(1)
    else:
        affine = _level_affine(levels, size)
        cv = levels[0].shape[1]
        keys = (view * nl + l0).tolist()
        slot = (view // n) * (nr * nc) + block
        num = torch.zeros(batch * nr * nc, channels, tile, tile, dtype=dtype, device=device)
        den = torch.zeros(batch * nr * nc, 1, tile, tile, dtype=dtype, device=device)
        start = 0
        while start < len(keys):  # one segment per (view, level) pair
            stop = start + 1
            while stop < len(keys) and keys[stop] == keys[start]:
                stop += 1
            k, lv = divmod(keys[start], nl)
            g = xy[start:stop].view(1, -1, tile, 2)
            out = []
            for lw in (lv, min(lv + 1, nl - 1)):
                ox, kx, oy, ky = affine[lw]
                gl = g if (ox, kx, oy, ky) == (0.0, 1.0, 0.0, 1.0) else \
                    g * g.new_tensor([kx, ky]) + g.new_tensor([ox, oy])
                out.append(F.grid_sample(levels[lw][k : k + 1], gl, mode="bilinear", padding_mode="border",
                                         align_corners=False).view(cv, stop - start, tile, tile).transpose(0, 1))
            val = torch.lerp(out[0], out[1], frac[start:stop]) if lv + 1 < nl else out[0]
            part, wgt = _weigh(val, feather[start:stop], masked, finite)
            num.index_add_(0, slot[start:stop], part)  # in place: out of place would copy the sums per segment
            den.index_add_(0, slot[start:stop], wgt)
            start = stop
        num, den = num.view(batch, nr * nc, channels, tile, tile), den.view(batch, nr * nc, 1, tile, tile)

    def image(t: Tensor) -> Tensor:  # blocks (B, nr nc, C, tile, tile) -> (B, C, H, 2H)
        t = t.reshape(batch, nr, nc, -1, tile, tile).permute(0, 3, 1, 4, 2, 5)
        return t.reshape(batch, -1, nr * tile, nc * tile)[..., :height, :w]

    return image(num), image(den)


def _weigh(val: Tensor, feather: Tensor, masked: bool, finite: bool) -> tuple[Tensor, Tensor]:
    """``(w v, w)``, ``(NH, C, tile, tile)`` and ``(NH, 1, tile, tile)``, of lookups ``val (NH, C', tile, tile)``."""
    wgt = feather.unsqueeze(1)
    if masked:  # the last channel is the filtered validity m: sum w (m v) / sum w m
        num = wgt * val[:, :-1]
        wgt = wgt * val[:, -1:].clamp_min(0)
    else:
        num = wgt * val
    if not finite:  # a non-finite view pixel reaches only the texels that weigh it
        num = torch.where(wgt > 0, num, torch.zeros((), dtype=num.dtype, device=num.device))
    return num, wgt


def _atlas_samples(levels: list[Tensor], size: tuple[int, int], l0: Tensor, xy: Tensor, v: int, tile: int
                   ) -> list[Tensor]:
    """The lookups ``(NH, C', tile, tile)`` at levels ``l0`` and ``l0 + 1`` (per block) of every block of every
    view, through the packed atlas: two ``grid_sample`` calls (captured graphs)."""
    atlas, origins = _view_atlas(levels)
    cv, (ah, aw) = atlas.shape[1], atlas.shape[-2:]
    h, w = size
    table = []
    for k, (x0, y0) in enumerate(origins):
        hx, hy = w / 2 / 2**k, h / 2 / 2**k  # level k: level-0 pixel edges / 2^k
        table.append(((x0 + hx) * (2.0 / aw) - 1, (y0 + hy) * (2.0 / ah) - 1, hx * (2.0 / aw), hy * (2.0 / ah)))
    table = torch.tensor(table, dtype=xy.dtype, device=xy.device)  # (L, 4)
    out = []
    for lv in (l0, (l0 + 1).clamp(max=len(levels) - 1)):
        p = table[lv]  # (NH, 4)
        grid = torch.addcmul(p[:, :2].reshape(-1, 1, 1, 2), p[:, 2:].reshape(-1, 1, 1, 2), xy)
        s = F.grid_sample(atlas, grid.view(v, -1, tile, 2), mode="bilinear", padding_mode="border",
                          align_corners=False)  # (V, C', blocks tile, tile)
        out.append(s.view(v, cv, -1, tile, tile).transpose(1, 2).reshape(-1, cv, tile, tile))
    return out


# --------------------------------------------------------------------------------------------- stitching


def perspective_to_equirect(views: Tensor, K: Tensor, R_wc: Tensor, height: int, mask: Tensor | None = None,
                            bias: float = DEFAULT_STITCH_BIAS) -> tuple[Tensor, Tensor]:
    r"""Stitch pinhole views into an equirect panorama: feathered, area-correct, normalised (module docstring).

    ``equi = sum_n w_n v_n / sum_n w_n`` over the views that see each texel and ``weight = sum_n w_n``, with
    ``w_n`` the feathered weight (1 at a view's centre, 0 at its border) and ``v_n`` the view's mip pyramid at
    the texel's footprint (the mean of the view pixels inside it when views are finer than the panorama).

    Args:
        views: ``(B, N, C, h, w)`` images.
        K: ``(B, N, 3, 3)`` intrinsics in pixels ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, every entry finite,
            ``fx, fy > 0``.
        R_wc: ``(B, N, 3, 3)`` world-to-camera rotations (OpenCV: rows right, down, forward in the world).
        height: ``H`` of the panorama ``(H, 2H)``.
        mask: optional ``(B, N, 1, h, w)``, bool or float in ``[0, 1]``: 1 (True) marks an invalid view pixel.
        bias: added to the views' level of detail.

    The batch of ``views``, ``K``, ``R_wc`` and ``mask`` may be 1 on any of them (it broadcasts); ``N`` must
    match.

    Returns:
        ``(equi (B, C, H, 2H), weight (B, 1, H, 2H))`` in the views' dtype; ``equi`` is 0 where ``weight`` is 0.

    Example:
        >>> from torchenv.nn.perspective import equirect_to_perspective, perspective_cameras
        >>> env = torch.rand(1, 3, 32, 64)
        >>> rot = (torch.tensor([0.0, 90.0, 180.0, 270.0]), torch.zeros(4), torch.zeros(4))
        >>> views = equirect_to_perspective(env, rot, 100.0, (32, 32))
        >>> K, R_wc = perspective_cameras(rot, 100.0, (32, 32))
        >>> equi, weight = perspective_to_equirect(views[None], K[None], R_wc[None], 32)
        >>> equi.shape, weight.shape
        (torch.Size([1, 3, 32, 64]), torch.Size([1, 1, 32, 64]))
    """
    views = check_float(views, "views")
    K, R_wc = check_float(K, "K"), check_float(R_wc, "R_wc")
    height = check_size(height, "height")
    bias = check_number(bias, "bias")
    b = _check_cameras(views, K, R_wc, mask)
    _, n, c, h, w = views.shape
    dtype = compute_dtype(views)
    check_memory(b * n * (c + 2) * (2 * h * w + 24 * height * height) * 8,
                 f"stitching {n} views of {h} x {w} into a {height} x {2 * height} panorama (batch {b})",
                 views.device)
    out_dtype = views.dtype
    if b == 0:
        z = views.new_zeros(0, c, height, 2 * height)
        return z, views.new_zeros(0, 1, height, 2 * height)
    x = views.to(dtype).expand(b, -1, -1, -1, -1).reshape(b * n, c, h, w)
    masked = mask is not None
    if masked:
        valid = (~mask) if mask.dtype == torch.bool else (1 - mask.to(dtype)).clamp(0, 1)
        valid = valid.to(dtype).expand(b, -1, -1, -1, -1).reshape(b * n, 1, h, w)
        x = torch.cat([torch.where(valid > 0, x * valid, torch.zeros((), dtype=dtype, device=x.device)), valid], 1)
    levels = _view_pyramid(x)
    k = K.to(dtype).expand(b, -1, -1, -1).reshape(b * n, 3, 3)
    r = R_wc.to(dtype).expand(b, -1, -1, -1).reshape(b * n, 3, 3)
    # (s z, t z, z) = A K R_wc d: s, t the view coordinates in [-1, 1] between its outer pixel edges.
    to_st = torch.tensor([[2.0 / w, 0.0, 1.0 / w - 1.0], [0.0, 2.0 / h, 1.0 / h - 1.0], [0.0, 0.0, 1.0]],
                         dtype=dtype, device=x.device)
    m = to_st @ k @ r
    lod0 = 0.5 * torch.log2(k[:, 0, 0] * k[:, 1, 1]) + (math.log2(math.pi / height) + bias)
    # The coarsest level is the mean of every pixel: finite exactly when they all are (or conservatively not).
    finite = not capturing_graph() and bool(torch.isfinite(levels[-1]).all())
    num, den = _stitch(levels, (h, w), m, lod0, b, n, height, masked, c, finite)
    equi = num / den.clamp_min(_TINY)
    return equi.to(out_dtype), den.to(out_dtype)


class PerspectiveToEquirect(nn.Module):
    """Module form of :func:`perspective_to_equirect`: ``forward(views, K, R_wc, mask=None) -> (equi, weight)``.

    Example:
        >>> p2e = PerspectiveToEquirect(16)
        >>> K = torch.tensor([[[[8.0, 0, 7.5], [0, 8, 7.5], [0, 0, 1]]]])
        >>> equi, weight = p2e(torch.rand(1, 1, 3, 16, 16), K, torch.eye(3).expand(1, 1, 3, 3))
        >>> equi.shape, bool(weight.max() > 0.5)
        (torch.Size([1, 3, 16, 32]), True)
    """

    def __init__(self, height: int, bias: float = DEFAULT_STITCH_BIAS) -> None:
        super().__init__()
        self.height = check_size(height, "height")
        self.bias = check_number(bias, "bias")

    def forward(self, views: Tensor, K: Tensor, R_wc: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        return perspective_to_equirect(views, K, R_wc, self.height, mask, self.bias)

    def extra_repr(self) -> str:
        return f"height={self.height}, bias={self.bias}"
