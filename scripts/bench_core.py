"""Benchmark v1: speed and accuracy of the core layers, side by side in one run.

    python scripts/bench_core.py            # full run (a few minutes on 2 cores)
    python scripts/bench_core.py --quick    # smaller sizes, for a smoke test
    python scripts/bench_core.py --only-scale [--no-huge]   # only the one-shot / repeated large conversions

Writes ``docs/bench_core.json`` and the speed-versus-accuracy chart ``docs/bench_core.png``.
Accuracy is PSNR (peak 1) against exact references (``torchenv.testing.reference``): closed-form environments in
float64, point truth at texel centres for point samplers, dense solid-angle supersampling for area truth; overall,
in the seam band and in the pole bands (|latitude| > 60 degrees). Times are medians of repeated runs. The large
conversions (4096x8192 and 20480x10240, against py360convert) are timed in fresh processes: the first call (what
a one-shot CLI run or batch task pays) and the median of repeated ones.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median, one_thread, paired_ratio  # noqa: E402

from torchenv._kernels import native  # noqa: E402
from torchenv.core.conversion import CubeToEquirect, EquirectToCube, _c2e_grid  # noqa: E402
from torchenv.core.geometry import cube_dirs, dir_to_lonlat, equirect_dirs, sanitize_dirs  # noqa: E402
from torchenv.core.sampling import (  # noqa: E402
    RadialSample,
    cube_atlas,
    cube_sample,
    equirect_grid,
    pad_equirect,
    radial_sample,
)
from torchenv.testing.reference import (  # noqa: E402
    caps_env,
    cube_area_truth,
    cube_bilinear_reference,
    equirect_area_truth,
    equirect_bands,
    pinhole_dirs,
    psnr,
    radial_bilinear_reference,
    smooth_env,
)


def torch_path(fn):
    """``fn()`` on the torch paths only (the native kernels off): what autograd, CUDA and ONNX run."""
    with native.disabled():
        return fn()


def cube_of(env, s, dtype=torch.float32):
    return env(cube_dirs(s, dtype=torch.float64)).permute(0, 3, 1, 2).unsqueeze(0).to(dtype)


def equi_of(env, h, dtype=torch.float32):
    return env(equirect_dirs(h, dtype=torch.float64)).permute(2, 0, 1).unsqueeze(0).to(dtype)


def bands_psnr(a, truth, h):
    return {k: round(psnr(a, truth, m), 2) for k, m in equirect_bands(h).items()}


# ------------------------------------------------------------------------------------------ speed


def speed(args) -> dict:
    """Ours against one bare ``grid_sample`` and the peers, interleaved round by round (paired ratios)."""
    s, h = (512, 1024) if not args.quick else (128, 256)
    reps = 5 if args.quick else 11
    res = {}
    cube = torch.rand(1, 6, 3, s, s)
    c2e = CubeToEquirect(h)
    grid = _c2e_grid(h, s, cube.device, torch.float32)
    atlas = cube_atlas(cube)
    fns = {"ours": lambda: c2e(cube), "bare": lambda: F.grid_sample(atlas, grid, align_corners=False)}
    fns["ours_torch_path"] = lambda: torch_path(lambda: c2e(cube))
    try:
        import cv2  # noqa: F401  (py360convert uses cv2.remap when OpenCV is installed)
        import py360convert

        faces = [f.permute(1, 2, 0).numpy() for f in cube[0]]
        fns["py360convert"] = lambda: py360convert.c2e(faces, h, 2 * h, mode="bilinear", cube_format="list")
    except ImportError:
        pass
    t = interleaved_times(fns, reps)
    t1 = one_thread(lambda: interleaved_times({k: fns[k] for k in ("ours", "bare")}, reps))
    res["cube_to_equirect_bilinear"] = {
        "size": f"6x{s}^2 -> {h}x{2 * h} RGB f32",
        "native": native.available(),
        "ours_s": median(t["ours"]),
        "ours_torch_path_s": median(t["ours_torch_path"]),
        "bare_grid_sample_s": median(t["bare"]),
        "ratio_to_bare": paired_ratio(t, "ours", "bare"),
        "ratio_to_bare_1_thread": paired_ratio(t1, "ours", "bare"),
        "py360convert_s": median(t["py360convert"]) if "py360convert" in t else None,
        "speedup_vs_py360convert": paired_ratio(t, "py360convert", "ours") if "py360convert" in t else None,
    }

    hh, ww = (1080, 1920) if not args.quick else (270, 480)
    tex = torch.rand(1, 3, h, 2 * h)
    # a 90-degree view toward +X tilted up 30 degrees (the seam and the poles stay out of it)
    dirs = pinhole_dirs(hh, ww, (math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0))
    rs = RadialSample()
    padded = pad_equirect(tex)
    lon, colat = dir_to_lonlat(sanitize_dirs(dirs)[0])
    g = equirect_grid(lon, colat, 0, 0, 2 * h, h, 2 * h + 2, h + 2)
    fns = {"ours": lambda: rs(tex, dirs), "bare": lambda: F.grid_sample(padded, g, align_corners=False),
           "ours_torch_path": lambda: torch_path(lambda: rs(tex, dirs))}
    t = interleaved_times(fns, reps)
    t1 = one_thread(lambda: interleaved_times({k: fns[k] for k in ("ours", "bare")}, reps))
    res["radial_sample_perspective"] = {
        "size": f"{ww}x{hh} dirs into {h}x{2 * h}",
        "ours_s": median(t["ours"]),
        "ours_torch_path_s": median(t["ours_torch_path"]),
        "bare_grid_sample_s": median(t["bare"]),
        "ratio_to_bare": paired_ratio(t, "ours", "bare"),
        "ratio_to_bare_1_thread": paired_ratio(t1, "ours", "bare"),  # grid_sample of one map uses one core
        "ratio_torch_path_to_bare": paired_ratio(t, "ours_torch_path", "bare"),
    }

    # Area versus bilinear at the same output sizes, interleaved.
    out_h, face_out, eq_h = (128, 64, 1024) if not args.quick else (32, 16, 256)
    eq = torch.rand(1, 3, eq_h, 2 * eq_h)
    cases = {"cube_to_equirect_area": (CubeToEquirect(out_h, "area"), CubeToEquirect(out_h), cube,
                                       f"6x{s}^2 -> {out_h}x{2 * out_h}"),
             "equirect_to_cube_area": (EquirectToCube(face_out, "area"), EquirectToCube(face_out), eq,
                                       f"{eq_h}x{2 * eq_h} -> 6x{face_out}^2")}
    for name, (area, bil, x, size) in cases.items():
        t0 = time.perf_counter()
        area(x)
        build = time.perf_counter() - t0
        t = interleaved_times({"area": lambda a=area, x=x: a(x), "bilinear": lambda b=bil, x=x: b(x),
                               "area_torch_path": lambda a=area, x=x: torch_path(lambda: a(x))}, 3 * reps)
        res[name] = {"size": size, "build_s": build, "area_s": median(t["area"]),
                     "area_torch_path_s": median(t["area_torch_path"]), "bilinear_s": median(t["bilinear"]),
                     "ratio_to_bilinear": paired_ratio(t, "area", "bilinear")}
    return res


# ------------------------------------------------------------------------------------------ accuracy


def accuracy(args) -> dict:
    res = {}
    s, h = (128, 128) if not args.quick else (32, 32)
    truth = equi_of(smooth_env, h, torch.float64)
    cube64 = cube_of(smooth_env, s, torch.float64)
    methods = {}
    for mode in ("nearest", "bilinear"):
        d = equirect_dirs(h).unsqueeze(0)
        out = cube_sample(cube64.float(), d, mode)
        methods[f"cube->equirect {mode}"] = out
    # the conversion layer itself: the fused native kernel (CPU float32 default) and the torch path (autograd, CUDA)
    c2e = CubeToEquirect(h)
    methods["CubeToEquirect bilinear"] = c2e(cube64.float())
    methods["CubeToEquirect bilinear, torch path"] = torch_path(lambda: c2e(cube64.float()))
    # float64 reference implementation of the same (bilinear) method
    ref = cube_bilinear_reference(cube64[0], equirect_dirs(h, dtype=torch.float64).reshape(-1, 3))
    methods["cube->equirect bilinear (f64 reference impl)"] = ref.view(1, -1, h, 2 * h)
    try:
        methods["cube->equirect py360convert"] = py360_c2e(smooth_env, s, h)
    except ImportError:
        pass
    res["c2e_smooth_point_truth"] = {k: bands_psnr(v, truth, h) for k, v in methods.items()}

    # equirect -> direction lookups (RadialSample) on smooth content, point truth
    g = torch.Generator().manual_seed(0)
    d = torch.randn(1, 256, 256, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    tex = equi_of(smooth_env, h, torch.float64)
    t_pts = smooth_env(d).permute(0, 3, 1, 2)
    ours = radial_sample(tex.float(), d.float()).double()
    ours_torch = torch_path(lambda: radial_sample(tex.float(), d.float())).double()
    refd = radial_bilinear_reference(tex[0], d.reshape(-1, 3)).view(1, -1, 256, 256)
    res["radial_sample_smooth_point_truth"] = {
        "ours_f32": round(psnr(ours, t_pts), 2),
        "ours_f32_torch_path": round(psnr(ours_torch, t_pts), 2),
        "f64_reference_impl": round(psnr(refd, t_pts), 2),
    }

    # area versus area truth on sharp content (area-sampled sources: a texel is the mean radiance over it)
    s_in, h_out = (512, 128) if not args.quick else (128, 32)
    src = cube_area_truth(caps_env, s_in, 2)
    truth = equirect_area_truth(caps_env, h_out, 16)
    res["c2e_sharp_area_truth"] = {
        f"{m}": bands_psnr(CubeToEquirect(h_out, m)(src.float()).double(), truth, h_out)
        for m in ("bilinear", "area")
    }
    h_in, s_out = (1024, 64) if not args.quick else (256, 16)
    src = equirect_area_truth(caps_env, h_in, 2)
    truth = cube_area_truth(caps_env, s_out, 16)
    res["e2c_sharp_area_truth"] = {
        m: round(psnr(EquirectToCube(s_out, m)(src.float()).double(), truth), 2) for m in ("bilinear", "area")
    }

    # a one-texel feature on a cube face, converted to a fine equirect map: its centroid, taken in the face's
    # own coordinates (each equirect texel weighted by solid angle / face Jacobian = face area), in texels
    n, h_fine = 32, 1024
    cube = torch.zeros(1, 6, 1, n, n, dtype=torch.float64)
    cube[0, 4, 0, 9, 20] = 1.0
    e = CubeToEquirect(h_fine)(cube)[0, 0]
    dd = equirect_dirs(h_fine, dtype=torch.float64)
    sa = torch.sin((torch.arange(h_fine, dtype=torch.float64) + 0.5) * math.pi / h_fine).view(-1, 1)
    front = dd[..., 2] > 0.3
    a_, b_ = dd[..., 0] / dd[..., 2], -dd[..., 1] / dd[..., 2]  # +Z face plane: sc = x/z, tc = -y/z
    jac = (1 + a_ * a_ + b_ * b_) ** -1.5
    w = torch.where(front, e * sa / jac, torch.zeros_like(e))
    cs, ct = (w * (a_ + 1) / 2).sum() / w.sum(), (w * (b_ + 1) / 2).sum() / w.sum()
    res["one_texel_feature_error_texels"] = math.hypot(cs * n - 20.5, ct * n - 9.5)

    # seam invariance: sampling at d == sampling the map rolled by W/2 at d with x, z negated. In float32 the
    # position carries the rounding of atan2 near +-pi (~2e-5 texel at W = 512): random content turns it into
    # a value error of that size, smooth content does not.
    d = torch.randn(1, 300, 300, 3, generator=g, dtype=torch.float64)
    d[0, :50, :, 2] = 0.0
    d[0, 50:100, :, 2] = -0.0
    flip = torch.tensor([-1.0, 1, -1], dtype=torch.float64)
    inv = {}
    for name, tex in (("random", torch.rand(1, 3, 256, 512, generator=g, dtype=torch.float64)),
                      ("smooth", equi_of(smooth_env, 256, torch.float64))):
        for dt in (torch.float32, torch.float64):
            a = radial_sample(tex.to(dt), d.to(dt))
            b = radial_sample(torch.roll(tex, 256, -1).to(dt), (d * flip).to(dt))
            inv[f"{name}_{str(dt).split('.')[-1]}"] = (a - b).abs().max().item()
    res["seam_invariance_max_abs"] = inv
    return res


def py360_c2e(env, s, h):
    """py360convert's cube -> equirect on the same closed form, in its own frame (its texel directions)."""
    import py360convert
    from py360convert import utils

    xyz = torch.from_numpy(utils.xyzcube(s)).double()  # (S, 6S, 3) horizon layout
    faces = env(xyz / xyz.norm(dim=-1, keepdim=True)).numpy().astype("float32")
    out = py360convert.c2e(faces, h, 2 * h, mode="bilinear", cube_format="horizon")
    u, v = utils.equirect_uvgrid(h, 2 * h)
    dirs = torch.from_numpy(utils.uv2unitxyz(np.stack([u, v], -1))).double()
    truth_theirs = env(dirs)
    # Return the error image mapped onto our truth so bands_psnr can be used: truth + (theirs - their truth).
    ours_truth = equi_of(env, h, torch.float64)
    diff = torch.from_numpy(out).double() - truth_theirs
    return ours_truth + diff.permute(2, 0, 1).unsqueeze(0)


