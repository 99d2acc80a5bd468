r"""Filtered importance sampling of the GGX specular lobe (Křivánek and Colbert 2008, "Real-time Shading with
Filtered Importance Sampling"): the sampled ``specular="importance"`` mode of the PBR shading.

Per pixel, with the unit normal ``n``, the unit view direction ``v`` (towards the eye) and ``alpha = r^2``, the
specular radiance of the BRDF of :mod:`torchenv.light.microfacet` is

.. math::

    L_s = \int L(l)\, D(h)\, G_2(l, v)\, F(v \cdot h) / (4 (n \cdot v))\, dl
        \approx \frac1N \sum_k L(l_k)\, F(v \cdot h_k)\, \frac{G_2(n \cdot l_k, n \cdot v)}{G_1(n \cdot v)},
    \qquad l_k = 2 (v \cdot h_k) h_k - v,

with ``h_k`` drawn from the visible normals of ``v`` (:func:`~torchenv.light.microfacet.sample_vndf`, Heitz
2018), whose density of ``l`` is ``p_k = G_1(n.v) D(h_k) / (4 n.v)``
(:func:`~torchenv.light.microfacet.vndf_pdf`). With ``F_c = (1 - v.h)^5`` the Fresnel term is
``F0 (1 - F_c) + F_c``, so the estimate is two sums, ``L_s = F0 S + T`` (as the split-sum's ``F0 A + B``), and
``F0`` may vary per pixel and per channel.

**Filtered.** ``L(l_k)`` is not the map at one point but the pole-aware pyramid
(:func:`~torchenv.core.mip.pole_aware_pyramid`) at the level whose kernel covers the solid angle the sample
stands for, ``Omega_s = 1 / (N p_k)``. A level-``j`` kernel of that pyramid is ``2^j`` level-0 texels wide at
every point of the sphere (``sigma_j = 2^j sigma pi / H``), the level convention of
:mod:`torchenv.core.lod` (``log2`` of an angle in level-0 texels, ``pi / H``), so with ``Omega_p = (pi / H)^2``

.. math::

    \mathrm{lod}_k = \tfrac12 \log_2(\Omega_s / \Omega_p) + \mathrm{bias}
                   = \log_2(H / \pi) - \tfrac12 \log_2(N p_k) + \mathrm{bias},

read with one trilinear ``radial_sample(..., "linear-mipmap-linear", lod)`` over all pixels' samples (the fused
kernel on the CPU). The filter trades the noise of ``N`` samples for a blur of the lobe; ``bias`` sets the trade
(:data:`DEFAULT_LOD_BIAS`, chosen on real HDRIs: ``scripts/bench_importance.py``). Unlike the split-sum it keeps
the lobe's view-dependent stretching at grazing angles, and it needs no prefiltered levels per roughness.

**Fixed samples.** Every pixel uses the same ``N`` points ``(u1, u2)`` of a Hammersley set (:func:`hammersley`,
``u1 = (k + 1/2) / N``, ``u2`` the base-2 radical inverse of ``k``), so the result is deterministic and the
graph exports (ONNX) with the samples as constants. Under a constant map the estimate is therefore the
``N``-point quadrature of the directional albedo ``F0 A + B``: its error is that of the pattern, not noise (on
``A + B``, at most 3.5e-2, 2.2e-2 and 3.7e-3 for ``N = 8, 32, 128`` over ``r`` in ``[0.1, 1]`` and ``n.v`` in
``[0.1, 1]``, the largest at grazing views; ``tests/light/test_importance.py``).

Edge cases, all finite in values and gradients: ``n.v`` is clamped to ``[1e-4, 1]`` (grazing views);
``r = 0`` is a mirror (every sample is ``h = n``, ``l = R``, read at level 0); zero or non-finite normals are
replaced by ``v`` (the caller decides what such pixels show); samples below the horizon weigh 0.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchenv.core._checks import check_equirect, check_float, check_number, check_size, compute_dtype
from torchenv.core.sampling import PreparedTexture, _as_levels, radial_sample
from torchenv.light.microfacet import check_masking, ggx_ndf, sample_vndf, smith_g1, smith_g2, tangent_frame

__all__ = ["DEFAULT_SAMPLES", "DEFAULT_LOD_BIAS", "hammersley", "importance_specular", "ImportanceSpecular"]

DEFAULT_SAMPLES = 32
DEFAULT_LOD_BIAS = -0.5  # levels added to the footprint of Omega_s (best on real HDRIs: scripts/bench_importance.py)
_NV_MIN = 1e-4  # grazing views: the visible-normal frame needs n.v > 0
_PDF_MIN = 1e-30  # a sample of zero density (v.h <= 0) reads the coarsest level; its weight is 0 anyway
_PAIRS = 1 << 21  # pixel-sample pairs per chunk: 8 MB per float32 temporary (the fastest in the benchmark)


def hammersley(samples: int, device: torch.device | str | None = None,
               dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """The fixed pattern: ``u1 = (k + 1/2) / N`` and ``u2`` the base-2 radical inverse of ``k``, ``k < N``.

    ``u1`` sets the radius of the visible-normal disk sample, ``u2`` its angle; a low-discrepancy set makes the
    quadrature error fall about as ``1 / N`` for smooth integrands (``1 / sqrt(N)`` for random samples).

    Example:
        >>> u1, u2 = hammersley(4, dtype=torch.float64)
        >>> u1.tolist(), u2.tolist()
        ([0.125, 0.375, 0.625, 0.875], [0.0, 0.5, 0.25, 0.75])
    """
    check_size(samples, "samples")
    u2 = []
    for k in range(samples):
        x, f, i = 0.0, 0.5, k
        while i:
            x += f * (i & 1)
            i >>= 1
            f *= 0.5
        u2.append(x)
    u1 = [(k + 0.5) / samples for k in range(samples)]
    return (torch.tensor(u1, dtype=torch.float64).to(device=device, dtype=dtype),
            torch.tensor(u2, dtype=torch.float64).to(device=device, dtype=dtype))


def _levels(env: object) -> tuple[list[Tensor], Tensor | list[Tensor] | PreparedTexture]:
    """The checked equirect levels of ``env`` and what the lookup reads (the prepared texture or the levels)."""
    if isinstance(env, PreparedTexture):
        if env.kind != "equirect":
            raise ValueError(f"the importance mode reads a prepared 'equirect' texture, got a {env.kind!r} one")
        return list(env.levels), env
    levels = _as_levels(env, check_equirect, "environment")
    return levels, levels


def importance_specular(
    env: Tensor | list[Tensor] | PreparedTexture,
    normal: Tensor,
    view: Tensor,
    roughness: Tensor | float,
    samples: int = DEFAULT_SAMPLES,
    lod_bias: float = DEFAULT_LOD_BIAS,
    masking: str = "smith",
) -> tuple[Tensor, Tensor]:
    r"""The two sums ``(S, T)`` of the filtered importance-sampled specular, ``L_s = F0 S + T`` (module docstring).

    Args:
        env: the pole-aware pyramid of the map (a list of ``(1 or B, C, H_j, 2 H_j)`` levels, finest first, e.g.
            :func:`~torchenv.core.mip.pole_aware_pyramid` with its default ``sigma``), or its
            :class:`~torchenv.core.sampling.PreparedTexture` (``ShadingEnvironment.prepared("radial")``); a single
            map reads level 0 only (unfiltered: noisy). A batch of 1 serves all ``B`` views.
        normal: ``(B, h, w, 3)`` unit normals facing the eye (flip back-facing ones first).
        view: ``(B, h, w, 3)`` unit directions towards the eye.
        roughness: ``(B or 1, h, w)`` perceptual roughness ``r`` in ``[0, 1]`` (``alpha = r^2``), or a number
            (a number is checked; a tensor's values are not, as the shading checks its material buffers).
        samples: ``N >= 1`` visible-normal samples per pixel.
        lod_bias: added to every sample's level.
        masking: the BRDF's masking-shadowing term (:data:`~torchenv.light.microfacet.MASKING`); the samples are
            Smith's visible normals in every case (the weight is ``F G2 / G1_smith(n.v)``).

    Returns:
        ``(S, T)``, each ``(B, C, h, w)`` in the compute dtype of ``normal``; under a constant map ``c``,
        ``c (F0 S + T)`` is the ``N``-point quadrature of the directional albedo ``c (F0 A + B)``.

    Raises:
        ValueError: ``samples < 1``, an unknown ``masking``, a bad ``lod_bias``, shapes that disagree, or a
            prepared cube texture.

    Example:
        >>> from torchenv.core.mip import pole_aware_pyramid
        >>> env = pole_aware_pyramid(torch.ones(1, 3, 16, 32))
        >>> n = torch.tensor([0.0, 1.0, 0.0]).expand(1, 2, 2, 3)
        >>> s, t = importance_specular(env, n, n, 0.5, samples=16)
        >>> s.shape, bool(((s + t) - 0.95).abs().max() < 0.05)  # F0 = 1: the single-scattering albedo at n.v = 1
        (torch.Size([1, 3, 2, 2]), True)
    """
    samples = check_size(samples, "samples")
    lod_bias = check_number(lod_bias, "lod_bias")
    masking = check_masking(masking)
    levels, tex = _levels(env)
    check_float(normal, "normal")
    check_float(view, "view")
    if normal.dim() != 4 or normal.shape[-1] != 3:
        raise ValueError(f"normal must be (B, h, w, 3), got shape {tuple(normal.shape)}")
    b, h, w, _ = normal.shape
    if tuple(view.shape) != (b, h, w, 3):
        raise ValueError(f"view must be (B, h, w, 3) = ({b}, {h}, {w}, 3) like the normals, got {tuple(view.shape)}")
    if levels[0].shape[0] not in (1, b):
        raise ValueError(f"environment batch {levels[0].shape[0]} does not match the G-buffer batch {b} (or 1)")
    dt = compute_dtype(normal)
    n, v = normal.to(dt), view.to(dt)
    if isinstance(roughness, Tensor):
        check_float(roughness, "roughness")
        if roughness.dim() != 3 or roughness.shape[0] not in (1, b) or tuple(roughness.shape[1:]) != (h, w):
            raise ValueError(f"roughness must be a number or (B or 1, h, w) = ({b}, {h}, {w}), got "
                             f"{tuple(roughness.shape)}")
        rough = roughness.to(dt).expand(b, h, w)
    else:
        rough = torch.full((b, h, w), check_number(roughness, "roughness", 0.0, 1.0), dtype=dt, device=n.device)
    # Zero or non-finite normals: take the view as the normal, so that everything stays finite.
    bad = ~(torch.isfinite(n).all(-1, keepdim=True) & (n != 0).any(-1, keepdim=True))
    n = torch.where(bad, v, n)
    alpha = rough * rough
    t_vec, b_vec = tangent_frame(n)
    v_loc = torch.stack([(v * t_vec).sum(-1), (v * b_vec).sum(-1), (v * n).sum(-1).clamp_min(_NV_MIN)], -1)
    v_loc = v_loc / torch.linalg.vector_norm(v_loc, dim=-1, keepdim=True)
    nv = v_loc[..., 2]
    g1v = smith_g1(nv, alpha, "smith")
    # The samples' density is vndf_pdf's G1(n.v) D(h) / (4 n.v) (visible normals always have v.h > 0): its
    # per-pixel factor goes into the level once, and only D is evaluated per sample.
    tex_height = float(levels[0].shape[-2])
    lod_pixel = (math.log2(tex_height / math.pi) - 0.5 * math.log2(samples) + lod_bias
                 - 0.5 * torch.log2((g1v / (4 * nv)).clamp_min(_PDF_MIN)))
    u1_all, u2_all = hammersley(samples, n.device, dt)
    sum_s = sum_t = None
    chunk = max(1, _PAIRS // max(1, b * h * w))
    for k0 in range(0, samples, chunk):
        u1 = u1_all[k0 : k0 + chunk].view(-1, 1, 1, 1)
        u2 = u2_all[k0 : k0 + chunk].view(-1, 1, 1, 1)
        hl = sample_vndf(v_loc, alpha, u1, u2)  # (k, B, h, w, 3) in the local frame (t, b, n)
        vh = torch.linalg.vecdot(v_loc, hl)
        ll = torch.addcmul(-v_loc, hl, (2 * vh).unsqueeze(-1))  # l = reflect(-v, h), local
        lx, ly, nl = ll.unbind(-1)
        l_world = torch.addcmul(torch.addcmul(nl.unsqueeze(-1) * n, lx.unsqueeze(-1), t_vec), ly.unsqueeze(-1), b_vec)
        lod = torch.add(lod_pixel, torch.log2(ggx_ndf(hl[..., 2], alpha).clamp_min(_PDF_MIN)), alpha=-0.5)
        radiance = _lookup(tex, levels[0].shape[0], l_world, lod)  # (C, k, B, h, w)
        # Weight F G2 / G1 (the Fresnel split into F0's scale and bias): 0 below the horizon.
        ratio = smith_g2(nl, nv, alpha, masking) / g1v
        fc = 1 - vh.clamp(0.0, 1.0)
        fc2 = fc * fc
        wt = ratio * (fc2 * fc2 * fc)  # (1 - v.h)^5 by products: pow is several times slower
        ws = ratio - wt
        s_k, t_k = (radiance * ws).sum(1), (radiance * wt).sum(1)
        sum_s, sum_t = (s_k, t_k) if sum_s is None else (sum_s + s_k, sum_t + t_k)
    return (sum_s / samples).transpose(0, 1).contiguous(), (sum_t / samples).transpose(0, 1).contiguous()


def _lookup(tex, env_batch: int, dirs: Tensor, lod: Tensor) -> Tensor:
    """Trilinear lookups along ``dirs (k, B, h, w, 3)`` at ``lod (k, B, h, w)``, in one call: ``(C, k, B, h, w)``."""
    k, b, h, w, _ = dirs.shape
    if env_batch == 1:  # one map for every view: all samples of all views as the rows of one image
        out = radial_sample(tex, dirs.reshape(1, k * b * h, w, 3), "linear-mipmap-linear",
                            lod.reshape(1, k * b * h, w))
        return out.view(out.shape[1], k, b, h, w)
    # One map per view: the samples of a view as its rows.
    d = dirs.permute(1, 0, 2, 3, 4).reshape(b, k * h, w, 3)
    out = radial_sample(tex, d, "linear-mipmap-linear", lod.permute(1, 0, 2, 3).reshape(b, k * h, w))
    return out.view(b, out.shape[1], k, h, w).permute(1, 2, 0, 3, 4)


class ImportanceSpecular(nn.Module):
    """Module form of :func:`importance_specular`: ``forward(env, normal, view, roughness) -> (S, T)``.

    Example:
        >>> from torchenv.core.mip import pole_aware_pyramid
        >>> env = pole_aware_pyramid(torch.rand(1, 3, 16, 32))
        >>> n = torch.nn.functional.normalize(torch.randn(1, 4, 4, 3), dim=-1)
        >>> s, t = ImportanceSpecular(samples=8)(env, n, n, torch.rand(1, 4, 4))
        >>> s.shape
        torch.Size([1, 3, 4, 4])
    """

    def __init__(self, samples: int = DEFAULT_SAMPLES, lod_bias: float = DEFAULT_LOD_BIAS,
                 masking: str = "smith") -> None:
        super().__init__()
        self.samples = check_size(samples, "samples")
        self.lod_bias = check_number(lod_bias, "lod_bias")
        self.masking = check_masking(masking)

    def forward(self, env, normal: Tensor, view: Tensor, roughness: Tensor | float) -> tuple[Tensor, Tensor]:
        return importance_specular(env, normal, view, roughness, self.samples, self.lod_bias, self.masking)

    def extra_repr(self) -> str:
        return f"samples={self.samples}, lod_bias={self.lod_bias}, masking={self.masking!r}"
