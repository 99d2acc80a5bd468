"""Benchmark: pole-aware mip pyramids against the baselines, and trilinear lookups, side by side in one run.

    python scripts/bench_mip.py            # about a minute on 2 cores
    python scripts/bench_mip.py --quick    # smaller sizes, a smoke test (the speed targets are not judged)

Writes ``docs/bench_mip.json`` and the speed-versus-accuracy chart ``docs/bench_mip.png``.

* Accuracy: PSNR (peak 1) of each pyramid level >= 1 against the float64 brute-force reference
  (:func:`torchenv.testing.reference.brute_force_level`: the isotropic kernel summed over every texel with solid-angle
  weights), in the polar band (|latitude| > 60) and the equatorial band (|latitude| < 30), on a 128x256 map of
  the sharp-edged and the smooth closed-form environments of :mod:`torchenv.testing.reference`. Methods: ours, the
  naive 2x2 chain, the sin-weighted chain, and ``maketx --envlatl`` (OpenImageIO) when it is on PATH.
* Isotropy: a disc of radius 1.25 degrees at latitudes 0, 45, 75, 85 filtered to level 4 of a 576x1152 map
  (5-degree texels, so every latitude sits on a texel edge; 8 longitudes across one texel average out the
  horizontal sampling): second moment of the angle to the disc centre, weighted by value and solid angle.
* Speed: the full pyramid of a 2048x4096 RGB float32 map against the avg-pool chain (interleaved rounds;
  ratios are the median of the per-round ratios, which load coming and going on a shared machine disturbs
  least; also on 1 thread);
  trilinear ``RadialSample`` into a prepared texture (the packed pyramid, made once) of 1920x1080 directions of a
  90-degree view into a 1024x2048 pyramid with a per-pixel level, against one bare bilinear ``F.grid_sample``
  of the same output; the function form (which packs the pyramid on every call) and the parts beside it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torchenv.core.mip as mip  # noqa: E402
from torchenv.core.geometry import dir_to_lonlat, equirect_dirs  # noqa: E402
from torchenv.core.lod import pixel_lod  # noqa: E402
from torchenv.core.mip import naive_pyramid, pole_aware_pyramid, sin_weighted_pyramid  # noqa: E402
from torchenv.core.sampling import RadialSample, _equirect_atlas, prepare_texture, radial_sample  # noqa: E402
from torchenv.testing import reference  # noqa: E402
from torchenv.testing.reference import caps_env, disc_maps, pinhole_dirs, psnr, second_moment, smooth_env  # noqa: E402

METHODS = {"ours": pole_aware_pyramid, "naive": naive_pyramid, "sin-weighted": sin_weighted_pyramid}


# --------------------------------------------------------------------------------------------- helpers


def env_map(env, height: int) -> torch.Tensor:
    return env(equirect_dirs(height, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0)


def band_masks(h: int) -> dict[str, torch.Tensor]:
    lat = 90 - (torch.arange(h, dtype=torch.float64) + 0.5) * 180 / h
    return {name: rows.view(-1, 1).expand(h, 2 * h) for name, rows in
            (("pole", lat.abs() > 60), ("equator", lat.abs() < 30))}


def _maketx(exe: str, x: torch.Tensor, tmp: str, *options: str) -> tuple[Path, float]:
    """Write ``x`` (1, C, H, 2H) to a float EXR in ``tmp`` and run ``maketx --envlatl`` on it: the ``.tx`` file and
    the seconds maketx took."""
    import OpenImageIO as oiio

    src, dst = Path(tmp) / "env.exr", Path(tmp) / "env.tx"
    img = x[0].permute(1, 2, 0).float().contiguous().numpy()
    out = oiio.ImageOutput.create(str(src))
    out.open(str(src), oiio.ImageSpec(img.shape[1], img.shape[0], img.shape[2], "float"))
    out.write_image(img)
    out.close()
    t = time.perf_counter()
    subprocess.run([exe, "--envlatl", "-d", "float", *options, "-o", str(dst), str(src)], check=True,
                   capture_output=True)
    return dst, time.perf_counter() - t


def maketx_levels(x: torch.Tensor) -> list[torch.Tensor] | None:
    """Run ``maketx --envlatl`` on an EXR of ``x`` (1, C, H, 2H) and read every MIP level back."""
    exe = shutil.which("maketx")
    if exe is None:
        return None
    import OpenImageIO as oiio

    with tempfile.TemporaryDirectory() as tmp:
        dst, _ = _maketx(exe, x, tmp)
        inp = oiio.ImageInput.open(str(dst))
        levels, m = [], 0
        while inp.seek_subimage(0, m):
            lv = inp.read_image(format="float")
            if lv.shape[0] * 2 != lv.shape[1]:  # maketx goes on to 1x1; the pyramid stops at 1x2
                break
            levels.append(torch.from_numpy(np.ascontiguousarray(lv)).permute(2, 0, 1).unsqueeze(0).double())
            m += 1
        inp.close()
    return levels


def maketx_seconds(x: torch.Tensor) -> float | None:
    exe = shutil.which("maketx")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        return _maketx(exe, x, tmp, "--compression", "none")[1]


def interleaved_times(fns: dict, repeat: int) -> dict[str, list[float]]:
    """Seconds of each function over ``repeat`` rounds, run in turn (load on a shared machine hits all alike)."""
    for f in fns.values():
        f()
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    return times


def median(v: list[float]) -> float:
    return sorted(v)[len(v) // 2]


def paired_ratio(times: dict[str, list[float]], a: str, b: str) -> float:
    """Median over rounds of ``a / b`` within each round: robust to load that comes and goes."""
    return median([x / y for x, y in zip(times[a], times[b], strict=True)])


# --------------------------------------------------------------------------------------------- sections


def accuracy(height: int) -> dict:
    out = {}
    for name, env in (("caps (sharp)", caps_env), ("smooth", smooth_env)):
        x = env_map(env, height)
        pyramids = {k: fn(x.float() if k == "ours" else x) for k, fn in METHODS.items()}
        tx = maketx_levels(x)
        if tx is not None:
            pyramids["maketx --envlatl"] = tx
        res = {m: {"pole": [], "equator": []} for m in pyramids}
        for k in range(1, len(pyramids["ours"])):
            ref = reference.brute_force_level(x, k)
            masks = band_masks(ref.shape[-2])
            for m, levels in pyramids.items():
                for band, mask in masks.items():
                    res[m][band].append(psnr(levels[k], ref, mask) if mask.any() else None)
        if tx is not None:
            res["maketx_vs_sin_weighted_max_abs"] = max(
                float((a - b).abs().max()) for a, b in zip(tx, pyramids["sin-weighted"], strict=False))
        out[name] = res
    return out


def isotropy(height: int, n_lons: int) -> dict:
    radius = math.radians(1.25) * 576 / height
    texel4 = 180.0 / (height // 16)
    lons = [0.3 + (j + 0.5) / n_lons * math.radians(texel4) for j in range(n_lons)]
    res = {m: {} for m in METHODS}
    for lat in (0, 45, 75, 85):
        maps, centres = disc_maps(height, lat, radius, lons)
        for m, fn in METHODS.items():
            lv = fn(maps.float() if m == "ours" else maps, levels=5)[4]
            res[m][lat] = math.degrees(math.sqrt(second_moment(lv, centres))) ** 2  # deg^2
    for m in res:
        eq = res[m][0]
        res[m] = {"m2_deg2": res[m], "max_rel_dev": max(abs(v / eq - 1) for v in res[m].values())}
    return res


def pyramid_speed(height: int, repeat: int) -> dict:
    x = torch.rand(1, 3, height, 2 * height)
    mip._plan_cpu.cache_clear()
    mip._plan.cache_clear()
    mip._dense_cpu.cache_clear()
    mip._dense.cache_clear()
    pole_aware_pyramid(torch.rand(1, 3, 16, 32))  # warm torch's FFT and BLAS, not our tables
    t = time.perf_counter()
    pole_aware_pyramid(x)
    cold = time.perf_counter() - t
    fns = {k: (lambda fn=fn: fn(x)) for k, fn in METHODS.items()}
    t2 = interleaved_times(fns, repeat)
    t1 = one_thread(lambda: interleaved_times(fns, repeat))
    return {"size": f"{height}x{2 * height} RGB f32",
            "seconds": {k: median(v) for k, v in t2.items()},
            "seconds_best": {k: min(v) for k, v in t2.items()},
            "seconds_1_thread": {k: median(v) for k, v in t1.items()},
            "ours_first_call_s": cold, "ratio_ours_to_naive": paired_ratio(t2, "ours", "naive"),
            "ratio_ours_to_naive_1_thread": paired_ratio(t1, "ours", "naive"),
            "maketx_s_with_file_io": maketx_seconds(x)}


def one_thread(fn):
    """``fn()`` with one intra-op thread: steadier than two when other jobs share the two cores."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn()
    finally:
        torch.set_num_threads(n)


