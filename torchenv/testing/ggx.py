"""A float64 GGX specular reference: ``P_r`` of a closed-form sky with a small bright sun, by quadrature.

What the prefiltered specular (``torchenv.light.specular``) is checked against in the tests and benchmarks.
The reference integrates ``P_r(R) = int L D max(R.l, 0) dl / int D max(R.l, 0) dl`` of the continuous radiance
(not of a map): the smooth sky by Gauss-Legendre in the GGX angle ``psi`` (``tan(theta_h) = alpha tan(psi)``,
which makes ``D (n.h) dh`` uniform, up to the horizon) times the trapezoid rule around ``R``; the sun (a von
Mises-Fisher lobe, ``kappa = 3000``: about one degree) by Funk-Hecke (:func:`_sun_term`: both the sun and the lobe
are zonal, so their convolution is a Legendre series of 1-D quadratures), exact however narrow the lobe is
against the sun. Both converge to ~1e-9 relative at the default node counts, at every roughness down to the
mirror (the tests check it by doubling them, and against the radiance itself at r = 1e-3); roughness 0 is the
radiance itself.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchenv._runtime import constant_cache
from torchenv.core.geometry import equirect_dirs
from torchenv.testing.reference import smooth_env

__all__ = ["SUN", "EDGES", "sun_sky", "ggx_weight", "reference_specular", "sun_sky_map", "sample_directions"]

F64 = torch.float64
SUN = torch.tensor([0.3, 0.5, -0.8], dtype=F64)
SUN = SUN / SUN.norm()
SUN_KAPPA = 3000.0
SUN_PEAK = 2000.0
EDGES = slice(288, 296)  # the poles and seam directions of sample_directions()


def sun_sky(d: torch.Tensor) -> torch.Tensor:
    """Radiance ``(..., 3)`` of unit directions: :func:`smooth_env` plus a vMF sun."""
    s = torch.exp(SUN_KAPPA * ((d * SUN.to(d)).sum(-1) - 1)) * SUN_PEAK
    return smooth_env(d) + s.unsqueeze(-1) * torch.tensor([1.0, 0.9, 0.8], dtype=d.dtype)


def _frame(r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors ``(P, 3)`` orthogonal to the unit ``r (P, 3)`` and to each other."""
    helper = torch.where((r[:, 1:2].abs() < 0.9), torch.tensor([0.0, 1.0, 0.0], dtype=r.dtype),
                         torch.tensor([1.0, 0.0, 0.0], dtype=r.dtype))
    t = torch.linalg.cross(helper.expand_as(r), r)
    t = t / t.norm(dim=-1, keepdim=True)
    return t, torch.linalg.cross(r, t)


def _gl(n: int, a: float, b: float) -> tuple[torch.Tensor, torch.Tensor]:
    x, w = np.polynomial.legendre.leggauss(n)
    return torch.tensor((x + 1) / 2 * (b - a) + a, dtype=F64), torch.tensor(w / 2 * (b - a), dtype=F64)


def ggx_weight(c: torch.Tensor, alpha: float) -> torch.Tensor:
    a2 = alpha * alpha
    q = (1 + c) / 2 * (a2 - 1) + 1
    return a2 / (math.pi * q * q) * c.clamp_min(0)


def _legendre(degree: int, t: torch.Tensor) -> torch.Tensor:
    """``(degree + 1, *t.shape)``: ``P_0(t) ... P_degree(t)`` by the three-term recurrence (stable for |t| <= 1)."""
    out = [torch.ones_like(t), t]
    for n in range(1, degree):
        out.append(((2 * n + 1) * t * out[n] - n * out[n - 1]) / (n + 1))
    return torch.stack(out[: degree + 1])


