"""Rotations of equirect maps: the deterministic core and the kornia augmentation."""


from __future__ import annotations

import math
from typing import Any

import kornia.augmentation as K
import torch
from kornia.augmentation import random_generator as rg
from kornia.constants import Resample
from torch import Tensor, nn

from torchenv._kernels import dispatch, tables
from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_choice, check_equirect, check_float, check_size, compute_dtype
from torchenv.core.geometry import check_rotation, dir_to_lonlat, equirect_dirs, rotation_from_angles, uv_to_dir
from torchenv.core.sampling import (
    equirect_grid,
    grid_sample_parallel,
    pad_equirect,
)

from ._common import ROTATION_MODES, _refuse, _resample_mode, refuse_tracing

# --------------------------------------------------------------------------------------------- rotations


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


@tables.register("rotation_strata")
@constant_cache(maxsize=32)
def _output_dirs_interleaved(height: int, k: int) -> Tensor:
    """:func:`_output_dirs` as ``(k^2, H, W, 3)`` float32 on the CPU, the layout of the native kernel (which
    fetches them by name: a compiled or exported graph holds no directions)."""
    d = _output_dirs(height, k, torch.device("cpu"), torch.float32)
    return d.view(k * k, 3, height, 2 * height).permute(0, 2, 3, 1).contiguous()


def _grid(rot: Tensor, d: Tensor, h: int, w: int) -> Tensor:
    """``grid_sample`` coordinates ``(n, H, W, 2)`` in the padded map of ``R^T d``, ``rot (n, 3, 3)``."""
    # e = R^T d as one (3 n, 3) @ (3, H W) product, laid out (3, n, H, W): dir_to_lonlat reads the planes.
    e = (rot.permute(2, 0, 1).reshape(-1, 3) @ d).view(3, -1, h, w).movedim(0, -1)
    lon, colat = dir_to_lonlat(e, from_minus_x=True)
    return equirect_grid(lon, colat, 0, 0, w, h, w + 2, h + 2, lon_offset=math.pi)


def _rotate(tex: Tensor, rot: Tensor, k: int, kernel: str) -> Tensor:
    """``tex (B, C, H, W)`` looked up along ``R^T d`` for ``rot (B or 1, 3, 3)``, averaged over the ``k x k``
    strata ``d`` of each output texel (:func:`_output_dirs`): the one dispatch of the rotations, to the fused
    kernel (:mod:`torchenv._kernels.dispatch`) or to :func:`_rotate_grid`."""
    h = tex.shape[-2]
    # One rotation for the whole batch (same_on_batch, a fixed EquirectRotation): one grid, or one matrix.
    if tex.shape[0] > 1 and not capturing_graph() and not rot.requires_grad and bool((rot == rot[:1]).all()):
        rot = rot[:1]
    out = dispatch.rotate_equirect(tex, rot, "rotation_strata", (h, k), kernel)
    if out is not None:  # R^T d, uv and the filtering fused, one pass per stratum
        return out
    return _rotate_grid(tex, rot, _output_dirs(h, k, tex.device, tex.dtype), kernel)


def _rotate_grid(tex: Tensor, rot: Tensor, dirs: Tensor, kernel: str) -> Tensor:
    """The torch steps of :func:`_rotate`: one ``grid_sample`` of the padded map
    (:func:`torchenv.core.sampling.pad_equirect`) per stratum of ``dirs`` (see :func:`_output_dirs`)."""
    b, _, h, w = tex.shape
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


def _about_y(rot: Tensor, mode: str) -> Tensor | None:
    """Which of the rotations ``(B, 3, 3)`` turn about +Y alone (row and column 1 exactly ``e_y``; the identity
    among them), whose lookups stay on the row centres: a shift of the columns (:func:`_shift_columns`); for
    ``"area"`` only the identity (its strata filter even without a rotation). ``None`` where none does."""
    e_y = torch.tensor([0.0, 1.0, 0.0], dtype=rot.dtype, device=rot.device)
    about_y = (rot[:, 1] == e_y).all(1) & (rot[:, :, 1] == e_y).all(1)
    if mode == "area":
        about_y &= (rot == torch.eye(3, dtype=rot.dtype, device=rot.device)).flatten(1).all(1)
    return about_y if bool(about_y.any()) else None


