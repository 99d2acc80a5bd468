"""Environment-map formats beyond equirect and cube maps, through one projection abstraction.

Each format is one small :class:`Projection`: direction -> texture coordinate ``(u, v)`` and back, the texel
solid angle, the valid region and how its edges connect. Lookups (:func:`projection_sample`: bilinear, nearest,
and trilinear over the solid-angle-correct pyramid of :func:`projection_pyramid`) and conversions between any
two formats (:func:`convert`, ``"bilinear"`` and ``"area"``) are written once against that definition; no code
is specific to a pair of formats. On the CPU in float32 without gradients a conversion runs fused: its taps and
weights, computed once per (formats, sizes, mode) from the same definition in float64, applied by one native
kernel (:mod:`torchenv._kernels.dispatch` decides, as for the equirect and cube conversions). The frames are
stated in ``docs/conventions.md`` ("Other environment-map formats").

Formats (:data:`PROJECTIONS`):

* ``equirect``: torchenv's own equirect map ``(B, C, H, 2H)`` (``core.geometry``), looked up by
  :func:`~torchenv.core.sampling.radial_sample`.
* ``angular``: the light-probe angular map ``(B, C, S, S)`` (Debevec's / HDRShop's): the centre looks forward,
  the radius is proportional to the angle from forward, the edge circle is the direction behind.
* ``mirrorball``: an orthographic image ``(B, C, S, S)`` of a mirrored sphere.
* ``octahedral``: the octahedral map ``(B, C, S, S)`` (Cigolle et al. 2014, Filament's ``octEncode``).
* ``equal-area``: pbrt-v4's equal-area octahedral square ``(B, C, S, S)`` (Clarberg 2008).
* ``dual-paraboloid``: two paraboloid halves side by side ``(B, C, S, 2S)`` (Heidrich and Seidel 1998).

Square formats index texel ``(i, j)`` (row, column) with its centre at ``((j + 0.5) / S, (i + 0.5) / S)``;
the two halves of the dual paraboloid are two such squares, the front one on the left.

Lookups read only the valid region. The disc formats (angular, mirror ball, each paraboloid half) hold
directions only inside the inscribed disc: a texel is valid where its footprint meets the disc, a lookup
clamps its coordinate to the disc, and a bilinear tap on an invalid texel reads the valid texel that the ray
from the disc's centre through it leaves the disc in (so nothing is read from outside the region and the
lookup stays continuous up to the rim). The octahedral and equal-area squares wrap across their folds: a tap
beyond an edge reads the texel mirrored across the edge's midpoint (pbrt-v4's ``WrapEqualAreaSquare``, applied
to texel centres).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv._kernels import dispatch, tables
from torchenv._runtime import constant_cache
from torchenv.core._checks import (
    check_choice,
    check_dirs,
    check_float,
    check_memory,
    check_number,
    check_size,
    compute_dtype,
)
from torchenv.core.geometry import dir_to_lonlat as _equirect_dir_to_lonlat
from torchenv.core.geometry import dir_to_uv as _equirect_dir_to_uv
from torchenv.core.geometry import (
    equirect_dirs,
    equirect_texel_solid_angle,
    sanitize_dirs,
)
from torchenv.core.geometry import uv_to_dir as _equirect_uv_to_dir
from torchenv.core.sampling import _MIP_MODES, pad_equirect, radial_sample  # the mip modes: one list

__all__ = [
    "Projection",
    "PROJECTIONS",
    "get_projection",
    "projection_sample",
    "convert",
    "projection_pyramid",
    "ProjectionSample",
    "ProjectionConvert",
    "AREA_SUPERSAMPLING",
    "wrap_equal_area_square",
]

SAMPLE_MODES = ("bilinear", "nearest", "trilinear", "linear-mipmap-linear", "linear-mipmap-nearest")
CONVERT_MODES = ("bilinear", "area")
#: Sub-texel directions per output texel side of ``mode="area"`` (an ``n x n`` grid, each weighted by its
#: exact solid angle).
AREA_SUPERSAMPLING = 4

# Gauss-Legendre nodes on [0, 1] for the edge integrals of the disc formats' solid angles: the integrands are
# analytic along a texel edge, so 24 nodes reach float64 rounding for edges up to the disc's radius.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)
_GL_X, _GL_W = (_GL_X + 1) / 2, _GL_W / 2


def _axis(name: str) -> Tensor:
    return {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
            "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}[name]


def _frame(d: Tensor, right: str, up: str, forward: str) -> tuple[Tensor, Tensor, Tensor]:
    """Components of unit directions ``(..., 3)`` along three signed world axes (exact: no products)."""
    out = []
    for name in (right, up, forward):
        k = "xyz".index(name[1])
        c = d[..., k]
        out.append(-c if name[0] == "-" else c)
    return out[0], out[1], out[2]


def _unframe(a: Tensor, b: Tensor, c: Tensor, right: str, up: str, forward: str) -> Tensor:
    """World directions ``(..., 3)`` of components along the signed axes ``right, up, forward``."""
    comp = [None, None, None]
    for v, name in zip((a, b, c), (right, up, forward), strict=True):
        comp["xyz".index(name[1])] = -v if name[0] == "-" else v
    return torch.stack(comp, -1)


def _safe_ratio(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(a, b) / hypot(a, b)`` with ``(1, 0)`` on the axis, the norm ``q``, and the mask ``q > 0``.

    Double-where: the axis never reaches sqrt or the division, so gradients stay finite (zero there).
    """
    q2 = a * a + b * b
    off = q2 > 0
    qs = torch.sqrt(torch.where(off, q2, torch.ones_like(q2)))
    ca = torch.where(off, a / qs, torch.ones_like(a))
    cb = torch.where(off, b / qs, torch.zeros_like(b))
    return ca, cb, torch.where(off, qs, torch.zeros_like(qs)), off


def _disc_to_uv(s: Tensor, t: Tensor) -> Tensor:
    """Square texture coordinates of disc coordinates ``s`` (right) and ``t`` (up), both in ``[-1, 1]``."""
    return torch.stack([(s + 1) / 2, (1 - t) / 2], -1)


def _uv_to_disc(uv: Tensor) -> tuple[Tensor, Tensor]:
    return 2 * uv[..., 0] - 1, 1 - 2 * uv[..., 1]


