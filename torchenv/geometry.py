"""Geometry: the one implementation of every convention (see ``docs/conventions.md``).

Directions are ``(..., 3)`` tensors ``(x, y, z)`` with +Y up.

* Equirect (radial) maps ``(B, C, H, 2H)``: ``u = atan2(z, x) / 2pi`` wrapped to ``[0, 1)``,
  ``v = acos(y / |d|) / pi``; row 0 is +Y; texel ``(i, j)`` has its centre at ``((j + 0.5) / W, (i + 0.5) / H)``.
* Cube maps ``(B, 6, C, S, S)``: OpenGL face order +X, -X, +Y, -Y, +Z, -Z and the GL spec's sc/tc/ma table;
  ``s = (sc / |ma| + 1) / 2`` indexes columns, ``t = (tc / |ma| + 1) / 2`` rows, texel centres at ``(j + 0.5) / S``.

Degenerate directions (zero length or not finite) are replaced by +Y wherever this module sanitises them; they
then look up the north pole (equirect ``v = 0``) or the centre of the +Y face, and their gradient is zero.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._checks import compute_dtype

__all__ = [
    "FACE_NAMES",
    "sanitize_dirs",
    "dir_to_lonlat",
    "dir_to_uv",
    "uv_to_dir",
    "equirect_uv",
    "equirect_dirs",
    "equirect_texel_solid_angle",
    "dir_to_cube",
    "cube_coords",
    "cube_to_dir",
    "cube_dirs",
    "cube_texel_solid_angle",
]

FACE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")
TWO_PI = 2.0 * math.pi


def sanitize_dirs(d: Tensor) -> tuple[Tensor, Tensor]:
    """Replace zero-length and non-finite directions by +Y.

    Args:
        d: ``(..., 3)`` floating directions.

    Returns:
        ``(d_safe, valid)``: ``d_safe`` has the dtype used for geometry (float32 for half types) and
        ``valid`` is the ``(...)`` boolean mask of directions that were kept.
    """
    d = d.to(compute_dtype(d))
    valid = torch.isfinite(d).all(-1) & ((d * d).sum(-1) > 0)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=d.dtype, device=d.device)
    return torch.where(valid.unsqueeze(-1), d, up), valid


def dir_to_lonlat(d: Tensor) -> tuple[Tensor, Tensor]:
    """Longitude in ``[0, 2pi]`` and colatitude in ``[0, pi]`` of sanitised directions ``(..., 3)``.

    ``lon = atan2(z, x)`` (negative values shifted by 2pi), ``colat = atan2(sqrt(x^2 + z^2), y)`` which equals
    ``acos(y / |d|)`` but has finite gradients at the poles. At the poles (``x = z = 0``) longitude is 0 and its
    gradient is zero; on the seam (``z = +-0, x < 0``) both signed zeros give ``pi``.
    """
    x, y, z = d.unbind(-1)
    r2 = x * x + z * z
    off_axis = r2 > 0
    # Double-where: feed atan2/sqrt harmless values on the axis so no NaN/inf reaches the backward pass.
    xs = torch.where(off_axis, x, torch.ones_like(x))
    zs = torch.where(off_axis, z, torch.zeros_like(z))
    lon = torch.atan2(zs, xs)
    # atan2 gives +-pi on the seam depending on the sign of zero (and ONNX runtimes get signed zeros wrong);
    # shifting negatives by 2pi maps both to pi, so the seam has one longitude.
    lon = torch.where(lon < 0, lon + TWO_PI, lon)
    r = torch.where(off_axis, torch.sqrt(torch.where(off_axis, r2, torch.ones_like(r2))), torch.zeros_like(r2))
    colat = torch.atan2(r, y)
    return lon, colat


def dir_to_uv(d: Tensor) -> Tensor:
    """Equirect coordinates of directions.

    Args:
        d: ``(..., 3)`` directions, any length; zero or non-finite ones give ``(0, 0)``.

    Returns:
        ``(..., 2)`` ``(u, v)`` with ``u`` in ``[0, 1)`` and ``v`` in ``[0, 1]``.

    Example:
        >>> dir_to_uv(torch.tensor([[0.0, 0.0, 1.0]]))
        tensor([[0.2500, 0.5000]])
    """
    d, _ = sanitize_dirs(d)
    lon, colat = dir_to_lonlat(d)
    u = lon / TWO_PI
    u = torch.where(u >= 1, u - 1, u)
    return torch.stack([u, colat / math.pi], -1)


def uv_to_dir(uv: Tensor) -> Tensor:
    """Unit directions ``(..., 3)`` of equirect coordinates ``(..., 2)`` (the inverse of :func:`dir_to_uv`)."""
    lon = uv[..., 0] * TWO_PI
    colat = uv[..., 1] * math.pi
    s = torch.sin(colat)
    return torch.stack([s * torch.cos(lon), torch.cos(colat), s * torch.sin(lon)], -1)


def equirect_uv(
    height: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Texel-centre coordinates ``(height, 2*height, 2)`` of an equirect map."""
    w = 2 * height
    u = (torch.arange(w, device=device, dtype=torch.float64) + 0.5) / w
    v = (torch.arange(height, device=device, dtype=torch.float64) + 0.5) / height
    return torch.stack(torch.meshgrid(u, v, indexing="xy"), -1).to(dtype)


