r"""Other tools' frames: a map rotated and flipped so that it renders in Blender, Mitsuba 3, pbrt-v4, Unity, Unreal,
three.js or an OpenGL cube map as it renders here.

**What a frame is.** A tool has a world (its up axis, its handedness) and, for each map format it reads, a lookup
formula from its world directions to texels. torchenv pairs each tool's world with ours by the axis conversion
its usual exchange format applies (one signed permutation ``M``, ``d_tool = M d``; see :data:`FRAMES`). For a
format, ``A`` says which tool-world direction a texel stands for, given the direction torchenv's own lookup gives
that texel: ``d_tool(texel) = A d_torchenv(texel)``. A map ``L`` converted for the tool must give, along every
world direction ``d``, what ``L`` gives here: its texel ``p`` holds ``L(Q d_torchenv(p))`` with
``Q = M^T A``. Converting from tool ``S`` to tool ``D`` reads the source along ``Q_S^T Q_D d_torchenv(p)``.

**Exact or resampled.** Every ``Q`` here is a signed permutation of the axes. Where it maps texel centres onto
texel centres (always on cube maps; on equirect maps where it keeps the vertical axis: a longitude roll by a
multiple of ``W / 4`` (H even) or a mirror) the conversion is a gather of texels, bit for bit. Otherwise (a
Z-up frame on an equirect map, a turned mirror ball, any turn of a disc format) each texel is the bilinear
lookup (:func:`~torchenv.core.projection.projection_sample`) along its rotated direction, and texels outside a
disc format's region are 0, as :func:`~torchenv.core.projection.convert` writes them.

Mitsuba's rows are not torchenv's: its ``envmap`` reads row ``i`` at colatitude ``pi i / (H - 1)`` (the first
and last rows on the poles), ours at ``pi (i + 1/2) / H``. Its maps are resampled in rows, linearly, exactly as
its lookup interpolates (``eval_spectrum``) and as ours does (crossing the pole); columns stay a permutation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from torchenv._runtime import constant_cache
from torchenv.core._checks import check_cube, check_float, compute_dtype
from torchenv.core.geometry import cube_dirs, dir_to_cube
from torchenv.core.projection import PROJECTIONS, projection_sample

__all__ = ["Frame", "Lookup", "FRAMES", "FRAME_NAMES", "frame_matrix", "frame_rotation", "convert_frame",
           "ConvertFrame"]

Matrix = tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, int, int]]


def _axes(x: str, y: str, z: str) -> Matrix:
    """The signed permutation whose output components are the named input components: ``_axes("x", "-z", "y")``
    maps ``(x, y, z)`` to ``(x, -z, y)``."""
    rows = []
    for spec in (x, y, z):
        row = [0, 0, 0]
        row["xyz".index(spec[-1])] = -1 if spec[0] == "-" else 1
        rows.append(tuple(row))
    return tuple(rows)  # type: ignore[return-value]


_I = _axes("x", "y", "z")


@dataclass(frozen=True)
class Lookup:
    """How a tool reads one format: ``texel`` is ``A`` (``d_tool(texel) = A d_torchenv(texel)``); ``rows`` is
    ``"centres"`` (row ``i`` at ``v = (i + 1/2) / H``, as ours) or ``"poles"`` (Mitsuba: ``v = i / (H - 1)``)."""

    texel: Matrix
    source: str
    rows: str = "centres"


@dataclass(frozen=True)
class Frame:
    """One tool: ``world`` is ``M`` (``d_tool = M d``) and the formats it reads, by projection name."""

    name: str
    world: Matrix
    world_source: str
    lookups: dict[str, Lookup] = field(default_factory=dict)


_CUBE = "cube"

#: Every tool's frame. The derivations (each tool's lookup formula rewritten in torchenv's texel directions) are
#: in ``docs/conventions.md`` ("Other tools' frames"); the citations are the tools' sources.
FRAMES: dict[str, Frame] = {f.name: f for f in (
    Frame("torchenv", _I, "torchenv's world (+Y up, right-handed)",
          {name: Lookup(_I, "docs/conventions.md") for name in (*PROJECTIONS, _CUBE)}),
    # Blender's glTF exporter writes (x, z, -y) of Blender's Z-up coordinates (io_scene_gltf2,
    # convert_swizzle_location): Blender's world is (x, -z, y) of ours.
    Frame("blender", _axes("x", "-z", "y"), "Blender Z-up -> Y-up as its glTF exporter (x_b, y_b, z_b) = (x, -z, y)", {
        # Cycles: u = (atan2(y, x) - pi) / -2pi, v = 1 - acos(z) / pi with v up (Blender images are bottom-up),
        # of the normalised world direction (svm/image.h: svm_node_tex_environment).
        "equirect": Lookup(_axes("-x", "z", "y"), "blender/blender 10d8c389b396 intern/cycles/kernel/camera/"
                           "projection.h: direction_to_equirectangular; kernel/svm/image.h: "
                           "svm_node_tex_environment"),
        # Cycles: the ball seen from -Y_b along +Y_b, u right = +X_b, v up = +Z_b; the centre reflects -Y_b.
        "mirrorball": Lookup(_axes("-z", "-x", "y"), "blender/blender 10d8c389b396 intern/cycles/kernel/camera/"
                             "projection.h: direction_to_mirrorball"),
    }),
    # Mitsuba 3 is +Y up and right-handed, as torchenv: no world conversion.
    Frame("mitsuba", _I, "Mitsuba 3's world is torchenv's (+Y up, right-handed); envmap to_world = identity", {
        # envmap: u = atan2(x, -z) / 2pi, v = acos(y) / pi; columns at (j + 1/2) / W, rows at i / (H - 1).
        "equirect": Lookup(_axes("z", "y", "-x"), "mitsuba-renderer/mitsuba3 0179ad9f28b5 src/emitters/envmap.cpp: "
                           "direction_to_uv, eval_spectrum", rows="poles"),
    }),
    # pbrt-v4 scenes are usually Z-up (written from Blender's coordinates): Blender's conversion.
    Frame("pbrt", _axes("x", "-z", "y"), "pbrt-v4 Z-up as Blender's coordinates (x_p, y_p, z_p) = (x, -z, y); "
          "renderFromLight = identity", {
        # ImageInfiniteLight: uv = EqualAreaSphereToSquare(wLight), the image's row 0 at v = 0: projection.py's
        # equal-area square is this mapping in that frame.
        "equal-area": Lookup(_axes("x", "-z", "y"), "mmp/pbrt-v4 8d7bcfa28a4c src/pbrt/lights.h: "
                             "ImageInfiniteLight::Le, ImageLe (LookupNearestChannel, WrapMode::OctahedralSphere)"),
    }),
    # UnityGLTF and glTFast flip X between glTF (right-handed, Y up) and Unity (left-handed, Y up, +Z forward).
    Frame("unity", _axes("-x", "y", "z"), "Unity left-handed Y-up as its glTF importers (x_u, y_u, z_u) = (-x, y, z)", {
        # Skybox/Panoramic: u = 0.5 - atan2(z, x) / 2pi, v = 1 - acos(y) / pi with v up.
        "equirect": Lookup(_axes("-x", "y", "z"), "Unity built-in shaders DefaultResourcesExtra/"
                           "Skybox-Panoramic.shader: ToRadialCoords"),
        # Cubemaps are sampled with the world direction, faces in the GL/D3D table.
        _CUBE: Lookup(_I, "Unity texCUBE(world direction); faces +X, -X, +Y, -Y, +Z, -Z in the GL/D3D table"),
    }),
    # Unreal's glTF importer and exporter swap Y and Z (ConvertVec3: {X, Z, Y}; centimetres do not matter here).
    Frame("unreal", _axes("x", "z", "y"),
          "Unreal left-handed Z-up as its glTF importer (x_ue, y_ue, z_ue) = (x, z, y)", {
        # Long-lat import to a TextureCube (TextureCompressorModule): the texel of cube direction g reads
        # DirectionToLongLat((g_x, g_z, g_y)), U = (1 + atan2(X, -Z) / pi) / 2, V = acos(Y) / pi.
        "equirect": Lookup(_axes("-z", "x", "y"), "Unreal Engine TextureCompressorModule.cpp: DirectionToLongLat, "
                           "TransformSideToWorldSpace (not public; as copied in the TiX engine's "
                           "ResTextureHelper.cpp)"),
        _CUBE: Lookup(_I, "Unreal TextureCube sampled with the world direction, faces in the D3D table"),
    }),
    # three.js is +Y up and right-handed, as torchenv.
    Frame("threejs", _I, "three.js's world is torchenv's (+Y up, right-handed); backgroundRotation = identity", {
        # equirectUv: u = atan(z, x) / 2pi + 0.5, v = asin(y) / pi + 0.5 (flipY: the image's top row at v = 1).
        "equirect": Lookup(_axes("-x", "y", "-z"), "mrdoob/three.js 5efc949d5d95 src/renderers/shaders/ShaderChunk/"
                           "common.glsl.js: equirectUv"),
        # A CubeTexture is sampled along (-x, y, z) (flipEnvMap = -1 for cube textures that are not render targets).
        _CUBE: Lookup(_axes("-x", "y", "z"), "mrdoob/three.js src/renderers/webgl/WebGLBackground.js: flipEnvMap; "
                      "ShaderLib/backgroundCube.glsl.js"),
    }),
    # OpenGL's cube map is torchenv's cube convention (the GL specification's face table).
    Frame("opengl", _I, "OpenGL cube maps in torchenv's world (torchenv's cube convention is the GL table)", {
        _CUBE: Lookup(_I, "OpenGL 4.6 specification, section 8.13 (cube map texture selection, table 8.19)"),
    }),
)}

#: The frame names, in :data:`FRAMES` order.
FRAME_NAMES: tuple[str, ...] = tuple(FRAMES)


def _frame(name: object) -> Frame:
    if not isinstance(name, str) or name not in FRAMES:
        raise ValueError(f"unknown frame {name!r}: expected one of {', '.join(map(repr, FRAME_NAMES))}")
    return FRAMES[name]


def _lookup(frame: Frame, projection: str) -> Lookup:
    if projection not in frame.lookups:
        reads = ", ".join(map(repr, frame.lookups))
        raise ValueError(f"frame {frame.name!r} defines no {projection!r} maps: it reads {reads}")
    return frame.lookups[projection]


def _projection_name(projection: object) -> str:
    if projection == _CUBE or (isinstance(projection, str) and projection in PROJECTIONS):
        return projection  # type: ignore[return-value]
    names = ", ".join(map(repr, (*PROJECTIONS, _CUBE)))
    raise ValueError(f"unknown projection {projection!r}: expected one of {names}")


def _mat(m: Matrix) -> Tensor:
    return torch.tensor(m, dtype=torch.float64)


def frame_matrix(frame: str, projection: str = "equirect") -> Tensor:
    r"""``Q = M^T A`` ``(3, 3)`` float64 of a tool's frame for one format: a map for the tool holds, at texel ``p``,
    the torchenv map's value along ``Q d(p)`` (``d(p)``: torchenv's direction of the texel).

    Raises:
        ValueError: an unknown frame or projection, or a format the tool does not read.

    Example:
        >>> frame_matrix("threejs")  # a half turn about +Y: longitude 0 is the middle column
        tensor([[-1.,  0.,  0.],
                [ 0.,  1.,  0.],
                [ 0.,  0., -1.]], dtype=torch.float64)
    """
    f = _frame(frame)
    lk = _lookup(f, _projection_name(projection))
    return _mat(f.world).T @ _mat(lk.texel)


def frame_rotation(frame_from: str, frame_to: str, projection: str = "equirect") -> Tensor:
    r"""``R = Q_from^T Q_to`` ``(3, 3)`` float64: the map converted from ``frame_from`` to ``frame_to`` holds, at texel
    ``p``, the source map's torchenv lookup along ``R d(p)`` (before Mitsuba's row grid, if either is Mitsuba).

    Example:
        >>> frame_rotation("blender", "threejs")  # Blender's and three.js's equirect maps are the same image
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]], dtype=torch.float64)
    """
    return frame_matrix(frame_from, projection).T @ frame_matrix(frame_to, projection)


# ------------------------------------------------------------------------------------------- permutations


@constant_cache(32)
def _cube_index(size: int, rot: tuple) -> Tensor:
    """``(6 S S,)`` long: the flat source texel of each output texel (a signed permutation is always exact)."""
    d = cube_dirs(size, dtype=torch.float64) @ torch.tensor(rot, dtype=torch.float64).T
    face, st = dir_to_cube(d)
    j, i = st[..., 0] * size - 0.5, st[..., 1] * size - 0.5
    ji, ii = j.round(), i.round()
    if float((j - ji).abs().max()) > 1e-6 or float((i - ii).abs().max()) > 1e-6:
        raise AssertionError("a signed permutation must map cube texel centres onto texel centres")
    return (face * size * size + ii.long() * size + ji.long()).reshape(-1)


@constant_cache(32)
def _texel_index(name: str, size: int, rot: tuple) -> Tensor | None:
    """``(h w,)`` long: the flat source texel of each output texel where ``rot`` maps the format's texel centres
    onto texel centres one to one; ``None`` where it does not (the map is then resampled)."""
    proj = PROJECTIONS[name]
    if proj.disc:  # the rim texels' centres lie outside the disc: no direction names them
        return None
    h, w = proj.shape(size)
    d = proj.texel_dirs(size) @ torch.tensor(rot, dtype=torch.float64).T
    uv = proj.dir_to_uv(d)
    j, i = uv[..., 0] * w - 0.5, uv[..., 1] * h - 0.5
    ji, ii = j.round(), i.round()
    if float((j - ji).abs().max()) > 1e-6 or float((i - ii).abs().max()) > 1e-6:
        return None
    idx = (ii.long().clamp(0, h - 1) * w + ji.long().remainder(w)).reshape(-1)
    if torch.unique(idx).numel() != h * w:
        return None
    return idx


def _key(rot: Tensor) -> tuple:
    return tuple(tuple(int(round(float(v))) for v in row) for row in rot)


def _rotate(tex: Tensor, name: str, rot: Tensor) -> Tensor:
    """The map read along ``rot d(p)`` at each texel ``p``: a gather where exact, else bilinear."""
    if name == _CUBE:
        b, c, s = tex.shape[0], tex.shape[2], tex.shape[-1]
        idx = _cube_index(s, _key(rot)).to(tex.device)
        flat = tex.transpose(1, 2).reshape(b, c, -1)
        return flat[:, :, idx].reshape(b, c, 6, s, s).transpose(1, 2).contiguous()
    b, c = tex.shape[:2]
    proj = PROJECTIONS[name]
    size = proj.size_of(tex.shape[-2], tex.shape[-1])
    idx = _texel_index(name, size, _key(rot))
    if idx is not None:
        return tex.reshape(b, c, -1)[:, :, idx.to(tex.device)].reshape(tex.shape)
    dt = compute_dtype(tex)
    d = (proj.texel_dirs(size) @ rot.T).to(device=tex.device, dtype=dt)
    out = projection_sample(tex.to(dt), d.unsqueeze(0), proj, "bilinear")
    if proj.disc:  # outside the region: 0, as convert writes it
        valid = proj.valid_mask(size).to(tex.device)
        out = torch.where(valid, out, torch.zeros_like(out))
    return out.to(tex.dtype)


# ------------------------------------------------------------------------------------------- Mitsuba's rows


def _lerp_rows(x: Tensor, r0: Tensor, r1: Tensor, flip0: Tensor, flip1: Tensor, w: Tensor) -> Tensor:
    """``(1 - w) x[r0] + w x[r1]`` per output row, a row read at longitude + 180 degrees where ``flip``.

    Where ``w`` is 0 or 1 the other row is not read (an inf texel stays where it is, never 0 * inf)."""
    half = x.shape[-1] // 2
    rolled = torch.roll(x, half, dims=-1)
    a = torch.where(flip0.view(-1, 1), rolled[..., r0, :], x[..., r0, :])
    bb = torch.where(flip1.view(-1, 1), rolled[..., r1, :], x[..., r1, :])
    wt = w.view(-1, 1).to(x.dtype)
    mixed = a * (1 - wt) + bb * wt
    return torch.where(wt == 0, a, torch.where(wt == 1, bb, mixed))


@constant_cache(32)
def _to_poles_table(h: int) -> tuple[Tensor, ...]:
    # Mitsuba's row i is at colatitude pi i / (H - 1), our row coordinate y = i H / (H - 1) - 1/2; beyond our
    # first and last rows the lookup crosses the pole (row -1 is row 0 at longitude + 180 degrees).
    y = torch.arange(h, dtype=torch.float64) * (h / (h - 1)) - 0.5
    r0 = y.floor()
    w = y - r0
    r0, r1 = r0.long(), r0.long() + 1
    f0, f1 = r0 < 0, r1 > h - 1
    r0 = torch.where(f0, -1 - r0, r0)
    r1 = torch.where(f1, 2 * h - 1 - r1, r1)
    return r0, r1, f0, f1, w


@constant_cache(32)
def _from_poles_table(h: int) -> tuple[Tensor, ...]:
    # Our row i read by Mitsuba's eval_spectrum: y = v (H - 1), v = (i + 1/2) / H, rows floor(y) and the next
    # (clamped to H - 2, as Mitsuba).
    y = (torch.arange(h, dtype=torch.float64) + 0.5) * ((h - 1) / h)
    r0 = y.floor().clamp(max=h - 2)
    w = y - r0
    no = torch.zeros(h, dtype=torch.bool)
    return r0.long(), r0.long() + 1, no, no, w


def _rows(x: Tensor, table: tuple[Tensor, ...]) -> Tensor:
    r0, r1, f0, f1, w = (t.to(x.device) for t in table)
    dt = compute_dtype(x)
    return _lerp_rows(x.to(dt), r0, r1, f0, f1, w).to(x.dtype)


# ------------------------------------------------------------------------------------------- public API


def _check_map(tex: object, name: str) -> Tensor:
    if name == _CUBE:
        return check_cube(tex, "tex")
    tex = check_float(tex, "tex")
    proj = PROJECTIONS[name]
    if tex.dim() != 4 or tex.shape[1] < 1:
        raise ValueError(f"tex must be a (B, C, h, w) {name!r} map, got shape {tuple(tex.shape)}")
    proj.size_of(tex.shape[-2], tex.shape[-1])
    return tex


def convert_frame(tex: Tensor, frame_from: str, frame_to: str, projection: str = "equirect") -> Tensor:
    r"""Rotate and flip a map from one tool's frame to another's (``"torchenv"`` is ours).

    The map made for ``frame_to`` renders in that tool, along every world direction (paired with ours by the
    tool's axis conversion, :data:`FRAMES`), what the input renders in ``frame_from``. With ``Q`` the tools'
    :func:`frame_matrix`, output texel ``p`` is the input's torchenv lookup along ``Q_from^T Q_to d(p)``:

    * a gather of texels (bit for bit, any dtype, inf and NaN kept) where that maps texel centres onto texel
      centres: every cube-map conversion, and equirect ones that keep the vertical axis (rolls by a multiple
      of ``W / 4`` need ``H`` even);
    * otherwise the bilinear lookup (:func:`~torchenv.core.projection.projection_sample`) along the rotated
      direction, 0 outside a disc format's region;
    * to or from Mitsuba, also resampled in rows (linear, as Mitsuba's lookup; its rows lie at colatitude
      ``pi i / (H - 1)``): exact in columns only, so a round trip through Mitsuba smooths by that much.

    Differentiable w.r.t. ``tex``.

    Args:
        tex: a map of ``projection``: ``(B, C, H, 2H)`` equirect, ``(B, 6, C, S, S)`` cube (GL face order), or any
            format of :data:`~torchenv.core.projection.PROJECTIONS`.
        frame_from, frame_to: names in :data:`FRAME_NAMES`: ``"torchenv"``, ``"blender"``, ``"mitsuba"``,
            ``"pbrt"``, ``"unity"``, ``"unreal"``, ``"threejs"``, ``"opengl"``.
        projection: ``"equirect"`` (default), ``"cube"`` or another format name; both frames must read it
            (Blender: equirect, mirrorball; Mitsuba: equirect; pbrt: equal-area; Unity, Unreal and three.js:
            equirect, cube; OpenGL: cube; torchenv: every format).

    Returns:
        The converted map, of the input's shape and dtype.

    Raises:
        ValueError: an unknown frame or format, a format a frame does not read, a map of the wrong shape for
            the format, or a Mitsuba map under 3 rows (Mitsuba's minimum).

    Example:
        >>> equi = torch.rand(1, 3, 8, 16)
        >>> for_three = convert_frame(equi, "torchenv", "threejs")  # a half turn: columns rolled by W / 2
        >>> torch.equal(for_three, torch.roll(equi, 8, dims=-1))
        True
        >>> torch.equal(convert_frame(for_three, "threejs", "torchenv"), equi)
        True
    """
    src, dst = _frame(frame_from), _frame(frame_to)
    name = _projection_name(projection)
    lk_src, lk_dst = _lookup(src, name), _lookup(dst, name)
    tex = _check_map(tex, name)
    poles = lk_src.rows == "poles" or lk_dst.rows == "poles"
    if poles and tex.shape[-2] < 3:
        raise ValueError(f"a Mitsuba map needs at least 3 rows (its envmap's minimum), got {tex.shape[-2]}")
    if tex.shape[0] == 0 or src is dst:
        return tex.clone()
    x = tex
    if lk_src.rows == "poles":
        x = _rows(x, _from_poles_table(x.shape[-2]))
    rot = frame_rotation(frame_from, frame_to, name)
    if not torch.equal(rot, torch.eye(3, dtype=torch.float64)):
        x = _rotate(x, name, rot)
    if lk_dst.rows == "poles":
        x = _rows(x, _to_poles_table(x.shape[-2]))
    return x.clone() if x is tex else x


class ConvertFrame(nn.Module):
    """Module form of :func:`convert_frame`: ``forward(tex)`` -> the map in ``frame_to``'s frame.

    Example:
        >>> ConvertFrame("torchenv", "unreal", "cube")(torch.rand(1, 6, 3, 4, 4)).shape
        torch.Size([1, 6, 3, 4, 4])
    """

    def __init__(self, frame_from: str, frame_to: str, projection: str = "equirect") -> None:
        super().__init__()
        name = _projection_name(projection)
        _lookup(_frame(frame_from), name)
        _lookup(_frame(frame_to), name)
        self.frame_from, self.frame_to, self.projection = frame_from, frame_to, name

    def forward(self, tex: Tensor) -> Tensor:
        return convert_frame(tex, self.frame_from, self.frame_to, self.projection)

    def extra_repr(self) -> str:
        return f"{self.frame_from!r} -> {self.frame_to!r}, projection={self.projection!r}"
