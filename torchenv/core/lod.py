r"""Level of detail for environment lookups, from the screen: per pixel and per object.

The level that a lookup along direction ``d(x, y)`` needs is the angle its pixel spans on the sphere, in
level-0 texels of the map: ``lod = log2(footprint / (pi / H)) + bias`` (``pi / H`` is a texel's angular size
at the equator of an ``(H, 2H)`` map, and of every texel of a :func:`~torchenv.core.mip.pole_aware_pyramid` level).

* :func:`pixel_lod` with ``mode="arc"`` (the default) measures the footprint as the arc between the unit
  directions of neighbouring pixels, ``2 atan2(|a - b|, |a + b|)``: exact for any angle, finite gradients, and blind
  to how the sphere is parametrised, so there is no seam line at the longitude wrap and no wedge at the poles.
* ``mode="uv"`` is what hardware does (``textureQueryLod``): the screen derivatives of the texel coordinates
  ``(u W, v H)``. ``u`` jumps by ``W`` at the wrap (a line of very coarse levels along the seam) and changes
  without bound near the poles (a wedge of coarse levels): kept only to show that failure.
* :class:`ObjectMipLevel`: one level for a whole object, from the gradients of its normal (or reflection)
  buffer inside its mask. The demo's ``CalcMipLevel`` did this per pixel with a bias, which makes a
  flat-shaded, low-poly model show its facets (the derivative is 0 inside a facet and huge on its edges).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv.core._checks import check_choice, check_float, check_number, check_size
from torchenv.core.geometry import dir_to_uv, unit_planes

__all__ = ["LOD_MODES", "pixel_lod", "PixelLod", "ObjectMipLevel"]

LOD_MODES = ("arc", "uv")
MIN_LOD = -16.0  # floor of a zero footprint (constant or invalid directions): level 0 after the sampler clamps
_LN2 = math.log(2.0)


def _safe_sqrt(x: Tensor) -> Tensor:
    """``sqrt(max(x, 0))`` with a zero (not infinite) gradient at 0."""
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, 1.0)), 0.0)


def _arc(a: tuple[Tensor, ...], b: tuple[Tensor, ...]) -> Tensor:
    """Angle between unit vectors given as planes: ``2 atan2(|a - b|, |a + b|)``, ``|a + b|^2 = 4 - |a - b|^2``.

    As accurate as ``atan2(|a x b|, a . b)`` for tiny and large angles (``acos(a . b)`` loses everything below
    ~1e-4 rad in float32), and never on atan2's branch cut: for antipodal neighbours the cross-product form
    computes ``atan2(+0, -1)``, which exported to ONNX gives ``-pi`` (onnxruntime drops the sign of zero).
    """
    d2 = sum((p - q) * (p - q) for p, q in zip(a, b, strict=True))
    return 2.0 * torch.atan2(_safe_sqrt(d2), _safe_sqrt(4.0 - d2))


def _neighbour_arcs(n: tuple[Tensor, ...], dim: int) -> Tensor:
    """Angles between the unit directions (planes) of neighbouring pixels along ``dim`` (one fewer there)."""
    m = n[0].shape[dim]
    return _arc(tuple(p.narrow(dim, 1, m - 1) for p in n), tuple(p.narrow(dim, 0, m - 1) for p in n))


def _pad1(t: Tensor, dim: int, before: bool) -> Tensor:
    """``t`` with one zero slice added before (or after) it along ``dim`` (1 or 2 of a ``(B, h, w)`` tensor)."""
    pad = (1, 0) if before else (0, 1)
    return F.pad(t, pad if dim == 2 else (0, 0, *pad))


def _both_sides(diff: Tensor, ok: Tensor, dim: int) -> Tensor:
    """Per-pixel value from the ``n - 1`` neighbour differences along ``dim``: the mean of the valid sides.

    Interior pixels average their left and right differences (a central difference); border pixels and pixels
    with one invalid neighbour use the one side they have; pixels with none get 0.
    """
    okf = ok.to(diff.dtype)
    val = torch.where(ok, diff, 0.0)
    num = _pad1(val, dim, True) + _pad1(val, dim, False)
    cnt = _pad1(okf, dim, True) + _pad1(okf, dim, False)
    return num / cnt.clamp_min(1)


def _footprint_lod(footprint: Tensor, tex_height: int, bias: float) -> Tensor:
    """``log2(footprint / (pi / H)) + bias``; footprints below ``2^MIN_LOD`` texels count as that."""
    texel = math.pi / tex_height
    floor = texel * 2.0**MIN_LOD
    return torch.log(footprint.clamp_min(floor) / texel) / _LN2 + bias


def pixel_lod(dirs: Tensor, tex_height: int, bias: float = 0.0, mode: str = "arc") -> Tensor:
    r"""Per-pixel level of detail of an image of lookup directions.

    ``mode="arc"``: ``lod = log2(max(f_x, f_y) / (pi / H)) + bias``, where ``f_x`` is the angle between the
    unit directions of horizontally neighbouring pixels, ``2 atan2(|a - b|, |a + b|)`` (the mean of the left and
    right neighbours' angles; one-sided at the image border), ``f_y`` the same vertically; the larger of the two
    as GL does. ``mode="uv"``: the same with the screen differences of the texel coordinates
    ``(u 2H, v H)`` (:func:`torchenv.core.geometry.dir_to_uv`) in place of the angles: the hardware-style level, with
    its seam line and pole wedges.

    Zero or non-finite directions are invalid: their differences are skipped (a neighbour then uses its other
    side) and a pixel with no valid difference, or a zero footprint, gets the floor ``MIN_LOD + bias``
    (``-16 + bias``, level 0 once the sampler clamps). The result is always finite.

    Args:
        dirs: ``(B, h, w, 3)`` lookup directions (e.g. reflection vectors of a G-buffer), any length.
        tex_height: ``H`` of the level-0 map ``(H, 2H)``.
        bias: added to the level.
        mode: ``"arc"`` or ``"uv"``.

    Returns:
        ``(B, h, w)`` levels in float32 (float64 for float64 input).

    Example:
        >>> d = torch.randn(1, 4, 6, 3)
        >>> pixel_lod(d, 256).shape
        torch.Size([1, 4, 6])
    """
    check_choice(mode, LOD_MODES, "mode")
    dirs = check_float(dirs, "dirs")
    if dirs.dim() != 4 or dirs.shape[-1] != 3:
        raise ValueError(f"dirs must be (B, h, w, 3), got shape {tuple(dirs.shape)}")
    tex_height = check_size(tex_height, "tex_height")
    bias = check_number(bias, "bias")
    n, valid = unit_planes(dirs)
    ok_x = valid[:, :, 1:] & valid[:, :, :-1]
    ok_y = valid[:, 1:] & valid[:, :-1]
    if mode == "arc":
        fx = _both_sides(_neighbour_arcs(n, 2), ok_x, 2)
        fy = _both_sides(_neighbour_arcs(n, 1), ok_y, 1)
    else:
        uv = dir_to_uv(torch.stack(n, -1))
        s, t = uv[..., 0] * (2.0 * tex_height), uv[..., 1] * tex_height
        gx = [_both_sides(c[:, :, 1:] - c[:, :, :-1], ok_x, 2) for c in (s, t)]
        gy = [_both_sides(c[:, 1:] - c[:, :-1], ok_y, 1) for c in (s, t)]
        texel = math.pi / tex_height
        fx = _safe_sqrt(gx[0] * gx[0] + gx[1] * gx[1]) * texel
        fy = _safe_sqrt(gy[0] * gy[0] + gy[1] * gy[1]) * texel
    return _footprint_lod(torch.maximum(fx, fy), tex_height, bias)


class PixelLod(nn.Module):
    """Module form of :func:`pixel_lod`: ``forward(dirs (B, h, w, 3)) -> (B, h, w)``.

    Example:
        >>> PixelLod(256, bias=0.5)(torch.randn(2, 3, 5, 3)).shape
        torch.Size([2, 3, 5])
    """

    def __init__(self, tex_height: int, bias: float = 0.0, mode: str = "arc") -> None:
        super().__init__()
        self.tex_height = check_size(tex_height, "tex_height")
        self.bias = check_number(bias, "bias")
        self.mode = check_choice(mode, LOD_MODES, "mode")

    def forward(self, dirs: Tensor) -> Tensor:
        return pixel_lod(dirs, self.tex_height, self.bias, self.mode)


class ObjectMipLevel(nn.Module):
    r"""One level of detail per object, from its normal (or reflection) buffer: ``(B, 3, h, w), mask -> (B,)``.

    ``lod = log2(max(m_x, m_y) / (pi / H)) + bias``, where ``m_x`` is the **mean** over the object of the angle
    between horizontally neighbouring unit directions, ``min(2 atan2(|a - b|, |a + b|), max_jump)``, over the
    pairs with both pixels inside the mask (so the silhouette, where the buffer meets the background, does not
    count), and ``m_y`` the same vertically.

    Why the mean (of per-pair angles, clipped): the sum of the angles along a row is the total turning of the
    normal across the object, and it is the same whether the normal turns smoothly or in jumps at facet edges.
    So a flat-shaded low-poly mesh, whose derivative is 0 inside every facet and large on the edges, gets the
    level of the smooth surface it approximates, and every facet gets the same level. A median would return 0
    for it (most pixels lie inside a facet), a per-pixel level shows the facets. Clipping each angle at
    ``max_jump`` (60 degrees by default, above the dihedral angles of low-poly meshes) keeps occlusion edges
    inside the mask, where the normal jumps without any curvature, from dominating.

    For a mirror, pass reflection vectors, or normals with ``bias=1`` (reflection doubles the normal's turning).
    An empty mask (no pair of neighbouring pixels inside it) gives level 0; a constant direction gives the floor
    ``MIN_LOD + bias``; zero and non-finite directions count as outside the mask.

    Args:
        tex_height: ``H`` of the level-0 map ``(H, 2H)``.
        bias: added to the level.
        max_jump: largest angle (radians) one pair of neighbours may contribute.

    Example:
        >>> n = torch.randn(2, 3, 16, 16)
        >>> ObjectMipLevel(256)(n, torch.ones(2, 1, 16, 16)).shape
        torch.Size([2])
    """

    def __init__(self, tex_height: int, bias: float = 0.0, max_jump: float = math.pi / 3) -> None:
        super().__init__()
        self.tex_height = check_size(tex_height, "tex_height")
        self.bias = check_number(bias, "bias")
        if not 0 < max_jump <= math.pi:
            raise ValueError(f"max_jump must lie in (0, pi], got {max_jump!r}")
        self.max_jump = float(max_jump)

    def forward(self, dirs: Tensor, mask: Tensor) -> Tensor:
        dirs = check_float(dirs, "dirs")
        if dirs.dim() != 4 or dirs.shape[1] != 3:
            raise ValueError(f"dirs must be (B, 3, h, w), got shape {tuple(dirs.shape)}")
        b, _, h, w = dirs.shape
        if not isinstance(mask, Tensor) or tuple(mask.shape) != (b, 1, h, w):
            got = tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__
            raise ValueError(f"mask must be a (B, 1, h, w) = ({b}, 1, {h}, {w}) tensor, got {got}")
        n, valid = unit_planes(dirs.permute(0, 2, 3, 1))
        inside = valid & ((mask[:, 0] > 0.5) if mask.dtype != torch.bool else mask[:, 0])
        means, counts = [], []
        for dim in (2, 1):
            ok = inside.narrow(dim, 1, inside.shape[dim] - 1) & inside.narrow(dim, 0, inside.shape[dim] - 1)
            arc = _neighbour_arcs(n, dim).clamp(max=self.max_jump)
            ang = torch.where(ok, arc, 0.0)
            cnt = ok.to(arc.dtype).sum((1, 2))
            means.append(ang.sum((1, 2)) / cnt.clamp_min(1))
            counts.append(cnt)
        level = _footprint_lod(torch.maximum(means[0], means[1]), self.tex_height, self.bias)
        return torch.where(counts[0] + counts[1] > 0, level, 0.0)