def _pieces(edges: np.ndarray, nodes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Legendre nodes and weights of ``nodes`` points on each piece between consecutive ``edges``."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    lo, hi = edges[:-1, None], edges[1:, None]
    return (torch.tensor(((x + 1) / 2 * (hi - lo) + lo).ravel(), dtype=F64),
            torch.tensor((w / 2 * (hi - lo)).ravel(), dtype=F64))


@constant_cache(maxsize=4)
def _sun_coefficients(nodes: int, degree: int) -> torch.Tensor:
    """``2 pi int exp(kappa (t - 1)) P_n(t) dt``, ``n <= degree``: in ``u = 1 - t`` on 48 pieces ``1 / kappa``
    long (``exp(-48)``: nothing is left beyond)."""
    u, wu = _pieces(np.arange(49) / SUN_KAPPA, nodes)
    return 2 * math.pi * _legendre(degree, 1 - u) @ (torch.exp(-SUN_KAPPA * u) * wu)


def _sun_term(r: torch.Tensor, alpha: float, nodes: int = 24, degree: int = 512) -> torch.Tensor:
    """``int sun(l) w(R . l) dl / int w(R . l) dl`` ``(P,)`` for unit ``r (P, 3)``, by Funk-Hecke.

    Both the vMF sun and the GGX weight are zonal (functions of one angle), so their spherical convolution is
    ``sum_n (2n + 1) / (4 pi) S_n W_n P_n(SUN . R)`` with each kernel's Legendre coefficients ``2 pi int f P_n``:
    a 1-D quadrature of each kernel in its own variable, exact however narrow the lobe is against the sun (a
    tensor grid about the sun cannot resolve a lobe of a few 1e-4 rad beside its centre). The sun's coefficients
    fall as ``exp(-n^2 / (2 kappa))``: 1e-19 at ``degree = 512``. The lobe in its angle ``t`` on pieces that
    start at an eighth of its half width, double, and are at most 0.01 rad long (a twelfth of ``P_512``'s period).
    """
    cuts = set(np.arange(0.0, math.pi / 2, 0.01).tolist()) | {math.pi / 2}
    b = 1.287 * alpha / 8  # an eighth of the lobe's half width (small alpha)
    while b < math.pi / 2:
        cuts.add(b)
        b *= 2
    t, wt = _pieces(np.array(sorted(cuts)), nodes)
    s2 = torch.sin(t / 2) ** 2
    q = s2 + (1 - s2) * (alpha * alpha)  # (R.h)^2 (alpha^2 - 1) + 1 without cancellation at small alpha
    w = (alpha * alpha) / (math.pi * q * q) * torch.cos(t) * torch.sin(t) * wt
    # One recurrence for the lobe's nodes and the directions.
    p = _legendre(degree, torch.cat([torch.cos(t), (r @ SUN).clamp(-1.0, 1.0)]))
    lobe_c = 2 * math.pi * p[:, : len(t)] @ w
    n = torch.arange(degree + 1, dtype=F64)
    coef = (2 * n + 1) / (4 * math.pi) * _sun_coefficients(nodes, degree) * lobe_c / lobe_c[0]
    return SUN_PEAK * (coef @ p[:, len(t):])


def reference_specular(dirs: torch.Tensor, roughness: float, n_psi: int = 96, n_phi: int = 128,
                       n_sun: int = 24, degree: int = 512) -> torch.Tensor:
    """Float64 ``P_r`` ``(P, 3)`` of :func:`sun_sky` along unit directions ``(P, 3)`` (module docstring).

    ``n_psi`` x ``n_phi`` nodes for the sky, ``n_sun`` Gauss-Legendre nodes per piece and Legendre ``degree`` for
    the sun. Roughness 0 is :func:`sun_sky` itself.
    """
    r = dirs.to(F64)
    r = r / r.norm(dim=-1, keepdim=True)
    if roughness == 0:
        return sun_sky(r)
    alpha = roughness * roughness
    t, b = _frame(r)
    # Sky (and the normaliser): psi in [0, atan(1 / alpha)] is the upper hemisphere of R.
    psi, wpsi = _gl(n_psi, 0.0, math.atan(1.0 / alpha))
    phi = torch.arange(n_phi, dtype=F64) * (2 * math.pi / n_phi)
    theta = 2 * torch.atan(alpha * torch.tan(psi))  # angle between R and l
    dtheta = 2 * alpha / (torch.cos(psi) ** 2 + (alpha * torch.sin(psi)) ** 2)
    wt = ggx_weight(torch.cos(theta), alpha) * torch.sin(theta) * dtheta * wpsi * (2 * math.pi / n_phi)  # (n_psi,)
    st, ct = torch.sin(theta)[:, None, None], torch.cos(theta)[:, None, None]  # l: (n_psi, n_phi, P, 3)
    l_dirs = ct[..., None] * r + st[..., None] * (torch.cos(phi)[None, :, None, None] * t
                                                  + torch.sin(phi)[None, :, None, None] * b)
    norm = wt.sum() * n_phi
    sky = (smooth_env(l_dirs) * wt[:, None, None, None]).sum((0, 1))  # (P, 3)
    sun = _sun_term(r, alpha, n_sun, degree)[:, None] * torch.tensor([1.0, 0.9, 0.8], dtype=F64)
    return sky / norm + sun


def sun_sky_map(height: int) -> torch.Tensor:
    """``(1, 3, H, 2H)`` float64: :func:`sun_sky` point-sampled at the texel centres."""
    return sun_sky(equirect_dirs(height, dtype=F64)).permute(2, 0, 1).unsqueeze(0)


def sample_directions() -> torch.Tensor:
    """``(P, 3)`` unit directions: a 12 x 24 grid of the sphere, both poles, the seam (both zeros) (rows
    ``EDGES``), the sun and directions around it."""
    grid = equirect_dirs(12, dtype=F64).reshape(-1, 3)
    edges = torch.tensor([(0, 1, 0), (0, -1, 0), (-1, 0, 0.0), (-1, 0, -0.0), (-1, 0.5, 0.0), (-1, -0.7, -0.0),
                          (1e-9, 1, 0), (0, -1, 1e-9)], dtype=F64)
    t, b = _frame(SUN[None])
    near = [SUN + e * (math.cos(a) * t[0] + math.sin(a) * b[0]) for e in (0.01, 0.03, 0.06, 0.12, 0.25)
            for a in (0.0, 2.1, 4.2)]
    d = torch.cat([grid, edges, SUN[None], torch.stack(near)])
    return d / d.norm(dim=-1, keepdim=True)
