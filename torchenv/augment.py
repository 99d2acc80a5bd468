r"""Training-pipeline augmentations for panoramas and environment lighting, in the style of kornia.

* :class:`RandomEquirectRotation`: a random 3-D rotation of equirect panoramas ``(B, C, H, 2H)``; a kornia
  ``GeometricAugmentationBase2D``, so it composes with kornia's own augmentations in
  ``AugmentationSequential``, replays from ``params=`` and inverts. The deterministic core is
  :func:`rotate_equirect` / :class:`EquirectRotation` (exportable to ONNX).
* :class:`RandomPerspectiveView`: random perspective crops of panoramas, with the camera of each crop
  (intrinsics and rotation) for labels. Core: :func:`perspective_view`.
* :class:`RandomEnvironmentLighting`: relights normal buffers with randomly chosen, randomly turned
  environments from a bank, through the deferred-shading layer :func:`torchenv.shading.shade`.

Conventions (``+Y`` up, equirect ``u = atan2(z, x) / 2pi``, ``v = acos(y) / pi``, row 0 at ``+Y``; see
:mod:`torchenv.geometry`). The *viewer* of a panorama sits at its centre pixel ``(u, v) = (0.5, 0.5)``, which
looks along ``-X``; its right is ``-Z`` (``u = 0.75``) and its up ``+Y``. Angles are in degrees, as in kornia,
and all rotations are right-handed:

.. math::

    R = R_Y(\text{yaw}) \, R_Z(\text{pitch}) \, R_X(\text{roll}), \qquad
    \text{out}(d) = \text{in}(R^\top d).

``R`` maps input directions to output directions (as kornia's ``transform_matrix`` maps input to output
pixels): the content at direction ``e`` moves to ``R e``. For the viewer this means: a positive yaw turns the
view right (the content moves left, by ``yaw W / 360`` columns: a yaw of ``360 / W`` degrees is
``torch.roll(x, -1, -1)``); a positive pitch tilts the view up (the content moves down); a positive roll turns
the content counter-clockwise as displayed, kornia's sign for 2-D rotations. ``inverse()`` rotates by ``R^T``.

Seams and poles: rotated lookups filter across the longitude seam and across the poles exactly as
:func:`torchenv.sampling.radial_sample` does (the padded-texture scheme of :mod:`torchenv.sampling`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import kornia.augmentation as K
import torch
import torch.nn.functional as F
from kornia.augmentation import random_generator as rg
from kornia.constants import Resample
from torch import Tensor, nn

from . import native
from ._checks import check_choice, check_equirect, check_float, check_memory, check_size, compute_dtype
from .geometry import dir_to_lonlat, equirect_dirs, uv_to_dir
from .mip import pole_aware_pyramid
from .sampling import (
    capturing_graph,
    constant_cache,
    equirect_grid,
    grid_sample_parallel,
    pad_equirect,
    radial_sample,
)
from .shading import LODS, _check_material, shade

__all__ = [
    "ROTATION_MODES",
    "rotation_from_angles",
    "rotate_equirect",
    "EquirectRotation",
    "perspective_view",
    "RandomEquirectRotation",
    "RandomPerspectiveView",
    "RandomEnvironmentLighting",
]

ROTATION_MODES = ("bilinear", "nearest", "area")
# OpenCV camera axes (right, down, forward) of the panorama's viewer (-Z, -Y, -X), as the columns of a matrix.
_VIEWER_AXES = ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0), (-1.0, 0.0, 0.0))


def _refuse(kind: str) -> NotImplementedError:
    return NotImplementedError(
        f"{kind} cannot follow a panorama rotation: its recorded transform is a 3-D rotation of directions "
        "(B, 3, 3), not a pixel homography, and a box or point on an equirect map does not stay a box or a "
        "point under it. Rotate directions with the recorded transform_matrix instead, or pass only "
        "'input' and 'mask' data keys."
    )


# --------------------------------------------------------------------------------------------- rotations


def rotation_from_angles(yaw: Tensor, pitch: Tensor, roll: Tensor) -> Tensor:
    r"""Rotations ``R = R_Y(yaw) R_Z(pitch) R_X(roll)`` ``(B, 3, 3)`` of angles in degrees ``(B,)``.

    See the module docstring for what each angle does to a panorama.

    Example:
        >>> R = rotation_from_angles(torch.tensor([90.0]), torch.zeros(1), torch.zeros(1))
        >>> (R[0] @ torch.tensor([1.0, 0.0, 0.0])).round() + 0.0  # yaw 90: +X goes to -Z
        tensor([ 0.,  0., -1.])
    """
    yaw, pitch, roll = (torch.deg2rad(check_float(a, n)) for a, n in ((yaw, "yaw"), (pitch, "pitch"),
                                                                   (roll, "roll")))
    o, z = torch.ones_like(yaw), torch.zeros_like(yaw)

    def mat(*rows: Tensor) -> Tensor:
        return torch.stack(rows, -1).view(*yaw.shape, 3, 3)

    cy, sy, cp, sp, cr, sr = yaw.cos(), yaw.sin(), pitch.cos(), pitch.sin(), roll.cos(), roll.sin()
    r_y = mat(cy, z, sy, z, o, z, -sy, z, cy)
    r_z = mat(cp, -sp, z, sp, cp, z, z, z, o)
    r_x = mat(o, z, z, z, cr, -sr, z, sr, cr)
    return r_y @ r_z @ r_x


@constant_cache(maxsize=32)
def _output_dirs(height: int, k: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """Directions ``(k^2, 3, H W)`` (planar) looked up for each output texel.

    ``k = 1``: the texel centres; otherwise ``k x k`` equal solid-angle strata of each texel, uniform in
    longitude and ``cos`` colatitude.
    """
    if k == 1:
        d = equirect_dirs(height, dtype=torch.float64).unsqueeze(0)
    else:
        s = (torch.arange(k, dtype=torch.float64) + 0.5) / k
        c = torch.cos(torch.arange(height + 1, dtype=torch.float64) * (math.pi / height))
        v = torch.acos(c[:-1] + (c[1:] - c[:-1]) * s.view(k, 1)) / math.pi  # (k, H)
        u = (torch.arange(2 * height, dtype=torch.float64) + s.view(k, 1)) / (2 * height)  # (k, W)
        uv = torch.stack(torch.broadcast_tensors(u.view(1, k, 1, -1), v.view(k, 1, -1, 1)), -1)
        d = uv_to_dir(uv).view(k * k, height, 2 * height, 3)
    return d.permute(0, 3, 1, 2).reshape(-1, 3, d.shape[1] * d.shape[2]).to(device, dtype).contiguous()


@constant_cache(maxsize=32)
def _output_dirs_interleaved(height: int, k: int) -> Tensor:
    """:func:`_output_dirs` as ``(k^2, H, W, 3)`` float32 on the CPU, the layout of the native kernel."""
    d = _output_dirs(height, k, torch.device("cpu"), torch.float32)
    return d.view(k * k, 3, height, 2 * height).permute(0, 2, 3, 1).contiguous()


def _grid(rot: Tensor, d: Tensor, h: int, w: int) -> Tensor:
    """``grid_sample`` coordinates ``(n, H, W, 2)`` in the padded map of ``R^T d``, ``rot (n, 3, 3)``."""
    # e = R^T d as one (3 n, 3) @ (3, H W) product, laid out (3, n, H, W): dir_to_lonlat reads the planes.
    e = (rot.permute(2, 0, 1).reshape(-1, 3) @ d).view(3, -1, h, w).movedim(0, -1)
    lon, colat = dir_to_lonlat(e, from_minus_x=True)
    return equirect_grid(lon, colat, 0, 0, w, h, w + 2, h + 2, lon_offset=math.pi)


def _rotate_grid(tex: Tensor, rot: Tensor, dirs: Tensor, kernel: str) -> Tensor:
    """``tex (B, C, H, W)`` looked up along ``R^T d`` for ``rot (B or 1, 3, 3)``, one ``grid_sample`` of the
    padded map (:func:`torchenv.sampling.pad_equirect`) per stratum of ``dirs`` (see :func:`_output_dirs`).
    """
    b, _, h, w = tex.shape
    # One rotation for the whole batch (same_on_batch, a fixed EquirectRotation): one grid, broadcast.
    if b > 1 and not capturing_graph() and not rot.requires_grad and bool((rot == rot[:1]).all()):
        rot = rot[:1]
    if native.usable(tex, rot):  # R^T d, uv and the filtering fused, one pass per stratum
        out = tex.new_empty(tex.shape)  # contiguous whatever the input's layout
        strata = _output_dirs_interleaved(h, math.isqrt(dirs.shape[0]))
        for s, d in enumerate(strata.unbind(0)):
            native.equirect(tex, d.unsqueeze(0), kernel == "nearest", rot=rot.transpose(1, 2), out=out,
                            alpha=1.0 / len(strata), add=s > 0)
        return out
    padded = pad_equirect(tex)
    one_pass = rot.shape[0] == 1 or capturing_graph() or tex.device.type != "cpu"
    acc = None
    for d in dirs.unbind(0):
        if one_pass:
            grid = _grid(rot, d, h, w)
        else:  # on a CPU, a map at a time: the grid's temporaries stay in the caches (a 2-3x faster grid)
            grid = torch.cat([_grid(r, d, h, w) for r in rot.split(1)])
        out = grid_sample_parallel(padded, grid.expand(b, -1, -1, -1), kernel)
        acc = out if acc is None else acc + out
    return acc if len(dirs) == 1 else acc / len(dirs)


def _shift_columns(x: Tensor, shift: float, nearest: bool, out: Tensor | None = None) -> Tensor:
    """``x (C, H, W)`` looked up ``shift`` columns to the right, wrapping: a rotation about +Y alone.

    At the texel centres such a lookup stays on the row centres, so bilinear filtering is a lerp of the
    columns ``j + k`` and ``j + k + 1`` (mod W): no grid, no seam, and exact for whole columns. Written into
    ``out`` in one pass if given (no autograd), else built from rolled copies.
    """
    w = x.shape[-1]
    k = math.floor(shift + 0.5) if nearest else math.floor(shift)
    frac = 0.0 if nearest else shift - k
    k %= w
    if out is None:
        a = x.roll(-k, -1)
        return a if frac == 0 else torch.lerp(a, a.roll(-1, -1), frac)
    if frac == 0:
        out[..., :w - k].copy_(x[..., k:])
        out[..., w - k:].copy_(x[..., :k])
        return out
    # Three runs of output columns whose two source columns do not wrap inside the run.
    torch.lerp(x[..., k:w - 1], x[..., k + 1:], frac, out=out[..., :w - k - 1])
    torch.lerp(x[..., w - 1:], x[..., :1], frac, out=out[..., w - k - 1:w - k])
    torch.lerp(x[..., :k], x[..., 1:k + 1], frac, out=out[..., w - k:])
    return out


def rotate_equirect(equi: Tensor, rotation: Tensor, mode: str = "bilinear", area_samples: int = 3) -> Tensor:
    r"""Rotate equirect maps: ``out(d) = equi(R^T d)`` at the output texel centres (module docstring).

    Modes:

    * ``"bilinear"``: one bilinear lookup per output texel, seamless across the longitude seam and the poles
      (identical to :func:`torchenv.sampling.radial_sample` along the rotated directions).
    * ``"nearest"``: the nearest input texel (for label maps and masks).
    * ``"area"``: the solid-angle mean of the bilinear map over the output texel, estimated with
      ``area_samples**2`` equal solid-angle strata (uniform in longitude and ``cos`` colatitude). Use it
      where the rotation shrinks detail (e.g. a pitch that brings the input's poles, where its texels are
      tiny, to the output's equator). Costs ``area_samples**2`` bilinear passes.

    A rotation about +Y alone (a pure yaw, the identity included) keeps the lookups on the row centres: it is
    done as a shift of the columns (the lerp of two of them), exactly, with no grid: the identity gives an
    exact copy and a yaw of whole texels an exact ``torch.roll``. Other rotations build the sampling grid
    (two ``atan2`` per texel) and make one ``grid_sample`` of the padded map of
    :func:`torchenv.sampling.pad_equirect`, exact across the seam and the poles by construction; rotations
    that are the same for the whole batch share one grid. On the CPU in float32 without gradients the rotation,
    the lookup and the filtering are one fused pass of :mod:`torchenv.native` instead (the same result to
    float32 rounding). Gradients flow to ``equi`` and to ``rotation``.

    Args:
        equi: ``(B, C, H, 2H)`` maps (any channel count; half types are filtered in float32).
        rotation: ``(B, 3, 3)``, ``(1, 3, 3)`` or ``(3, 3)`` rotations ``R`` (input to output directions).
        mode: ``"bilinear"``, ``"nearest"`` or ``"area"``.
        area_samples: strata per axis for ``"area"``.

    Returns:
        ``(B, C, H, 2H)`` in the dtype of ``equi``.

    Example:
        >>> equi = torch.rand(2, 3, 16, 32)
        >>> yaw = rotation_from_angles(torch.tensor([360 / 32] * 2), torch.zeros(2), torch.zeros(2))
        >>> torch.allclose(rotate_equirect(equi, yaw), equi.roll(-1, -1), atol=1e-5)
        True
    """
    check_equirect(equi, "equi")
    check_choice(mode, ROTATION_MODES, "mode")
    k = check_size(area_samples, "area_samples") if mode == "area" else 1
    check_float(rotation, "rotation")
    b = equi.shape[0]
    if rotation.shape[-2:] != (3, 3) or rotation.dim() not in (2, 3) or (
            rotation.dim() == 3 and rotation.shape[0] not in (1, b)):
        raise ValueError(f"rotation must be (B, 3, 3) with B = {b}, (1, 3, 3) or (3, 3), "
                         f"got {tuple(rotation.shape)}")
    if rotation.device != equi.device:
        raise ValueError(f"rotation is on {rotation.device} but equi is on {equi.device}: "
                         "move them to one device")
    if b == 0:  # an empty batch: a valid, empty result
        return equi.new_zeros(equi.shape)
    dtype = compute_dtype(equi)
    tex, rot = equi.to(dtype), rotation.to(dtype).reshape(-1, 3, 3)
    dirs = _output_dirs(equi.shape[-2], k, tex.device, dtype)
    kernel = "nearest" if mode == "nearest" else "bilinear"
    if capturing_graph() or (torch.is_grad_enabled() and rot.requires_grad):
        return _rotate_grid(tex, rot, dirs, kernel).to(equi.dtype)
    # Rotations about +Y alone (row and column 1 exactly e_y; the identity among them) shift columns, exactly
    # (see _shift_columns). The others are rotated as one batch.
    rot = rot.expand(b, 3, 3)
    e_y = torch.tensor([0.0, 1.0, 0.0], dtype=dtype, device=rot.device)
    about_y = (rot[:, 1] == e_y).all(1) & (rot[:, :, 1] == e_y).all(1)
    if mode == "area":  # its strata filter even without a rotation; only the identity is a plain copy
        about_y &= (rot == torch.eye(3, dtype=dtype, device=rot.device)).flatten(1).all(1)
    if not bool(about_y.any()):
        return _rotate_grid(tex, rot, dirs, kernel).to(equi.dtype)
    # out(u) = in(u + yaw / 2pi), the yaw of R_Y being atan2(R_02, R_00); in float64 (whole-column exactness).
    yaw = torch.atan2(rot[:, 0, 2].double(), rot[:, 0, 0].double())
    shifts = (yaw * (equi.shape[-1] / (2 * math.pi))).tolist()
    others = (~about_y).nonzero().squeeze(1)
    rotated = _rotate_grid(tex[others], rot[others], dirs, kernel) if others.numel() else None
    nearest = mode == "nearest"
    if torch.is_grad_enabled() and tex.requires_grad:  # differentiable: stacked from per-map results
        rest = iter(rotated.unbind(0) if rotated is not None else ())
        return torch.stack([_shift_columns(tex[s], shifts[s], nearest) if bool(about_y[s]) else next(rest)
                            for s in range(b)]).to(equi.dtype)
    out = torch.empty_like(tex)
    for s in about_y.nonzero().squeeze(1).tolist():
        _shift_columns(tex[s], shifts[s], nearest, out[s])
    if rotated is not None:
        out[others] = rotated
    return out.to(equi.dtype)


class EquirectRotation(nn.Module):
    r"""Module form of :func:`rotate_equirect` with a fixed rotation: ``forward(equi) -> (B, C, H, 2H)``.

    Args:
        rotation: ``(3, 3)`` or ``(B, 3, 3)`` rotation matrices (a buffer: moves with the module).
        mode, area_samples: as in :func:`rotate_equirect`.

    Example:
        >>> R = rotation_from_angles(torch.tensor([30.0]), torch.tensor([10.0]), torch.tensor([0.0]))
        >>> EquirectRotation(R)(torch.rand(1, 3, 16, 32)).shape
        torch.Size([1, 3, 16, 32])
    """

    def __init__(self, rotation: Tensor, mode: str = "bilinear", area_samples: int = 3) -> None:
        super().__init__()
        self.register_buffer("rotation", check_float(rotation, "rotation").clone())
        self.mode = check_choice(mode, ROTATION_MODES, "mode")
        self.area_samples = check_size(area_samples, "area_samples")

    def forward(self, equi: Tensor) -> Tensor:
        return rotate_equirect(equi, self.rotation, self.mode, self.area_samples)


# --------------------------------------------------------------------------------------------- views


def _intrinsics(fov: Tensor, size: tuple[int, int]) -> Tensor:
    # OpenCV pinhole of a horizontal field of view (degrees): square pixels, centred principal point.
    h, w = size
    f = (w / 2) / torch.tan(torch.deg2rad(fov) / 2)
    zero, one = torch.zeros_like(f), torch.ones_like(f)
    rows = (f, zero, zero + (w - 1) / 2, zero, f, zero + (h - 1) / 2, zero, zero, one)
    return torch.stack(rows, -1).view(*f.shape, 3, 3)


def _camera_to_world(rotation: Tensor) -> Tensor:
    # The viewer's OpenCV axes, turned by R^T: the viewer of the rotated panorama (module docstring).
    axes = rotation.new_tensor(_VIEWER_AXES).t()  # columns right, down, forward
    return rotation.transpose(-1, -2) @ axes


def perspective_view(equi: Tensor, rotation: Tensor, fov: Tensor, size: tuple[int, int],
                     mode: str = "bilinear") -> tuple[Tensor, Tensor, Tensor]:
    r"""Pinhole views ``(B, C, h, w)`` of equirect maps, and their cameras.

    The camera is the panorama's viewer (centre pixel, module docstring) turned like
    :func:`rotate_equirect` turns it: the view is the centre of ``rotate_equirect(equi, rotation)``. Cameras
    follow OpenCV: ``x`` right, ``y`` down, looking along ``+z``; a world direction ``d`` lands on pixel
    ``(x, y)`` (pixel centres at integers, ``(0, 0)`` top-left, as in kornia) with ``(x, y, 1) ~ K R_wc d``.

    Args:
        equi: ``(B, C, H, 2H)`` maps.
        rotation: ``(B, 3, 3)`` rotations (see :func:`rotation_from_angles`).
        fov: ``(B,)`` horizontal fields of view in degrees, in ``(0, 180)``.
        size: ``(h, w)`` of the views.
        mode: ``"bilinear"`` or ``"nearest"`` (:func:`torchenv.sampling.radial_sample`).

    Returns:
        ``(views, K, R_wc)``: views ``(B, C, h, w)``; intrinsics ``K`` ``(B, 3, 3)`` in pixels (square pixels,
        ``f = (w / 2) / tan(fov / 2)``, principal point ``((w - 1) / 2, (h - 1) / 2)``); world-to-camera
        rotations ``R_wc`` ``(B, 3, 3)`` (their rows are the camera's right, down and forward in the world).

    Example:
        >>> R = rotation_from_angles(torch.tensor([45.0]), torch.tensor([10.0]), torch.tensor([0.0]))
        >>> views, K, R_wc = perspective_view(torch.rand(1, 3, 32, 64), R, torch.tensor([90.0]), (24, 32))
        >>> views.shape, K[0, 0, 0].item()
        (torch.Size([1, 3, 24, 32]), 16.0)
    """
    check_equirect(equi, "equi")
    check_choice(mode, ("bilinear", "nearest"), "mode")
    h, w = (check_size(s, "size") for s in size)
    b = equi.shape[0]
    # Views, directions and grids: about 12 values per pixel and channel plane.
    check_memory(b * h * w * (equi.shape[1] + 12) * 8, f"perspective views of {h} x {w} (batch {b})", equi.device)
    rotation, fov = check_float(rotation, "rotation"), check_float(fov, "fov")
    if rotation.shape != (b, 3, 3) or fov.shape != (b,):
        raise ValueError(f"rotation must be ({b}, 3, 3) and fov ({b},), got {tuple(rotation.shape)} and "
                         f"{tuple(fov.shape)}")
    dtype = compute_dtype(equi)
    rotation, fov = rotation.to(equi.device, dtype), fov.to(equi.device, dtype)
    if bool(((fov <= 0) | (fov >= 180)).any()):
        raise ValueError(f"fov must be in (0, 180) degrees, got {fov.tolist()}")
    intr = _intrinsics(fov, (h, w))
    c2w = _camera_to_world(rotation)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype, device=equi.device),
                            torch.arange(w, dtype=dtype, device=equi.device), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).view(1, -1, 3)  # homogeneous pixel centres
    rays = pix @ (c2w @ torch.linalg.inv(intr)).transpose(1, 2)  # (B, h w, 3) world directions
    views = radial_sample(equi, rays.view(b, h, w, 3), mode)
    return views, intr, c2w.transpose(1, 2)


# --------------------------------------------------------------------------------------------- kornia


def _resample_mode(value: Any, allowed: tuple[str, ...]) -> str:
    mode = value.name.lower() if isinstance(value, Resample) else value
    return check_choice(mode, allowed, "resample")


class RandomEquirectRotation(K.GeometricAugmentationBase2D):
    r"""Rotate equirect panoramas ``(B, C, H, 2H)`` by random 3-D rotations, with probability ``p``.

    Each sample draws ``yaw``, ``pitch`` and ``roll`` (degrees, uniform in their ranges, by kornia's
    ``PlainUniformGenerator``) and is resampled by :func:`rotate_equirect` with
    ``R = R_Y(yaw) R_Z(pitch) R_X(roll)`` and ``out(d) = in(R^T d)``: positive yaw turns the view right (the
    content moves left by ``yaw W / 360`` columns), positive pitch tilts it up, positive roll turns the
    content counter-clockwise (module docstring). Independent uniform angles are not uniform rotations; the
    default (yaw only) keeps the horizon level.

    Kornia integration: ``transform_matrix`` records the ``(B, 3, 3)`` rotations ``R`` (input directions to
    output directions; the identity for skipped samples), ``aug(x, params=aug._params)`` replays a draw
    exactly, and ``inverse()`` (also :meth:`AugmentationSequential.inverse`) rotates by ``R^T``, giving the
    panorama back up to resampling loss. Masks (``data_keys=["input", "mask"]``) rotate with nearest lookups.
    Boxes and keypoints raise ``NotImplementedError``: the recorded transform is a rotation of directions, not
    a pixel homography, so chaining it as one would be wrong. For the same reason the chained
    ``AugmentationSequential.transform_matrix`` of a pipeline holding this augmentation is not a homography.

    Args:
        yaw, pitch, roll: a number ``x`` for ``(-x, x)``, or a ``(min, max)`` range, in degrees, within
            ``(-360, 360)``.
        resample: ``"bilinear"`` (seamless across the seam and the poles), ``"nearest"`` or ``"area"`` (the
            solid-angle mean over each output texel, ``area_samples**2`` bilinear passes; see
            :func:`rotate_equirect`).
        area_samples: strata per axis for ``"area"``.
        same_on_batch: one draw for the whole batch.
        p: probability of rotating each sample.
        keepdim: keep the input's rank (kornia's flag).

    Shape:
        - Input: ``(C, H, 2H)`` or ``(B, C, H, 2H)``.
        - Output: ``(B, C, H, 2H)``.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> aug = RandomEquirectRotation(yaw=180.0, pitch=10.0, p=1.0)
        >>> pano = torch.linspace(0, 1, 32).view(1, 1, 32, 1).expand(2, 3, 32, 64)  # a smooth panorama
        >>> out = aug(pano)
        >>> aug.transform_matrix.shape
        torch.Size([2, 3, 3])
        >>> torch.equal(aug(pano, params=aug._params), out)
        True
        >>> bool((aug.inverse(out) - pano).abs().max() < 0.05)
        True
    """

    def __init__(
        self,
        yaw: float | tuple[float, float] | Tensor = 180.0,
        pitch: float | tuple[float, float] | Tensor = 0.0,
        roll: float | tuple[float, float] | Tensor = 0.0,
        resample: str | Resample = "bilinear",
        area_samples: int = 3,
        same_on_batch: bool = False,
        p: float = 0.5,
        keepdim: bool = False,
    ) -> None:
        super().__init__(p=p, same_on_batch=same_on_batch, keepdim=keepdim)
        self._param_generator = rg.PlainUniformGenerator(
            (yaw, "yaw", 0.0, (-360.0, 360.0)),
            (pitch, "pitch", 0.0, (-360.0, 360.0)),
            (roll, "roll", 0.0, (-360.0, 360.0)),
        )
        self.flags = {"resample": _resample_mode(resample, ROTATION_MODES),
                      "area_samples": check_size(area_samples, "area_samples")}

    def compute_transformation(self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any]
                               ) -> Tensor:
        # In float32 at least: a half-precision rotation would be off by a fraction of a texel.
        dtype = compute_dtype(input)
        return rotation_from_angles(*(params[n].to(input.device, dtype) for n in ("yaw", "pitch", "roll")))

    def compute_inverse_transformation(self, transform: Tensor) -> Tensor:
        return transform.transpose(-1, -2)  # exact for rotations, unlike a numerical inverse

    def apply_transform(self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any],
                        transform: Tensor | None = None) -> Tensor:
        if not isinstance(transform, Tensor):
            raise TypeError(f"expected the rotation (B, 3, 3) as `transform`, got {type(transform).__name__}")
        check_equirect(input, f"{type(self).__name__} input")
        mode = _resample_mode(flags["resample"], ROTATION_MODES)
        return rotate_equirect(input, transform.to(input.device), mode, flags["area_samples"])

    def inverse_transform(self, input: Tensor, flags: dict[str, Any], transform: Tensor | None = None,
                          size: tuple[int, int] | None = None) -> Tensor:
        return self.apply_transform(input, self._params, flags, transform)

    def transform_boxes(self, *args: Any, **kwargs: Any) -> Any:
        raise _refuse("Boxes")

    def transform_keypoints(self, *args: Any, **kwargs: Any) -> Any:
        raise _refuse("Keypoints")

    def inverse_boxes(self, *args: Any, **kwargs: Any) -> Any:
        raise _refuse("Boxes")

    def inverse_keypoints(self, *args: Any, **kwargs: Any) -> Any:
        raise _refuse("Keypoints")


class RandomPerspectiveView(K.GeometricAugmentationBase2D):
    r"""Random perspective crops ``(B, C, h, w)`` of equirect panoramas, with their cameras for labels.

    Each sample draws a view direction (``yaw``, ``pitch``), a ``roll`` and a horizontal ``fov`` (degrees) and
    is rendered by :func:`perspective_view`: the camera is the panorama's viewer turned by
    ``R = R_Y(yaw) R_Z(pitch) R_X(roll)`` (positive yaw looks right, i.e. toward larger ``u``, positive
    pitch up; yaw 0, pitch 0 looks at the panorama's centre pixel). With ``uniform_sphere`` (the default) the
    pitch is drawn so that view directions are uniform on the sphere band between the pitch limits
    (``sin(pitch)`` uniform); otherwise the pitch is uniform in degrees.

    Cameras (OpenCV: ``x`` right, ``y`` down, looking along ``+z``): ``_params["intrinsics"]`` ``K``
    ``(B, 3, 3)`` in pixels and ``_params["rotation"]`` ``R_wc`` ``(B, 3, 3)`` world-to-camera, so a world
    direction ``d`` projects to the pixel ``(x, y, 1) ~ K R_wc d``; :meth:`camera` returns them. With
    ``return_camera=True`` the call returns ``(views, K, R_wc)`` (not composable in
    ``AugmentationSequential``, which expects a tensor). ``transform_matrix`` records the projections
    ``P = K R_wc`` (world direction to homogeneous pixel) and ``inverse()`` projects views back onto a
    panorama of the input's size (zeros outside the views). Boxes and keypoints raise
    ``NotImplementedError``. Every sample is cropped (a crop changes the shape, so it cannot be skipped).

    Args:
        size: ``(h, w)`` of the views.
        fov: a number or a ``(min, max)`` range of horizontal fields of view, degrees in ``(0, 180)``.
        yaw: a number ``x`` for ``(-x, x)`` or a range, degrees (default: all directions).
        pitch: as ``yaw``, within ``[-90, 90]``.
        roll: as ``yaw``.
        uniform_sphere: draw the pitch uniformly in ``sin(pitch)``.
        resample: ``"bilinear"`` or ``"nearest"``.
        same_on_batch: one draw for the whole batch.
        return_camera: return ``(views, K, R_wc)`` instead of the views.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> aug = RandomPerspectiveView((48, 64), fov=(60.0, 90.0))
        >>> views = aug(torch.rand(4, 3, 64, 128))
        >>> views.shape, aug.camera()[0].shape
        (torch.Size([4, 3, 48, 64]), torch.Size([4, 3, 3]))
    """

    def __init__(
        self,
        size: tuple[int, int],
        fov: float | tuple[float, float] = (60.0, 90.0),
        yaw: float | tuple[float, float] = 180.0,
        pitch: float | tuple[float, float] = 90.0,
        roll: float | tuple[float, float] = 0.0,
        uniform_sphere: bool = True,
        resample: str | Resample = "bilinear",
        same_on_batch: bool = False,
        return_camera: bool = False,
    ) -> None:
        super().__init__(p=1.0, same_on_batch=same_on_batch, keepdim=False)
        if not (isinstance(size, Sequence) and len(size) == 2):
            raise ValueError(f"size must be (h, w), got {size!r}")
        self.size = (check_size(size[0], "size[0]"), check_size(size[1], "size[1]"))
        fov_range = (float(fov), float(fov)) if isinstance(fov, int | float) else tuple(map(float, fov))
        if len(fov_range) != 2 or not 0 < fov_range[0] <= fov_range[1] < 180:
            raise ValueError(f"fov must be a number or a (min, max) range in (0, 180) degrees, got {fov!r}")
        lo, hi = (-float(pitch), float(pitch)) if isinstance(pitch, int | float) else tuple(map(float, pitch))
        if not -90 <= lo <= hi <= 90:
            raise ValueError(f"pitch must be a number or a (min, max) range in [-90, 90] degrees, "
                             f"got {pitch!r}")
        pitch_sampler = ((math.sin(math.radians(lo)), math.sin(math.radians(hi))), "pitch_sin", None, None) \
            if uniform_sphere else ((lo, hi), "pitch", None, None)
        self._param_generator = rg.PlainUniformGenerator(
            (yaw, "yaw", 0.0, (-360.0, 360.0)), pitch_sampler, (roll, "roll", 0.0, (-360.0, 360.0)),
            (fov_range, "fov", None, None),
        )
        self.flags = {"resample": _resample_mode(resample, ("bilinear", "nearest"))}
        self.return_camera = bool(return_camera)

    def generate_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        params = super().generate_parameters(batch_shape)
        if "pitch_sin" in params:
            params["pitch"] = torch.rad2deg(torch.asin(params.pop("pitch_sin").clamp(-1, 1)))
        rot = rotation_from_angles(params["yaw"], params["pitch"], params["roll"])
        params["rotation"] = _camera_to_world(rot).transpose(1, 2)
        params["intrinsics"] = _intrinsics(params["fov"], self.size)
        return params

    def camera(self, params: dict[str, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """``(K, R_wc)`` ``(B, 3, 3)`` of the last call (or of ``params``), computed from the angles."""
        params = self._params if params is None else params
        if not params:
            raise RuntimeError("no views drawn yet: call the augmentation first, or pass params")
        rot = rotation_from_angles(params["yaw"], params["pitch"], params["roll"])
        return _intrinsics(params["fov"], self.size), _camera_to_world(rot).transpose(1, 2)

    def compute_transformation(self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any]
                               ) -> Tensor:
        intr, r_wc = self.camera(params)
        return (intr @ r_wc).to(device=input.device, dtype=input.dtype)

    def apply_transform(self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any],
                        transform: Tensor | None = None) -> Tensor:
        mode = _resample_mode(flags["resample"], ("bilinear", "nearest"))
        rot = rotation_from_angles(params["yaw"], params["pitch"], params["roll"]).to(input.device)
        return perspective_view(input, rot, params["fov"].to(input.device), self.size, mode)[0]

    def inverse_transform(self, input: Tensor, flags: dict[str, Any], transform: Tensor | None = None,
                          size: tuple[int, int] | None = None) -> Tensor:
        if not isinstance(transform, Tensor) or size is None:
            raise TypeError("inverse needs the inverse projections (B, 3, 3) and the panorama size")
        b, c, h, w = input.shape
        dtype = compute_dtype(input)
        proj = torch.linalg.inv(transform.to(device=input.device, dtype=dtype))  # back to P = K R_wc
        dirs = equirect_dirs(size[0], input.device, dtype).view(1, -1, 3)
        pix = dirs @ proj.transpose(1, 2)  # (B, H W, 3) homogeneous pixels
        front = pix[..., 2] > 0
        z = torch.where(front, pix[..., 2], torch.ones_like(pix[..., 2]))
        grid = torch.stack([(2 * pix[..., 0] / z + 1) / w - 1, (2 * pix[..., 1] / z + 1) / h - 1], -1)
        grid = torch.where(front.unsqueeze(-1), grid, torch.full_like(grid, -2.0))  # behind: outside the view
        mode = _resample_mode(flags["resample"], ("bilinear", "nearest"))
        out = F.grid_sample(input.to(dtype), grid.view(b, size[0], size[1], 2), mode=mode,
                            padding_mode="zeros", align_corners=False)
        return out.to(input.dtype)

    def forward(self, input: Tensor, params: dict[str, Tensor] | None = None, **kwargs: Any) -> Any:
        views = super().forward(input, params=params, **kwargs)
        if not self.return_camera:
            return views
        return (views, *self.camera())

    def transform_boxes(self, *args: Any, **kwargs: Any) -> Any:
        raise NotImplementedError("Boxes cannot follow a perspective view of a panorama: its recorded "
                                  "transform projects directions, it is not a pixel homography")

    def transform_keypoints(self, *args: Any, **kwargs: Any) -> Any:
        raise NotImplementedError("Keypoints cannot follow a perspective view of a panorama: its recorded "
                                  "transform projects directions, it is not a pixel homography")

    inverse_boxes = transform_boxes
    inverse_keypoints = transform_keypoints


# --------------------------------------------------------------------------------------------- lighting


class RandomEnvironmentLighting(nn.Module):
    r"""Relight normal buffers with random environments from a bank, each turned by a random yaw.

    For each sample an environment ``k`` (uniformly) and a yaw (degrees, uniform in its range) are drawn by
    kornia's ``PlainUniformGenerator``; the environment is rotated as :class:`RandomEquirectRotation` rotates
    it (``R = R_Y(yaw)``, ``env'(d) = env(R^T d)``) and the normals are shaded by the deferred-shading layer,
    :func:`torchenv.shading.shade`, with an orthographic view along ``-Z`` and no background:

    .. math::

        r = v - 2 (v \cdot n) n, \quad v = (0, 0, -1), \qquad
        \text{image} = \text{mask} \cdot \text{env}_k(R^\top r)

    (a mirror; with ``fresnel`` Schlick's term blends in a grey base). The rotation is applied to the view and
    the normals instead of the map (reflection commutes with rotations): nothing is resampled. Unit normals
    are not required; zero normals see through (``r = v``). Gradients flow to the normals and to the bank.

    Args:
        envs: a bank ``(N, C, H, 2H)``, or a list of ``(C, H, 2H)`` / ``(1, C, H, 2H)`` maps (sizes may
            differ, the channel count may not). Kept as buffers (they move with the module).
        yaw: a number ``x`` for ``(-x, x)`` or a ``(min, max)`` range, degrees.
        same_on_batch: one environment and yaw for the whole batch.
        lod, bias: the reflection's level of detail, as in :func:`~torchenv.shading.shade`; other than
            ``"none"``, each map's :func:`~torchenv.mip.pole_aware_pyramid` is built once, here.
        fresnel, f0: as in :func:`~torchenv.shading.shade`.

    ``forward(normals (B, 3, h, w), mask (B, 1, h, w), params=None) -> (images (B, C, h, w), params)``;
    ``params`` holds ``"env_index"`` ``(B,)`` int64 and ``"yaw"`` ``(B,)``; passing it back replays a draw.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> light = RandomEnvironmentLighting(torch.rand(3, 3, 16, 32))
        >>> n = torch.nn.functional.normalize(torch.randn(2, 3, 8, 8), dim=1)
        >>> img, params = light(n, torch.ones(2, 1, 8, 8))
        >>> img.shape, params["env_index"].shape
        (torch.Size([2, 3, 8, 8]), torch.Size([2]))
    """

    def __init__(self, envs: Tensor | Sequence[Tensor], yaw: float | tuple[float, float] = 180.0,
                 same_on_batch: bool = False, lod: str = "none", bias: float = 0.0, fresnel: bool = False,
                 f0: float = 0.04) -> None:
        super().__init__()
        maps = list(envs.unbind(0)) if isinstance(envs, Tensor) and envs.dim() == 4 else list(envs)
        if not maps:
            raise ValueError("envs is empty: give a bank (N, C, H, 2H) or a list of (C, H, 2H) maps")
        self.lod = check_choice(lod, LODS, "lod")
        bias, f0, _ = _check_material(bias, f0, None)
        self.shading = {"bias": bias, "fresnel": bool(fresnel), "f0": f0}
        self.levels: list[int] = []
        for i, env in enumerate(maps):
            env = check_equirect(env if env.dim() == 4 else env.unsqueeze(0), f"envs[{i}]")
            if env.shape[0] != 1:
                raise ValueError(f"envs[{i}] must be one map (C, H, 2H) or (1, C, H, 2H), "
                                 f"got {tuple(env.shape)}")
            if env.shape[1] != maps[0].shape[-3]:
                raise ValueError(f"envs[{i}] has {env.shape[1]} channels, envs[0] has {maps[0].shape[-3]}")
            pyramid = [env] if lod == "none" else pole_aware_pyramid(env)
            for k, level in enumerate(pyramid):
                self.register_buffer(f"env_{i}_{k}", level)
            self.levels.append(len(pyramid))
        self.same_on_batch = same_on_batch
        self._param_generator = rg.PlainUniformGenerator((yaw, "yaw", 0.0, (-360.0, 360.0)),
                                                         ((0.0, 1.0), "env_u", None, None))
        self._params: dict[str, Tensor] = {}

    def envs(self) -> list[list[Tensor]]:
        """The bank: a pyramid (a list of ``(1, C, H, 2H)`` levels, one level for ``lod="none"``) per map."""
        return [[getattr(self, f"env_{i}_{k}") for k in range(n)] for i, n in enumerate(self.levels)]

    def forward_parameters(self, batch: int) -> dict[str, Tensor]:
        params = self._param_generator((batch,), self.same_on_batch)
        count = len(self.levels)
        params["env_index"] = (params.pop("env_u") * count).long().clamp(max=count - 1)
        return params

    def forward(self, normals: Tensor, mask: Tensor, params: dict[str, Tensor] | None = None
                ) -> tuple[Tensor, dict[str, Tensor]]:
        check_float(normals, "normals")
        if normals.dim() != 4 or normals.shape[1] != 3:
            raise ValueError(f"normals must be (B, 3, h, w), got shape {tuple(normals.shape)}")
        b, _, h, w = normals.shape
        if not isinstance(mask, Tensor) or mask.shape != (b, 1, h, w):
            raise ValueError(f"mask must be ({b}, 1, {h}, {w}) like the normals, "
                             f"got {tuple(getattr(mask, 'shape', ()))}")
        params = self.forward_parameters(b) if params is None else params
        self._params = params
        out_dtype = normals.dtype
        idx = params["env_index"].to(normals.device)
        yaw = params["yaw"].to(device=normals.device, dtype=compute_dtype(normals))
        zero = torch.zeros_like(yaw)
        rot_t = rotation_from_angles(yaw, zero, zero).transpose(1, 2)
        # Turn the view and the normals by R^T instead of the map by R: env'(r) = env(R^T r).
        normals = torch.einsum("bij,bjhw->bihw", rot_t, normals.to(yaw.dtype))
        rays = (rot_t @ yaw.new_tensor([0.0, 0.0, -1.0])).view(b, 1, 1, 3).expand(b, h, w, 3)
        envs = self.envs()
        out = normals.new_zeros(b, envs[0][0].shape[1], h, w, dtype=compute_dtype(normals)) if b == 0 else None
        for k in idx.unique().tolist():
            sel = (idx == k).nonzero().squeeze(1)
            val = shade(normals[sel], mask[sel], rays[sel], envs[k], lod=self.lod, background=False,
                        **self.shading)
            out = val.new_zeros(b, *val.shape[1:]) if out is None else out
            out = out.index_copy(0, sel, val)
        return out.to(out_dtype), params