def trilinear_speed(height: int, h: int, w: int, repeat: int) -> dict:
    tex = torch.rand(1, 3, height, 2 * height)
    pyr = pole_aware_pyramid(tex)
    dirs = pinhole_dirs(h, w, (0.3, 0.25, 1.0))
    lod = pixel_lod(dirs, height)
    lon, colat = dir_to_lonlat(dirs)
    # The same lookups into the bare level-0 texture: align_corners=False coordinates of (u, v).
    grid = torch.stack([lon / math.pi - 1, colat * (2 / math.pi) - 1], -1).contiguous()
    trilinear = RadialSample("linear-mipmap-linear")
    prepared = prepare_texture(pyr)  # the packed pyramid atlas, made once and held by the caller
    fns = {
        "bare_grid_sample": lambda: F.grid_sample(tex, grid, mode="bilinear", padding_mode="border",
                                                  align_corners=False),
        "trilinear_per_pixel_lod": lambda: trilinear(prepared, dirs, lod),
        "trilinear_scalar_lod": lambda: trilinear(prepared, dirs, 2.5),
        "trilinear_function_per_pixel": lambda: radial_sample(pyr, dirs, "linear-mipmap-linear", lod),
        "bilinear_radial_sample": lambda: radial_sample(tex, dirs, "bilinear"),
        "pixel_lod": lambda: pixel_lod(dirs, height),
        "pack_pyramid_atlas": lambda: _equirect_atlas(pyr),
        "dirs_to_lonlat": lambda: dir_to_lonlat(dirs, from_minus_x=True),
    }
    t2 = interleaved_times(fns, repeat)
    t1 = one_thread(lambda: interleaved_times(fns, repeat))
    return {"size": f"{w}x{h} dirs into {height}x{2 * height} pyramid",
            "seconds": {k: median(v) for k, v in t2.items()},
            "seconds_1_thread": {k: median(v) for k, v in t1.items()},
            "ratio_trilinear_to_bare": paired_ratio(t2, "trilinear_per_pixel_lod", "bare_grid_sample"),
            "ratio_trilinear_to_bare_1_thread": paired_ratio(t1, "trilinear_per_pixel_lod", "bare_grid_sample")}


