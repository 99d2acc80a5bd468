"""Benchmark of the deferred-shading demo: stage timings and the accuracy figures of issue 4.

    python scripts/bench_demo.py            # full run (a few minutes on 2 cores)
    python scripts/bench_demo.py --quick    # smaller sizes, for a smoke test

Writes ``docs/bench_demo.json`` and prints a table:

* timings: bake (6 x S^2 procedural cube), cube -> equirect (first call, with its grid, and cached), pyramids,
  rasterization per view (the 5k horse at 1024^2, and the 97k scan of ``../shared/data/mesh/horse.ply`` if
  present), shading per demo mode at the demo's size, and the whole ``torchenv demo`` command (a subprocess:
  start-up and imports included);
* mirror sphere: PSNR of each shaded pixel against a direct lookup along the analytic reflection of its ray
  (exact ray-sphere G-buffer, and the rasterized icosphere), on a smooth closed-form environment (linear, peak 1)
  and on the demo's environment (tone-mapped, peak 1);
* cube vs equirect: PSNR (tone-mapped, over the horse) between the two renders at the default sizes, and as the
  equirect map grows (heights 256 ... 2048 from the 6 x 1024^2 cube), with no LOD and with per-pixel LOD (the
  JSON keys keep the demo's mode name ``radial``);
* per-object LOD on the flat-shaded horse: median per-pixel level on facet edges vs facet interiors, and the
  per-object levels (flat and smooth);
* the Orange Book: its level on its seam line vs beside it, and its PSNR against ours.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchenv.app.demo import DEMO_MODES, demo_camera  # noqa: E402
from torchenv.core.conversion import cube_to_equirect  # noqa: E402
from torchenv.core.geometry import equirect_dirs  # noqa: E402
from torchenv.core.mip import cube_mip_chain, naive_pyramid, pole_aware_pyramid  # noqa: E402
from torchenv.core.procedural import default_cube_map  # noqa: E402
from torchenv.core.sampling import radial_sample  # noqa: E402
from torchenv.render.mesh import default_horse, load_mesh, make_sphere, normalize_mesh, vertex_normals  # noqa: E402
from torchenv.render.raster import Camera, rasterize  # noqa: E402
from torchenv.render.shading import (  # noqa: E402
    DeferredShading,
    ShadingEnvironment,
    _forward_diff,
    orange_book_coords,
    reflection_lod,
    shade,
)
from torchenv.render.tonemap import tonemap  # noqa: E402
from torchenv.testing.reference import psnr, smooth_env, sphere_gbuffer  # noqa: E402

SCAN = ROOT.parent / "shared" / "data" / "mesh" / "horse.ply"


def timed(fn, repeat: int = 1):
    """``(result, median seconds)`` of ``repeat`` calls."""
    ts, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return out, sorted(ts)[len(ts) // 2]


def facet_masks(g):
    """Inside pixels with a 4-neighbour (inside) on another face, and inside pixels with none."""
    fid, inside = g.face_id[:, 0], g.mask[:, 0] > 0.5
    edge = torch.zeros_like(inside)
    for dim in (1, 2):
        n = fid.shape[dim]
        d = (fid.narrow(dim, 1, n - 1) != fid.narrow(dim, 0, n - 1)) & inside.narrow(dim, 1, n - 1) & \
            inside.narrow(dim, 0, n - 1)
        edge.narrow(dim, 1, n - 1).logical_or_(d)
        edge.narrow(dim, 0, n - 1).logical_or_(d)
    return edge & inside, inside & ~edge


def bench(quick: bool) -> dict:
    env_size = 256 if quick else 1024
    size, views = (128, 2) if quick else (256, 4)
    raster_size = 256 if quick else 1024
    res: dict = {"env_size": env_size, "demo_size": size, "views": views, "threads": torch.get_num_threads(),
                 "machine": platform.processor() or platform.machine(), "torch": torch.__version__}
    t = {}
    # ---- start-up stages
    cube, t["bake"] = timed(lambda: default_cube_map(env_size))
    equirect, t["cube_to_radial_first"] = timed(lambda: cube_to_equirect(cube, env_size))
    _, t["cube_to_radial_cached"] = timed(lambda: cube_to_equirect(cube, env_size), 3)
    env = ShadingEnvironment(equirect=equirect, cube=cube)
    _, t["pyramid_pole_aware"] = timed(lambda: pole_aware_pyramid(equirect))
    _, t["pyramid_box"] = timed(lambda: naive_pyramid(equirect))
    _, t["pyramid_cube"] = timed(lambda: cube_mip_chain(cube))
    for k in ("radial", "box", "cube"):
        env.pyramid(k)
    # ---- rasterization
    horse = normalize_mesh(default_horse())
    cam4 = demo_camera(4)
    vn = vertex_normals(horse)
    reps = 1 if quick else 3
    _, sec = timed(lambda: rasterize(horse.vertices, horse.faces, cam4, raster_size, raster_size, vn), reps)
    t[f"raster_horse5k_{raster_size}_per_view"] = sec / 4
    res["horse_faces"] = int(horse.faces.shape[0])
    if SCAN.is_file():
        scan, t["load_scan97k"] = timed(lambda: normalize_mesh(load_mesh(SCAN)))
        res["scan_faces"] = int(scan.faces.shape[0])
        svn = vertex_normals(scan)
        cam1 = demo_camera(1)
        _, t[f"raster_scan97k_{raster_size}_per_view"] = timed(
            lambda: rasterize(scan.vertices, scan.faces, cam1, raster_size, raster_size, svn), reps)
    # ---- shading per mode at the demo size
    cam = demo_camera(views)
    rays = cam.rays(size, size)
    smooth = rasterize(horse.vertices, horse.faces, cam, size, size, vn)
    flat = rasterize(horse.vertices, horse.faces, cam, size, size)
    frames = {}
    for m in DEMO_MODES:
        g = flat if m.flat else smooth
        mod = DeferredShading(env, **m.options)
        with torch.no_grad():
            frames[m.name], t[f"shade_{m.name}"] = timed(lambda mod=mod, g=g: mod(g.normal, g.mask, rays), 3)
    t["shade_all_modes"] = sum(v for k, v in t.items() if k.startswith("shade_") and k != "shade_all_modes")
    res["seconds"] = {k: round(v, 4) for k, v in t.items()}

    acc: dict = {}
    # ---- mirror sphere
    sph_cam = Camera.look_at((0.0, 0.4, 3.0), (0.0, 0.0, 0.0), fov_y_deg=45.0)
    normal, mask, srays, r_true = sphere_gbuffer(sph_cam, 256)
    inside = mask[0, 0] > 0
    ico = make_sphere(5)
    g_ico = rasterize(ico.vertices, ico.faces, sph_cam, 256, 256, ico.vertices)
    both = inside & (g_ico.mask[0, 0] > 0.5)
    smooth_map = smooth_env(equirect_dirs(512, dtype=torch.float64)).permute(2, 0, 1)[None].float()
    want = radial_sample(smooth_map.double(), r_true)[0]
    acc["mirror_sphere_smooth_env_analytic_db"] = psnr(shade(normal, mask, srays, smooth_map)[0], want, inside)
    acc["mirror_sphere_smooth_env_icosphere5_db"] = psnr(shade(g_ico.normal, g_ico.mask, srays, smooth_map)[0], want,
                                                         both)
    sky_want = tonemap(radial_sample(equirect.double(), r_true))[0]
    acc["mirror_sphere_sky_analytic_db"] = psnr(tonemap(shade(normal, mask, srays, equirect))[0], sky_want, inside)
    acc["mirror_sphere_sky_icosphere5_db"] = psnr(tonemap(shade(g_ico.normal, g_ico.mask, srays, equirect))[0],
                                                  sky_want, both)
    # ---- cube vs equirect
    shown = {k: tonemap(v) for k, v in frames.items()}
    acc["cube_vs_radial_default_db"] = {"object": psnr(shown["cube"], shown["radial"], smooth.mask),
                                        "frame": psnr(shown["cube"], shown["radial"])}
    cube_px = tonemap(shade(smooth.normal, smooth.mask, rays, env.pyramid("cube"), "cube", "pixel"))
    grow = {}
    for h in ((64, 128, 256, 512) if quick else (256, 512, 1024, 2048)):
        equi = cube_to_equirect(cube, h, "area" if h < env_size else "bilinear")
        pyr = pole_aware_pyramid(equi)
        none = tonemap(shade(smooth.normal, smooth.mask, rays, pyr))
        px = tonemap(shade(smooth.normal, smooth.mask, rays, pyr, lod="pixel"))
        grow[str(h)] = {"no_lod_object": psnr(none, shown["cube"], smooth.mask),
                        "no_lod_frame": psnr(none, shown["cube"]),
                        "pixel_lod_object": psnr(px, cube_px, smooth.mask)}
    acc["cube_vs_radial_by_radial_height_db"] = grow
    # ---- per-object vs per-pixel LOD on the flat-shaded horse
    h0 = equirect.shape[-2]
    edge, interior = facet_masks(flat)
    lvl = reflection_lod(flat.normal, flat.mask, rays, h0, "pixel", 2.0)
    acc["facets_bias2"] = {
        "pixel_level_median_edges": lvl[edge].median().item(),
        "pixel_level_median_interiors": lvl[interior].median().item(),
        "edge_pixels": int(edge.sum()), "interior_pixels": int(interior.sum()),
        "object_level_flat": [round(x, 3) for x in reflection_lod(flat.normal, flat.mask, rays, h0, "object",
                                                                   2.0).tolist()],
        "object_level_smooth": [round(x, 3) for x in reflection_lod(smooth.normal, smooth.mask, rays, h0,
                                                                     "object", 2.0).tolist()],
    }
    # ---- Orange Book: seam line on the mirror sphere seen from -X
    ob_cam = Camera.look_at((-3.0, 0.2, 0.3), (0.0, 0.0, 0.0), fov_y_deg=45.0)
    n2, m2, r2, rt2 = sphere_gbuffer(ob_cam, 256)
    in2 = m2[0, 0] > 0
    s = orange_book_coords(rt2.float())[0, ..., 0][None, ..., None]
    jump = (torch.maximum(_forward_diff(s, 2).abs(), _forward_diff(s, 1).abs())[0, ..., 0] > 0.5) & in2
    dil = lambda x, k: torch.nn.functional.max_pool2d(x[None, None].float(), k, 1, k // 2)[0, 0].bool()  # noqa: E731
    beside = in2 & dil(jump, 7) & ~dil(jump, 3)
    book = reflection_lod(n2, m2, r2, h0, "pixel", lookup="orange-book")[0]
    ours = reflection_lod(n2, m2, r2, h0, "pixel")[0]
    acc["orange_book_seam"] = {
        "line_pixels": int(jump.sum()), "coarsest_level": len(env.pyramid("box")) - 1,
        "book_level_on_line_median": book[jump].median().item(),
        "book_level_beside_median": book[beside].median().item(),
        "ours_level_on_line_median": ours[jump].median().item(),
        "ours_level_beside_median": ours[beside].median().item(),
    }
    acc["orange_book_vs_ours_horse_db"] = psnr(shown["orange_book"], shown["ours"], smooth.mask)
    res["accuracy"] = acc
    # ---- the whole command, as a user runs it
    if not quick:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "torchenv.app.cli", "demo", "--out", f"{tmp}/demo", "--quiet"],
                           cwd=ROOT, check=True)
            res["seconds"]["demo_command_total"] = round(time.perf_counter() - t0, 2)
            summary = json.loads(Path(f"{tmp}/demo/summary.json").read_text())
            res["demo_command_stages"] = summary["seconds"]
    return res


def table(res: dict) -> str:
    rows = [f"{'stage':<44}{'seconds':>10}"]
    rows += [f"{k:<44}{v:>10.3f}" for k, v in res["seconds"].items()]
    a = res["accuracy"]
    rows.append("")
    rows += [f"{k:<44}{a[k]:>10.1f}" for k in a if k.startswith("mirror_sphere")]
    d = a["cube_vs_radial_default_db"]
    rows.append(f"{'cube vs equirect, default sizes (object/frame)':<44}{d['object']:>10.1f}{d['frame']:>8.1f}")
    rows.append(f"{'equirect height: no LOD obj / frame / pixel LOD obj':<44}")
    for h, v in a["cube_vs_radial_by_radial_height_db"].items():
        rows.append(f"{'  ' + h:<44}{v['no_lod_object']:>10.1f}{v['no_lod_frame']:>8.1f}{v['pixel_lod_object']:>8.1f}")
    f = a["facets_bias2"]
    rows.append(f"{'flat horse, bias 2: pixel level edges/inside':<44}{f['pixel_level_median_edges']:>10.2f}"
                f"{f['pixel_level_median_interiors']:>8.2f}")
    rows.append(f"{'  per-object level flat / smooth (view 0)':<44}{f['object_level_flat'][0]:>10.2f}"
                f"{f['object_level_smooth'][0]:>8.2f}")
    o = a["orange_book_seam"]
    rows.append(f"{'Orange Book level on seam / beside':<44}{o['book_level_on_line_median']:>10.2f}"
                f"{o['book_level_beside_median']:>8.2f}")
    rows.append(f"{'ours level on that line / beside':<44}{o['ours_level_on_line_median']:>10.2f}"
                f"{o['ours_level_beside_median']:>8.2f}")
    rows.append(f"{'Orange Book vs ours on the horse (dB)':<44}{a['orange_book_vs_ours_horse_db']:>10.1f}")
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    p.add_argument("--out", default=str(ROOT / "docs"), help="directory of bench_demo.json")
    args = p.parse_args()
    res = bench(args.quick)
    print(table(res))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "bench_demo_quick.json" if args.quick else "bench_demo.json"
    (out / name).write_text(json.dumps(res, indent=1, default=lambda x: None if x != x else x))
    print(f"wrote {out / name}")


if __name__ == "__main__":
    main()
