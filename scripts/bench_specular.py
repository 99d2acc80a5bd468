"""Benchmark: GGX prefiltered specular, time and error against float64 quadrature for the method's settings.

    python scripts/bench_specular.py            # about a minute on 2 cores
    python scripts/bench_specular.py --quick    # fewer settings and repetitions (a smoke test)

Writes ``docs/specular_bench.json`` and the speed-versus-accuracy chart ``docs/specular_chart.png``.

* Map: the closed-form sky of ``tests/light/test_specular.py`` (a smooth sky and a one-degree vMF sun of peak
  2000) point-sampled at 512 x 1024, RGB float32. Reference: the same file's float64 quadrature of the continuous
  ``P_r``, at a 12 x 24 grid of the sphere, both poles, the seam and directions around the sun.
* Error: PSNR (peak: the largest reference value) of :func:`specular_sample` at r = 0.2, 0.5 and 1.0 stored as
  levels (the worst of the three is charted), for settings ``texels`` (output texels per lobe half width) x
  ``source_texels``; and, at the defaults, at r = 0.33, 0.53, 0.73 *between* stored levels for 6, 11 and 21 levels
  (the linear interpolation's own error).
* Time: the full :class:`SpecularPrefilter` (six default levels) of the map, first call (kernel tables built;
  FFT/BLAS warmed on a tiny map) and then warm (median of interleaved rounds), on 2 threads.
* Brute force: ``P_r`` at the same directions by direct summation over all 512 x 1024 texels (solid-angle weights,
  no pyramid, no FFT); its time is measured per direction and scaled to the texels of the default levels
  (an extrapolation: stated as such in the JSON).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median  # noqa: E402

from torchenv._runtime import clear_caches  # noqa: E402
from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle  # noqa: E402
from torchenv.light.specular import (  # noqa: E402
    DEFAULT_ROUGHNESS,
    SpecularPrefilter,
    specular_level_sizes,
    specular_sample,
)
from torchenv.testing import ggx as REF  # noqa: E402
from torchenv.testing.reference import psnr  # noqa: E402

ROUGH = (0.2, 0.5, 1.0)


def errors(p, dirs: torch.Tensor, refs: dict) -> dict:
    out = {}
    for r, ref in refs.items():
        got = specular_sample(p, dirs.float().view(1, 1, -1, 3), r)[0, :, 0].T.double()
        peak = float(ref.max())
        out[str(r)] = {"psnr_db": psnr(got, ref, peak=peak),
                       "psnr_poles_seam_db": psnr(got[REF.EDGES], ref[REF.EDGES], peak=peak),
                       "max_abs_err_over_peak": float((got - ref).abs().max()) / peak}
    return out


def brute_force(equi: torch.Tensor, dirs: torch.Tensor, roughness: float) -> torch.Tensor:
    """``P_r`` ``(P, C)`` by direct summation over every texel (float64)."""
    h = equi.shape[-2]
    d = equirect_dirs(h, dtype=torch.float64).reshape(-1, 3)
    omega = equirect_texel_solid_angle(h).repeat_interleave(2 * h)
    lmap = equi[0].reshape(equi.shape[1], -1).double()
    out = []
    for chunk in dirs.split(16):
        w = REF.ggx_weight(chunk @ d.T, roughness * roughness) * omega  # (p, T)
        out.append((w @ lmap.T) / w.sum(1, keepdim=True))
    return torch.cat(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    height = 256 if args.quick else 512
    repeat = 2 if args.quick else 5
    equi = REF.sun_sky_map(height).float()
    dirs = REF.sample_directions()
    refs = {r: REF.reference_specular(dirs, r) for r in ROUGH}

    settings = [(1, 2), (1.5, 3), (2, 4), (2, 6), (3, 6), (4, 8)] if not args.quick else [(1, 2), (2, 6)]
    rows = []
    SpecularPrefilter()(torch.rand(1, 3, 16, 32))  # warm FFT / BLAS, not our tables
    for tx, sx in settings:
        module = SpecularPrefilter(texels=tx, source_texels=sx)
        clear_caches()
        t = time.perf_counter()
        p = module(equi)
        first = time.perf_counter() - t
        warm = interleaved_times({"p": lambda m=module: m(equi)}, repeat)["p"]
        # Error at stored levels: the same settings with r = 0.2, 0.5, 1 among the stored values.
        err = errors(SpecularPrefilter((0.0, *ROUGH), texels=tx, source_texels=sx)(equi), dirs, refs)
        rows.append({"texels": tx, "source_texels": sx, "first_call_s": first, "warm_s": median(warm),
                     "warm_best_s": min(warm), "sizes": [list(t.shape[-2:]) for t in p.levels], "errors": err,
                     "worst_psnr_db": min(e["psnr_db"] for e in err.values())})
        print(f"texels={tx} source_texels={sx}: first {first:.3f} s, warm {median(warm):.3f} s, "
              f"worst PSNR {rows[-1]['worst_psnr_db']:.1f} dB", flush=True)

    # Brute force at the test directions; time scaled to the default levels' output texels.
    sub = dirs if not args.quick else dirs[::4]
    t = time.perf_counter()
    bf = {r: brute_force(equi, sub, r) for r in ROUGH}
    per_dir_s = (time.perf_counter() - t) / (len(ROUGH) * sub.shape[0])
    texels = sum(2 * specular_level_sizes(height, r)[0] ** 2 for r in DEFAULT_ROUGHNESS if r > 0)
    bf_err = {}
    sel = slice(None) if not args.quick else slice(None, None, 4)
    for r in ROUGH:
        ref = refs[r][sel]
        bf_err[str(r)] = {"psnr_db": psnr(bf[r], ref, peak=float(ref.max()))}
    brute = {"seconds_per_direction": per_dir_s, "output_texels_of_default_levels": texels,
             "seconds_extrapolated_to_default_levels": per_dir_s * texels, "errors": bf_err,
             "worst_psnr_db": min(e["psnr_db"] for e in bf_err.values()),
             "note": "direct float64 sum over every texel of the map; time measured at the test directions "
                     "and scaled to the output texels of the default levels (extrapolated)"}
    print(f"brute force: {per_dir_s * 1e3:.2f} ms/direction, ~{per_dir_s * texels:.1f} s for the default levels, "
          f"worst PSNR {brute['worst_psnr_db']:.1f} dB", flush=True)

    # Interpolation between stored levels (defaults texels=2, source_texels=6): error at r between levels.
    interp = {}
    mids = (0.33, 0.53, 0.73)  # between the stored values of all three sets
    mid_refs = {r: (refs[r] if r in refs else REF.reference_specular(dirs, r)) for r in mids}
    level_sets = {"6 levels (default)": DEFAULT_ROUGHNESS, "11 levels (step 0.1)": tuple(i / 10 for i in range(11)),
                  "21 levels (step 0.05)": tuple(i / 20 for i in range(21))}
    for name, values in level_sets.items():
        p = SpecularPrefilter(values)(equi)
        interp[name] = {str(r): errors(p, dirs, {r: mid_refs[r]})[str(r)]["psnr_db"] for r in mids}
        print(f"interpolated, {name}: " + ", ".join(f"r={r}: {v:.1f} dB" for r, v in interp[name].items()),
              flush=True)

    default = next(r for r in rows if (r["texels"], r["source_texels"]) == (2, 6))
    result = {
        "machine": {"platform": platform.platform(), "threads": torch.get_num_threads(), "torch": torch.__version__},
        "map": f"{height}x{2 * height} RGB float32, smooth sky + vMF sun (kappa 3000, peak 2000)",
        "reference": "float64 quadrature of the continuous P_r (tests/light/test_specular.py)",
        "roughness_checked": list(ROUGH),
        "settings": rows,
        "brute_force": brute,
        "interpolation_psnr_db": interp,
        "interpolation_note": "specular_sample lerps linearly between the two nearest stored levels; a blend of "
                              "two lobe widths is not the lobe in between, so accuracy between levels depends "
                              "on their spacing (PSNR at r = 0.33, 0.53, 0.73 for three level sets)",
        "targets": [
            {"target": "full SpecularPrefilter (6 levels) of 512x1024 RGB <= 2 s on 2 cores",
             "value": f"first call {default['first_call_s']:.2f} s, warm {default['warm_s']:.2f} s",
             "met": default["first_call_s"] <= 2.0 and height == 512},
            {"target": "P_r vs exact >= 40 dB at r = 0.2, 0.5, 1.0 (poles and seam included), stored levels",
             "value": f"worst {default['worst_psnr_db']:.1f} dB (defaults texels=2, source_texels=6)",
             "met": default["worst_psnr_db"] >= 40.0},
        ],
    }
    out = ROOT / "docs" / "specular_bench.json"
    out.write_text(json.dumps(result, indent=2, default=lambda v: None if v is None or math.isinf(v) else v))
    print(f"wrote {out}")
    chart(rows, brute, ROOT / "docs" / "specular_chart.png")


def chart(rows: list[dict], brute: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for key, marker, label in (("first_call_s", "o", "first call (tables built)"),
                               ("warm_best_s", "s", "warm (best of rounds)")):
        ax.plot([r[key] for r in rows], [r["worst_psnr_db"] for r in rows], marker, ls="none", label=label)
    for r in rows:
        ax.annotate(f"{r['texels']}/{r['source_texels']}", (r["warm_best_s"], r["worst_psnr_db"]), fontsize=7,
                    xytext=(4, -10), textcoords="offset points")
    ax.plot([brute["seconds_extrapolated_to_default_levels"]], [brute["worst_psnr_db"]], "r*", ms=12,
            label="brute-force convolution (time extrapolated)")
    ax.axhline(40, color="grey", ls=":", lw=1)
    ax.axvline(2, color="grey", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("seconds, 6 levels of a 512x1024 RGB map (2 threads)")
    ax.set_ylabel("worst PSNR over r = 0.2, 0.5, 1 (dB)")
    ax.set_title("GGX prefiltered specular: accuracy vs time (labels: texels / source_texels)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
