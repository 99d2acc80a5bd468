"""Benchmark: GGX prefiltered specular, time and error against float64 quadrature for the method's settings.

    python scripts/bench_specular.py            # a few minutes on 2 cores
    python scripts/bench_specular.py --quick    # fewer settings and repetitions (a smoke test)

Writes ``docs/specular_bench.json`` and the speed-versus-accuracy chart ``docs/specular_chart.png``.

* Map: the closed-form sky of ``tests/light/test_specular.py`` (a smooth sky and a one-degree vMF sun of peak
  2000) point-sampled at 512 x 1024, RGB float32. Reference: the same file's float64 quadrature of the continuous
  ``P_r``, at a 12 x 24 grid of the sphere, both poles, the seam and directions around the sun.
* Error: PSNR (peak: the largest reference value) of :func:`specular_sample` at r = 0.2, 0.5 and 1.0 stored as
  levels (the worst of the three is charted), for settings ``texels`` (output texels per lobe half width) x
  ``source_texels``.
* Any roughness: PSNR of the default ``SpecularPrefilter()`` at r = 0 to 1 in steps of 0.025 and at the midpoints
  (in the interpolation variable) between its levels, for the default levels and for the former six
  (0, 0.2, ..., 1, linear in r), with the bar of ``tests/light/test_specular_roughness.py``: the worse of the two
  stored levels around r, less 2 dB. Their costs side by side: levels, stored texels, kernel-table entries, the
  memory estimate, the prefilter's time (first call and warm) and the lookup's time (512 x 512 directions, a
  roughness per pixel).
* Time: the full :class:`SpecularPrefilter` (the default levels) of the map, first call (kernel tables built;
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
from torchenv.core.sampling import radial_sample  # noqa: E402
from torchenv.light.specular import (  # noqa: E402
    DEFAULT_ROUGHNESS,
    LEVEL_ALPHA0,
    PrefilteredSpecular,
    SpecularPrefilter,
    _prefilter_bytes,
    _table_samples,
    level_variable,
    specular_level_sizes,
    specular_sample,
)
from torchenv.testing import ggx as REF  # noqa: E402
from torchenv.testing.reference import psnr  # noqa: E402

ROUGH = (0.2, 0.5, 1.0)
OLD_DEFAULT = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # the former default: six levels, linear in r


def errors(p, dirs: torch.Tensor, refs: dict) -> dict:
    out = {}
    for r, ref in refs.items():
        got = specular_sample(p, dirs.float().view(1, 1, -1, 3), r)[0, :, 0].T.double()
        peak = float(ref.max())
        out[str(r)] = {"psnr_db": psnr(got, ref, peak=peak),
                       "psnr_poles_seam_db": psnr(got[REF.EDGES], ref[REF.EDGES], peak=peak),
                       "max_abs_err_over_peak": float((got - ref).abs().max()) / peak}
    return out


def old_rule(p: PrefilteredSpecular, k: int, r: float) -> torch.Tensor:
    """The former lookup: levels ``k`` and ``k + 1`` read bilinearly and lerped linearly in ``r``."""
    lo, hi = p.roughness[k], p.roughness[k + 1]
    t = min(max((r - lo) / (hi - lo), 0.0), 1.0)
    d = REF.sample_directions().float().view(1, 1, -1, 3)
    a, b = (radial_sample(p.levels[i], d)[0, :, 0].T.double() for i in (k, k + 1))
    return (1 - t) * a + t * b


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
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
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

    # Any roughness: the default levels against the former six, at every r.
    ref_cache = {r: refs[r] for r in ROUGH}

    def ref(r: float) -> torch.Tensor:
        key = round(r, 9)
        if key not in ref_cache:
            ref_cache[key] = REF.reference_specular(dirs, r)
        return ref_cache[key]

    sweep_r = [round(0.025 * i, 9) for i in range(41)]
    level_sets = {"default": DEFAULT_ROUGHNESS, "old_default": OLD_DEFAULT}
    sweep, costs = {}, {}
    grid = torch.randn(1, 512, 512, 3, generator=torch.Generator().manual_seed(0))
    rough_map = torch.rand(1, 512, 512, generator=torch.Generator().manual_seed(1))
    for name, values in level_sets.items():
        module = SpecularPrefilter(values)
        clear_caches()
        t = time.perf_counter()
        p = module(equi)
        first = time.perf_counter() - t
        warm = interleaved_times({"p": lambda m=module: m(equi)}, repeat)["p"]
        look = interleaved_times({"l": lambda p=p: specular_sample(p, grid, rough_map)}, repeat)["l"]
        sizes = [specular_level_sizes(height, r) for r in values]
        costs[name] = {"roughness": list(values), "levels": len(values),
                       "sizes": [[ho, 2 * ho] for ho, _ in sizes], "source_heights": [hs for _, hs in sizes],
                       "stored_texels_besides_the_map": sum(2 * ho * ho for (ho, _), r in
                                                            zip(sizes, values, strict=True) if r > 0),
                       "kernel_table_entries": sum(_table_samples(ho, hs) for (ho, hs), r in
                                                   zip(sizes, values, strict=True) if r > 0),
                       "memory_estimate_mib": _prefilter_bytes(3, height, values, sizes, 4, 4) / 2**20,
                       "prefilter_first_call_s": first, "prefilter_warm_s": median(warm),
                       "lookup_512x512_s": median(look)}
        if name == "old_default":  # its former lookup: the level index a multiply-add of r
            old_look = interleaved_times({"l": lambda p=p: radial_sample(p.texture(), grid, "linear-mipmap-linear",
                                                                         lod=rough_map * 5.0)}, repeat)["l"]
            costs[name]["lookup_512x512_linear_in_r_s"] = median(old_look)
        s_vals = [level_variable(v) for v in values]
        mids = [math.sqrt(math.exp((a + b) / 2) - LEVEL_ALPHA0) for a, b in zip(s_vals, s_vals[1:], strict=False)]
        if name == "old_default":  # its own rule: linear in r
            mids = [(a + b) / 2 for a, b in zip(values, values[1:], strict=False)]
        stored = [errors(p, dirs, {v: ref(v)})[str(v)]["psnr_db"] for v in values]
        rows_r = []
        for r in sorted(set(sweep_r) | set(mids)):
            k = min(max(i for i, v in enumerate(values) if v <= r + 1e-12), len(values) - 2)
            if name == "old_default":
                db = psnr(old_rule(p, k, r), ref(r), peak=float(ref(r).max()))
            else:
                db = errors(p, dirs, {r: ref(r)})[str(r)]["psnr_db"]
            rows_r.append({"r": r, "psnr_db": db, "bar_db": min(stored[k], stored[k + 1]) - 2.0,
                           "midpoint": r in mids})
        sweep[name] = {"stored_psnr_db": dict(zip(map(str, values), stored, strict=True)), "rows": rows_r,
                       "worst_psnr_db": min(x["psnr_db"] for x in rows_r),
                       "worst_stored_psnr_db": min(stored[1:]),
                       "worst_margin_db": min(x["psnr_db"] - x["bar_db"] for x in rows_r)}
        c = costs[name]
        print(f"{name}: {len(values)} levels, {c['stored_texels_besides_the_map']} texels, first {first:.2f} s, "
              f"warm {c['prefilter_warm_s']:.2f} s, lookup {c['lookup_512x512_s'] * 1e3:.1f} ms; sweep worst "
              f"{sweep[name]['worst_psnr_db']:.1f} dB, worst stored {sweep[name]['worst_stored_psnr_db']:.1f} dB, "
              f"worst margin to the bar {sweep[name]['worst_margin_db']:.2f} dB", flush=True)

    default = next(r for r in rows if (r["texels"], r["source_texels"]) == (2, 6))
    result = {
        "machine": {"platform": platform.platform(), "threads": torch.get_num_threads(), "torch": torch.__version__},
        "map": f"{height}x{2 * height} RGB float32, smooth sky + vMF sun (kappa 3000, peak 2000)",
        "reference": "float64 quadrature of the continuous P_r (tests/light/test_specular.py)",
        "roughness_checked": list(ROUGH),
        "settings": rows,
        "brute_force": brute,
        "any_roughness": sweep,
        "any_roughness_costs": costs,
        "any_roughness_note": "specular_sample lerps the two stored levels around r with a weight linear in "
                              "s(r) = log(r^2 + 0.01); bar: the worse of those two levels' PSNR less 2 dB; "
                              "old_default: the former six levels 0, 0.2, ..., 1 with the former rule (linear in r)",
        "targets": [
            {"target": f"full SpecularPrefilter ({len(DEFAULT_ROUGHNESS)} levels) of 512x1024 RGB <= 2 s on 2 cores",
             "value": f"first call {default['first_call_s']:.2f} s, warm {default['warm_s']:.2f} s",
             "met": default["first_call_s"] <= 2.0 and height == 512},
            {"target": "P_r vs exact >= 40 dB at r = 0.2, 0.5, 1.0 (poles and seam included), stored levels",
             "value": f"worst {default['worst_psnr_db']:.1f} dB (defaults texels=2, source_texels=6)",
             "met": default["worst_psnr_db"] >= 40.0},
            {"target": "every r in [0, 1] within 2 dB of the stored levels around it (default levels)",
             "value": f"worst margin {sweep['default']['worst_margin_db']:.2f} dB, worst "
                      f"{sweep['default']['worst_psnr_db']:.1f} dB (old six levels: "
                      f"{sweep['old_default']['worst_psnr_db']:.1f} dB)",
             "met": sweep["default"]["worst_margin_db"] >= 0.0},
        ],
    }
    out = ROOT / "docs" / "specular_bench.json"
    out.write_text(json.dumps(result, indent=2, default=lambda v: None if v is None or math.isinf(v) else v))
    print(f"wrote {out}")
    chart(rows, brute, sweep, ROOT / "docs" / "specular_chart.png")


def chart(rows: list[dict], brute: dict, sweep: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 4.5))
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
    ax.set_xlabel(f"seconds, {len(DEFAULT_ROUGHNESS)} levels of a 512x1024 RGB map")
    ax.set_ylabel("worst PSNR over r = 0.2, 0.5, 1 (dB)")
    ax.set_title("GGX prefiltered specular: accuracy vs time (labels: texels / source_texels)")
    ax.legend(fontsize=8)
    for name, style, label in (("default", "o-", "default levels (log(alpha + 0.01))"),
                               ("old_default", "s-", "old: six levels (0, 0.2, ..., 1), linear in r")):
        rr = sweep[name]["rows"]
        bx.plot([x["r"] for x in rr], [x["psnr_db"] for x in rr], style, ms=3, label=label)
    rr = sweep["default"]["rows"]
    bx.plot([x["r"] for x in rr], [x["bar_db"] for x in rr], "k:", lw=1, label="bar: stored levels around r, -2 dB")
    bx.set_xlabel("roughness r")
    bx.set_ylabel("PSNR vs exact GGX integral (dB)")
    bx.set_title("specular_sample at any roughness")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
