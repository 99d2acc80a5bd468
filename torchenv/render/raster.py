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

import torch
from torch import Tensor

from torchenv.core._checks import check_memory

__all__ = ["Camera", "GBuffer", "orbit_cameras", "rasterize"]

_NO_HIT = torch.iinfo(torch.int64).max


def _vec3(x: Tensor | Sequence[float], name: str, like: Tensor | None = None) -> Tensor:
    t = torch.as_tensor(x, dtype=torch.float32, device=None if like is None else like.device)
    if t.shape[-1:] != (3,) or t.ndim > 2:
        raise ValueError(f"{name} must have shape (3,) or (B, 3), got {tuple(t.shape)}")
    return t.reshape(-1, 3)


def _normalize(x: Tensor) -> Tensor:
    n = x.norm(dim=-1, keepdim=True)
    return torch.where(n > 0, x / n.clamp_min(1e-30), torch.zeros_like(x))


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
        fwd, right = _normalize(fwd), _normalize(right)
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
        d = d / d.norm(dim=-1, keepdim=True)
        return (d @ self.rotation.double().unsqueeze(1)).to(self.eye.dtype)  # row vectors: d R = R^T d


def orbit_cameras(
    k: int,
    radius: float = 3.0,
    elevation_deg: float = 20.0,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    fov_y_deg: float = 40.0,
    aspect: float = 1.0,
    near: float = 0.05,
    far: float = 100.0,
) -> Camera:
    """``k`` cameras evenly around the +Y axis through ``target``, all looking at it.

    View ``m`` sits at azimuth ``2 pi m / k`` from +Z towards +X (counter-clockwise seen from +Y) and
    ``elevation_deg`` above the target's horizontal plane (in ``(-90, 90)``), ``radius`` from the target.
    """
    if k < 1 or not radius > 0 or not -90 < elevation_deg < 90:
        raise ValueError(f"need k >= 1, radius > 0, |elevation| < 90; got {k}, {radius}, {elevation_deg}")
    az = torch.arange(k, dtype=torch.float64) * (2 * math.pi / k)
    el = math.radians(elevation_deg)
    offs = torch.stack([az.sin() * math.cos(el), torch.full_like(az, math.sin(el)), az.cos() * math.cos(el)])
    tgt = _vec3(target, "target").double()
    eye = (tgt + radius * offs.T).float()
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
    """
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
    dev, B, F = vertices.device, camera.batch_size, faces.shape[0]
    # G-buffer planes (depth, normals, positions, ids, ...; about 16 values of 8 bytes per pixel) per view.
    check_memory(B * height * width * 16 * 8, f"rasterizing {B} views of {height} x {width}", dev)
    dt = torch.float64 if vertices.dtype == torch.float64 else torch.float32
    near, far = camera.near, camera.far
    with torch.no_grad():
        # Homogeneous pixel coordinates (X, Y, w) = w * (column, row, 1) of the vertices per view (float64).
        rot, eye = camera.rotation.to(dev, torch.float64), camera.eye.to(dev, torch.float64)
        pv = (vertices.detach().double().unsqueeze(0) - eye.unsqueeze(1)) @ rot.transpose(1, 2)
        fy = (1 / torch.tan(torch.deg2rad(camera.fov_y_deg.to(dev, torch.float64)) / 2)).view(-1, 1)
        w = -pv[..., 2]
        x = (fy / camera.aspect * pv[..., 0] + w) * (width / 2)
        hom = torch.stack([x, (w - fy * pv[..., 1]) * (height / 2), w], -1)
        c = hom[:, faces]  # (B, F, 3 corners, 3)
        c0, c1, c2 = c.unbind(2)
        # Edge functions: pixel p = (x, y, 1) has barycentrics e_k.p / sum_k e_k.p (perspective-correct)
        # and the hit depth is det / sum_k e_k.p: near/far clipping is a per-pixel test, no geometry clipping.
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
        # Screen bounding box of the part in front of the near plane: corners there plus edge crossings of it.
        ca, cb = c, c.roll(-1, 2)
        wa, wb = ca[..., 2:], cb[..., 2:]
        t = ((near - wa) / torch.where(wa == wb, 1.0, wb - wa)).clamp(0, 1)
        pts = torch.cat([ca, ca + t * (cb - ca)], 2)
        ok = torch.cat([wa >= near, (wa < near) != (wb < near)], 2)
        xy = pts[..., :2] / pts[..., 2:].clamp_min(near)
        lo = torch.where(ok, xy, math.inf).amin(2)
        hi = torch.where(ok, xy, -math.inf).amax(2)
        lim = torch.tensor([width, height], dtype=torch.float64, device=dev)
        first = torch.ceil((lo - 0.5).clamp_min(-1).minimum(lim)).long().clamp_min(0)  # first centre >= lo
        last = torch.floor((hi - 0.5).clamp_min(-1).minimum(lim)).long().minimum(lim.long() - 1)
        size = (last - first + 1).clamp_min(0)
        count = torch.where(live, size[..., 0] * size[..., 1], 0).reshape(-1)
        inst = count.nonzero().squeeze(1)  # (b, f) pairs with candidates, as b * F + f
        count, first, bw = count[inst], first.reshape(-1, 2)[inst], size[..., 0].reshape(-1)[inst]
        # Edge functions relative to each box's first pixel centre keep float32 errors ~1e-7 of the box size.
        e_i = e.reshape(-1, 3, 3)[inst]
        e_i[..., 2] += e_i[..., 0] * (first[:, 0:1] + 0.5) + e_i[..., 1] * (first[:, 1:2] + 0.5)
        e_i, adet = e_i.to(dt), det.abs().reshape(-1)[inst].to(dt)
        wlo, whi = (x.reshape(-1)[inst].to(dt) for x in wf.aminmax(dim=-1))
        pix0 = (inst // F) * (height * width) + first[:, 1] * width + first[:, 0]
        end = count.cumsum(0)
        start = end - count
        total = int(end[-1]) if len(end) else 0
        zbuf = torch.full((B * height * width,), _NO_HIT, dtype=torch.int64, device=dev)
        for s in range(0, total, chunk):
            # Candidates s .. s + chunk - 1 of the concatenated boxes (a box may span several chunks).
            bounds = torch.tensor([s, min(s + chunk, total) - 1], device=dev)
            t0, t1 = torch.searchsorted(end, bounds, right=True).tolist()
            ids = torch.arange(t0, t1 + 1, device=dev)
            n = torch.minimum(end[ids], torch.tensor(s + chunk, device=dev)) - torch.clamp_min(start[ids], s)
            tri = torch.repeat_interleave(ids, n)
            off = torch.arange(s, s + len(tri), device=dev) - start[tri]
            dy, dx = off // bw[tri], off % bw[tri]
            et = e_i[tri]
            u = et[..., 0] * dx.to(dt).unsqueeze(1) + et[..., 1] * dy.to(dt).unsqueeze(1) + et[..., 2]
            usum = u.sum(1)
            inside = (u >= 0).all(1) & (usum > 0)
            tri, usum, pix = tri[inside], usum[inside], dy[inside] * width + dx[inside]
            # The hit depth lies between the corners' depths; clamping guards slivers against round-off.
            z = (adet[tri] / usum).clamp(wlo[tri], whi[tri])
            keep = (z >= near) & (z <= far)
            tri, z = tri[keep], z[keep].float()
            key = (z.view(torch.int32).long() << 32) | (inst[tri] % F)  # positive floats sort like their bits
            zbuf.scatter_reduce_(0, pix0[tri] + pix[keep], key, "amin")
        hit = (zbuf != _NO_HIT).nonzero().squeeze(1)
        fid = zbuf[hit] & 0xFFFFFFFF
        b, rc = hit // (height * width), hit % (height * width)
        p = torch.stack([rc % width + 0.5, rc // width + 0.5, torch.ones_like(rc)], 1).double()
        lam = (e[b, fid] @ p.unsqueeze(-1)).squeeze(-1)
        lam = (lam / lam.sum(1, keepdim=True)).to(dt)
    fv = faces[fid]
    pos = (lam.unsqueeze(-1) * vertices.to(dt)[fv]).sum(1)
    if vertex_normals is None:
        p0, p1, p2 = vertices.to(dt)[faces[fid]].unbind(1)
        nrm = torch.linalg.cross(p1 - p0, p2 - p0)
    else:
        nrm = (lam.unsqueeze(-1) * vertex_normals.to(dt)[fv]).sum(1)
    depth = (lam * wf[b, fid].to(dt)).sum(1)

    def image(vals: Tensor, fill: float | int, dtype: torch.dtype) -> Tensor:
        out = torch.full((B * height * width, vals.shape[1]), fill, dtype=dtype, device=dev)
        out = out.index_put((hit,), vals.to(dtype))
        return out.view(B, height, width, -1).permute(0, 3, 1, 2).contiguous()

    return GBuffer(
        normal=image(_normalize(nrm), 0.0, dt),
        depth=image(depth.unsqueeze(1), 0.0, dt),
        position=image(pos, 0.0, dt),
        mask=image(torch.ones_like(depth).unsqueeze(1), 0.0, dt),
        face_id=image(fid.unsqueeze(1), -1, torch.int64),
    )
