"""Measures of images: PSNR, masked (the demo's statistics and the tests' accuracy bars).

May import: torch.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["psnr"]


def psnr(a: Tensor, b: Tensor, mask: Tensor | None = None, peak: float = 1.0) -> float | None:
    """PSNR in dB of ``a`` against ``b``, ``10 log10(peak^2 / MSE)``, over the ``mask`` if given.

    Args:
        a, b: ``(..., H, W)`` images (compared in float64).
        mask: where to compare, broadcast to ``a``: ``(H, W)``, or ``(B, 1, H, W)`` for ``(B, C, H, W)`` images;
            bool, or floating with ``> 0.5`` inside (a rasterizer's coverage).
        peak: the largest value (1 for tone-mapped images).

    Returns:
        ``inf`` for equal images; ``None`` when the mask selects nothing (an object out of view).

    Example:
        >>> a = torch.zeros(1, 3, 2, 2, dtype=torch.float64)
        >>> psnr(a, a + 0.1), psnr(a, a), psnr(a, a + 0.1, torch.zeros(1, 1, 2, 2))
        (20.0, inf, None)
    """
    err = (a.double() - b.double()) ** 2
    if mask is not None:
        err = err[(mask if mask.dtype == torch.bool else mask > 0.5).expand_as(err)]
    if not err.numel():
        return None
    mse = float(err.mean())
    return math.inf if mse == 0 else 10 * math.log10(peak * peak / mse)
