"""A small vectorised z-buffer rasterizer, batched over views (pure torch, CPU or GPU).

Conventions (OpenGL-like, right-handed world, +Y up):

* Cameras look down their local -Z with +Y up and +X right; ``depth`` is the view-space distance along the
  camera axis (``-z_view``, the clip ``w``). ``aspect`` is width / height of the image plane.
* Pixel ``(i, j)`` has its centre at ``((j + 0.5) / W, (i + 0.5) / H)`` of the image; row 0 is the top.
* Coverage: a pixel is covered by a triangle when its centre lies inside the projected triangle, edges
  included (a centre exactly on a shared edge is inside both triangles; the z-test then keeps one). Both
  front- and back-facing triangles are drawn; the nearest wins, ties go to the smaller face index.
* Near plane: triangles are clipped exactly, per pixel (homogeneous rasterization: a pixel counts only where
  its ray meets the triangle at ``near <= depth <= far``); triangles wholly behind the near plane are dropped.
* Zero-area and edge-on triangles cover nothing (no NaN). Uncovered pixels hold ``normal = position = depth =
  0``, ``mask = 0`` and ``face_id = -1``.

Coverage is not differentiable; gradients flow to ``vertices`` and ``vertex_normals`` through the interpolated
attributes (with the barycentrics held fixed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from torchenv.core._checks import check_memory
from torchenv.core.geometry import check_rotation, normalize

__all__ = ["Camera", "GBuffer", "orbit_cameras", "rasterize"]

_NO_HIT = torch.iinfo(torch.int64).max


def _vec3(x: Tensor | Sequence[float], name: str, like: Tensor | None = None) -> Tensor:
    t = torch.as_tensor(x, dtype=torch.float32, device=None if like is None else like.device)
    if t.shape[-1:] != (3,) or t.ndim > 2:
        raise ValueError(f"{name} must have shape (3,) or (B, 3), got {tuple(t.shape)}")
    return t.reshape(-1, 3)


@dataclass
class Camera:
    """Pinhole cameras, ``B`` views.

    Attributes:
        eye: ``(B, 3)`` world positions.
        rotation: ``(B, 3, 3)`` world-to-view rotation; its rows are the camera's right, up and back axes.
        fov_y_deg: ``(B,)`` vertical field of view in degrees, in ``(0, 180)``.
        aspect: image-plane width / height (use ``width / height`` for square pixels).
        near, far: clip distances along the camera axis, ``0 < near < far``.
    """

    eye: Tensor
    rotation: Tensor
    fov_y_deg: Tensor
    aspect: float = 1.0
    near: float = 0.05
    far: float = 100.0

    def __post_init__(self) -> None:
        b = self.eye.shape[0]
        if self.eye.shape != (b, 3) or self.rotation.shape != (b, 3, 3) or self.fov_y_deg.shape != (b,):
            raise ValueError("eye, rotation, fov_y_deg must have shapes (B, 3), (B, 3, 3), (B,)")
        check_rotation(self.rotation, "rotation")
        if not (0 < self.near < self.far) or not self.aspect > 0:
            raise ValueError(f"need 0 < near < far, aspect > 0; got {self.near}, {self.far}, {self.aspect}")
        if not ((self.fov_y_deg > 0) & (self.fov_y_deg < 180)).all():
            raise ValueError("fov_y_deg must lie in (0, 180)")

    @classmethod
    def look_at(
        cls,
        eye: Tensor | Sequence[float],
        target: Tensor | Sequence[float],
        up: Tensor | Sequence[float] = (0.0, 1.0, 0.0),
        fov_y_deg: float | Tensor = 40.0,
        aspect: float = 1.0,
        near: float = 0.05,
        far: float = 100.0,
    ) -> Camera:
        """Cameras at ``eye`` looking at ``target``; ``eye``, ``target``, ``up`` are ``(3,)`` or ``(B, 3)``.

        Raises:
            ValueError: ``eye == target`` or ``up`` parallel to the viewing direction.
        """
        eye = _vec3(eye, "eye")
        eye, target, up = torch.broadcast_tensors(eye, _vec3(target, "target", eye), _vec3(up, "up", eye))
        fwd = target - eye
        right = torch.linalg.cross(fwd, up)
        if not (right.norm(dim=-1) > 1e-6 * fwd.norm(dim=-1) * up.norm(dim=-1)).all():  # also eye == target
            raise ValueError("look_at needs eye != target and up not parallel to target - eye")
        (fwd, _), (right, _) = normalize(fwd), normalize(right)
        rot = torch.stack([right, torch.linalg.cross(right, fwd), -fwd], 1)
        fov = torch.as_tensor(fov_y_deg, dtype=torch.float32, device=eye.device).expand(eye.shape[0]).clone()
        return cls(eye.contiguous(), rot, fov, float(aspect), float(near), float(far))

    @property
    def batch_size(self) -> int:
        return self.eye.shape[0]

    def view_matrix(self) -> Tensor:
        """``(B, 4, 4)`` world-to-view matrices ``[R, -R eye; 0, 1]``."""
        m = torch.zeros(self.batch_size, 4, 4, dtype=self.rotation.dtype, device=self.rotation.device)
        m[:, :3, :3] = self.rotation
        m[:, :3, 3] = -(self.rotation @ self.eye.unsqueeze(-1)).squeeze(-1)
        m[:, 3, 3] = 1
        return m

    def projection(self) -> Tensor:
        """``(B, 4, 4)`` OpenGL perspective matrices (view to clip; NDC depth in ``[-1, 1]``, ``w = -z``)."""
        f = 1.0 / torch.tan(torch.deg2rad(self.fov_y_deg) / 2)
        m = torch.zeros(self.batch_size, 4, 4, dtype=f.dtype, device=f.device)
        n, fa = self.near, self.far
        m[:, 0, 0], m[:, 1, 1] = f / self.aspect, f
        m[:, 2, 2], m[:, 2, 3], m[:, 3, 2] = (fa + n) / (n - fa), 2 * fa * n / (n - fa), -1
        return m

    def rays(self, height: int, width: int) -> Tensor:
        """``(B, height, width, 3)`` world-space unit view directions through the pixel centres."""
        t = torch.tan(torch.deg2rad(self.fov_y_deg.double()) / 2).view(-1, 1, 1)
        dev = self.eye.device
        x = ((torch.arange(width, device=dev, dtype=torch.float64) + 0.5) * (2 / width) - 1).view(1, 1, -1)
        y = (1 - (torch.arange(height, device=dev, dtype=torch.float64) + 0.5) * (2 / height)).view(1, -1, 1)
        d = torch.stack(torch.broadcast_tensors(x * t * self.aspect, y * t, -torch.ones_like(x * y * t)), -1)
        return (normalize(d)[0] @ self.rotation.double().unsqueeze(1)).to(self.eye.dtype)  # row vectors: d R = R^T d


def orbit_cameras(
    k: int,
    radius: float = 3.0,
    elevation_deg: float = 20.0,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    fov_y_deg: float = 40.0,
    aspect: float = 1.0,
    near: float = 0.05,
    far: float = 100.0,
    azimuth_deg: float = 0.0,
) -> Camera:
    """``k`` cameras evenly around the +Y axis through ``target``, all looking at it.

    View ``m`` sits at azimuth ``azimuth_deg + 360 m / k`` degrees from +Z towards +X (counter-clockwise seen
    from +Y) and ``elevation_deg`` above the target's horizontal plane (in ``(-90, 90)``), ``radius`` from the
    target.

    Example:
        >>> orbit_cameras(4, radius=2.0, elevation_deg=0.0).eye[:2].round(decimals=4)  # views 0 and 1
        tensor([[0., 0., 2.],
                [2., 0., 0.]])
    """
    if k < 1 or not radius > 0 or not -90 < elevation_deg < 90 or not math.isfinite(azimuth_deg):
        raise ValueError(f"need k >= 1, radius > 0, |elevation| < 90, a finite azimuth; got {k}, {radius}, "
                         f"{elevation_deg}, {azimuth_deg}")
    az = torch.arange(k, dtype=torch.float64) * (2 * math.pi / k) + math.radians(azimuth_deg)
    el = math.radians(elevation_deg)
    offs = torch.stack([az.sin() * math.cos(el), torch.full_like(az, math.sin(el)), az.cos() * math.cos(el)], -1)
    tgt = _vec3(target, "target").double()
    eye = (tgt + radius * offs).float()
    return Camera.look_at(eye, tgt.float(), (0.0, 1.0, 0.0), fov_y_deg, aspect, near, far)


@dataclass
class GBuffer:
    """Rasterized surface attributes; ``B`` views of ``H x W`` pixels.

    Attributes:
        normal: ``(B, 3, H, W)`` unit world-space normals (perspective-correct interpolation, renormalised).
        depth: ``(B, 1, H, W)`` distance along the camera axis.
        position: ``(B, 3, H, W)`` world positions.
        mask: ``(B, 1, H, W)`` 1.0 where covered.
        face_id: ``(B, 1, H, W)`` int64 index of the visible face.
        Uncovered pixels: zero normal, position and depth, mask 0, face_id -1.
    """

    normal: Tensor
    depth: Tensor
    position: Tensor
    mask: Tensor
    face_id: Tensor


def rasterize(
    vertices: Tensor,
    faces: Tensor,
    camera: Camera,
    height: int,
    width: int,
    vertex_normals: Tensor | None = None,
    chunk: int = 1 << 21,
) -> GBuffer:
    """Rasterize one triangle mesh into every view of ``camera``.

    The steps: project the corners to homogeneous pixel coordinates, set up each triangle's edge functions,
    bound the part of it in front of the near plane by a pixel box, z-test every (triangle, pixel) candidate of
    the boxes (``chunk`` at a time), and interpolate the attributes of the visible faces.

    Args:
        vertices: ``(V, 3)`` float32/float64 world positions (float64 is computed in float64 throughout).
        faces: ``(F, 3)`` int64 indices, ``F >= 1``.
        camera: ``B`` views.
        height, width: image size in pixels.
        vertex_normals: ``(V, 3)`` normals to interpolate, or None for flat face normals (right-hand rule).
        chunk: candidate (triangle, pixel) pairs per step; bounds the working memory (~150 bytes each).

    Returns:
        A :class:`GBuffer` on ``vertices.device``, in the dtype of ``vertices``.

    Raises:
        ValueError: bad shapes, no faces, face indices out of range, non-positive image size.

    Example:
        >>> from torchenv.render.mesh import make_sphere
        >>> s = make_sphere(1)
        >>> g = rasterize(s.vertices, s.faces, orbit_cameras(2), 8, 8)
        >>> g.normal.shape, g.face_id.shape
        (torch.Size([2, 3, 8, 8]), torch.Size([2, 1, 8, 8]))
    """
    _check_mesh(vertices, faces, vertex_normals, height, width, chunk)
    # G-buffer planes (depth, normals, positions, ids, ...; about 16 values of 8 bytes per pixel) per view.
    check_memory(camera.batch_size * height * width * 16 * 8,
                 f"rasterizing {camera.batch_size} views of {height} x {width}", vertices.device)
    dt = torch.float64 if vertices.dtype == torch.float64 else torch.float32
    with torch.no_grad():
        corners = _pixel_corners(vertices, faces, camera, height, width)
        tris = _setup_triangles(corners, camera.near, camera.far)
        first, size = _screen_boxes(corners, camera.near, height, width)
        cand = _candidates(tris, first, size, height, width, dt)
        zbuf = _depth_test(cand, camera.batch_size * height * width, width, camera.near, camera.far, chunk)
        hit, fid, lam = _visible(zbuf, tris.edges, height, width, dt)
    return _interpolate(vertices, faces, vertex_normals, tris.w, hit, fid, lam, camera.batch_size, height, width)


def _check_mesh(vertices: Tensor, faces: Tensor, vertex_normals: Tensor | None, height: int, width: int,
                chunk: int) -> None:
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not vertices.is_floating_point():
        raise ValueError(f"vertices must be a floating (V, 3) tensor, got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype != torch.int64 or faces.shape[0] == 0:
        raise ValueError(
            f"faces must be a non-empty int64 (F, 3) tensor, got {tuple(faces.shape)} {faces.dtype}"
        )
    if int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[0] or faces.shape[0] >= 2**31:
        raise ValueError("face indices out of range [0, V)")
    if vertex_normals is not None and vertex_normals.shape != vertices.shape:
        raise ValueError(f"vertex_normals must have shape {tuple(vertices.shape)}")
    if height < 1 or width < 1 or chunk < 1:
        raise ValueError(f"image size and chunk must be positive, got {height} x {width}, {chunk}")


def _pixel_corners(vertices: Tensor, faces: Tensor, camera: Camera, height: int, width: int) -> Tensor:
    """``(B, F, 3 corners, 3)`` float64 homogeneous pixel coordinates ``(X, Y, w) = w (column, row, 1)``."""
    dev = vertices.device
    rot, eye = camera.rotation.to(dev, torch.float64), camera.eye.to(dev, torch.float64)
    pv = (vertices.detach().double().unsqueeze(0) - eye.unsqueeze(1)) @ rot.transpose(1, 2)
    fy = (1 / torch.tan(torch.deg2rad(camera.fov_y_deg.to(dev, torch.float64)) / 2)).view(-1, 1)
    w = -pv[..., 2]
    x = (fy / camera.aspect * pv[..., 0] + w) * (width / 2)
    hom = torch.stack([x, (w - fy * pv[..., 1]) * (height / 2), w], -1)
    return hom[:, faces]


class _Triangles(NamedTuple):
    edges: Tensor  # (B, F, 3, 3) edge functions, signed so that inside <=> all >= 0
    det: Tensor  # (B, F) their determinant (signed area in homogeneous coordinates)
    w: Tensor  # (B, F, 3) the corners' depths
    live: Tensor  # (B, F) triangles that can cover a pixel


def _setup_triangles(c: Tensor, near: float, far: float) -> _Triangles:
    """Edge functions: pixel ``p = (x, y, 1)`` has barycentrics ``e_k.p / sum_k e_k.p`` (perspective-correct)
    and the hit depth ``det / sum_k e_k.p``: near/far clipping is a per-pixel test, no geometry clipping."""
    c0, c1, c2 = c.unbind(2)
    e = torch.stack([c1.cross(c2, dim=-1), c2.cross(c0, dim=-1), c0.cross(c1, dim=-1)], 2)
    det = (c0 * e[:, :, 0]).sum(-1)
    wf = c[..., 2]
    # Zero-area and edge-on triangles have det = 0 up to float64 round-off (relative ~1e-16); 1e-13 drops
    # nothing bigger than ~1e-5 pixel^2 at 1024 x 1024.
    live = (
        (det.abs() > 1e-13 * c.norm(dim=-1).prod(-1))
        & (wf >= near).any(-1)
        & (wf <= far).any(-1)
        & torch.isfinite(det)
    )
    e = e * torch.sign(det)[..., None, None]  # both facings: inside <=> all edge functions >= 0
    return _Triangles(e, det, wf, live)


def _screen_boxes(c: Tensor, near: float, height: int, width: int) -> tuple[Tensor, Tensor]:
    """First pixel ``(B, F, 2)`` (column, row) and size of the pixel box of each triangle's part in front of the
    near plane: the box of its corners there and of its edges' crossings of the plane."""
    ca, cb = c, c.roll(-1, 2)
    wa, wb = ca[..., 2:], cb[..., 2:]
    t = ((near - wa) / torch.where(wa == wb, 1.0, wb - wa)).clamp(0, 1)
    pts = torch.cat([ca, ca + t * (cb - ca)], 2)
    ok = torch.cat([wa >= near, (wa < near) != (wb < near)], 2)
    xy = pts[..., :2] / pts[..., 2:].clamp_min(near)
    lo = torch.where(ok, xy, math.inf).amin(2)
    hi = torch.where(ok, xy, -math.inf).amax(2)
    lim = torch.tensor([width, height], dtype=torch.float64, device=c.device)
    first = torch.ceil((lo - 0.5).clamp_min(-1).minimum(lim)).long().clamp_min(0)  # first centre >= lo
    last = torch.floor((hi - 0.5).clamp_min(-1).minimum(lim)).long().minimum(lim.long() - 1)
    return first, (last - first + 1).clamp_min(0)