# ------------------------------------------------------------------------------------------ memory


_MEM_CHILD = r"""
import resource, sys, time, torch
sys.path.insert(0, sys.argv[1])
from torchenv.core.conversion import CubeToEquirect
s, h = int(sys.argv[2]), int(sys.argv[3])
torch.manual_seed(0)
cube = torch.rand(1, 6, 3, s, s)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
t0 = time.perf_counter()
out = CubeToEquirect(h)(cube)
took = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(base, peak, cube.numel() * 4, out.numel() * 4, took)
"""


def memory(args) -> dict:
    s, h = (4096, 8192) if not args.quick else (1024, 2048)
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-c", _MEM_CHILD, str(ROOT), str(s), str(h)],
        capture_output=True,
        text=True,
        check=True,
    )
    *sizes, took = r.stdout.split()
    base, peak, nin, nout = map(int, sizes)
    return {
        "size": f"6x{s}^2 -> {h}x{2 * h} RGB f32",
        "peak_rss_gib": peak / 2**30,
        "input_gib": nin / 2**30,
        "output_gib": nout / 2**30,
        "overhead_gib": (peak - nin - nout) / 2**30,
        "conversion_s": float(took),  # the one-shot conversion itself, in a fresh process
        "seconds": time.perf_counter() - t0,
    }