# --------------------------------------------------------------------------------------------- report


def targets(acc: dict, iso: dict, speed: dict, tri: dict, quick: bool) -> list[dict]:
    out = []
    for content, res in acc.items():
        margins_pole, margins_eq = [], []
        for k in range(len(res["ours"]["pole"])):
            base = [m for m in res if m not in ("ours", "maketx_vs_sin_weighted_max_abs")]
            if res["ours"]["pole"][k] is not None:
                margins_pole.append(res["ours"]["pole"][k] - max(res[m]["pole"][k] for m in base))
            if res["ours"]["equator"][k] is not None:
                margins_eq.append(res["ours"]["equator"][k] - max(res[m]["equator"][k] for m in base))
        out.append({"target": f"polar band >= 6 dB better than every baseline, levels >= 1 ({content})",
                    "value": f"worst margin {min(margins_pole):+.1f} dB", "met": min(margins_pole) >= 6})
        out.append({"target": f"equatorial band within 0.5 dB of the best baseline ({content})",
                    "value": f"worst margin {min(margins_eq):+.1f} dB", "met": min(margins_eq) >= -0.5})
    dev = iso["ours"]["max_rel_dev"]
    out.append({"target": "isotropy: level-4 second moment within 10% across latitudes",
                "value": f"ours {100 * dev:.1f}% (naive {100 * iso['naive']['max_rel_dev']:.1f}%)", "met": dev < 0.1})
    r, r1 = speed["ratio_ours_to_naive"], speed["ratio_ours_to_naive_1_thread"]
    out.append({"target": f"pyramid of {speed['size']} <= 3x the avg-pool chain",
                "value": f"{r:.2f}x ({r1:.2f}x on 1 thread)", "met": None if quick else r <= 3})
    r, r1 = tri["ratio_trilinear_to_bare"], tri["ratio_trilinear_to_bare_1_thread"]
    out.append({"target": f"trilinear RadialSample, {tri['size']}, <= 2.3x one bare grid_sample",
                "value": f"{r:.2f}x ({r1:.2f}x on 1 thread)", "met": None if quick else r <= 2.3})
    return out


