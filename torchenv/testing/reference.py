"""Exact references for tests and benchmarks (float64, slow by design; not used by the layers).

* closed-form environments: :func:`smooth_env` and the sharp-edged :func:`caps_env`;
* point truth: evaluate them at texel-centre directions (``geometry.equirect_dirs`` / ``cube_dirs``);
* area truth: :func:`equirect_area_truth` / :func:`cube_area_truth`, the solid-angle-weighted mean over each
  texel's footprint by dense stratified supersampling;
* :func:`psnr` over optional bands (row masks) and the band masks used in the benchmark;
* :func:`brute_force_level`: a level of the pole-aware pyramid by direct summation over the sphere.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from torchenv.core._checks import check_equirect
from torchenv.core.geometry import cube_to_dir, equirect_dirs, equirect_texel_solid_angle, uv_to_dir
from torchenv.core.metrics import psnr  # noqa: F401  (the references' measure)
from torchenv.core.mip import level_kappa

__all__ = [
    "smooth_env",
    "caps_env",
    "equirect_area_truth",
    "cube_area_truth",
    "psnr",
    "equirect_bands",
    "brute_force_level",
    "radial_bilinear_reference",
    "cube_bilinear_reference",
]

Env = Callable[[Tensor], Tensor]

# Caps (centre direction, angular radius in degrees, value): on the poles, across the seam (-X), on cube
# edges and corners, and in the open.
_CAPS = (
    ((0.0, 1.0, 0.0), 12.0, 1.0),
    ((0.15, -1.0, 0.1), 9.0, 0.8),
    ((-1.0, 0.1, 0.0), 14.0, 0.6),
    ((1.0, 1.0, 1.0), 10.0, 0.9),
    ((1.0, 0.0, -1.0), 8.0, 0.7),
    ((0.3, 0.2, 1.0), 20.0, 0.5),
    ((-0.5, -0.6, -0.8), 16.0, 0.4),
    ((0.2, 0.8, -0.3), 6.0, 1.0),
)


def smooth_env(d: Tensor) -> Tensor:
    """A smooth environment ``(..., 3)`` of unit directions ``(..., 3)``."""
    x, y, z = d.unbind(-1)
    return torch.stack(
        [
            1 + 0.5 * x + 0.3 * y * y - 0.2 * z * x,
            0.5 + 0.4 * torch.sin(3 * x + 2 * z) * y,
            0.6 + 0.3 * torch.cos(2 * y + x) * z,
        ],
        -1,
    )


def caps_env(d: Tensor) -> Tensor:
    """A sharp-edged environment ``(..., 3)``: spherical caps of constant value on a dark background."""
    out = torch.full(d.shape[:-1], 0.05, dtype=d.dtype, device=d.device)
    for centre, radius, value in _CAPS:
        c = torch.tensor(centre, dtype=d.dtype, device=d.device)
        inside = (d * (c / c.norm())).sum(-1) > math.cos(math.radians(radius))
        out = torch.where(inside, torch.full_like(out, value), out)
    return torch.stack([out, 1 - out, 0.5 * out], -1)


def equirect_area_truth(env: Env, height: int, n: int = 16) -> Tensor:
    """``(1, C, H, 2H)``: each texel the mean of ``env`` over its footprint (``n x n`` equal-area strata)."""
    w = 2 * height
    rows = []
    for i in range(height):
        c0, c1 = math.cos(math.pi * i / height), math.cos(math.pi * (i + 1) / height)
        cz = c0 + (c1 - c0) * (torch.arange(n, dtype=torch.float64) + 0.5) / n
        v = torch.arccos(cz) / math.pi
        u = (torch.arange(w * n, dtype=torch.float64) + 0.5) / (w * n)
        uv = torch.stack(torch.meshgrid(u, v, indexing="xy"), -1)  # (n, W n, 2)
        vals = env(uv_to_dir(uv))  # (n, W n, C)
        rows.append(vals.view(n, w, n, -1).mean((0, 2)))
    return torch.stack(rows).permute(2, 0, 1).unsqueeze(0)


def cube_area_truth(env: Env, size: int, n: int = 16) -> Tensor:
    """``(1, 6, C, S, S)``: each texel the solid-angle-weighted mean of ``env`` over it (``n x n`` strata)."""
    k = size * n
    c = (torch.arange(k, dtype=torch.float64) + 0.5) / k
    ss, tt = torch.meshgrid(c, c, indexing="xy")
    a, b = 2 * ss - 1, 2 * tt - 1
    jac = ((1 + a * a + b * b) ** -1.5).view(size, n, size, n, 1)
    faces = []
    for f in range(6):
        d = cube_to_dir(torch.full_like(ss, f, dtype=torch.long), torch.stack([ss, tt], -1))
        vals = env(d / d.norm(dim=-1, keepdim=True)).view(size, n, size, n, -1)
        faces.append((vals * jac).sum((1, 3)) / jac.sum((1, 3)))
    return torch.stack(faces).permute(0, 3, 1, 2).unsqueeze(0)


def equirect_bands(height: int, band_deg: float = 30.0) -> dict[str, Tensor]:
    """Row/column masks ``(H, 2H)`` of an equirect map: all, the poles (|lat| > 90 - band), the seam columns."""
    lat = 90 - (torch.arange(height, dtype=torch.float64) + 0.5) * 180 / height
    lon = (torch.arange(2 * height, dtype=torch.float64) + 0.5) * 360 / (2 * height)
    pole = (lat.abs() > 90 - band_deg).view(-1, 1).expand(height, 2 * height)
    seam = (
        ((lon - 180).abs() < band_deg / 3).view(1, -1)
        | (lon < band_deg / 3).view(1, -1)
        | (lon > 360 - band_deg / 3).view(1, -1)
    )
    return {
        "all": torch.ones(height, 2 * height, dtype=torch.bool),
        "pole": pole,
        "seam": seam.expand(height, 2 * height),
    }


def radial_bilinear_reference(tex: Tensor, dirs: Tensor) -> Tensor:
    """Bilinear equirect lookup ``(C, N)`` of ``tex (C, H, W)`` along ``dirs (N, 3)``, by explicit index math.

    The same method as :func:`torchenv.core.sampling.radial_sample` (wrapped longitude, taps beyond a pole read
    the row mirrored across it at longitude + 180 degrees), written independently of ``grid_sample``.
    """
    c, h, w = tex.shape
    d = dirs.double() / dirs.double().norm(dim=-1, keepdim=True)
    u = torch.remainder(torch.atan2(d[:, 2], d[:, 0]) / (2 * math.pi), 1.0)
    v = torch.arccos(d[:, 1].clamp(-1, 1)) / math.pi
    out = torch.zeros(c, d.shape[0], dtype=torch.float64)
    for i, j, weight in _bilinear_corners(u * w - 0.5, v * h - 0.5):
        over = (i < 0) | (i >= h)
        i = torch.where(i < 0, -1 - i, torch.where(i >= h, 2 * h - 1 - i, i))
        j = torch.remainder(torch.where(over, j + w // 2, j), w)
        out += tex.double()[:, i, j] * weight
    return out


def _bilinear_corners(x: Tensor, y: Tensor) -> list[tuple[Tensor, Tensor, Tensor]]:
    """The four taps ``(row, column, weight)`` of bilinear filtering at continuous texel coordinates ``x, y``
    (texel k centred at k), rows and columns possibly outside the map."""
    j0, i0 = x.floor().long(), y.floor().long()
    fx, fy = x - j0, y - i0
    return [(i0 + di, j0 + dj, wx * wy) for di, wy in ((0, 1 - fy), (1, fy)) for dj, wx in ((0, 1 - fx), (1, fx))]


_GL = {  # face: (ma axis, ma sign, sc = (axis, sign), tc = (axis, sign))
    0: (0, 1, (2, -1), (1, -1)),
    1: (0, -1, (2, 1), (1, -1)),
    2: (1, 1, (0, 1), (2, 1)),
    3: (1, -1, (0, 1), (2, -1)),
    4: (2, 1, (0, 1), (1, -1)),
    5: (2, -1, (0, -1), (1, -1)),
}


def _gl_face_st(d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    a = d.abs()
    axis = torch.where((a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2]), 0, torch.where(a[:, 1] >= a[:, 2], 1, 2))
    sign = torch.gather(d, 1, axis.view(-1, 1)).squeeze(1) >= 0
    face = axis * 2 + (~sign).long()
    s = torch.empty_like(d[:, 0])
    t = torch.empty_like(s)
    for f, (ax, _, (sa, ss), (ta, ts)) in _GL.items():
        m = face == f
        ma = d[m, ax].abs()
        s[m] = (ss * d[m, sa] / ma + 1) / 2
        t[m] = (ts * d[m, ta] / ma + 1) / 2
    return face, s, t


def _gl_dir(face: int, s: Tensor, t: Tensor) -> Tensor:
    ax, sign, (sa, ss), (ta, ts) = _GL[face]
    d = torch.zeros(s.shape[0], 3, dtype=torch.float64)
    d[:, ax] = sign
    d[:, sa] = ss * (2 * s - 1)
    d[:, ta] = ts * (2 * t - 1)
    return d


def cube_bilinear_reference(cube: Tensor, dirs: Tensor) -> Tensor:
    """Seamless bilinear cube lookup ``(C, N)`` of ``cube (6, C, S, S)`` along ``dirs (N, 3)``.

    The same method as :func:`torchenv.core.sampling.cube_sample`, written independently of it: a tap beyond a
    face edge reads the neighbour texel its extended centre projects into; a tap beyond a corner reads the mean
    of the three corner texels.
    """
    cube = cube.double()
    _, c, n, _ = cube.shape
    d = dirs.double()
    face, s, t = _gl_face_st(d)
    out = torch.zeros(c, d.shape[0], dtype=torch.float64)
    for i, j, weight in _bilinear_corners(s * n - 0.5, t * n - 0.5):
        val = torch.zeros(c, d.shape[0], dtype=torch.float64)
        inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        val[:, inside] = cube[face[inside], :, i[inside], j[inside]].t()
        out_i, out_j = (i < 0) | (i >= n), (j < 0) | (j >= n)
        for k in torch.nonzero(~inside).flatten().tolist():
            f = int(face[k])
            if out_i[k] and out_j[k]:  # corner: the three texels at the cube corner
                ci, cj = int(i[k].clamp(0, n - 1)), int(j[k].clamp(0, n - 1))
                corner = _gl_dir(
                    f,
                    torch.tensor([float(j[k] >= n)], dtype=torch.float64),
                    torch.tensor([float(i[k] >= n)], dtype=torch.float64),
                )[0]
                texels = [cube[f, :, ci, cj]]
                for ax in range(3):
                    if ax == _GL[f][0]:
                        continue
                    # the neighbour across the edge orthogonal to this axis, just inside it
                    p = corner.clone()
                    p[ax] *= 1 + 1e-9
                    p[_GL[f][0]] *= 1 - 1e-6
                    g, gs, gt = _gl_face_st(p.view(1, 3))
                    texels.append(
                        cube[
                            int(g),
                            :,
                            int((gt * n).floor().clamp(0, n - 1)),
                            int((gs * n).floor().clamp(0, n - 1)),
                        ]
                    )
                val[:, k] = torch.stack(texels).mean(0)
            else:
                p = _gl_dir(f, (j[k : k + 1] + 0.5) / n, (i[k : k + 1] + 0.5) / n)
                g, gs, gt = _gl_face_st(p)
                val[:, k] = cube[
                    int(g),
                    :,
                    int((gt * n).floor().clamp(0, n - 1)),
                    int((gs * n).floor().clamp(0, n - 1)),
                ]
        out += val * weight
    return out


# ---- mip pyramids: the exact level, the isotropy of a filtered disc; an exact sphere G-buffer (shading)


def brute_force_level(
    equi: Tensor, k: int, sigma: float = 0.5, rows: Sequence[int] | None = None, chunk: int = 1 << 22
) -> Tensor:
    """Reference (float64, slow by design): level ``k`` of :func:`~torchenv.core.mip.pole_aware_pyramid` by direct
    summation.

    For every level-``k`` texel centre ``c`` and every level-0 texel ``d`` (its centre direction and solid
    angle ``omega``): ``sum_d exp(kappa_k (c . d - 1)) omega(d) L_0(d) / sum_d exp(kappa_k (c . d - 1))
    omega(d)``: ``O(N_k N_0)``, for small maps (tests and the benchmark).

    Args:
        equi: ``(B, C, H, 2H)``, any ``H``.
        k: level, ``>= 0`` (0 returns the map in float64).
        sigma: as in :func:`~torchenv.core.mip.pole_aware_pyramid`.
        rows: only these output rows (all by default), for bigger maps.
        chunk: kernel entries evaluated at a time.

    Returns:
        ``(B, C, h_k, 2 h_k)`` float64, ``h_k = ceil(H / 2^k)`` as the pyramid's levels (``(B, C, len(rows),
        2 h_k)`` with ``rows``).
    """
    equi = check_equirect(equi, "equi").double()
    b, c, height, width = equi.shape
    if k < 0:
        raise ValueError(f"level must be >= 0, got {k}")
    hk = -(-height // 2**k)
    rows = list(range(hk)) if rows is None else list(rows)
    if k == 0:
        return equi[:, :, rows]
    kappa = level_kappa(height, k, sigma)
    src = equirect_dirs(height, equi.device, torch.float64).reshape(-1, 3)
    omega = equirect_texel_solid_angle(height, equi.device).view(-1, 1).expand(height, width).reshape(-1)
    dst = equirect_dirs(hk, equi.device, torch.float64)[rows].reshape(-1, 3)
    vals = equi.reshape(b * c, -1).T  # (N0, B C)
    step = max(1, chunk // src.shape[0])
    out = []
    for s in range(0, dst.shape[0], step):
        d = dst[s : s + step]
        # c . d - 1 in float64: its rounding (~1e-16) is far below the kernel's scale 1 / kappa
        wgt = torch.exp(kappa * (d @ src.T - 1.0)) * omega
        out.append((wgt @ vals) / wgt.sum(-1, keepdim=True))
    return torch.cat(out).T.reshape(b, c, len(rows), 2 * hk)


def disc_maps(height: int, lat_deg: float, radius: float, lons: list[float], ss: int = 4):
    """Maps ``(len(lons), 1, H, 2H)`` of a bright disc (coverage by ``ss x ss`` supersampling) and its centres."""
    colat = math.radians(90 - lat_deg)
    w = 2 * height
    # Only the rows the disc can touch are supersampled.
    r0 = max(0, int((colat - radius) / math.pi * height) - 1)
    r1 = min(height, int((colat + radius) / math.pi * height) + 2)
    u = (torch.arange(w * ss, dtype=torch.float64) + 0.5) / (w * ss)
    v = (torch.arange(r0 * ss, r1 * ss, dtype=torch.float64) + 0.5) / (height * ss)
    d = uv_to_dir(torch.stack(torch.meshgrid(u, v, indexing="xy"), -1))
    maps, centres = [], []
    for lon in lons:
        p = torch.tensor([math.sin(colat) * math.cos(lon), math.cos(colat), math.sin(colat) * math.sin(lon)],
                         dtype=torch.float64)
        m = torch.zeros(height, w, dtype=torch.float64)
        m[r0:r1] = ((d @ p) > math.cos(radius)).double().view(r1 - r0, ss, w, ss).mean((1, 3))
        maps.append(m)
        centres.append(p)
    return torch.stack(maps).unsqueeze(1), torch.stack(centres)


def second_moment(level: torch.Tensor, centres: torch.Tensor) -> float:
    """``sum v omega gamma^2 / sum v omega`` over the texels of ``level`` (``gamma``: angle to the centre)."""
    h = level.shape[-2]
    c = equirect_dirs(h, dtype=torch.float64)
    v = level[:, 0].double() * equirect_texel_solid_angle(h).view(1, -1, 1)
    dots = (c.unsqueeze(0) * centres.view(-1, 1, 1, 3)).sum(-1).clamp(-1, 1)
    crosses = torch.linalg.cross(c.unsqueeze(0).expand(len(centres), -1, -1, -1),
                                 centres.view(-1, 1, 1, 3).expand(-1, h, 2 * h, -1)).norm(dim=-1)
    g = torch.atan2(crosses, dots)
    return float((v * g * g).sum() / v.sum())


def sphere_gbuffer(cam, size: int):
    """Exact G-buffer of the unit sphere seen by a ``torchenv.render.raster.Camera`` (ray-sphere hits, float64).

    Returns normal ``(B, 3, h, w)``, mask ``(B, 1, h, w)``, rays ``(B, h, w, 3)`` and the reflection ``(B, h, w, 3)``.
    """
    rays = cam.rays(size, size).double()
    eye = cam.eye.double().view(-1, 1, 1, 3)
    b = (eye * rays).sum(-1)
    disc = b * b - ((eye * eye).sum(-1) - 1)
    hit = disc > 0
    p = eye + (-b - disc.clamp_min(0).sqrt()).unsqueeze(-1) * rays
    n = torch.where(hit.unsqueeze(-1), p, torch.zeros_like(p))
    r = rays - 2 * (rays * n).sum(-1, keepdim=True) * n  # the mirror reflection R = V - 2 (V . N) N
    return n.permute(0, 3, 1, 2).float(), hit.unsqueeze(1).float(), rays.float(), r


def pinhole_dirs(h: int, w: int, forward, up=(0.0, 1.0, 0.0), fov_deg: float = 90.0) -> Tensor:
    """``(1, h, w, 3)`` unit view directions of a pinhole camera (horizontal field of view ``fov_deg``)."""
    f = torch.tensor(forward, dtype=torch.float64)
    f = f / f.norm()
    r = torch.linalg.cross(f, torch.tensor(up, dtype=torch.float64))
    r = r / r.norm()
    u = torch.linalg.cross(r, f)
    t = math.tan(math.radians(fov_deg) / 2)
    x = ((torch.arange(w, dtype=torch.float64) + 0.5) / w * 2 - 1) * t
    y = (1 - (torch.arange(h, dtype=torch.float64) + 0.5) / h * 2) * t * h / w
    d = f + x.view(1, -1, 1) * r + y.view(-1, 1, 1) * u
    return (d / d.norm(dim=-1, keepdim=True)).unsqueeze(0).float()
