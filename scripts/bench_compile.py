"""Benchmark: ``torch.compile`` runs the native kernels (custom operators), as fast as eager code does.

    python scripts/bench_compile.py            # 1920x1080 directions into 1024x2048 RGB (about a minute)
    python scripts/bench_compile.py --quick    # smaller sizes, for a smoke test

A ``torch.compile``d ``RadialSample`` (``fullgraph=True``) against the eager one, both on the fused CPU kernel
(``torchenv::equirect_sample``), and against the compiled torch path (what ``torch.compile`` ran before the
kernels were operators: inductor does not fuse ``grid_sample``), timed side by side: interleaved round by
round, medians and paired ratios (``scripts/bench_mip.py``). Writes ``docs/bench_compile.json``.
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
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median, paired_ratio  # noqa: E402

from torchenv._kernels import native  # noqa: E402
from torchenv.core.geometry import dir_to_lonlat, sanitize_dirs  # noqa: E402
from torchenv.core.sampling import RadialSample, equirect_grid, pad_equirect  # noqa: E402
from torchenv.testing.reference import pinhole_dirs  # noqa: E402


def _timed_first_call(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def radial_sample_compiled(quick: bool) -> dict:
    h, (hh, ww) = (1024, (1080, 1920)) if not quick else (256, (270, 480))
    reps = 5 if quick else 15
    g = torch.Generator().manual_seed(0)
    tex = torch.rand(1, 3, h, 2 * h, generator=g)
    # a 90-degree view toward +X tilted up 30 degrees, as in bench_core
    dirs = pinhole_dirs(hh, ww, (math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0))
    eager = RadialSample()
    compiled = torch.compile(RadialSample(), fullgraph=True, dynamic=False)
    compiled_torch = torch.compile(RadialSample(), dynamic=False)  # grid_sample_parallel breaks the graph there

    def torch_path(fn):
        with native.disabled():
            return fn()

    padded = pad_equirect(tex)
    grid = equirect_grid(*dir_to_lonlat(sanitize_dirs(dirs)[0]), 0, 0, 2 * h, h, 2 * h + 2, h + 2)
    kernel = native.library().te_equirect_f32
    before = kernel.calls
    compile_s = _timed_first_call(lambda: compiled(tex, dirs))
    ran = kernel.calls - before
    compile_torch_s = _timed_first_call(lambda: torch_path(lambda: compiled_torch(tex, dirs)))
    out = compiled(tex, dirs).double()
    # against the definition in float32 (whose float32 atan2 rounds positions) and in float64
    max_diff = float((out - torch_path(lambda: eager(tex, dirs))).abs().max())
    max_diff64 = float((out - eager(tex.double(), dirs.double())).abs().max())
    fns = {
        "eager_kernel": lambda: eager(tex, dirs),
        "compiled_kernel": lambda: compiled(tex, dirs),
        "compiled_torch_path": lambda: torch_path(lambda: compiled_torch(tex, dirs)),
        "eager_torch_path": lambda: torch_path(lambda: eager(tex, dirs)),
        "bare_grid_sample": lambda: F.grid_sample(padded, grid, align_corners=False),
    }
    t = interleaved_times(fns, reps)
    return {
        "size": f"{ww}x{hh} dirs into {h}x{2 * h} RGB f32",
        "repeats": reps,
        "kernel_calls_in_first_compiled_call": ran,
        "compile_s": compile_s,
        "compile_torch_path_s": compile_torch_s,
        "compiled_vs_torch_path_max_abs": max_diff,
        "compiled_vs_float64_torch_path_max_abs": max_diff64,
        **{f"{k}_s": median(v) for k, v in t.items()},
        "ratio_compiled_to_eager_kernel": paired_ratio(t, "compiled_kernel", "eager_kernel"),
        "speedup_compiled_kernel_vs_compiled_torch_path": paired_ratio(t, "compiled_torch_path", "compiled_kernel"),
        "ratio_eager_kernel_to_bare_grid_sample": paired_ratio(t, "eager_kernel", "bare_grid_sample"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "bench_compile.json")
    args = ap.parse_args()
    if not native.available():
        sys.exit("the native kernels are not available (no compiler, or TORCHENV_NATIVE=0): nothing to measure")
    r = radial_sample_compiled(args.quick)
    result = {
        "machine": {"cpu_threads": torch.get_num_threads(), "torch": torch.__version__,
                    "python": platform.python_version()},
        "quick": args.quick,
        "radial_sample": r,
        "targets": [
            {"what": "compiled RadialSample vs the eager kernel", "measured": r["ratio_compiled_to_eager_kernel"],
             "target": "<= 1.3x", "ok": r["ratio_compiled_to_eager_kernel"] <= 1.3},
            {"what": "compiled kernel vs the compiled torch path (speed-up)",
             "measured": r["speedup_compiled_kernel_vs_compiled_torch_path"], "target": "about 10x", "ok": None},
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for k, v in r.items():
        print(f"{k:48s} {v:.4g}" if isinstance(v, float) else f"{k:48s} {v}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
