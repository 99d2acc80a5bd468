"""Build the project's own low-poly horse and write ``models/horse.ply`` (and ``torchenv/render/data/horse.ply``).

The horse is a smooth union of round cones and ellipsoids (a signed distance field), cut flat at ``y = 0`` and
polygonised with naive surface nets on a regular grid (pure numpy, no scikit-image). The grid spacing sets
the triangle count.

Orientation: +Y up, standing on ``y = 0``, facing +Z (head at +Z, tail at -Z), left/right along X. The
bounding box is centred on the origin in x and z and the horse is about 2 units long (nose to tail).

Deterministic: the same bytes on every run (fixed grid, no randomness, sorted outputs).

Usage: ``python scripts/make_horse.py [--spacing 0.05]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SPACING = 0.05  # grid step: ~5.5k triangles; legs are ~3 cells across, ears ~2 (a visible point).


def _round_cone(p: np.ndarray, a, b, r1: float, r2: float) -> np.ndarray:
    """Exact distance to a cone with spherical caps (radius ``r1`` at ``a``, ``r2`` at ``b``), after iq."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ba = b - a
    l2 = ba @ ba
    rr = r1 - r2
    a2 = l2 - rr * rr
    pa = p - a
    y = pa @ ba
    z = y - l2
    q = pa * l2 - y[..., None] * ba
    x2 = np.einsum("...i,...i->...", q, q)
    y2, z2 = y * y * l2, z * z * l2
    k = np.sign(rr) * rr * rr * x2
    side = (np.sqrt(x2 * a2 / l2) + y * rr) / l2 - r1
    top = np.sqrt(x2 + z2) / l2 - r2
    bottom = np.sqrt(x2 + y2) / l2 - r1
    return np.where(np.sign(z) * a2 * z2 > k, top, np.where(np.sign(y) * a2 * y2 < k, bottom, side))


