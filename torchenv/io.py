"""Reading and writing environment maps with OpenImageIO.

Images are ``(C, H, W)`` float32 tensors, equirect maps ``(1, C, H, 2H)`` and cube maps ``(1, 6, C, S, S)``
in the conventions of :mod:`torchenv.core.geometry` (GL face order, each face used exactly as the file stores
it, row 0 at the top). Values are linear and never clamped, except where the file format cannot hold them:

* ``.exr``: any channel count, ``dtype`` ``'float'`` (default, exact) or ``'half'`` (beyond 65504 is inf).
* ``.tif``/``.tiff``: any channel count, ``'float'`` (default), ``'half'``, ``'uint8'`` or ``'uint16'``.
* ``.hdr``: RGB only, Radiance RGBE (about 1% relative precision, no negative values).
* ``.png``: 1 to 4 channels, ``'uint8'`` (default) or ``'uint16'``; ``.jpg``/``.jpeg``: 1 or 3, lossy.

Integer writes clamp to ``[0, 1]`` (NaN becomes 0) and round to the nearest code; integer reads are
normalised to ``[0, 1]``. ``srgb`` is ``False`` by default everywhere, so reading back what was written
gives the same values; pass ``srgb=True`` to decode or encode the sRGB transfer curve (alpha, the last of
2 or 4 channels, stays linear). Alpha is stored as given, never premultiplied or divided out.

Non-finite texels: the map readers (:func:`read_equirect`, :func:`read_cube`, :func:`read_env`) check the map
once, as :mod:`torchenv.core.finite` sets out: by default a NaN or inf texel raises
:class:`~torchenv.core.finite.NonFiniteError` naming the file and the counts; ``fix_nonfinite=True`` replaces each by
the mean of its finite neighbours (:func:`torchenv.core.finite.fix_nonfinite`; longitude wraps in an equirect map,
each cube face on its own) and reports how many with a :class:`FixedNonFiniteWarning`. :func:`read_image` is a
plain image reader and does not check (a G-buffer may hold NaN on purpose).

Writes are atomic: the image goes to a hidden temporary file beside the target,
``.NAME.tmp-PID-HOST-RANDOM.EXT``, and is moved into place only once complete. Without ``overwrite`` the move
is a hard link that fails if the target exists (then the temporary file is removed), so of several concurrent
writers of one new path exactly one succeeds and the others get :class:`FileExistsError`; on a filesystem
without hard links the name is claimed with an exclusive create first (readers may then see an empty file for
a moment). With ``overwrite=True`` the temporary file is renamed over the target. A multi-file write (cube
faces) writes every file to a temporary one first; without ``overwrite`` it publishes them in a fixed order
and, if one target turns out to exist, removes the ones it already published (those still its own), so the set
is all or nothing as far as the filesystem allows; with ``overwrite=True`` each file is replaced atomically,
the set is not. Every write first removes stale temporary files of its targets left by a killed writer: those
of a process of this host that no longer runs, and those whose writer cannot be checked (another host, an
older naming) once older than an hour. A running writer's temporary file is never removed.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import secrets
import socket
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import OpenImageIO as oiio
import torch
from torch import Tensor

from torchenv.core.finite import NonFiniteError, count_nonfinite, describe, fix_nonfinite
from torchenv.core.geometry import FACE_NAMES

__all__ = [
    "CUBE_LAYOUTS",
    "srgb_to_linear",
    "linear_to_srgb",
    "read_image",
    "write_image",
    "write_json",
    "read_equirect",
    "write_equirect",
    "read_cube",
    "write_cube",
    "read_env",
    "load_env",
    "DEFAULT_ENV",
    "peek_env",
    "env_files",
    "cube_files",
    "FixedNonFiniteWarning",
]

PathLike = str | os.PathLike
DEFAULT_ENV = "@default"  # the name of the embedded procedural environment (torchenv.core.procedural)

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


def _open(name: str) -> oiio.ImageInput:
    if not os.path.exists(name):
        raise FileNotFoundError(errno.ENOENT, "no such image file", name)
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


# A temporary file whose writer cannot be checked (another host, an older naming) is stale after this long.
_STALE_AGE_S = 3600.0
# os.link errors that mean "this filesystem has no hard links", not "the target exists".
_NO_HARD_LINKS = {errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS}
# The part between ".NAME.tmp-" and the extension: "PID-HOST-RANDOM", or an older "RANDOM".
_TMP_TAIL = re.compile(r"(?:(?P<pid>\d+)-(?P<host>[0-9a-f]{8})-)?[0-9a-f]+")


def _host_id() -> str:
    # Fixed width and hex, so the temporary name parses; a pid means something only on its own host.
    return hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]


def _temp_path(path: str) -> str:
    head, tail = os.path.split(path)
    stem, ext = os.path.splitext(tail)
    # Hidden, naming its writer, random, and ending in the real extension so that OIIO picks the right writer.
    return os.path.join(head, f".{stem}.tmp-{os.getpid()}-{_host_id()}-{secrets.token_hex(4)}{ext}")


def _writer_gone(pid: int) -> bool:
    if os.name == "nt":  # os.kill(pid, 0) would terminate the process there: no liveness check
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # EPERM: it runs, as another user
        return False
    return False


def _remove_stale_temps(path: str) -> None:
    """Remove temporary files of ``path`` left by killed writers (never one whose writer still runs)."""
    head, tail = os.path.split(path)
    stem, ext = os.path.splitext(tail)
    prefix = f".{stem}.tmp-"
    host = _host_id()
    try:
        entries = list(os.scandir(head or "."))
    except OSError:
        return  # the write itself reports a missing or unreadable directory
    for entry in entries:
        name = entry.name
        if not (name.startswith(prefix) and name.endswith(ext)):
            continue
        m = _TMP_TAIL.fullmatch(name[len(prefix) : len(name) - len(ext)])
        if m is None:
            continue
        with contextlib.suppress(OSError):  # cleaning up must never fail the write
            if m["pid"] is not None and m["host"] == host:
                stale = _writer_gone(int(m["pid"]))
            else:
                stale = time.time() - entry.stat(follow_symlinks=False).st_mtime > _STALE_AGE_S
            if stale:
                os.remove(entry.path)


def _exists_error(path: str) -> FileExistsError:
    return FileExistsError(errno.EEXIST, "refusing to overwrite (pass overwrite=True)", path)


def _publish_new(tmp: str, path: str) -> None:
    """Move the finished ``tmp`` to ``path`` unless ``path`` exists, atomically (FileExistsError if it does)."""
    try:
        os.link(tmp, path)  # fails if path exists, however many writers race for it
    except FileExistsError:
        raise _exists_error(path) from None
    except OSError as e:
        if e.errno not in _NO_HARD_LINKS:
            raise
        try:  # no hard links here: claim the name with an exclusive create, then rename over the claim
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            raise _exists_error(path) from None
        os.replace(tmp, path)
        return
    os.remove(tmp)


def _write_all(items: Sequence[tuple[str, np.ndarray | _Strips, str]], overwrite: bool) -> None:
    """Write ``(path, pixels, dtype)`` items: all to temporary files first, then move each into place."""
    for path, _, _ in items:
        _remove_stale_temps(path)
    if not overwrite:  # fail fast; _publish_new is what makes it safe against a concurrent writer
        for path, _, _ in items:
            if os.path.lexists(path):
                raise _exists_error(path)
    tmps: list[str] = []
    published: list[tuple[str, int, int]] = []  # (path, st_dev, st_ino) of the files this call created
    try:
        for path, arr, dtype in items:
            tmps.append(_temp_path(path))
            _oiio_write(tmps[-1], arr, dtype, path)
        for tmp, (path, _, _) in zip(tmps, items, strict=True):
            if overwrite:
                os.replace(tmp, path)
                continue
            st = os.stat(tmp)
            _publish_new(tmp, path)
            published.append((path, st.st_dev, st.st_ino))
    except BaseException:
        # All or nothing: take back the files already published, if they are still the ones written here.
        for path, dev, ino in published:
            with contextlib.suppress(OSError):
                st = os.stat(path, follow_symlinks=False)
                if (st.st_dev, st.st_ino) == (dev, ino):
                    os.remove(path)
        raise
    finally:
        for tmp in tmps:  # leftovers exist only after a failure
            if os.path.lexists(tmp):
                with contextlib.suppress(OSError):  # never hide the error that got us here
                    os.remove(tmp)


def write_json(path: PathLike, obj: object, *, overwrite: bool = False, indent: int = 1) -> None:
    """``obj`` as JSON at ``path``, written atomically like the images (a hidden temporary file, flushed to disk,
    then moved into place; temporaries of killed writers are removed). Without ``overwrite`` an existing
    ``path`` is refused (:class:`FileExistsError`), also against a concurrent writer."""
    name = os.fspath(path)
    _remove_stale_temps(name)
    tmp = _temp_path(name)
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(obj, f, indent=indent)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, name)
        else:
            _publish_new(tmp, name)
    finally:
        if os.path.lexists(tmp):
            with contextlib.suppress(OSError):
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


class FixedNonFiniteWarning(UserWarning):
    """A map reader with ``fix_nonfinite=True`` replaced NaN/inf values: ``path``, ``nan``, ``inf`` say how many."""

    def __init__(self, message: str, path: str = "", nan: int = 0, inf: int = 0) -> None:
        super().__init__(message)
        self.path, self.nan, self.inf = path, nan, inf

    @property
    def count(self) -> int:
        """Values replaced (``nan + inf``; a texel counts once per non-finite channel)."""
        return self.nan + self.inf


def _finite_map(x: Tensor, name: str, fix: bool) -> Tensor:
    """Check a map ``(1, C, H, 2H)`` or ``(1, 6, C, S, S)`` read from ``name``; fix it or raise (module docstring)."""
    flat = x.reshape(-1)  # the check in slices: a huge map is not followed by a mask of its size
    step = 1 << 24
    if all(bool(torch.isfinite(flat[i : i + step]).all()) for i in range(0, flat.numel(), step)):
        return x
    bad = ~torch.isfinite(x)
    nan, inf = count_nonfinite(x)
    cube = x.dim() == 5
    if not fix:
        texels = int(bad.any(-3).sum())
        where = ""
        if cube:
            faces = [f for f, b in zip(FACE_NAMES, bad[0], strict=True) if bool(b.any())]
            where = f", face{'s' if len(faces) > 1 else ''} {' '.join(faces)}"
        raise NonFiniteError(
            f"{name!r} has {describe(nan, inf)} (in {texels} texel{'s' if texels > 1 else ''}{where}); pass "
            "fix_nonfinite=True (command line: --fix-nan) to replace each by the mean of its finite neighbours"
        )
    # Longitude wraps in an equirect map; a cube face is fixed on its own (its borders clamped).
    fixed, _ = fix_nonfinite(x, wrap=not cube)
    n = nan + inf
    warnings.warn(
        FixedNonFiniteWarning(
            f"fixed {n} non-finite value{'s' if n > 1 else ''} in {name!r} ({describe(nan, inf)}), each "
            "replaced by the mean of its finite neighbours",
            name,
            nan,
            inf,
        ),
        stacklevel=3,
    )
    return fixed


def read_equirect(path: PathLike, *, srgb: bool = False, fix_nonfinite: bool = False) -> Tensor:
    """Read an equirect map ``(1, C, H, 2H)``.

    Args:
        path: a 2:1 image.
        srgb: decode the sRGB curve to linear.
        fix_nonfinite: replace NaN/inf values by the mean of their finite neighbours (longitude wraps) and warn
            with a :class:`FixedNonFiniteWarning` saying how many; by default they raise.

    Raises:
        ValueError: the image is not 2:1. NonFiniteError: NaN/inf values and ``fix_nonfinite`` is False.
    """
    name = os.fspath(path)
    img = read_image(name, srgb=srgb)
    _, h, w = img.shape
    if w != 2 * h:
        raise ValueError(f"{name!r} is {w}x{h}; an equirect map must be 2:1 (width = 2 * height)")
    return _finite_map(img[None], name, fix_nonfinite)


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


def _tiles(layout: str, s: int, y0: int, y1: int) -> list[tuple[int, int, int, int, bool]]:
    """The faces whose tiles rows ``[y0, y1)`` of a packed ``layout`` image cross: ``(face, top, a, b, column,
    rotated)``: the tile's rows ``[a, b)`` lie at rows ``top + [0, b - a)`` of the strip, in tile ``column``."""
    _, _, cells, rotated = _GRIDS[layout]
    out = []
    for i, (r, col) in enumerate(cells):
        a, b = max(y0, r * s), min(y1, (r + 1) * s)
        if a < b:
            out.append((i, a - y0, a - r * s, b - r * s, col, i in rotated))
    return out


