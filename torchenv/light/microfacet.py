r"""The one specular BRDF of torchenv: GGX, Smith masking-shadowing, Schlick Fresnel (``alpha = r^2``).

Every part of the lighting stack that needs the BRDF (the split-sum table :func:`~torchenv.light.brdf.brdf_lut`,
the PBR shading of :func:`~torchenv.render.shading.shade`, the sampled ``specular="importance"`` mode and the
reference :func:`~torchenv.light.montecarlo.monte_carlo_shade`) calls these functions, so they agree by
construction. The model is the one of Filament, the glTF 2.0 specification and path tracers (Mitsuba 3's rough
conductor and plastic, pbrt-v4)::

    f_spec(l, v) = D(h) G2(l, v) F(v.h) / (4 (n.l) (n.v)) = D(h) V(l, v) F(v.h),   h = (l + v) / |l + v|

    D(h)      = alpha^2 / (pi ((n.h)^2 (alpha^2 - 1) + 1)^2)                         GGX / Trowbridge-Reitz
    Lambda(x) = (sqrt(1 + alpha^2 (1 - x^2) / x^2) - 1) / 2                          Smith's GGX Lambda
    G1(x)     = 1 / (1 + Lambda(x))                                                   masking
    G2(l, v)  = 1 / (1 + Lambda(n.l) + Lambda(n.v))                                   height-correlated (Heitz 2014)
    V(l, v)   = G2 / (4 (n.l)(n.v)) = 1 / (2 ((n.l) sqrt((n.v)^2 (1 - alpha^2) + alpha^2)
                                           + (n.v) sqrt((n.l)^2 (1 - alpha^2) + alpha^2)))
    F(c)      = F0 + (1 - F0) (1 - c)^5                                               Schlick

``masking="smith"`` (the default everywhere) is the height-correlated Smith term above: the exact
masking-shadowing of a GGX surface with correlated heights, which Heitz (2014) shows is the physically right
choice and which Filament and glTF use. ``masking="smith-separable"`` is the uncorrelated product
``G1(n.l) G1(n.v)`` of the same Smith ``G1``, the term of Mitsuba 3's microfacet distribution
(``MicrofacetDistribution::G``): a named option so that comparisons with it can tell the model from the
estimator. ``masking="smith-schlick"`` is Karis' (2013) image-based-lighting approximation
``G1(x) = x / (x (1 - k) + k)``, ``k = alpha / 2``, separable: kept only for assets tuned to it (at
``n.v = 0.5``, ``alpha = 0.36`` its ``G1`` is 0.847 where Smith's is 0.918, so it is darker than a path tracer).

Sampling: :func:`sample_vndf` draws half vectors from the distribution of visible normals (Heitz 2018),
``pdf(h) = G1(n.v) max(v.h, 0) D(h) / (n.v)``, so ``pdf(l) = pdf(h) / (4 v.h)``
(:func:`vndf_pdf`). With it the estimate of a reflection is ``f (n.l) / pdf(l) = F G2 / G1(n.v)``.

All functions work in any float dtype, broadcast, and are finite (values and gradients) for every input in
their domain, the horizon ``n.l = 0`` / ``n.v = 0`` and the mirror ``alpha -> 0`` included (the visibility is
written without divisions by the cosines).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "MASKING",
    "check_masking",
    "ggx_ndf",
    "smith_lambda",
    "smith_g1",
    "smith_g2",
    "visibility",
    "fresnel_schlick",
    "tangent_frame",
    "sample_vndf",
    "vndf_pdf",
    "multiple_scattering",
]

MASKING = ("smith", "smith-separable", "smith-schlick")

# alpha^2 is kept at least this (a mirror's lobe far inside any texel; D stays a finite float32 number).
_ALPHA2_MIN = 1e-12


def _k(alpha: Tensor | float) -> Tensor | float:
    """Smith-Schlick's ``k = alpha / 2``, kept off 0 so that ``x / (x (1 - k) + k)`` is finite at ``x = 0``."""
    if isinstance(alpha, Tensor):
        return (alpha / 2).clamp_min(_ALPHA2_MIN)
    return max(float(alpha) / 2, _ALPHA2_MIN)


