"""Benchmark: the environment-map formats of ``torchenv.core.projection`` (angular, mirror ball, octahedral,
equal-area, dual paraboloid), accuracy, texel budget and time; one chart.

    python scripts/bench_projection.py            # 10-20 min on a shared 2-core VM
    python scripts/bench_projection.py --quick    # smaller sizes, a minute (docs/bench_projection_quick.json)

* Round trip equirect -> format -> equirect at about the same texel count (``S = H sqrt 2`` for the square
  formats, ``S = H`` per half of the dual paraboloid), ``bilinear`` and ``area``, of smooth content
  (``smooth_env``) and of sharp content (``caps_env``: constant caps with hard edges), in float64, as PSNR
  against the source map (the closed form at its texel centres); the area mode's conservation of the map's
  integral (radiance x solid angle).
* Texel budget: the round trip of a fixed source (``H = 128``) through the format at growing sizes; the texel
  count from which it reaches 40 dB on smooth content, 30 dB on sharp content (interpolated in log texels
  between the sizes measured).
* Time: float32 conversions of an equirect map into each format at the texel count of the map (``bilinear``:
  1024x2048, ``area``: 256x512), against ``equirect_to_cube`` (same texel count, same mode); interleaved rounds,
  median of the per-round ratios. ``before``: the torch path (the fused kernels off), ``after``: what the
  dispatch takes.

Writes ``docs/bench_projection.json`` and the chart ``docs/projection_chart.png``.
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

from torchenv._kernels import native  # noqa: E402
from torchenv.core.conversion import equirect_to_cube  # noqa: E402
from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle  # noqa: E402
from torchenv.core.projection import PROJECTIONS, convert, get_projection  # noqa: E402
from torchenv.testing.reference import caps_env, psnr, smooth_env  # noqa: E402

F64 = torch.float64
FORMATS = [n for n in PROJECTIONS if n != "equirect"]
CONTENT = {"smooth": smooth_env, "sharp": caps_env}
TARGET_DB = 40.0
#: The budget's error per content: 40 dB (the round-trip target) for smooth content; sharp edges resampled
#: twice converge slowly (about 2 dB per doubling of texels), so their budget is taken at 30 dB.
BUDGET_DB = {"smooth": 40.0, "sharp": 30.0}


def side(name: str, h: int) -> int:
    """The format's size with the texel count of an ``h x 2h`` equirect map."""
    return h if name == "dual-paraboloid" else round(h * math.sqrt(2))


def texels(name: str, s: int) -> int:
    h, w = get_projection(name).shape(s)
    return h * w


def source(kind: str, h: int) -> torch.Tensor:
    return CONTENT[kind](equirect_dirs(h, dtype=F64)).permute(2, 0, 1)[None]


def round_trip_db(equi: torch.Tensor, name: str, s: int, mode: str) -> float:
    back = convert(convert(equi, "equirect", name, s, mode), name, "equirect", equi.shape[-2], mode)
    return psnr(back, equi, peak=float(equi.max()))


def accuracy(heights: list[int]) -> dict:
    out: dict = {}
    for h in heights:
        for kind in CONTENT:
            equi = source(kind, h)
            ref = (equi * equirect_texel_solid_angle(h).view(-1, 1)).sum((-2, -1))
            for name in FORMATS:
                s = side(name, h)
                row = out.setdefault(name, {}).setdefault(f"H{h}", {"size": s})
                for mode in ("bilinear", "area"):
                    row[f"{kind}_{mode}_db"] = round(round_trip_db(equi, name, s, mode), 1)
                m = convert(equi, "equirect", name, s, "area")
                integral = (m * get_projection(name).texel_solid_angle(s)).sum((-2, -1))
                row[f"{kind}_area_integral_rel_error"] = float(((integral - ref) / ref).abs().max())
    return out


