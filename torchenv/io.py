"""Reading and writing environment maps with OpenImageIO.

Images are ``(C, H, W)`` float32 tensors, equirect maps ``(1, C, H, 2H)`` and cube maps ``(1, 6, C, S, S)``
in the conventions of :mod:`torchenv.geometry` (GL face order, each face used exactly as the file stores
it, row 0 at the top). Values are linear and never clamped, except where the file format cannot hold them:

* ``.exr``: any channel count, ``dtype`` ``'float'`` (default, exact) or ``'half'`` (beyond 65504 is inf).
* ``.tif``/``.tiff``: any channel count, ``'float'`` (default), ``'half'``, ``'uint8'`` or ``'uint16'``.
* ``.hdr``: RGB only, Radiance RGBE (about 1% relative precision, no negative values).
* ``.png``: 1 to 4 channels, ``'uint8'`` (default) or ``'uint16'``; ``.jpg``/``.jpeg``: 1 or 3, lossy.

Integer writes clamp to ``[0, 1]`` (NaN becomes 0) and round to the nearest code; integer reads are
normalised to ``[0, 1]``. ``srgb`` is ``False`` by default everywhere, so reading back what was written
gives the same values; pass ``srgb=True`` to decode or encode the sRGB transfer curve (alpha, the last of
2 or 4 channels, stays linear). Alpha is stored as given, never premultiplied or divided out.

Writes are atomic: the image goes to a hidden temporary file beside the target and is renamed over it
only once complete, and an existing file is refused unless ``overwrite=True``.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
from collections.abc import Callable, Sequence

import numpy as np
import OpenImageIO as oiio
import torch
from torch import Tensor

from torchenv.geometry import FACE_NAMES

__all__ = [
    "CUBE_LAYOUTS",
    "srgb_to_linear",
    "linear_to_srgb",
    "read_image",
    "write_image",
    "read_equirect",
    "write_equirect",
    "read_cube",
    "write_cube",
    "read_env",
]

PathLike = str | os.PathLike

# Layout -> (tile columns, tile rows, (row, column) of each GL face, faces stored rotated by 180 degrees).
_GRIDS: dict[str, tuple[int, int, tuple[tuple[int, int], ...], tuple[int, ...]]] = {
    "hcross": (4, 3, ((1, 2), (1, 0), (0, 1), (2, 1), (1, 1), (1, 3)), ()),
    "vcross": (3, 4, ((1, 2), (1, 0), (0, 1), (2, 1), (1, 1), (3, 1)), (5,)),
    "strip-h": (6, 1, tuple((0, i) for i in range(6)), ()),
    "strip-v": (1, 6, tuple((i, 0) for i in range(6)), ()),
    "3x2": (3, 2, ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)), ()),
}
CUBE_LAYOUTS: tuple[str, ...] = (*_GRIDS, "faces")

# Extension -> (dtypes it can hold, default dtype, channel counts it can hold or None for any).
_FORMATS: dict[str, tuple[tuple[str, ...], str, tuple[int, ...] | None]] = {
    ".exr": (("float", "half"), "float", None),
    ".tif": (("float", "half", "uint8", "uint16"), "float", None),
    ".tiff": (("float", "half", "uint8", "uint16"), "float", None),
    ".hdr": (("float",), "float", (3,)),
    ".png": (("uint8", "uint16"), "uint8", (1, 2, 3, 4)),
    ".jpg": (("uint8",), "uint8", (1, 3)),
    ".jpeg": (("uint8",), "uint8", (1, 3)),
}
_INT_MAX = {"uint8": (255, np.uint8), "uint16": (65535, np.uint16)}
_FACE_FILE = re.compile(r"^(?P<stem>.*)_(?:px|nx|py|ny|pz|nz)(?P<ext>\.[^.]+)$")
_ASPECTS = "4:3 (hcross), 3:4 (vcross), 6:1 (strip-h), 1:6 (strip-v), 3:2 (3x2); 2:1 is an equirect map"


def srgb_to_linear(x: Tensor) -> Tensor:
    """Decode the exact piecewise sRGB curve, elementwise (any shape).

    Mirrored for negative values and extended above 1 so that nothing is clamped.
    """
    a = x.abs()
    lin = torch.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)
    return lin.copysign(x)


def linear_to_srgb(x: Tensor) -> Tensor:
    """Encode linear values with the exact piecewise sRGB curve; the inverse of :func:`srgb_to_linear`."""
    a = x.abs()
    enc = torch.where(a <= 0.0031308, a * 12.92, 1.055 * a ** (1 / 2.4) - 0.055)
    return enc.copysign(x)


def _on_colour(img: Tensor, fn: Callable[[Tensor], Tensor]) -> Tensor:
    """Apply ``fn`` to the colour channels of ``(C, H, W)``; alpha (last of 2 or 4) stays linear."""
    n = img.shape[0] - 1 if img.shape[0] in (2, 4) else img.shape[0]
    return torch.cat([fn(img[:n]), img[n:]])


def _alpha_as_stored() -> oiio.ImageSpec:
    # OIIO premultiplies PNG colour by alpha on read and divides it out on write by default, which loses
    # colour where alpha is 0; this hint keeps the stored values.
    spec = oiio.ImageSpec()
    spec.attribute("oiio:UnassociatedAlpha", 1)
    return spec


def read_image(path: PathLike, *, srgb: bool = False) -> Tensor:
    """Read the first subimage of any file OpenImageIO reads.

    Args:
        path: image file (EXR, HDR, TIFF, PNG, JPEG, ...).
        srgb: decode the sRGB curve to linear (use for 8/16-bit display images).

    Returns:
        ``(C, H, W)`` float32; integer formats are normalised to ``[0, 1]``.

    Raises:
        FileNotFoundError: no such file.
        OSError: OpenImageIO could not open or fully read it (unknown format, truncated or corrupt data).
    """
    name = os.fspath(path)
    if not os.path.exists(name):
        raise FileNotFoundError(errno.ENOENT, "no such image file", name)
    inp = oiio.ImageInput.open(name, _alpha_as_stored())
    if inp is None:
        raise OSError(f"cannot open image {name!r}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        if spec.deep:
            raise OSError(f"cannot read {name!r}: deep images are not supported")
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        # A damaged file can come back as a partly filled array with only has_error set, so check both.
        err = inp.geterror() if inp.has_error else ""
    finally:
        inp.close()
    if pixels is None or err:
        raise OSError(f"cannot read image {name!r}: {err or oiio.geterror() or 'no pixels returned'}")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    img = torch.from_numpy(pixels).permute(2, 0, 1).contiguous()
    return _on_colour(img, srgb_to_linear) if srgb else img


def _check_float(x: object, what: str, shape: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{what} must be a torch.Tensor of shape {shape}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{what} must be a floating point tensor {shape}, got dtype {x.dtype}")
    return x


def _encode(path: str, img: Tensor, srgb: bool, dtype: str | None) -> tuple[np.ndarray, str]:
    """Check ``(C, H, W)`` against the format of ``path``; return the ``(H, W, C)`` array to write."""
    img = _check_float(img, "image", "(C, H, W)")
    if img.dim() != 3 or img.numel() == 0:
        raise ValueError(f"image must have shape (C, H, W) with no empty dimension, got {tuple(img.shape)}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in _FORMATS:
        raise ValueError(
            f"cannot write {path!r}: unknown extension {ext!r}; use one of {', '.join(_FORMATS)}"
        )
    dtypes, default, channels = _FORMATS[ext]
    dtype = dtype or default
    if dtype not in dtypes:
        raise ValueError(f"cannot write {path!r}: {ext} holds dtype {' or '.join(dtypes)}, got {dtype!r}")
    if channels is not None and img.shape[0] not in channels:
        raise ValueError(
            f"cannot write {path!r}: {ext} holds (C, H, W) with C in {channels}, got shape {tuple(img.shape)}"
        )
    x = img.detach().cpu()
    x = x if x.dtype == torch.float64 else x.float()
    if dtype in _INT_MAX:
        top, np_type = _INT_MAX[dtype]
        # Integer formats cannot hold HDR values: clamp first, so the sRGB curve sees [0, 1].
        x = x.nan_to_num(0.0).clamp(0.0, 1.0)
        x = _on_colour(x, linear_to_srgb) if srgb else x
        arr = np.ascontiguousarray((x * top).round().permute(1, 2, 0).numpy().astype(np_type))
    else:
        x = _on_colour(x, linear_to_srgb) if srgb else x
        arr = x.float().permute(1, 2, 0).contiguous().numpy()
    return arr, dtype


def _oiio_write(tmp: str, arr: np.ndarray, dtype: str, name: str) -> None:
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise ValueError(f"cannot write {name!r}: {oiio.geterror()}")
    spec = oiio.ImageSpec(arr.shape[1], arr.shape[0], arr.shape[2], dtype)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    if not out.open(tmp, spec):
        raise OSError(f"cannot write {name!r}: {out.geterror() or oiio.geterror()}")
    try:
        wrote = out.write_image(arr)
        err = "" if wrote else out.geterror() or oiio.geterror()
    finally:
        # close flushes, so its failure is a failed write; trust only its return value, because OIIO's TIFF
        # writer sets has_error ("failed TIFFWriteCustomDirectory() of the Exif data") on every good close.
        closed = out.close()
    if not (wrote and closed):
        raise OSError(f"cannot write {name!r}: {err or out.geterror() or oiio.geterror() or 'write failed'}")


def _write_all(items: Sequence[tuple[str, np.ndarray, str]], overwrite: bool) -> None:
    """Write ``(path, pixels, dtype)`` items: all to temporary files first, then rename each into place."""
    if not overwrite:
        for path, _, _ in items:
            if os.path.lexists(path):
                raise FileExistsError(errno.EEXIST, "refusing to overwrite (pass overwrite=True)", path)
    tmps: list[str] = []
    try:
        for path, arr, dtype in items:
            head, tail = os.path.split(path)
            stem, ext = os.path.splitext(tail)
            # Hidden, random, and ending in the real extension so that OIIO picks the right writer.
            tmps.append(os.path.join(head, f".{stem}.tmp-{secrets.token_hex(4)}{ext}"))
            _oiio_write(tmps[-1], arr, dtype, path)
        for tmp, (path, _, _) in zip(tmps, items, strict=True):
            os.replace(tmp, path)
    finally:
        for tmp in tmps:  # leftovers exist only after a failure
            if os.path.lexists(tmp):
                with contextlib.suppress(OSError):  # never hide the error that got us here
                    os.remove(tmp)


def write_image(
    path: PathLike, img: Tensor, *, overwrite: bool = False, srgb: bool = False, dtype: str | None = None
) -> None:
    """Write a ``(C, H, W)`` float tensor atomically.

    Args:
        path: target file; its extension picks the format (see the module docstring for what each holds).
        img: ``(C, H, W)`` floating tensor, linear values.
        overwrite: replace an existing file; otherwise raise :class:`FileExistsError`.
        srgb: encode linear to sRGB (after clamping, for integer formats) before quantising.
        dtype: ``'float'``, ``'half'``, ``'uint8'`` or ``'uint16'``; default ``'float'`` for EXR/TIFF/HDR and
            ``'uint8'`` for PNG/JPEG.

    Raises:
        TypeError: not a floating tensor. ValueError: wrong shape, or a format that cannot hold it.
        FileExistsError: ``path`` exists and ``overwrite`` is False. OSError: OpenImageIO failed to write.
    """
    name = os.fspath(path)
    arr, dtype = _encode(name, img, srgb, dtype)
    _write_all([(name, arr, dtype)], overwrite)


def read_equirect(path: PathLike, *, srgb: bool = False) -> Tensor:
    """Read an equirect map ``(1, C, H, 2H)``; raise ValueError if the image is not 2:1."""
    img = read_image(path, srgb=srgb)
    _, h, w = img.shape
    if w != 2 * h:
        raise ValueError(f"{os.fspath(path)!r} is {w}x{h}; an equirect map must be 2:1 (width = 2 * height)")
    return img[None]


def write_equirect(path: PathLike, equi: Tensor, **kwargs) -> None:
    """Write an equirect map ``(1, C, H, 2H)`` or ``(C, H, 2H)``; ``kwargs`` go to :func:`write_image`."""
    shape = tuple(_check_float(equi, "equirect map", "(1, C, H, 2H)").shape)
    if len(shape) not in (3, 4) or (len(shape) == 4 and shape[0] != 1) or shape[-1] != 2 * shape[-2]:
        raise ValueError(f"equirect map must have shape (1, C, H, 2H) or (C, H, 2H), got {shape}")
    write_image(path, equi.reshape(shape[-3:]), **kwargs)


def _face_template(path: str) -> str | None:
    """``path`` with ``{face}`` for the face name, if it names a set of face files."""
    if "{face}" in path:
        return path
    head, tail = os.path.split(path)
    m = _FACE_FILE.match(tail)
    return os.path.join(head, f"{m['stem']}_{{face}}{m['ext']}") if m else None


def _check_layout(layout: str) -> None:
    if layout not in CUBE_LAYOUTS:
        raise ValueError(f"unknown cube layout {layout!r}; use one of {CUBE_LAYOUTS}")


def _detect_layout(w: int, h: int, name: str) -> str:
    for layout, (cols, rows, _, _) in _GRIDS.items():
        if w * rows == h * cols and w % cols == 0 and w > 0:
            return layout
    raise ValueError(f"{name!r} is {w}x{h}, which fits no cube layout; accepted aspects are {_ASPECTS}")


def _unpack(img: Tensor, layout: str, name: str) -> Tensor:
    """``(C, H, W)`` layout image -> ``(6, C, S, S)`` faces."""
    cols, rows, cells, rotated = _GRIDS[layout]
    _, h, w = img.shape
    if w * rows != h * cols or w % cols:
        raise ValueError(f"{name!r} is {w}x{h}; layout {layout!r} needs {cols}S x {rows}S pixels")
    s = w // cols
    faces = [img[:, r * s : (r + 1) * s, c * s : (c + 1) * s] for r, c in cells]
    return torch.stack([f.flip(-2, -1) if i in rotated else f for i, f in enumerate(faces)])


def _pack(faces: Tensor, layout: str) -> Tensor:
    """``(6, C, S, S)`` faces -> ``(C, rows * S, cols * S)`` layout image; unused tiles are 0."""
    cols, rows, cells, rotated = _GRIDS[layout]
    _, c, s, _ = faces.shape
    img = faces.new_zeros(c, rows * s, cols * s)
    for i, (r, col) in enumerate(cells):
        face = faces[i].flip(-2, -1) if i in rotated else faces[i]
        img[:, r * s : (r + 1) * s, col * s : (col + 1) * s] = face
    return img


def read_cube(path: PathLike, *, layout: str | None = None, srgb: bool = False) -> Tensor:
    """Read a cube map ``(1, 6, C, S, S)``.

    Args:
        path: one image in a layout of :data:`CUBE_LAYOUTS`, or for ``'faces'`` a path containing ``{face}``
            (replaced by px, nx, py, ny, pz, nz) or naming one face file such as ``env_px.exr``.
        layout: one of :data:`CUBE_LAYOUTS`; by default ``'faces'`` for such paths, else from the aspect.
        srgb: decode the sRGB curve to linear.

    Raises:
        ValueError: unknown layout, or a size that fits no layout (or not the one named).
    """
    name = os.fspath(path)
    if layout is not None:
        _check_layout(layout)
    template = _face_template(name)
    if layout == "faces" or (layout is None and template is not None):
        if template is None:
            raise ValueError(f"layout 'faces' needs a path with '{{face}}' or like env_px.exr, got {name!r}")
        faces = []
        for face in FACE_NAMES:
            face_path = template.replace("{face}", face)
            img = read_image(face_path, srgb=srgb)
            if img.shape[-1] != img.shape[-2] or (faces and img.shape != faces[0].shape):
                raise ValueError(
                    f"cube face {face_path!r} has shape {tuple(img.shape)}; faces must be square and equal"
                )
            faces.append(img)
        return torch.stack(faces)[None]
    img = read_image(name, srgb=srgb)
    layout = layout or _detect_layout(img.shape[-1], img.shape[-2], name)
    return _unpack(img, layout, name)[None]


def write_cube(
    path: PathLike,
    cube: Tensor,
    *,
    layout: str = "hcross",
    overwrite: bool = False,
    srgb: bool = False,
    dtype: str | None = None,
) -> None:
    """Write a cube map ``(1, 6, C, S, S)`` or ``(6, C, S, S)`` in one of :data:`CUBE_LAYOUTS`.

    For ``'faces'`` six files are written: ``path`` with ``{face}`` replaced, or ``env_px.exr``... for
    ``path = env.exr`` (or ``env_px.exr``). None is written if any exists and ``overwrite`` is False, or if
    any fails to encode or write. Other arguments are those of :func:`write_image`.
    """
    name = os.fspath(path)
    _check_layout(layout)
    shape = tuple(_check_float(cube, "cube map", "(1, 6, C, S, S)").shape)
    batched_ok = len(shape) == 4 or (len(shape) == 5 and shape[0] == 1)
    if not batched_ok or shape[-4] != 6 or shape[-1] != shape[-2]:
        raise ValueError(f"cube map must have shape (1, 6, C, S, S) or (6, C, S, S), got {shape}")
    cube = cube.reshape(shape[-4:])
    if layout != "faces":
        arr, dt = _encode(name, _pack(cube, layout), srgb, dtype)
        _write_all([(name, arr, dt)], overwrite)
        return
    template = _face_template(name)
    if template is None:
        stem, ext = os.path.splitext(name)
        template = f"{stem}_{{face}}{ext}"
    items = []
    for face, img in zip(FACE_NAMES, cube, strict=True):
        face_path = template.replace("{face}", face)
        items.append((face_path, *_encode(face_path, img, srgb, dtype)))
    _write_all(items, overwrite)


def read_env(path: PathLike, *, layout: str | None = None, srgb: bool = False) -> tuple[str, Tensor]:
    """Read an environment map of either kind.

    Args:
        path: an equirect image, a cube layout image, or face files as for :func:`read_cube`.
        layout: ``'equirect'`` or one of :data:`CUBE_LAYOUTS`; by default faces for ``{face}`` and ``*_px.*``
            paths, else 2:1 is equirect and the cube aspects are cube layouts.
        srgb: decode the sRGB curve to linear.

    Returns:
        ``('equirect', (1, C, H, 2H))`` or ``('cube', (1, 6, C, S, S))``.
    """
    name = os.fspath(path)
    if layout == "equirect":
        return "equirect", read_equirect(name, srgb=srgb)
    if layout is not None or _face_template(name) is not None:
        return "cube", read_cube(name, layout=layout, srgb=srgb)
    img = read_image(name, srgb=srgb)
    _, h, w = img.shape
    if w == 2 * h:
        return "equirect", img[None]
    return "cube", _unpack(img, _detect_layout(w, h, name), name)[None]
