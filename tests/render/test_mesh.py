"""Tests for torchenv.render.mesh and the committed horse model (scripts/make_horse.py)."""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from torchenv.render.mesh import (
    Mesh,
    default_horse,
    face_normals,
    flat_shaded,
    load_mesh,
    make_cube,
    make_sphere,
    normalize_mesh,
    vertex_normals,
)

ROOT = Path(__file__).resolve().parents[2]
HORSE = ROOT / "models" / "horse.ply"


def _make_horse_module():
    spec = importlib.util.spec_from_file_location("make_horse", ROOT / "scripts" / "make_horse.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --- the committed horse -------------------------------------------------------------------------------


def test_horse_is_closed_outward_manifold():
    m = trimesh.load(HORSE, force="mesh", process=False)
    assert 2000 <= len(m.faces) <= 8000
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0
    assert m.euler_number == 2 and m.body_count == 1  # one closed sphere-like surface
    # Vertex manifold too: the faces around every vertex form a single fan (one cycle of edges).
    link = {}
    for a, b, c in m.faces:
        for v, e in ((a, (b, c)), (b, (c, a)), (c, (a, b))):
            link.setdefault(v, []).append(e)
    for v, edges in link.items():
        nxt = dict(edges)
        assert len(nxt) == len(edges), v
        cur, steps = edges[0][0], 0
        while True:
            cur, steps = nxt[cur], steps + 1
            if cur == edges[0][0]:
                break
        assert steps == len(edges), f"vertex {v} is not manifold"
    assert m.area_faces.min() > 1e-6  # no degenerate triangles


def test_horse_pose_and_size():
    m = trimesh.load(HORSE, force="mesh", process=False)
    lo, hi = m.bounds
    assert abs(lo[1]) < 1e-6  # stands on y = 0
    assert np.allclose((lo[[0, 2]] + hi[[0, 2]]) / 2, 0, atol=1e-6)  # centred in x and z
    assert 1.8 < hi[2] - lo[2] < 2.2  # about 2 units long, along z
    assert hi[0] - lo[0] < 0.5 * (hi[2] - lo[2])
    top = m.vertices[m.vertices[:, 1].argmax()]
    assert top[2] > 0.3  # the ears (highest point) are at the front: the horse faces +Z


def test_horse_has_four_hooves():
    m = trimesh.load(HORSE, force="mesh", process=False)
    for y in (0.03, 0.1):  # cross-sections just above the ground cut through the four hooves only
        loops = m.section(plane_origin=[0, y, 0], plane_normal=[0, 1, 0]).discrete
        assert len(loops) == 4, y
        centres = np.array([loop.mean(0) for loop in loops])
        quadrants = {(int(np.sign(c[0])), int(np.sign(c[2]))) for c in centres}
        assert quadrants == {(-1, -1), (-1, 1), (1, -1), (1, 1)}  # left/right, front/back


def test_horse_builder_is_deterministic_and_matches_committed_file():
    mod = _make_horse_module()
    v1, f1 = mod.build_horse()
    v2, f2 = mod.build_horse()
    assert np.array_equal(v1, v2) and np.array_equal(f1, f2)
    ply = [trimesh.Trimesh(v, f, process=False).export(file_type="ply") for v, f in ((v1, f1), (v2, f2))]
    assert ply[0] == ply[1]  # same bytes
    # The committed file is this builder's output (a tolerance: other CPUs may round differently).
    m = trimesh.load(HORSE, force="mesh", process=False)
    assert np.array_equal(np.asarray(m.faces), f1)
    assert np.allclose(np.asarray(m.vertices), v1, atol=1e-5)
    assert (ROOT / "torchenv" / "render" / "data" / "horse.ply").read_bytes() == HORSE.read_bytes()


def test_default_horse():
    h = default_horse()
    assert h.vertices.dtype == torch.float32 and h.faces.dtype == torch.int64
    assert 2000 <= h.faces.shape[0] <= 8000


# --- loading -------------------------------------------------------------------------------------------


def test_load_roundtrip_formats(tmp_path):
    cube = trimesh.creation.box()
    for ext in ("obj", "ply", "stl", "glb"):
        p = tmp_path / f"cube.{ext}"
        cube.export(p)
        m = load_mesh(p)
        assert m.faces.shape == (12, 3), ext
        assert m.vertices.dtype == torch.float32 and m.faces.dtype == torch.int64
        assert torch.allclose(m.vertices.abs(), torch.full_like(m.vertices, 0.5))


def test_load_missing_file():
    with pytest.raises(OSError, match="nope.ply"):
        load_mesh("/nonexistent/nope.ply")


def test_load_broken_file(tmp_path):
    p = tmp_path / "broken.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nend_header\n\x00\x01")
    with pytest.raises(ValueError, match="broken.ply"):
        load_mesh(p)
    q = tmp_path / "noise.stl"
    q.write_bytes(b"\x07" * 50)
    with pytest.raises(ValueError, match="noise.stl"):
        load_mesh(q)


