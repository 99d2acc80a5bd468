"""The embedded default environment: a procedural HDR scene defined in closed form on the sphere.

``sky(d)`` is a function of direction, so it can be baked into any map (the demo's cube map, a test's reference
equirect) and evaluated exactly wherever a test needs the truth. The scene: a sky gradient, a sun (HDR, about
2000x the sky), a horizon haze, a checkered ground plane that recedes to the horizon, and a few tall dark towers
with lit windows, so that conversions, mips and reflections all have something to show.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchenv.core._checks import check_float, check_memory, check_size
from torchenv.core.geometry import components, cube_to_dir, sanitize_dirs

__all__ = ["DEFAULT_ENV", "SUN_DIRECTION", "sky", "default_cube_map"]

DEFAULT_ENV = "@default"  # the name by which files and the command line ask for this environment

SUN_DIRECTION = (0.4, 0.45, 0.8)  # up and ahead of +Z, off the seam and the poles
_SUN_RADIUS = math.radians(1.5)
# Towers: (azimuth of centre in degrees from +X toward +Z, half width in degrees, top elevation in degrees)
_TOWERS = ((20.0, 4.0, 35.0), (60.0, 2.5, 22.0), (150.0, 6.0, 28.0), (215.0, 3.0, 48.0), (300.0, 5.0, 18.0))


def _smoothstep(e0: float, e1: float, x: Tensor) -> Tensor:
    t = ((x - e0) / (e1 - e0)).clamp(0, 1)
    return t * t * (3 - 2 * t)


def sky(dirs: Tensor) -> Tensor:
    """Radiance ``(..., 3)`` (linear RGB, HDR) of the default scene along directions ``(..., 3)``.

    Zero or non-finite directions give the zenith's radiance. Computed in the input's float dtype (use float64
    for references).

    Example:
        >>> sky(torch.tensor([[0.0, 1.0, 0.0]])).shape
        torch.Size([1, 3])
    """
    check_float(dirs, "dirs")
    d, _ = sanitize_dirs(dirs)
    d = d / d.norm(dim=-1, keepdim=True)
    x, y, z = components(d)  # contiguous: strided elementwise kernels are several times slower
    rgb = lambda r, g, b: torch.tensor([r, g, b], dtype=d.dtype, device=d.device)  # noqa: E731
    up = y.clamp(min=0).unsqueeze(-1)
    sky_col = rgb(0.9, 1.0, 1.15) * (1 - up) ** 3 + rgb(0.15, 0.35, 0.9) * (1 - (1 - up) ** 3)
    sun = torch.tensor(SUN_DIRECTION, dtype=d.dtype, device=d.device)
    cos_sun = (d * (sun / sun.norm())).sum(-1)
    ang = torch.acos(cos_sun.clamp(-1, 1))
    disc = 1 - _smoothstep(_SUN_RADIUS * 0.9, _SUN_RADIUS * 1.1, ang)
    glow = torch.exp(-ang / 0.08) * 4 + torch.exp(-ang / 0.5) * 0.6
    sky_col = (
        sky_col + (rgb(2000.0, 1800.0, 1500.0) * disc.unsqueeze(-1)) + rgb(1.0, 0.8, 0.5) * glow.unsqueeze(-1)
    )
    # Towers above the horizon: dark with a grid of lit windows.
    az = torch.remainder(torch.rad2deg(torch.atan2(z, x)), 360.0)
    el = torch.rad2deg(torch.asin(y.clamp(-1, 1)))
    tower = torch.zeros_like(x)
    windows = torch.zeros_like(x)
    for centre, half, top in _TOWERS:
        da = torch.remainder(az - centre + 180.0, 360.0) - 180.0
        inside = (da.abs() < half) & (el > -0.5) & (el < top)
        tower = torch.where(inside, torch.ones_like(x), tower)
        lit = (torch.remainder(da * 3.0, 2.0) < 0.8) & (torch.remainder(el * 2.0, 3.0) < 1.2) & inside
        windows = torch.where(lit & (el > 1.0), torch.ones_like(x), windows)
    tower_col = rgb(0.04, 0.04, 0.05) + rgb(3.0, 2.2, 1.2) * windows.unsqueeze(-1)
    above = torch.where(tower.unsqueeze(-1) > 0, tower_col, sky_col)
    # Ground: a checkered plane one unit below the eye, hazed toward the horizon.
    down = (-y).clamp(min=1e-6)
    gx, gz = x / down, z / down
    check = (torch.floor(gx) + torch.floor(gz)) % 2
    ground = torch.where(check.unsqueeze(-1) > 0, rgb(0.35, 0.3, 0.25), rgb(0.08, 0.12, 0.06))
    haze = torch.exp(-(-y).clamp(min=0) * 12).unsqueeze(-1)
    ground = ground * (1 - haze) + rgb(0.6, 0.65, 0.7) * haze
    return torch.where((y < 0).unsqueeze(-1), ground, above)


def default_cube_map(
    face_size: int = 256,
    supersample: int = 1,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Bake :func:`sky` into a cube map ``(1, 6, 3, S, S)`` (GL face order), computed in ``dtype``.

    Each texel is the mean of ``supersample^2`` stratified samples (1: the texel centre). About 1.5 s for
    6 x 1024^2 in float32 on 2 cores; point sampling aliases only at the scene's hard edges (checker squares,
    windows, the sun's rim), which the mip pyramids and the reflections' levels of detail filter.

    Example:
        >>> default_cube_map(8).shape
        torch.Size([1, 6, 3, 8, 8])
    """
    check_size(face_size, "face_size")
    check_size(supersample, "supersample")
    s, k = face_size, supersample
    # The map, plus one face of supersampled directions and sky() temporaries (about 12 planes) at a time.
    elem = torch.empty(0, dtype=dtype).element_size()
    check_memory((18 * s * s + 12 * 3 * (s * k) ** 2) * elem, f"default_cube_map({s}, supersample={k})", device)
    c = (torch.arange(s * k, device=device, dtype=dtype) + 0.5) / (s * k)
    st = torch.stack(torch.meshgrid(c, c, indexing="xy"), -1)
    out = torch.empty(1, 6, 3, s, s, device=device, dtype=dtype)
    for f in range(6):  # a face at a time keeps the temporaries of sky() small
        d = cube_to_dir(torch.full((s * k, s * k), f, dtype=torch.long, device=device), st)
        out[0, f] = sky(d).view(s, k, s, k, 3).mean((1, 3)).permute(2, 0, 1)
    return out