def check_masking(masking: object) -> str:
    """``masking`` if it names a masking-shadowing term of :data:`MASKING`, else ``ValueError`` listing them."""
    if masking not in MASKING:
        raise ValueError(f"masking must be one of {MASKING}, got {masking!r}")
    return masking  # type: ignore[return-value]


def _a2(alpha: Tensor | float) -> Tensor | float:
    if isinstance(alpha, Tensor):
        return (alpha * alpha).clamp_min(_ALPHA2_MIN)
    return max(float(alpha) ** 2, _ALPHA2_MIN)


def ggx_ndf(n_dot_h: Tensor, alpha: Tensor | float) -> Tensor:
    """GGX normal distribution ``D(h) = alpha^2 / (pi ((n.h)^2 (alpha^2 - 1) + 1)^2)`` (0 for ``n.h <= 0``).

    Example:
        >>> round(float(ggx_ndf(torch.tensor(1.0), 1.0)), 6), round(1 / math.pi, 6)  # alpha = 1: uniform
        (0.31831, 0.31831)
    """
    a2 = _a2(alpha)
    c = n_dot_h.clamp_min(0.0)
    den = c * c * (a2 - 1) + 1
    return torch.where(n_dot_h > 0, a2 / (math.pi * den * den), torch.zeros_like(den))


def smith_lambda(cos_theta: Tensor, alpha: Tensor | float) -> Tensor:
    """Smith's ``Lambda`` for GGX, ``(sqrt(1 + alpha^2 tan^2) - 1) / 2``, at ``cos_theta`` in ``(0, 1]``.

    Written as ``alpha^2 tan^2 / (2 (sqrt(1 + alpha^2 tan^2) + 1))`` (no cancellation for small slopes);
    ``cos_theta`` is clamped to ``[1e-7, 1]`` (``Lambda`` grows without bound at the horizon).
    """
    c = cos_theta.clamp(1e-7, 1.0)
    t2 = _a2(alpha) * (1 - c * c) / (c * c)
    return t2 / (2 * (torch.sqrt(1 + t2) + 1))


def smith_g1(cos_theta: Tensor, alpha: Tensor | float, masking: str = "smith") -> Tensor:
    """Masking ``G1``: Smith's ``1 / (1 + Lambda)``, or Smith-Schlick ``x / (x (1 - k) + k)``, ``k = alpha / 2``.

    Example:
        >>> round(float(smith_g1(torch.tensor(0.5), 0.36)), 3), round(float(smith_g1(torch.tensor(0.5), 0.36,
        ...     "smith-schlick")), 3)
        (0.918, 0.847)
    """
    check_masking(masking)
    if masking == "smith":
        return 1 / (1 + smith_lambda(cos_theta, alpha))
    x = cos_theta.clamp_min(0.0)
    k = _k(alpha)
    return x / (x * (1 - k) + k)


def smith_g2(n_dot_l: Tensor, n_dot_v: Tensor, alpha: Tensor | float, masking: str = "smith") -> Tensor:
    """Masking-shadowing ``G2``: height-correlated ``1 / (1 + Lambda_l + Lambda_v)``, or separable Smith-Schlick;
    0 where ``n.l <= 0``."""
    check_masking(masking)
    if masking == "smith":
        g = 1 / (1 + smith_lambda(n_dot_l, alpha) + smith_lambda(n_dot_v, alpha))
    elif masking == "smith-separable":
        g = 1 / ((1 + smith_lambda(n_dot_l, alpha)) * (1 + smith_lambda(n_dot_v, alpha)))
    else:
        g = smith_g1(n_dot_l, alpha, masking) * smith_g1(n_dot_v, alpha, masking)
    return torch.where(n_dot_l > 0, g, torch.zeros_like(g))


