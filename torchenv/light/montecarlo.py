r"""Brute-force Monte-Carlo shading with :class:`~torchenv.light.sampler.EnvironmentSampler`: the reference the
split-sum shading is compared with.

The outgoing radiance of a surface point with normal ``n`` seen along ``v`` (towards the eye), lit by the map
``L``, for the material of the PBR shading (Lambertian diffuse plus GGX specular with Smith-Schlick masking
``k = alpha / 2`` and Schlick's Fresnel, ``alpha = r^2``, ``F0 = lerp(0.04, albedo, metallic)``)::

    Lo = integral L(l) [ albedo (1 - metallic) / pi + D(h) G(l, v) F(v.h) / (4 (n.l) (n.v)) ] max(n.l, 0) dl

estimated with ``N`` directions ``l_k`` drawn by the sampler (density ``p_k`` per unit solid angle,
proportional to luminance)::

    Lo ~ (1 / N) sum_k L(l_k) f(l_k, v) max(n.l_k, 0) / p_k

With ``Fc = (1 - v.h)^5`` the Fresnel term is ``F0 (1 - Fc) + Fc``, so the estimate is three weighted sums per
pixel (diffuse, ``F0``'s scale and its bias, as in the split-sum ``F0 A + B``), each one matrix product over the
samples. All pixels share the same ``N`` samples (the map is looked up once per sample, nearest texel: the
sampler's density is constant over each texel, so that the estimate is unbiased for the map as it is stored).
The result converges to the exact integral as ``N`` grows (error about ``1 / sqrt(N)``); it is a reference, not
a fast path.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchenv.core._checks import check_float, check_memory, check_size
from torchenv.core.geometry import normalize
from torchenv.core.sampling import radial_sample
from torchenv.light.sampler import EnvironmentSampler

__all__ = ["monte_carlo_shade"]

_PAIRS = 1 << 22  # pixel-sample pairs per pass: about 16 MB per float32 temporary


def _material(x: Tensor | float, name: str, b: int, channels: int, hw: tuple[int, int], like: Tensor) -> Tensor:
    """``x`` as ``(B, channels, h, w)`` in ``like``'s dtype, checked to be in ``[0, 1]``."""
    t = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    if t.dim() == 0:
        t = t.expand(b, channels, *hw)
    elif t.dim() != 4 or t.shape[0] not in (1, b) or t.shape[1] not in (1, channels) or tuple(t.shape[2:]) != hw:
        raise ValueError(f"{name} must be a float or (B, {channels}, {hw[0]}, {hw[1]}), got shape {tuple(t.shape)}")
    if not bool(((t >= 0) & (t <= 1)).all()):  # NaN fails too
        raise ValueError(f"{name} must lie in [0, 1] (no NaN)")
    return t.expand(b, channels, *hw)


