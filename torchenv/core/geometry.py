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

from torchenv._runtime import capturing_graph
from torchenv.core._checks import check_float, check_memory, compute_dtype

__all__ = [
    "rotation_from_angles",
    "rotation_tolerance",
    "check_rotation",
    "FACE_NAMES",
    "unit_planes",
    "sanitize_dirs",
    "normalize",
    "components",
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


def unit_planes(d: Tensor) -> tuple[tuple[Tensor, Tensor, Tensor], Tensor]:
    """Unit directions as three contiguous planes ``x, y, z`` of shape ``(...)``, and the validity mask.

    The one normalisation of the package. Valid means finite and non-zero, at any scale: each vector is
    divided by its largest component before its length is taken, so subnormal (``1e-40``) and huge
    (``1e38``) vectors give the unit vector of their direction instead of under- or overflowing. Invalid
    vectors become +Y. Bad components are replaced before any arithmetic, so gradients are finite everywhere
    (zero for invalid vectors). Planes rather than a ``(..., 3)`` tensor: reductions over a trailing axis of 3
    are several times slower on CPU than plane arithmetic.
    """
    x, y, z = components(d.to(compute_dtype(d)))
    m = torch.maximum(torch.maximum(x.abs(), y.abs()), z.abs())
    valid = (m > 0) & (m < math.inf)  # NaN fails both (maximum propagates it), zero vectors the first
    one = torch.ones_like(m)
    # Divide (1 / m overflows for subnormal m). The unit vector does not depend on m: no gradient through it.
    m = torch.where(valid, m, one).detach()
    x = torch.where(valid, x, torch.zeros_like(x)) / m
    y = torch.where(valid, y, one) / m
    z = torch.where(valid, z, torch.zeros_like(z)) / m
    n = torch.sqrt(torch.addcmul(torch.addcmul(x * x, y, y), z, z))  # in [1, sqrt(3)] after the scaling
    return (x / n, y / n, z / n), valid


def sanitize_dirs(d: Tensor) -> tuple[Tensor, Tensor]:
    """Unit directions ``(..., 3)``; zero-length and non-finite directions replaced by +Y.

    Any finite non-zero vector counts, at any scale (see :func:`unit_planes`).

    Args:
        d: ``(..., 3)`` floating directions.

    Returns:
        ``(d_safe, valid)``: unit ``d_safe`` in the dtype used for geometry (float32 for half types) and
        the ``(...)`` boolean mask of directions that were kept.
    """
    (x, y, z), valid = unit_planes(d)
    return torch.stack([x, y, z], -1), valid


def normalize(x: Tensor) -> tuple[Tensor, Tensor]:
    """Unit vectors ``(..., 3)``, the zero vector for zero-length and non-finite ones, and the validity mask.

    :func:`unit_planes` (any scale, finite gradients) with 0 rather than +Y for invalid vectors: for normals and
    other vectors where "no direction" must stay visible (a zero normal shades as see-through, a zero-area face
    has no normal) instead of becoming a direction.

    Args:
        x: ``(..., 3)`` floating vectors.

    Returns:
        ``(unit, valid)``: ``unit`` in the dtype used for geometry (float32 for half types) and the ``(...)``
        boolean mask of the finite non-zero vectors.

    Example:
        >>> normalize(torch.tensor([[0.0, 3.0, 4.0], [0.0, 0.0, 0.0]]))
        (tensor([[0.0000, 0.6000, 0.8000],
                [0.0000, 0.0000, 0.0000]]), tensor([ True, False]))
    """
    u, valid = sanitize_dirs(x)
    return torch.where(valid.unsqueeze(-1), u, torch.zeros_like(u)), valid


def components(d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Contiguous ``x, y, z`` of ``(..., 3)``: elementwise kernels on strided views run several times slower."""
    # A non-negative dim: the legacy ONNX exporter writes movedim(-1, 0) as an invalid Transpose perm (-1, ...).
    return d.movedim(d.dim() - 1, 0).contiguous().unbind(0)


def dir_to_lonlat(d: Tensor, from_minus_x: bool = False) -> tuple[Tensor, Tensor]:
    """Longitude in ``[0, 2pi]`` and colatitude in ``[0, pi]`` of directions ``(..., 3)`` of any length.

    ``lon = atan2(-z, -x) + pi`` (which is ``atan2(z, x)`` wrapped to ``[0, 2pi]`` with no branch: on the seam
    ``z = +-0, x < 0`` both signed zeros give ``pi``; ``2pi`` can occur for ``z = -0, x > 0`` and means 0),
    ``colat = atan2(sqrt(x^2 + z^2), y)``, which equals ``acos(y / |d|)`` without its infinite slope at the poles.
    At the poles longitude is 0. Invalid directions give ``(0, 0)``, the +Y pole: zero or non-finite ones.
    Any finite non-zero vector is valid, at any scale (subnormal or near the largest float). Gradients are finite
    everywhere: zero at the poles (for longitude) and for zero or non-finite directions.

    ``from_minus_x=True`` returns ``lon - pi`` (in ``[-pi, pi]``) without rounding it through the addition, for
    callers that fold the offset into later arithmetic (float32 samplers keep a few more bits of position).
    """
    d = d.to(compute_dtype(d))
    x, y, z = components(d)
    # Validity at any scale: the largest component is finite and non-zero (NaN propagates through maximum).
    m = torch.maximum(torch.maximum(x.abs(), y.abs()), z.abs())
    valid = (m > 0) & (m < math.inf)
    onnx = torch.onnx.is_in_onnx_export()
    safe = onnx or (torch.is_grad_enabled() and d.requires_grad)
    # Scale by the largest component: tiny and huge vectors neither under- nor overflow below. Divided (1 / m
    # overflows for subnormal m); m is detached, as the angles do not depend on it.
    one = torch.ones_like(m)
    m = torch.where(valid, m, one).detach()
    x, y, z = x / m, y / m, z / m
    if safe:
        # Double-where: feed atan2/sqrt harmless values on the axis and for bad input, so no NaN/inf reaches
        # the backward pass (and exported graphs see no NaN).
        x = torch.where(valid, x, torch.zeros_like(x))
        z = torch.where(valid, z, torch.zeros_like(z))
        y = torch.where(valid, y, one)
        # Off the y axis, (x, z) scaled by their larger magnitude h as well: atan2's backward takes
        # 1 / (x^2 + z^2), which overflows near the poles (z = 1e-20 next to y = 1) unless that sum is >= 1.
        h = torch.maximum(x.abs(), z.abs()).detach()
        off = h > 0
        h = torch.where(off, h, one)
        x = torch.where(off, x / h, one)
        z = torch.where(off, z / h, torch.zeros_like(z))
        r = torch.where(off, h * torch.sqrt(torch.addcmul(x * x, z, z)), torch.zeros_like(h))
        y = torch.where(off | (y != 0), y, one)
    else:
        r = torch.hypot(x, z)  # no underflow of x^2 + z^2 for a tiny (x, z) beside y
    nx, nz = -x, -z
    if onnx:
        # ONNX exports atan2(y, x) as Atan(y / x) plus quadrant fixes chosen by comparisons, which cannot see
        # the sign of a zero: atan2(y, -0) would come out as -atan2(y, +0). Make every zero x a +0.
        nx = torch.where(nx == 0, torch.zeros_like(nx), nx)
    lon = torch.atan2(nz, nx)
    if not from_minus_x:
        lon = lon + math.pi
    colat = torch.atan2(r, y)
    if onnx:
        # r >= 0, so colat is in [0, pi]; the exported atan2 gives -pi at the south pole (r = +0, y < 0) and
        # -pi/2 on the equator with y = -0, i.e. the right value up to sign.
        colat = colat.abs()
    if not safe:
        # The same values as the safe branch: longitude 0 on the axis (atan2 of signed zeros could give pi),
        # and the +Y pole for bad input (atan2(0, -0) is pi: a -0 zero vector must not pick -Y).
        lon = torch.where(valid & (r > 0), lon, -math.pi if from_minus_x else 0.0)
        colat = torch.where(valid, colat, 0.0)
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
    check_memory(2 * height * height * 2 * 16, f"equirect coordinates of height {height}", device)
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
    x, y, z = components(d)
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


# cube_to_dir tables: d = origin[f] + sc * s_axis[f] + tc * t_axis[f] (rows +X, -X, +Y, -Y, +Z, -Z), the inverse
# of the table in dir_to_cube.
_FACE_ORIGIN = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
_FACE_S_AXIS = ((0, 0, -1), (0, 0, 1), (1, 0, 0), (1, 0, 0), (1, 0, 0), (-1, 0, 0))
_FACE_T_AXIS = ((0, -1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (0, -1, 0), (0, -1, 0))


def cube_to_dir(face: Tensor, st: Tensor) -> Tensor:
    """Directions ``(..., 3)`` (not normalised: the point on the unit cube) of face coordinates.

    ``st`` may lie outside ``[0, 1]``: the face plane is extended, which is how border texels are found.
    """

    def table(rows):
        return torch.tensor(rows, dtype=st.dtype, device=st.device)[face]

    sc = st[..., 0:1] * 2 - 1
    tc = st[..., 1:2] * 2 - 1
    return table(_FACE_ORIGIN) + sc * table(_FACE_S_AXIS) + tc * table(_FACE_T_AXIS)


def cube_dirs(
    face_size: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Unit directions ``(6, S, S, 3)`` through the texel centres of a cube map."""
    check_memory(6 * face_size * face_size * 3 * 8 * 4, f"cube directions of face size {face_size}", device)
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


def rotation_from_angles(yaw: Tensor, pitch: Tensor, roll: Tensor) -> Tensor:
    r"""Rotations ``R = R_Y(yaw) R_Z(pitch) R_X(roll)`` ``(B, 3, 3)`` of angles in degrees ``(B,)``.

    Yaw turns a panorama about +Y, pitch about +Z, roll about +X (what each does to a panorama:
    :mod:`torchenv.augment.rotation`).

    Example:
        >>> R = rotation_from_angles(torch.tensor([90.0]), torch.zeros(1), torch.zeros(1))
        >>> (R[0] @ torch.tensor([1.0, 0.0, 0.0])).round() + 0.0  # yaw 90: +X goes to -Z
        tensor([ 0.,  0., -1.])
    """
    yaw, pitch, roll = (torch.deg2rad(check_float(a, n)) for a, n in ((yaw, "yaw"), (pitch, "pitch"),
                                                                   (roll, "roll")))
    o, z = torch.ones_like(yaw), torch.zeros_like(yaw)

    def mat(*rows: Tensor) -> Tensor:
        return torch.stack(rows, -1).view(*yaw.shape, 3, 3)

    cy, sy, cp, sp, cr, sr = yaw.cos(), yaw.sin(), pitch.cos(), pitch.sin(), roll.cos(), roll.sin()
    r_y = mat(cy, z, sy, z, o, z, -sy, z, cy)
    r_z = mat(cp, -sp, z, sp, cp, z, z, z, o)
    r_x = mat(o, z, z, z, cr, -sr, z, sr, cr)
    return r_y @ r_z @ r_x


def rotation_tolerance(dtype: torch.dtype) -> float:
    """Tolerance of :func:`check_rotation` for matrices of ``dtype``: ``sqrt(eps)``, at least float32's.

    ``sqrt(eps)`` is far above the rounding of a rotation computed in ``dtype`` (:func:`rotation_from_angles`
    reaches about ``2 eps``: 1.5e-2 in bfloat16, 1.8e-3 in float16, 2.7e-7 in float32) and far below the
    ``O(1)`` errors of degenerate matrices (zero, scaled, reflected). float64 gets float32's ``sqrt(eps)``,
    not its own: float64 rotations are often widened float32 ones. bfloat16 8.8e-2, float16 3.1e-2,
    float32 and float64 3.5e-4.
    """
    return math.sqrt(max(torch.finfo(dtype).eps, torch.finfo(torch.float32).eps))


def check_rotation(r: object, name: str) -> Tensor:
    """Refuse matrices ``(..., 3, 3)`` that are not rotations; return ``r``.

    A rotation here is finite, orthonormal and of determinant +1: ``max |R R^T - I| <= tol`` and
    ``|det R - 1| <= tol`` with ``tol = rotation_tolerance(r.dtype)``, evaluated in float64. NaN, inf, zero and
    scaled matrices and reflections fail (a zero or NaN rotation would look every texel up at one direction and
    flatten a map to one value). The one check of the package for every rotation it is given.

    Values are read (a device sync), so eager calls only: while a graph is captured the check is skipped.

    Raises:
        TypeError: ``r`` is not a floating tensor.
        ValueError: its shape is not ``(..., 3, 3)``, or one matrix is not a rotation (the error names the index
            of the first such one, its errors and the tolerance).

    Example:
        >>> check_rotation(torch.eye(3).expand(2, 3, 3), "R").shape
        torch.Size([2, 3, 3])
        >>> try:
        ...     check_rotation(torch.diag(torch.tensor([1.0, 1.0, -1.0])), "R")  # a reflection
        ... except ValueError as e:
        ...     print(str(e).split(": ")[1])
        R has max |R R^T - I| = 0, det R = -1 (tolerance 0.00035 for torch.float32)
    """
    r = check_float(r, name)
    if r.dim() < 2 or tuple(r.shape[-2:]) != (3, 3):
        raise ValueError(f"{name} must be rotation matrices (..., 3, 3), got shape {tuple(r.shape)}")
    if capturing_graph() or r.numel() == 0:
        return r
    tol = rotation_tolerance(r.dtype)
    rd = r.detach().to(torch.float64).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=torch.float64, device=rd.device)
    ortho = (rd @ rd.transpose(-1, -2) - eye).abs().amax((-2, -1))
    det = torch.linalg.det(rd)
    bad = ~((ortho <= tol) & ((det - 1).abs() <= tol))  # NaN and inf fail both tests
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        index = tuple(int(j) for j in torch.unravel_index(torch.tensor(i), tuple(r.shape[:-2])))
        where = f"{name}[{', '.join(map(str, index))}]" if index else name
        raise ValueError(f"{name} must hold rotation matrices (orthonormal, determinant +1): {where} has "
                         f"max |R R^T - I| = {float(ortho[i]):.3g}, "
                         f"det R = {float(det[i]):.3g} (tolerance {tol:.2g} for {r.dtype})")
    return r