def visibility(n_dot_l: Tensor, n_dot_v: Tensor, alpha: Tensor | float, masking: str = "smith") -> Tensor:
    """``V = G2 / (4 (n.l) (n.v))``, finite at the horizon; 0 where ``n.l <= 0``. ``n.v`` should be > 0.

    Smith: ``0.5 / ((n.l) sqrt((n.v)^2 (1 - a2) + a2) + (n.v) sqrt((n.l)^2 (1 - a2) + a2))``;
    Smith-separable: ``1 / ((n.l + sqrt((n.l)^2 (1 - a2) + a2)) (n.v + sqrt((n.v)^2 (1 - a2) + a2)))``;
    Smith-Schlick: ``1 / (4 ((n.l)(1 - k) + k) ((n.v)(1 - k) + k))``.

    Example:
        >>> nl, nv = torch.tensor(0.7), torch.tensor(0.4)
        >>> bool(torch.isclose(visibility(nl, nv, 0.3), smith_g2(nl, nv, 0.3) / (4 * nl * nv)))
        True
    """
    check_masking(masking)
    nl = n_dot_l.clamp_min(0.0)
    nv = n_dot_v.clamp_min(0.0)
    if masking == "smith":
        a2 = _a2(alpha)
        den = nl * torch.sqrt(nv * nv * (1 - a2) + a2) + nv * torch.sqrt(nl * nl * (1 - a2) + a2)
        v = 0.5 / den.clamp_min(1e-30)
    elif masking == "smith-separable":
        a2 = _a2(alpha)
        v = 1 / ((nl + torch.sqrt(nl * nl * (1 - a2) + a2)) * (nv + torch.sqrt(nv * nv * (1 - a2) + a2)))
    else:
        k = _k(alpha)
        v = 0.25 / ((nl * (1 - k) + k) * (nv * (1 - k) + k))
    return torch.where(n_dot_l > 0, v, torch.zeros_like(v))


def fresnel_schlick(cos_theta: Tensor, f0: Tensor | float = 0.04) -> Tensor:
    """Schlick's Fresnel ``F0 + (1 - F0) (1 - cos)^5``, ``cos`` clamped to ``[0, 1]``.

    Example:
        >>> fresnel_schlick(torch.tensor([1.0, 0.0]), 0.04)
        tensor([0.0400, 1.0000])
    """
    fc = (1 - cos_theta.clamp(0.0, 1.0)) ** 5
    return f0 + (1 - f0) * fc


def tangent_frame(n: Tensor) -> tuple[Tensor, Tensor]:
    """Tangents ``(t, b)`` with ``(t, b, n)`` right-handed and orthonormal, for unit normals ``(..., 3)``: the
    local frame in which :func:`sample_vndf` works (Duff et al. 2017, "Building an Orthonormal Basis, Revisited":
    branchless, continuous except across ``n_z = 0``, finite everywhere).

    Example:
        >>> t, b = tangent_frame(torch.tensor([0.0, 0.0, -1.0]))
        >>> bool(torch.allclose(torch.linalg.cross(t, b), torch.tensor([0.0, 0.0, -1.0])))
        True
    """
    nx, ny, nz = n.unbind(-1)
    sign = torch.where(nz >= 0, torch.ones_like(nz), -torch.ones_like(nz))
    a = -1 / (sign + nz)
    c = nx * ny * a
    t = torch.stack([1 + sign * nx * nx * a, sign * c, -sign * nx], -1)
    b = torch.stack([c, sign + ny * ny * a, -ny], -1)
    return t, b


