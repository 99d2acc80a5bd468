r"""Perspective (pinhole) views of equirect maps, antialiased: ``EquirectToPerspective`` and its cameras.

**Cameras** (OpenCV: ``x`` right, ``y`` down, looking along ``+z``; the convention of
:class:`torchenv.augment.RandomPerspectiveView`). A view is the panorama's *viewer* (who stands at the centre
pixel ``(u, v) = (0.5, 0.5)``, looking along ``-X`` with ``-Z`` on the right and ``+Y`` up) turned by a rotation
``R`` (:func:`rotation_from_angles` order ``R_Y(yaw) R_Z(pitch) R_X(roll)``, degrees): it shows the centre of
``rotate_equirect(equi, R)``. Its camera-to-world rotation is ``R^T A`` with ``A`` the viewer's axes as columns
(right ``-Z``, down ``-Y``, forward ``-X``), the world-to-camera rotation ``R_wc = A^T R`` (its rows are the
camera's right, down and forward in the world). Intrinsics for a horizontal field of view ``fov`` and a view of
``(h, w)`` pixels: square pixels ``f = (w / 2) / tan(fov / 2)``, principal point ``((w - 1) / 2, (h - 1) / 2)``,
pixel centres at integers (``(0, 0)`` the top-left pixel, as in kornia). A world direction ``d`` lands on the
pixel ``(x, y)`` with ``(x, y, 1) ~ K R_wc d``; pixel ``(x, y)`` looks along ``R_wc^T K^{-1} (x, y, 1)``.

**Antialiasing** (``mode="antialiased"``, the default). A pixel whose ray ``c = K^{-1} (x, y, 1)`` makes the
angle ``t`` with the optical axis spans ``cos^2 t / f`` radians radially and ``cos t / f`` tangentially (the
ray differentials of the pinhole), so its footprint, the square root of its solid angle, is

.. math::

    \alpha(x, y) = \frac{\cos^{3/2} t}{f} = \frac{1}{f\,(1 + a^2 + b^2)^{3/4}}, \qquad
    a = \frac{x - c_x}{f},\ b = \frac{y - c_y}{f},

and its level of detail in the map's texels (``pi / H`` at every latitude: the
:func:`~torchenv.core.mip.pole_aware_pyramid` filters every level isotropically on the sphere, the latitude
stretch of the rows included, so the level is the angle alone) is ``lod = log2(alpha H / pi) + bias``. The view
is then the trilinear lookup (:func:`~torchenv.core.sampling.radial_sample`, ``"linear-mipmap-linear"``) of the
pole-aware pyramid at that level per pixel. ``bias`` (default :data:`DEFAULT_BIAS`) centres the effective
kernel (the level's Gaussian, ``sigma = 2^l / 2`` texels, plus the bilinear tent) on the pixel's box; it was
chosen against 16 x 16 supersampled pixels of a closed-form map (``tests/nn/test_perspective.py``). Where the
level is <= 0 the pixel is exactly the bilinear lookup of level 0; a view finer than the map everywhere (its
largest pixel, at the principal point, ``1 / f``, is at most a texel) is the plain bilinear lookup, and then no
pyramid is built.

The map comes as a level-0 map ``(B, C, H, 2H)`` (the pyramid is built inside, only the levels the view needs),
a pyramid (a list, finest first; e.g. :func:`~torchenv.core.mip.pole_aware_pyramid`) or the caller-held
:class:`~torchenv.core.sampling.PreparedTexture` of one (:func:`~torchenv.core.sampling.prepare_texture`: packed
once, the fast path for many views of one panorama).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_choice, check_equirect, check_float, check_memory, check_number, compute_dtype
from torchenv.core.geometry import check_rotation, rotation_from_angles
from torchenv.core.mip import level_heights, pole_aware_pyramid
from torchenv.core.sampling import PreparedTexture, Textures, radial_sample

__all__ = [
    "PERSPECTIVE_MODES",
    "DEFAULT_BIAS",
    "rotation_from_angles",
    "view_intrinsics",
    "viewer_to_world",
    "perspective_cameras",
    "equirect_to_perspective",
    "EquirectToPerspective",
]

PERSPECTIVE_MODES = ("antialiased", "bilinear", "nearest")
DEFAULT_BIAS = -0.75
"""Level bias of ``mode="antialiased"`` (level-0 texels, log2): see the module docstring."""

# OpenCV camera axes (right, down, forward) of the panorama's viewer (-Z, -Y, -X), as the columns of a matrix.
_VIEWER_AXES = ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0), (-1.0, 0.0, 0.0))

Rotation = Tensor | tuple[float | Tensor, float | Tensor, float | Tensor]
Fov = float | Tensor


# --------------------------------------------------------------------------------------------- cameras


def view_intrinsics(fov: Tensor, size: tuple[int, int]) -> Tensor:
    """OpenCV intrinsics ``(..., 3, 3)`` of horizontal fields of view ``fov`` ``(...)`` (degrees), ``size = (h, w)``.

    Square pixels, ``f = (w / 2) / tan(fov / 2)``, principal point ``((w - 1) / 2, (h - 1) / 2)``.

    Example:
        >>> view_intrinsics(torch.tensor([90.0]), (24, 32))[0, 0]
        tensor([16.0000,  0.0000, 15.5000])
    """
    h, w = size
    f = (w / 2) / torch.tan(torch.deg2rad(fov) / 2)
    zero, one = torch.zeros_like(f), torch.ones_like(f)
    rows = (f, zero, zero + (w - 1) / 2, zero, f, zero + (h - 1) / 2, zero, zero, one)
    return torch.stack(rows, -1).view(*f.shape, 3, 3)


def viewer_to_world(rotation: Tensor) -> Tensor:
    """Camera-to-world rotations ``R^T A`` ``(..., 3, 3)`` of the viewer turned by ``rotation`` (module docstring):
    the columns are the camera's right, down and forward in the world; ``R_wc`` is the transpose.

    Example:
        >>> viewer_to_world(torch.eye(3))[:, 2].tolist()  # the unturned viewer looks along -X
        [-1.0, 0.0, 0.0]
    """
    axes = rotation.new_tensor(_VIEWER_AXES).t()  # columns right, down, forward
    return rotation.transpose(-1, -2) @ axes


def perspective_cameras(rotation: Rotation, fov: Fov, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The cameras ``(K, R_wc)`` ``(B, 3, 3)`` of the views :func:`equirect_to_perspective` renders.

    Args:
        rotation: ``(B, 3, 3)`` or ``(3, 3)`` rotations, or ``(yaw, pitch, roll)`` in degrees (numbers or ``(B,)``).
        fov: horizontal field of view in degrees, a number or ``(B,)``, in ``(0, 180)``.
        size: ``(h, w)``.

    Example:
        >>> K, R_wc = perspective_cameras((30.0, 0.0, 0.0), 90.0, (48, 64))
        >>> K.shape, R_wc.shape, K[0, 0, 0].item()
        (torch.Size([1, 3, 3]), torch.Size([1, 3, 3]), 32.0)
    """
    h, w = _size(size)
    rot = _rotation(rotation, None, None)
    fov_t = _fov(fov, rot.device, rot.dtype)
    b = _batch({"rotation": rot.shape[0], "fov": fov_t.shape[0]})
    return view_intrinsics(fov_t, (h, w)).expand(b, 3, 3), viewer_to_world(rot).transpose(-1, -2).expand(b, 3, 3)


