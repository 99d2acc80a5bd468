"""Huge panoramas in bounded memory: a 20480x10240 RGB float32 EXR to a cube map of 5120^2 faces and back,
through the command line (``torchenv convert``), each run a fresh process, timed, with its peak resident memory.

    python scripts/bench_huge.py                  # 20480x10240 (about 2.5 GB of pixels; 7 GB of temporary files)
    python scripts/bench_huge.py --height 2048    # a smaller smoke test

The input is made procedurally in a temporary directory (never committed), written a strip of rows at a time so
that making it does not itself need the image in memory. Peak RSS is each child's own ``ru_maxrss`` (``os.wait4``),
compared with the bound the issue sets: input + output + 1 GiB (the pixels of both as float32). Writes
``docs/huge_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

ROOT = Path(__file__).resolve().parents[1]
GIB = 1 << 30


def make_panorama(path: Path, height: int, strip_rows: int = 64) -> None:
    """A smooth closed-form RGB environment (sky gradient, a sun lobe, a few latitude bands), float32 EXR."""
    w = 2 * height
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(w, height, 3, "float")
    spec.attribute("compression", "zip")
    if out is None or not out.open(str(path), spec):
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    lon = ((np.arange(w, dtype=np.float64) + 0.5) / w * 2 * np.pi)[None, :]
    sun = np.array([0.3, 0.8, 0.52])
    sun /= np.linalg.norm(sun)
    try:
        for y0 in range(0, height, strip_rows):
            y1 = min(height, y0 + strip_rows)
            colat = ((np.arange(y0, y1, dtype=np.float64) + 0.5) / height * np.pi)[:, None]
            x, y, z = np.sin(colat) * np.cos(lon), np.cos(colat) + 0 * lon, np.sin(colat) * np.sin(lon)
            lobe = np.exp(200.0 * (x * sun[0] + y * sun[1] + z * sun[2] - 1.0)) * 50.0
            bands = 0.1 * np.sin(12 * colat) * np.cos(3 * lon)
            rgb = np.stack([0.4 + 0.3 * y + lobe + bands, 0.5 + 0.3 * y + 0.8 * lobe, 0.7 + 0.2 * y + 0.6 * lobe], -1)
            if not out.write_scanlines(y0, y1, 0, np.ascontiguousarray(rgb, dtype=np.float32)):
                raise OSError(f"cannot write {path}: {out.geterror()}")
    finally:
        out.close()


def run(cmd: list[str]) -> dict:
    """Run ``cmd`` as a child process: its wall time and its own peak RSS."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    out, err = p.stdout.read(), p.stderr.read()
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{out}\n{err}")
    return {"wall_s": round(wall, 2), "peak_rss_gib": round(usage.ru_maxrss * 1024 / GIB, 3), "stdout": out.strip()}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--height", type=int, default=10240, help="equirect height (width twice it); faces of height / 2")
    p.add_argument("--out", default=str(ROOT / "docs" / "huge_bench.json"))
    p.add_argument("--keep", help="directory to keep the files in (default: a temporary one, removed)")
    args = p.parse_args()
    h, s = args.height, args.height // 2
    cli = [sys.executable, "-m", "torchenv.app.cli", "convert"]
    with tempfile.TemporaryDirectory(prefix="torchenv_huge_") as tmp:
        d = Path(args.keep or tmp)
        d.mkdir(parents=True, exist_ok=True)
        equi, cube, back = d / "pano.exr", d / "cube.exr", d / "back.exr"
        t0 = time.perf_counter()
        make_panorama(equi, h)
        make_s = time.perf_counter() - t0
        pixels_equi, pixels_cube = 3 * h * 2 * h * 4, 3 * 6 * s * s * 4
        runs = {
            "equirect_to_cube": (run([*cli, str(equi), str(cube), "--to", "cube", "--face-size", str(s),
                                      "--overwrite", "--quiet"]), pixels_equi, pixels_cube),
            "cube_to_equirect": (run([*cli, str(cube), str(back), "--to", "equirect", "--height", str(h),
                                      "--overwrite", "--quiet"]), pixels_cube, pixels_equi),
        }
        result = {
            "machine": {"cpu_threads": os.cpu_count(), "python": platform.python_version(),
                        "platform": platform.platform()},
            "equirect": f"{2 * h}x{h} RGB float32 EXR (zip), {pixels_equi / GIB:.2f} GiB of pixels, "
                        f"{equi.stat().st_size / GIB:.2f} GiB on disk",
            "cube": f"6x{s}^2 RGB float32, hcross EXR, {pixels_cube / GIB:.2f} GiB of pixels",
            "make_input_s": round(make_s, 1),
        }
        for name, (r, nin, nout) in runs.items():
            bound = (nin + nout) / GIB + 1.0
            result[name] = {**r, "input_gib": round(nin / GIB, 3), "output_gib": round(nout / GIB, 3),
                            "bound_gib": round(bound, 3), "within_bound": r["peak_rss_gib"] <= bound}
            print(name, json.dumps(result[name]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
