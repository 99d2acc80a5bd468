"""Display of linear radiance: the ACES filmic tone curve (the demo's and ``torchenv shade``'s PNG frames).

May import: torch.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["tonemap"]


def tonemap(x: Tensor, exposure: float = 1.0) -> Tensor:
    r"""ACES filmic curve (Narkowicz's fit) of linear radiance, to ``[0, 1]`` (encode sRGB afterwards).

    ``y = x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)`` with ``x = exposure * radiance``, clamped; NaN -> 0.

    Example:
        >>> tonemap(torch.tensor([0.0, 1.0, 1e4]))
        tensor([0.0000, 0.8038, 1.0000])
    """
    x = torch.nan_to_num(x * exposure, nan=0.0, posinf=1e6).clamp(min=0)
    return (x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)).clamp(0, 1)

