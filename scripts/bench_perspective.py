"""Benchmark: antialiased perspective views (e2p) and stitching (p2e), side by side in one run.

    python scripts/bench_perspective.py            # a minute or two on 2 cores
    python scripts/bench_perspective.py --quick    # smaller sizes, a smoke test (the targets are not judged)

Writes ``docs/perspective_bench.json`` and the speed-versus-accuracy chart ``docs/perspective_chart.png``.

* Input: a 2048 x 4096 RGB float32 map of a closed-form environment with detail at several scales (plane waves
  of 40, 300 and 550 rad^-1 per channel; the map holds them all, >= 6 texels a period), and its pole-aware
  pyramid, prepared once (:func:`torchenv.core.sampling.prepare_texture`), as a caller holding a panorama would.
* Views: 1024 x 1024 and 256 x 256, fov 90, looking up by 25 degrees (pitch 25, yaw 0). Truth: the closed form
  averaged over ``n x n`` sub-pixel rays of each pixel (``n = 4`` at 1024, i.e. 16 samples; ``n = 16`` at 256),
  float64. PSNR (peak 1) of each method against it.
* Methods: ``EquirectToPerspective`` antialiased (per-pixel level into the prepared pyramid) and bilinear; one
  bare ``F.grid_sample`` of the same size on level 0 (the speed reference: no seam, no pole, no level);
  py360convert's ``e2p`` and pyequilib's ``equi2pers`` (bilinear, numpy, on the HWC / CHW copies of the same
  map). Their camera conventions are matched to ours first (signs of the angles and image flips, picked by PSNR
  against our bilinear view on a small probe). Interleaved rounds; medians; ratios are medians of per-round
  ratios (robust to load that comes and goes on a shared machine).
* Stitching: ``PerspectiveToEquirect`` of 6 views 1024 x 1024 (fov 100, the cube directions) into 1024 x 2048,
  on 2 threads (the target) and 1 thread.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from pathlib import Path

# Idle OpenMP threads sleep instead of spinning: on a shared machine with more jobs than cores, spinning threads
# of several processes stall each other's parallel regions (set before torch starts OpenMP; recorded below).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median, one_thread, paired_ratio  # noqa: E402

from torchenv.core.geometry import dir_to_lonlat, equirect_dirs, rotation_from_angles, uv_to_dir  # noqa: E402
from torchenv.core.mip import pole_aware_pyramid  # noqa: E402
from torchenv.core.sampling import prepare_texture  # noqa: E402
from torchenv.nn.perspective import (  # noqa: E402
    EquirectToPerspective,
    perspective_cameras,
    view_lod,
    view_rays,
    viewer_to_world,
)
from torchenv.nn.stitch import PerspectiveToEquirect  # noqa: E402
from torchenv.testing.reference import psnr, smooth_env  # noqa: E402

F64 = torch.float64
_AXES = torch.nn.functional.normalize(torch.tensor([[0.3, 0.8, 0.5], [0.9, -0.2, 0.4], [-0.4, 0.5, 0.77]], dtype=F64),
                                      dim=-1)
# One turn only (a pitch): with yaw and pitch together our panorama rotation R_Y R_Z and a camera's yaw-then-pitch
# differ by a roll, and the views would not be the same cameras.
YAW, PITCH = 0.0, 25.0


def detail(d: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` RGB of unit directions: each channel all three scales, in another mix."""
    t = d @ _AXES.T.to(d.dtype)
    a, b, c = 0.15 * torch.sin(40 * t[..., 0]), 0.15 * torch.sin(300 * t[..., 1]), 0.1 * torch.sin(550 * t[..., 2])
    return torch.stack([0.5 + a + b + c, 0.5 + b - c + 0.5 * a, 0.5 + c - a + 0.5 * b], -1)


def env_map(height: int) -> torch.Tensor:
    u = (torch.arange(2 * height, dtype=torch.float32) + 0.5) / (2 * height)
    out = torch.empty(1, 3, height, 2 * height)
    for r0 in range(0, height, 256):
        v = (torch.arange(r0, min(r0 + 256, height), dtype=torch.float32) + 0.5) / height
        out[0, :, r0 : r0 + len(v)] = detail(uv_to_dir(torch.stack(torch.meshgrid(u, v, indexing="xy"), -1))).permute(
            2, 0, 1)
    return out