def _read_packed(name: str, layout: str | None, srgb: bool) -> Tensor:
    """Read a cube map ``(1, 6, C, S, S)`` stored in one ``layout`` image (detected from the aspect if None),
    a strip at a time straight into the faces: the packed image (twice the faces for a cross) is never made."""
    c, h, w = _read_strips(name)
    layout = layout or _detect_layout(w, h, name)
    cols, rows = _GRIDS[layout][:2]
    if w * rows != h * cols or w % cols:
        raise ValueError(f"{name!r} is {w}x{h}; layout {layout!r} needs {cols}S x {rows}S pixels")
    s = w // cols
    faces = torch.empty(1, 6, c, s, s)

    def sink(y0: int, y1: int, strip: Tensor) -> None:
        for i, top, a, b, col, rotated in _tiles(layout, s, y0, y1):
            piece = strip[:, top : top + b - a, col * s : (col + 1) * s]
            if rotated:  # stored turned by 180 degrees: these rows are the face's last ones, reversed
                faces[0, i, :, s - b : s - a] = piece.flip(-2, -1)
            else:
                faces[0, i, :, a:b] = piece

    _read_strips(name, sink, srgb)
    return faces


def _packed_rows(faces: Tensor, layout: str) -> Callable[[int, int], Tensor]:
    """Rows ``[y0, y1)`` ``(C, y1 - y0, cols S)`` of the ``layout`` image of ``(6, C, S, S)`` faces (unused
    tiles 0), made on demand: a cross is written without making the whole image (twice the faces)."""
    cols = _GRIDS[layout][0]
    _, c, s, _ = faces.shape

    def rows(y0: int, y1: int) -> Tensor:
        img = faces.new_zeros(c, y1 - y0, cols * s)
        for i, top, a, b, col, rotated in _tiles(layout, s, y0, y1):
            face = faces[i, :, s - b : s - a].flip(-2, -1) if rotated else faces[i, :, a:b]
            img[:, top : top + b - a, col * s : (col + 1) * s] = face
        return img

    return rows


