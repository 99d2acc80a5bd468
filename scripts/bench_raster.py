"""Time :func:`torchenv.render.raster.rasterize` at 1024 x 1024 (one view) on the built-in and the scanned horse.

Usage (from the repository root, or with the package installed):
``PYTHONPATH=. python scripts/bench_raster.py [--size 1024] [--views 1] [--radius 3] [--repeat 5]``.
Meshes are normalised into the unit sphere and seen from ``--radius`` (3: the mesh fills the frame height;
1.5: a close-up covering most pixels). Prints the best of ``--repeat`` runs after one warm-up. The scanned
horse is read from ``../shared/data/mesh/horse.ply`` (beside the repository) if present.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from torchenv.render.mesh import Mesh, default_horse, load_mesh, normalize_mesh, vertex_normals
from torchenv.render.raster import orbit_cameras, rasterize

SCAN = Path(__file__).resolve().parents[2] / "shared" / "data" / "mesh" / "horse.ply"


def bench(name: str, mesh: Mesh, size: int, views: int, radius: float, repeat: int) -> None:
    mesh = normalize_mesh(mesh)
    normals = vertex_normals(mesh)
    cam = orbit_cameras(views, radius=radius, elevation_deg=20.0, fov_y_deg=40.0)
    rasterize(mesh.vertices, mesh.faces, cam, size, size, normals)  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        g = rasterize(mesh.vertices, mesh.faces, cam, size, size, normals)
        best = min(best, time.perf_counter() - t)
    cover = g.mask.mean().item()
    tris = mesh.faces.shape[0]
    print(f"{name}: {tris} triangles, {views} view(s) of {size}x{size}: {best:.3f} s (coverage {cover:.1%})")


def main() -> None:
    ap = argparse.ArgumentParser(description="rasterizer timings")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--radius", type=float, default=3.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    bench("built-in horse", default_horse(), args.size, args.views, args.radius, args.repeat)
    if SCAN.is_file():
        bench("scanned horse", load_mesh(SCAN), args.size, args.views, args.radius, args.repeat)
    else:
        print(f"scanned horse not found at {SCAN}: skipped")


if __name__ == "__main__":
    main()