def monte_carlo_shade(
    sampler: EnvironmentSampler,
    env: Tensor,
    normal: Tensor,
    mask: Tensor,
    rays: Tensor,
    albedo: Tensor | float = 1.0,
    roughness: Tensor | float = 0.5,
    metallic: Tensor | float = 1.0,
    samples: int = 4096,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Shade a G-buffer by Monte-Carlo integration over the environment (see the module docstring).

    Args:
        sampler: ``EnvironmentSampler(env)`` (built once per map and reused).
        env: ``(B or 1, C, H, 2H)`` the map the sampler was built from (looked up at the sampled directions).
        normal: ``(B, 3, h, w)`` world-space normals (normalised here).
        mask: ``(B, 1, h, w)`` coverage; pixels with ``mask <= 0.5`` are 0.
        rays: ``(B or 1, h, w, 3)`` view directions from the eye.
        albedo: a float or ``(B, 1 or C, h, w)`` in ``[0, 1]``.
        roughness: a float or ``(B, 1, h, w)`` in ``(0, 1]`` (``r = 0`` is a mirror: a delta no sampler draws).
        metallic: a float or ``(B, 1, h, w)`` in ``[0, 1]``.
        samples: ``N``, directions per map (shared by all its pixels).
        generator: for the sampler's draws.

    Returns:
        ``(B, C, h, w)`` float32 (float64 for float64 inputs) radiance, 0 outside the mask.

    Example:
        >>> env = torch.ones(1, 3, 8, 16)
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
        >>> rays = torch.tensor([0.0, 0.0, -1.0]).expand(1, 2, 2, 3)
        >>> out = monte_carlo_shade(EnvironmentSampler(env), env, n, torch.ones(1, 1, 2, 2), rays, metallic=0.0,
        ...                         roughness=1.0, generator=torch.Generator().manual_seed(0))
        >>> out.shape, bool((out - 1).abs().max() < 0.1)   # white Lambertian + a little specular, under L = 1
        (torch.Size([1, 3, 2, 2]), True)
    """
    if not isinstance(sampler, EnvironmentSampler):
        raise TypeError(f"sampler must be an EnvironmentSampler, got {type(sampler).__name__}")
    check_float(env, "env")
    check_float(normal, "normal")
    if normal.dim() != 4 or normal.shape[1] != 3:
        raise ValueError(f"normal must be (B, 3, h, w), got shape {tuple(normal.shape)}")
    b, _, h, w = normal.shape
    if env.dim() != 4 or env.shape[0] not in (1, b) or tuple(env.shape[2:]) != sampler.shape:
        raise ValueError(f"env must be (B or 1, C, {sampler.shape[0]}, {sampler.shape[1]}), the sampler's map, "
                         f"got shape {tuple(env.shape)}")
    if sampler.batch not in (1, b) or sampler.batch != env.shape[0]:
        raise ValueError(f"the sampler holds {sampler.batch} maps but env has {env.shape[0]} (and the G-buffer {b})")
    if tuple(mask.shape) not in ((b, 1, h, w), (b, h, w)):
        raise ValueError(f"mask must be (B, 1, h, w) = {(b, 1, h, w)}, got shape {tuple(mask.shape)}")
    if rays.dim() != 4 or rays.shape[0] not in (1, b) or tuple(rays.shape[1:]) != (h, w, 3):
        raise ValueError(f"rays must be (B or 1, {h}, {w}, 3), got shape {tuple(rays.shape)}")
    check_size(samples, "samples")
    dtype = torch.float64 if normal.dtype == torch.float64 else torch.float32
    c = env.shape[1]
    like = normal.to(dtype)
    alb = _material(albedo, "albedo", b, c, (h, w), like)
    rough = _material(roughness, "roughness", b, 1, (h, w), like)
    metal = _material(metallic, "metallic", b, 1, (h, w), like)
    if bool((rough <= 0).any()):
        raise ValueError("roughness must be > 0 for Monte-Carlo shading (r = 0 is a mirror: use the lookup)")

    check_memory(_shade_bytes(b, c, h * w, sampler.batch, samples, dtype.itemsize),
                 f"Monte-Carlo shading of {b} x {h} x {w} pixels with {samples} samples", like.device)
    dirs, pdf = sampler.sample(samples, generator)  # (Bs, N, 3), (Bs, N)
    dirs, pdf = dirs.to(dtype), pdf.to(dtype)
    radiance = radial_sample(env.to(dtype), dirs[:, None], "nearest")[:, :, 0]  # (Bs, C, N)
    weight = (radiance / (pdf[:, None] * samples)).transpose(1, 2)  # (Bs, N, C): L_k / (N p_k)

    n, valid = normalize(like.permute(0, 2, 3, 1))  # (B, h, w, 3); zero normals: not shaded
    v = normalize(-rays.to(dtype))[0].expand(b, h, w, 3)
    inside = (mask.reshape(b, h, w) > 0.5) & valid
    out = like.new_zeros(b, c, h * w)
    step = max(1, _PAIRS // samples)
    for k in range(b):
        kb = 0 if sampler.batch == 1 else k
        idx = inside[k].reshape(-1).nonzero().squeeze(1)
        nk, vk = n[k].reshape(-1, 3)[idx], v[k].reshape(-1, 3)[idx]
        alpha = rough[k, 0].reshape(-1)[idx] ** 2
        diffuse = (alb[k].reshape(c, -1)[:, idx] * (1 - metal[k, 0].reshape(-1)[idx])).T  # (P, C)
        f0 = torch.lerp(torch.full_like(diffuse, 0.04), alb[k].reshape(c, -1)[:, idx].T,
                        metal[k, 0].reshape(-1)[idx, None])
        for s in range(0, idx.numel(), step):
            sl = slice(s, s + step)
            cos_d, scale, bias = _integrals(nk[sl], vk[sl], alpha[sl], dirs[kb])
            wk = weight[kb]
            lo = (cos_d @ wk) * (diffuse[sl] / math.pi) + (scale @ wk) * f0[sl] + bias @ wk
            out[k, :, idx[sl]] = lo.T
    return out.view(b, c, h, w)


def _shade_bytes(b: int, c: int, pixels: int, bs: int, samples: int, itemsize: int) -> int:
    """Peak memory of :func:`monte_carlo_shade`: the sampler's draws (``EnvironmentSampler.sample``), the
    looked-up radiance and weights per sample, the per-pixel buffers (materials, normals, views, output), and a
    chunk's ``(P, N)`` integrands (about 20 of them)."""
    draws = bs * samples * (160 + 4 * c * itemsize)
    per_pixel = b * pixels * (4 * c + 16) * itemsize
    return draws + per_pixel + 20 * min(_PAIRS, max(1, pixels) * samples) * itemsize


def _integrals(n: Tensor, v: Tensor, alpha: Tensor, l: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # noqa: E741
    """``(P, N)`` integrands of ``P`` pixels at ``N`` light directions: ``max(n.l, 0)``, and the specular
    ``D G / (4 n.v) [n.l > 0]`` split into ``F0``'s scale ``(1 - Fc)`` and bias ``Fc``."""
    nl = n @ l.T
    vl = v @ l.T
    nv = (n * v).sum(-1, keepdim=True).clamp_min(1e-4)  # grazing and back-facing views as the split-sum's table
    half_sq = (2 + 2 * vl).clamp_min(1e-12)  # |v + l|^2
    nh = (nv + nl) * torch.rsqrt(half_sq)
    vh = torch.sqrt(half_sq * 0.25)
    a2 = (alpha * alpha)[:, None]
    den = nh * nh * (a2 - 1) + 1
    d = a2 / (math.pi * den * den)
    k = alpha[:, None] / 2
    lit = nl > 0
    nl_pos = torch.where(lit, nl, torch.zeros_like(nl))
    g = nl_pos / (nl_pos * (1 - k) + k) * (nv / (nv * (1 - k) + k))
    spec = torch.where(lit, d * g / (4 * nv), torch.zeros_like(nl))
    fc = (1 - vh).clamp_min(0) ** 5
    bias = spec * fc
    return nl_pos, spec - bias, bias
