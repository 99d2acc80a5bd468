"""Environment maps in files: equirect maps and cube maps in every layout, read and checked, written atomically.

Equirect maps are ``(1, C, H, 2H)`` and cube maps ``(1, 6, C, S, S)`` in the conventions of
:mod:`torchenv.core.geometry` (GL face order, each face used exactly as the file stores it, row 0 at the top).
Cube layouts: :data:`CUBE_LAYOUTS` (crosses, strips, 3x2, six face files).

Non-finite texels: the map readers (:func:`read_equirect`, :func:`read_cube`, :func:`read_env`) check the map
once, as :mod:`torchenv.core.finite` sets out: by default a NaN or inf texel raises
:class:`~torchenv.core.finite.NonFiniteError` naming the file and the counts; ``fix_nonfinite=True`` replaces each
by the mean of its finite neighbours (:func:`torchenv.core.finite.fix_nonfinite`; longitude wraps in an equirect
map, each cube face on its own) and reports how many with a :class:`FixedNonFiniteWarning`.

Writes go through :mod:`torchenv._files` like every file of the package; a set of cube faces is one
all-or-nothing set.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Callable

import torch
from torch import Tensor

from torchenv._files import PathLike
from torchenv.core.finite import NonFiniteError, count_nonfinite, describe, fix_nonfinite
from torchenv.core.geometry import FACE_NAMES
from torchenv.core.procedural import DEFAULT_ENV
from torchenv.io.images import (
    _check_float,
    _encode,
    _publish_encoded,
    _read_strips,
    read_image,
    verify_image,
    write_image,
)

__all__ = [
    "CUBE_LAYOUTS",
    "DEFAULT_ENV",
    "layout_grid",
    "read_equirect",
    "write_equirect",
    "read_cube",
    "write_cube",
    "read_env",
    "load_env",
    "peek_env",
    "env_files",
    "cube_files",
    "verify_map",
    "FixedNonFiniteWarning",
    "MAP_FORMATS",
    "AmbiguousFormatError",
    "guess_format",
    "peek_map",
    "read_map",
    "write_map",
    "map_files",
]


# Layout -> (tile columns, tile rows, (row, column) of each GL face, faces stored rotated by 180 degrees).
_GRIDS: dict[str, tuple[int, int, tuple[tuple[int, int], ...], tuple[int, ...]]] = {
    "hcross": (4, 3, ((1, 2), (1, 0), (0, 1), (2, 1), (1, 1), (1, 3)), ()),
    "vcross": (3, 4, ((1, 2), (1, 0), (0, 1), (2, 1), (1, 1), (3, 1)), (5,)),
    "strip-h": (6, 1, tuple((0, i) for i in range(6)), ()),
    "strip-v": (1, 6, tuple((i, 0) for i in range(6)), ()),
    "3x2": (3, 2, ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)), ()),
}
CUBE_LAYOUTS: tuple[str, ...] = (*_GRIDS, "faces")
_FACE_FILE = re.compile(r"^(?P<stem>.*)_(?:px|nx|py|ny|pz|nz)(?P<ext>\.[^.]+)$")
_ASPECTS = "4:3 (hcross), 3:4 (vcross), 6:1 (strip-h), 1:6 (strip-v), 3:2 (3x2); 2:1 is an equirect map"


def layout_grid(layout: str) -> tuple[int, int]:
    """``(columns, rows)`` of face tiles in a packed cube ``layout``; ``(1, 1)`` for one file of ``'faces'``."""
    _check_layout(layout)
    return (1, 1) if layout == "faces" else _GRIDS[layout][:2]


class FixedNonFiniteWarning(UserWarning):
    """A map reader with ``fix_nonfinite=True`` replaced NaN/inf values: ``path``, ``nan``, ``inf`` say how many."""

    def __init__(self, message: str, path: str = "", nan: int = 0, inf: int = 0) -> None:
        super().__init__(message)
        self.path, self.nan, self.inf = path, nan, inf

    @property
    def count(self) -> int:
        """Values replaced (``nan + inf``; a texel counts once per non-finite channel)."""
        return self.nan + self.inf


def _finite_map(x: Tensor, name: str, fix: bool, wrap: bool | None = None) -> Tensor:
    """Check a map ``(1, C, H, 2H)`` or ``(1, 6, C, S, S)`` read from ``name``; fix it or raise (module docstring).

    ``wrap``: whether columns wrap when fixing (default: an equirect map's do, a cube face's do not)."""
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
    fixed, _ = fix_nonfinite(x, wrap=not cube if wrap is None else wrap)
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
        _publish_encoded([(name, arr, dt)], overwrite)
        return
    _publish_encoded([(f, *_encode(f, img, srgb, dtype)) for f, img in zip(files, cube, strict=True)], overwrite)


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
    _, h, w = _read_strips(name)  # the header only
    return w, h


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


def verify_map(path: PathLike, kind: str, size: int, *, layout: str | None = None) -> str | None:
    """Why the map files at ``path`` are not a complete ``kind`` map (``'equirect'`` of height ``size``,
    ``'cube'`` of face ``size`` in ``layout``, or another of :data:`MAP_FORMATS` of size ``size``), or ``None``:
    every file as :func:`torchenv.io.images.verify_image` verifies it, at the planned size."""
    if kind == "equirect":
        return verify_image(path, (2 * size, size))
    if kind != "cube":
        h, w = _projection(kind).shape(size)
        return verify_image(path, (w, h))
    layout = layout or "hcross"
    cols, rows = layout_grid(layout)
    for f in cube_files(path, layout):
        why = verify_image(f, (cols * size, rows * size))
        if why is not None:
            return why
    return None


# --------------------------------------------------------------------------------------- the other formats

#: Every map format a file may hold: equirect, cube (any layout of :data:`CUBE_LAYOUTS`), and the formats of
#: :mod:`torchenv.core.projection` (plain images: ``S x S``, or ``2S x S`` for ``dual-paraboloid``).
MAP_FORMATS: tuple[str, ...] = ("equirect", "cube", "angular", "mirrorball", "octahedral", "equal-area",
                                "dual-paraboloid")
_SQUARE_FORMATS = ("angular", "mirrorball", "octahedral", "equal-area")
# File-name words that name a format (the stem lowercased, split at anything but letters and digits), and
# compound names matched with the separators removed ("mirror_ball", "equal-area").
_NAME_WORDS = {
    "angular": ("angular", "probe", "lightprobe", "angmap"),
    "mirrorball": ("ball", "mirrorball", "chromeball", "mirror", "chrome"),
    "octahedral": ("oct", "octa", "octahedral", "octahedron"),
    "equal-area": ("equalarea",),
    "dual-paraboloid": ("dp", "paraboloid", "dualparaboloid", "parabolic"),
}
_NAME_COMPOUNDS = {"mirrorball": "mirrorball", "chromeball": "mirrorball", "lightprobe": "angular",
                   "equalarea": "equal-area", "dualparaboloid": "dual-paraboloid"}
_HINTS = "*_angular / *_probe, *_ball / *_mirrorball, *_oct / *_octahedral, *_equalarea / *_equal-area"


class AmbiguousFormatError(ValueError):
    """A map whose format its shape and name do not tell (a square image with no format word in its name)."""


def _projection(fmt: str):
    from torchenv.core.projection import get_projection

    if fmt not in MAP_FORMATS or fmt in ("equirect", "cube"):
        raise ValueError(f"unknown map format {fmt!r}; use one of {', '.join(MAP_FORMATS)}")
    return get_projection(fmt)


def _name_formats(name: str) -> set[str]:
    stem = os.path.basename(name).split(".")[0].lower()
    words = set(re.split(r"[^a-z0-9]+", stem))
    joined = re.sub(r"[^a-z0-9]+", "", stem)
    found = {fmt for fmt, ws in _NAME_WORDS.items() if words & set(ws)}
    found |= {fmt for word, fmt in _NAME_COMPOUNDS.items() if word in joined}
    return found


def _shape_text(fmt: str) -> str:
    return {"equirect": "2H x H (width twice the height)", "dual-paraboloid": "2S x S (two S x S halves side by "
            "side)"}.get(fmt, "S x S (square)")


def guess_format(path: PathLike, width: int, height: int) -> str:
    """The format of a ``width x height`` image named ``path``, from its shape and name where they tell.

    * a ``{face}`` or ``*_px.*`` path: ``'cube'`` (face files);
    * 2:1: ``'equirect'``, or ``'dual-paraboloid'`` when the name says so (a word ``dp``, ``paraboloid``,
      ``dualparaboloid``, ``parabolic``);
    * the cube layouts' aspects (4:3, 3:4, 6:1, 1:6, 3:2): ``'cube'``;
    * square: the one square format the name names: ``angular`` (words ``angular``, ``probe``,
      ``lightprobe``, ``angmap``), ``mirrorball`` (``ball``, ``mirrorball``, ``chromeball``, ``mirror``,
      ``chrome``; also ``mirror_ball``), ``octahedral`` (``oct``, ``octa``, ``octahedral``, ``octahedron``),
      ``equal-area`` (``equalarea``, also ``equal-area`` / ``equal_area``). Words are the file name's parts
      between non-alphanumeric characters, case ignored (``grace_probe.hdr``, ``studio-ball.exr``).

    Raises:
        AmbiguousFormatError: a square image whose name names no square format, or several.
        ValueError: a shape no format has.

    Example:
        >>> guess_format("grace_probe.hdr", 1000, 1000), guess_format("sky.exr", 64, 32)
        ('angular', 'equirect')
        >>> guess_format("sky_dp.exr", 64, 32)
        'dual-paraboloid'
    """
    name = os.fspath(path)
    if _face_template(name) is not None:
        return "cube"
    named = _name_formats(name)
    if width == 2 * height and height > 0:
        return "dual-paraboloid" if "dual-paraboloid" in named else "equirect"
    if width == height and height > 0:
        square = sorted(named & set(_SQUARE_FORMATS))
        if len(square) == 1:
            return square[0]
        why = f"its name names {' and '.join(square)}" if square else "its name names none of them"
        raise AmbiguousFormatError(
            f"{name!r} is a square image ({width}x{height}): an angular, mirrorball, octahedral or equal-area map, "
            f"and {why}; say which with --from (or name the file {_HINTS})")
    _detect_layout(width, height, name)  # a cube layout, or the error naming the accepted aspects
    return "cube"


def peek_map(path: PathLike, *, fmt: str | None = None, layout: str | None = None) -> tuple[str, int]:
    """What :func:`read_map` would read, from the file header only: ``(format, size)``.

    ``size`` is the height of an equirect map, the face size of a cube map, the side ``S`` of a square format
    (of each half of a dual paraboloid). ``fmt`` None: :func:`guess_format` (``layout`` as in :func:`peek_env`).

    Raises:
        AmbiguousFormatError: the format cannot be told. ValueError: a shape that is not ``fmt``'s (naming
        the expected shape), an unknown format. OSError: an unreadable file.
    """
    name = os.fspath(path)
    template = _face_template(name)
    if fmt is None:
        if layout == "equirect":
            return peek_env(name, layout="equirect")
        if layout is not None or template is not None:
            return peek_env(name, layout=layout)
        fmt = guess_format(name, *_header_size(name))
    if fmt == "equirect":
        return peek_env(name, layout="equirect")
    if fmt == "cube":
        if layout == "equirect":
            raise ValueError("layout 'equirect' is not a cube layout")
        if layout is None and template is None:  # a 2:1 image is no cube map when one is asked for
            layout = _detect_layout(*_header_size(name), name)
        return peek_env(name, layout=layout)
    w, h = _header_size(name)
    proj = _projection(fmt)
    if h < 1 or w != proj.tiles * h:
        article = "an" if fmt[0] in "aeio" else "a"
        raise ValueError(f"{name!r} is {w}x{h}; {article} {fmt} map must be {_shape_text(fmt)}")
    return fmt, h


def read_map(path: PathLike, fmt: str | None = None, *, layout: str | None = None, srgb: bool = False,
             fix_nonfinite: bool = False, valid: Tensor | None = None) -> tuple[str, Tensor]:
    """Read a map of any of :data:`MAP_FORMATS`, checked for NaN/inf once: ``(format, map)``.

    Equirect and cube maps as :func:`read_env` (``(1, C, H, 2H)``, ``(1, 6, C, S, S)``); the other formats are
    plain images, ``(1, C, S, S)`` (``(1, C, S, 2S)`` for ``dual-paraboloid``). ``fmt`` None: guessed from the
    shape and the name (:func:`guess_format`).

    Args:
        path: the file (face files as for :func:`read_cube`).
        fmt: one of :data:`MAP_FORMATS`, or None.
        layout, srgb, fix_nonfinite: as for :func:`read_env` (a square format's columns do not wrap).
        valid: for the formats of :mod:`torchenv.core.projection`, bool ``(h, w)``: the texels a lookup may
            read (the format's region, a mask). The others are never read, so they are set to 0 and not
            checked: a photo's NaN corners outside its ball are no error.

    Raises:
        AmbiguousFormatError, ValueError: as :func:`peek_map`. NonFiniteError: NaN/inf values that are read,
        and ``fix_nonfinite`` is False.

    Example:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "studio_ball.exr")
        >>> write_map(path, "mirrorball", torch.ones(1, 3, 8, 8))
        >>> fmt, ball = read_map(path)
        >>> fmt, tuple(ball.shape)
        ('mirrorball', (1, 3, 8, 8))
    """
    name = os.fspath(path)
    fmt, _ = peek_map(name, fmt=fmt, layout=layout)
    if fmt == "equirect":
        return read_env(name, layout="equirect", srgb=srgb, fix_nonfinite=fix_nonfinite)
    if fmt == "cube":
        return "cube", read_cube(name, layout=layout, srgb=srgb, fix_nonfinite=fix_nonfinite)
    img = read_image(name, srgb=srgb)[None]
    if valid is not None:
        if tuple(valid.shape) != tuple(img.shape[-2:]):
            raise ValueError(f"valid must be ({img.shape[-2]}, {img.shape[-1]}) for {name!r}, got "
                             f"{tuple(valid.shape)}")
        img = torch.where(valid, img, torch.zeros_like(img))
    return fmt, _finite_map(img, name, fix_nonfinite, wrap=False)


def write_map(path: PathLike, fmt: str, tex: Tensor, *, layout: str = "hcross", overwrite: bool = False,
              srgb: bool = False, dtype: str | None = None) -> None:
    """Write a map of any of :data:`MAP_FORMATS`: :func:`write_equirect`, :func:`write_cube` (``layout``), or
    one image ``(1, C, h, w)`` / ``(C, h, w)`` of the format's shape. Other arguments as :func:`write_image`."""
    if fmt == "equirect":
        return write_equirect(path, tex, overwrite=overwrite, srgb=srgb, dtype=dtype)
    if fmt == "cube":
        return write_cube(path, tex, layout=layout, overwrite=overwrite, srgb=srgb, dtype=dtype)
    proj = _projection(fmt)
    shape = tuple(_check_float(tex, f"{fmt} map", "(1, C, h, w)").shape)
    if len(shape) not in (3, 4) or (len(shape) == 4 and shape[0] != 1):
        raise ValueError(f"a {fmt} map must have shape (1, C, h, w) or (C, h, w), got {shape}")
    proj.size_of(shape[-2], shape[-1])
    write_image(path, tex.reshape(shape[-3:]), overwrite=overwrite, srgb=srgb, dtype=dtype)


def map_files(path: PathLike, fmt: str, layout: str = "hcross") -> list[str]:
    """The files :func:`write_map` writes for ``path``: six face files for a cube in ``'faces'``, else one."""
    return cube_files(path, layout) if fmt == "cube" else [os.fspath(path)]
