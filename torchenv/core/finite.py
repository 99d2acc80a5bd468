"""Non-finite texels (NaN, +-inf): one policy for every layer and command.

A clipped sun in a half-float EXR is an ordinary input, and one inf texel spread by a filter ruins whole
renders. So:

* **Local layers** read only the texels of each output's own footprint: lookups (``RadialSample``,
  ``CubeSample``) and conversions, ``"bilinear"`` and ``"area"`` alike (an area weight is stored only where
  the output texel overlaps the source texel). A non-finite texel stays in the outputs whose footprint holds
  it (an inf sun stays inf, never clipped), and nowhere else.
* **Filtering layers** whose kernels reach far (mip pyramids, whose row filters span whole rows near the
  poles; the lighting filters) refuse a map with non-finite texels: :func:`check_finite` raises
  :class:`NonFiniteError` naming how many texels are NaN and how many inf. (The check is skipped while
  tracing or exporting, where a data-dependent check cannot run.)
* **Reading and commands** check a map once: :func:`torchenv.io.read_env` and every command raise by default
  (naming the file and the counts); ``fix_nonfinite=True`` / ``--fix-nan`` replaces each non-finite texel by
  :func:`fix_nonfinite` (the mean of its finite neighbours, as ``maketx --fixnan``) and reports how many.

HDR values are never clipped: only NaN and +-inf count as non-finite.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from torchenv._runtime import capturing_graph

__all__ = ["NonFiniteError", "count_nonfinite", "check_finite", "fix_nonfinite"]


class NonFiniteError(ValueError):
    """A map holds NaN or inf texels where the operation cannot keep their effect local."""


def count_nonfinite(x: Tensor) -> tuple[int, int]:
    """``(NaN count, inf count)`` of the elements of ``x`` (one pass; synchronises a CUDA tensor)."""
    if not x.is_floating_point():
        return 0, 0
    nan = int(torch.isnan(x).sum())
    inf = int(torch.isinf(x).sum())
    return nan, inf


def describe(nan: int, inf: int) -> str:
    """``'3 NaN and 1 inf values'``: the counts as every message words them."""
    return f"{nan} NaN and {inf} inf values"


def check_finite(x: Tensor, name: str, what: str = "") -> Tensor:
    """Raise :class:`NonFiniteError` if ``x`` holds NaN or inf; return ``x`` unchanged.

    The message names ``name``, the counts and the cure. Skipped while tracing or exporting.
    """
    if capturing_graph() or not x.is_floating_point():
        return x
    # The sum first (one fast reduction; any NaN or inf makes it non-finite); the exact test only when it is
    # not finite, as a huge finite HDR map can overflow the sum.
    if bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all()):
        return x
    nan, inf = count_nonfinite(x)
    why = f" ({what})" if what else ""
    raise NonFiniteError(
        f"{name} has {describe(nan, inf)}{why}; replace them first, e.g. with torchenv.core.finite.fix_nonfinite "
        "(or read it with fix_nonfinite=True / --fix-nan)"
    )


def _pad(x: Tensor, wrap: bool) -> Tensor:
    # Columns wrap (longitude); rows and unwrapped columns get zeros, which count as neither value nor weight.
    if wrap:
        x = F.pad(x, (1, 1, 0, 0), mode="circular")
        return F.pad(x, (0, 0, 1, 1))
    return F.pad(x, (1, 1, 1, 1))


def fix_nonfinite(img: Tensor, wrap: bool = True) -> tuple[Tensor, int]:
    """Replace every NaN/inf element by the mean of its finite 8-neighbours (per channel), as ``maketx --fixnan``.

    Runs of non-finite texels are filled from their border inwards (each pass fills the elements that have a
    finite neighbour). Elements of a channel that has no finite value at all become 0.

    Args:
        img: ``(..., H, W)`` floating tensor (an image ``(C, H, W)``, a map ``(B, C, H, 2H)``, cube faces).
        wrap: columns wrap around (longitude in an equirect map); otherwise the borders are clamped.

    Returns:
        ``(fixed, count)``: a new tensor (the input is never modified) and the number of elements replaced.

    Example:
        >>> x = torch.ones(1, 3, 4)
        >>> x[0, 1, 1] = float("inf")
        >>> fixed, n = fix_nonfinite(x)
        >>> n, fixed[0, 1, 1].item()
        (1, 1.0)
    """
    if not isinstance(img, Tensor) or not img.is_floating_point() or img.dim() < 2:
        raise TypeError(f"img must be a floating tensor (..., H, W), got {getattr(img, 'shape', type(img))}")
    bad = ~torch.isfinite(img)
    count = int(bad.sum())
    if count == 0:
        return img.clone(), 0
    h, w = img.shape[-2:]
    x = img.reshape(-1, 1, h, w).clone()
    bad = bad.reshape(-1, 1, h, w)
    ones = torch.ones(1, 1, 3, 3, dtype=x.dtype, device=x.device)
    for _ in range(h + w):  # each pass moves the filled border one texel inwards
        if not bool(bad.any()):
            break
        good = (~bad).to(x.dtype)
        val = torch.where(bad, torch.zeros_like(x), x)
        s = F.conv2d(_pad(val, wrap), ones)
        n = F.conv2d(_pad(good, wrap), ones)
        fill = bad & (n > 0)
        x = torch.where(fill, s / n.clamp_min(1), x)
        bad = bad & ~fill
    x = torch.where(bad, torch.zeros_like(x), x)  # channels with nothing finite at all
    return x.reshape(img.shape), count