class _Candidates(NamedTuple):
    """The boxes with candidates, concatenated: box ``k`` holds candidates ``start[k] .. end[k] - 1``."""

    inst: Tensor  # (K,) its (view, face) as b * F + f
    edges: Tensor  # (K, 3, 3) edge functions relative to its first pixel centre, in the compute dtype
    adet: Tensor  # (K,) |det|
    wlo: Tensor  # (K,) the nearest corner depth
    whi: Tensor  # (K,) the farthest
    pix0: Tensor  # (K,) flat pixel index of its first pixel
    box_w: Tensor  # (K,) its width in pixels
    start: Tensor
    end: Tensor
    faces: int  # F


def _candidates(tris: _Triangles, first: Tensor, size: Tensor, height: int, width: int,
                dt: torch.dtype) -> _Candidates:
    faces = tris.det.shape[1]
    count = torch.where(tris.live, size[..., 0] * size[..., 1], 0).reshape(-1)
    inst = count.nonzero().squeeze(1)
    count, first, box_w = count[inst], first.reshape(-1, 2)[inst], size[..., 0].reshape(-1)[inst]
    # Edge functions relative to each box's first pixel centre keep float32 errors ~1e-7 of the box size.
    e_i = tris.edges.reshape(-1, 3, 3)[inst]
    e_i[..., 2] += e_i[..., 0] * (first[:, 0:1] + 0.5) + e_i[..., 1] * (first[:, 1:2] + 0.5)
    wlo, whi = (x.reshape(-1)[inst].to(dt) for x in tris.w.aminmax(dim=-1))
    pix0 = (inst // faces) * (height * width) + first[:, 1] * width + first[:, 0]
    end = count.cumsum(0)
    return _Candidates(inst, e_i.to(dt), tris.det.abs().reshape(-1)[inst].to(dt), wlo, whi, pix0, box_w,
                       end - count, end, faces)


def _depth_test(cand: _Candidates, pixels: int, width: int, near: float, far: float, chunk: int) -> Tensor:
    """``(pixels,)`` z-buffer of keys ``depth bits << 32 | face`` (the nearest, then the smaller face, wins);
    ``_NO_HIT`` where nothing covers the pixel."""
    dev = cand.end.device
    total = int(cand.end[-1]) if len(cand.end) else 0
    zbuf = torch.full((pixels,), _NO_HIT, dtype=torch.int64, device=dev)
    for s in range(0, total, chunk):
        tri, pix, z = _chunk_hits(cand, s, min(s + chunk, total), width, near, far)
        key = (z.view(torch.int32).long() << 32) | (cand.inst[tri] % cand.faces)  # positive floats sort like bits
        zbuf.scatter_reduce_(0, pix, key, "amin")
    return zbuf


def _chunk_hits(cand: _Candidates, s: int, stop: int, width: int, near: float,
                far: float) -> tuple[Tensor, Tensor, Tensor]:
    """Candidates ``s .. stop - 1`` of the concatenated boxes (a box may span several chunks) that cover their
    pixel between the clip planes: ``(box, flat pixel, float32 depth)``."""
    dev, end, start = cand.end.device, cand.end, cand.start
    t0, t1 = torch.searchsorted(end, torch.tensor([s, stop - 1], device=dev), right=True).tolist()
    ids = torch.arange(t0, t1 + 1, device=dev)
    n = torch.minimum(end[ids], torch.tensor(stop, device=dev)) - torch.clamp_min(start[ids], s)
    tri = torch.repeat_interleave(ids, n)
    off = torch.arange(s, s + len(tri), device=dev) - start[tri]
    dy, dx = off // cand.box_w[tri], off % cand.box_w[tri]
    et = cand.edges[tri]
    dt = et.dtype
    u = et[..., 0] * dx.to(dt).unsqueeze(1) + et[..., 1] * dy.to(dt).unsqueeze(1) + et[..., 2]
    usum = u.sum(1)
    inside = (u >= 0).all(1) & (usum > 0)
    tri, usum, pix = tri[inside], usum[inside], dy[inside] * width + dx[inside]
    # The hit depth lies between the corners' depths; clamping guards slivers against round-off.
    z = (cand.adet[tri] / usum).clamp(cand.wlo[tri], cand.whi[tri])
    keep = (z >= near) & (z <= far)
    return tri[keep], cand.pix0[tri[keep]] + pix[keep], z[keep].float()


def _visible(zbuf: Tensor, edges: Tensor, height: int, width: int,
             dt: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Covered flat pixels ``(N,)``, their face ``(N,)`` and perspective-correct barycentrics ``(N, 3)``."""
    hit = (zbuf != _NO_HIT).nonzero().squeeze(1)
    fid = zbuf[hit] & 0xFFFFFFFF
    b, rc = hit // (height * width), hit % (height * width)
    p = torch.stack([rc % width + 0.5, rc // width + 0.5, torch.ones_like(rc)], 1).double()
    lam = (edges[b, fid] @ p.unsqueeze(-1)).squeeze(-1)
    return hit, fid, (lam / lam.sum(1, keepdim=True)).to(dt)


def _interpolate(vertices: Tensor, faces: Tensor, vertex_normals: Tensor | None, w: Tensor, hit: Tensor,
                 fid: Tensor, lam: Tensor, views: int, height: int, width: int) -> GBuffer:
    """The G-buffer of the visible faces (differentiable in ``vertices`` and ``vertex_normals``)."""
    dt = lam.dtype
    fv = faces[fid]
    pos = (lam.unsqueeze(-1) * vertices.to(dt)[fv]).sum(1)
    if vertex_normals is None:
        p0, p1, p2 = vertices.to(dt)[fv].unbind(1)
        nrm = torch.linalg.cross(p1 - p0, p2 - p0)
    else:
        nrm = (lam.unsqueeze(-1) * vertex_normals.to(dt)[fv]).sum(1)
    depth = (lam * w[hit // (height * width), fid].to(dt)).sum(1)

    def image(vals: Tensor, fill: float | int, dtype: torch.dtype) -> Tensor:
        out = torch.full((views * height * width, vals.shape[1]), fill, dtype=dtype, device=vertices.device)
        out = out.index_put((hit,), vals.to(dtype))
        return out.view(views, height, width, -1).permute(0, 3, 1, 2).contiguous()

    return GBuffer(
        normal=image(normalize(nrm)[0], 0.0, dt),
        depth=image(depth.unsqueeze(1), 0.0, dt),
        position=image(pos, 0.0, dt),
        mask=image(torch.ones_like(depth).unsqueeze(1), 0.0, dt),
        face_id=image(fid.unsqueeze(1), -1, torch.int64),
    )