def equirect_dirs(
    height: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Unit directions ``(height, 2*height, 3)`` through the texel centres of an equirect map."""
    return uv_to_dir(equirect_uv(height, device, torch.float64)).to(dtype)


def equirect_texel_solid_angle(
    height: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float64
) -> Tensor:
    """Solid angle ``(height,)`` of one texel in each row: ``(2pi / W) (cos(pi i / H) - cos(pi (i+1) / H))``."""
    edges = torch.cos(torch.arange(height + 1, device=device, dtype=torch.float64) * (math.pi / height))
    return ((edges[:-1] - edges[1:]) * (TWO_PI / (2 * height))).to(dtype)


def dir_to_cube(d: Tensor) -> tuple[Tensor, Tensor]:
    """Cube face and face coordinates of directions (the GL spec's major-axis table).

    ============ ====== ====== ======
    face          ma     sc     tc
    ============ ====== ====== ======
    0 +X          +x     -z     -y
    1 -X          -x     +z     -y
    2 +Y          +y     +x     +z
    3 -Y          -y     +x     -z
    4 +Z          +z     +x     -y
    5 -Z          -z     -x     -y
    ============ ====== ====== ======

    ``s = (sc / |ma| + 1) / 2``, ``t = (tc / |ma| + 1) / 2``. Ties between axes go to x, then y.
    Zero or non-finite directions give the centre of +Y.

    Args:
        d: ``(..., 3)`` directions.

    Returns:
        ``(face, st)``: ``(...)`` int64 face index and ``(..., 2)`` ``(s, t)`` in ``[0, 1]``.

    Example:
        >>> dir_to_cube(torch.tensor([[1.0, 0.5, 0.0]]))
        (tensor([0]), tensor([[0.5000, 0.2500]]))
    """
    face, s, t = cube_coords(sanitize_dirs(d)[0])
    return face, torch.stack([s, t], -1)


def cube_coords(d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(face, s, t)`` of sanitised directions ``(..., 3)``: the body of :func:`dir_to_cube`."""
    x, y, z = d.unbind(-1)
    ax, ay, az = x.abs(), y.abs(), z.abs()
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    pos_x, pos_y, pos_z = x > 0, y > 0, z > 0
    face = torch.where(
        is_x,
        torch.where(pos_x, 0, 1),
        torch.where(is_y, torch.where(pos_y, 2, 3), torch.where(pos_z, 4, 5)),
    )
    half_inv_ma = 0.5 / torch.where(is_x, ax, torch.where(is_y, ay, az))
    sc = torch.where(is_x, torch.where(pos_x, -z, z), torch.where(is_y | pos_z, x, -x))
    tc = torch.where(is_y, torch.where(pos_y, z, -z), -y)
    return face.to(torch.int64), sc * half_inv_ma + 0.5, tc * half_inv_ma + 0.5


def cube_to_dir(face: Tensor, st: Tensor) -> Tensor:
    """Directions ``(..., 3)`` (not normalised: the point on the unit cube) of face coordinates.

    ``st`` may lie outside ``[0, 1]``: the face plane is extended, which is how border texels are found.
    """
    sc = st[..., 0] * 2 - 1
    tc = st[..., 1] * 2 - 1
    one = torch.ones_like(sc)
    f = face.unsqueeze(-1).expand(*face.shape, 3)
    # Rows: +X, -X, +Y, -Y, +Z, -Z; each the inverse of the table in dir_to_cube.
    table = torch.stack(
        [
            torch.stack([one, -tc, -sc], -1),
            torch.stack([-one, -tc, sc], -1),
            torch.stack([sc, one, tc], -1),
            torch.stack([sc, -one, -tc], -1),
            torch.stack([sc, -tc, one], -1),
            torch.stack([-sc, -tc, -one], -1),
        ],
        0,
    )
    return torch.gather(table, 0, f.unsqueeze(0)).squeeze(0)


def cube_dirs(
    face_size: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Unit directions ``(6, S, S, 3)`` through the texel centres of a cube map."""
    c = (torch.arange(face_size, device=device, dtype=torch.float64) + 0.5) / face_size
    st = torch.stack(torch.meshgrid(c, c, indexing="xy"), -1).expand(6, face_size, face_size, 2)
    face = torch.arange(6, device=device).view(6, 1, 1).expand(6, face_size, face_size)
    d = cube_to_dir(face, st)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)


def _cube_area(a: Tensor, b: Tensor) -> Tensor:
    # Solid angle of the face rectangle [0, a] x [0, b] (face coordinates in [-1, 1], unit distance).
    return torch.atan2(a * b, torch.sqrt(a * a + b * b + 1))


def cube_texel_solid_angle(
    face_size: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float64
) -> Tensor:
    """Exact solid angle ``(S, S)`` of each cube-face texel (the same on every face; sums to 4pi/6)."""
    e = torch.linspace(-1.0, 1.0, face_size + 1, device=device, dtype=torch.float64)
    a0, a1 = e[:-1].view(1, -1), e[1:].view(1, -1)
    b0, b1 = e[:-1].view(-1, 1), e[1:].view(-1, 1)
    w = _cube_area(a1, b1) - _cube_area(a0, b1) - _cube_area(a1, b0) + _cube_area(a0, b0)
    return w.to(dtype)