# ------------------------------------------------------------------------------------------ large conversions


_SCALE_CHILD = r"""
import json, statistics, sys, time
import numpy as np, torch
sys.path.insert(0, sys.argv[1])
who, to, s, h, reps = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
IDLE = float(sys.argv[8])
g = torch.Generator().manual_seed(0)
if who == "ours":
    from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
    from torchenv._kernels import native
    native.library()  # load the (cached) kernels: a one-time cost of the process, not of the first conversion
    x = torch.rand(1, 6, 3, s, s, generator=g) if to == "equirect" else torch.rand(1, 3, h, 2 * h, generator=g)
    fn = (lambda: cube_to_equirect(x, h)) if to == "equirect" else (lambda: equirect_to_cube(x, s))
else:
    import resource  # a peer that runs out of memory fails alone (MemoryError), not the machine
    resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[7]) << 30, resource.RLIM_INFINITY))
    import cv2  # noqa: F401  (py360convert uses cv2.remap when OpenCV is installed)
    import py360convert
    if to == "equirect":
        x = [f.permute(1, 2, 0).numpy() for f in torch.rand(6, 3, s, s, generator=g)]
        fn = lambda: py360convert.c2e(x, h, 2 * h, mode="bilinear", cube_format="list")
    else:
        x = torch.rand(h, 2 * h, 3, generator=g).numpy()
        fn = lambda: py360convert.e2c(x, s, mode="bilinear", cube_format="list")
times = []
for _ in range(1 + reps):
    t0 = time.perf_counter()
    out = fn()
    times.append(time.perf_counter() - t0)
    del out
res = {"first_s": times[0], "repeated_s": statistics.median(times[1:]) if reps else None}
if who == "ours":
    # A virtual machine may hand memory freed for a while back to its host (Linux free page reporting, after
    # 2 s); the next first touch of that much memory then costs what a process's first call pays. One more call
    # after an idle pause, and the first touch of fresh memory the size of the output alone, show that cost.
    time.sleep(IDLE)
    t0 = time.perf_counter()
    out = fn()
    res["after_idle_s"] = time.perf_counter() - t0
    shape = out.shape
    del out
    time.sleep(IDLE)
    from torchenv._kernels import ops
    t0 = time.perf_counter()
    ops._output(x, tuple(shape)).fill_(0)  # a fresh output as the kernels allocate it, huge pages advised
    res["fresh_memory_s"] = time.perf_counter() - t0
print(json.dumps(res))
"""
IDLE = 3.0  # seconds: longer than the 2 s after which Linux reports freed memory to a hypervisor


