"""Reading and writing images with OpenImageIO: any format it reads, the formats below written.

Images are ``(C, H, W)`` float32 tensors, row 0 at the top. Values are linear and never clamped, except where
the file format cannot hold them:

* ``.exr``: any channel count, ``dtype`` ``'float'`` (default, exact) or ``'half'`` (beyond 65504 is inf).
* ``.tif``/``.tiff``: any channel count, ``'float'`` (default), ``'half'``, ``'uint8'`` or ``'uint16'``.
* ``.hdr``: RGB only, Radiance RGBE (about 1% relative precision, no negative values).
* ``.png``: 1 to 4 channels, ``'uint8'`` (default) or ``'uint16'``; ``.jpg``/``.jpeg``: 1 or 3, lossy.

Integer writes clamp to ``[0, 1]`` (NaN becomes 0) and round to the nearest code; integer reads are
normalised to ``[0, 1]``. ``srgb`` is ``False`` by default everywhere, so reading back what was written
gives the same values; pass ``srgb=True`` to decode or encode the sRGB transfer curve (alpha, the last of
2 or 4 channels, stays linear). Alpha is stored as given, never premultiplied or divided out.

Every write is planned and published by :mod:`torchenv._files` (a hidden temporary file moved into place once
complete; of concurrent writers of one new path exactly one wins; nothing half-written, no debris).
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from torchenv._files import PathLike, publish_all

try:
    import OpenImageIO as oiio
except ImportError as e:  # the layers run without it; reading and writing files needs it
    raise ModuleNotFoundError('torchenv.io reads and writes images with OpenImageIO, which comes with the app '
                              'extra: pip install "torchenv[app]"', name="OpenImageIO") from e

__all__ = [
    "IMAGE_EXTS",
    "srgb_to_linear",
    "linear_to_srgb",
    "image_shape",
    "read_image",
    "write_image",
    "write_images",
    "verify_image",
    "set_threads",
]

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
IMAGE_EXTS: tuple[str, ...] = tuple(_FORMATS)  # the extensions written (and taken as images in a directory)
_INT_MAX = {"uint8": (255, np.uint8), "uint16": (65535, np.uint16)}

def set_threads(n: int) -> None:
    """Use at most ``n`` threads in the image codecs (OpenImageIO's and OpenEXR's pools), e.g. one per Ray task
    so that tasks side by side do not oversubscribe a node's cores."""
    oiio.attribute("threads", int(n))
    oiio.attribute("exr_threads", int(n))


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


def _open(name: str) -> oiio.ImageInput:
    try:
        st = os.stat(name)
    except FileNotFoundError:
        raise FileNotFoundError(errno.ENOENT, "no such image file", name) from None
    if not stat.S_ISREG(st.st_mode):  # a FIFO would block the reader forever, a directory fails obscurely
        raise IsADirectoryError(errno.EISDIR, "not an image file (a directory, FIFO or device)", name)
    inp = oiio.ImageInput.open(name, _alpha_as_stored())
    if inp is None:
        raise OSError(f"cannot open image {name!r}: {oiio.geterror()}")
    return inp


# Images are read and written in strips of rows of about this many bytes: a huge panorama is never held twice
# (as the interleaved (H, W, C) array OIIO uses and as the channel-planar (C, H, W) tensor), only once plus a strip.
_STRIP_BYTES = 32 << 20