def sample_vndf(v_local: Tensor, alpha: Tensor | float, u1: Tensor, u2: Tensor) -> Tensor:
    """Half vectors drawn from GGX's visible normals of ``v`` (Heitz 2018, "Sampling the GGX Distribution of
    Visible Normals"), in the local frame where the normal is ``+z``.

    Args:
        v_local: ``(..., 3)`` unit view directions with ``z > 0`` (towards the eye).
        alpha: GGX width (isotropic), a number or a tensor broadcasting with ``v_local[..., 0]``.
        u1, u2: uniform numbers in ``[0, 1)`` of the broadcast shape.

    Returns:
        ``(..., 3)`` unit half vectors with ``z >= 0``; their density is :func:`vndf_pdf`'s ``pdf(h)``.
    """
    vx, vy, vz = v_local.unbind(-1)
    # The view direction in the hemisphere configuration (the GGX surface stretched to alpha = 1).
    vh = torch.stack([alpha * vx, alpha * vy, vz], -1)
    vh = vh / torch.linalg.vector_norm(vh, dim=-1, keepdim=True).clamp_min(1e-30)
    hx, hy, hz = vh.unbind(-1)
    lensq = hx * hx + hy * hy
    # The tangent is built from (hx, hy) only where their length is well above rounding; a view within 1e-15 of the
    # normal takes +x (any unit tangent is then orthogonal to within rounding), never an unnormalised tiny one.
    has = lensq > 1e-30
    inv = torch.rsqrt(torch.where(has, lensq, torch.ones_like(lensq)))
    t1 = torch.stack([torch.where(has, -hy * inv, torch.ones_like(hx)),
                      torch.where(has, hx * inv, torch.zeros_like(hx)), torch.zeros_like(hx)], -1)
    t2 = torch.linalg.cross(vh, t1)
    r = torch.sqrt(u1)
    phi = 2 * math.pi * u2
    p1 = r * torch.cos(phi)
    p2 = r * torch.sin(phi)
    s = 0.5 * (1 + hz)
    p2 = (1 - s) * torch.sqrt((1 - p1 * p1).clamp_min(0.0)) + s * p2
    p3 = torch.sqrt((1 - p1 * p1 - p2 * p2).clamp_min(0.0))
    nh = p1[..., None] * t1 + p2[..., None] * t2 + p3[..., None] * vh
    nx, ny, nz = nh.unbind(-1)
    h = torch.stack([alpha * nx, alpha * ny, nz.clamp_min(0.0)], -1)
    return h / torch.linalg.vector_norm(h, dim=-1, keepdim=True).clamp_min(1e-30)


def vndf_pdf(n_dot_v: Tensor, n_dot_h: Tensor, v_dot_h: Tensor, alpha: Tensor | float) -> Tensor:
    """Density per unit solid angle of the reflected ``l = reflect(-v, h)`` when ``h`` comes from
    :func:`sample_vndf`: ``G1(n.v) D(h) / (4 (n.v))`` (the ``v.h`` of the visible-normal density cancels the
    reflection's Jacobian ``1 / (4 v.h)``); 0 where ``v.h <= 0``. The visible normals are Smith's whatever the
    BRDF's masking term (the sampling is then exact for ``masking="smith"`` and importance sampling otherwise)."""
    g1 = smith_g1(n_dot_v, alpha, "smith")
    pdf = g1 * ggx_ndf(n_dot_h, alpha) / (4 * n_dot_v.clamp_min(1e-7))
    return torch.where(v_dot_h > 0, pdf, torch.zeros_like(pdf))


def multiple_scattering(f0: Tensor | float, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Energy compensation for image-based lighting (Fdez-Aguera 2019, "A Multiple-Scattering Microfacet
    Model for Real-Time Image-based Lighting"): the weights ``(single, multiple)`` of

        Lo_spec = single * P_r(R) + multiple * E(n),   single = F0 A + B,   multiple = F_ms E_ms

    with ``(A, B)`` the split-sum terms at ``(n.v, r)`` (:func:`~torchenv.light.brdf.brdf_lut`),
    ``E_ss = A + B``, ``E_ms = 1 - E_ss``, ``F_avg = F0 + (1 - F0) / 21`` and
    ``F_ms = (F0 A + B) F_avg / (1 - E_ms F_avg)``; ``P_r`` the prefiltered radiance and ``E`` the
    cosine-weighted irradiance over pi (what the diffuse term reads). The multiple-scattering lobe is that
    diffuse-like lobe ``F_ms E_ms / pi``, so a path-traced estimate of the same model adds
    ``F_ms E_ms L(l) (n.l) / pi`` to the single-scattering integrand. With ``F0 = 1`` the weights sum to 1: a
    white furnace reflects all the light.

    Example:
        >>> s, m = multiple_scattering(1.0, torch.tensor(0.6), torch.tensor(0.1))
        >>> round(float(s + m), 6)
        1.0
    """
    e_ss = a + b
    e_ms = 1 - e_ss
    f_avg = f0 + (1 - f0) / 21
    single = f0 * a + b
    # 1 - E_ms F_avg >= E_ss > 0 for a real table; the floor keeps a degenerate one (A = B = 0 at F0 = 1, where the
    # quotient is 0 / 0) finite, values and gradients.
    f_ms = single * f_avg / (1 - e_ms * f_avg).clamp_min(1e-12)
    return single, f_ms * e_ms
