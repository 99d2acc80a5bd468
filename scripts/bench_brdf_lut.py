"""Benchmark: what the split-sum table and the multiple-scattering lobe cost, per masking term.

    python scripts/bench_brdf_lut.py            # about a minute on 2 idle cores
    python scripts/bench_brdf_lut.py --quick    # a smoke test

Writes ``docs/bench_brdf_lut.json``.

* The table (:func:`torchenv.light.brdf.brdf_lut`, float64 quadrature, made once per size and masking and
  cached): the uncached computation of 32^2 and 64^2 tables for ``"smith"`` (height-correlated, the default),
  ``"smith-separable"`` and ``"smith-schlick"`` (the term of the earlier table, now through the same code), one
  thread, interleaved rounds, the median wall time and the process CPU time (the CPU time is what a loaded
  machine distorts least).
* The shading: :class:`~torchenv.render.shading.DeferredShading` PBR of a 512 x 512 sphere G-buffer with
  ``multiscatter`` off and on (the lighting made once, not timed), two threads; the ratio is the median of the
  per-round ratios.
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

from torchenv.light.brdf import brdf_integral  # noqa: E402
from torchenv.render.raster import orbit_cameras  # noqa: E402
from torchenv.render.shading import DeferredShading, ShadingEnvironment  # noqa: E402
from torchenv.testing.reference import sphere_gbuffer  # noqa: E402

MASKINGS = ("smith", "smith-separable", "smith-schlick")


def _table(size: int, masking: str) -> None:
    c = (torch.arange(size, dtype=torch.float64) + 0.5) / size
    rough, nv = torch.meshgrid(c, c, indexing="ij")
    brdf_integral(nv, rough, masking)


def _timed(fn) -> tuple[float, float]:
    w, p = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - p


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else (xs[len(xs) // 2 - 1] + xs[len(xs) // 2]) / 2


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    rounds = 1 if args.quick else 3
    sizes = (16,) if args.quick else (32, 64)
    out: dict = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__,
                 "command": "python scripts/bench_brdf_lut.py" + (" --quick" if args.quick else ""), "table": {}}
    torch.set_num_threads(1)
    for size in sizes:
        times: dict[str, list[tuple[float, float]]] = {m: [] for m in MASKINGS}
        for _ in range(rounds):
            for m in MASKINGS:  # interleaved, so that a change of load falls on all of them
                times[m].append(_timed(lambda m=m, size=size: _table(size, m)))
        out["table"][str(size)] = {m: {"wall_s": _median([t[0] for t in v]), "cpu_s": _median([t[1] for t in v])}
                                   for m, v in times.items()}
        base = out["table"][str(size)]["smith-schlick"]["cpu_s"]
        for m in MASKINGS:
            out["table"][str(size)][m]["cpu_vs_smith_schlick"] = out["table"][str(size)][m]["cpu_s"] / base
        print(size, json.dumps(out["table"][str(size)]))

    torch.set_num_threads(2)
    px = 128 if args.quick else 512
    cam = orbit_cameras(1, radius=1.6, elevation_deg=20.0, fov_y_deg=60.0)
    normal, mask, rays, _ = sphere_gbuffer(cam, px)
    rough = torch.linspace(0, 1, px).view(1, 1, 1, px).expand(1, 1, px, px).contiguous()
    env = ShadingEnvironment(equirect=torch.rand(1, 3, 64, 128, generator=torch.Generator().manual_seed(0)))
    env.lighting()
    mods = {False: DeferredShading(env, multiscatter=False), True: DeferredShading(env, multiscatter=True)}
    shade_times: dict[bool, list[float]] = {False: [], True: []}
    with torch.no_grad():
        for ms in (False, True):  # warm-up
            mods[ms](normal, mask, rays, albedo=0.8, roughness=rough, metallic=1.0)
        for _ in range(3 if args.quick else 9):
            for ms in (False, True):
                shade_times[ms].append(_timed(lambda ms=ms: mods[ms](normal, mask, rays, albedo=0.8, roughness=rough,
                                                                   metallic=1.0))[0])
    ratios = [b / a for a, b in zip(shade_times[False], shade_times[True], strict=True)]
    out["shade"] = {"pixels": px * px, "threads": 2, "multiscatter_off_s": _median(shade_times[False]),
                    "multiscatter_on_s": _median(shade_times[True]), "on_over_off": _median(ratios)}
    print(json.dumps(out["shade"]))
    if not args.quick:
        path = ROOT / "docs" / "bench_brdf_lut.json"
        path.write_text(json.dumps(out, indent=2) + "\n")
        print("wrote", path)


if __name__ == "__main__":
    main()
