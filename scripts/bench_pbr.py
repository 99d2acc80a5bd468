"""Benchmark: PBR deferred shading against mirror shading of the same G-buffer, side by side in one run.

    python scripts/bench_pbr.py            # about half a minute on 2 cores
    python scripts/bench_pbr.py --quick    # 256 x 256, fewer rounds (a smoke test)

Writes ``docs/bench_pbr.json``.

G-buffer: the exact unit sphere (:func:`torchenv.testing.reference.sphere_gbuffer`) seen from 1.6 units, so that it
covers most of a 1024 x 1024 frame; per-pixel roughness (a smooth ramp over [0, 1]), metallic (two halves) and
albedo buffers. Environment: the embedded default sky as a 512 x 1024 map; the pyramid (mirror) and the
:class:`~torchenv.render.shading.ImageLighting` (PBR: SH order 2, six prefiltered levels, 64^2 LUT) are made once
by the :class:`~torchenv.render.shading.ShadingEnvironment` and not timed. Both modules run in turn in each round
(interleaved); the ratio is the median of the per-round ratios. Also timed: PBR with a scalar roughness, and the
parts (SH irradiance, the specular lookup, the LUT lookup the shading uses, one ``grid_sample``, and
``torchenv.light.brdf_lut_sample``, the same values by gathers, for comparison).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median, paired_ratio  # noqa: E402

from torchenv.core.conversion import cube_to_equirect  # noqa: E402
from torchenv.core.procedural import default_cube_map  # noqa: E402
from torchenv.light.brdf import brdf_lut_sample  # noqa: E402
from torchenv.light.sh import sh_eval  # noqa: E402
from torchenv.light.specular import specular_sample  # noqa: E402
from torchenv.render.raster import orbit_cameras  # noqa: E402
from torchenv.render.shading import DeferredShading, ShadingEnvironment, _lut_lookup, reflect  # noqa: E402
from torchenv.testing.reference import sphere_gbuffer  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    size = 256 if args.quick else 1024
    repeat = 3 if args.quick else 9
    equi = cube_to_equirect(default_cube_map(256), 512)
    env = ShadingEnvironment(equirect=equi)
    mirror = DeferredShading(env)
    pbr = DeferredShading(env)
    cam = orbit_cameras(1, radius=1.6, elevation_deg=20.0, fov_y_deg=60.0)
    normal, mask, rays, _ = sphere_gbuffer(cam, size)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    rough = xx.view(1, 1, size, size).contiguous()
    metal = (yy > 0.5).float().view(1, 1, size, size)
    albedo = torch.stack([0.9 * torch.ones_like(xx), 0.6 + 0.2 * yy, 0.2 + 0.1 * xx]).unsqueeze(0)
    lit = env.lighting()
    n = torch.nn.functional.normalize(normal.permute(0, 2, 3, 1), dim=-1)
    r = reflect(rays, n)
    nv = (rays * n).sum(-1).abs()
    with torch.no_grad():
        fns = {
            "mirror": lambda: mirror(normal, mask, rays),
            "pbr": lambda: pbr(normal, mask, rays, albedo=albedo, roughness=rough, metallic=metal),
            "pbr_scalar_roughness": lambda: pbr(normal, mask, rays, albedo=albedo, roughness=0.5, metallic=metal),
            "part_sh_irradiance": lambda: sh_eval(lit.irradiance, n),
            "part_specular_sample": lambda: specular_sample(lit.specular, r, rough[:, 0]),
            "part_lut_lookup_used": lambda: _lut_lookup(lit.lut, nv, rough[:, 0]),
            "part_brdf_lut_sample_for_comparison": lambda: brdf_lut_sample(lit.lut, nv, rough[:, 0]),
        }
        times = interleaved_times(fns, repeat)
    ratio = paired_ratio(times, "pbr", "mirror")
    result = {
        "machine": {"platform": platform.platform(), "threads": torch.get_num_threads(), "torch": torch.__version__},
        "gbuffer": f"{size}x{size} unit sphere, coverage {float(mask.mean()):.1%}, per-pixel roughness/metallic/albedo",
        "environment": "default sky 512x1024; pyramid and ImageLighting made once (not timed)",
        "seconds_median": {k: median(v) for k, v in times.items()},
        "seconds_best": {k: min(v) for k, v in times.items()},
        "ratio_pbr_to_mirror": ratio,
        "ratio_pbr_scalar_roughness_to_mirror": paired_ratio(times, "pbr_scalar_roughness", "mirror"),
        "targets": [{"target": "PBR shading of a 1024x1024 G-buffer <= 3x the mirror shading",
                     "value": f"{ratio:.2f}x", "met": ratio <= 3.0 and size == 1024}],
    }
    for k, v in result["seconds_median"].items():
        print(f"{k}: {v * 1e3:.1f} ms (best {result['seconds_best'][k] * 1e3:.1f} ms)")
    print(f"PBR / mirror: {ratio:.2f}x")
    out = ROOT / "docs" / "bench_pbr.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
