r"""A mirror ball seen by a perspective camera: the geometry of a chrome-ball photograph.

The ``mirrorball`` format of :mod:`torchenv.core.projection` is an orthographic view. A photograph is taken
from a finite distance, which changes the mapping (the ball's rim sees a whole cone of directions around the
view direction instead of one) and hides a cap behind the ball. :func:`perspective_mirrorball` gives the
:class:`~torchenv.core.projection.Projection` of such a photo, for :func:`~torchenv.core.projection.projection_sample`
and :func:`~torchenv.core.projection.convert` (masks, ``"area"`` conversions and all).

Geometry (the frame is the orthographic ball's, ``docs/conventions.md``): a unit sphere at the origin, a pinhole
camera at distance ``d > 1`` on +X looking along -X (right -Z, up +Y). The ball's silhouette subtends the full
angle ``fov = 2 alpha`` with ``sin(alpha) = 1 / d``, and the image is the square that the silhouette is
inscribed in: the image's field of view across its width is the ball's angular diameter. A pixel at disc
coordinates ``(s, t)`` (``s = 2u - 1`` right, ``t = 1 - 2v`` up, ``rho^2 = s^2 + t^2 <= 1``) looks along the ray
of angle ``beta`` from the axis, ``tan(beta) = rho tan(alpha)``; it meets the sphere at incidence ``i`` with
``sin(i) = d sin(beta)`` and reflects to the direction at angle ``theta = 2 i - beta`` from +X, in the plane of
the axis and the pixel, on the pixel's side. With ``e = sin(alpha)``, ``c = cos(alpha)`` and ``q = sqrt(c^2 + e^2
rho^2)``: ``sin(i) = rho / q``, ``cos(i) = c sqrt(1 - rho^2) / q``, ``sin(beta) = e rho / q``, ``cos(beta) = c / q``.

* The centre sees +X (the camera's direction, reflected straight back); the rim ``rho = 1`` grazes the sphere
  and sees the circle at ``alpha`` from -X.
* The cap of half-angle ``alpha`` around -X (directions behind the ball) is hidden: the image covers
  ``2 pi (1 + cos(alpha))`` of the sphere's ``4 pi``. Lookups of hidden directions read the rim (the nearest
  seen direction); :meth:`PerspectiveMirrorBall.sees` tells them apart.
* ``d omega = (sin(theta) theta'(rho) / rho) ds dt``; ``theta'`` grows like ``1 / sqrt(1 - rho^2)`` at the rim
  when ``alpha > 0``, so a rim texel subtends more than the orthographic ball's. The outermost ring of texels
  (``rho > 1 - 2 / S``) spans a band about as wide as the orthographic ball's ring does (13.7 degrees at
  S = 256 and a 30-degree ball, 14.3 orthographic; 6.9 and 7.2 at S = 1024), but around the hidden cap's circle
  instead of one point: that is the radial resolution the back keeps. A texel's solid angle is the boundary
  integral of ``G(rho) = 1 - cos(theta(rho))`` (as for every disc format), with a quadrature that absorbs the
  square root at the rim (float64 rounding).
* ``alpha -> 0`` (``d -> inf``) is the orthographic ball exactly: ``q = 1``, ``theta = 2 asin(rho)``.

From a direction back to the image there is no closed form: with the camera at a finite distance it is
Alhazen's problem, a quartic. ``theta = 2 i - asin(e sin(i))`` is solved for ``i`` by Newton's method
(``d theta / d i`` lies in ``[2 - e, 2]``: monotone and well conditioned), the last step taken with gradients,
so derivatives are the implicit function's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from torchenv.core.projection import (
    _BALL_BACK,
    _RIGHT,
    _UP,
    Projection,
    _clamp_disc,
    _disc_solid_angle,
    _disc_to_uv,
    _frame,
    _safe_ratio,
    _unframe,
    _uv_to_disc,
)

__all__ = ["PerspectiveMirrorBall", "perspective_mirrorball"]

_NEWTON_STEPS = 6  # from theta / 2 the error squares each step: below float64 rounding after 4 at any fov

# Gauss-Legendre on [0, 1] through t = 3x^2 - 2x^3: the edge integrand has a square root where an edge meets the
# rim (an end of its inside part); the substitution makes it analytic there, so 16 nodes reach float64 rounding
# (3e-13 relative on the rim's smallest slivers, against 1e-5 for plain Gauss-Legendre with 24).
_X, _W = np.polynomial.legendre.leggauss(16)
_X, _W = (_X + 1) / 2, _W / 2
_NODES = (torch.from_numpy(3 * _X**2 - 2 * _X**3), torch.from_numpy(_W * 6 * _X * (1 - _X)))


@dataclass(frozen=True)
class PerspectiveMirrorBall(Projection):
    """A photo ``(B, C, S, S)`` of a mirrored sphere by a pinhole camera, the ball's silhouette inscribed in the
    square (module docstring for the geometry).

    Attributes:
        fov_deg: the full angle the ball subtends at the camera, ``2 asin(1 / d)`` in degrees, in ``(0, 180)``:
            the image's field of view across its width, the ball filling it.
    """

    name: str = "perspective-mirrorball"
    disc: bool = True
    fov_deg: float = field(default=0.0, kw_only=True)

    def __post_init__(self) -> None:
        fov = self.fov_deg
        if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 0 < fov < 180:
            raise ValueError(f"fov_deg must be a number in (0, 180) degrees (the ball's angular diameter), got {fov!r}")
        object.__setattr__(self, "fov_deg", float(fov))

    # ------------------------------------------------------------------ the camera
    @property
    def half_angle(self) -> float:
        """``alpha``: the silhouette's angular radius, and the half-angle of the hidden cap around -X (radians)."""
        return math.radians(self.fov_deg) / 2

    @property
    def distance(self) -> float:
        """``d = 1 / sin(alpha)``: the camera's distance from the ball's centre, in ball radii."""
        return 1 / math.sin(self.half_angle)

    @property
    def covered_solid_angle(self) -> float:
        """``2 pi (1 + cos(alpha))``: the solid angle the image sees (all but the cap behind the ball)."""
        return 2 * math.pi * (1 + math.cos(self.half_angle))

    def sees(self, d: Tensor) -> Tensor:
        """Bool ``(...)``: which directions ``(..., 3)`` the ball shows (outside the hidden cap around -X)."""
        n = d.norm(dim=-1)
        return -d[..., 0] <= math.cos(self.half_angle) * n

    def _ec(self) -> tuple[float, float]:
        a = self.half_angle
        return math.sin(a), math.cos(a)

    def _theta(self, r2: Tensor) -> Tensor:
        """The reflected direction's angle from +X at squared radius ``r2`` (float64-exact formulation)."""
        e, c = self._ec()
        rho = torch.sqrt(r2)
        i = torch.atan2(rho, c * torch.sqrt((1 - r2).clamp_min(0)))
        return 2 * i - torch.atan2(e * rho, torch.full_like(rho, c))

    # ------------------------------------------------------------------ the definition
    def uv_to_dir(self, uv: Tensor) -> Tensor:
        e, c = self._ec()
        s, t = _clamp_disc(*_uv_to_disc(uv))
        r2 = s * s + t * t
        q2 = c * c + e * e * r2
        q = torch.sqrt(q2)
        cos_i = c * torch.sqrt((1 - r2).clamp_min(0)) / q
        cos_2i = 1 - 2 * r2 / q2
        side = 2 * c * cos_i / q2 - cos_2i * e / q  # sin(theta) / rho: finite at the centre
        along = cos_2i * c / q + 2 * e * r2 * cos_i / q2  # cos(theta)
        return _unframe(side * s, side * t, along, _RIGHT, _UP, _BALL_BACK)

    def dir_to_uv(self, d: Tensor) -> Tensor:
        e, c = self._ec()
        a, b, back = _frame(d, _RIGHT, _UP, _BALL_BACK)
        ca, cb, q, _ = _safe_ratio(a, b)
        # abs: as the orthographic ball's (exported graphs have no signed zeros); hidden directions -> the rim.
        theta = torch.atan2(q, back).abs().clamp(max=math.pi - self.half_angle)

        def step(i: Tensor) -> Tensor:  # one Newton step on 2 i - asin(e sin i) = theta
            si = torch.sin(i)
            cb_ = torch.sqrt((1 - (e * si) ** 2).clamp_min(1e-30))
            return i - (2 * i - torch.asin(e * si) - theta) / (2 - e * torch.cos(i) / cb_)

        with torch.no_grad():
            i = theta / 2
            for _ in range(_NEWTON_STEPS - 1):
                i = step(i).clamp(0, math.pi / 2)
        i = step(i.detach()).clamp(0, math.pi / 2)  # with gradients: d i / d theta = 1 / g'(i), the implicit one
        si = torch.sin(i)
        rho = si * c / torch.sqrt(1 - (e * si) ** 2)  # sin(i) = rho / q solved for rho
        return _disc_to_uv(rho * ca, rho * cb)

    def valid_mask(self, size: int) -> Tensor:
        """``(S, S)`` bool: texels whose footprint meets the open disc (those of positive solid angle), from the
        texel's nearest point to the centre: a lookup needs no solid-angle table."""
        edges = -1 + 2 * torch.arange(size + 1, dtype=torch.float64) / size
        near = torch.clamp(torch.zeros(size, dtype=torch.float64), edges[:-1], edges[1:]) ** 2
        return (near.view(-1, 1) + near.view(1, -1)) < 1

    def texel_solid_angle(self, size: int) -> Tensor:
        e, c = self._ec()
        limit = (2 - e) ** 2 / (2 * c * c)  # G / rho^2 at the centre: theta ~ (2 - e) rho / c

        def g_over_r2(r2: Tensor) -> Tensor:
            on = r2 > 0
            r2s = torch.where(on, r2, torch.ones_like(r2))
            g = 2 * torch.sin(self._theta(r2s) / 2) ** 2  # 1 - cos(theta), without cancellation near the centre
            return torch.where(on, g / r2s, torch.full_like(r2, limit))

        return _disc_solid_angle(size, g_over_r2, 1 + c, nodes=_NODES)


