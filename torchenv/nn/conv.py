r"""Convolutions over equirect maps with sphere-aware ``"same"`` padding.

:class:`SphericalConv2d` is an ``nn.Conv2d`` (same parameters, same ``state_dict`` keys, so pretrained weights
load) whose input is padded by :func:`~torchenv.nn.padding.spherical_pad` instead of zeros: the padding is the
map's own texels across the seam and over the poles. With stride 1 the output has the input's size, and the
layer is equivariant to turns about +Y by whole texels:

.. math::

    \text{conv}(\text{roll}(x, k)) = \text{roll}(\text{conv}(x), k) \quad \text{for every integer column roll } k,

which a zero-padded convolution breaks at the seam.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from torchenv.core._checks import check_equirect, check_float
from torchenv.nn.padding import spherical_pad

__all__ = ["same_padding", "spherical_conv2d", "SphericalConv2d"]

IntPair = int | tuple[int, int]


def _pair(v: object, name: str) -> tuple[int, int]:
    """An int >= 1 or a pair of them, as a pair."""
    values = tuple(v) if isinstance(v, tuple | list) else (v, v)
    if len(values) != 2 or any(isinstance(a, bool) or not isinstance(a, int) or a < 1 for a in values):
        raise ValueError(f"{name} must be an int >= 1 or a pair (rows, columns) of them, got {v!r}")
    return values[0], values[1]


def same_padding(kernel_size: IntPair, dilation: IntPair = 1) -> tuple[int, int, int, int]:
    """The ``(top, bottom, left, right)`` pad of ``padding="same"``: ``dilation * (k - 1)`` in all, split evenly.

    Odd kernels pad ``dilation * (k - 1) / 2`` on both sides; even kernels one texel more at the bottom and the
    right (``torch.nn.Conv2d(padding="same")``'s split), so the kernel's reference tap is its upper-left middle.

    Example:
        >>> same_padding(3), same_padding((4, 2), dilation=(1, 3))
        ((1, 1, 1, 1), (1, 2, 1, 2))
    """
    (kh, kw), (dh, dw) = _pair(kernel_size, "kernel_size"), _pair(dilation, "dilation")
    rows, cols = dh * (kh - 1), dw * (kw - 1)
    return rows // 2, rows - rows // 2, cols // 2, cols - cols // 2


def spherical_conv2d(
    x: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    stride: IntPair = 1,
    dilation: IntPair = 1,
    groups: int = 1,
) -> Tensor:
    r"""``F.conv2d`` of equirect maps padded by :func:`~torchenv.nn.padding.spherical_pad` (``"same"`` size).

    The pad is :func:`same_padding` of the kernel: ``dilation * (k - 1)`` rows and columns in all, so it must
    not exceed ``H`` rows (``W = 2H`` columns): ``dilation * (k - 1) <= H``. Stride ``s`` then gives
    ``(ceil(H / s), ceil(2H / s))``, again ``(H', 2H')`` when ``s`` divides ``H``, and equivariance to column
    rolls by multiples of ``s``.

    Args:
        x: ``(B, C_in, H, 2H)``.
        weight: ``(C_out, C_in / groups, kh, kw)``.
        bias: ``(C_out,)`` or ``None``.
        stride, dilation: an int >= 1 or a pair (rows, columns).
        groups: as in ``F.conv2d``.

    Returns:
        ``(B, C_out, ceil(H / s_h), ceil(2H / s_w))``.

    Raises:
        ValueError: a bad shape (``x`` not ``(B, C, H, 2H)``, channels not matching ``weight``), a kernel
            reaching further than the limits above, bad ``stride`` / ``dilation``.

    Example:
        >>> import torch
        >>> x, w = torch.rand(2, 3, 8, 16), torch.rand(5, 3, 3, 3)
        >>> spherical_conv2d(x, w).shape
        torch.Size([2, 5, 8, 16])
    """
    x = check_equirect(x, "x")
    weight = check_float(weight, "weight")
    if weight.dim() != 4:
        raise ValueError(f"weight must be (C_out, C_in / groups, kh, kw), got shape {tuple(weight.shape)}")
    if isinstance(groups, bool) or not isinstance(groups, int) or groups < 1:
        raise ValueError(f"groups must be an int >= 1, got {groups!r}")
    if x.shape[1] != weight.shape[1] * groups:
        raise ValueError(f"x must have C_in = {weight.shape[1] * groups} channels (weight {tuple(weight.shape)}, "
                         f"groups {groups}), got shape {tuple(x.shape)}")
    stride, dilation = _pair(stride, "stride"), _pair(dilation, "dilation")
    pad = same_padding((weight.shape[2], weight.shape[3]), dilation)
    h = x.shape[2]
    if pad[0] + pad[1] > h:
        raise ValueError(f"the kernel reaches dilation * (k - 1) = {pad[0] + pad[1]} rows, more than the map's "
                         f"H = {h} (x of shape {tuple(x.shape)}): use a smaller kernel or dilation")
    return F.conv2d(spherical_pad(x, pad), weight, bias, stride, 0, dilation, groups)


class SphericalConv2d(nn.Conv2d):
    r"""``nn.Conv2d`` with :class:`~torchenv.nn.padding.SphericalPad` in front: ``padding="same"`` on the sphere.

    Same parameters, initialisation and ``state_dict`` as ``nn.Conv2d(..., padding=0)`` (so an ``nn.Conv2d``'s
    weights load into it); only the padding differs. The pad is :func:`same_padding`: ``dilation * (k - 1)``
    rows and columns in all, half on each side for odd kernels, one more at the bottom and right for even ones.
    With stride 1 the output has the input's size and ``conv(roll(x, k, -1)) == roll(conv(x), k, -1)`` exactly
    for integer ``k``; see :func:`spherical_conv2d` for strides and limits.

    Args:
        in_channels, out_channels, kernel_size, stride, dilation, groups, bias, device, dtype: as in
            ``nn.Conv2d`` (``kernel_size``, ``stride``, ``dilation``: an int or a pair (rows, columns)).

    Example:
        >>> import torch
        >>> conv = SphericalConv2d(3, 8, 3)
        >>> conv(torch.rand(2, 3, 16, 32)).shape
        torch.Size([2, 8, 16, 32])
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: IntPair,
        stride: IntPair = 1,
        dilation: IntPair = 1,
        groups: int = 1,
        bias: bool = True,
        device=None,
        dtype=None,
    ) -> None:
        kernel_size, stride, dilation = (_pair(kernel_size, "kernel_size"), _pair(stride, "stride"),
                                         _pair(dilation, "dilation"))
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, dilation=dilation,
                         groups=groups, bias=bias, device=device, dtype=dtype)
        self.spherical_padding = same_padding(kernel_size, dilation)

    def forward(self, x: Tensor) -> Tensor:
        return spherical_conv2d(x, self.weight, self.bias, self.stride, self.dilation, self.groups)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", spherical_padding={self.spherical_padding}"