def conversion_scale(args) -> dict:
    """One-shot and repeated bilinear conversions at large sizes, ours against py360convert.

    Each measurement is a fresh process (the CLI's and a batch task's case): its first conversion, then the
    median of ``reps`` more; for ours also one more call after an idle pause (``after_idle_s``) and the first
    touch of fresh memory the output's size alone (``fresh_memory_s``): on a virtual machine that hands freed
    memory back to its host, those show what a first call pays that is not the conversion's. Rounds alternate
    ours and py360convert, direction by direction.
    """
    sizes = [(2048, 4096, 3, 3)] if not args.quick else [(512, 1024, 2, 3)]
    if not args.no_huge and not args.quick:
        sizes.append((5120, 10240, 1, 1))  # 20480x10240: py360convert needs ~10 GB here; one round
    res = {}
    for s, h, rounds, reps in sizes:
        for to in ("equirect", "cube"):
            name = f"{'c2e' if to == 'equirect' else 'e2c'} 6x{s}^2 {'->' if to == 'equirect' else '<-'} {h}x{2 * h}"
            got: dict[str, list[dict]] = {"ours": [], "py360convert": []}
            for _ in range(rounds):
                for who in got:
                    r = subprocess.run([sys.executable, "-c", _SCALE_CHILD, str(ROOT), who, to, str(s), str(h),
                                        str(reps), str(args.peer_memory_gib), str(IDLE)], capture_output=True,
                                       text=True)
                    if r.returncode != 0:
                        got[who].append({"error": r.stderr.strip().splitlines()[-1] if r.stderr else "failed"})
                        continue
                    got[who].append(json.loads(r.stdout))
            entry = {}
            for who, runs in got.items():
                ok = [r for r in runs if "error" not in r]
                if not ok:
                    entry[who] = {"error": runs[0]["error"]}
                    continue
                entry[who] = {k: round(median([r[k] for r in ok]), 3) for k in ok[0]}
            o, p = entry["ours"], entry["py360convert"]
            if "first_s" in o:
                o["first_over_repeated"] = round(o["first_s"] / o["repeated_s"], 2)
                o["first_over_after_idle"] = round(o["first_s"] / o["after_idle_s"], 2)
                if "first_s" in p:
                    entry["speedup_first"] = round(p["first_s"] / o["first_s"], 2)
                    entry["speedup_repeated"] = round(p["repeated_s"] / o["repeated_s"], 2)
            res[name] = entry
            print(name, json.dumps(entry), flush=True)
    return res