def _clamp_disc(s: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """``(s, t)`` moved radially onto the unit disc where outside it (continuous, identity inside)."""
    r2 = s * s + t * t
    out = r2 > 1
    scale = torch.where(out, torch.rsqrt(torch.where(out, r2, torch.ones_like(r2))), torch.ones_like(r2))
    return s * scale, t * scale


@dataclass(frozen=True)
class Projection:
    """One environment-map format: its mapping, its texel solid angles and its edges.

    Subclasses define :meth:`dir_to_uv`, :meth:`uv_to_dir` and :meth:`texel_solid_angle`; everything else
    (lookups, conversions, masks) is generic. ``size`` is the format's size parameter: the side ``S`` of a
    square (of each half for the dual paraboloid), the height ``H`` of an equirect map.

    Attributes:
        name: the format's name in :data:`PROJECTIONS`.
        tiles: how many ``S x S`` squares lie side by side (2 for equirect: ``H x 2H``, looked up as a whole).
        disc: whether each square holds directions only inside its inscribed disc.
    """

    name: str
    tiles: int = 1
    disc: bool = False

    # ------------------------------------------------------------------ the definition
    def shape(self, size: int) -> tuple[int, int]:
        """``(h, w)`` of a map of this format and size."""
        return (size, self.tiles * size)

    def size_of(self, h: int, w: int) -> int:
        """The size of a ``(h, w)`` map, or ``ValueError`` naming the expected shape."""
        if h < 1 or w != self.tiles * h:
            want = "(B, C, S, S)" if self.tiles == 1 else f"(B, C, S, {self.tiles}S)"
            raise ValueError(f"a {self.name!r} map must be {want}, got a {h} x {w} image")
        return h

    def dir_to_uv(self, d: Tensor) -> Tensor:
        """Texture coordinates ``(..., 2)`` in ``[0, 1]^2`` of unit directions ``(..., 3)``."""
        raise NotImplementedError

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        """Unit directions ``(..., 3)`` of texture coordinates ``(..., 2)`` (outside a disc: its rim)."""
        raise NotImplementedError

    def texel_solid_angle(self, size: int) -> Tensor:
        """``(h, w)`` float64: each texel's solid angle (of the part of its footprint that holds directions)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ generic parts
    def texel_uv(self, size: int, dtype: torch.dtype = torch.float64) -> Tensor:
        """Texel-centre coordinates ``(h, w, 2)``."""
        h, w = self.shape(size)
        u = (torch.arange(w, dtype=torch.float64) + 0.5) / w
        v = (torch.arange(h, dtype=torch.float64) + 0.5) / h
        return torch.stack(torch.meshgrid(u, v, indexing="xy"), -1).to(dtype)

    def texel_dirs(self, size: int, dtype: torch.dtype = torch.float64) -> Tensor:
        """Unit directions ``(h, w, 3)`` through the texel centres (a disc's rim for centres outside it)."""
        return self.uv_to_dir(self.texel_uv(size)).to(dtype)

    def valid_mask(self, size: int) -> Tensor:
        """``(h, w)`` bool: texels whose footprint holds directions (positive solid angle)."""
        return _solid_angle(self, size) > 0

    def taps(self, d: Tensor, size: int) -> list[tuple[int, Tensor, Tensor | None]]:
        """Lookup coordinates in a map of ``size``: ``(tile, uv within the tile, weight or None)`` per tap,
        summed with their weights."""
        uv = self.dir_to_uv(d)
        if self.disc:
            uv = _disc_to_uv(*_clamp_disc(*_uv_to_disc(uv)))
        return [(0, uv, None)]

    def edge_source(self, size: int) -> Tensor:  # built once per format and size: see _edge_source
        """``(S + 2, tiles (S + 2))`` long: the texel (flat index into the map) each padded texel reads.

        The map padded by one texel around each square, as the format's edges connect; every entry is a valid
        texel.
        """
        s = size
        idx = torch.arange(-1, s + 1, dtype=torch.float64)
        jj, ii = torch.meshgrid(idx, idx, indexing="xy")
        u, v = (jj + 0.5) / s, (ii + 0.5) / s
        tiles = []
        for k in range(self.tiles):
            if self.disc:
                valid = self.valid_mask(s)[:, k * s:(k + 1) * s]
                ds, dt = _uv_to_disc(torch.stack([u, v], -1))
                # Invalid texels read the valid texel where the ray from the centre leaves the disc.
                r = torch.sqrt(ds * ds + dt * dt)
                scale = torch.where(r > 1 - 1e-9, (1 - 1e-9) / r.clamp_min(1e-300), torch.ones_like(r))
                ru, rv = (ds * scale + 1) / 2, (1 - dt * scale) / 2
                cj = (ru * s).floor().long().clamp(0, s - 1)
                ci = (rv * s).floor().long().clamp(0, s - 1)
                inside = (ii >= 0) & (ii < s) & (jj >= 0) & (jj < s)
                ci0, cj0 = ii.long().clamp(0, s - 1), jj.long().clamp(0, s - 1)
                keep = inside & valid[ci0, cj0]
                ci, cj = torch.where(keep, ci0, ci), torch.where(keep, cj0, cj)
                if not bool(valid[ci, cj].all()):  # the rule above always lands in the disc's rim texels
                    raise AssertionError(f"{self.name}: a padded texel reads an invalid texel")
            else:
                wu, wv = wrap_equal_area_square(u, v)
                cj = (wu * s).floor().long().clamp(0, s - 1)
                ci = (wv * s).floor().long().clamp(0, s - 1)
            tiles.append(ci * (self.tiles * s) + cj + k * s)
        return torch.cat(tiles, 1)

    def pad(self, tex: Tensor) -> Tensor:
        """``(B, C, S + 2, tiles (S + 2))``: the map with each square padded by its edge rule."""
        src = _edge_source(self, tex.shape[-2]).to(tex.device)
        b, c = tex.shape[:2]
        return tex.reshape(b, c, -1)[:, :, src.reshape(-1)].reshape(b, c, *src.shape)

    def sample(self, tex: Tensor, d: Tensor, mode: str) -> Tensor:
        """Lookup of a checked map ``(B, C, h, w)`` along unit directions ``(B, h', w', 3)``."""
        s = tex.shape[-2]
        padded = self.pad(tex)
        out = None
        for k, uv, weight in self.taps(d, s):
            # Texel-centre coordinates of the padded square, normalised for align_corners=False.
            gx = (k * (s + 2) + 1 + uv[..., 0] * s) / (self.tiles * (s + 2)) * 2 - 1
            gy = (1 + uv[..., 1] * s) / (s + 2) * 2 - 1
            val = F.grid_sample(padded, torch.stack([gx, gy], -1).to(tex.dtype), mode=mode,
                                padding_mode="border", align_corners=False)
            if weight is not None:  # where: a half's inf texel must not become NaN where its weight is 0
                wt = weight.unsqueeze(1).to(val.dtype)
                val = torch.where(wt > 0, val * wt, torch.zeros_like(val))
            out = val if out is None else out + val
        return out


# Constant tables per (format, size): built once (thread-safe), and outside any tracer while a graph is exported
# (they enter it as constants; the fill rule's checks are data-dependent). Callers must not modify them.
@constant_cache(64)
def _edge_source(proj: Projection, size: int) -> Tensor:
    return proj.edge_source(size)


@constant_cache(64)
def _solid_angle(proj: Projection, size: int) -> Tensor:
    return proj.texel_solid_angle(size)


@constant_cache(16)
def _texel_dirs(proj: Projection, size: int) -> Tensor:
    return proj.texel_dirs(size, torch.float64)


def wrap_equal_area_square(u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """pbrt-v4's ``WrapEqualAreaSquare``: fold coordinates up to one square beyond ``[0, 1]^2`` back into it.

    Beyond ``u = 0`` or ``u = 1`` the coordinate is mirrored across that edge and across ``v = 0.5``; then
    beyond ``v = 0`` or ``v = 1`` across that edge and across ``u = 0.5``. The octahedral and equal-area
    squares share this topology: each edge folds onto itself at its midpoint, and the four corners are one
    point.
    """
    lo, hi = u < 0, u > 1
    u = torch.where(lo, -u, torch.where(hi, 2 - u, u))
    v = torch.where(lo | hi, 1 - v, v)
    lo, hi = v < 0, v > 1
    v = torch.where(lo, -v, torch.where(hi, 2 - v, v))
    u = torch.where(lo | hi, 1 - u, u)
    return u, v


# ------------------------------------------------------------------------------------------- equirect


@dataclass(frozen=True)
class _Equirect(Projection):
    """torchenv's equirect map (``core.geometry``): ``u = atan2(z, x) / 2pi``, ``v = acos(y) / pi``."""

    def shape(self, size: int) -> tuple[int, int]:
        return (size, 2 * size)

    def size_of(self, h: int, w: int) -> int:
        if h < 1 or w != 2 * h:
            raise ValueError(f"an 'equirect' map must be (B, C, H, 2H), got a {h} x {w} image")
        return h

    def dir_to_uv(self, d: Tensor) -> Tensor:
        return _equirect_dir_to_uv(d)

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        return _equirect_uv_to_dir(uv)

    def texel_solid_angle(self, size: int) -> Tensor:
        return equirect_texel_solid_angle(size).unsqueeze(1).expand(size, 2 * size).clone()

    def texel_dirs(self, size: int, dtype: torch.dtype = torch.float64) -> Tensor:
        return equirect_dirs(size, dtype=dtype)

    def valid_mask(self, size: int) -> Tensor:
        return torch.ones(size, 2 * size, dtype=torch.bool)

    def sample(self, tex: Tensor, d: Tensor, mode: str) -> Tensor:
        return radial_sample(tex, d, mode)


# ------------------------------------------------------------------------------------------- disc formats


def _disc_solid_angle(size: int, g_over_r2, g_rim: float, nodes: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """``(S, S)`` float64: the solid angle of each texel's part inside the unit disc, exactly.

    A radial format has ``d omega = G'(r) dr dphi`` (``G(r)``: the solid angle within radius ``r`` over
    ``2pi``), so by Green's theorem a region's solid angle is the boundary integral of ``G(r) dphi``. Along an
    edge ``p0 + t e`` that is ``cross * integral G(r) / r^2 dt`` (``cross = p0 x e``, constant), by
    Gauss-Legendre; ``g_over_r2(r2)`` gives ``G(r) / r^2`` (analytic at 0). A texel cut by the rim is bounded
    by the inside parts of its edges and arcs of the circle, where ``G = G(1)``; the arcs turn by minus the
    angle the inside parts subtend (the origin is outside such a texel), in closed form. Each edge is
    integrated once, for the two texels it bounds. ``nodes``: other quadrature nodes and weights on ``[0, 1]``
    (for a ``G`` that is not analytic at the rim).
    """
    if size <= 2:  # the centre is a texel corner or inside one (the arcs' angles are not defined): equal parts
        return torch.full((size, size), 2 * math.pi * g_rim / (size * size), dtype=torch.float64)
    s = size
    xs = -1 + 2 * torch.arange(s + 1, dtype=torch.float64) / s  # column lines, left to right
    ys = -xs  # row lines, top to bottom (t up)
    gx, gw = (torch.from_numpy(_GL_X), torch.from_numpy(_GL_W)) if nodes is None else nodes

    def edge(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> tuple[Tensor, Tensor]:
        """Over the part inside the disc of the directed segment a -> b: the G dphi integral and the angle."""
        ex, ey = bx - ax, by - ay
        cross = ax * ey - ay * ex
        ee, pe, pp = ex * ex + ey * ey, ax * ex + ay * ey, ax * ax + ay * ay
        disc = pe * pe - ee * (pp - 1)  # |a + t e|^2 <= 1 between the roots
        root = torch.sqrt(disc.clamp_min(0))
        t0, t1 = ((-pe - root) / ee).clamp(0, 1), ((-pe + root) / ee).clamp(0, 1)
        length = torch.where(disc > 0, (t1 - t0).clamp_min(0), torch.zeros_like(t0))
        tt = t0[..., None] + gx * length[..., None]
        px, py = ax[..., None] + tt * ex[..., None], ay[..., None] + tt * ey[..., None]
        g = cross * length * (g_over_r2(px * px + py * py) * gw).sum(-1)
        qx, qy = ax + t0 * ex, ay + t0 * ey
        rx, ry = ax + (t0 + length) * ex, ay + (t0 + length) * ey
        return g, torch.atan2(qx * ry - qy * rx, qx * rx + qy * ry)

    # Horizontal edges (s + 1, s) left to right; vertical edges (s, s + 1) upwards.
    hg, ha = edge(xs[:-1].view(1, s), ys.view(-1, 1), xs[1:].view(1, s), ys.view(-1, 1))
    vg, va = edge(xs.view(1, -1), ys[1:].view(s, 1), xs.view(1, -1), ys[:-1].view(s, 1))

    def around(h: Tensor, v: Tensor) -> Tensor:  # counter-clockwise: bottom, right, top, left
        return h[1:] + v[:, 1:] - h[:-1] - v[:, :-1]

    g, angle = around(hg, vg), around(ha, va)
    # Per axis, the texel's nearest and farthest coordinate from the centre (squared).
    lo, hi = xs[:-1], xs[1:]
    near = torch.clamp(torch.zeros_like(lo), lo, hi) ** 2
    far = torch.maximum(lo.abs(), hi.abs()) ** 2  # the same along rows: the grid is symmetric
    inside = (far.view(-1, 1) + far.view(1, -1)) <= 1
    cut = ((near.view(-1, 1) + near.view(1, -1)) < 1) & ~inside
    return torch.where(inside, g, torch.where(cut, g - g_rim * angle, torch.zeros_like(g)))


def _angular_g(r2: Tensor) -> Tensor:
    # G(r) = 1 - cos(pi r) = 2 sin^2(pi r / 2); over r^2: (pi^2 / 2) sinc(r / 2)^2 (torch's sinc is normalised).
    return (math.pi ** 2 / 2) * torch.sinc(torch.sqrt(r2) / 2) ** 2


def _mirrorball_g(r2: Tensor) -> Tensor:
    return torch.full_like(r2, 2.0)  # G(r) = 1 - cos(2 asin r) = 2 r^2: the solid angle is 4x the disc area


def _paraboloid_g(r2: Tensor) -> Tensor:
    return 2 / (1 + r2)  # G(r) = 1 - cos(2 atan r) = 2 r^2 / (1 + r^2)


# The square formats' image frame: columns run right, rows down; forward is torchenv's default view (-X, the
# centre of an equirect image; right -Z, up +Y, as the unturned perspective viewer).
_RIGHT, _UP, _FORWARD = "-z", "+y", "-x"


@dataclass(frozen=True)
class _Angular(Projection):
    """The angular map (Debevec's light probes; HDRShop's "light probe (angular map)").

    With ``(a, b, c)`` a direction's components along right (-Z), up (+Y) and forward (-X): the angle from
    forward ``theta = atan2(sqrt(a^2 + b^2), c)``, the disc radius ``rho = theta / pi``, ``(s, t) = rho (a, b) /
    sqrt(a^2 + b^2)``, ``u = (s + 1) / 2``, ``v = (1 - t) / 2``. The centre is forward, the rim circle the one
    direction behind (+X). ``d omega = (pi sin(pi rho) / rho) ds dt``.
    """

    disc: bool = True

    def dir_to_uv(self, d: Tensor) -> Tensor:
        a, b, c = _frame(d, _RIGHT, _UP, _FORWARD)
        ca, cb, q, _ = _safe_ratio(a, b)
        # abs: q >= 0, and exported graphs give atan2(q, -0) as -pi/2 (no signed zeros in ONNX).
        rho = torch.atan2(q, c).abs() / math.pi
        return _disc_to_uv(rho * ca, rho * cb)

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        s, t = _clamp_disc(*_uv_to_disc(uv))
        rho = torch.sqrt(s * s + t * t)
        k = math.pi * torch.sinc(rho)  # sin(pi rho) / rho, finite at the centre
        return _unframe(k * s, k * t, torch.cos(math.pi * rho), _RIGHT, _UP, _FORWARD)

    def texel_solid_angle(self, size: int) -> Tensor:
        return _disc_solid_angle(size, _angular_g, 2.0)


# The mirror ball's camera looks forward (-X) at the ball, right -Z, up +Y: the ball's centre reflects the
# direction behind the camera (+X); its rim, the direction the camera looks along (-X).
_BALL_BACK = "+x"


@dataclass(frozen=True)
class _MirrorBall(Projection):
    """An orthographic image of a mirrored sphere, filling the square.

    The camera looks along -X (right -Z, up +Y). The pixel at disc coordinates ``(s, t)`` sees the ball's
    normal ``n = (s, t, sqrt(1 - s^2 - t^2))`` (right, up, towards the camera) and reflects the view ray
    ``-X`` to ``R = (2 n_z s, 2 n_z t, 2 n_z^2 - 1)``. So the centre shows +X (behind the camera), the radius is
    ``rho = sin(theta / 2)`` with ``theta`` the angle from +X, and the rim circle is the one direction -X.
    ``d omega = 4 ds dt``: the solid angle is four times the disc area, so the outermost ring of texels
    (``rho > 1 - 2/S``) holds the cap of about ``4 / sqrt(S)`` radians around -X: the back keeps a radial
    resolution of that ring, ``pi - 2 asin(1 - 2/S)`` (14.3 degrees at S = 256, 5.1 at S = 2048), against
    ``2 / S`` radians at the centre.
    """

    disc: bool = True

    def dir_to_uv(self, d: Tensor) -> Tensor:
        a, b, c = _frame(d, _RIGHT, _UP, _BALL_BACK)
        ca, cb, q, _ = _safe_ratio(a, b)
        rho = torch.sin(torch.atan2(q, c).abs() / 2)  # abs: as the angular map's (ONNX, signed zeros)
        return _disc_to_uv(rho * ca, rho * cb)

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        s, t = _clamp_disc(*_uv_to_disc(uv))
        nz = torch.sqrt((1 - s * s - t * t).clamp_min(0))
        return _unframe(2 * nz * s, 2 * nz * t, 2 * nz * nz - 1, _RIGHT, _UP, _BALL_BACK)

    def texel_solid_angle(self, size: int) -> Tensor:
        return _disc_solid_angle(size, _mirrorball_g, 2.0)


@dataclass(frozen=True)
class _DualParaboloid(Projection):
    """Two paraboloid maps side by side (Heidrich and Seidel 1998), ``(B, C, S, 2S)``.

    With ``(a, b, c)`` along right (-Z), up (+Y) and forward (-X): the left half holds the front hemisphere,
    ``(s, t) = (a, b) / (1 + c)`` for ``c >= 0``; the right half the back one, ``(s, t) = (a, b) / (1 - c)``
    for ``c < 0``, with the same axes (as Heidrich and Seidel: the back is seen through the front). Both have
    ``u = (s + 1) / 2``, ``v = (1 - t) / 2`` within their half. The seam ``c = 0`` is the rim of both discs,
    at the same ``(s, t)``. ``d omega = 4 / (1 + s^2 + t^2)^2 ds dt``.

    A lookup blends the two halves linearly over ``|c| < 1 / S`` (each half clamped to its disc), so it is
    continuous across the seam.
    """

    tiles: int = 2
    disc: bool = True

    def dir_to_uv(self, d: Tensor) -> Tensor:
        a, b, c = _frame(d, _RIGHT, _UP, _FORWARD)
        front = c >= 0
        den = 1 + c.abs()
        uv = _disc_to_uv(a / den, b / den)
        return torch.stack([(uv[..., 0] + torch.where(front, 0.0, 1.0)) / 2, uv[..., 1]], -1)

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        back = uv[..., 0] >= 0.5
        local = torch.stack([torch.where(back, 2 * uv[..., 0] - 1, 2 * uv[..., 0]), uv[..., 1]], -1)
        s, t = _clamp_disc(*_uv_to_disc(local))
        r2 = s * s + t * t
        c = (1 - r2) / (1 + r2)
        return _unframe(2 * s / (1 + r2), 2 * t / (1 + r2), torch.where(back, -c, c), _RIGHT, _UP, _FORWARD)

    def texel_solid_angle(self, size: int) -> Tensor:
        half = _disc_solid_angle(size, _paraboloid_g, 1.0)
        return torch.cat([half, half], 1)

    def taps(self, d: Tensor, size: int) -> list[tuple[int, Tensor, Tensor | None]]:
        # The blend band is one texel's angle (a half's texel spans about 2 / S radians at the rim).
        a, b, c = _frame(d, _RIGHT, _UP, _FORWARD)
        band = 1.0 / size
        w_front = ((c + band) / (2 * band)).clamp(0, 1)
        out = []
        for k, sign, weight in ((0, 1.0, w_front), (1, -1.0, 1 - w_front)):
            # Beyond the band the weight is 0; the denominator is kept >= 1 - band there so nothing overflows.
            den = 1 + torch.clamp(sign * c, min=-band)
            out.append((k, _disc_to_uv(*_clamp_disc(a / den, b / den)), weight))
        return out



# ------------------------------------------------------------------------------------------- octahedral squares

# The octahedral squares use pbrt-v4's z-up frame turned to +Y up: (x, y, z)_pbrt = (X, -Z, Y), a rotation.
_OCT = ("+x", "-z", "+y")


def _oct_frame(d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    return _frame(d, *_OCT)


def _oct_unframe(x: Tensor, y: Tensor, z: Tensor) -> Tensor:
    return _unframe(x, y, z, *_OCT)


def _sign_not_zero(x: Tensor) -> Tensor:
    return torch.where(x >= 0, torch.ones_like(x), -torch.ones_like(x))


def _triangle_solid_angle(a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Solid angle of the spherical triangle of unit vectors (Van Oosterom and Strackee 1983)."""
    num = (a * torch.linalg.cross(b, c)).sum(-1).abs()
    den = 1 + (a * b).sum(-1) + (a * c).sum(-1) + (b * c).sum(-1)
    return 2 * torch.atan2(num, den)


@dataclass(frozen=True)
class _Octahedral(Projection):
    """The octahedral map (Cigolle et al. 2014, "A survey of efficient representations for independent unit
    vectors"; Filament's ``octEncode`` / ``octDecode``), in pbrt's frame ``w = (X, -Z, Y)``.

    ``p = (w_x, w_y) / (|w_x| + |w_y| + |w_z|)``; for ``w_z < 0`` (our lower hemisphere, -Y) ``p = (1 - |p_y|,
    1 - |p_x|) signNotZero(p)``; ``u = (p_x + 1) / 2`` (columns), ``v = (p_y + 1) / 2`` (rows). The centre is
    +Y, the inner diamond the upper hemisphere, the four corners -Y. Each edge folds onto itself at its
    midpoint (pbrt's ``WrapEqualAreaSquare``). The map is linear on each of the eight triangles, so a texel's
    solid angle is that of two spherical triangles (split along the diagonal parallel to the fold). The
    mapping has kinks on the folds (the diamond and the square's midlines): bilinear filtering is only
    first-order accurate across them.
    """

    def dir_to_uv(self, d: Tensor) -> Tensor:
        x, y, z = _oct_frame(d)
        n = x.abs() + y.abs() + z.abs()
        px, py = x / n, y / n
        low = z < 0
        fx = (1 - py.abs()) * _sign_not_zero(px)
        fy = (1 - px.abs()) * _sign_not_zero(py)
        px, py = torch.where(low, fx, px), torch.where(low, fy, py)
        return torch.stack([(px + 1) / 2, (py + 1) / 2], -1)

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        u, v = wrap_equal_area_square(uv[..., 0], uv[..., 1])
        px, py = 2 * u - 1, 2 * v - 1
        z = 1 - px.abs() - py.abs()
        t = (-z).clamp_min(0)
        x = px + torch.where(px >= 0, -t, t)
        y = py + torch.where(py >= 0, -t, t)
        n = torch.sqrt(x * x + y * y + z * z)
        return _oct_unframe(x / n, y / n, z / n)

    def texel_solid_angle(self, size: int) -> Tensor:
        if size % 2:  # the folds cut odd texels; each is exactly four texels of the even size 2S
            fine = self.texel_solid_angle(2 * size)
            return fine.reshape(size, 2, size, 2).sum((1, 3))
        e = torch.arange(size + 1, dtype=torch.float64) / size
        uu, vv = torch.meshgrid(e, e, indexing="xy")
        c = self.uv_to_dir(torch.stack([uu, vv], -1))  # (S + 1, S + 1, 3) corner directions, exact
        c00, c01, c10, c11 = c[:-1, :-1], c[:-1, 1:], c[1:, :-1], c[1:, 1:]  # [row, column]
        mid = (torch.arange(size, dtype=torch.float64) + 0.5) / size - 0.5
        mu, mv = torch.meshgrid(mid, mid, indexing="xy")
        # In quadrants where (p_x, p_y) have one sign the folds run along (1, -1): split along the
        # anti-diagonal; elsewhere along the main diagonal.
        anti = ((mu > 0) == (mv > 0)).unsqueeze(-1)
        t_anti = _triangle_solid_angle(c01, c10, c00) + _triangle_solid_angle(c01, c10, c11)
        t_main = _triangle_solid_angle(c00, c11, c01) + _triangle_solid_angle(c00, c11, c10)
        return torch.where(anti.squeeze(-1), t_anti, t_main)


@dataclass(frozen=True)
class _EqualArea(Projection):
    """pbrt-v4's equal-area octahedral square (``EqualAreaSphereToSquare`` / ``EqualAreaSquareToSphere``,
    Clarberg 2008, "Fast equal-area mapping of the (hemi)sphere using SIMD"), in pbrt's frame
    ``w = (X, -Z, Y)``.

    Square to sphere: ``(u', v') = (2u - 1, 2v - 1)``, ``d = 1 - |u'| - |v'|``, ``r = 1 - |d|``,
    ``phi = ((|v'| - |u'|) / r + 1) pi / 4`` (1 at ``r = 0``), ``w_z = copysign(1 - r^2, d)``,
    ``(w_x, w_y) = (copysign(cos phi, u'), copysign(sin phi, v')) r sqrt(2 - r^2)``. The inverse is pbrt's,
    with the exact ``atan`` where pbrt evaluates a float32 minimax polynomial of it. Every texel subtends
    ``4 pi / S^2``. The centre is +Y, the corners -Y; the edges fold as the octahedral map's.
    """

    def dir_to_uv(self, d: Tensor) -> Tensor:
        x, y, z = _oct_frame(d)
        ax, ay, az = x.abs(), y.abs(), z.abs()
        # r = sqrt(1 - |z|) = sqrt(x^2 + y^2) / sqrt(1 + |z|): no cancellation, finite gradient near the poles.
        q2 = ax * ax + ay * ay
        on = q2 > 0
        r = torch.where(on, torch.sqrt(torch.where(on, q2, torch.ones_like(q2))), torch.zeros_like(q2))
        r = r / torch.sqrt(1 + az)
        a, b = torch.maximum(ax, ay), torch.minimum(ax, ay)
        ratio = torch.where(a > 0, b / torch.where(a > 0, a, torch.ones_like(a)), torch.zeros_like(a))
        phi = torch.atan(ratio) * (2 / math.pi)
        phi = torch.where(ax < ay, 1 - phi, phi)
        v = phi * r
        u = r - v
        low = z < 0
        u, v = torch.where(low, 1 - v, u), torch.where(low, 1 - u, v)
        u = torch.where(x < 0, -u, u)
        v = torch.where(y < 0, -v, v)
        return torch.stack([(u + 1) / 2, (v + 1) / 2], -1)

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        uu, vv = wrap_equal_area_square(uv[..., 0], uv[..., 1])
        u, v = 2 * uu - 1, 2 * vv - 1
        up, vp = u.abs(), v.abs()
        sd = 1 - (up + vp)
        r = 1 - sd.abs()
        phi = torch.where(r == 0, torch.ones_like(r), (vp - up) / torch.where(r == 0, torch.ones_like(r), r) + 1)
        phi = phi * (math.pi / 4)
        z = torch.where(sd < 0, -(1 - r * r), 1 - r * r)
        k = r * torch.sqrt((2 - r * r).clamp_min(0))
        cx = torch.where(u < 0, -torch.cos(phi), torch.cos(phi))
        cy = torch.where(v < 0, -torch.sin(phi), torch.sin(phi))
        return _oct_unframe(cx * k, cy * k, z)

    def texel_solid_angle(self, size: int) -> Tensor:
        return torch.full((size, size), 4 * math.pi / (size * size), dtype=torch.float64)


#: Every format by name.
PROJECTIONS: dict[str, Projection] = {
    p.name: p
    for p in (
        _Equirect("equirect", tiles=2),
        _Angular("angular"),
        _MirrorBall("mirrorball"),
        _Octahedral("octahedral"),
        _EqualArea("equal-area"),
        _DualParaboloid("dual-paraboloid"),
    )
}


def get_projection(projection: str | Projection) -> Projection:
    """The :class:`Projection` of a name in :data:`PROJECTIONS` (or the projection itself)."""
    if isinstance(projection, Projection):
        return projection
    if not isinstance(projection, str) or projection not in PROJECTIONS:
        raise ValueError(f"unknown projection {projection!r}: expected one of {', '.join(map(repr, PROJECTIONS))}")
    return PROJECTIONS[projection]


# ------------------------------------------------------------------------------------------- conversion plans
#
# A conversion reads, for every output texel, fixed source texels with fixed weights: they depend on the two
# formats and sizes only. The native path builds them once, in float64 (directions, coordinates and bilinear
# weights from the same definitions as the torch path), as sparse rows applied by the fused gather-multiply-add
# kernel ``torchenv::convert_rows`` (the decision is :func:`torchenv._kernels.dispatch.use_kernel`'s).

#: The formats a plan can name (a plan's key holds their positions, as the kernel operators take integers).
_PLANNED = tuple(PROJECTIONS)


def _grid_taps(px: Tensor, py: Tensor, ids: Tensor) -> tuple[Tensor, Tensor]:
    """``F.grid_sample``'s bilinear taps (``align_corners=False``, border padding) at continuous coordinates
    ``px, py`` of a padded map whose texel ``m`` spans ``[m, m + 1]``: the source texels ``ids[y, x]`` and their
    weights, ``(N, 4)`` each. Clamping the tap indices is the border padding (a clamped pair reads one texel)."""
    x, y = px - 0.5, py - 0.5
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    hx, hy = ids.shape[-1] - 1, ids.shape[-2] - 1
    xl, yl = x0.long().clamp(0, hx), y0.long().clamp(0, hy)
    xh, yh = (x0.long() + 1).clamp(0, hx), (y0.long() + 1).clamp(0, hy)
    # Order (00, 01, 11, 10): the kernel's two partial sums take the diagonals (00 + 11, 01 + 10), a grouping
    # that every flip and transposition of the square maps onto itself (mirrored lookups sum alike).
    taps = torch.stack([ids[yl, xl], ids[yl, xh], ids[yh, xh], ids[yh, xl]], -1)
    w = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), fx * fy, (1 - fx) * fy], -1)
    return taps, w


def _source_taps(proj: Projection, size: int, d: Tensor) -> tuple[Tensor, Tensor]:
    """The bilinear lookup of a map of ``proj`` and ``size`` along unit directions ``d (N, 3)`` as taps: flat
    source texel indices and weights ``(N, K)``, in the dtype of ``d``: :meth:`Projection.sample`'s (and
    ``radial_sample``'s) arithmetic, evaluated in that dtype."""
    h, w = proj.shape(size)
    if isinstance(proj, _Equirect):
        lon, colat = _equirect_dir_to_lonlat(d)
        ids = pad_equirect(torch.arange(h * w, dtype=torch.float64).view(1, 1, h, w))[0, 0].long()
        return _grid_taps(lon * (w / (2 * math.pi)) + 1, colat * (h / math.pi) + 1, ids)
    ids = _edge_source(proj, size)
    out_ids, out_w = [], []
    for k, uv, weight in proj.taps(d, size):
        t, wt = _grid_taps(k * (size + 2) + 1 + uv[..., 0] * size, 1 + uv[..., 1] * size, ids)
        out_ids.append(t)
        out_w.append(wt if weight is None else wt * weight.unsqueeze(-1))
    return torch.cat(out_ids, -1), torch.cat(out_w, -1)


@constant_cache(8)
def _plan(src_index: int, dst_index: int, src_size: int, size: int, n: int) -> tables.RowTable:
    """The conversion from ``_PLANNED[src_index]`` at ``src_size`` to ``_PLANNED[dst_index]`` at ``size`` as
    sparse rows over one channel: bilinear (``n = 0``) or area with ``n x n`` sub-texel directions.

    Each output texel in the format's region is ``sum w src[col]``: its centre's bilinear taps, or for area
    the taps of its sub-texel directions weighted by their solid angles over the texel's; texels outside the
    region have no taps (0). Zero weights are dropped (an infinite texel read with weight 0 stays out).
    """
    src, dst = PROJECTIONS[_PLANNED[src_index]], PROJECTIONS[_PLANNED[dst_index]]
    h, w = dst.shape(size)
    fine = size if n == 0 else n * size
    d = dst.texel_dirs(fine, torch.float64).reshape(-1, 3)
    ids, wt = _source_taps(src, src_size, d)
    if n == 0:
        rows = torch.arange(h * w)
        if dst.disc:  # the torch path's region, from the same cached solid angles
            wt = torch.where((_solid_angle(dst, size) > 0).reshape(-1, 1), wt, torch.zeros_like(wt))
    else:
        omega = _solid_angle(dst, fine)
        fh, fw = dst.shape(fine)
        ii = torch.arange(fh).view(-1, 1) // n
        jj = torch.arange(fw).view(1, -1) // n
        rows = (ii * w + jj).reshape(-1)
        den = omega.reshape(h, n, w, n).sum((1, 3)).reshape(-1)
        share = omega.reshape(-1) / torch.where(den > 0, den, torch.ones_like(den))[rows]
        wt = wt * share.unsqueeze(-1)
    sh, sw = src.shape(src_size)
    # Row order (tables.row_table): by source tiles for the square targets, whose texels sweep the source along
    # diagonals (measured: ~15% faster from a 1024x2048 map); by source offset for the disc targets, whose
    # rings that order keeps compact in the output already (tiles were 5-20% slower there).
    if n == 0:  # four taps per row (fewer where zero): a clamped border pair may name one texel twice, harmless
        keep = wt != 0
        rowptr = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(keep.sum(1), 0)])
        col, val = ids[keep], wt[keep]
    else:  # the sub-texel taps of a row overlap: merged, the row reads each source texel once
        keep = wt.reshape(-1) != 0
        r = rows.unsqueeze(-1).expand_as(ids).reshape(-1)[keep]
        mat = torch.sparse_coo_tensor(torch.stack([r, ids.reshape(-1)[keep]]), wt.reshape(-1)[keep],
                                      (h * w, sh * sw), check_invariants=False).coalesce()
        counts = torch.bincount(mat.indices()[0], minlength=h * w)
        rowptr = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(counts, 0)])
        col, val = mat.indices()[1], mat.values()
    return tables.row_table(rowptr, col, val, torch.arange(h * w), channels=1, src_shape=(1, sh, sw),
                            src_channel_stride=sh * sw, out_shape=(1, h, w), out_channel_stride=h * w,
                            tile_width=None if dst.disc else sw)


@tables.register("projection_convert")
@constant_cache(16)
def _plan_rows(src_index: int, dst_index: int, src_size: int, size: int, n: int, channels: int) -> tables.RowTable:
    """:func:`_plan` for maps of ``channels`` (the same rows; the channel strides address each plane)."""
    t = _plan(src_index, dst_index, src_size, size, n)
    return dataclasses.replace(t, channels=channels, src_shape=(channels, *t.src_shape[1:]),
                               out_shape=(channels, *t.out_shape[1:]))


def _convert_planned(x: Tensor, src: Projection, src_size: int, dst: Projection, size: int,
                     n: int) -> Tensor | None:
    """The fused conversion of checked maps ``x`` where the dispatch takes it (a built-in format pair, float32
    on the CPU, no gradient, no trace; the plan within the table budget), else ``None``."""
    if PROJECTIONS.get(src.name) is not src or PROJECTIONS.get(dst.name) is not dst:
        return None  # a user's own Projection: no stable key for a cached plan
    h, w = dst.shape(size)
    taps = 4 * (2 if src.name == "dual-paraboloid" else 1) * max(n, 1) ** 2
    table_bytes = h * w * (taps * 8 + 12)  # int32 offset + float32 weight per tap; rowptr, pos per row
    key = (_PLANNED.index(src.name), _PLANNED.index(dst.name), src_size, size, n, x.shape[1])
    return dispatch.convert(x, "projection_convert", key, (x.shape[1], h, w), table_bytes=table_bytes)


# ------------------------------------------------------------------------------------------- checks


def _check_map(tex: object, proj: Projection, name: str = "tex") -> int:
    tex = check_float(tex, name)
    if tex.dim() != 4 or tex.shape[1] < 1:
        raise ValueError(f"{name} must be a (B, C, h, w) {proj.name!r} map, got shape {tuple(tex.shape)}")
    return proj.size_of(tex.shape[-2], tex.shape[-1])


def _check_mask(mask: object, tex: Tensor, proj: Projection, size: int) -> Tensor | None:
    """The valid texels ``(B, 1, h, w)`` as float: the format's region and the user's ``mask`` together."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        raise TypeError(f"mask must be a bool tensor (True = valid pixel), got {type(mask).__name__}"
                        + (f" of {mask.dtype}" if isinstance(mask, Tensor) else ""))
    h, w = tex.shape[-2:]
    if mask.shape not in ((h, w), (1, 1, h, w), (tex.shape[0], 1, h, w)):
        raise ValueError(f"mask must be (h, w) or (B, 1, h, w) = ({h}, {w}) / ({tex.shape[0]}, 1, {h}, {w}), "
                         f"got shape {tuple(mask.shape)}")
    m = mask.to(tex.device).reshape(-1, 1, h, w) & (_solid_angle(proj, size) > 0).to(tex.device)
    empty = ~m.flatten(1).any(1)
    if bool(empty.any()):
        raise ValueError(f"the {proj.name!r} map's mask has no valid pixel inside the format's region "
                         f"(batch items {empty.nonzero().flatten().tolist()})")
    return m.to(compute_dtype(tex))


def _lookup(tex: Tensor, d: Tensor, proj: Projection, mode: str, mask: Tensor | None) -> Tensor:
    """The lookup of checked inputs: unit ``d``; with a mask, the masked taps renormalised."""
    dt = compute_dtype(tex)
    t = tex.to(dt)
    if mask is None:
        return proj.sample(t, d, mode)
    m = mask.expand(t.shape[0], 1, *t.shape[-2:])
    num = proj.sample(torch.where(m > 0, t, torch.zeros_like(t)), d, mode)  # 0 * NaN would be NaN
    den = proj.sample(m, d, mode)
    ok = den > 1e-6
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


# ------------------------------------------------------------------------------------------- public API


def projection_sample(tex: Tensor | list[Tensor], dirs: Tensor, projection: str | Projection,
                      mode: str = "bilinear", mask: Tensor | None = None, lod: float | Tensor | None = None) -> Tensor:
    r"""Look up a map of any format (or a mip pyramid of one) along directions.

    Bilinear (or nearest) through ``F.grid_sample`` on the map padded by the format's edge rule: octahedral and
    equal-area maps wrap across their folds (a tap beyond an edge reads the texel mirrored across the edge's
    midpoint), the disc formats clamp the coordinate to the disc and read only valid texels, the dual
    paraboloid blends its halves over one texel's angle around the seam. Differentiable w.r.t. ``tex``,
    ``dirs`` and a tensor ``lod``.

    The mip modes read a pyramid (:func:`projection_pyramid`: level ``l`` is the solid-angle box filter of the
    map over texels about ``2^l`` level-0 texels wide) at ``lod = log2`` of the filter width in level-0
    texels: ``"trilinear"`` (alias ``"linear-mipmap-linear"``, as ``textureLod``) blends the bilinear lookups
    of levels ``floor(lod)`` and ``floor(lod) + 1`` by the fraction, ``"linear-mipmap-nearest"`` reads the
    nearest level. ``lod`` is clamped to ``[0, L - 1]``; a NaN in a tensor ``lod`` reads level 0. Every level is
    looked up with the same edge rules, so the lookups stay continuous across folds, seams and rims on each.

    Args:
        tex: ``(B, C, S, S)`` (``(B, C, S, 2S)`` for ``dual-paraboloid``, ``(B, C, H, 2H)`` for ``equirect``),
            or for the mip modes a pyramid of such maps, finest first, each level's size half the one before
            (rounded down) as :func:`projection_pyramid` makes it (a single map is made into one on each call).
        dirs: ``(B, h, w, 3)`` directions, need not be unit; a batch of 1 on either side broadcasts. Zero or
            non-finite directions read +Y.
        projection: a name in :data:`PROJECTIONS` or a :class:`Projection`.
        mode: ``"bilinear"``, ``"nearest"``, ``"trilinear"`` / ``"linear-mipmap-linear"`` or
            ``"linear-mipmap-nearest"``.
        mask: optional bool ``(h, w)`` or ``(B, 1, h, w)``, True on valid pixels (e.g. a photographed ball's
            pixels): the lookup then averages only valid taps (0 where none is). Not for ``equirect`` nor the
            mip modes.
        lod: the mip modes' level of detail: a number, or a tensor ``(B,)`` or ``(B, h, w)``; default 0.

    Returns:
        ``(B, C, h, w)`` in the dtype of ``tex`` (half types filtered in float32).

    Raises:
        ValueError: an unknown format, a map of the wrong aspect for it, a mask without a valid pixel, a
            pyramid whose levels do not halve, a ``lod`` of the wrong shape or not finite, or a ``lod`` or a
            ``mask`` where the mode takes none.

    Example:
        >>> tex = torch.rand(1, 3, 16, 16)
        >>> projection_sample(tex, torch.randn(1, 4, 5, 3), "octahedral").shape
        torch.Size([1, 3, 4, 5])
        >>> pyr = projection_pyramid(tex, "octahedral")
        >>> projection_sample(pyr, torch.randn(1, 4, 5, 3), "octahedral", "trilinear", lod=1.5).shape
        torch.Size([1, 3, 4, 5])
    """
    proj = get_projection(projection)
    check_choice(mode, SAMPLE_MODES, "mode")
    mode = "linear-mipmap-linear" if mode == "trilinear" else mode
    mip = mode in _MIP_MODES
    levels = _check_levels(tex, proj, mip)
    tex = levels[0]
    size = proj.size_of(*tex.shape[-2:])
    if mask is not None and proj.name == "equirect":
        raise ValueError("mask is for the formats with an invalid region, not for 'equirect'")
    if mask is not None and mip:
        raise ValueError(f"mask is not taken by the mip mode {mode!r}: a pyramid of a masked map is not one of "
                         f"its region (look up level 0 with 'bilinear', or fill the masked pixels first)")
    if lod is not None and not mip:
        raise ValueError(f"lod is for the mip modes {_MIP_MODES + ('trilinear',)}, not {mode!r}")
    m = _check_mask(mask, tex, proj, size)
    dirs = check_dirs(dirs, tex.shape[0], tex.device)
    b, h, w = dirs.shape[:3]
    raw, lod = lod, _check_lod(lod, b, h, w, tex.device)
    if b * h * w == 0:
        return tex.new_zeros(b, tex.shape[1], h, w)
    if proj.name == "equirect":
        return radial_sample(levels if mip else tex, dirs, mode, raw)
    dt = compute_dtype(tex)
    d, _ = sanitize_dirs(dirs.to(dt))
    if tex.shape[0] != b:
        levels = [t.expand(b, -1, -1, -1) for t in levels]
    if mip:
        return _mip_lookup([t.to(dt) for t in levels], d, proj, mode, lod).to(tex.dtype)
    return _lookup(levels[0], d, proj, mode, m).to(tex.dtype)


def convert(src: Tensor, from_projection: str | Projection, to_projection: str | Projection, size: int,
            mode: str = "bilinear", mask: Tensor | None = None, supersampling: int = AREA_SUPERSAMPLING) -> Tensor:
    r"""Convert a map between any two formats (equirect included).

    * ``"bilinear"``: each output texel is the source's bilinear lookup along the texel centre's direction.
    * ``"area"``: a solid-angle box filter: each output texel is the solid-angle-weighted mean of the source
      over its footprint, estimated with an ``n x n`` grid of sub-texel directions (``n = supersampling``,
      default :data:`AREA_SUPERSAMPLING`), each weighted by its exact solid angle (the texel solid angles of
      the format at ``n`` times the size) and read bilinearly. The map's integral (radiance times solid angle)
      is kept to the accuracy of that quadrature.

    Output texels outside the format's region (a disc's corners) are 0.

    On the CPU in float32 without gradients (:func:`torchenv._kernels.dispatch.use_kernel` decides), a
    conversion between two built-in formats without a ``mask`` runs fused: its source texels and weights per
    output texel are computed once per (formats, sizes, mode) in float64 from the same definitions, cached,
    and applied by one gather-multiply-add kernel (``torchenv::convert_rows``). That result is the float64
    torch path's to float32 rounding (closer to it than the float32 torch path, whose coordinates round to
    float32); gradients, other dtypes and devices, masks and exported graphs take the torch path.

    Args:
        src: a map of ``from_projection`` (see :func:`projection_sample` for the shapes).
        from_projection, to_projection: names in :data:`PROJECTIONS` or :class:`Projection` objects.
        size: the output's size: the side ``S`` of a square (of each half for ``dual-paraboloid``), the height
            ``H`` for ``equirect``.
        mode: ``"bilinear"`` or ``"area"``.
        mask: optional valid pixels of ``src`` (as in :func:`projection_sample`).
        supersampling: ``n`` for ``"area"``, an int >= 1.

    Returns:
        ``(B, C, h, w)`` of ``to_projection`` at ``size``, in the dtype of ``src``.

    Example:
        >>> equi = torch.rand(2, 3, 16, 32)
        >>> convert(equi, "equirect", "equal-area", 24, mode="area").shape
        torch.Size([2, 3, 24, 24])
    """
    src_p, dst_p = get_projection(from_projection), get_projection(to_projection)
    check_choice(mode, CONVERT_MODES, "mode")
    size = check_size(size, "size")
    n = check_size(supersampling, "supersampling")
    src_size = _check_map(src, src_p, "src")
    if mask is not None and src_p.name == "equirect":
        raise ValueError("mask is for the formats with an invalid region, not for 'equirect'")
    m = _check_mask(mask, src, src_p, src_size)
    dt = compute_dtype(src)
    h, w = dst_p.shape(size)
    b, c = src.shape[:2]
    if b == 0:
        return src.new_zeros(0, c, h, w)
    fine = size if mode == "bilinear" else n * size
    fh, fw = dst_p.shape(fine)
    check_memory(fh * fw * (4 * 8 + 3 * b * c * torch.finfo(dt).bits // 8),
                 f"converting to a {h} x {w} {dst_p.name!r} map (mode {mode!r})", src.device)
    x = src.to(dt)
    if m is None:
        out = _convert_planned(x, src_p, src_size, dst_p, size, 0 if mode == "bilinear" else n)
        if out is not None:
            return out.to(src.dtype)
    dirs = _texel_dirs(dst_p, fine).to(device=src.device, dtype=dt)
    if src_p.name == "equirect":
        vals = radial_sample(x, dirs.unsqueeze(0).expand(b, -1, -1, -1), "bilinear")
    else:
        vals = _lookup(x, dirs.unsqueeze(0).expand(b, -1, -1, -1), src_p, "bilinear", m)
    weight = _solid_angle(dst_p, fine).to(device=src.device)
    # where, not products with 0: an inf texel (a sun) must not turn the texels outside the region into NaN.
    if mode == "bilinear":
        out = torch.where(weight > 0, vals, torch.zeros_like(vals))
    else:
        wt = weight.to(dt)
        num = torch.where(wt > 0, vals * wt, torch.zeros_like(vals)).reshape(b, c, h, n, w, n).sum((3, 5))
        den = wt.reshape(h, n, w, n).sum((1, 3))
        ok = den > 0
        out = torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))
    return out.to(src.dtype)


# ------------------------------------------------------------------------------------------- mip pyramids


def _halve(tex: Tensor, proj: Projection, size: int) -> Tensor:
    """The next level of a level ``(B, C, h, w)`` of even ``size``: each coarse texel the solid-angle-weighted
    mean of its 2 x 2 children (0 where none is valid)."""
    omega = _solid_angle(proj, size).to(device=tex.device, dtype=tex.dtype)
    h, w = proj.shape(size // 2)
    num = torch.where(omega > 0, tex * omega, torch.zeros_like(tex)).reshape(*tex.shape[:2], h, 2, w, 2).sum((3, 5))
    den = omega.reshape(h, 2, w, 2).sum((1, 3))
    ok = den > 0
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def _pyramid_levels(size: int) -> int:
    """Levels of a map of ``size``: halving while the size is even (``S, S / 2, ...``, the last one odd)."""
    n = 1
    while size % 2 == 0:
        size //= 2
        n += 1
    return n


def projection_pyramid(tex: Tensor, projection: str | Projection, levels: int | None = None) -> list[Tensor]:
    r"""A mip pyramid of a map of any format, finest first, for the mip modes of :func:`projection_sample`.

    Level ``l`` has size ``S / 2^l`` (the side of a square format, of each half of the dual paraboloid, the
    height of an equirect map), for as long as the size is even: a map of ``S = 2^k m`` (``m`` odd) has up to
    ``k + 1`` levels, so sizes with a large power of two (e.g. powers of two) give full pyramids. Each coarse
    texel covers exactly ``2 x 2`` texels of the level before and is their solid-angle-weighted mean

    .. math:: T_{l+1}(k) = rac{\sum_{j \in k} \Omega_l(j) T_l(j)}{\sum_{j \in k} \Omega_l(j)}

    with :meth:`Projection.texel_solid_angle` as ``Omega``: the exact mean of level ``l`` over the coarse
    texel's footprint (its solid angle is its children's), so ``sum Omega T`` (the map's integral) is the same
    on every level, to rounding. For the equal-area map every weight is equal (the plain box filter); for the
    others it is the right one (a plain box would over-weight the compressed texels: a disc's rim, the
    octahedral corners, the equirect poles). Texels outside a disc format's region stay 0 on every level, and
    each level's region is the format's at its size (a coarse texel is valid where one of its children is).

    Level ``l``'s texels are ``2^l`` level-0 texels wide: a lookup with ``lod = log2(w)`` reads the map
    box-filtered over a footprint ``w`` level-0 texels wide.

    Args:
        tex: a map ``(B, C, h, w)`` of ``projection`` (the shapes of :func:`projection_sample`).
        projection: a name in :data:`PROJECTIONS` or a :class:`Projection`.
        levels: how many levels (``>= 1``); default all (down to the first odd size).

    Returns:
        The levels, ``[tex, ...]``, each ``(B, C, h_l, w_l)`` in the dtype of ``tex``. Differentiable.

    Raises:
        ValueError: an unknown format, a map of the wrong aspect for it, more levels than halvings allow.

    Example:
        >>> [t.shape[-1] for t in projection_pyramid(torch.rand(1, 3, 16, 32), "dual-paraboloid")]
        [32, 16, 8, 4, 2]
        >>> [t.shape[-1] for t in projection_pyramid(torch.rand(1, 3, 24, 24), "octahedral")]
        [24, 12, 6, 3]
    """
    proj = get_projection(projection)
    size = _check_map(tex, proj)
    most = _pyramid_levels(size)
    n = most if levels is None else check_size(levels, "levels")
    if n > most:
        raise ValueError(f"levels must be <= {most} for a map of size {size} (halving while the size is even), "
                         f"got {levels}")
    dt = compute_dtype(tex)
    out, x = [tex], tex.to(dt)
    for _ in range(n - 1):
        x = _halve(x, proj, size)
        size //= 2
        out.append(x.to(tex.dtype))
    return out


def _check_levels(tex: object, proj: Projection, mip: bool) -> list[Tensor]:
    """The levels of ``tex`` (one map, or a pyramid as a list or tuple, finest first), checked."""
    if not isinstance(tex, list | tuple):
        _check_map(tex, proj)
        return projection_pyramid(tex, proj) if mip else [tex]
    if not tex:
        raise ValueError("tex pyramid is an empty list")
    sizes = [_check_map(t, proj, f"tex level {k}") for k, t in enumerate(tex)]
    for k in range(1, len(tex)):
        if (sizes[k - 1] % 2 or sizes[k] != sizes[k - 1] // 2 or tex[k].shape[:2] != tex[0].shape[:2]
                or tex[k].device != tex[0].device):
            raise ValueError(f"tex level {k} must be (B, C) = {tuple(tex[0].shape[:2])} of size {sizes[k - 1] / 2:g} "
                             f"(half of level {k - 1}, as projection_pyramid makes), got {tuple(tex[k].shape)}")
    return list(tex) if mip else list(tex[:1])


def _check_lod(lod: object, b: int, h: int, w: int, device) -> float | Tensor:
    """``lod`` as a Python float, or a tensor broadcastable to ``(B, 1, h, w)``."""
    if lod is None:
        return 0.0
    if not isinstance(lod, Tensor):
        return check_number(lod, "lod")
    lod = check_float(lod, "lod").to(device)
    if lod.dim() == 0:
        return lod.view(1, 1, 1, 1)
    if lod.dim() == 1 and lod.shape[0] in (1, b):
        return lod.view(-1, 1, 1, 1)
    if lod.dim() == 3 and lod.shape[0] in (1, b) and tuple(lod.shape[1:]) == (h, w):
        return lod.unsqueeze(1)
    raise ValueError(f"lod must be a number, (B,) or (B, h, w) = ({b}, {h}, {w}), got shape {tuple(lod.shape)}")


def _mip_lookup(levels: list[Tensor], d: Tensor, proj: Projection, mode: str, lod: float | Tensor) -> Tensor:
    """The mip lookup of checked levels (in the compute dtype) along unit ``d``."""
    top = len(levels) - 1

    def at(k: int) -> Tensor:
        return proj.sample(levels[k], d, "bilinear")

    if not isinstance(lod, Tensor):
        lvl = min(max(lod, 0.0), float(top))
        if mode == "linear-mipmap-nearest":
            return at(int(math.floor(lvl + 0.5)))
        k = int(math.floor(lvl))
        frac = lvl - k
        s0 = at(k)
        return s0 if frac == 0 else s0 + frac * (at(min(k + 1, top)) - s0)
    # per-pixel levels (NaN reads level 0): each level weighted by the hat function of its distance
    lvl = torch.nan_to_num(lod.to(levels[0].dtype), nan=0.0, posinf=float(top), neginf=0.0).clamp(0, top)
    if mode == "linear-mipmap-nearest":
        lvl = torch.floor(lvl + 0.5)
    out = None
    for k in range(top + 1):
        wk = (1 - (lvl - k).abs()).clamp_min(0)
        if bool((wk > 0).any()):
            v = at(k) * wk
            out = v if out is None else out + v
    return out


class ProjectionSample(nn.Module):
    """Module form of :func:`projection_sample`: ``forward(tex, dirs, mask=None, lod=None) -> (B, C, h, w)``.

    Example:
        >>> ProjectionSample("angular")(torch.rand(1, 3, 16, 16), torch.randn(1, 2, 2, 3)).shape
        torch.Size([1, 3, 2, 2])
    """

    def __init__(self, projection: str | Projection, mode: str = "bilinear") -> None:
        super().__init__()
        self.projection = get_projection(projection)
        self.mode = check_choice(mode, SAMPLE_MODES, "mode")

    def forward(self, tex: Tensor | list[Tensor], dirs: Tensor, mask: Tensor | None = None,
                lod: float | Tensor | None = None) -> Tensor:
        return projection_sample(tex, dirs, self.projection, self.mode, mask, lod)

    def extra_repr(self) -> str:
        return f"projection={self.projection.name!r}, mode={self.mode!r}"


class ProjectionConvert(nn.Module):
    """Module form of :func:`convert`: ``forward(src) -> (B, C, h, w)`` of ``to_projection`` at ``size``.

    Example:
        >>> ProjectionConvert("equirect", "mirrorball", 16)(torch.rand(1, 3, 8, 16)).shape
        torch.Size([1, 3, 16, 16])
    """

    def __init__(self, from_projection: str | Projection, to_projection: str | Projection, size: int,
                 mode: str = "bilinear", supersampling: int = AREA_SUPERSAMPLING) -> None:
        super().__init__()
        self.from_projection = get_projection(from_projection)
        self.to_projection = get_projection(to_projection)
        self.size = check_size(size, "size")
        self.mode = check_choice(mode, CONVERT_MODES, "mode")
        self.supersampling = check_size(supersampling, "supersampling")

    def forward(self, src: Tensor, mask: Tensor | None = None) -> Tensor:
        return convert(src, self.from_projection, self.to_projection, self.size, self.mode, mask,
                       self.supersampling)

    def extra_repr(self) -> str:
        return (f"{self.from_projection.name!r} -> {self.to_projection.name!r}, size={self.size}, "
                f"mode={self.mode!r}")
