"""Benchmark: the sampled ``specular="importance"`` mode against an exact quadrature, and its time against the
split-sum's, side by side in one run.

    python scripts/bench_importance.py                 # several minutes on 2 cores (the references dominate)
    python scripts/bench_importance.py --quick         # one HDRI, a 24 x 24 sphere, 256 x 256 timing
    python scripts/bench_importance.py --data DIR      # the real HDRIs from DIR (default: ../shared/data/hdri)

Writes ``docs/bench_importance.json``.

**Accuracy.** The exact unit sphere (:func:`torchenv.testing.reference.sphere_gbuffer`) seen from 3 units,
``size x size`` pixels, a conductor with ``F = 1`` (``albedo = metallic = 1``, so ``F0 = 1`` and no diffuse
term), under real HDRIs (512 x 256, Poly Haven via ``../shared/data``). The reference is the exact integral of
the map as stored (piecewise constant per texel) against the BRDF of :mod:`torchenv.light.microfacet`: for every
pixel the sum over all 131,072 texels of ``L D V (n.l) omega`` in float64. Its error is the BRDF's variation
inside one texel (0.7 degrees; the lobe at ``r = 0.3`` is ~10 degrees wide). Measure: log-PSNR over the sphere,
``10 log10(max(log1p(ref))^2 / mean((log1p(x) - log1p(ref))^2))`` (the HDR peaks of a sun do not swamp it).
Rows: ``specular="importance"`` with ``N = 4 ... 128`` (its lod bias swept once at ``N = 32``), and the
split-sum (``DeferredShading`` defaults, the table of this checkout) for context.

**Time.** A 512 x 512 sphere G-buffer (per-pixel roughness ramp, metallic halves, albedo), the environment's
pyramid, prepared texture and :class:`~torchenv.render.shading.ImageLighting` made once and not timed; the
split-sum and the importance mode (``N = 8, 32``) timed in turn in each round (interleaved); the ratio is the
median of the per-round ratios. Float32, no grad, CPU (the fused lookup kernel).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median, paired_ratio  # noqa: E402

from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle  # noqa: E402
from torchenv.io import read_equirect  # noqa: E402
from torchenv.light.importance import DEFAULT_LOD_BIAS  # noqa: E402
from torchenv.light.microfacet import ggx_ndf, visibility  # noqa: E402
from torchenv.render.raster import orbit_cameras  # noqa: E402
from torchenv.render.shading import ShadingEnvironment, shade  # noqa: E402
from torchenv.testing.reference import sphere_gbuffer  # noqa: E402


def exact_specular(equi: torch.Tensor, n: torch.Tensor, v: torch.Tensor, r: float, chunk: int = 32) -> torch.Tensor:
    """``(P, C)`` float64: ``sum_texels L D V (n.l) omega`` (F = 1) for unit normals / views ``(P, 3)``."""
    h = equi.shape[-2]
    d = equirect_dirs(h, dtype=torch.float64).reshape(-1, 3)
    omega = equirect_texel_solid_angle(h).view(-1, 1).expand(h, 2 * h).reshape(-1)
    lw = equi[0].double().reshape(equi.shape[1], -1).T * omega[:, None]
    a = r * r
    out = torch.zeros(n.shape[0], equi.shape[1], dtype=torch.float64)
    for i in range(0, n.shape[0], chunk):
        nc, vc = n[i : i + chunk], v[i : i + chunk]
        nl = nc @ d.T
        nv = (nc * vc).sum(-1, keepdim=True).expand_as(nl)
        hv = d[None] + vc[:, None]
        hv = hv / hv.norm(dim=-1, keepdim=True)
        nh = (hv * nc[:, None]).sum(-1)
        out[i : i + chunk] = (ggx_ndf(nh, a) * visibility(nl, nv, a) * nl.clamp_min(0)) @ lw
    return out


def log_psnr(x: torch.Tensor, ref: torch.Tensor) -> float:
    lx, lr = torch.log1p(x.double().clamp_min(0)), torch.log1p(ref)
    return float(10 * torch.log10(lr.max() ** 2 / ((lx - lr) ** 2).mean()))


def accuracy(equi: torch.Tensor, size: int, roughness: tuple[float, ...], samples: tuple[int, ...]) -> dict:
    env = ShadingEnvironment(equirect=equi)
    cam = orbit_cameras(1, radius=3.0, elevation_deg=10.0, fov_y_deg=45.0)
    normal, mask, rays, _ = sphere_gbuffer(cam, size)
    inside = mask[0, 0] > 0.5
    n = torch.nn.functional.normalize(normal[0].permute(1, 2, 0)[inside].double(), dim=-1)
    v = -rays[0][inside].double()
    tex, lit = env.prepared("radial"), env.lighting()
    out: dict = {"pixels": int(inside.sum())}
    for r in roughness:
        t0 = time.perf_counter()
        ref = exact_specular(equi, n, v, r)
        row: dict = {"reference_seconds": round(time.perf_counter() - t0, 1)}

        def db(img: torch.Tensor, ref: torch.Tensor = ref) -> float:
            return round(log_psnr(img[0].permute(1, 2, 0)[inside], ref), 2)

        kw = dict(albedo=1.0, roughness=r, metallic=1.0, background=False)
        with torch.no_grad():
            row["split_sum_db"] = db(shade(normal, mask, rays, tex, lighting=lit, **kw))
            row["importance_db"] = {N: db(shade(normal, mask, rays, tex, lighting=lit, specular="importance",
                                                samples=N, **kw)) for N in samples}
            if 32 in samples:
                from torchenv.light import importance as imp

                sweep = {}
                for bias in (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0):
                    nf = torch.nn.functional.normalize(normal.permute(0, 2, 3, 1), dim=-1)
                    s, t = imp.importance_specular(tex, nf, -rays, r, 32, bias)
                    sweep[bias] = db(s + t)
                row["importance_n32_by_lod_bias"] = sweep
        out[r] = row
        print(r, row, flush=True)
    return out


def timing(equi: torch.Tensor, size: int, repeat: int) -> dict:
    env = ShadingEnvironment(equirect=equi)
    tex, lit = env.prepared("radial"), env.lighting()
    cam = orbit_cameras(1, radius=1.6, elevation_deg=20.0, fov_y_deg=60.0)
    normal, mask, rays, _ = sphere_gbuffer(cam, size)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    rough = xx.view(1, 1, size, size).contiguous()
    metal = (yy > 0.5).float().view(1, 1, size, size)
    albedo = torch.stack([0.9 * torch.ones_like(xx), 0.6 + 0.2 * yy, 0.2 + 0.1 * xx]).unsqueeze(0)
    kw = dict(albedo=albedo, roughness=rough, metallic=metal, lighting=lit)
    with torch.no_grad():
        fns = {"split_sum": lambda: shade(normal, mask, rays, tex, **kw)}
        for n in (8, 32):
            fns[f"importance_n{n}"] = lambda n=n: shade(normal, mask, rays, tex, specular="importance", samples=n,
                                                         **kw)
        # One roughness for the whole image: the split-sum then reads two prefiltered levels, not per-pixel ones.
        kw1 = dict(kw, roughness=0.5)
        fns["split_sum_scalar_roughness"] = lambda: shade(normal, mask, rays, tex, **kw1)
        fns["importance_n32_scalar_roughness"] = lambda: shade(normal, mask, rays, tex, specular="importance",
                                                               samples=32, **kw1)
        times = interleaved_times(fns, repeat)
    return {
        "gbuffer": f"{size}x{size} unit sphere, coverage {float(mask.mean()):.1%}, per-pixel roughness/metallic/albedo",
        "seconds_median": {k: round(median(v), 4) for k, v in times.items()},
        "ratio_to_split_sum": {k: round(paired_ratio(times, k, "split_sum"), 2) for k in ("importance_n8",
                                                                                          "importance_n32")},
        "ratio_to_split_sum_scalar_roughness": round(paired_ratio(times, "importance_n32_scalar_roughness",
                                                                  "split_sum_scalar_roughness"), 2),
        "ms_per_megapixel": {k: round(1e3 * median(v) / (size * size / 1e6), 1) for k, v in times.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "hdri")
    ap.add_argument("--size", type=int, default=32, help="sphere size of the accuracy part")
    ap.add_argument("--maps", default="sunset,city")
    args = ap.parse_args()
    torch.set_num_threads(2)
    maps = args.maps.split(",")[:1] if args.quick else args.maps.split(",")
    if not args.data.is_dir():
        sys.exit(f"no HDRIs at {args.data} (pass --data DIR)")
    result: dict = {
        "machine": {"platform": platform.platform(), "threads": torch.get_num_threads(), "torch": torch.__version__},
        "lod_bias": DEFAULT_LOD_BIAS,
        "accuracy": {},
    }
    samples = (8, 32) if args.quick else (4, 8, 16, 32, 64, 128)
    roughness = (0.3,) if args.quick else (0.3, 0.6)
    size = 24 if args.quick else args.size
    for name in maps:
        equi = read_equirect(args.data / f"{name}.exr").float()
        equi = equi if equi.dim() == 4 else equi[None]
        result["accuracy"][name] = accuracy(equi, size, roughness, samples)
    equi = read_equirect(args.data / f"{maps[0]}.exr").float()
    result["timing"] = timing(equi if equi.dim() == 4 else equi[None], 256 if args.quick else 512,
                              3 if args.quick else 7)
    print(json.dumps(result["timing"], indent=1))
    out = ROOT / "docs" / "bench_importance.json"
    out.write_text(json.dumps(result, indent=1, default=str) + "\n")
    print("wrote", out)


if __name__ == "__main__":
    main()
