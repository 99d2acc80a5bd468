"""A float64 GGX specular reference: ``P_r`` of a closed-form sky with a small bright sun, by quadrature.

What the prefiltered specular (``torchenv.light.specular``) is checked against in the tests and benchmarks.
The reference integrates ``P_r(R) = int L D max(R.l, 0) dl / int D max(R.l, 0) dl`` of the continuous radiance
(not of a map): the smooth sky by Gauss-Legendre in the GGX angle ``psi`` (``tan(theta_h) = alpha tan(psi)``,
which makes ``D (n.h) dh`` uniform, up to the horizon) times the trapezoid rule around ``R``; the sun (a von
Mises-Fisher lobe, ``kappa = 3000``: about one degree) in polar coordinates about its own centre, split in
``1 - cos`` at ``1, 4, 16, 64 / kappa``. Both converge to ~1e-9 relative at the default node counts (the tests
check it by doubling them).
"""

from __future__ import annotations

import math

import numpy as np
import torch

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


def reference_specular(dirs: torch.Tensor, roughness: float, n_psi: int = 96, n_phi: int = 128,
                       n_sun: int = 24) -> torch.Tensor:
    """Float64 ``P_r`` ``(P, 3)`` of :func:`sun_sky` along unit directions ``(P, 3)`` (module docstring)."""
    alpha = roughness * roughness
    r = dirs.to(F64)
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
    # Sun: polar coordinates about SUN, u = 1 - cos in pieces.
    cuts = [0.0, 1 / SUN_KAPPA, 4 / SUN_KAPPA, 16 / SUN_KAPPA, 64 / SUN_KAPPA]
    su, sb = _frame(SUN[None])
    total = torch.zeros(r.shape[0], dtype=F64)
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        u, wu = _gl(n_sun, lo, min(hi, 2.0))
        cs = 1 - u
        ss = torch.sqrt((u * (2 - u)).clamp_min(0))
        ld = cs[:, None, None] * SUN + ss[:, None, None] * (torch.cos(phi)[None, :, None] * su
                                                           + torch.sin(phi)[None, :, None] * sb)  # (n, phi, 3)
        c = ld.reshape(-1, 3) @ r.T  # (n * phi, P)
        w = ggx_weight(c, alpha).reshape(n_sun, n_phi, -1)
        total = total + (w * (torch.exp(-SUN_KAPPA * u) * wu)[:, None, None]).sum((0, 1)) * (2 * math.pi / n_phi)
    sun = SUN_PEAK * total[:, None] * torch.tensor([1.0, 0.9, 0.8], dtype=F64)
    return (sky + sun) / norm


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