def _rotate_some_about_y(tex: Tensor, rot: Tensor, about_y: Tensor, k: int, mode: str) -> Tensor:
    """Maps rotated about +Y alone by shifting their columns, the others by :func:`_rotate`."""
    b, w = tex.shape[0], tex.shape[-1]
    # out(u) = in(u + yaw / 2pi), the yaw of R_Y being atan2(R_02, R_00); in float64 (whole-column exactness).
    yaw = torch.atan2(rot[:, 0, 2].double(), rot[:, 0, 0].double())
    shifts = (yaw * (w / (2 * math.pi))).tolist()
    others = (~about_y).nonzero().squeeze(1)
    nearest = mode == "nearest"
    rotated = _rotate(tex[others], rot[others], k, "nearest" if nearest else "bilinear") if others.numel() else None
    if torch.is_grad_enabled() and tex.requires_grad:  # differentiable: stacked from per-map results
        rest = iter(rotated.unbind(0) if rotated is not None else ())
        return torch.stack([_shift_columns(tex[s], shifts[s], nearest) if bool(about_y[s]) else next(rest)
                            for s in range(b)])
    out = torch.empty_like(tex)
    for s in about_y.nonzero().squeeze(1).tolist():
        _shift_columns(tex[s], shifts[s], nearest, out[s])
    if rotated is not None:
        out[others] = rotated
    return out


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
      (identical to :func:`torchenv.core.sampling.radial_sample` along the rotated directions).
    * ``"nearest"``: the nearest input texel (for label maps and masks).
    * ``"area"``: the solid-angle mean of the bilinear map over the output texel, estimated with
      ``area_samples**2`` equal solid-angle strata (uniform in longitude and ``cos`` colatitude). Use it
      where the rotation shrinks detail (e.g. a pitch that brings the input's poles, where its texels are
      tiny, to the output's equator). Costs ``area_samples**2`` bilinear passes.

    A rotation about +Y alone (a pure yaw, the identity included) keeps the lookups on the row centres: it is
    done as a shift of the columns (the lerp of two of them), exactly, with no grid: the identity gives an
    exact copy and a yaw of whole texels an exact ``torch.roll``. Other rotations build the sampling grid
    (two ``atan2`` per texel) and make one ``grid_sample`` of the padded map of
    :func:`torchenv.core.sampling.pad_equirect`, exact across the seam and the poles by construction; rotations
    that are the same for the whole batch share one grid. On the CPU in float32 without gradients the rotation,
    the lookup and the filtering are one fused pass of the native kernel ``torchenv::equirect_rotate`` instead
    (the same result to float32 rounding; also under ``torch.compile`` and ``torch.export``). Gradients flow to
    ``equi`` and to ``rotation``.

    Args:
        equi: ``(B, C, H, 2H)`` maps (any channel count; half types are filtered in float32).
        rotation: ``(B, 3, 3)``, ``(1, 3, 3)`` or ``(3, 3)`` rotations ``R`` (input to output directions),
            checked by :func:`torchenv.core.geometry.check_rotation` (NaN, inf, zero, scaled matrices and
            reflections raise ``ValueError``; skipped while a graph is captured).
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
    check_rotation(rotation, "rotation")  # a NaN, zero or scaled matrix would flatten the map to one value
    if b == 0:  # an empty batch: a valid, empty result
        return equi.new_zeros(equi.shape)
    dtype = compute_dtype(equi)
    tex, rot = equi.to(dtype), rotation.to(dtype).reshape(-1, 3, 3)
    kernel = "nearest" if mode == "nearest" else "bilinear"
    # Column shifts need data-dependent tests (and are not differentiable in the rotation): never in a graph.
    if not capturing_graph() and not (torch.is_grad_enabled() and rot.requires_grad):
        rot = rot.expand(b, 3, 3)
        about_y = _about_y(rot, mode)
        if about_y is not None:
            return _rotate_some_about_y(tex, rot, about_y, k, mode).to(equi.dtype)
    return _rotate(tex, rot, k, kernel).to(equi.dtype)


class EquirectRotation(nn.Module):
    r"""Module form of :func:`rotate_equirect` with a fixed rotation: ``forward(equi) -> (B, C, H, 2H)``.

    Args:
        rotation: ``(3, 3)`` or ``(B, 3, 3)`` rotation matrices (a buffer: moves with the module), checked
            here and at each call by :func:`torchenv.core.geometry.check_rotation`.
        mode, area_samples: as in :func:`rotate_equirect`.

    Example:
        >>> R = rotation_from_angles(torch.tensor([30.0]), torch.tensor([10.0]), torch.tensor([0.0]))
        >>> EquirectRotation(R)(torch.rand(1, 3, 16, 32)).shape
        torch.Size([1, 3, 16, 32])
    """

    def __init__(self, rotation: Tensor, mode: str = "bilinear", area_samples: int = 3) -> None:
        super().__init__()
        self.register_buffer("rotation", check_rotation(rotation, "rotation").clone())
        self.mode = check_choice(mode, ROTATION_MODES, "mode")
        self.area_samples = check_size(area_samples, "area_samples")

    def forward(self, equi: Tensor) -> Tensor:
        return rotate_equirect(equi, self.rotation, self.mode, self.area_samples)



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

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        refuse_tracing("RandomEquirectRotation", "torchenv.augment.EquirectRotation")
        return super().forward(*args, **kwargs)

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