# --------------------------------------------------------------------------------------------- checks


def _size(size: object) -> tuple[int, int]:
    if not (isinstance(size, Sequence) and not isinstance(size, str) and len(size) == 2):
        raise ValueError(f"size must be (h, w), got {size!r}")
    out = []
    for n, name in zip(size, ("size[0] (h)", "size[1] (w)"), strict=True):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{name} must be an int >= 1, got {n!r}")
        out.append(n)
    return out[0], out[1]


def _rotation(rotation: object, device: torch.device | None, dtype: torch.dtype | None) -> Tensor:
    """``(B, 3, 3)`` rotations from a tensor ``(B, 3, 3)`` / ``(3, 3)`` or angles ``(yaw, pitch, roll)``."""
    if isinstance(rotation, tuple | list):
        if len(rotation) != 3:
            raise ValueError(f"rotation angles must be (yaw, pitch, roll), got {len(rotation)} values")
        angles = []
        for a, n in zip(rotation, ("yaw", "pitch", "roll"), strict=True):
            if isinstance(a, Tensor):
                a = check_float(a, n)
                if a.dim() > 1:
                    raise ValueError(f"{n} must be a number or (B,), got shape {tuple(a.shape)}")
                angles.append(a.to(device=device or a.device, dtype=dtype or compute_dtype(a)).reshape(-1))
            else:
                angles.append(torch.tensor([check_number(a, n)], device=device, dtype=dtype or torch.float32))
        b = _batch({n: a.shape[0] for n, a in zip(("yaw", "pitch", "roll"), angles, strict=True)})
        # Non-finite angle tensors give NaN matrices: refused there, as NaN numbers are here.
        return check_rotation(rotation_from_angles(*(a.expand(b) for a in angles)), "rotation of (yaw, pitch, roll)")
    r = check_float(rotation, "rotation")
    if r.dim() not in (2, 3) or tuple(r.shape[-2:]) != (3, 3):
        raise ValueError(f"rotation must be (B, 3, 3) or (3, 3) rotations, or (yaw, pitch, roll) angles, got "
                         f"shape {tuple(r.shape)}")
    r = check_rotation(r, "rotation").reshape(-1, 3, 3)
    return r.to(device=device or r.device, dtype=dtype or compute_dtype(r))


