"""torchenv's Monte-Carlo reference against Mitsuba 3 (``pip install -e .[bench]``): log-PSNR and energy ratio.

Scenes, frame conversions and materials: ``scripts/mitsuba_scenes.py`` (its docstring). For each (scene, material,
roughness) Mitsuba's path tracer (``path``, ``max_depth = 2``, 4096 spp, along torchenv's own pixel-centre rays)
is compared with ``monte_carlo_shade`` on torchenv's G-buffer of the same camera, with Mitsuba's masking term
(``"smith-separable"``) and torchenv's default (``"smith"``, height-correlated):

* log-PSNR: ``10 log10(peak^2 / mean((log1p(ours) - log1p(mitsuba))^2))`` over the object's pixels and the three
  channels, ``peak = max log1p(mitsuba)`` there;
* energy ratio: mean radiance over the object's pixels, ours over Mitsuba's.

The sphere carries the targets (convex: nothing occludes its own lighting). The horse is reported as is:
Mitsuba's shadow rays see its self-occlusion (legs, belly, neck), which deferred image-based shading ignores, so
its ratio above 1 is that occlusion, not an error of either renderer.

Also measured: the Monte-Carlo error against the number of samples (one seed against an independent seed at the
largest count), and the per-pixel standard error it returns. Writes ``docs/bench_mitsuba.json`` and prints a
table. Run (about 35 min on 2 busy cores; renders, Mitsuba's and ours, are cached under ``out/mitsuba/``)::

    DRJIT_LIBLLVM_PATH=/path/to/libLLVM.so nice python scripts/bench_mitsuba.py --samples 16384

``DRJIT_LIBLLVM_PATH`` only where the system's LLVM is too old for Dr.Jit (LLVM 14/15 fail to compile its
kernels: "Cannot select ... fminimum"); any LLVM >= 16 shared library works (here: the Rust toolchain's).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import mitsuba_scenes as ms  # noqa: E402

from torchenv.light import EnvironmentSampler, monte_carlo_shade  # noqa: E402

ITEMS = [("sphere", "conductor", r) for r in (0.1, 0.3, 0.6, 1.0)] + \
        [("sphere", "gold", r) for r in (0.3, 0.6)] + \
        [("sphere", "plastic", r) for r in (0.1, 0.3, 0.6, 1.0)] + \
        [("horse", "conductor", 0.3), ("horse", "plastic", 0.3)]


def ours(scene: str, albedo, metallic: float, r: float, samples: int, masking: str, seed: int = 1,
         size: int = ms.SIZE, error: bool = False):
    """monte_carlo_shade on the scene's G-buffer: ``(s, s, 3)`` float64 numpy (and its standard error), seconds."""
    env, env_name = ms.environment()
    key = ms._key(scene=scene, albedo=list(albedo), metallic=metallic, r=r, samples=samples, masking=masking,
                  seed=seed, size=size, env=env_name, eye=ms.EYE, fov=ms.FOV_Y, error=error)
    path = ms.CACHE / f"ours_{scene}_{key}.npz"
    if path.is_file():
        z = np.load(path)
        return z["image"], (z["stderr"] if error else None), float(z["seconds"])
    g = ms.gbuffer(scene, size)
    normal, mask, rays = g["normal"].float(), g["mask"].float(), g["rays"].float()
    alb = torch.tensor(albedo, dtype=torch.float32).view(1, 3, 1, 1).expand(1, 3, size, size)
    t0 = time.perf_counter()
    with torch.no_grad():
        res = monte_carlo_shade(EnvironmentSampler(env), env, normal, mask, rays, alb, r, metallic, samples=samples,
                                generator=torch.Generator().manual_seed(seed), masking=masking, return_error=error)
    seconds = time.perf_counter() - t0
    img, err = res if error else (res, torch.zeros_like(res))
    img, err = img[0].permute(1, 2, 0).double().numpy(), err[0].permute(1, 2, 0).double().numpy()
    ms.CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(path, image=img, stderr=err, seconds=seconds)
    return img, (err if error else None), seconds


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        return platform.processor()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=1 << 16, help="monte_carlo_shade samples (default 2^16)")
    ap.add_argument("--spp", type=int, default=ms.SPP)
    ap.add_argument("--size", type=int, default=ms.SIZE)
    ap.add_argument("--out", default=str(ms.ROOT / "docs" / "bench_mitsuba.json"))
    args = ap.parse_args()
    # One torch thread: on this machine's 2 shared, busy cores two threads ran the shading 13x slower.
    torch.set_num_threads(1)
    import mitsuba as mi

    ms._mi()
    frames = ms.check_frames()
    bsdfs = ms.check_bsdfs()
    print(f"map frames: texel centres through Mitsuba's emitter within {frames['texel_centre_max_rel_diff']:.1e}; "
          f"{100 * frames['marked_texel_fraction']:.1f}% of its samples of a one-texel map in that texel")
    print(f"BSDFs: Mitsuba vs torchenv smith-separable, largest relative difference {max(bsdfs.values()):.1e}")
    rows = []
    print(f"{'scene':7} {'material':9} {'r':>4} {'masking':15} {'log-PSNR':>9} {'energy':>7} {'ours s':>7} "
          f"{'mitsuba s':>9}")
    for scene, material, r in ITEMS:
        ref = ms.reference([(scene, material, r)], args.spp, args.size)[0]
        maskings = ["smith-separable", "smith"] if material == "conductor" or r == 0.3 else ["smith-separable"]
        for masking in maskings:
            img, _, sec = ours(scene, ref["albedo"], ref["metallic"], r, args.samples, masking, size=args.size)
            row = dict(scene=scene, material=material, roughness=r, masking=masking,
                       log_psnr_db=ms.log_psnr(img, ref["image"], ref["mask"]),
                       energy_ratio=ms.energy_ratio(img, ref["image"], ref["mask"]), ours_seconds=sec,
                       mitsuba_seconds=ref["seconds"], pixels=int(ref["mask"].sum()),
                       mitsuba_rel_stderr=float(np.mean(ref["stderr"][ref["mask"]])
                                                / np.mean(ref["image"][ref["mask"]])))
            if scene != "sphere":  # also over the pixels that nothing of the object occludes
                sky = ms.unoccluded(scene, args.size) >= 0.99  # at most 1% of the cosine lobe blocked
                row.update(unoccluded_pixels=int(sky.sum()), log_psnr_unoccluded_db=ms.log_psnr(img, ref["image"], sky),
                           energy_ratio_unoccluded=ms.energy_ratio(img, ref["image"], sky))
            rows.append(row)
            extra = (f"  (unoccluded {row['unoccluded_pixels']} px: {row['log_psnr_unoccluded_db']:.2f} dB, "
                     f"{row['energy_ratio_unoccluded']:.4f})" if "unoccluded_pixels" in row else "")
            print(f"{scene:7} {material:9} {r:4.1f} {masking:15} {row['log_psnr_db']:9.2f} "
                  f"{row['energy_ratio']:7.4f} {sec:7.1f} {ref['seconds']:9.1f}{extra}", flush=True)
    # Error against N: sphere, conductor r = 0.3, Mitsuba's masking; one seed against another at args.samples.
    truth, _, _ = ours("sphere", (1.0, 1.0, 1.0), 1.0, 0.3, args.samples, "smith-separable", seed=7, size=args.size)
    mask = ms.gbuffer("sphere", args.size)["mask"][0, 0].numpy() > 0.5
    ref = ms.reference([("sphere", "conductor", 0.3)], args.spp, args.size)[0]
    conv = []
    n = 1 << 8
    while n <= args.samples // 4:
        img, err, sec = ours("sphere", (1.0, 1.0, 1.0), 1.0, 0.3, n, "smith-separable", seed=3, size=args.size,
                             error=True)
        conv.append(dict(samples=n, log_psnr_vs_independent_db=ms.log_psnr(img, truth, mask),
                         log_psnr_vs_mitsuba_db=ms.log_psnr(img, ref["image"], mask),
                         mean_rel_stderr=float(err[mask].mean() / img[mask].mean()),
                         rmse=float(np.sqrt(np.mean((img[mask] - truth[mask]) ** 2))),
                         mean_stderr=float(np.sqrt(np.mean(err[mask] ** 2))), seconds=sec))
        c = conv[-1]
        print(f"N = {n:6d}: {c['log_psnr_vs_independent_db']:.2f} dB vs an independent 2^"
              f"{int(math.log2(args.samples))} image, {c['log_psnr_vs_mitsuba_db']:.2f} dB vs Mitsuba; rms error "
              f"{c['rmse']:.4f}, rms of the returned standard error {c['mean_stderr']:.4f} ({sec:.1f} s)", flush=True)
        n *= 4
    env_name = ms.environment()[1]
    out = dict(
        command=f"DRJIT_LIBLLVM_PATH=... nice python scripts/bench_mitsuba.py --samples {args.samples}",
        machine=dict(platform=platform.platform(), cpu=_cpu(), cpus=os.cpu_count(),
                     torch=torch.__version__, mitsuba=mi.__version__, variant=mi.variant(),
                     torch_threads=torch.get_num_threads()),
        settings=dict(environment=env_name, mitsuba_bitmap_upsample=ms.UPSAMPLE, size=args.size, spp=args.spp,
                      samples=args.samples, eye=ms.EYE, fov_y_deg=ms.FOV_Y, env_to_world=ms.ENV_TO_WORLD,
                      gold_f0=ms.GOLD, plastic_albedo=ms.PLASTIC, integrator="path, max_depth 2, hide_emitters"),
        frames_check=frames, bsdf_check_max_rel_diff=bsdfs, results=rows, convergence=conv)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
