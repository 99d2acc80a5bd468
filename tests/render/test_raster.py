"""Tests for torchenv.render.raster against float64 numpy references and analytic scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchenv.render.mesh import (
    default_horse,
    flat_shaded,
    load_mesh,
    make_cube,
    make_sphere,
    normalize_mesh,
    vertex_normals,
)
from torchenv.render.raster import Camera, orbit_cameras, rasterize
from torchenv.testing import shared_data_dir

SCAN = shared_data_dir() / "mesh" / "horse.ply"


def project_ref(cam: Camera, v: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(B, V, 2)`` and clip w ``(B, V)`` via the camera's own view/projection matrices."""
    m = (cam.projection().double() @ cam.view_matrix().double()).numpy()
    clip = np.einsum("bij,vj->bvi", m, np.concatenate([v, np.ones((len(v), 1))], 1))
    ndc = clip[..., :2] / clip[..., 3:]
    return np.stack([(ndc[..., 0] + 1) / 2 * w, (1 - ndc[..., 1]) / 2 * h], -1), clip[..., 3]


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def inside_ref(tri: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Point-in-triangle at pixel centres for 2D triangles ``(F, 3, 2)``.

    Returns ``(F, h, w)`` inside (edges included) and the distance in pixels from each centre to the nearest
    edge line (to skip round-off ties)."""
    ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    p = np.stack([xs, ys], -1)[None, None]  # (1, 1, h, w, 2)
    a, b = tri[:, :, None, None, :], np.roll(tri, -1, 1)[:, :, None, None, :]
    ab = b - a
    cross = _cross2(ab, p - a)  # (F, 3, h, w)
    area = _cross2(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    s = np.sign(area)[:, None, None, None]
    inside = ((cross * s) >= 0).all(1) & (area != 0)[:, None, None]
    dist = (np.abs(cross) / np.maximum(np.linalg.norm(ab, axis=-1), 1e-300)).min(1)
    return inside, dist


def test_random_triangles_coverage_matches_reference():
    g = torch.Generator().manual_seed(0)
    h, w = 48, 64  # non-square: catches row/column mix-ups
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_y_deg=50.0, aspect=w / h)
    v = (torch.rand(30, 3, 3, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor([1.6, 1.2, 1.0])
    v[:10] = v[:10] * 0.15 + v[:10, :1]  # some small triangles
    tri, wclip = project_ref(cam, v.reshape(-1, 3).numpy(), h, w)
    assert (wclip > cam.near).all()
    inside, dist = inside_ref(tri[0].reshape(-1, 3, 2), h, w)
    faces = torch.tensor([[0, 1, 2]])
    for k in range(len(v)):
        gb = rasterize(v[k].float(), faces, cam, h, w)
        got = gb.mask[0, 0].numpy() > 0
        sure = dist[k] > 1e-3  # float32 edge functions: ties within 1e-3 px may go either way
        assert np.array_equal(got[sure], inside[k][sure]), k
        assert np.array_equal(gb.face_id[0, 0].numpy() == 0, got)
    # All at once: the union of the single-triangle coverages.
    gb = rasterize(v.reshape(-1, 3).float(), torch.arange(90).view(30, 3), cam, h, w)
    sure = dist.min(0) > 1e-3
    assert np.array_equal((gb.mask[0, 0].numpy() > 0)[sure], inside.any(0)[sure])


def test_horse_coverage_and_depth_match_reference():
    h, w = 36, 48
    mesh = default_horse()
    cam = Camera.look_at([[3.5, 1.8, 1.0], [-1.0, 2.5, -3.5]], (0.0, 0.9, 0.0), aspect=w / h)
    gb = rasterize(mesh.vertices, mesh.faces, cam, h, w)
    v = mesh.vertices.double().numpy()
    pix, wv = project_ref(cam, v, h, w)
    f = mesh.faces.numpy()
    for b in range(2):
        t = pix[b][f]
        # Only triangles whose bounding box holds a pixel centre can cover one (keeps the reference fast).
        lo, hi = np.ceil(t.min(1) - 0.5), np.floor(t.max(1) - 0.5)
        sel = ((lo <= hi) & (hi >= 0) & (lo < [w, h])).all(1)
        t, wt = t[sel], wv[b][f[sel]]
        inside, dist = inside_ref(t, h, w)
        sure = dist.min(0) > 1e-3
        got = gb.mask[b, 0].numpy() > 0
        assert np.array_equal(got[sure], inside.any(0)[sure])
        assert got.sum() > 0.05 * h * w
        # Reference depth: perspective-correct (1/w is affine in screen space), nearest covering triangle.
        area = _cross2(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
        p = np.stack([xs, ys], -1)[None]
        # Screen-space barycentric of vertex k: the edge function of the opposite edge over the area.
        lam = [
            _cross2((t[:, k - 1] - t[:, k - 2])[:, None, None], p - t[:, k - 2, None, None]) for k in range(3)
        ]
        lam = np.stack(lam, 1) / np.where(area == 0, 1, area)[:, None, None, None]
        inv_w = (lam / wt[:, :, None, None]).sum(1)
        depth = np.where(inside, 1 / inv_w, np.inf).min(0)
        ok = got & sure
        assert np.allclose(gb.depth[b, 0].numpy()[ok], depth[ok], rtol=1e-5)


def _sphere_hits(cam: Camera, h: int, w: int):
    d = cam.rays(h, w)[0].double()
    o = cam.eye[0].double()
    bq = (d * o).sum(-1)
    disc = bq * bq - ((o * o).sum() - 1)
    t = -bq - disc.clamp_min(0).sqrt()
    p = o + t[..., None] * d
    depth = t * (d @ -cam.rotation[0, 2].double())  # distance along the camera axis
    return disc > 0, p, depth, -(p * d).sum(-1)


def test_sphere_depth_and_normals():
    h = w = 96
    mesh = make_sphere(4)
    cam = Camera.look_at((0.3, 0.5, 4.0), (0.0, 0.0, 0.0), fov_y_deg=35.0)
    hit, p, depth, cos_in = _sphere_hits(cam, h, w)
    # Tolerances from the tessellation: the flat facets lie inside the sphere by at most the sagitta
    # s = 1 - sqrt(1 - r^2) of the largest facet (circumradius r = longest edge / sqrt(3)). Along a ray
    # meeting the sphere at incidence cos >= 0.5 the hit then moves by <= s / 0.5; the interpolated exact
    # normals point radially through the facet point, off the true hit's normal by an angle of that order.
    edge = (mesh.vertices[mesh.faces] - mesh.vertices[mesh.faces.roll(1, 1)]).norm(dim=-1).max().item()
    sag = 1 - math.sqrt(1 - edge**2 / 3)
    sel = hit & (cos_in > 0.5)
    exact = mesh.vertices / mesh.vertices.norm(dim=1, keepdim=True)
    smooth = vertex_normals(mesh)
    # Area-weighted vertex normals are not exactly radial: add their worst deviation to the normal tolerance.
    dev = torch.acos((smooth.double() * exact.double()).sum(1).clamp(max=1)).max().item()
    for normals, ang_tol in ((exact, 2 * sag / 0.5), (smooth, 2 * sag / 0.5 + dev)):
        gb = rasterize(mesh.vertices, mesh.faces, cam, h, w, normals)
        assert gb.mask[0, 0].bool()[sel].all()
        assert (gb.depth[0, 0].double() - depth)[sel].abs().max() <= sag / 0.5
        assert (gb.position[0].permute(1, 2, 0).double() - p).norm(dim=-1)[sel].max() <= sag / 0.5
        n = gb.normal[0].permute(1, 2, 0).double()
        assert torch.acos((n * p).sum(-1).clamp(-1, 1))[sel].max() <= ang_tol
        assert torch.allclose(n.norm(dim=-1)[gb.mask[0, 0] > 0], torch.ones(()).double(), atol=1e-5)


def _cube_hits(cam: Camera, h: int, w: int):
    """Slab-method ray/cube [-1, 1]^3 hits: mask, depth, normal, point, distance of the hit to a cube edge."""
    d = cam.rays(h, w)[0].double()
    o = cam.eye[0].double()
    with np.errstate(divide="ignore"):
        inv = 1 / d
    t0, t1 = (-1 - o) * inv, (1 - o) * inv
    tn, tf = torch.minimum(t0, t1), torch.maximum(t0, t1)
    t_in, axis = tn.max(-1)
    hit = t_in < tf.min(-1).values
    p = o + t_in[..., None] * d
    n = torch.zeros_like(p).scatter_(-1, axis[..., None], 1.0) * -torch.sign(d)
    depth = t_in * (d @ -cam.rotation[0, 2].double())
    edge_dist = (1 - p.abs()).sort(-1).values[..., 1]  # second-smallest: distance to the nearest cube edge
    return hit, depth, n, p, edge_dist


@pytest.mark.parametrize("smooth", [False, True])
def test_cube_exact_depth_and_normals(smooth):
    h, w = 60, 80
    cube = make_cube()
    cam = Camera.look_at((2.5, 1.8, 3.1), (0.1, -0.2, 0.0), fov_y_deg=45.0, aspect=w / h)
    hit, depth, n, p, edge_dist = _cube_hits(cam, h, w)
    if smooth:  # flat_shaded + vertex normals must give the exact planar normals too
        cube = flat_shaded(cube)
        gb = rasterize(cube.vertices, cube.faces, cam, h, w, vertex_normals(cube))
    else:
        gb = rasterize(cube.vertices, cube.faces, cam, h, w)
    sel = hit & (edge_dist > 1e-3)
    mask = gb.mask[0, 0] > 0
    assert torch.equal(mask[sel], hit[sel])
    assert not mask[~hit & (edge_dist > 1e-2)].any()
    assert torch.allclose(gb.depth[0, 0].double()[sel], depth[sel], atol=1e-5)
    assert torch.allclose(gb.normal[0].permute(1, 2, 0).double()[sel], n[sel], atol=1e-6)
    assert torch.allclose(gb.position[0].permute(1, 2, 0).double()[sel], p[sel], atol=1e-5)


def test_uncovered_values():
    cube = make_cube()
    cam = Camera.look_at((0.0, 0.0, 6.0), (0.0, 0.0, 0.0))
    gb = rasterize(cube.vertices, cube.faces, cam, 32, 32)
    off = gb.mask == 0
    assert off.any() and (gb.mask == 1).any()
    assert (gb.face_id[off] == -1).all() and (gb.depth[off] == 0).all()
    assert (gb.normal * off).abs().sum() == 0 and (gb.position * off).abs().sum() == 0
    assert gb.normal.shape == (1, 3, 32, 32) and gb.depth.shape == (1, 1, 32, 32)
    assert gb.face_id.dtype == torch.int64 and gb.mask.dtype == torch.float32


def test_batch_equals_single_views():
    mesh = default_horse()
    n = vertex_normals(mesh)
    cams = orbit_cameras(3, radius=3.5, elevation_deg=15.0, target=(0.0, 0.9, 0.0))
    gb = rasterize(mesh.vertices, mesh.faces, cams, 40, 40, n)
    for b in range(3):
        one = Camera(cams.eye[b : b + 1], cams.rotation[b : b + 1], cams.fov_y_deg[b : b + 1])
        gs = rasterize(mesh.vertices, mesh.faces, one, 40, 40, n)
        for name in ("normal", "depth", "position", "mask", "face_id"):
            assert torch.equal(getattr(gb, name)[b : b + 1], getattr(gs, name)), (b, name)


def test_small_chunks_give_same_result():
    mesh = default_horse()
    cam = orbit_cameras(2, radius=3.0, target=(0.0, 0.9, 0.0))
    a = rasterize(mesh.vertices, mesh.faces, cam, 50, 50)
    b = rasterize(mesh.vertices, mesh.faces, cam, 50, 50, chunk=777)  # boxes split across chunks
    assert torch.equal(a.face_id, b.face_id) and torch.equal(a.depth, b.depth)


def test_large_triangle_and_near_plane_clipping():
    # A floor triangle y = -1 reaching far behind the camera; pixels whose ray meets it nearer than `near`
    # are clipped away per pixel, the rest must match the ray/plane hit exactly.
    v = torch.tensor([[-100.0, -1.0, 100.0], [100.0, -1.0, 100.0], [0.0, -1.0, -100.0]])
    f = torch.tensor([[0, 1, 2]])
    h = w = 40
    cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), fov_y_deg=60.0, near=3.0, far=50.0)
    gb = rasterize(v, f, cam, h, w)
    d = cam.rays(h, w)[0].double()
    t = -1 / d[..., 1]
    depth = t * -d[..., 2]
    expect = (d[..., 1] < 0) & (depth >= 3.0) & (depth <= 50.0)
    sure = ((depth - 3.0).abs() > 1e-3) & ((depth - 50.0).abs() > 1e-3)
    mask = gb.mask[0, 0] > 0
    assert torch.equal(mask[sure], expect[sure])
    assert 0 < expect.sum() < h * w // 2
    assert torch.allclose(gb.depth[0, 0].double()[mask], depth[mask], rtol=1e-5)
    assert torch.allclose(gb.normal[0, :, mask].T, torch.tensor([0.0, 1.0, 0.0]).expand(int(mask.sum()), 3))
    # Wholly behind the camera: nothing.
    gb = rasterize(v * torch.tensor([0.01, 1.0, 0.01]) + torch.tensor([0.0, 0.0, 5.0]), f, cam, h, w)
    assert gb.mask.sum() == 0


def test_degenerate_triangles_no_nan():
    v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0], [0, 0, 0], [1, 1, 0]])
    v = torch.cat([v, torch.tensor([[0.5, 0.5, 1], [0.5, 0.5, -1]])])
    # good, zero-area (collinear), repeated index, edge-on to the camera (its plane contains the eye)
    f = torch.tensor([[0, 1, 2], [0, 3, 4], [1, 1, 2], [2, 5, 6]])
    cam = Camera.look_at((0.5, 0.5, 4.0), (0.5, 0.5, 0.0))
    zero_n = torch.zeros_like(v)  # zero normals must not give NaN either
    for normals in (None, zero_n):
        gb = rasterize(v, f, cam, 32, 32, normals)
        for t in (gb.normal, gb.depth, gb.position, gb.mask):
            assert torch.isfinite(t).all()
        assert set(gb.face_id.unique().tolist()) <= {-1, 0}
        assert gb.mask.sum() > 0


def test_invalid_inputs():
    cube = make_cube()
    cam = Camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        rasterize(cube.vertices, torch.zeros(0, 3, dtype=torch.int64), cam, 8, 8)
    with pytest.raises(ValueError):
        rasterize(cube.vertices, cube.faces + 8, cam, 8, 8)
    with pytest.raises(ValueError):
        rasterize(cube.vertices, cube.faces.int(), cam, 8, 8)
    with pytest.raises(ValueError):
        rasterize(cube.vertices, cube.faces, cam, 0, 8)
    with pytest.raises(ValueError):
        rasterize(cube.vertices, cube.faces, cam, 8, 8, torch.zeros(3, 3))
    with pytest.raises(ValueError):
        Camera.look_at((1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError):
        Camera.look_at((0.0, 5.0, 0.0), (0.0, 0.0, 0.0))  # up parallel to the view direction
    with pytest.raises(ValueError):
        Camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), near=2.0, far=1.0)
    with pytest.raises(ValueError):
        orbit_cameras(3, elevation_deg=90.0)
    with pytest.raises(ValueError, match="finite azimuth"):
        orbit_cameras(3, azimuth_deg=float("nan"))


def test_camera_matrices_and_rays():
    cam = Camera.look_at([[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]], (0.0, 0.5, 0.0), fov_y_deg=50.0, aspect=1.5)
    vm, pm = cam.view_matrix(), cam.projection()
    assert vm.shape == pm.shape == (2, 4, 4)
    eye_h = torch.cat([cam.eye, torch.ones(2, 1)], 1)
    assert torch.allclose((vm @ eye_h.unsqueeze(-1)).squeeze(-1)[:, :3], torch.zeros(2, 3), atol=1e-6)
    tgt = (pm @ vm @ torch.tensor([0.0, 0.5, 0.0, 1.0])).squeeze(-1)
    assert torch.allclose(tgt[:, :2] / tgt[:, 3:], torch.zeros(2, 2), atol=1e-6)
    eye3 = torch.eye(3).expand(2, 3, 3)
    assert torch.allclose(cam.rotation @ cam.rotation.transpose(1, 2), eye3, atol=1e-6)
    r = cam.rays(5, 7)
    assert r.shape == (2, 5, 7, 3)
    assert torch.allclose(r.norm(dim=-1), torch.ones(2, 5, 7), atol=1e-6)
    fwd = torch.nn.functional.normalize(torch.tensor([0.0, 0.5, 0.0]) - cam.eye, dim=-1)
    assert torch.allclose(r[:, 2, 3], fwd, atol=1e-6)  # the centre pixel of an odd image looks at the target
    # Row 0 is the top: its rays point higher than the bottom row's; column 0 is the left.
    up, right = cam.rotation[:, 1], cam.rotation[:, 0]
    assert ((r[:, 0, 3] * up).sum(-1) > (r[:, 4, 3] * up).sum(-1)).all()
    assert ((r[:, 2, 0] * right).sum(-1) < 0).all()
    # The corner pixel centre's ray makes the angle given by fov and aspect with the axis.
    tan = math.tan(math.radians(25.0))
    local = torch.tensor([-(1 - 1 / 7) * tan * 1.5, (1 - 1 / 5) * tan, -1.0])
    assert torch.allclose(r[0, 0, 0], cam.rotation[0].T @ (local / local.norm()), atol=1e-6)


def test_orbit_cameras():
    cams = orbit_cameras(4, radius=2.0, elevation_deg=30.0, target=(0.0, 1.0, 0.0))
    assert cams.batch_size == 4
    off = cams.eye - torch.tensor([0.0, 1.0, 0.0])
    assert torch.allclose(off.norm(dim=1), torch.full((4,), 2.0))
    assert torch.allclose(off[:, 1], torch.full((4,), 1.0), atol=1e-6)  # 2 sin 30
    c = math.sqrt(3)
    expect = torch.tensor([[0, 1, c], [c, 1, 0], [0, 1, -c], [-c, 1, 0]], dtype=torch.float32)
    assert torch.allclose(off, expect, atol=1e-5)  # from +Z towards +X
    assert torch.allclose(-cams.rotation[:, 2], -off / 2, atol=1e-6)  # all look at the target
    # azimuth_deg turns the ring: 90 degrees puts view 0 where view 1 was.
    turned = orbit_cameras(4, radius=2.0, elevation_deg=30.0, target=(0.0, 1.0, 0.0), azimuth_deg=90.0)
    assert torch.allclose(turned.eye, cams.eye.roll(-1, 0), atol=1e-6)


def test_float64_and_gradients():
    mesh = make_sphere(2)
    v = mesh.vertices.double().requires_grad_()
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    gb = rasterize(v, mesh.faces, cam, 24, 24)
    assert gb.depth.dtype == torch.float64
    gb.position.sum().backward()
    assert v.grad is not None and torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0


def test_scanned_horse():
    if not SCAN.is_file():
        pytest.skip(f"scanned horse not found at {SCAN}")
    mesh = normalize_mesh(load_mesh(SCAN))
    assert mesh.faces.shape[0] > 90000
    cam = orbit_cameras(2, radius=3.0)
    gb = rasterize(mesh.vertices, mesh.faces, cam, 64, 64, vertex_normals(mesh))
    m = gb.mask > 0
    assert 0.05 < m.float().mean() < 0.6
    assert torch.allclose(gb.normal.norm(dim=1, keepdim=True)[m], torch.ones(()), atol=1e-5)
    assert ((gb.depth[m] > 1.5) & (gb.depth[m] < 4.5)).all()