def chart(acc: dict, speed: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    res = acc["caps (sharp)"]
    colours = {"ours": "C0", "naive": "C1", "sin-weighted": "C2", "maketx --envlatl": "C3"}
    secs, secs1 = dict(speed["seconds"]), dict(speed["seconds_1_thread"])
    if speed.get("maketx_s_with_file_io"):
        secs["maketx --envlatl"] = speed["maketx_s_with_file_io"]
    for m, c in colours.items():
        if m not in res or m not in secs:
            continue
        pole = [v for v in res[m]["pole"] if v is not None]
        ax0.scatter(secs[m] * 1e3, min(pole), color=c, s=60, label=m)
        if m in secs1:
            ax0.scatter(secs1[m] * 1e3, min(pole), facecolors="none", edgecolors=c, s=60)
        ax0.annotate(m + (" (file I/O incl.)" if m.startswith("maketx") else ""), (secs[m] * 1e3, min(pole)),
                     textcoords="offset points", xytext=(6, 4), fontsize=8)
        ks = range(1, len(res[m]["pole"]) + 1)
        ax1.plot(ks, [v if v is not None else np.nan for v in res[m]["pole"]], "-o", color=c, label=f"{m} pole")
        ax1.plot(ks, [v if v is not None else np.nan for v in res[m]["equator"]], "--", color=c, alpha=0.6)
    ax0.set_xscale("log")
    ax0.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax0.set_xlabel(f"full pyramid of a {speed['size']} map (ms, log)\n"
                   f"filled: {torch.get_num_threads()} threads, hollow: 1 thread")
    ax0.set_ylabel("worst polar-band PSNR over levels >= 1 (dB)")
    ax0.set_title("mip pyramids: speed vs accuracy (caps map)")
    ax0.grid(alpha=0.3)
    ax1.set_xlabel("level")
    ax1.set_ylabel("PSNR vs brute force (dB)")
    ax1.set_title("per level (solid: |lat| > 60, dashed: |lat| < 30)")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args()
    q = args.quick
    torch.manual_seed(0)
    t0 = time.perf_counter()
    load0 = os.getloadavg()  # a shared machine: other jobs skew the times (the ratios less so)
    acc = accuracy(64 if q else 128)
    iso = isotropy(576, 4 if q else 8)
    speed = pyramid_speed(512 if q else 2048, 3 if q else 9)
    tri = trilinear_speed(256 if q else 1024, 270 if q else 1080, 480 if q else 1920, 3 if q else 9)
    tg = targets(acc, iso, speed, tri, q)
    report = {
        "machine": {"cpu_threads": torch.get_num_threads(), "torch": torch.__version__,
                    "python": platform.python_version(), "maketx": shutil.which("maketx") is not None,
                    "load_average_at_start": load0, "load_average_at_end": os.getloadavg()},
        "command": "python scripts/bench_mip.py" + (" --quick" if q else ""),
        "accuracy_psnr_db": acc, "isotropy": iso, "pyramid_speed": speed, "trilinear_speed": tri, "targets": tg,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_mip.json").write_text(json.dumps(report, indent=1))
    chart(acc, speed, args.out / "bench_mip.png")

    # ---- the table
    for content, res in acc.items():
        print(f"\nPSNR (dB) vs the brute-force reference, {content}, {64 if q else 128}x{128 if q else 256}:")
        n = len(res["ours"]["pole"])
        print(f"{'method':<18}{'band':<9}" + "".join(f"{'L' + str(k):>7}" for k in range(1, n + 1)))
        for m, r in res.items():
            if m == "maketx_vs_sin_weighted_max_abs":
                continue
            for band in ("pole", "equator"):
                print(f"{m:<18}{band:<9}" + "".join(f"{v:7.1f}" if v is not None else f"{'-':>7}" for v in r[band]))
        if "maketx_vs_sin_weighted_max_abs" in res:
            print(f"maketx --envlatl vs sin_weighted_pyramid: max |diff| {res['maketx_vs_sin_weighted_max_abs']:.2e}")
    print("\nIsotropy: level-4 second moment of a disc (deg^2) at latitudes 0 / 45 / 75 / 85:")
    for m, r in iso.items():
        print(f"{m:<14}" + " ".join(f"{v:8.2f}" for v in r["m2_deg2"].values()) +
              f"   max deviation from the equator {100 * r['max_rel_dev']:5.1f}%")
    nt = torch.get_num_threads()
    print(f"\nPyramid of {speed['size']} (medians of interleaved rounds, best in brackets; "
          f"{nt} threads | 1 thread):")
    for m, s in speed["seconds"].items():
        print(f"  {m:<14}{1e3 * s:8.1f} ms ({1e3 * speed['seconds_best'][m]:6.1f}) |"
              f" {1e3 * speed['seconds_1_thread'][m]:7.1f} ms")
    print(f"  ours, first call (tables built) {1e3 * speed['ours_first_call_s']:.1f} ms;"
          f" ours / naive (median of per-round ratios) = {speed['ratio_ours_to_naive']:.2f}x"
          f" | {speed['ratio_ours_to_naive_1_thread']:.2f}x")
    if speed["maketx_s_with_file_io"] is not None:
        print(f"  maketx --envlatl (EXR in, .tx out, multithreaded C++): {speed['maketx_s_with_file_io']:.2f} s")
    print(f"\nLookups, {tri['size']} (medians of interleaved rounds; {nt} threads | 1 thread):")
    bare, bare1 = tri["seconds"]["bare_grid_sample"], tri["seconds_1_thread"]["bare_grid_sample"]
    for m, s in tri["seconds"].items():
        s1 = tri["seconds_1_thread"][m]
        print(f"  {m:<26}{1e3 * s:8.1f} ms ({s / bare:5.2f}x bare) | {1e3 * s1:7.1f} ms ({s1 / bare1:5.2f}x)")
    print("\nTargets:")
    for t in tg:
        mark = {True: "MET   ", False: "MISSED", None: "n/a   "}[t["met"]]
        print(f"  [{mark}] {t['target']}: {t['value']}")
    print(f"\nload average {load0[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end (2 cores)")
    print(f"{time.perf_counter() - t0:.0f} s; wrote {args.out / 'bench_mip.json'} and {args.out / 'bench_mip.png'}")


if __name__ == "__main__":
    main()