def perspective_mirrorball(fov_deg: float | None = None, *, distance: float | None = None) -> PerspectiveMirrorBall:
    r"""The :class:`~torchenv.core.projection.Projection` of a mirror-ball photo taken by a perspective camera.

    Give one of ``fov_deg`` (the full angle the ball subtends at the camera, which is the square image's field
    of view when the ball fills it, as the image must: crop the photo to the ball's bounding square) or
    ``distance`` (the camera's distance from the ball's centre in ball radii, ``d = 1 / sin(fov / 2)``). The
    orthographic ``"mirrorball"`` is the limit ``fov -> 0``. Geometry, coverage and solid angles: the module
    docstring.

    Args:
        fov_deg: in ``(0, 180)`` degrees.
        distance: ``> 1``.

    Returns:
        A :class:`PerspectiveMirrorBall` (named ``"perspective-mirrorball"``): pass it as the projection of
        :func:`~torchenv.core.projection.projection_sample`, :func:`~torchenv.core.projection.convert` and their
        modules; ``mask=`` works as for the orthographic ball.

    Raises:
        ValueError: neither or both given, or a value out of range.

    Example:
        >>> from torchenv.core.projection import convert
        >>> ball = perspective_mirrorball(fov_deg=20.0)
        >>> round(ball.distance, 3), round(ball.covered_solid_angle / (4 * math.pi), 4)
        (5.759, 0.9924)
        >>> convert(torch.rand(1, 3, 32, 32), ball, "equirect", 16).shape
        torch.Size([1, 3, 16, 32])
    """
    if (fov_deg is None) == (distance is None):
        raise ValueError("give exactly one of fov_deg (the ball's angular diameter) and distance (in ball radii)")
    if distance is not None:
        if isinstance(distance, bool) or not isinstance(distance, (int, float)) or not 1 < distance < math.inf:
            raise ValueError(f"distance must be a finite number > 1 (ball radii from the centre), got {distance!r}")
        fov_deg = math.degrees(2 * math.asin(1 / distance))
    return PerspectiveMirrorBall(fov_deg=fov_deg)