def truth(rot: torch.Tensor, fov: float, size: int, n: int) -> torch.Tensor:
    """``(3, s, s)``: the closed form over ``n x n`` sub-pixel rays of each pixel, float64, by bands of rows."""
    k, r_wc = perspective_cameras(rot.double(), fov, (size, size))
    inv = r_wc[0].T @ torch.linalg.inv(k[0])
    s = (torch.arange(n, dtype=F64) + 0.5) / n - 0.5
    xs = (torch.arange(size, dtype=F64).view(-1, 1) + s).reshape(-1)
    out = torch.empty(3, size, size, dtype=F64)
    band = max(1, 65536 // (size * n * n))
    for r0 in range(0, size, band):
        ys = (torch.arange(r0, min(r0 + band, size), dtype=F64).view(-1, 1) + s).reshape(-1)
        pix = torch.stack(torch.broadcast_tensors(xs.view(1, -1), ys.view(-1, 1), torch.ones(1, 1, dtype=F64)), -1)
        d = torch.nn.functional.normalize(pix @ inv.T, dim=-1)
        out[:, r0 : r0 + len(ys) // n] = detail(d).view(-1, n, size, n, 3).mean((1, 3)).permute(2, 0, 1)
    return out


# --------------------------------------------------------------------------------------------- baselines


def _py360(hwc: np.ndarray, size: int, yaw: float, pitch: float, fov: float) -> np.ndarray:
    import py360convert

    return py360convert.e2p(hwc, fov, yaw, pitch, (size, size), 0, "bilinear")


def _equilib(chw: np.ndarray, size: int, yaw: float, pitch: float, fov: float) -> np.ndarray:
    from equilib import equi2pers

    return equi2pers(chw, {"roll": 0.0, "pitch": math.radians(pitch), "yaw": math.radians(yaw)}, size, size, fov,
                     mode="bilinear")


def matched(fn, src, probe_src, ours_probe: np.ndarray, size: int):
    """The call of ``fn`` with the signs of the angles and the flips of the image that match our view best."""
    best = None
    for sy in (1, -1):
        for sp in (1, -1):
            img = fn(probe_src, size, sy * YAW, sp * PITCH, 90.0)
            img = img if img.shape[0] == 3 else img.transpose(2, 0, 1)
            for fy in (False, True):
                for fx in (False, True):
                    cand = img[:, ::-1] if fy else img
                    cand = cand[:, :, ::-1] if fx else cand
                    err = float(np.mean((cand.astype(np.float64) - ours_probe) ** 2))
                    if best is None or err < best[0]:
                        best = (err, sy, sp, fy, fx)
    _, sy, sp, fy, fx = best

    def call(s: int, fov: float) -> np.ndarray:
        img = fn(src, s, sy * YAW, sp * PITCH, fov)
        img = img if img.shape[0] == 3 else img.transpose(2, 0, 1)
        img = img[:, ::-1] if fy else img
        return np.ascontiguousarray(img[:, :, ::-1] if fx else img)

    return call, {"yaw_sign": sy, "pitch_sign": sp, "flip_rows": fy, "flip_cols": fx, "probe_rmse": best[0] ** 0.5}


# --------------------------------------------------------------------------------------------- sections


def e2p_section(height: int, sizes: list[tuple[int, float, int]], repeat: int) -> dict:
    x = env_map(height)
    pyr = pole_aware_pyramid(x, 7)
    env = prepare_texture(pyr)  # held by the caller: packed once
    rot = rotation_from_angles(torch.tensor([YAW]), torch.tensor([PITCH]), torch.tensor([0.0]))
    hwc = np.ascontiguousarray(x[0].permute(1, 2, 0).numpy())
    chw = np.ascontiguousarray(x[0].numpy())
    # Conventions are matched on a smooth map (aliased detail would hide them), then applied to the real input.
    smooth = smooth_env(equirect_dirs(256)).permute(2, 0, 1).unsqueeze(0).contiguous()
    probe = EquirectToPerspective((128, 128), 90.0, "bilinear")(smooth, rot)[0].double().numpy()
    probes = {"py360convert.e2p": np.ascontiguousarray(smooth[0].permute(1, 2, 0).numpy()),
              "equilib.equi2pers": np.ascontiguousarray(smooth[0].numpy())}
    externals = {}
    for name, fn, src in (("py360convert.e2p", _py360, hwc), ("equilib.equi2pers", _equilib, chw)):
        try:
            externals[name] = matched(fn, src, probes[name], probe, 128)
        except ImportError:
            pass
    out = {}
    for size, fov, n in sizes:
        tr = truth(rot, fov, size, n)
        aa = EquirectToPerspective((size, size), fov)
        bl = EquirectToPerspective((size, size), fov, "bilinear")
        c2w = viewer_to_world(rot)
        f = torch.tensor([(size / 2) / math.tan(math.radians(fov / 2))])
        lod = view_lod(f, (size, size), height, aa.bias)
        lon, colat = dir_to_lonlat(view_rays(c2w, f, (size, size)))
        grid = torch.stack([lon / math.pi - 1, colat * (2 / math.pi) - 1], -1).contiguous()
        every = EquirectToPerspective((size, size), fov, bias=aa.bias + 2)  # levels > 0: trilinear everywhere
        fns = {
            "ours antialiased (prepared pyramid)": lambda aa=aa: aa(env, rot),
            "ours, every pixel trilinear (bias + 2)": lambda every=every: every(env, rot),
            "ours bilinear": lambda bl=bl: bl(x, rot),
            "bare grid_sample": lambda grid=grid: F.grid_sample(x, grid, mode="bilinear", padding_mode="border",
                                                               align_corners=False),
        }
        ext_fns = {k: (lambda call=call, s=size, fv=fov: call(s, fv)) for k, (call, _) in externals.items()}
        with torch.no_grad():
            t2 = interleaved_times(fns, repeat)
            t1 = one_thread(lambda fns=fns: interleaved_times(fns, repeat))
            te = interleaved_times(ext_fns, max(2, repeat // 4)) if ext_fns else {}
            acc = {k: psnr(fn()[0], tr) for k, fn in fns.items() if k.startswith(("ours a", "ours b"))}
            acc.update({k: psnr(torch.from_numpy(fn().astype(np.float64)), tr) for k, fn in ext_fns.items()})
        out[f"{size}x{size} fov {fov:g}"] = {
            "truth_samples_per_pixel": n * n,
            "levels_per_pixel": [float(lod.min()), float(lod.max())],
            "seconds": {**{k: median(v) for k, v in t2.items()}, **{k: median(v) for k, v in te.items()}},
            "seconds_1_thread": {k: median(v) for k, v in t1.items()},
            "psnr_db": acc,
            "ratio_antialiased_to_bare": paired_ratio(t2, "ours antialiased (prepared pyramid)", "bare grid_sample"),
            "ratio_antialiased_to_bare_1_thread": paired_ratio(t1, "ours antialiased (prepared pyramid)",
                                                               "bare grid_sample"),
            "ratio_every_pixel_trilinear_to_bare": paired_ratio(t2, "ours, every pixel trilinear (bias + 2)",
                                                                "bare grid_sample"),
            "ratio_every_pixel_trilinear_to_bare_1_thread": paired_ratio(
                t1, "ours, every pixel trilinear (bias + 2)", "bare grid_sample"),
        }
    return {"map": f"{height}x{2 * height} RGB f32", "view": f"yaw {YAW}, pitch {PITCH}",
            "external_conventions": {k: v for k, (_, v) in externals.items()}, "sizes": out}


def p2e_section(height: int, size: int, repeat: int) -> dict:
    rig = tuple(torch.tensor(v) for v in ((0.0, 90.0, 180.0, 270.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0, 90.0, -90.0),
                                          (0.0,) * 6))
    env = prepare_texture(pole_aware_pyramid(env_map(height), 4))
    with torch.no_grad():
        views = EquirectToPerspective((size, size), 100.0)(env, rig)[None]
    k, r_wc = perspective_cameras(rig, 100.0, (size, size))
    p2e = PerspectiveToEquirect(height)
    fns = {"p2e": lambda: p2e(views, k[None], r_wc[None])}
    with torch.no_grad():
        t2 = interleaved_times(fns, repeat)
        t1 = one_thread(lambda: interleaved_times(fns, max(2, repeat // 2)))
        equi, weight = p2e(views, k[None], r_wc[None])
    return {"views": f"6 x {size}x{size} RGB f32, fov 100", "panorama": f"{height}x{2 * height}",
            "seconds": median(t2["p2e"]), "seconds_best": min(t2["p2e"]), "seconds_1_thread": median(t1["p2e"]),
            "covered_fraction": float((weight > 0).float().mean())}


def chart(e2p: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    colours = {"ours antialiased (prepared pyramid)": "tab:red", "ours bilinear": "tab:orange",
               "py360convert.e2p": "tab:blue", "equilib.equi2pers": "tab:green"}
    for (size, res), marker in zip(e2p["sizes"].items(), ("o", "s", "^"), strict=False):
        for name, db in res["psnr_db"].items():
            ax.scatter(1e3 * res["seconds"][name], db, color=colours.get(name, "k"), marker=marker, s=60,
                       label=f"{name}, {size}")
        ax.axvline(1e3 * res["seconds"]["bare grid_sample"], color="grey", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("time per view (ms, log; dotted: one bare grid_sample of that size)")
    ax.set_ylabel("PSNR vs supersampled truth (dB)")
    ax.set_title(f"e2p of a {e2p['map']} map, {e2p['view']}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    load0 = os.getloadavg()
    if args.quick:
        e2p = e2p_section(512, [(256, 90.0, 4), (64, 90.0, 8)], 3)
        p2e = p2e_section(256, 256, 3)
    else:
        e2p = e2p_section(2048, [(1024, 90.0, 4), (256, 90.0, 16)], 15)
        p2e = p2e_section(1024, 1024, 9)
    big = e2p["sizes"][next(iter(e2p["sizes"]))]
    targets = [
        {"target": "e2p 1024x1024 from a 2048x4096 prepared pyramid with a per-pixel level (every pixel "
                   "trilinear) <= 2.3x one bare grid_sample",
         "value": f"{big['ratio_every_pixel_trilinear_to_bare']:.2f}x "
                  f"({big['ratio_every_pixel_trilinear_to_bare_1_thread']:.2f}x on 1 thread); the default bias "
                  f"(levels <= 0 there: the bilinear path) {big['ratio_antialiased_to_bare']:.2f}x",
         "met": big["ratio_every_pixel_trilinear_to_bare"] <= 2.3},
        {"target": "p2e 6 x 1024^2 -> 1024x2048 <= 0.5 s on 2 cores",
         "value": f"{p2e['seconds']:.3f} s (best {p2e['seconds_best']:.3f} s, 1 thread "
                  f"{p2e['seconds_1_thread']:.3f} s)",
         "met": p2e["seconds"] <= 0.5},
    ]
    for size, res in e2p["sizes"].items():
        ours, t_ours = res["psnr_db"]["ours antialiased (prepared pyramid)"], res["seconds"][
            "ours antialiased (prepared pyramid)"]
        for name in ("py360convert.e2p", "equilib.equi2pers"):
            if name in res["psnr_db"]:
                targets.append({"target": f"{size}: faster and more accurate than {name}",
                                "value": f"{ours:.2f} dB in {1e3 * t_ours:.1f} ms vs {res['psnr_db'][name]:.2f} dB in "
                                         f"{1e3 * res['seconds'][name]:.1f} ms",
                                "met": ours > res["psnr_db"][name] and t_ours < res["seconds"][name]})
    report = {"machine": {"cpu_threads": torch.get_num_threads(), "torch": torch.__version__,
                          "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                          "python": platform.python_version(), "load_average_at_start": load0,
                          "load_average_at_end": os.getloadavg()},
              "command": "python scripts/bench_perspective.py" + (" --quick" if args.quick else ""),
              "e2p": e2p, "p2e": p2e, "targets": targets}
    docs = ROOT / "docs"
    if not args.quick:
        (docs / "perspective_bench.json").write_text(json.dumps(report, indent=1) + "\n")
        chart(e2p, docs / "perspective_chart.png")
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