# ------------------------------------------------------------------------------------------ chart


def chart(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401  (matplotlib.ticker.FormatStrFormatter below)

    sp, acc = result["speed"], result["accuracy"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    c2e, pt = sp["cube_to_equirect_bilinear"], acc["c2e_smooth_point_truth"]
    pts = [("ours bilinear (native)", c2e["ours_s"], pt["CubeToEquirect bilinear"]["all"]),
           ("ours bilinear, torch path", c2e["ours_torch_path_s"], pt["CubeToEquirect bilinear, torch path"]["all"])]
    if c2e.get("py360convert_s") and "cube->equirect py360convert" in pt:
        pts.append(("py360convert (OpenCV)", c2e["py360convert_s"], pt["cube->equirect py360convert"]["all"]))
    for name, t, p in pts:
        ax[0].scatter(t * 1e3, p, s=50)
        ax[0].annotate(name, (t * 1e3, p), textcoords="offset points", xytext=(5, -12 if "torch" in name else 5))
    ax[0].axvline(c2e["bare_grid_sample_s"] * 1e3, ls="--", c="grey")
    ax[0].text(c2e["bare_grid_sample_s"] * 1e3, 60, " one bare grid_sample", rotation=90, va="bottom", color="grey")
    ax[0].set(xlabel="time (ms), 6x512^2 -> 1024x2048 RGB", ylabel="PSNR vs point truth (dB), smooth content",
              title="cube -> equirect, point sampling", xscale="log")
    a = sp["cube_to_equirect_area"]
    for m, t, key in (("bilinear", a["bilinear_s"], "bilinear"), ("area", a["area_s"], "area"),
                      ("area, torch path", a["area_torch_path_s"], "area")):
        p = acc["c2e_sharp_area_truth"][key]
        ax[1].scatter(t * 1e3, p["all"], s=50)
        ax[1].annotate(f"{m} (pole band {p['pole']} dB)", (t * 1e3, p["all"]), textcoords="offset points",
                       xytext=(-5, -14) if "torch" in m else (5, 5), ha="right" if "torch" in m else "left")
    ax[1].set(xlabel=f"time (ms), {a['size']}", ylabel="PSNR vs area truth (dB), sharp content",
              title="shrinking: area vs bilinear", xscale="log")
    for axis in ax:  # plain tick labels: the log axes span less than a decade
        axis.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        axis.xaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        axis.tick_params(axis="x", which="minor", labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--no-memory", action="store_true")
    p.add_argument("--no-scale", action="store_true", help="skip the large conversions (see --only-scale)")
    p.add_argument("--no-huge", action="store_true", help="skip the 20480x10240 conversions (py360convert: ~10 GB)")
    p.add_argument("--only-scale", action="store_true", help="only the large conversions (bench_core_scale.json)")
    p.add_argument("--peer-memory-gib", type=int, default=16, help="address-space limit of the py360convert runs")
    p.add_argument("--out", default=str(ROOT / "docs"))
    args = p.parse_args()
    result = {
        "machine": {
            "cpu_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "python": platform.python_version(),
        }
    }
    if args.only_scale:
        result["conversion_scale"] = conversion_scale(args)
        out = Path(args.out)
        out.mkdir(exist_ok=True)
        name = "bench_core_scale" + ("_quick" if args.quick else "")
        (out / f"{name}.json").write_text(json.dumps(result, indent=1))
        print(f"wrote {out / name}.json")
        return
    result["speed"] = speed(args)
    print(json.dumps(result["speed"], indent=1))
    result["accuracy"] = accuracy(args)
    print(json.dumps(result["accuracy"], indent=1))
    if not args.no_scale:
        result["conversion_scale"] = conversion_scale(args)
    if not args.no_memory:
        result["memory"] = memory(args)
        print(json.dumps(result["memory"], indent=1))
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    name = "bench_core" + ("_quick" if args.quick else "")
    (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    chart(result, out / f"{name}.png")
    print(
        f"wrote {out / name}.json and .png; peak RSS of this process "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB"
    )


if __name__ == "__main__":
    main()