def _fov(fov: object, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``(B,)`` fields of view (degrees), checked to lie in ``(0, 180)`` (eager calls)."""
    if isinstance(fov, Tensor):
        t = check_float(fov, "fov")
        if t.dim() > 1:
            raise ValueError(f"fov must be a number or (B,), got shape {tuple(t.shape)}")
        t = t.to(device=device, dtype=dtype).reshape(-1)
        if not capturing_graph() and bool(((t <= 0) | (t >= 180) | t.isnan()).any()):
            raise ValueError(f"fov must be in (0, 180) degrees, got {t.tolist()}")
        return t
    if isinstance(fov, bool) or not isinstance(fov, int | float) or not 0 < fov < 180:
        raise ValueError(f"fov must be in (0, 180) degrees, got {fov!r}")
    return torch.tensor([float(fov)], device=device, dtype=dtype)


def _batch(sizes: dict[str, int]) -> int:
    """The common batch of several inputs, each of which may be 1 (it broadcasts)."""
    big = {n: s for n, s in sizes.items() if s != 1}
    if len(set(big.values())) > 1:
        got = ", ".join(f"{n} {s}" for n, s in sizes.items())
        raise ValueError(f"batch sizes must match or be 1 (they broadcast), got {got}")
    return next(iter(big.values()), 1)


# --------------------------------------------------------------------------------------------- rays and levels


def _pixel_offsets(f: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Normalised image coordinates ``a = (x - cx) / f`` ``(B, 1, w)`` and ``b = (y - cy) / f`` ``(B, h, 1)``."""
    h, w = size
    xs = torch.arange(w, device=f.device, dtype=f.dtype) - (w - 1) / 2
    ys = torch.arange(h, device=f.device, dtype=f.dtype) - (h - 1) / 2
    inv = (1 / f).view(-1, 1, 1)
    return xs.view(1, 1, w) * inv, ys.view(1, h, 1) * inv


def view_rays(c2w: Tensor, f: Tensor, size: tuple[int, int]) -> Tensor:
    """World directions ``(B, h, w, 3)`` (not normalised) of the pixels: ``c2w (a, b, 1)``, an outer sum."""
    a, b = _pixel_offsets(f, size)
    cols = c2w.unsqueeze(1)  # (B, 1, 3, 3): columns right, down, forward
    # (a right + forward) per column plus (b down) per row: one pass over the image.
    return (a.unsqueeze(-1) * cols[..., 0].unsqueeze(1) + cols[..., 2].unsqueeze(1)) \
        + b.unsqueeze(-1) * cols[..., 1].unsqueeze(1)


def view_lod(f: Tensor, size: tuple[int, int], tex_height: int, bias: float) -> Tensor:
    """Per-pixel level ``(B, h, w)``: ``log2(H / (pi f)) - 0.75 log2(1 + a^2 + b^2) + bias`` (module docstring)."""
    a, b = _pixel_offsets(f, size)
    r2 = (1 + a * a) + b * b
    base = torch.log2(tex_height / (math.pi * f)).view(-1, 1, 1) + bias
    return torch.add(base, torch.log2(r2), alpha=-0.75)


@constant_cache(maxsize=8)
def _constant_lod(f: float, size: tuple[int, int], tex_height: int, bias: float, device: torch.device,
                  dtype: torch.dtype) -> Tensor:
    """:func:`view_lod` ``(1, h, w)`` of a fixed focal length (a module's fov): the same for every call."""
    return view_lod(torch.tensor([f], dtype=torch.float64), size, tex_height, bias).to(device, dtype)


def _level0(tex: Tensor | PreparedTexture, dirs: Tensor, mode: str) -> Tensor:
    """Point sampling of level 0. A prepared texture is read through its whole atlas at level 0 (the same taps
    and weights as its level-0 block, which the fused kernel would first copy out: the block is not contiguous)."""
    if isinstance(tex, PreparedTexture) and mode == "bilinear":
        return radial_sample(tex, dirs, "linear-mipmap-linear", lod=0.0)
    return radial_sample(tex, dirs, mode)


# --------------------------------------------------------------------------------------------- views


def equirect_to_perspective(
    equi: Textures | PreparedTexture,
    rotation: Rotation,
    fov: Fov,
    size: tuple[int, int],
    mode: str = "antialiased",
    bias: float = DEFAULT_BIAS,
) -> Tensor:
    r"""Pinhole views ``(B, C, h, w)`` of an equirect map, antialiased by a per-pixel level of detail.

    Each pixel ``(x, y)`` looks along ``R_wc^T K^{-1} (x, y, 1)`` (cameras: module docstring;
    :func:`perspective_cameras` gives ``K`` and ``R_wc``). ``mode="antialiased"`` samples the pole-aware
    pyramid trilinearly at ``lod = log2(alpha H / pi) + bias``, ``alpha = 1 / (f (1 + a^2 + b^2)^{3/4})`` the
    pixel's angular footprint from the ray differentials; pixels with ``lod <= 0`` (finer than the map) are the
    bilinear lookup of level 0 exactly, and a view finer than the map everywhere (``H / (pi f) <= 2^-bias``) is
    :func:`~torchenv.core.sampling.radial_sample` ``"bilinear"`` exactly. ``"bilinear"`` and ``"nearest"``
    point-sample level 0.

    Args:
        equi: ``(B, C, H, 2H)`` map (the pyramid is built inside with
            :func:`~torchenv.core.mip.pole_aware_pyramid`, the levels the view needs, which must then be finite),
            a pyramid (list of levels, finest first), or a :class:`~torchenv.core.sampling.PreparedTexture` of one.
        rotation: ``(B, 3, 3)`` or ``(3, 3)`` rotations ``R`` (the view shows the centre of
            ``rotate_equirect(equi, R)``), or angles ``(yaw, pitch, roll)`` in degrees, numbers or ``(B,)``.
        fov: horizontal field of view in degrees, a number or ``(B,)``, in ``(0, 180)``.
        size: ``(h, w)`` of the views.
        mode: ``"antialiased"``, ``"bilinear"`` or ``"nearest"``.
        bias: added to the level (``"antialiased"``).

    Returns:
        ``(B, C, h, w)`` views in the map's dtype; the batch is the common batch of the map, the rotations and
        ``fov`` (each may be 1).

    Example:
        >>> views = equirect_to_perspective(torch.rand(1, 3, 64, 128), (30.0, 10.0, 0.0), 90.0, (16, 16))
        >>> views.shape
        torch.Size([1, 3, 16, 16])
    """
    check_choice(mode, PERSPECTIVE_MODES, "mode")
    bias = check_number(bias, "bias")
    h, w = _size(size)
    prepared, is_map = isinstance(equi, PreparedTexture), isinstance(equi, Tensor)
    if prepared:
        if equi.kind != "equirect":
            raise ValueError(f"equi must be an equirect texture, got a prepared {equi.kind!r} one")
        levels: list[Tensor] = list(equi.levels)
    elif isinstance(equi, list | tuple):
        if not equi:
            raise ValueError("equi pyramid is an empty list")
        levels = [check_equirect(t, f"equi level {k}") for k, t in enumerate(equi)]
    else:
        levels = [check_equirect(equi, "equi")]
    tex0 = levels[0]
    dtype = compute_dtype(tex0)
    rot = _rotation(rotation, tex0.device, dtype)
    fov_t = _fov(fov, tex0.device, dtype)
    b = _batch({"equi": tex0.shape[0], "rotation": rot.shape[0], "fov": fov_t.shape[0]})
    check_memory(b * h * w * (tex0.shape[1] + 12) * 8, f"perspective views of {h} x {w} (batch {b})", tex0.device)
    if b == 0:  # an empty batch: a valid, empty result
        return tex0.new_zeros(0, tex0.shape[1], h, w, dtype=equi.dtype if prepared else levels[0].dtype)
    c2w = viewer_to_world(rot)
    f = (w / 2) / torch.tan(torch.deg2rad(fov_t) / 2)
    dirs = view_rays(c2w, f, (h, w)).expand(b, h, w, 3)
    if mode != "antialiased":
        return _level0(equi if prepared else levels[0], dirs, mode)
    height = int(tex0.shape[-2])
    # The largest level is at the principal point (1 + a^2 + b^2 = 1): from the smallest f. Unknown while a
    # graph is captured with a tensor fov: then every level the input has (or can have).
    if isinstance(fov, Tensor) and capturing_graph():
        top = math.inf
    else:
        f_min = (w / 2) / math.tan(math.radians(max(fov_t.tolist()) if isinstance(fov, Tensor) else fov) / 2)
        top = math.log2(height / (math.pi * f_min)) + bias
    if top <= 0:  # finer than the map everywhere: plain bilinear, no pyramid
        return _level0(equi if prepared else levels[0], dirs, "bilinear")
    if is_map:
        n = min(len(level_heights(height)), int(math.floor(top)) + 2 if math.isfinite(top) else 64)
        levels = pole_aware_pyramid(levels[0], n)
    tex = equi if prepared else levels
    if isinstance(fov, Tensor):
        lod = view_lod(f, (h, w), height, bias)
    else:  # a number: the levels are constants of the sizes (made once, in float64, then rounded)
        lod = _constant_lod((w / 2) / math.tan(math.radians(fov) / 2), (h, w), height, bias, tex0.device, dtype)
    return radial_sample(tex, dirs, "linear-mipmap-linear", lod=lod)


class EquirectToPerspective(nn.Module):
    """Module form of :func:`equirect_to_perspective`: ``forward(equi, rotation) -> (B, C, h, w)``.

    Holds the view size, field of view, mode and bias only; pass a
    :class:`~torchenv.core.sampling.PreparedTexture` as ``equi`` for many views of one panorama.
    :meth:`cameras` gives the ``(K, R_wc)`` of the views.

    Example:
        >>> e2p = EquirectToPerspective((24, 32), fov=100.0)
        >>> R = rotation_from_angles(torch.tensor([0.0, 90.0]), torch.zeros(2), torch.zeros(2))
        >>> e2p(torch.rand(1, 3, 32, 64), R).shape  # one map, two views
        torch.Size([2, 3, 24, 32])
    """

    def __init__(self, size: tuple[int, int], fov: float = 90.0, mode: str = "antialiased",
                 bias: float = DEFAULT_BIAS) -> None:
        super().__init__()
        self.size = _size(size)
        _fov(fov, torch.device("cpu"), torch.float64)
        self.fov = float(fov)
        self.mode = check_choice(mode, PERSPECTIVE_MODES, "mode")
        self.bias = check_number(bias, "bias")

    def forward(self, equi: Textures | PreparedTexture, rotation: Rotation) -> Tensor:
        return equirect_to_perspective(equi, rotation, self.fov, self.size, self.mode, self.bias)

    def cameras(self, rotation: Rotation) -> tuple[Tensor, Tensor]:
        """``(K, R_wc)`` ``(B, 3, 3)`` of the views of ``rotation``."""
        return perspective_cameras(rotation, self.fov, self.size)

    def extra_repr(self) -> str:
        return f"size={self.size}, fov={self.fov}, mode={self.mode!r}, bias={self.bias}"