def _ellipsoid(p: np.ndarray, c, r) -> np.ndarray:
    """Approximate (bound-preserving) distance to an axis-aligned ellipsoid; iq's k0 * (k0 - 1) / k1."""
    q = (p - np.asarray(c, np.float64)) / np.asarray(r, np.float64)
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / np.asarray(r, np.float64), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum: blends the two surfaces within ``k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def horse_sdf(p: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) of the horse at points ``(..., 3)``; before centring."""
    body = _ellipsoid(p, (0.0, 1.05, 0.0), (0.27, 0.30, 0.62))
    d = _smin(body, _round_cone(p, (0, 1.10, -0.35), (0, 1.05, 0.40), 0.27, 0.27), 0.10)
    # Neck rising forward from the chest, head pointing down and forward, muzzle narrower than the jaw.
    d = _smin(d, _round_cone(p, (0, 1.15, 0.42), (0, 1.62, 0.74), 0.19, 0.11), 0.12)
    d = _smin(d, _round_cone(p, (0, 1.66, 0.78), (0, 1.40, 1.02), 0.125, 0.085), 0.06)
    # Mane: a thin ridge along the top of the neck.
    d = _smin(d, _round_cone(p, (0, 1.30, 0.33), (0, 1.75, 0.70), 0.06, 0.045), 0.05)
    for s in (-1.0, 1.0):
        x = 0.16 * s
        d = _smin(d, _round_cone(p, (0.06 * s, 1.75, 0.72), (0.085 * s, 1.92, 0.66), 0.045, 0.012), 0.03)
        # Front legs: straight, thick forearm, thin cannon.
        d = _smin(d, _round_cone(p, (x, 0.95, 0.40), (x, 0.48, 0.42), 0.11, 0.07), 0.08)
        d = _smin(d, _round_cone(p, (x, 0.48, 0.42), (x, 0.12, 0.43), 0.065, 0.06), 0.03)
        # Hind legs: thigh back to the hock, cannon forward and down.
        d = _smin(d, _round_cone(p, (x, 1.00, -0.40), (x, 0.52, -0.50), 0.14, 0.07), 0.08)
        d = _smin(d, _round_cone(p, (x, 0.52, -0.50), (x, 0.12, -0.44), 0.065, 0.06), 0.03)
        # Hooves: wider at the ground; cut flat at y = 0 below.
        for z in (0.43, -0.44):
            d = _smin(d, _round_cone(p, (x, 0.13, z), (x, -0.02, z + 0.03), 0.065, 0.09), 0.03)
    # Tail: from the croup, hanging down and back.
    d = _smin(d, _round_cone(p, (0, 1.18, -0.60), (0, 0.95, -0.78), 0.07, 0.055), 0.05)
    d = _smin(d, _round_cone(p, (0, 0.95, -0.78), (0, 0.50, -0.84), 0.055, 0.035), 0.03)
    return np.maximum(d, -p[..., 1])  # stand on y = 0


def _split_cells() -> np.ndarray:
    """``(256,)`` bool: cube corner sign patterns whose inside or outside corners are not edge-connected.

    Only such cells hold two surface sheets, which one surface-nets vertex would glue into a non-manifold.
    """
    bad = np.zeros(256, bool)
    for code in range(256):
        for want in (1, 0):
            todo = {k for k in range(8) if (code >> k) & 1 == want}
            seen, stack = set(), [min(todo)] if todo else []
            while stack:
                k = stack.pop()
                seen.add(k)
                stack += [k ^ (1 << b) for b in range(3) if k ^ (1 << b) in todo - seen]
            bad[code] |= seen != todo
    return bad


def _make_manifold(f: np.ndarray, max_iter: int = 50) -> np.ndarray:
    """Move the outside corner nearest the surface of every two-sheet cell inside, until none is left.

    This fills by less than a cell where two sheets nearly touch (a crease of the smooth union); only ever
    filling (never carving) makes the loop terminate.
    """
    bad_code = _split_cells()
    corners = [(i, j, k) for k in (0, 1) for j in (0, 1) for i in (0, 1)]  # bit b <-> corner b
    n = f.shape
    for _ in range(max_iter):
        views = [f[i : n[0] - 1 + i, j : n[1] - 1 + j, k : n[2] - 1 + k] for i, j, k in corners]
        code = sum((v < 0).astype(np.int64) << b for b, v in enumerate(views))
        cells = np.argwhere(bad_code[code])
        if len(cells) == 0:
            return f
        outside = np.stack([v[tuple(cells.T)] for v in views], 1)
        outside = np.where(outside > 0, outside, np.inf)
        pts = np.unique(cells + np.array(corners)[outside.argmin(1)], axis=0)
        f[tuple(pts.T)] = -1e-9
    raise RuntimeError("surface nets: could not remove two-sheet cells")


def surface_nets(
    values: np.ndarray, origin: np.ndarray, spacing: float, sdf=None
) -> tuple[np.ndarray, np.ndarray]:
    """Polygonise the zero level set of a grid ``(nx, ny, nz)`` (negative inside, positive on the border).

    One vertex per cell with a sign change (the mean of its edge crossings), one quad per grid edge with a
    sign change, split into two triangles (no slivers where avoidable), counter-clockwise seen from outside.
    Cells holding two sheets are first resolved by :func:`_make_manifold`: the result is a closed 2-manifold.
    With ``sdf`` (the field as a function of points ``(N, 3)``) vertices are then moved onto its zero set,
    each staying inside its own cell: a smoother surface for the same triangle count.
    """
    f = np.where(values == 0, 1e-9, values)  # no grid value exactly on the surface: no zero-length edge
    f = _make_manifold(f)
    inside = f < 0
    n = np.array(f.shape)
    cell_sum = np.zeros((*(n - 1), 3))
    cell_cnt = np.zeros(tuple(n - 1))
    quads = []
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        f0, f1 = f[tuple(lo)], f[tuple(hi)]
        idx = np.argwhere(inside[tuple(lo)] != inside[tuple(hi)])  # sorted: deterministic
        t = f0[tuple(idx.T)] / (f0[tuple(idx.T)] - f1[tuple(idx.T)])
        pt = idx.astype(np.float64)
        pt[:, axis] += t
        # The four cells around the edge, in counter-clockwise order about +axis.
        u, v = (axis + 1) % 3, (axis + 2) % 3
        cells = np.repeat(idx[:, None, :], 4, axis=1)
        for c, (du, dv) in enumerate(((-1, -1), (0, -1), (0, 0), (-1, 0))):
            cells[:, c, u] += du
            cells[:, c, v] += dv
        flat = cells.reshape(-1, 3)
        np.add.at(cell_sum, tuple(flat.T), np.repeat(pt, 4, axis=0))
        np.add.at(cell_cnt, tuple(flat.T), 1.0)
        flip = ~inside[tuple(lo)][tuple(idx.T)]  # outside -> inside along +axis: the normal points -axis
        cells[flip] = cells[flip][:, ::-1]
        quads.append(cells)
    quads = np.concatenate(quads)
    active = cell_cnt > 0
    vid = np.full(active.shape, -1, np.int64)
    vid[active] = np.arange(active.sum())
    # Keep each vertex a tenth of a cell away from its cell's walls: vertices of different cells are then at
    # least 0.2 cells apart, so no edge is (nearly) zero-length.
    cell = np.argwhere(active)
    local = cell_sum[active] / cell_cnt[active][:, None] - cell
    if sdf is not None:
        for _ in range(4):  # Newton steps x -= f grad f / |grad f|^2 (central differences), in cell units
            x = origin + spacing * (cell + local)
            eps = 1e-4 * spacing
            grad = np.stack([sdf(x + eps * ax) - sdf(x - eps * ax) for ax in np.eye(3)], 1) / (2 * eps)
            step = sdf(x)[:, None] * grad / np.maximum((grad * grad).sum(1, keepdims=True), 1e-12)
            local = np.clip(local - step / spacing, 0.0, 1.0)
    local = np.clip(local, 0.1, 0.9)
    verts = origin + spacing * (cell + local)
    q = vid[tuple(quads.reshape(-1, 3).T)].reshape(-1, 4)
    split_a, split_b = q[:, [[0, 1, 2], [0, 2, 3]]], q[:, [[0, 1, 3], [1, 2, 3]]]
    # Split each quad along the diagonal whose smaller triangle is larger (no slivers where avoidable).
    a = _tri_area(verts, split_a).min(1) >= _tri_area(verts, split_b).min(1)
    return verts, np.where(a[:, None, None], split_a, split_b).reshape(-1, 3)


def _tri_area(v: np.ndarray, tri: np.ndarray) -> np.ndarray:
    p = v[tri]
    return 0.5 * np.linalg.norm(np.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]), axis=-1)


def build_horse(spacing: float = SPACING) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` float32 and faces ``(F, 3)`` int64 of the horse (centred in x/z, on y = 0)."""
    lo = np.array([-0.45, -0.02, -1.05])
    hi = np.array([0.45, 2.05, 1.25])
    # Grid offset by a third of a step so no sample lies on y = 0 (the flat cut) or on the symmetry plane.
    origin = lo - spacing / 3.0
    counts = np.ceil((hi - origin) / spacing).astype(int) + 1
    axes = [origin[i] + spacing * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    verts, faces = surface_nets(horse_sdf(grid), origin, spacing, horse_sdf)
    bmin, bmax = verts.min(0), verts.max(0)
    verts = verts - np.array([(bmin[0] + bmax[0]) / 2, bmin[1], (bmin[2] + bmax[2]) / 2])
    return verts.astype(np.float32), faces.astype(np.int64)


def main() -> None:
    import trimesh

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, default=SPACING)
    args = ap.parse_args()
    v, f = build_horse(args.spacing)
    mesh = trimesh.Trimesh(v, f, process=False)
    ok = mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    print(f"{len(v)} vertices, {len(f)} triangles, watertight+consistent+positive volume: {ok}")
    print(f"extent (x, y, z): {np.round(v.max(0) - v.min(0), 3).tolist()}")
    if not ok:
        raise SystemExit("horse is not a closed, outward-oriented manifold")
    data = mesh.export(file_type="ply", encoding="binary")
    for out in (ROOT / "models" / "horse.ply", ROOT / "torchenv" / "render" / "data" / "horse.ply"):
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(data)
        print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
