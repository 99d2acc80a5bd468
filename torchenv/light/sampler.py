"""Importance sampling of equirect environment maps: directions drawn in proportion to radiance.

:class:`EnvironmentSampler` holds, for each map of a batch, the discrete distribution over texels

    p_ij = Y_ij * omega_i / sum_kl Y_kl * omega_k,    omega_i = (2pi / W) (cos(pi i / H) - cos(pi (i + 1) / H))

with ``Y`` the texel's luminance (Rec. 709 ``0.2126 R + 0.7152 G + 0.0722 B`` for 3 channels, the mean of the
channels for any other count) and ``omega_i`` the texel's exact solid angle: a marginal CDF over the rows and a
conditional CDF over the columns of each row, stored composed (row ``i``'s conditional CDF scaled into the row's
marginal interval) as one increasing sequence, so that one binary search (``torch.searchsorted``, no Python loop
over samples) picks the row and the column of a sample. The sample is then a point uniform in solid angle inside
the texel: uniform in longitude over the texel's column and uniform in ``cos(colatitude)`` over its band. Its
density per unit solid angle is therefore exactly ``p_ij / omega_i = Y_ij / sum Y omega``, constant over the
texel, and :meth:`EnvironmentSampler.pdf` returns that value for any direction (for multiple importance
sampling), finding the texel by the package's conventions (row 0 at +Y, ``u = atan2(z, x) / 2pi`` wrapped to
``[0, 1)``; ``docs/conventions.md``). The ``n`` samples of one call are independent and identically distributed.

* A map whose luminance is zero everywhere is sampled uniformly over the sphere (pdf ``1 / 4pi``) instead of
  dividing by zero.
* Negative values and NaN/inf texels are refused (``ValueError`` naming the count of negative values;
  :class:`~torchenv.core.finite.NonFiniteError` naming the NaN and inf counts).
* Zero-length and non-finite directions have pdf **0** (the sampler never draws them; in a balance-heuristic
  weight they give the other strategy the full weight).
* Samples are placed in float64 and returned in the map's dtype: a float32 sample within rounding (about 1e-7)
  of a texel edge may be looked up by :meth:`~EnvironmentSampler.pdf` in the neighbouring texel (about 6 in 10^5
  at 1024 x 2048); ``sample`` returns the density of the texel it was drawn in.

Sampling is not differentiable (it is discrete) and the sampler keeps no graph: it is built from the map's
values. It holds no mutable state after construction, so one sampler may be shared between threads;
``sample(n, generator)`` depends only on the generator's state.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchenv.core._checks import check_equirect, check_float, check_memory, compute_dtype
from torchenv.core.finite import check_finite
from torchenv.core.geometry import dir_to_uv, equirect_texel_solid_angle

__all__ = ["REC709_LUMINANCE", "luminance", "EnvironmentSampler"]

REC709_LUMINANCE = (0.2126, 0.7152, 0.0722)


def luminance(equi: Tensor) -> Tensor:
    """Luminance ``(B, H, W)`` of a map ``(B, C, H, W)``: Rec. 709 weights for 3 channels, else the channel mean.

    Float64 (the sampler's CDFs sum it); the weighted sum itself is taken in float32 for float32 and half maps
    whose nonzero values lie within ``[1e-30, 1e30]`` (no product overflows or loses bits as a subnormal), else
    in float64.

    Example:
        >>> luminance(torch.ones(1, 3, 2, 4)).shape
        torch.Size([1, 2, 4])
    """
    c = equi.shape[1]
    a = equi.detach().abs()
    # float32 only where no product can overflow nor fall into float32's subnormals (which keep few bits)
    extreme = equi.numel() > 0 and bool((a.amax() > 1e30) | ((a < 1e-30) & (a > 0)).any())
    dtype = torch.float64 if equi.dtype == torch.float64 or extreme else torch.float32
    weights = torch.tensor(REC709_LUMINANCE if c == 3 else [1.0 / c] * c, dtype=dtype, device=equi.device)
    return torch.einsum("bchw,c->bhw", equi.to(dtype), weights).to(torch.float64)


class EnvironmentSampler:
    """Draws directions with density proportional to the luminance of equirect maps (see the module docstring).

    The tables are built once here, in float64: 16 bytes per texel are kept (32 MB for a 1024 x 2048 map), about
    80 (and a float32 copy of the map) are used while building.

    Args:
        equi: ``(B, C, H, 2H)`` floating maps with finite, non-negative values (any channel count; B may be 0).

    Raises:
        TypeError / ValueError: not a floating ``(B, C, H, 2H)`` tensor; negative values (the count is named).
        NonFiniteError: NaN or inf texels (the counts are named).

    Example:
        >>> equi = torch.rand(2, 3, 8, 16)
        >>> sampler = EnvironmentSampler(equi)
        >>> dirs, pdf = sampler.sample(1000, generator=torch.Generator().manual_seed(0))
        >>> dirs.shape, pdf.shape
        (torch.Size([2, 1000, 3]), torch.Size([2, 1000]))
        >>> bool(torch.allclose(sampler.pdf(dirs), pdf))
        True
    """

    def __init__(self, equi: Tensor) -> None:
        check_equirect(equi, "equirect map")
        equi = equi.detach()
        b, _, h, w = equi.shape
        check_memory(b * h * w * (80 + equi.shape[1] * 4), f"importance-sampling tables of {b} maps of {h} x {w}",
                     equi.device)  # before the scans below, which allocate too
        check_finite(equi, "equirect map", "importance sampling sums over the whole map")
        negative = int((equi < 0).sum()) if equi.numel() and bool(equi.amin() < 0) else 0  # the count only if any
        if negative:
            raise ValueError(
                f"equirect map has {negative} negative values: importance sampling needs non-negative radiance "
                "(clamp them, e.g. equi.clamp_min(0), if they are ringing or noise)"
            )
        self._batch, self._height, self._width = b, h, w
        self._device = equi.device
        self._dtype = compute_dtype(equi)

        lum = luminance(equi)
        # Scaled by each map's largest value: the density is scale-free, and sums of float64 maps near the largest
        # float stay finite. A map with no light at all becomes constant: uniform sampling over the sphere.
        peak = lum.amax((1, 2), keepdim=True) if lum.numel() else lum.new_ones(b, 1, 1)
        dark = peak <= 0
        if bool(dark.any()):
            lum = torch.where(dark, torch.ones_like(lum), lum)
            peak = torch.where(dark, torch.ones_like(peak), peak)
        lum = lum / peak
        omega = equirect_texel_solid_angle(h, device=self._device)
        cond = (lum * omega.view(1, h, 1)).cumsum(2)  # unnormalised conditional CDFs over the columns of each row
        row = cond[:, :, -1:]  # (B, H, 1) row weights
        marg = row.cumsum(1)  # unnormalised marginal CDF over the rows
        total = marg[:, -1:]  # (B, 1, 1), > 0: every map has a positive texel now
        marg = marg / total
        marg[:, -1] = 1.0
        # Row i's conditional CDF scaled into its marginal interval [marg_(i-1), marg_i]: the marginal and the
        # conditionals composed into one increasing sequence per map, so that one binary search picks the row and
        # the column (p_ij = p_i p_(j|i)). Where a row's conditional has reached 1 (its last column, zero-weight
        # columns after its last lit one, all of an unlit row) the entry is the marginal value itself, so the rows
        # tile [0, 1] without rounding gaps, and a zero-probability texel repeats its predecessor's entry (the
        # search never returns it).
        lo = torch.cat([torch.zeros_like(marg[:, :1]), marg[:, :-1]], 1)
        cdf = torch.minimum(lo + cond / total, marg)
        self._cdf = torch.where(cond >= row, marg, cdf).reshape(b, h * w)
        # Density per unit solid angle of each texel: p_ij / omega_i = Y_ij / sum(Y omega).
        self._density = (lum / total).reshape(b, h * w)
        self._cos_edges = torch.cos(torch.arange(h + 1, device=self._device, dtype=torch.float64) * (math.pi / h))

    @property
    def batch(self) -> int:
        return self._batch

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the maps."""
        return self._height, self._width

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def dtype(self) -> torch.dtype:
        """dtype of the directions and densities returned (float32 for half maps)."""
        return self._dtype

    def __repr__(self) -> str:
        return f"EnvironmentSampler(batch={self._batch}, shape={self.shape}, device={self._device})"

    def sample(self, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Draw ``n`` directions per map.

        Args:
            n: samples per map, an int >= 0.
            generator: a ``torch.Generator`` on the sampler's device (``None``: torch's default generator).
                The result depends only on its state (per map: ``n + 1`` float64 uniforms, a random
                permutation, then ``2n`` uniforms in :attr:`dtype`).

        Returns:
            ``(dirs, pdf)``: unit directions ``(B, n, 3)`` and their density per unit solid angle ``(B, n)``
            (positive), in :attr:`dtype`.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be an int >= 0, got {n!r}")
        if generator is not None:
            if not isinstance(generator, torch.Generator):
                raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
            if generator.device.type != self._device.type:
                raise ValueError(f"generator is on {generator.device} but the sampler is on {self._device}")
        b, h, w = self._batch, self._height, self._width
        check_memory(b * n * 160, f"{n} samples of {b} maps", self._device)
        # The uniforms of the texel choice are drawn sorted (normalised partial sums of exponential variates: the
        # order statistics of n uniforms) and the chosen texels then permuted at random (a fresh permutation per
        # map): the same distribution as n independent draws, while the binary search runs over sorted values,
        # several times faster than over random ones (branches predicted, the CDF read in order).
        e = torch.rand(b, n + 1, generator=generator, device=self._device, dtype=torch.float64)
        e = torch.log1p(e.neg_()).neg_().cumsum_(1)  # -log(1 - U) >= 0 is finite, as U < 1
        # u < 1 = the CDF's last entry: the texel found (the first entry above u) has a positive probability.
        u = (e[:, :n] / e[:, n:]).clamp_(max=1.0 - 2.0**-53)
        texel = torch.searchsorted(self._cdf, u, right=True).clamp_(max=h * w - 1)
        if n > 1 and b:
            texel = torch.stack([t[torch.randperm(n, generator=generator, device=self._device)] for t in texel])
        i = texel // w
        j = texel - i * w
        # Uniform in solid angle inside the texel: uniform in longitude, and in cos(colatitude) over its band.
        # (the fractions drawn in the output's dtype: in float32 they place a sample to 1e-7 of its texel's size)
        pos = torch.rand(2, b, n, generator=generator, device=self._device, dtype=self._dtype)
        lon = (j + pos[0].to(torch.float64)) * (2 * math.pi / w)
        c0 = self._cos_edges.index_select(0, i.reshape(-1)).view(b, n)
        c1 = self._cos_edges.index_select(0, i.reshape(-1) + 1).view(b, n)
        y = torch.addcmul(c0, c1 - c0, pos[1].to(torch.float64))
        s = torch.sqrt(((1 - y) * (1 + y)).clamp_min(0.0))
        dirs = torch.empty(b, n, 3, device=self._device, dtype=self._dtype)
        dirs[..., 0] = s * torch.cos(lon)
        dirs[..., 1] = y
        dirs[..., 2] = s * torch.sin(lon)
        return dirs, self._density.gather(1, texel).to(self._dtype)

    @property
    def density(self) -> Tensor:
        """``(B, H * W)`` float64 density per unit solid angle of each texel (row-major, ``i * W + j``), the value
        :meth:`pdf` returns inside it. Read-only: the sampler's own table, not a copy."""
        return self._density

    def texel(self, dirs: Tensor) -> Tensor:
        """Row-major index ``i * W + j`` (int64, ``dirs``'s shape without the last axis) of the texel holding
        each direction, by the rule :meth:`pdf` uses (so that a lookup of the map at these indices and the
        density agree texel for texel). Zero-length and non-finite directions give some valid index: their
        density is 0 in :meth:`pdf` only.

        Example:
            >>> EnvironmentSampler(torch.rand(1, 3, 2, 4)).texel(torch.tensor([[[0.0, 1.0, 0.0], [1.0, -1.0, 0.0]]]))
            tensor([[0, 4]])
        """
        check_float(dirs, "dirs")
        if dirs.shape[-1:] != (3,):
            raise ValueError(f"dirs must be (..., 3), got shape {tuple(dirs.shape)}")
        h, w = self._height, self._width
        uv = dir_to_uv(dirs.detach())
        j = (uv[..., 0] * w).floor().clamp(0, w - 1).to(torch.int64)
        i = (uv[..., 1] * h).floor().clamp(0, h - 1).to(torch.int64)
        return i * w + j

    def pdf(self, dirs: Tensor) -> Tensor:
        """Density per unit solid angle with which :meth:`sample` draws ``dirs`` (any directions, for MIS).

        The density of the texel that holds each direction (constant over the texel). Directions need not be
        unit length; zero-length and non-finite ones have density 0.

        Args:
            dirs: ``(B, ..., 3)`` floating directions; a batch of 1 broadcasts over the sampler's maps.

        Returns:
            ``(B, ...)`` densities in :attr:`dtype`.
        """
        check_float(dirs, "dirs")
        if dirs.dim() < 2 or dirs.shape[-1] != 3:
            raise ValueError(f"dirs must be (B, ..., 3), got shape {tuple(dirs.shape)}")
        if dirs.shape[0] != self._batch and dirs.shape[0] != 1:
            raise ValueError(f"dirs batch {dirs.shape[0]} does not match the sampler's {self._batch} maps (nor is 1)")
        if dirs.device != self._device:
            raise ValueError(f"dirs is on {dirs.device} but the sampler is on {self._device}")
        b = self._batch
        dirs = dirs.detach().expand(b, *dirs.shape[1:])
        texel = self.texel(dirs)
        d = dirs.to(compute_dtype(dirs))
        m = d.abs().amax(-1)
        valid = (m > 0) & (m < math.inf)  # NaN fails both
        pdf = self._density.gather(1, texel.reshape(b, math.prod(texel.shape[1:]))).reshape(texel.shape)
        return torch.where(valid, pdf, torch.zeros_like(pdf)).to(self._dtype)
