"""Perspective views of equirect maps: the deterministic core and the kornia augmentation."""


from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import kornia.augmentation as K
import torch
import torch.nn.functional as F
from kornia.augmentation import random_generator as rg
from kornia.constants import Resample
from torch import Tensor

from torchenv.core._checks import check_choice, check_equirect, check_float, check_memory, check_size, compute_dtype
from torchenv.core.geometry import check_rotation, equirect_dirs
from torchenv.nn.perspective import equirect_to_perspective, view_intrinsics, viewer_to_world
from torchenv.nn.stitch import _check_intrinsics, perspective_to_equirect

from ._common import _resample_mode, refuse_tracing
from .rotation import rotation_from_angles

# --------------------------------------------------------------------------------------------- views

# The camera math lives in torchenv.nn.perspective (one definition for the layers and the augmentations).
_intrinsics = view_intrinsics
_camera_to_world = viewer_to_world


def perspective_view(equi: Tensor, rotation: Tensor, fov: Tensor, size: tuple[int, int],
                     mode: str = "bilinear", antialias: bool = False) -> tuple[Tensor, Tensor, Tensor]:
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
        mode: ``"bilinear"`` or ``"nearest"`` (:func:`torchenv.core.sampling.radial_sample`).
        antialias: with ``"bilinear"``, sample the pole-aware pyramid at each pixel's level of detail
            (:func:`torchenv.nn.perspective.equirect_to_perspective`, ``mode="antialiased"``): a view coarser than
            the map does not alias; where it is finer, the same as without.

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
    check_rotation(rotation, "rotation")  # in its own dtype (its rounding), before the widening
    dtype = compute_dtype(equi)
    fov = fov.to(equi.device, dtype)
    if bool(((fov <= 0) | (fov >= 180)).any()):
        raise ValueError(f"fov must be in (0, 180) degrees, got {fov.tolist()}")
    if not isinstance(antialias, bool):
        raise TypeError(f"antialias must be a bool, got {type(antialias).__name__}")
    aa = "antialiased" if antialias and mode == "bilinear" else mode
    views = equirect_to_perspective(equi, rotation.to(equi.device), fov, (h, w), aa)
    return views, _intrinsics(fov, (h, w)), _camera_to_world(rotation.to(equi.device, dtype)).transpose(1, 2)


