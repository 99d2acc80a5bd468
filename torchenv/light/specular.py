r"""GGX prefiltered specular: the first term of Karis' split sum, one equirect map per roughness.

The value along a reflection direction ``R`` for roughness ``r`` (``alpha = r^2``, and ``n = v = R``):

.. math::

    P_r(R) = \frac{\int L(l) \, D(h) \max(R \cdot l, 0) \, dl}{\int D(h) \max(R \cdot l, 0) \, dl}, \qquad
    h = \frac{R + l}{|R + l|}, \qquad
    D(h) = \frac{\alpha^2}{\pi \big((R \cdot h)^2 (\alpha^2 - 1) + 1\big)^2}.

With ``c = R . l``, ``(R . h)^2 = (1 + c) / 2``: the weight ``w(c) = D max(c, 0)`` depends on ``c`` alone, an
isotropic kernel on the sphere. ``r = 0`` is the mirror: ``P_0 = L``, the map itself.

**How** (:func:`specular_prefilter`): a direct convolution at reduced resolution, exact up to the sampling of
the source. For each roughness

* the **lobe's half width** ``theta_half`` (the angle at which ``w`` falls to half its peak; ``1.29 alpha``
  for small ``alpha``, 60 degrees at ``r = 1``) sets the stored level: the coarsest halving of the map whose
  texel is at most ``theta_half / texels`` (``texels = 2`` by default; at least ``min_height`` rows), and the
  **source**, the coarsest level of :func:`~torchenv.core.mip.pole_aware_pyramid` whose texel is at most
  ``theta_half / source_texels`` (6 by default: the pyramid's own blur, ``sigma`` = half a source texel, stays
  a twelfth of the lobe);
* the sum ``P(c_k) = sum_d w(c_k . d) omega(d) L(d) / sum_d w(c_k . d) omega(d)`` over **every** source texel
  ``d`` (GGX's tails are long: nothing is truncated), ``omega`` the texel solid angle. The weight depends only
  on ``c_k . d = cos t_c cos t_d + sin t_c sin t_d cos(phi_d - phi_c)``, so for one output row and one source
  row it is a kernel of the longitude difference alone: each output row is a **sum over source rows of
  circular convolutions along longitude**, done in the Fourier domain (``rfft`` of the source rows, one small
  matrix product per frequency with the kernel's cosine coefficients, ``irfft``). It is seamless (circular)
  and exact at the poles (the pair weights are the true ones, so rows near a pole reach across it with their
  true weights); the output is normalised by the kernel's own sum, so a constant map stays constant exactly.
  The rows' kernels are symmetric north-south (one table serves both halves); every source frequency is kept
  and folded onto the output's, so the result is the weighted sum itself: weights that are all positive, and an
  output that stays within the range of the map (a kernel band-limited to the output would ring around a
  bright texel, far below zero on small maps).
  The kernel tables depend only on the sizes and ``alpha``: they are cached (``torchenv.clear_caches()``).

Accuracy and cost (``scripts/bench_specular.py``, ``docs/specular_bench.json``): against the float64 integral of
a closed-form sky with a small bright sun, 47-50 dB (peak: the brightest reference value) over the whole
sphere, poles and seam included, at stored levels ``r = 0.2, 0.5, 1``. ``texels`` and ``source_texels`` trade
speed for accuracy. Between stored levels the blend of two lobe widths is not the lobe in between, and its error
grows with the step in ``s(r) = log(r^2 + 0.01)`` (:func:`level_variable`, the log of the lobe's width above
``r = 0.1``): the default levels are uniform in ``s`` (15, :data:`DEFAULT_ROUGHNESS`), and every ``r`` in
``[0, 1]`` (steps of 0.025 and the midpoints in ``s``) is then within 2 dB of the stored levels around it: on a
512 x 1024 map at worst 41.1 dB (r = 0.08), the stored levels 40.7-59 dB; six levels 0, 0.2, ..., 1 lerped
linearly in r give 16 dB at r = 0.33 and 28 dB at 0.15. The cost, 512 x 1024 RGB, one thread of a shared 2-core
machine (in brackets: those six levels): 0.24-0.33 s warm (0.08 s), 2.0-3.1 s on the first call (0.7 s), 0.61 M
stored texels besides the map (0.036 M), kernel tables of 91 M entries cached (17 M); a lookup of 512 x 512
random directions and roughness 30 ms (12 ms): the index is one log and one multiply-add, the rest is reading a
larger atlas. A lobe narrower than the map's own texels is stored at the map's resolution and convolved at it
(no finer: the map has no more).

:func:`specular_sample` reads ``P_r`` along directions: each stored level is looked up bilinearly
(:func:`~torchenv.core.sampling.radial_sample`: seamless, across the poles), interpolated between the two stored
roughness values nearest to ``r`` with a weight linear in ``s(r)`` (clamped to the stored range).

Bad input: roughness values outside ``[0, 1]`` or NaN raise :class:`ValueError` (in an exported graph,
where values cannot be checked, NaN reads as 0 and others are clamped to ``[0, 1]``); NaN/inf texels raise
:class:`~torchenv.core.finite.NonFiniteError` (the convolution spreads them over the sphere); negative texels
are allowed: the prefilter is linear (a negated map gives the negated levels).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_dirs, check_equirect, check_float, check_memory, compute_dtype
from torchenv.core.finite import check_finite
from torchenv.core.geometry import equirect_texel_solid_angle
from torchenv.core.mip import pole_aware_pyramid
from torchenv.core.sampling import PreparedTexture, prepare_texture, radial_sample
from torchenv.light.sh import scale_pow2

__all__ = [
    "DEFAULT_ROUGHNESS",
    "LEVEL_ALPHA0",
    "PrefilteredSpecular",
    "SpecularPrefilter",
    "specular_prefilter",
    "specular_sample",
    "SpecularSample",
    "ggx_lobe_half_width",
    "level_variable",
    "specular_level_sizes",
    "check_roughness_values",
    "check_unit_range",
    "check_prefilter_size",
]

# The interpolation variable of the levels: s(r) = log(alpha + LEVEL_ALPHA0), alpha = r^2. Above r = 0.1 it is the
# log of the lobe's width (a given ratio of lobe widths changes the result about as much at every width); below,
# the floor: lobes narrower than about 0.7 degrees (a texel of a 256-row map) differ little from the map itself.
LEVEL_ALPHA0 = 0.01
_LEVEL_STEPS = 14
# Uniform in s, exactly (s_k = s(0) + k (s(1) - s(0)) / 14: 0, 0.0625, 0.0966, 0.130, ..., 0.846, 1), so that the
# level index is one log and one multiply-add; every r in [0, 1] is then as accurate as a stored level (module
# docstring).
DEFAULT_ROUGHNESS = (0.0, *(math.sqrt(LEVEL_ALPHA0 * ((1 + LEVEL_ALPHA0) / LEVEL_ALPHA0) ** (k / _LEVEL_STEPS)
                                      - LEVEL_ALPHA0) for k in range(1, _LEVEL_STEPS)), 1.0)
_TABLE_BUDGET = 1 << 25  # kernel samples of one level (output rows / 2 x source rows x source columns / 2)
_CHUNK = 1 << 22  # kernel samples evaluated per pass (float64 temporaries of about 32 MB each)


# --------------------------------------------------------------------------------------------- the lobe


# The smallest alpha the lobe is computed at: its half-width (about 1.3 alpha) is then far inside a texel of any
# map that fits in memory, and alpha^2 stays a normal float64 number (roughness 1e-112 would underflow it to 0).
_ALPHA_MIN = 1e-12


def _alpha(roughness: float) -> float:
    """``alpha = roughness^2``, at least :data:`_ALPHA_MIN` for a rough surface (0 for the mirror, roughness 0)."""
    r = float(roughness)
    return 0.0 if r == 0 else max(r * r, _ALPHA_MIN)


def _weight(c: Tensor | float, alpha: float):
    """``w(c) = D max(c, 0)`` with ``(R . h)^2 = (1 + c) / 2`` (un-normalised: only ratios matter)."""
    a2 = alpha * alpha
    q = (1 + c) / 2 * a2 + (1 - c) / 2  # = (R.h)^2 (alpha^2 - 1) + 1, without losing a small alpha^2
    if isinstance(c, Tensor):
        return a2 / (math.pi * q * q) * c.clamp_min(0.0)
    return a2 / (math.pi * q * q) * max(c, 0.0)


def ggx_lobe_half_width(roughness: float) -> float:
    """Angle (radians) from ``R`` at which the prefilter's weight ``D max(R . l, 0)`` falls to half its peak.

    ``1.287 alpha`` for small ``alpha = roughness^2``, ``pi / 3`` at roughness 1 (``D`` constant: the cosine),
    0 at roughness 0.

    Example:
        >>> round(ggx_lobe_half_width(1.0), 6) == round(math.pi / 3, 6)
        True
    """
    alpha = _alpha(roughness)
    if alpha == 0:
        return 0.0
    peak = _weight(1.0, alpha)
    lo, hi = 0.0, math.pi / 2
    for _ in range(60):
        mid = (lo + hi) / 2
        if _weight(math.cos(mid), alpha) > peak / 2:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def check_roughness_values(roughness: object) -> tuple[float, ...]:
    """The stored roughness values: a non-empty, strictly increasing sequence of numbers in ``[0, 1]``."""
    if isinstance(roughness, int | float) and not isinstance(roughness, bool):
        roughness = (roughness,)
    if isinstance(roughness, Tensor):
        roughness = roughness.detach().cpu().reshape(-1).tolist()
    try:
        values = tuple(roughness)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"roughness must be a sequence of numbers in [0, 1], got {roughness!r}") from None
    if not values:
        raise ValueError("roughness must hold at least one value")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not 0 <= v <= 1:
            raise ValueError(f"roughness values must be finite numbers in [0, 1], got {values!r}")
    if any(b <= a for a, b in zip(values, values[1:], strict=False)):
        raise ValueError(f"roughness values must be strictly increasing, got {values!r}")
    return tuple(float(v) for v in values)


def _check_setting(value: object, name: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
        raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}")
    return float(value)


def _table_samples(h_out: int, h_src: int) -> int:
    """Entries of the kernel table of one level (:func:`_kernel_table`), at least the samples evaluated per row."""
    return ((h_out + 1) // 2) * h_src * max(2 * h_out, h_src + 1)


def specular_level_sizes(height: int, roughness: float, texels: float = 2.0, source_texels: float = 6.0,
                         min_height: int = 16) -> tuple[int, int]:
    """``(output height, source height)`` of the level of ``roughness`` for a map of ``height`` rows.

    Both are halvings of ``height`` (``height >> k``, exact): the output the coarsest with texels of at most
    ``theta_half / texels`` and at least ``min(min_height, height)`` rows, the source the coarsest pyramid
    level with texels of at most ``theta_half / source_texels`` and no coarser than the output; then, if the
    kernel table would exceed about ``2^25`` samples, the source and then the output are coarsened until it
    fits. Roughness 0: the map itself, ``(height, height)``.

    Example:
        >>> specular_level_sizes(512, 0.2), specular_level_sizes(512, 1.0)
        ((128, 512), (16, 32))
    """
    halvings = [height]
    while halvings[-1] % 2 == 0:
        halvings.append(halvings[-1] // 2)
    theta = ggx_lobe_half_width(roughness)
    if theta == 0:
        return height, height

    def coarsest(at_least: float) -> int:
        fits = [h for h in halvings if h >= at_least]
        return fits[-1] if fits else height

    h_out = coarsest(max(math.pi * texels / theta, min(min_height, height)))
    h_src = coarsest(max(math.pi * source_texels / theta, h_out))
    while _table_samples(h_out, h_src) > _TABLE_BUDGET and h_src % 2 == 0 and h_src > 1:
        h_src //= 2
        if h_out > h_src:
            h_out = h_src
    return h_out, h_src


# --------------------------------------------------------------------------------------------- the kernel


@constant_cache(maxsize=24)
def _kernel_table(h_src: int, h_out: int, alpha: float, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``(h_src + 1, ceil(h_out / 2), h_src)``: the row-pair kernels' spectra on the source grid, normalised.

    ``K_ij(delta) = w(cos T_i cos t_j + sin T_i sin t_j cos delta) omega_j`` (output row ``i`` at colatitude
    ``T_i``, source row ``j`` at ``t_j``) is needed only at the longitude offsets between source and output texel
    centres, ``delta_n = (n + e) 2pi / W_src`` (``e = 0`` when both grids coincide, ``1/2`` when the output is
    coarser). ``k_ij(m) = (1 / W_src) sum_n K_ij(delta_n) cos(m delta_n)`` for ``m <= h_src`` is the exact
    spectrum of those samples: with every source frequency kept (and folded onto the output's, see
    :func:`_convolve`), the convolution is the positive weighted sum itself, so no output leaves the range of the
    source (a band-limited kernel would ring: -613 next to a one-texel sun at H = 8). Divided by
    ``sum_j W_src k_ij(0)`` (the kernel's sum over the source texels). Evaluated in float32 for float32 results
    (the ratios need no more), in float64 for float64.
    """
    ev = torch.float64 if dtype == torch.float64 else torch.float32
    f64 = torch.float64
    w_src = 2 * h_src
    half = 0.0 if h_src == h_out else 0.5
    hh = (h_out + 1) // 2
    t_out = (torch.arange(hh, dtype=f64) + 0.5) * (math.pi / h_out)
    t_src = (torch.arange(h_src, dtype=f64) + 0.5) * (math.pi / h_src)
    omega = equirect_texel_solid_angle(h_src, dtype=f64)
    # Offsets 0..pi (the kernel is even, the rest mirrors): h_src + 1 of them on the coincident grid, h_src on
    # the half-shifted one.
    n_half = h_src + 1 if half == 0 else h_src
    delta = (torch.arange(n_half, dtype=f64) + half) * (2 * math.pi / w_src)
    cos_d = torch.cos(delta).to(ev)
    a = (torch.cos(t_out)[:, None] * torch.cos(t_src)[None, :]).to(ev)  # (hh, h_src)
    b = (torch.sin(t_out)[:, None] * torch.sin(t_src)[None, :]).to(ev)
    a2 = alpha * alpha
    # q / alpha^2 = (1 + c) / 2 + (1 - c) / (2 alpha^2), with q = (R.h)^2 (alpha^2 - 1) + 1: as a sum of two
    # non-negative terms it keeps alpha^2 in float32 (the form offset + slope c cancels to 0 at c = 1 once
    # alpha^2 < 1e-7, and D = inf - inf then), and w = c / (q / alpha^2)^2 <= 1 cannot overflow. Below
    # roughness 1e-7 or so the lobe is far inside one texel: the ratio is bounded where 1 / alpha^2 would overflow.
    inv = min(0.5 / a2, 1e30)
    coef = torch.zeros(hh, h_src, h_src + 1, dtype=ev)
    m = torch.arange(h_src + 1, dtype=f64)
    shift = torch.polar(torch.ones_like(m), -m * (half * 2 * math.pi / w_src)).to(
        torch.complex128 if ev == f64 else torch.complex64)
    rows = max(1, _CHUNK // max(1, h_src * (h_src + 1)))
    for lo in range(0, hh, rows):
        hi = min(hh, lo + rows)
        # Source rows within 90 degrees of colatitude of some output row of the chunk (the others have c <= 0).
        j0 = max(0, int(math.floor((float(t_out[lo]) - math.pi / 2) / (math.pi / h_src))))
        j1 = min(h_src, int(math.ceil((float(t_out[hi - 1]) + math.pi / 2) / (math.pi / h_src))) + 1)
        c = torch.addcmul(a[lo:hi, j0:j1, None], b[lo:hi, j0:j1, None], cos_d).clamp_(max=1.0)  # (r, j, n_half)
        q = (1 - c).mul_(inv).add_((1 + c).mul_(0.5)).square_()
        w = c.clamp_min_(0).div_(q)  # D max(c, 0) up to the constant alpha^2 / pi
        # The W_src samples on the whole circle (even: mirrored), their spectrum at the samples' own offsets.
        full = torch.cat([w, w[..., 1:-1].flip(-1)] if half == 0 else [w, w.flip(-1)], -1)
        coef[lo:hi, j0:j1] = (torch.fft.rfft(full, dim=-1) * shift).real / w_src
    coef.mul_(omega.to(ev)[:, None])
    total = coef[..., :1].to(f64).sum(1, keepdim=True) * w_src  # the sum in float64: many small terms
    coef.div_(total.to(ev))
    return coef.permute(2, 0, 1).to(device=device, dtype=dtype).contiguous()


def _convolve(src: Tensor, h_out: int, alpha: float) -> Tensor:
    """``(N, h_src, 2 h_src)`` -> ``(N, h_out, 2 h_out)``: the normalised GGX convolution (module docstring).

    Every source frequency is filtered (one product per frequency of the row spectra with the kernel table),
    then the spectrum is folded onto the output's: decimating the full-resolution convolution to the output
    longitudes adds the frequencies ``m + t W_out`` with the sign ``(-1)^t`` of the half-texel offset between
    the grids. The result is exactly the positive weighted sum over the source texels.
    """
    n, h_src, w_src = src.shape
    w_out = 2 * h_out
    hh = (h_out + 1) // 2
    table = _kernel_table(h_src, h_out, alpha, src.device, src.dtype)  # (h_src + 1, hh, h_src)
    m = torch.arange(h_src + 1, device=src.device, dtype=src.dtype)
    # Spectra with the source texels' true longitudes (centres at (j + 1/2) 2pi / W): a half-texel phase.
    spec = torch.fft.rfft(src, dim=-1).mul_(torch.polar(torch.ones_like(m), -m * (math.pi / w_src)))
    x = torch.view_as_real(spec).permute(2, 1, 0, 3).reshape(h_src + 1, h_src, 2 * n)  # (M, h_src, 2N)
    del spec  # each intermediate is freed once used: the working set is a few copies of the source's spectra
    # Row i of the south half uses the north table of row h_out - 1 - i with the source rows flipped.
    y = torch.bmm(table, torch.cat([x, x.flip(1)], -1))  # (M, hh, 4N)
    del x
    rows = torch.cat([y[..., : 2 * n], y[:, : h_out - hh, 2 * n:].flip(1)], 1)  # (M, h_out, 2N)
    del y
    z = torch.view_as_complex(rows.reshape(h_src + 1, h_out, n, 2).permute(2, 1, 0, 3).contiguous())
    del rows
    if h_src != h_out:
        # Fold: output frequency m0 gathers m0 + t W_out (t < W_src / W_out) with the sign (-1)^t; those above
        # h_src are the conjugates of W_src - (m0 + t W_out) (a real row's negative frequencies).
        folded = z[..., : h_out + 1].clone()
        for t in range(1, h_src // h_out):
            idx = torch.arange(t * w_out, t * w_out + h_out + 1, device=src.device)
            part = z.index_select(-1, torch.minimum(idx, w_src - idx))
            part = torch.where(idx > h_src, part.conj(), part)
            folded = folded.sub_(part) if t % 2 else folded.add_(part)
        z = folded
    mo = m[: h_out + 1]
    # Output texel centres at (k + 1/2) 2pi / W_out: the opposite half-texel phase; irfft divides by W_out.
    z = z * torch.polar(torch.full_like(mo, float(w_out)), mo * (math.pi / w_out))
    return torch.fft.irfft(z, n=w_out, dim=-1)


# --------------------------------------------------------------------------------------------- the levels


@dataclass(frozen=True, eq=False)
class PrefilteredSpecular:
    """The prefiltered specular levels of one environment: made once, held by the caller, immutable.

    Attributes:
        roughness: the stored roughness values, strictly increasing, in ``[0, 1]``.
        levels: one ``(B, C, H_k, 2 H_k)`` equirect map per roughness (``levels[k]`` is ``P_{roughness[k]}``);
            roughness 0 is the map itself, rougher lobes are stored coarser.

    Made by :class:`SpecularPrefilter` / :func:`specular_prefilter`, or directly from levels (e.g. read back from
    the EXR files of a bake, or the inputs of an exported graph). Each level is prepared for lookups
    (:func:`~torchenv.core.sampling.prepare_texture`, all levels in one atlas) once, when made eagerly; like a
    :class:`~torchenv.core.sampling.PreparedTexture` it keeps the autograd graph of levels that require grad.

    Example:
        >>> p = PrefilteredSpecular((0.0, 1.0), (torch.rand(1, 3, 8, 16), torch.rand(1, 3, 4, 8)))
        >>> p
        PrefilteredSpecular(roughness=(0.0, 1.0), sizes=((8, 16), (4, 8)), batch=1, channels=3, dtype=float32)
    """

    roughness: tuple[float, ...]
    levels: tuple[Tensor, ...]

    def __post_init__(self) -> None:
        rough = check_roughness_values(self.roughness)
        levels = tuple(self.levels) if isinstance(self.levels, list | tuple) else (self.levels,)
        if len(levels) != len(rough):
            raise ValueError(f"PrefilteredSpecular needs one level per roughness value: {len(rough)} values, "
                             f"{len(levels)} levels")
        for k, t in enumerate(levels):
            check_equirect(t, f"specular level {k}")
            if t.shape[:2] != levels[0].shape[:2] or t.device != levels[0].device or t.dtype != levels[0].dtype:
                raise ValueError(f"specular level {k} is {tuple(t.shape)} {t.dtype} on {t.device}; every level "
                                 f"needs the batch, channels, dtype and device of level 0 {tuple(levels[0].shape)} "
                                 f"{levels[0].dtype} on {levels[0].device}")
        object.__setattr__(self, "roughness", rough)
        object.__setattr__(self, "levels", levels)
        for k in range(1, len(levels)):
            if levels[k].shape[-1] > levels[k - 1].shape[-1]:
                raise ValueError(f"specular level {k} is larger than level {k - 1}: rougher levels must not be "
                                 f"finer ({[tuple(t.shape[-2:]) for t in levels]})")
        # All levels packed in one prepared atlas, once: a lookup reads the two levels of each pixel's roughness
        # as a trilinear lookup with the level index k + t. Not while a graph is captured (nothing traced kept).
        prepared = None if capturing_graph() else prepare_texture(list(levels))
        object.__setattr__(self, "_prepared", prepared)

    @property
    def batch(self) -> int:
        return int(self.levels[0].shape[0])

    @property
    def channels(self) -> int:
        return int(self.levels[0].shape[1])

    @property
    def dtype(self) -> torch.dtype:
        return self.levels[0].dtype

    @property
    def device(self) -> torch.device:
        return self.levels[0].device

    def texture(self) -> list[Tensor] | PreparedTexture:
        """What the lookups read: the levels' prepared atlas (eager), or the levels themselves (graph capture)."""
        prepared = self._prepared  # type: ignore[attr-defined]
        return list(self.levels) if prepared is None or capturing_graph() else prepared

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> PrefilteredSpecular:
        """The levels on another device and/or dtype (a new object)."""
        return PrefilteredSpecular(self.roughness, tuple(t.to(device=device, dtype=dtype) for t in self.levels))

    def __len__(self) -> int:
        return len(self.levels)

    def __repr__(self) -> str:
        sizes = tuple(tuple(t.shape[-2:]) for t in self.levels)
        return (f"PrefilteredSpecular(roughness={self.roughness}, sizes={sizes}, batch={self.batch}, "
                f"channels={self.channels}, dtype={str(self.dtype).removeprefix('torch.')})")


def specular_prefilter(equi: Tensor, roughness: Sequence[float] = DEFAULT_ROUGHNESS, texels: float = 2.0,
                       source_texels: float = 6.0, min_height: int = 16) -> PrefilteredSpecular:
    r"""GGX-prefiltered levels ``P_r`` of an equirect map for each roughness (module docstring: the math).

    Args:
        equi: ``(B, C, H, 2H)`` finite map (negative texels allowed: linear).
        roughness: stored roughness values, strictly increasing, in ``[0, 1]``.
        texels: output texels per lobe half width (:func:`specular_level_sizes`), in ``[0.25, 64]``.
        source_texels: source texels per lobe half width, in ``[0.25, 64]``.
        min_height: fewest rows of a stored level (capped at ``H``).

    Returns:
        :class:`PrefilteredSpecular`: roughness 0 is ``equi`` itself; other levels are in ``equi``'s dtype
        (half types computed in float32), differentiable with respect to ``equi``.

    Raises:
        NonFiniteError: NaN/inf texels. ValueError: bad shapes or settings, or more memory than is available
        (:func:`check_prefilter_size`). Texels near the dtype's largest value are filtered scaled by a power of
        two (exact): the levels stay finite and within the map's range.

    Example:
        >>> p = specular_prefilter(torch.full((1, 3, 32, 64), 2.0), (0.0, 0.5, 1.0))
        >>> [tuple(t.shape[-2:]) for t in p.levels]
        [(32, 64), (32, 64), (16, 32)]
        >>> bool(torch.allclose(p.levels[2], torch.tensor(2.0)))   # a constant map stays constant
        True
    """
    equi = check_equirect(equi, "equi")
    rough = check_roughness_values(roughness)
    texels = _check_setting(texels, "texels", 0.25, 64)
    source_texels = _check_setting(source_texels, "source_texels", 0.25, 64)
    if isinstance(min_height, bool) or not isinstance(min_height, int) or min_height < 1:
        raise ValueError(f"min_height must be an int >= 1, got {min_height!r}")
    b, c, h, w = equi.shape
    sizes = [specular_level_sizes(h, r, texels, source_texels, min_height) for r in rough]
    dt = compute_dtype(equi)
    check_memory(_prefilter_bytes(b * c, h, rough, sizes, dt.itemsize, equi.element_size()),
                 f"the specular prefilter of a {tuple(equi.shape)} map", equi.device)
    if any(r > 0 for r in rough):
        check_finite(equi, "equi", "the specular prefilter spreads them over the sphere")
    depth = max((int(round(math.log2(h / hs))) for r, (_, hs) in zip(rough, sizes, strict=True) if r > 0),
                default=0)
    levels = _filter(equi.to(dt), rough, sizes, depth)
    if not capturing_graph() and not all(bool(torch.isfinite(t).all()) for t in levels if t is not None):
        # Texels near the largest float: the sums overflowed (NaN from inf - inf) though every level, a weighted
        # mean, lies within the map's range. Filter the map scaled by a power of two (exact), then scale back.
        e = math.frexp(float(equi.detach().abs().amax()))[1]
        levels = [None if t is None else scale_pow2(t, e)
                  for t in _filter(scale_pow2(equi.to(dt), -e), rough, sizes, depth)]
        if not all(bool(torch.isfinite(t).all()) for t in levels if t is not None):  # rounding past the range
            raise ValueError(f"specular prefilter: levels exceed the {dt} range (the map's largest texel is "
                             f"{float(equi.detach().abs().max()):.3g}): scale the map down or filter in float64")
    levels = [equi if t is None else t.to(equi.dtype) for t in levels]
    if any(r == 0 for r in rough) and equi.dtype != levels[-1].dtype:
        levels = [t.to(equi.dtype) for t in levels]
    return PrefilteredSpecular(rough, tuple(levels))


def _filter(x: Tensor, rough: tuple[float, ...], sizes: list[tuple[int, int]], depth: int) -> list[Tensor | None]:
    """The levels of ``x`` (compute dtype) for each roughness, ``None`` for roughness 0 (the map itself)."""
    b, c, h, _ = x.shape
    pyramid = pole_aware_pyramid(x, levels=depth + 1) if depth > 0 else [x]
    levels: list[Tensor | None] = []
    for r, (ho, hs) in zip(rough, sizes, strict=True):
        if r == 0:
            levels.append(None)
        elif b * c == 0:
            levels.append(x.new_zeros(b, c, ho, 2 * ho))
        else:
            src = pyramid[int(round(math.log2(h / hs)))]
            levels.append(_convolve(src.reshape(b * c, hs, 2 * hs), ho, _alpha(r)).reshape(b, c, ho, 2 * ho))
    return levels


def _prefilter_bytes(n: int, h: int, rough: tuple[float, ...], sizes: list[tuple[int, int]], itemsize: int,
                     in_itemsize: int) -> int:
    """Peak memory of :func:`specular_prefilter` for ``n`` = batch x channels maps of ``h`` rows (no autograd).

    The map in the compute dtype and its pyramid (about 3 copies of the map, a materialised copy of an expanded
    batch included), the levels kept and their lookup atlas, and the largest level's working set: about 8
    copies of its source's spectra (:func:`_convolve`), its kernel table and the table's construction (3 tables
    and the chunk's temporaries; counted even when the table is cached). Measured peak RSS: 0.6 to 0.95 of it.
    """
    if n == 0:
        return 0
    total = 3 * n * h * 2 * h * itemsize
    # The levels' lookup atlas (PrefilteredSpecular): each level with a border of one texel, and its assembly.
    total += 2 * n * sum((ho + 2) * (2 * ho + 2) for ho, _ in sizes) * max(itemsize, in_itemsize)
    work = 0
    for r, (ho, hs) in zip(rough, sizes, strict=True):
        if r == 0:
            total += n * h * 2 * h * in_itemsize if itemsize != in_itemsize else 0
            continue
        total += n * ho * 2 * ho * (itemsize + in_itemsize)
        table = (hs + 1) * ((ho + 1) // 2) * hs
        build = 3 * table * itemsize + 6 * min(_CHUNK, table) * max(itemsize, 4)
        work = max(work, 8 * n * hs * (hs + 1) * itemsize + build)
    return total + work


def check_prefilter_size(shape: Sequence[int], roughness: Sequence[float] = DEFAULT_ROUGHNESS,
                         texels: float = 2.0, source_texels: float = 6.0, min_height: int = 16,
                         dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> None:
    """Raise ``ValueError`` (naming the shape and the memory) if :func:`specular_prefilter` of a map of this
    ``(B, C, H, 2H)`` shape cannot get the memory it needs: the check it makes itself, callable before any work
    (e.g. before reading the map).

    Example:
        >>> check_prefilter_size((1, 3, 512, 1024))   # fits
        >>> try:
        ...     check_prefilter_size((10**7, 3, 512, 1024))
        ... except ValueError as e:
        ...     print(str(e).split(" of memory")[0])
        the specular prefilter of a (10000000, 3, 512, 1024) map needs about 804304.5 GiB
    """
    if len(shape) != 4 or any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in shape) \
            or shape[2] < 1 or shape[3] != 2 * shape[2]:
        raise ValueError(f"shape must be (B, C, H, 2H) ints with H >= 1, got {tuple(shape)!r}")
    rough = check_roughness_values(roughness)
    b, c, h, _ = shape
    sizes = [specular_level_sizes(h, r, texels, source_texels, min_height) for r in rough]
    item = torch.empty((), dtype=dtype).element_size()
    check_memory(_prefilter_bytes(b * c, h, rough, sizes, max(item, 4), item),
                 f"the specular prefilter of a {tuple(shape)} map", device)


class SpecularPrefilter(nn.Module):
    """Module form of :func:`specular_prefilter`: ``forward(equi) -> PrefilteredSpecular`` (holds settings only).

    Example:
        >>> p = SpecularPrefilter(roughness=(0.0, 0.5))(torch.rand(2, 3, 16, 32))
        >>> p.roughness, p.batch
        ((0.0, 0.5), 2)
    """

    def __init__(self, roughness: Sequence[float] = DEFAULT_ROUGHNESS, texels: float = 2.0,
                 source_texels: float = 6.0, min_height: int = 16) -> None:
        super().__init__()
        self.roughness = check_roughness_values(roughness)
        self.texels = _check_setting(texels, "texels", 0.25, 64)
        self.source_texels = _check_setting(source_texels, "source_texels", 0.25, 64)
        if isinstance(min_height, bool) or not isinstance(min_height, int) or min_height < 1:
            raise ValueError(f"min_height must be an int >= 1, got {min_height!r}")
        self.min_height = min_height

    def forward(self, equi: Tensor) -> PrefilteredSpecular:
        if torch.jit.is_tracing():  # torch.onnx.export(..., dynamo=False), torch.jit.trace
            raise RuntimeError("SpecularPrefilter has no graph form (its filters are complex FFTs, and it returns a "
                               "PrefilteredSpecular): prefilter eagerly and export the lookups with the levels as "
                               "inputs, torchenv.render.shading.ShadePbr, with torchenv.export.export_onnx")
        return specular_prefilter(equi, self.roughness, self.texels, self.source_texels, self.min_height)

    def extra_repr(self) -> str:
        return (f"roughness={self.roughness}, texels={self.texels}, source_texels={self.source_texels}, "
                f"min_height={self.min_height}")


# --------------------------------------------------------------------------------------------- lookups


def _check_roughness_map(roughness: Tensor | float, b: int, h: int, w: int, device: torch.device) -> Tensor | float:
    """A checked float in ``[0, 1]``, or a ``(B, h, w)`` tensor (values checked eagerly, sanitised in graphs)."""
    if not isinstance(roughness, Tensor):
        if isinstance(roughness, bool) or not isinstance(roughness, int | float) or not math.isfinite(roughness) \
                or not 0 <= roughness <= 1:
            raise ValueError(f"roughness must be a number in [0, 1] or a (B, h, w) tensor, got {roughness!r}")
        return float(roughness)
    check_float(roughness, "roughness")
    if roughness.dim() != 3 or roughness.shape[0] not in (1, b) or tuple(roughness.shape[1:]) != (h, w):
        raise ValueError(f"roughness must be (B, h, w) = ({b}, {h}, {w}) like the directions, got "
                         f"{tuple(roughness.shape)}")
    if roughness.device != device:
        raise ValueError(f"roughness is on {roughness.device} but the levels are on {device}")
    if capturing_graph():  # no data-dependent checks in a graph: NaN reads as 0, the rest clamps
        return torch.where(torch.isnan(roughness), torch.zeros_like(roughness), roughness).clamp(0, 1)
    check_unit_range(roughness, "roughness")
    return roughness


def check_unit_range(x: Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or values outside ``[0, 1]`` (one pass: min and max, NaN
    propagating)."""
    if not x.numel():
        return
    lo, hi = (float(v) for v in torch.aminmax(x.detach()))
    if math.isnan(lo) or math.isnan(hi):
        raise ValueError(f"{name} holds NaN values")
    if lo < 0 or hi > 1:
        raise ValueError(f"{name} must lie in [0, 1], got values in [{lo}, {hi}]")


def specular_sample(prefiltered: PrefilteredSpecular, dirs: Tensor, roughness: Tensor | float) -> Tensor:
    r"""``P_r`` along directions: bilinear lookups of the two stored levels nearest to ``r``, lerped.

    With stored values ``r_0 < ... < r_n``, ``r`` is clamped to ``[r_0, r_n]``; for ``r_k <= r <= r_{k+1}``,
    ``P = (1 - t) P_k + t P_{k+1}``, ``t = (s(r) - s(r_k)) / (s(r_{k+1}) - s(r_k))`` with
    ``s(r) = log(r^2 + 0.01)`` (:func:`level_variable`: the log of the lobe's width, floored at about a texel of
    a 256-row map); each ``P_k`` is :func:`~torchenv.core.sampling.radial_sample` (bilinear, seamless, across
    the poles). Differentiable with respect to the levels and to a roughness tensor (piecewise smooth). It is one
    trilinear :func:`~torchenv.core.sampling.radial_sample` into the atlas of the levels with the fractional
    level ``k + t`` (so the fused CPU kernel serves it); exports to ONNX.

    Args:
        prefiltered: the levels (:func:`specular_prefilter`), batch 1 or ``B``.
        dirs: ``(B, h, w, 3)`` directions of any length (zero/non-finite: +Y, the package rule).
        roughness: a number in ``[0, 1]``, or ``(B, h, w)`` (batch 1 broadcasts) with values in ``[0, 1]``.

    Returns:
        ``(B, C, h, w)`` in the levels' dtype.

    Raises:
        ValueError: roughness outside ``[0, 1]`` or NaN, bad shapes.

    Example:
        >>> p = specular_prefilter(torch.full((1, 3, 16, 32), 0.5), (0.0, 0.5, 1.0))
        >>> specular_sample(p, torch.randn(1, 4, 4, 3), 0.3).shape
        torch.Size([1, 3, 4, 4])
    """
    if not isinstance(prefiltered, PrefilteredSpecular):
        raise TypeError(f"prefiltered must be a PrefilteredSpecular, got {type(prefiltered).__name__}")
    dirs = check_dirs(dirs, prefiltered.batch, prefiltered.device)
    b, h, w, _ = dirs.shape
    rough = _check_roughness_map(roughness, b, h, w, prefiltered.device)
    values = prefiltered.roughness
    tex = prefiltered.texture()
    if len(values) == 1:
        return radial_sample(tex, dirs)
    return radial_sample(tex, dirs, "linear-mipmap-linear", lod=_level_index(rough, values))


def level_variable(roughness):
    """``s(r) = log(r^2 + LEVEL_ALPHA0)``: the variable in which :func:`specular_sample` interpolates linearly
    between stored levels (a number for a number, a tensor for a tensor; increasing, smooth, finite on ``[0, 1]``).

    Example:
        >>> round(level_variable(1.0) - level_variable(0.0), 4)   # log(101): the range of the default levels
        4.6151
    """
    if isinstance(roughness, Tensor):
        return torch.log(roughness * roughness + LEVEL_ALPHA0)
    return math.log(float(roughness) ** 2 + LEVEL_ALPHA0)


def _level_index(r, values: tuple[float, ...]):
    """The fractional level ``k + t`` of roughness ``r``: ``r_k <= r <= r_{k+1}``, ``t`` linear in
    :func:`level_variable` (``t = (s(r) - s(r_k)) / (s(r_{k+1}) - s(r_k))``).

    Values uniform in ``s`` (the defaults): one multiply-add (the lookup clamps the level to the stored range).
    Otherwise, eagerly, the interval from ``bucketize``; in graphs (no ``bucketize`` in ONNX) the sum of each
    interval's clamped ramp. All are differentiable in ``r`` (piecewise smooth).
    """
    sv = [level_variable(v) for v in values]
    steps = [hi - lo for lo, hi in zip(sv, sv[1:], strict=False)]
    x = level_variable(r)
    if not isinstance(r, Tensor):
        return float(sum(min(max((x - lo) / st, 0.0), 1.0) for lo, st in zip(sv, steps, strict=False)))
    if max(steps) - min(steps) <= 1e-9 * max(steps):  # uniform in s (the defaults): one multiply-add
        return (x - sv[0]) * (1.0 / steps[0])
    if not capturing_graph():
        inner = torch.tensor(values[1:-1], dtype=r.dtype, device=r.device)
        k = torch.bucketize(r.detach().contiguous(), inner, right=True)
        base = torch.tensor(sv[:-1], dtype=r.dtype, device=r.device)
        inv = torch.tensor([1.0 / st for st in steps], dtype=r.dtype, device=r.device)
        return k.to(r.dtype) + ((x - base[k]) * inv[k]).clamp(0.0, 1.0)
    out = None
    for lo, st in zip(sv, steps, strict=False):
        ramp = ((x - lo) * (1.0 / st)).clamp(0.0, 1.0)
        out = ramp if out is None else out + ramp
    return out


class SpecularSample(nn.Module):
    """Module form of :func:`specular_sample`: ``forward(prefiltered, dirs, roughness) -> (B, C, h, w)``.

    Example:
        >>> p = specular_prefilter(torch.rand(1, 3, 16, 32), (0.0, 1.0))
        >>> SpecularSample()(p, torch.randn(1, 2, 3, 3), torch.rand(1, 2, 3)).shape
        torch.Size([1, 3, 2, 3])
    """

    def forward(self, prefiltered: PrefilteredSpecular, dirs: Tensor, roughness: Tensor | float) -> Tensor:
        return specular_sample(prefiltered, dirs, roughness)
