r"""Monte-Carlo shading with multiple importance sampling: the reference the fast shading modes are compared with.

The outgoing radiance of a surface point with normal ``n`` seen along ``v`` (towards the eye), lit by the map
``L``, for the material of the PBR shading (Lambertian diffuse plus the GGX specular of
:mod:`torchenv.light.microfacet`, ``alpha = r^2``, ``F0 = lerp(0.04, albedo, metallic)``)::

    Lo = I_spec + I_diff
    I_spec = integral L(l) D(h) V(l, v) F(v.h) (n.l)+ dl                 (V: the ``masking`` term's visibility)
    I_diff = integral L(l) (albedo (1 - metallic) + m) / pi (n.l)+ dl   (m = F_ms E_ms with ``multiscatter``)

``m`` is the multiple-scattering lobe of Fdez-Aguera (2019) (:func:`~torchenv.light.microfacet.multiple_scattering`
with ``(A, B)`` of :func:`~torchenv.light.brdf.brdf_integral` at the pixel's ``(n.v, r)``), 0 without it.

**Estimator.** Each of the ``N`` sample indices ``k`` draws one direction from each of three strategies:
the environment's luminance (:class:`~torchenv.light.sampler.EnvironmentSampler`, density ``p_e``), GGX's
visible normals (Heitz 2018, :func:`~torchenv.light.microfacet.sample_vndf`, density ``p_s`` of
:func:`~torchenv.light.microfacet.vndf_pdf`) and the cosine lobe (``p_d = (n.l) / pi``). ``I_spec`` is
estimated from the ``e`` and ``s`` draws, ``I_diff`` from the ``e`` and ``d`` draws, each pair combined by
Veach's **power heuristic** (``beta = 2``)::

    X_k = L(e) [w(p_e, p_s) f_spec (n.e) + w(p_e, p_d) kd (n.e) / pi] / p_e(e)
        + L(s) w(p_s, p_e) f_spec (n.s) / p_s(s)  +  L(d) w(p_d, p_e) kd,        w(p, q) = p^2 / (p^2 + q^2)
    Lo ~ (1 / N) sum_k X_k

The weights of each pair sum to one at every direction, so the estimate is unbiased. The power heuristic rather
than the balance one: under a real map one strategy is usually far better than the other (the sun for a rough
lobe, the lobe for a sharp reflection of a dim sky) and the power heuristic hands it more of the weight, which
lowers the variance in exactly those cases (Veach 1997, 9.2.4); it is also what Mitsuba's path tracer uses, so
the two references have the same kind of noise. The map is looked up **as stored**: the radiance of the texel
holding the direction (:meth:`~EnvironmentSampler.texel`, the rule of the sampler's piecewise-constant density),
so the estimate is unbiased for the piecewise-constant map (no interpolation between texels).

**Independent samples** (``independent=True``, the default): every pixel draws its own ``3N`` directions, so the
error is independent noise from pixel to pixel and averages out over an object (the mean over ``P`` pixels has
``1 / sqrt(P)`` of a pixel's error: mean energies converge with it). With ``independent=False`` all pixels of a
map share the environment draws and the uniforms of the two lobes' draws: the error is then smooth across the
image (neighbouring pixels err alike, as a low-frequency bias would look), and the environment's draws and
their lookups are made once per map instead of once per pixel. With a batch of maps, independent draws are made
for every map of the sampler at each chunk and each pixel uses its own map's (a batch of one map wastes none).

**Error.** The ``X_k`` of a pixel are independent and identically distributed, so the standard error of its
estimate is ``sigma / sqrt(N)`` with ``sigma^2`` their variance: ``return_error=True`` also returns that
estimate, ``sqrt(sum (X_k - mean)^2 / (N (N - 1)))`` per pixel and channel. The error falls as ``N^(-1/2)``:
each 4x more samples gains 6.02 dB of PSNR, 10x gains 10 dB. Measured (``scripts/bench_mitsuba.py``,
``docs/benchmarks.md``) on a sphere of 64 x 64 pixels under a real sunset HDRI, r = 0.3 conductor, log-PSNR of
one seed against an independent 2^14-sample image: 2^8 samples 46.3 dB, 2^10 52.5 dB, 2^12 57.3 dB (the last
held back by the 2^14 image's own noise), the returned standard errors (rms 0.036, 0.018, 0.0087) matching the
measured rms errors (0.037, 0.018, and 0.012 with that image's noise in it). So ``P`` dB needs about
``2^8 * 4^((P - 46) / 6)`` samples there; sharper lobes under brighter suns need more, and the returned error
says how far a given image is.

**Gradients**: the samples and their densities and MIS weights are held fixed (detached) and the integrand
``L f (n.l)`` is differentiated, which is an unbiased estimate of the gradient of the integral with respect to
the map's texels and the materials (the weights sum to one at every fixed direction). With respect to the map,
albedo and metallic the draws do not move, so this is the exact derivative of the estimate (float64
``gradcheck``, with and without ``multiscatter``). The visible-normal draws move with the roughness, and through
the stored map's texel edges the estimate jumps with them; the roughness gradient is therefore the unbiased
fixed-draw estimate, not the derivative of the noisy image (tested against the quadrature's). The compensation's
``(A, B)`` are differentiated in roughness by central differences of the quadrature (``n.v`` is held fixed). The
sampler is built from the map's values and keeps no graph.

It is a reference, not a fast path: ``3N`` lookups per pixel (``2N`` where the diffuse-like weight is zero and
no gradient is asked for).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchenv.core._checks import check_float, check_memory, check_size
from torchenv.core.geometry import normalize
from torchenv.light.brdf import brdf_integral
from torchenv.light.microfacet import (
    check_masking,
    fresnel_schlick,
    ggx_ndf,
    multiple_scattering,
    sample_vndf,
    tangent_frame,
    visibility,
    vndf_pdf,
)
from torchenv.light.sampler import EnvironmentSampler

__all__ = ["monte_carlo_shade"]

_PAIRS = 1 << 17  # pixel-sample pairs per pass: about 0.5 MB per float32 (P, K) temporary, 1.5 MB per (P, K, 3)
_NV_MIN = 1e-4  # grazing views: n.v is clamped here (the split-sum table's domain is n.v > 0)
_DIFF_STEP = 1e-4  # roughness step of the central differences of (A, B)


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


class _SplitSum(torch.autograd.Function):
    """``(A, B)`` of the quadrature at ``(n.v, r)``, differentiable in ``r`` by central differences (the
    quadrature has fixed nodes, so it is a smooth function of ``r``; the step's error is about ``1e-8``)."""

    @staticmethod
    def forward(ctx, nv: Tensor, r: Tensor, masking: str) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        a, b = brdf_integral(nv, r, masking=masking)
        ctx.save_for_backward(nv, r)
        ctx.masking = masking
        return a.to(r.device, r.dtype), b.to(r.device, r.dtype)

    @staticmethod
    def backward(ctx, ga: Tensor, gb: Tensor) -> tuple[None, Tensor, None]:  # type: ignore[override]
        nv, r = ctx.saved_tensors
        lo = (r.detach().double() - _DIFF_STEP).clamp_min(0.0)
        hi = (r.detach().double() + _DIFF_STEP).clamp_max(1.0)
        a0, b0 = brdf_integral(nv, lo, masking=ctx.masking)
        a1, b1 = brdf_integral(nv, hi, masking=ctx.masking)
        step = (hi - lo).cpu()
        da = ((a1 - a0) / step).to(r.device, r.dtype)
        db = ((b1 - b0) / step).to(r.device, r.dtype)
        return None, ga * da + gb * db, None


def _power(p: Tensor, q: Tensor) -> Tensor:
    """Power-heuristic weight ``p^2 / (p^2 + q^2)`` of the strategy with density ``p`` (0 where ``p = 0``)."""
    pos = p > 0
    ratio = q / torch.where(pos, p, torch.ones_like(p))
    return torch.where(pos, 1 / (1 + ratio * ratio), torch.zeros_like(p))


def _safe_div(x: Tensor, p: Tensor) -> Tensor:
    return torch.where(p > 0, x / torch.where(p > 0, p, torch.ones_like(p)), torch.zeros_like(x))


def _shade_bytes(b: int, c: int, pixels: int, bs: int, samples: int, independent: bool, itemsize: int) -> int:
    """Peak memory of :func:`monte_carlo_shade`: the shared draws (environment draws of every map, the lobes'
    uniforms, their radiance), the per-pixel buffers (materials, frames, accumulators, outputs), and one chunk's
    per-pair temporaries (about 40 scalars and 12 per channel)."""
    shared = 0 if independent else bs * samples * (160 + (4 + c) * itemsize) + samples * 4 * itemsize
    draws = bs * min(_PAIRS, max(1, pixels) * samples) * 160 if independent else 0
    per_pixel = b * pixels * (6 * c + 24) * itemsize
    return shared + draws + per_pixel + min(_PAIRS, max(1, pixels) * samples) * (40 + 12 * c) * itemsize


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
    *,
    masking: str = "smith",
    multiscatter: bool = False,
    independent: bool = True,
    return_error: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Shade a G-buffer by Monte-Carlo integration over the environment (see the module docstring).

    Args:
        sampler: ``EnvironmentSampler(env)`` (built once per map and reused).
        env: ``(B or 1, C, H, 2H)`` the map the sampler was built from (looked up at the sampled directions).
        normal: ``(B, 3, h, w)`` world-space normals (normalised here; back-facing ones are flipped toward the
            eye, as the PBR shading does; zero ones are not shaded).
        mask: ``(B, 1, h, w)`` coverage; pixels with ``mask <= 0.5`` are 0.
        rays: ``(B or 1, h, w, 3)`` view directions from the eye.
        albedo: a float or ``(B, 1 or C, h, w)`` in ``[0, 1]``.
        roughness: a float or ``(B, 1, h, w)`` in ``[0, 1]`` (``r = 0``, the mirror, is estimated by the
            visible-normal draws alone: every one of them is the mirror direction).
        metallic: a float or ``(B, 1, h, w)`` in ``[0, 1]``.
        samples: ``N``, draws per strategy and pixel (``3N`` directions per pixel in all).
        generator: for all the draws; the image depends only on its state (and the arguments).
        masking: the specular masking-shadowing term, one of
            :data:`~torchenv.light.microfacet.MASKING` (``"smith"``: height-correlated Smith, the default).
        multiscatter: add Fdez-Aguera's multiple-scattering lobe ``F_ms E_ms / pi`` (energy compensation).
        independent: every pixel draws its own directions (True), or all pixels of a map share them (False).
        return_error: also return the standard error of each pixel's estimate (needs ``samples >= 2``).

    Returns:
        ``(B, C, h, w)`` float32 (float64 for float64 normals) radiance, 0 outside the mask; with
        ``return_error``, ``(radiance, standard_error)`` of the same shape.

    Raises:
        TypeError / ValueError: a wrong type, shape or range (the expected one is named); ``multiscatter`` with
        a masking term the split-sum quadrature does not provide.

    Example:
        >>> env = torch.ones(1, 3, 8, 16)
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
        >>> rays = torch.tensor([0.0, 0.0, -1.0]).expand(1, 2, 2, 3)
        >>> out, err = monte_carlo_shade(EnvironmentSampler(env), env, n, torch.ones(1, 1, 2, 2), rays,
        ...                              metallic=0.0, roughness=1.0, samples=1024, return_error=True,
        ...                              generator=torch.Generator().manual_seed(0))
        >>> out.shape, bool((out - 1).abs().max() < 0.1), bool(err.max() < 0.02)  # Lambert + a little GGX, L = 1
        (torch.Size([1, 3, 2, 2]), True, True)
    """
    if not isinstance(sampler, EnvironmentSampler):
        raise TypeError(f"sampler must be an EnvironmentSampler, got {type(sampler).__name__}")
    check_float(env, "env")
    check_float(normal, "normal")
    check_float(rays, "rays")
    if normal.dim() != 4 or normal.shape[1] != 3:
        raise ValueError(f"normal must be (B, 3, h, w), got shape {tuple(normal.shape)}")
    b, _, h, w = normal.shape
    if env.dim() != 4 or env.shape[0] not in (1, b) or tuple(env.shape[2:]) != sampler.shape:
        raise ValueError(f"env must be (B or 1, C, {sampler.shape[0]}, {sampler.shape[1]}), the sampler's map, "
                         f"got shape {tuple(env.shape)}")
    if sampler.batch not in (1, b) or sampler.batch != env.shape[0]:
        raise ValueError(f"the sampler holds {sampler.batch} maps but env has {env.shape[0]} (and the G-buffer {b})")
    if not isinstance(mask, Tensor) or tuple(mask.shape) not in ((b, 1, h, w), (b, h, w)):
        raise ValueError(f"mask must be a (B, 1, h, w) = {(b, 1, h, w)} tensor, got "
                         f"{tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__}")
    if rays.dim() != 4 or rays.shape[0] not in (1, b) or tuple(rays.shape[1:]) != (h, w, 3):
        raise ValueError(f"rays must be (B or 1, {h}, {w}, 3), got shape {tuple(rays.shape)}")
    check_size(samples, "samples")
    check_masking(masking)
    for flag, name in ((multiscatter, "multiscatter"), (independent, "independent"), (return_error, "return_error")):
        if not isinstance(flag, bool):
            raise TypeError(f"{name} must be a bool, got {type(flag).__name__}")
    if return_error and samples < 2:
        raise ValueError(f"return_error needs samples >= 2 (a variance from one draw is undefined), got {samples}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    dtype = torch.float64 if normal.dtype == torch.float64 else torch.float32
    dev = normal.device
    c = env.shape[1]
    like = normal.to(dtype)
    alb = _material(albedo, "albedo", b, c, (h, w), like)
    rough = _material(roughness, "roughness", b, 1, (h, w), like)
    metal = _material(metallic, "metallic", b, 1, (h, w), like)
    if env.device != dev or rays.device != dev or mask.device != dev or sampler.device != dev:
        raise ValueError(f"env, normal, mask, rays and the sampler must be on one device, got {env.device}, {dev}, "
                         f"{mask.device}, {rays.device}, {sampler.device}")

    check_memory(_shade_bytes(b, c, h * w, sampler.batch, samples, independent, dtype.itemsize),
                 f"Monte-Carlo shading of {b} x {h} x {w} pixels with {samples} samples", dev)
    # Texels as (map, H * W, C) rows for the lookups (the gathers keep the graph to the map's texels).
    texels = env.to(dtype).flatten(2).transpose(1, 2)
    density = sampler.density
    k_chunk = min(samples, _PAIRS)
    shared = None
    if not independent:
        dirs_e, pdf_e = sampler.sample(samples, generator)
        uniforms = torch.rand(samples, 4, generator=generator, device=dev, dtype=dtype)
        shared = (dirs_e.to(dtype), pdf_e.to(dtype), uniforms)

    n, valid = normalize(like.permute(0, 2, 3, 1))  # (B, h, w, 3); zero normals: not shaded
    v = normalize(-rays.to(dtype))[0].expand(b, h, w, 3)
    inside = (mask.reshape(b, h, w) > 0.5) & valid
    out = like.new_zeros(b, c, h * w)
    err = like.new_zeros(b, c, h * w) if return_error else None
    for k in range(b):
        kb = 0 if sampler.batch == 1 else k
        idx = inside[k].reshape(-1).nonzero().squeeze(1)
        if idx.numel() == 0:
            continue
        nk, vk = n[k].reshape(-1, 3)[idx], v[k].reshape(-1, 3)[idx]
        cos = (nk * vk).sum(-1, keepdim=True)
        nk = torch.where(cos < 0, -nk, nk)  # back-facing normals toward the eye, as the PBR shading
        cos = cos.abs()
        vk = normalize(vk + (cos.clamp_min(_NV_MIN) - cos) * nk)[0]  # grazing views lifted to n.v = _NV_MIN
        nv = (nk * vk).sum(-1).clamp(_NV_MIN, 1.0)
        r = rough[k, 0].reshape(-1)[idx]
        base = alb[k].reshape(c, -1)[:, idx].T  # (P, C)
        mk = metal[k, 0].reshape(-1)[idx, None]
        kd = base * (1 - mk)
        f0 = torch.lerp(torch.full_like(base, 0.04), base, mk)
        if multiscatter:
            a_ss, b_ss = _SplitSum.apply(nv.detach().double().cpu(), r, masking)
            kd = kd + multiple_scattering(f0, a_ss[:, None], b_ss[:, None])[1]
        diffuse = bool(kd.requires_grad) or bool((kd != 0).any())  # cosine draws only where they can count
        gather = _Lookup(texels[kb], density[kb], sampler, dtype)
        pix = _Pixels(nk, vk, nv, r * r, f0, kd)
        p_chunk = max(1, _PAIRS // k_chunk)
        for s in range(0, idx.numel(), p_chunk):
            sl = slice(s, s + p_chunk)
            chunk = pix.slice(sl)
            total = torch.zeros_like(chunk.f0)
            squares = torch.zeros(chunk.f0.shape, dtype=torch.float64, device=dev)
            for q in range(0, samples, k_chunk):
                kk = min(k_chunk, samples - q)
                if shared is None:
                    pc = chunk.f0.shape[0]
                    de, pe = sampler.sample(pc * kk, generator)
                    de, pe = de[kb].to(dtype).view(pc, kk, 3), pe[kb].to(dtype).view(pc, kk)
                    u = torch.rand(pc, kk, 4, generator=generator, device=dev, dtype=dtype)
                else:
                    de, pe = shared[0][kb, q : q + kk][None], shared[1][kb, q : q + kk][None]
                    u = shared[2][None, q : q + kk]
                x = _estimates(chunk, de, pe, u, gather, masking, diffuse)  # (P, K, C)
                total = total + x.sum(1)
                if return_error:
                    squares += (x.detach().double() ** 2).sum(1)
            out[k, :, idx[sl]] = (total / samples).T
            if err is not None:
                mean = total.detach().double() / samples
                var = ((squares - samples * mean * mean) / (samples - 1)).clamp_min(0.0)
                err[k, :, idx[sl]] = torch.sqrt(var / samples).to(dtype).T
    out = out.view(b, c, h, w)
    return (out, err.view(b, c, h, w)) if err is not None else out


class _Pixels:
    """The shaded pixels' normals, views, tangent frames, ``n.v``, ``alpha``, ``F0`` and diffuse-like weight."""

    def __init__(self, n: Tensor, v: Tensor, nv: Tensor, alpha: Tensor, f0: Tensor, kd: Tensor,
                 frame: tuple[Tensor, Tensor] | None = None) -> None:
        self.n, self.v, self.nv, self.alpha, self.f0, self.kd = n, v, nv, alpha, f0, kd
        self.t, self.bt = tangent_frame(n.detach()) if frame is None else frame

    def slice(self, sl: slice) -> _Pixels:
        return _Pixels(self.n[sl], self.v[sl], self.nv[sl], self.alpha[sl], self.f0[sl], self.kd[sl],
                       (self.t[sl], self.bt[sl]))

    def to_world(self, local: Tensor) -> Tensor:
        """``(P, K, 3)`` local-frame directions (``+z`` the normal) in world space."""
        return (local[..., 0:1] * self.t[:, None] + local[..., 1:2] * self.bt[:, None]
                + local[..., 2:3] * self.n.detach()[:, None])


class _Lookup:
    """The map as stored at directions: the radiance and the sampler's density of the texel holding each one."""

    def __init__(self, texels: Tensor, density: Tensor, sampler: EnvironmentSampler, dtype: torch.dtype) -> None:
        self.texels, self.density, self.sampler, self.dtype = texels, density, sampler, dtype

    def __call__(self, dirs: Tensor) -> tuple[Tensor, Tensor]:
        t = self.sampler.texel(dirs)
        return self.texels[t], self.density[t].to(self.dtype)


def _specular(px: _Pixels, nl: Tensor, nh: Tensor, vh: Tensor, masking: str) -> tuple[Tensor, Tensor]:
    """``(f_spec (n.l)+ without F, F)``: ``(P, K)`` and ``(P, K, C)``, differentiable in ``alpha`` and ``F0``."""
    a = px.alpha[:, None]
    g = ggx_ndf(nh, a) * visibility(nl, px.nv[:, None], a, masking) * nl.clamp_min(0.0)
    return g, fresnel_schlick(vh[..., None], px.f0[:, None, :])


def _estimates(px: _Pixels, dirs_e: Tensor, pdf_e: Tensor, u: Tensor, lookup: _Lookup, masking: str,
               diffuse: bool) -> Tensor:
    """``(P, K, C)`` per-draw estimates ``X_k`` (module docstring) of ``P`` pixels for ``K`` draws of each
    strategy: environment draws ``dirs_e (P or 1, K, 3)`` of density ``pdf_e``, and uniforms ``u (P or 1, K, 4)``
    for the visible-normal and cosine draws."""
    n, v, nv = px.n.detach(), px.v.detach(), px.nv.detach()[:, None]
    a = px.alpha.detach()[:, None]
    # Environment draws: both integrands, weighted against the lobe densities at the same directions.
    radiance, _ = lookup(dirs_e)
    nl = (n[:, None] * dirs_e).sum(-1)
    vl = (v[:, None] * dirs_e).sum(-1)
    half = torch.sqrt((2 + 2 * vl).clamp_min(1e-12))  # |v + l|
    nh = (nv + nl) / half
    vh = half * 0.5
    with torch.no_grad():
        w_s = _power(pdf_e, vndf_pdf(nv, nh, vh, a))
        w_d = _power(pdf_e, nl.clamp_min(0.0) / math.pi)
    g, fres = _specular(px, nl, nh, vh, masking)
    x = radiance * ((w_s * g / pdf_e)[..., None] * fres
                    + (w_d * nl.clamp_min(0.0) / (math.pi * pdf_e))[..., None] * px.kd[:, None])
    # Visible-normal draws: the specular integrand only (Heitz 2018, in the pixel's tangent frame).
    v_loc = torch.stack([(v * px.t).sum(-1), (v * px.bt).sum(-1), nv[:, 0]], -1)[:, None]  # (P, 1, 3)
    hl = sample_vndf(v_loc, a, u[..., 0], u[..., 1])
    vh = (v_loc * hl).sum(-1)
    ll = 2 * vh[..., None] * hl - v_loc
    nl, nh = ll[..., 2], hl[..., 2]
    radiance, pe = lookup(px.to_world(ll))
    with torch.no_grad():
        p_s = vndf_pdf(nv, nh, vh, a)
        w = _power(p_s, pe)
    g, fres = _specular(px, nl, nh, vh, masking)
    x = x + radiance * (w * _safe_div(g, p_s))[..., None] * fres
    if diffuse:
        # Cosine draws: the diffuse-like integrand only; kd (n.l) / (pi p_d) = kd.
        rr = torch.sqrt(u[..., 2])
        phi = (2 * math.pi) * u[..., 3]
        z = torch.sqrt((1 - u[..., 2]).clamp_min(0.0))
        ll = torch.stack(torch.broadcast_tensors(rr * torch.cos(phi), rr * torch.sin(phi), z), -1)
        ll = ll.expand(n.shape[0], *ll.shape[1:])
        radiance, pe = lookup(px.to_world(ll))
        with torch.no_grad():
            w = _power(ll[..., 2] / math.pi, pe) * (ll[..., 2] > 0)
        x = x + radiance * w[..., None] * px.kd[:, None]
    return x
