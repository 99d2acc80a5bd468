"""Triangle meshes: loading, normals, and the few built-in meshes the demos use.

A :class:`Mesh` is ``vertices (V, 3)`` float32 and ``faces (F, 3)`` int64 (counter-clockwise = outward). World
convention: right-handed, +Y up. The built-in horse (``scripts/make_horse.py``) stands on ``y = 0`` facing +Z,
about 2 units long.

Zero-area triangles are kept by :class:`Mesh` but never give NaN: their face normal is the zero vector, they
add nothing to vertex normals, and :func:`torchenv.render.raster.rasterize` ignores them. :func:`load_mesh` drops
them (with a warning giving their count) so loaded meshes are clean.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from torchenv.core.geometry import normalize

__all__ = [
    "Mesh",
    "load_mesh",
    "face_normals",
    "vertex_normals",
    "flat_shaded",
    "default_horse",
    "make_sphere",
    "make_cube",
    "normalize_mesh",
]

_HORSE_PATHS = (
    Path(__file__).resolve().parent / "data" / "horse.ply",  # installed package
    Path(__file__).resolve().parents[2] / "models" / "horse.ply",  # source checkout
)


@dataclass
class Mesh:
    """A triangle mesh.

    Attributes:
        vertices: ``(V, 3)`` floating positions (float32 from the loaders).
        faces: ``(F, 3)`` int64 vertex indices, counter-clockwise seen from outside.

    Raises:
        ValueError: wrong shapes or dtypes, or face indices outside ``[0, V)``.
    """

    vertices: Tensor
    faces: Tensor

    def __post_init__(self) -> None:
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[-1] != 3 or not v.is_floating_point():
            raise ValueError(f"vertices must be a floating (V, 3) tensor, got {tuple(v.shape)} {v.dtype}")
        if f.ndim != 2 or f.shape[-1] != 3 or f.dtype != torch.int64:
            raise ValueError(f"faces must be an int64 (F, 3) tensor, got {tuple(f.shape)} {f.dtype}")
        if f.numel() and (int(f.min()) < 0 or int(f.max()) >= v.shape[0]):
            raise ValueError(
                f"face indices must lie in [0, {v.shape[0]}), got [{int(f.min())}, {int(f.max())}]"
            )

    def to(self, device: torch.device | str) -> Mesh:
        return Mesh(self.vertices.to(device), self.faces.to(device))


def _trimesh():
    """trimesh, which parses the mesh formats (the ``app`` extra); imported on first use, so that the rasterizer
    and the shading run without it."""
    try:
        import trimesh
    except ImportError as e:
        raise ModuleNotFoundError('loading or making meshes needs trimesh, which comes with the app extra: '
                                  'pip install "torchenv[app]"', name="trimesh") from e
    return trimesh


def load_mesh(path: str | Path) -> Mesh:
    """Load a triangle mesh (OBJ, PLY, glTF/GLB, STL, ... anything trimesh reads) as one :class:`Mesh`.

    Scenes are flattened into one mesh; vertices are not merged or reordered. Zero-area triangles are dropped
    with a warning giving their count.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file does not load as a mesh, has non-finite vertices or has no non-degenerate face.
    """
    trimesh = _trimesh()

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        tm = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds (KeyError, struct.error, ...) for broken files
        raise ValueError(f"could not load a mesh from {path}: {e}") from e
    faces = getattr(tm, "faces", None)
    if not isinstance(tm, trimesh.Trimesh) or faces is None or len(faces) == 0:
        raise ValueError(f"{path} holds no triangles")
    mesh = Mesh(
        torch.as_tensor(tm.vertices, dtype=torch.float32).contiguous(),
        torch.as_tensor(faces, dtype=torch.int64).contiguous(),
    )
    if not torch.isfinite(mesh.vertices).all():
        raise ValueError(f"{path} has non-finite vertex coordinates")
    area2 = _cross(mesh.vertices.double(), mesh.faces).norm(dim=-1)
    keep = area2 > 0
    if not keep.all():
        n = int((~keep).sum())
        if n == len(keep):
            raise ValueError(f"{path}: all {n} triangles have zero area")
        warnings.warn(f"{path}: dropped {n} zero-area triangle(s) of {len(keep)}", stacklevel=2)
        mesh = Mesh(mesh.vertices, mesh.faces[keep])
    return mesh


def _cross(v: Tensor, f: Tensor) -> Tensor:
    """``(F, 3)`` ``(v1 - v0) x (v2 - v0)``: twice the area times the unit normal."""
    p0, p1, p2 = v[f].unbind(-2)
    return torch.linalg.cross(p1 - p0, p2 - p0)


def face_normals(mesh: Mesh) -> Tensor:
    """Unit outward normals ``(F, 3)`` (right-hand rule on the face order); zero for zero-area faces."""
    c = _cross(mesh.vertices, mesh.faces)
    return normalize(c)[0].to(c.dtype)


def vertex_normals(mesh: Mesh) -> Tensor:
    """Smooth unit normals ``(V, 3)``: the area-weighted mean of the adjacent face normals.

    Vertices used by no face (or only by zero-area faces) get the zero vector.
    """
    c = _cross(mesh.vertices, mesh.faces)  # length = 2 * area: area weighting for free
    acc = torch.zeros_like(mesh.vertices)
    acc.index_add_(0, mesh.faces.reshape(-1), c.repeat_interleave(3, dim=0))
    return normalize(acc)[0].to(acc.dtype)


def flat_shaded(mesh: Mesh) -> Mesh:
    """The same surface with unshared vertices ``(3F, 3)``, so its :func:`vertex_normals` are flat."""
    f = mesh.faces.shape[0]
    faces = torch.arange(3 * f, device=mesh.faces.device).reshape(f, 3)
    return Mesh(mesh.vertices[mesh.faces].reshape(-1, 3), faces)


def default_horse() -> Mesh:
    """The project's horse: ~5k triangles, closed, standing on ``y = 0``, facing +Z, about 2 units long.

    Looked up in ``torchenv/render/data`` (installed package) first, then ``models/`` of a source checkout.

    Raises:
        FileNotFoundError: neither file exists (regenerate with ``python scripts/make_horse.py``).
    """
    for p in _HORSE_PATHS:
        if p.is_file():
            return load_mesh(p)
    raise FileNotFoundError(f"horse model not found in {[str(p) for p in _HORSE_PATHS]}")


def make_sphere(subdivisions: int = 3, radius: float = 1.0) -> Mesh:
    """Icosphere centred on the origin: ``20 * 4**subdivisions`` faces, vertices exactly on the sphere."""
    trimesh = _trimesh()

    if subdivisions < 0:
        raise ValueError(f"subdivisions must be >= 0, got {subdivisions}")
    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(
        torch.as_tensor(tm.vertices, dtype=torch.float32), torch.as_tensor(tm.faces, dtype=torch.int64)
    )


def make_cube(size: float = 2.0) -> Mesh:
    """Axis-aligned cube of edge ``size`` centred on the origin: 8 vertices, 12 outward faces."""
    trimesh = _trimesh()

    tm = trimesh.creation.box(extents=(size, size, size))
    return Mesh(
        torch.as_tensor(tm.vertices, dtype=torch.float32), torch.as_tensor(tm.faces, dtype=torch.int64)
    )


def normalize_mesh(mesh: Mesh, radius: float = 1.0) -> Mesh:
    """Centre the bounding box on the origin and scale so the farthest vertex is at distance ``radius``.

    Raises:
        ValueError: the mesh has no vertices or all vertices coincide.
    """
    v = mesh.vertices
    if v.shape[0] == 0:
        raise ValueError("cannot normalise a mesh without vertices")
    centre = (v.amin(0) + v.amax(0)) / 2
    r = (v - centre).norm(dim=-1).max()
    if not r > 0:
        raise ValueError("cannot normalise a mesh whose vertices all coincide")
    return Mesh((v - centre) * (radius / r), mesh.faces)