def _faces_template(name: str, layout: str | None) -> str | None:
    """The ``{face}`` template when ``name`` with ``layout`` (checked) means face files, else None."""
    if layout is not None:
        _check_layout(layout)
    template = _face_template(name)
    if layout == "faces" or (layout is None and template is not None):
        if template is None:
            raise ValueError(f"layout 'faces' needs a path with '{{face}}' or like env_px.exr, got {name!r}")
        return template
    return None


def read_cube(
    path: PathLike, *, layout: str | None = None, srgb: bool = False, fix_nonfinite: bool = False
) -> Tensor:
    """Read a cube map ``(1, 6, C, S, S)``.

    Args:
        path: one image in a layout of :data:`CUBE_LAYOUTS`, or for ``'faces'`` a path containing ``{face}``
            (replaced by px, nx, py, ny, pz, nz) or naming one face file such as ``env_px.exr``.
        layout: one of :data:`CUBE_LAYOUTS`; by default ``'faces'`` for such paths, else from the aspect.
        srgb: decode the sRGB curve to linear.
        fix_nonfinite: replace NaN/inf values by the mean of their finite neighbours (each face on its own) and
            warn with a :class:`FixedNonFiniteWarning` saying how many; by default they raise.

    Raises:
        ValueError: unknown layout, or a size that fits no layout (or not the one named).
        NonFiniteError: NaN/inf values (the message names the file, the counts and the faces) and
            ``fix_nonfinite`` is False.
    """
    name = os.fspath(path)
    template = _faces_template(name, layout)
    if template is not None:
        faces: Tensor | None = None  # (1, 6, C, S, S), each face read straight into its place
        for k, face in enumerate(FACE_NAMES):
            face_path = template.replace("{face}", face)
            shape = _read_strips(face_path)
            if shape[-1] != shape[-2] or (faces is not None and shape != tuple(faces.shape[2:])):
                raise ValueError(
                    f"cube face {face_path!r} has shape {shape}; faces must be square and equal"
                )
            if faces is None:
                faces = torch.empty(1, 6, *shape)

            def sink(y0: int, y1: int, rows: Tensor, dst: Tensor = faces[0, k]) -> None:
                dst[:, y0:y1] = rows

            _read_strips(face_path, sink, srgb)
        return _finite_map(faces, template, fix_nonfinite)
    return _finite_map(_read_packed(name, layout, srgb), name, fix_nonfinite)