def _strips(height: int, row_bytes: int, align: int = 1) -> list[tuple[int, int]]:
    """Row ranges of about :data:`_STRIP_BYTES` covering ``height`` rows, each a multiple of ``align`` rows."""
    step = max(1, _STRIP_BYTES // max(row_bytes, 1))
    step = -(-step // align) * align
    return [(y, min(height, y + step)) for y in range(0, height, step)]


def _read_strips(name: str, sink: Callable[[int, int, Tensor], None] | None = None,
                 srgb: bool = False) -> tuple[int, int, int]:
    """Read the first subimage of ``name`` strip by strip: ``sink(y0, y1, rows)`` gets each ``(C, y1 - y0, W)``
    float32 strip (sRGB decoded if asked); returns ``(C, H, W)``. With ``sink`` None, only the header is read.

    OIIO converts any stored type to float32 as it reads, a strip at a time (for tiled files, whole rows of
    tiles), so the whole image never exists in OIIO's interleaved layout.
    """
    inp = _open(name)
    try:
        spec = inp.spec()
        if spec.deep:
            raise OSError(f"cannot read {name!r}: deep images are not supported")
        c, h, w = spec.nchannels, spec.height, spec.width
        if sink is None:
            return c, h, w
        tiled = spec.tile_width > 0  # whole rows of tiles then (OpenEXR has no scanline access to tiled files)
        for y0, y1 in _strips(h, w * c * 4, spec.tile_height if tiled else 1):
            if tiled:
                pixels = inp.read_tiles(0, 0, spec.x, spec.x + w, spec.y + y0, spec.y + y1, spec.z,
                                        spec.z + max(spec.depth, 1), 0, c, "float")
            else:
                pixels = inp.read_scanlines(0, 0, spec.y + y0, spec.y + y1, spec.z, 0, c, "float")
            # A damaged file can come back as a partly filled array with only has_error set, so check both.
            err = inp.geterror() if inp.has_error else ""
            if pixels is None or err:
                raise OSError(f"cannot read image {name!r}: {err or oiio.geterror() or 'no pixels returned'}")
            rows = torch.from_numpy(np.asarray(pixels, dtype=np.float32).reshape(y1 - y0, w, c)).permute(2, 0, 1)
            sink(y0, y1, _on_colour(rows, srgb_to_linear) if srgb else rows)
        return c, h, w
    finally:
        inp.close()


def image_shape(path: PathLike) -> tuple[int, int, int]:
    """``(C, H, W)`` of the first subimage of ``path``, from its header alone (no pixels read)."""
    return _read_strips(os.fspath(path))


def read_image(path: PathLike, *, srgb: bool = False) -> Tensor:
    """Read the first subimage of any file OpenImageIO reads.

    The image is read in strips of rows straight into the returned tensor: reading needs its size plus a strip
    (about 32 MB), never a second copy of it.

    Args:
        path: image file (EXR, HDR, TIFF, PNG, JPEG, ...).
        srgb: decode the sRGB curve to linear (use for 8/16-bit display images).

    Returns:
        ``(C, H, W)`` float32; integer formats are normalised to ``[0, 1]``. NaN and inf values are returned as
        stored (a plain image, e.g. a G-buffer, may hold them on purpose); the map readers check them.

    Raises:
        FileNotFoundError: no such file.
        OSError: OpenImageIO could not open or fully read it (unknown format, truncated or corrupt data).
    """
    name = os.fspath(path)
    c, h, w = _read_strips(name)
    img = torch.empty(c, h, w)

    def sink(y0: int, y1: int, rows: Tensor) -> None:
        img[:, y0:y1] = rows

    _read_strips(name, sink, srgb)
    return img


def _check_float(x: object, what: str, shape: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{what} must be a torch.Tensor of shape {shape}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{what} must be a floating point tensor {shape}, got dtype {x.dtype}")
    return x


class _Strips:
    """An image to write, ``(H, W, C)`` as OIIO takes it, made a strip of rows at a time by ``rows(y0, y1)``
    (each an ``(y1 - y0, W, C)`` contiguous array): a large output is never copied whole to be written."""

    def __init__(self, shape: tuple[int, int, int], rows: Callable[[int, int], np.ndarray]) -> None:
        self.shape, self.rows = shape, rows


def _encode(path: str, img: Tensor | Callable[[int, int], Tensor], srgb: bool, dtype: str | None,
            shape: tuple[int, int, int] | None = None) -> tuple[np.ndarray | _Strips, str]:
    """Check ``(C, H, W)`` against the format of ``path``; return the ``(H, W, C)`` pixels to write, as one
    array, or for an image over a strip's size as :class:`_Strips` encoded as they are written.

    ``img`` is the image, or a function of ``(y0, y1)`` giving its rows ``(C, y1 - y0, W)`` (``shape`` is then
    its ``(C, H, W)``: a packed cube layout, made a strip at a time).
    """
    if shape is None:
        img = _check_float(img, "image", "(C, H, W)")
        if img.dim() != 3 or img.numel() == 0:
            raise ValueError(f"image must have shape (C, H, W) with no empty dimension, got {tuple(img.shape)}")
        shape = tuple(img.shape)
    ext = os.path.splitext(path)[1].lower()
    if ext not in _FORMATS:
        raise ValueError(
            f"cannot write {path!r}: unknown extension {ext!r}; use one of {', '.join(_FORMATS)}"
        )
    dtypes, default, channels = _FORMATS[ext]
    dtype = dtype or default
    if dtype not in dtypes:
        raise ValueError(f"cannot write {path!r}: {ext} holds dtype {' or '.join(dtypes)}, got {dtype!r}")
    if channels is not None and shape[0] not in channels:
        raise ValueError(
            f"cannot write {path!r}: {ext} holds (C, H, W) with C in {channels}, got shape {tuple(shape)}"
        )
    source = img if callable(img) else (lambda y0, y1: img[:, y0:y1])

    def rows(y0: int, y1: int) -> np.ndarray:
        x = source(y0, y1).detach().cpu()
        x = x if x.dtype == torch.float64 else x.float()
        if dtype in _INT_MAX:
            top, np_type = _INT_MAX[dtype]
            # Integer formats cannot hold HDR values: clamp first, so the sRGB curve sees [0, 1].
            x = x.nan_to_num(0.0).clamp(0.0, 1.0)
            x = _on_colour(x, linear_to_srgb) if srgb else x
            return np.ascontiguousarray((x * top).round().permute(1, 2, 0).numpy().astype(np_type))
        x = _on_colour(x, linear_to_srgb) if srgb else x
        return x.float().permute(1, 2, 0).contiguous().numpy()

    c, h, w = shape
    if c * h * w * 4 <= _STRIP_BYTES:
        return rows(0, h), dtype
    return _Strips((h, w, c), rows), dtype


def _oiio_write(tmp: str, arr: np.ndarray | _Strips, dtype: str, name: str) -> None:
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise ValueError(f"cannot write {name!r}: {oiio.geterror()}")
    spec = oiio.ImageSpec(arr.shape[1], arr.shape[0], arr.shape[2], dtype)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    # No capture time (OpenEXR's capDate is the clock otherwise): a file is a function of its pixels, so the
    # same job writes the same bytes on any engine, machine or day.
    spec.attribute("DateTime", "")
    if not out.open(tmp, spec):
        raise OSError(f"cannot write {name!r}: {out.geterror() or oiio.geterror()}")
    try:
        if isinstance(arr, np.ndarray):
            wrote = out.write_image(arr)
        else:  # in order, a strip at a time (scanline writers, PNG and JPEG included, take rows in order)
            wrote = all(out.write_scanlines(y0, y1, 0, arr.rows(y0, y1))
                        for y0, y1 in _strips(arr.shape[0], arr.shape[1] * arr.shape[2] * 4))
        err = "" if wrote else out.geterror() or oiio.geterror()
    finally:
        # close flushes, so its failure is a failed write; trust only its return value, because OIIO's TIFF
        # writer sets has_error ("failed TIFFWriteCustomDirectory() of the Exif data") on every good close.
        closed = out.close()
    if not (wrote and closed):
        raise OSError(f"cannot write {name!r}: {err or out.geterror() or oiio.geterror() or 'write failed'}")


def write_images(items: Sequence[tuple[PathLike, Tensor]], *, overwrite: bool = False, srgb: bool = False,
                 dtype: str | None = None) -> None:
    """Write several ``(path, (C, H, W) image)`` as one all-or-nothing set (:func:`torchenv._files.publish_all`):
    every image is checked against its format before any file is written."""
    encoded = [(os.fspath(path), *_encode(os.fspath(path), img, srgb, dtype)) for path, img in items]
    _publish_encoded(encoded, overwrite)


def _publish_encoded(items: Sequence[tuple[str, np.ndarray | _Strips, str]], overwrite: bool) -> None:
    def writer(name: str, arr: np.ndarray | _Strips, dt: str) -> Callable[[str], None]:
        return lambda tmp: _oiio_write(tmp, arr, dt, name)

    publish_all([(name, writer(name, arr, dt)) for name, arr, dt in items], overwrite=overwrite)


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
        FileExistsError: ``path`` exists and ``overwrite`` is False. FileNotFoundError: its directory is
        missing. OSError: OpenImageIO failed to write.
    """
    write_images([(path, img)], overwrite=overwrite, srgb=srgb, dtype=dtype)


def verify_image(path: PathLike, size: tuple[int, int] | None = None, channels: int | None = None) -> str | None:
    """Why ``path`` is not a complete image (``None`` when it is): what ``--resume`` trusts.

    Verified: a regular file that OpenImageIO opens, of ``size`` ``(width, height)`` and ``channels`` when
    given, whose every pixel decodes (every scanline or tile, strip by strip: a file truncated or damaged in
    its compressed data fails here), and every value finite (torchenv writes only finite maps). Not verified:
    damage that still decodes to finite values (uncompressed data overwritten in place).
    """
    name = os.fspath(path)
    try:
        c, h, w = _read_strips(name)
        if size is not None and (w, h) != tuple(size):
            return f"{name} is {w}x{h}, not the planned {size[0]}x{size[1]}"
        if channels is not None and c != channels:
            return f"{name} has {c} channels, not {channels}"
        bad: list[int] = []

        def sink(y0: int, y1: int, rows: Tensor) -> None:
            if not bool(torch.isfinite(rows).all()):
                bad.append(y0)

        _read_strips(name, sink)
    except OSError as e:
        return f"{name} is unreadable ({' '.join(str(e).split())})"
    if bad:
        return f"{name} holds non-finite values (damaged?)"
    return None