def test_load_no_faces(tmp_path):
    p = tmp_path / "points.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="points.obj"):
        load_mesh(p)


def test_load_drops_degenerate_triangles(tmp_path):
    p = tmp_path / "degen.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\nf 1 1 3\n")
    with pytest.warns(UserWarning, match="dropped 2 zero-area"):
        m = load_mesh(p)
    assert m.faces.tolist() == [[0, 1, 2]]
    q = tmp_path / "alldegen.obj"
    q.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with warnings.catch_warnings(), pytest.raises(ValueError, match="zero area"):
        warnings.simplefilter("ignore")
        load_mesh(q)


def test_mesh_validation():
    with pytest.raises(ValueError):
        Mesh(torch.zeros(3, 2), torch.zeros(1, 3, dtype=torch.int64))
    with pytest.raises(ValueError):
        Mesh(torch.zeros(3, 3), torch.zeros(1, 3, dtype=torch.int32))
    with pytest.raises(ValueError):
        Mesh(torch.zeros(3, 3), torch.tensor([[0, 1, 3]]))


# --- normals and built-ins -----------------------------------------------------------------------------


def test_cube_normals_outward_and_axis_aligned():
    m = make_cube()
    assert m.vertices.shape == (8, 3) and m.faces.shape == (12, 3)
    n = face_normals(m)
    centroid = m.vertices[m.faces].mean(1)
    assert torch.allclose(n.norm(dim=1), torch.ones(12))
    assert ((n * centroid).sum(1) > 0).all()
    assert torch.allclose(n.abs().max(1).values, torch.ones(12))
    assert torch.allclose(m.vertices.abs(), torch.ones(8, 3))


def test_sphere_vertex_normals_radial():
    m = make_sphere(3)
    assert m.faces.shape == (20 * 4**3, 3)
    assert torch.allclose(m.vertices.norm(dim=1), torch.ones(len(m.vertices)), atol=1e-6)
    n = vertex_normals(m)
    assert torch.allclose(n.norm(dim=1), torch.ones(len(n)), atol=1e-6)
    assert (n * m.vertices).sum(1).min() > 0.999


def test_degenerate_faces_give_zero_normals_not_nan():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 5, 5]])
    f = torch.tensor([[0, 1, 2], [0, 1, 3], [1, 1, 2]])
    m = Mesh(v, f)
    fn = face_normals(m)
    assert torch.isfinite(fn).all()
    assert torch.equal(fn[1:], torch.zeros(2, 3))
    vn = vertex_normals(m)
    assert torch.isfinite(vn).all()
    assert torch.equal(vn[4], torch.zeros(3))  # unused vertex
    assert torch.allclose(vn[3], torch.zeros(3))  # used only by a zero-area face
    assert torch.allclose(vn[0], torch.tensor([0.0, 0, 1]))


def test_flat_shaded():
    m = make_sphere(1)
    flat = flat_shaded(m)
    assert flat.vertices.shape == (3 * len(m.faces), 3)
    assert torch.equal(flat.vertices[flat.faces], m.vertices[m.faces])
    vn = vertex_normals(flat).view(-1, 3, 3)
    assert torch.allclose(vn, face_normals(m).unsqueeze(1).expand(-1, 3, 3), atol=1e-6)


def test_normalize_mesh():
    m = Mesh(torch.tensor([[1.0, 2, 3], [3, 2, 3], [1, 6, 3]]), torch.tensor([[0, 1, 2]]))
    n = normalize_mesh(m)
    assert torch.allclose((n.vertices.amin(0) + n.vertices.amax(0)) / 2, torch.zeros(3))
    assert torch.isclose(n.vertices.norm(dim=1).max(), torch.tensor(1.0))
    with pytest.raises(ValueError):
        normalize_mesh(Mesh(torch.ones(3, 3), torch.tensor([[0, 1, 2]])))
