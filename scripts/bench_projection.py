"""Benchmark: the environment-map formats of ``torchenv.core.projection`` (angular, mirror ball, octahedral,
equal-area, dual paraboloid), accuracy and time.

    python scripts/bench_projection.py            # H = 32 and 128 round trips, 1024x2048 timings (about 2 min)
    python scripts/bench_projection.py --quick    # H = 32 only, 256x512 timings

For each format: the round trip equirect -> format -> equirect of smooth content (``smooth_env``) at about the
same texel count (``S = H sqrt 2`` for the square formats, ``S = H`` per half of the dual paraboloid), in
``bilinear`` and ``area`` mode, as PSNR against the float64 closed form; the area mode's conservation of the
map's integral (radiance x solid angle); and the time of a float32 bilinear conversion of a map into the format
against ``equirect_to_cube`` at the same texel count, interleaved rounds (median of per-round ratios). Writes
``docs/bench_projection.json``.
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

from torchenv.core.conversion import equirect_to_cube  # noqa: E402
from torchenv.core.geometry import equirect_dirs, equirect_texel_solid_angle  # noqa: E402
from torchenv.core.projection import PROJECTIONS, convert, get_projection  # noqa: E402
from torchenv.testing.reference import psnr, smooth_env  # noqa: E402

F64 = torch.float64


def side(name: str, h: int) -> int:
    return h if name == "dual-paraboloid" else round(h * math.sqrt(2))


def accuracy(heights: list[int]) -> dict:
    out: dict = {}
    for h in heights:
        equi = smooth_env(equirect_dirs(h, dtype=F64)).permute(2, 0, 1)[None]
        ref = (equi * equirect_texel_solid_angle(h).view(-1, 1)).sum((-2, -1))
        for name in PROJECTIONS:
            if name == "equirect":
                continue
            s = side(name, h)
            row = {"size": s}
            for mode in ("bilinear", "area"):
                m = convert(equi, "equirect", name, s, mode)
                back = convert(m, name, "equirect", h, mode)
                row[f"round_trip_{mode}_db"] = round(psnr(back, equi, peak=float(equi.max())), 1)
                if mode == "area":
                    integral = (m * get_projection(name).texel_solid_angle(s)).sum((-2, -1))
                    row["area_integral_rel_error"] = float(((integral - ref) / ref).abs().max())
            out.setdefault(name, {})[f"H{h}"] = row
    return out


def timings(h: int, rounds: int) -> dict:
    equi = torch.rand(1, 3, h, 2 * h)
    face = round(h / math.sqrt(3))  # 6 S^2 = 2 H^2: the same texel count as the equirect map
    cases = {"cube": lambda: equirect_to_cube(equi, face)}
    for name in PROJECTIONS:
        if name != "equirect":
            s = side(name, h)
            cases[name] = lambda name=name, s=s: convert(equi, "equirect", name, s, "bilinear")
    for fn in cases.values():
        fn()  # tables built and cached
    times: dict[str, list[float]] = {k: [] for k in cases}
    with torch.no_grad():
        for _ in range(rounds):
            for k, fn in cases.items():
                t = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t)
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    ratio = {k: sorted(a / b for a, b in zip(times[k], times["cube"], strict=True))[rounds // 2]
             for k in cases if k != "cube"}
    return {"height": h, "median_ms": {k: round(1e3 * v, 2) for k, v in med.items()},
            "vs_equirect_to_cube": {k: round(v, 2) for k, v in ratio.items()}, "target": 2.0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    result = {
        "command": "python scripts/bench_projection.py" + (" --quick" if args.quick else ""),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads",
        "accuracy": accuracy([32] if args.quick else [32, 128]),
        "timing": timings(256 if args.quick else 1024, 5 if args.quick else 9),
    }
    name = "bench_projection_quick.json" if args.quick else "bench_projection.json"
    (ROOT / "docs" / name).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