def budget(h: int, sizes: list[int]) -> dict:
    """dB of the bilinear round trip through each format at each size, and the texels for BUDGET_DB."""
    out: dict = {"source_height": h, "budget_db": BUDGET_DB}
    for kind in CONTENT:
        equi = source(kind, h)
        target = BUDGET_DB[kind]
        for name in FORMATS:
            curve = []
            for s in sizes:
                s_fmt = s if name != "dual-paraboloid" else max(1, round(s / math.sqrt(2)))  # same texels
                curve.append((texels(name, s_fmt), round(round_trip_db(equi, name, s_fmt, "bilinear"), 2)))
            need = None
            for (n0, d0), (n1, d1) in zip(curve, curve[1:], strict=False):
                if d0 >= target:
                    need = n0
                    break
                if d1 >= target:  # log-linear between the two sizes around the target
                    t = (target - d0) / (d1 - d0)
                    need = round(math.exp(math.log(n0) + t * (math.log(n1) - math.log(n0))))
                    break
            row = out.setdefault(name, {})
            row[f"{kind}_curve"] = curve
            row[f"{kind}_texels_for_{target:g}db"] = need
            row[f"{kind}_texels_for_{target:g}db_vs_source"] = None if need is None else round(need / (2 * h * h), 2)
    return out


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def timings(runs: dict[str, tuple[int, int]]) -> dict:
    """Per mode, ``(height, rounds)``."""
    out: dict = {"target_bilinear_ratio": 2.0}
    calls = native.library().functions["te_csr_f32"] if native.available() else None
    for mode, (h, n_rounds) in runs.items():
        equi = torch.rand(1, 3, h, 2 * h)
        face = round(h / math.sqrt(3))  # 6 S^2 = 2 H^2: the same texel count as the equirect map
        cube = lambda mode=mode, equi=equi, face=face: equirect_to_cube(equi, face, mode)  # noqa: E731
        cases = {}
        for name in FORMATS:
            s = side(name, h)
            cases[name] = lambda name=name, s=s, mode=mode, equi=equi: convert(equi, "equirect", name, s, mode)
        with torch.no_grad():
            build = {}
            fused = {}
            for name, fn in cases.items():  # tables built and cached; which path the dispatch takes
                before = calls.calls if calls else 0
                build[name] = round(_time(fn), 2)
                fused[name] = bool(calls and calls.calls > before)
            cube()
            t_cube, t_after, t_before = [], {k: [] for k in cases}, {k: [] for k in cases}
            for _ in range(n_rounds):
                t_cube.append(_time(cube))
                for k, fn in cases.items():
                    t_after[k].append(_time(fn))
                    if fused[k]:
                        with native.disabled():
                            t_before[k].append(_time(fn))
                    else:
                        t_before[k].append(t_after[k][-1])

        def med(v: list[float]) -> float:
            return sorted(v)[len(v) // 2]

        def ratio(v: list[float], ref: list[float] = t_cube) -> float:
            return round(med([a / b for a, b in zip(v, ref, strict=True)]), 2)

        out[mode] = {
            "height": h,
            "cube_face": face,
            "cube_ms": round(1e3 * med(t_cube), 1),
            "fused": fused,
            "first_call_s": build,
            "after_ms": {k: round(1e3 * med(v), 1) for k, v in t_after.items()},
            "before_ms": {k: round(1e3 * med(v), 1) for k, v in t_before.items()},
            "after_vs_cube": {k: ratio(v) for k, v in t_after.items()},
            "before_vs_cube": {k: ratio(v) for k, v in t_before.items()},
        }
    return out


def chart(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["axes.titlesize"] = 9
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    acc, bud, tim = result["accuracy"], result["budget"], result["timing"]
    h = max(int(k[1:]) for k in acc[FORMATS[0]])
    x = range(len(FORMATS))
    ax = axes[0]
    for i, (kind, mode, hatch) in enumerate([("smooth", "bilinear", ""), ("smooth", "area", "//"),
                                            ("sharp", "bilinear", ""), ("sharp", "area", "//")]):
        vals = [acc[n][f"H{h}"][f"{kind}_{mode}_db"] for n in FORMATS]
        ax.bar([j + 0.2 * (i - 1.5) for j in x], vals, 0.2, hatch=hatch, label=f"{kind}, {mode}",
               color="tab:blue" if kind == "smooth" else "tab:orange", edgecolor="k", linewidth=0.4)
    ax.axhline(TARGET_DB, color="r", lw=0.8, ls="--")
    ax.set_xticks(list(x), FORMATS, rotation=20)
    ax.set_ylabel("PSNR (dB)")
    ax.set_ylim(0, 105)  # room for the legend above the bars
    ax.set_title(f"round trip equirect -> format -> equirect, H = {h}\n(same texel count, float64)")
    ax.legend(fontsize=7)
    ax = axes[1]
    for i, n in enumerate(FORMATS):
        for kind, ls in (("smooth", ":"), ("sharp", "-")):
            c = bud[n][f"{kind}_curve"]
            ax.plot([t for t, _ in c], [d for _, d in c], ls, marker=".", color=f"C{i}",
                    label=f"{n}" if kind == "sharp" else None)
    for kind, db in BUDGET_DB.items():
        ax.axhline(db, color="r", lw=0.8, ls="--" if kind == "smooth" else ":")
    ax.axvline(2 * bud["source_height"] ** 2, color="gray", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("texels of the format")
    ax.set_ylabel("PSNR (dB)")
    ax.set_title(f"texel budget: round trip of a {bud['source_height']}x{2 * bud['source_height']} map (bilinear)\n"
                 "solid: sharp, dotted: smooth; grey: source texels; red: 40 / 30 dB")
    ax.legend(fontsize=7)
    ax = axes[2]
    for i, (mode, when, hatch) in enumerate([("bilinear", "before", "//"), ("bilinear", "after", ""),
                                            ("area", "before", "//"), ("area", "after", "")]):
        vals = [tim[mode][f"{when}_vs_cube"][n] for n in FORMATS]
        ax.bar([j + 0.2 * (i - 1.5) for j in x], vals, 0.2, hatch=hatch, label=f"{mode}, {when}",
               color="tab:green" if mode == "bilinear" else "tab:purple", edgecolor="k", linewidth=0.4)
    ax.axhline(2.0, color="r", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xticks(list(x), FORMATS, rotation=20)
    ax.set_ylabel("time ratio (same mode, same texel count)")
    hb, ha = tim["bilinear"]["height"], tim["area"]["height"]
    ax.set_title(f"float32 equirect -> format vs equirect_to_cube (bilinear H = {hb},\narea H = {ha}; "
                 "before: torch path, after: fused)")
    ax.legend(fontsize=7)
    fig.suptitle(f"torchenv formats: {result['command']} ({result['machine']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--chart", action="store_true", help="only redraw the chart from the saved JSON")
    args = p.parse_args()
    q = args.quick
    name = "bench_projection_quick" if q else "bench_projection"
    png = ROOT / "docs" / ("projection_chart_quick.png" if q else "projection_chart.png")
    if args.chart:
        chart(json.loads((ROOT / "docs" / f"{name}.json").read_text()), png)
        return
    sizes = [16, 23, 32, 45, 64, 91, 128, 181, 256] + ([] if q else [362, 512])
    result = {
        "command": "python scripts/bench_projection.py" + (" --quick" if q else ""),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads",
        "accuracy": accuracy([32] if q else [32, 128]),
        "budget": budget(64 if q else 128, sizes),
        # area at H = 256: at 1024 the rows (~64 taps per texel before merging) exceed the table budget and the
        # torch path answers, about 20 s a call on the shared VM
        "timing": timings({"bilinear": (256 if q else 1024, 5), "area": (128 if q else 256, 3)}),
    }
    (ROOT / "docs" / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    chart(result, png)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