def _camera_from_projection(proj: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """``(K, R_wc)`` of projections ``P = K R_wc`` ``(B, 3, 3)`` with this module's intrinsics (square pixels,
    principal point ``((w - 1) / 2, (h - 1) / 2)``): ``R_wc``'s last row is ``P``'s, ``f R_0 = P_0 - c_x P_2``."""
    h, w = size
    cx, cy = (w - 1) / 2, (h - 1) / 2
    r2 = proj[:, 2]
    r0, r1 = proj[:, 0] - cx * r2, proj[:, 1] - cy * r2
    f = r0.norm(dim=-1)
    r_wc = torch.stack([r0 / f.unsqueeze(-1), r1 / f.unsqueeze(-1), r2], 1)
    zero, one = torch.zeros_like(f), torch.ones_like(f)
    k = torch.stack([f, zero, zero + cx, zero, f, zero + cy, zero, zero, one], -1).view(-1, 3, 3)
    return k, r_wc


class RandomPerspectiveView(K.GeometricAugmentationBase2D):
    r"""Random perspective crops ``(B, C, h, w)`` of equirect panoramas, with their cameras for labels.

    Each sample draws a view direction (``yaw``, ``pitch``), a ``roll`` and a horizontal ``fov`` (degrees) and
    is rendered by :func:`perspective_view`: the camera is the panorama's viewer turned by
    ``R = R_Y(yaw) R_Z(pitch) R_X(roll)`` (positive yaw looks right, i.e. toward larger ``u``, positive
    pitch up; yaw 0, pitch 0 looks at the panorama's centre pixel). With ``uniform_sphere`` (the default) the
    pitch is drawn so that view directions are uniform on the sphere band between the pitch limits
    (``sin(pitch)`` uniform); otherwise the pitch is uniform in degrees.

    Cameras (OpenCV: ``x`` right, ``y`` down, looking along ``+z``): ``_params["intrinsics"]`` ``K`` ``(B, 3, 3)``
    in pixels and ``_params["rotation"]`` ``R_wc`` ``(B, 3, 3)`` world-to-camera, so a world direction ``d``
    projects to the pixel ``(x, y, 1) ~ K R_wc d``; :meth:`camera` returns them. With ``return_camera=True`` the
    call returns ``(views, K, R_wc)``, the cameras of that call's own draw (not composable in
    ``AugmentationSequential``, which expects a tensor). Threads may share one module: a call keeps its draw to
    itself; only what kornia records for reading back (``_params``, ``transform_matrix``, :meth:`camera` and
    ``inverse`` without arguments) is the last call's, of whichever thread. Shared, take the cameras from the call
    and give them back to ``inverse(views, cameras=(K, R_wc), size=(H, 2H))``. ``transform_matrix`` records the
    projections ``P = K R_wc`` (world direction to homogeneous pixel) and ``inverse()`` projects views back onto a
    panorama of the input's size (zeros outside the views): with ``"bilinear"`` through
    :func:`torchenv.nn.stitch.perspective_to_equirect` (each texel the mean of the view pixels in its footprint,
    normalised by the feathered weight, so the value holds up to the view's border), with ``"nearest"`` the nearest
    view pixel. With ``antialias`` (the default) a bilinear view samples the map's pole-aware pyramid at each
    pixel's level of detail (:func:`torchenv.nn.perspective.equirect_to_perspective`): wide, small views of large
    panoramas do not alias, and views finer than the map are the plain bilinear lookup. Boxes and keypoints raise
    ``NotImplementedError``. Every sample is cropped (a crop changes the shape, so it cannot be skipped).

    Args:
        size: ``(h, w)`` of the views.
        fov: a number or a ``(min, max)`` range of horizontal fields of view, degrees in ``(0, 180)``.
        yaw: a number ``x`` for ``(-x, x)`` or a range, degrees (default: all directions).
        pitch: as ``yaw``, within ``[-90, 90]``.
        roll: as ``yaw``.
        uniform_sphere: draw the pitch uniformly in ``sin(pitch)``.
        resample: ``"bilinear"`` or ``"nearest"``.
        antialias: per-pixel level of detail for ``"bilinear"`` (see above).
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
        antialias: bool = True,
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
        if not isinstance(antialias, bool):
            raise TypeError(f"antialias must be a bool, got {type(antialias).__name__}")
        self.flags = {"resample": _resample_mode(resample, ("bilinear", "nearest")), "antialias": antialias}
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
        """``(K, R_wc)`` ``(B, 3, 3)`` of ``params``, computed from the angles; without ``params``, of the last call
        (of any thread sharing the module: there, use ``return_camera=True``)."""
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
        return perspective_view(input, rot, params["fov"].to(input.device), self.size, mode,
                                bool(flags.get("antialias", False)))[0]

    def inverse_transform(self, input: Tensor, flags: dict[str, Any], transform: Tensor | None = None,
                          size: tuple[int, int] | None = None) -> Tensor:
        if not isinstance(transform, Tensor) or size is None:
            raise TypeError("inverse needs the inverse projections (B, 3, 3) and the panorama size")
        dtype = compute_dtype(input)
        proj = torch.linalg.inv(transform.to(device=input.device, dtype=dtype))  # back to P = K R_wc
        k, r_wc = _camera_from_projection(proj, tuple(input.shape[-2:]))
        return self._project_back(input, k, r_wc, size, flags)

    def _project_back(self, input: Tensor, k: Tensor, r_wc: Tensor, size: tuple[int, int],
                      flags: dict[str, Any]) -> Tensor:
        """Views ``(B, C, h, w)`` projected onto a panorama of ``size`` by the cameras ``(K, R_wc)`` ``(B, 3, 3)``."""
        b, c, h, w = input.shape
        dtype = compute_dtype(input)
        k, r_wc = k.to(input.device, dtype), r_wc.to(input.device, dtype)
        mode = _resample_mode(flags["resample"], ("bilinear", "nearest"))
        if mode == "bilinear" and size[1] == 2 * size[0]:
            equi, _ = perspective_to_equirect(input.to(dtype).unsqueeze(1), k.unsqueeze(1), r_wc.unsqueeze(1),
                                              size[0])
            return equi.to(input.dtype)
        check_rotation(r_wc, "R_wc")  # the stitch checks its cameras; this path reads them directly
        _check_intrinsics(k.unsqueeze(1))
        dirs = equirect_dirs(size[0], input.device, dtype).view(1, -1, 3)
        pix = dirs @ (k @ r_wc).transpose(1, 2)  # (B, H W, 3) homogeneous pixels
        front = pix[..., 2] > 0
        z = torch.where(front, pix[..., 2], torch.ones_like(pix[..., 2]))
        grid = torch.stack([(2 * pix[..., 0] / z + 1) / w - 1, (2 * pix[..., 1] / z + 1) / h - 1], -1)
        grid = torch.where(front.unsqueeze(-1), grid, torch.full_like(grid, -2.0))  # behind: outside the view
        out = F.grid_sample(input.to(dtype), grid.view(b, size[0], size[1], 2), mode=mode,
                            padding_mode="zeros", align_corners=False)
        return out.to(input.dtype)

    def inverse(self, input: Tensor, params: dict[str, Tensor] | None = None,
                cameras: tuple[Tensor, Tensor] | None = None, size: tuple[int, int] | None = None,
                **kwargs: Any) -> Tensor:
        """Project views back onto a panorama (zeros outside them).

        With ``cameras = (K, R_wc)`` (each ``(B, 3, 3)``, as a ``return_camera=True`` call returns them) and the
        panorama ``size = (H, W)``, the views are projected by those cameras and nothing recorded on the module
        is read: the thread-safe form for a module shared by threads. Otherwise kornia's ``inverse``: of
        ``params`` if given (also thread-safe), else of the last call.
        """
        if cameras is None:
            if size is not None:
                raise TypeError("size is taken with cameras only; with params the panorama's size is recorded")
            return super().inverse(input, params=params, **kwargs)
        if params is not None or kwargs:
            raise TypeError("inverse takes cameras or params (and kornia's overrides), not both")
        views = self.transform_tensor(check_float(input, "input"))
        if not (isinstance(cameras, tuple | list) and len(cameras) == 2):
            raise TypeError("cameras must be (K, R_wc), each (B, 3, 3)")
        k, r_wc = (check_float(t, n) for t, n in zip(cameras, ("K", "R_wc"), strict=True))
        b = views.shape[0]
        if k.shape != (b, 3, 3) or r_wc.shape != (b, 3, 3):
            raise ValueError(f"cameras must be (K, R_wc), each ({b}, 3, 3) like the views, got "
                             f"{tuple(k.shape)} and {tuple(r_wc.shape)}")
        if not (isinstance(size, tuple | list) and len(size) == 2 and check_size(size[0], "size[0]") * 2 == size[1]):
            raise ValueError(f"inverse with cameras needs the panorama size=(H, 2H), got {size!r}")
        size = (size[0], size[1])
        return self._project_back(views, k, r_wc, size, self.flags)

    def forward(self, input: Tensor, params: dict[str, Tensor] | None = None, **kwargs: Any) -> Any:
        refuse_tracing("RandomPerspectiveView", "torchenv.nn.perspective.EquirectToPerspective")
        if params is None:
            # Drawn here and kept local: the cameras returned are this call's own, whatever another thread
            # sharing the module records in self._params meanwhile.
            params = self.forward_parameters(self.transform_tensor(self.__unpack_input__(input)).shape)
        views = super().forward(input, params=params, **kwargs)
        if not self.return_camera:
            return views
        return (views, *self.camera({**params, **{n: v for n, v in kwargs.items() if n in params}}))

    def transform_boxes(self, *args: Any, **kwargs: Any) -> Any:
        raise NotImplementedError("Boxes cannot follow a perspective view of a panorama: its recorded "
                                  "transform projects directions, it is not a pixel homography")

    def transform_keypoints(self, *args: Any, **kwargs: Any) -> Any:
        raise NotImplementedError("Keypoints cannot follow a perspective view of a panorama: its recorded "
                                  "transform projects directions, it is not a pixel homography")

    inverse_boxes = transform_boxes
    inverse_keypoints = transform_keypoints