def cube_files(path: PathLike, layout: str = "hcross") -> list[str]:
    """The files :func:`write_cube` writes for ``path`` and ``layout``: six face files for ``'faces'``."""
    name = os.fspath(path)
    _check_layout(layout)
    if layout != "faces":
        return [name]
    template = _face_template(name)
    if template is None:
        stem, ext = os.path.splitext(name)
        template = f"{stem}_{{face}}{ext}"
    return [template.replace("{face}", face) for face in FACE_NAMES]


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

    For ``'faces'`` six files are written (:func:`cube_files`): ``path`` with ``{face}`` replaced, or
    ``env_px.exr``... for ``path = env.exr`` (or ``env_px.exr``). None is written if any exists and
    ``overwrite`` is False (also against a concurrent writer: see the module docstring), or if any fails to
    encode or write. Other arguments are those of :func:`write_image`.
    """
    name = os.fspath(path)
    files = cube_files(name, layout)
    shape = tuple(_check_float(cube, "cube map", "(1, 6, C, S, S)").shape)
    batched_ok = len(shape) == 4 or (len(shape) == 5 and shape[0] == 1)
    if not batched_ok or shape[-4] != 6 or shape[-1] != shape[-2]:
        raise ValueError(f"cube map must have shape (1, 6, C, S, S) or (6, C, S, S), got {shape}")
    cube = cube.reshape(shape[-4:])
    if layout != "faces":  # the packed image made a strip at a time as it is written (a cross is 2x the faces)
        cols, rows = _GRIDS[layout][:2]
        packed = (cube.shape[1], rows * cube.shape[-1], cols * cube.shape[-1])
        arr, dt = _encode(name, _packed_rows(cube, layout), srgb, dtype, shape=packed)
        _write_all([(name, arr, dt)], overwrite)
        return
    _write_all([(f, *_encode(f, img, srgb, dtype)) for f, img in zip(files, cube, strict=True)], overwrite)


def read_env(
    path: PathLike, *, layout: str | None = None, srgb: bool = False, fix_nonfinite: bool = False
) -> tuple[str, Tensor]:
    """Read an environment map of either kind, checked for NaN/inf once.

    Args:
        path: an equirect image, a cube layout image, or face files as for :func:`read_cube`.
        layout: ``'equirect'`` or one of :data:`CUBE_LAYOUTS`; by default faces for ``{face}`` and ``*_px.*``
            paths, else 2:1 is equirect and the cube aspects are cube layouts.
        srgb: decode the sRGB curve to linear.
        fix_nonfinite: replace NaN/inf values by the mean of their finite neighbours (longitude wraps in an
            equirect map; each cube face on its own) and warn with a :class:`FixedNonFiniteWarning` saying how
            many; by default they raise.

    Returns:
        ``('equirect', (1, C, H, 2H))`` or ``('cube', (1, 6, C, S, S))``.

    Raises:
        NonFiniteError: NaN/inf values (the message names the file and the counts) and ``fix_nonfinite`` is
            False. ValueError: a size that fits no kind. OSError: an unreadable file.

    Example:
        >>> import warnings, tempfile, os
        >>> d = tempfile.mkdtemp()
        >>> env = torch.ones(1, 3, 4, 8)
        >>> env[0, 0, 1, 2] = float("inf")
        >>> write_equirect(os.path.join(d, "sky.exr"), env)
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     kind, fixed = read_env(os.path.join(d, "sky.exr"), fix_nonfinite=True)
        >>> kind, fixed[0, 0, 1, 2].item(), caught[0].message.count
        ('equirect', 1.0, 1)
    """
    name = os.fspath(path)
    if layout == "equirect":
        return "equirect", read_equirect(name, srgb=srgb, fix_nonfinite=fix_nonfinite)
    if layout is not None or _face_template(name) is not None:
        return "cube", read_cube(name, layout=layout, srgb=srgb, fix_nonfinite=fix_nonfinite)
    _, h, w = _read_strips(name)  # the header decides the kind: the pixels are read once, into their place
    if w == 2 * h:
        return "equirect", _finite_map(read_image(name, srgb=srgb)[None], name, fix_nonfinite)
    return "cube", _finite_map(_read_packed(name, None, srgb), name, fix_nonfinite)


def load_env(
    path: PathLike, *, layout: str | None = None, face_size: int = 256, fix_nonfinite: bool = False
) -> tuple[str, Tensor]:
    """:func:`read_env`, or for ``path`` :data:`DEFAULT_ENV` (``'@default'``) the embedded cube map.

    The embedded map (:func:`torchenv.core.procedural.default_cube_map` of face ``face_size``) is finite by
    construction, so it is not checked; a file is read and checked by :func:`read_env` (``layout`` and
    ``fix_nonfinite`` as there).

    Returns:
        ``('equirect', (1, C, H, 2H))`` or ``('cube', (1, 6, C, S, S))``.

    Example:
        >>> kind, env = load_env("@default", face_size=8)
        >>> kind, tuple(env.shape)
        ('cube', (1, 6, 3, 8, 8))
    """
    if os.fspath(path) == DEFAULT_ENV:
        from torchenv.core.procedural import default_cube_map

        return "cube", default_cube_map(face_size)
    return read_env(path, layout=layout, fix_nonfinite=fix_nonfinite)


def env_files(path: PathLike, *, layout: str | None = None) -> list[str]:
    """The files :func:`read_env` reads for ``path`` and ``layout``: six face files for face layouts."""
    name = os.fspath(path)
    template = None if layout == "equirect" else _faces_template(name, layout)
    return [name] if template is None else [template.replace("{face}", face) for face in FACE_NAMES]


def _header_size(name: str) -> tuple[int, int]:
    inp = _open(name)
    try:
        spec = inp.spec()
        return spec.width, spec.height
    finally:
        inp.close()


def peek_env(path: PathLike, *, layout: str | None = None) -> tuple[str, int]:
    """What :func:`read_env` would read, from the file header only (no pixels, no finiteness check).

    Returns:
        ``('equirect', H)`` or ``('cube', S)``: the kind and the height or face size.

    Raises:
        The size and layout errors of :func:`read_env`, FileNotFoundError and OSError.
    """
    name = os.fspath(path)
    if layout == "equirect":
        w, h = _header_size(name)
        if w != 2 * h:
            raise ValueError(f"{name!r} is {w}x{h}; an equirect map must be 2:1 (width = 2 * height)")
        return "equirect", h
    template = _faces_template(name, layout)
    if template is not None:
        return "cube", _header_size(template.replace("{face}", FACE_NAMES[0]))[0]
    w, h = _header_size(name)
    if layout is None and w == 2 * h:
        return "equirect", h
    layout = layout or _detect_layout(w, h, name)
    cols, rows = _GRIDS[layout][:2]
    if w * rows != h * cols or w % cols:
        raise ValueError(f"{name!r} is {w}x{h}; layout {layout!r} needs {cols}S x {rows}S pixels")
    return "cube", w // cols
