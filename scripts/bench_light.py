"""Benchmark: spherical harmonics and diffuse irradiance, speed and accuracy side by side in one run.

    python scripts/bench_light.py            # full run (a few minutes on 2 cores)
    python scripts/bench_light.py --quick    # smaller sizes, for a smoke test
    python scripts/bench_light.py --chart-only   # redraw docs/bench_light.png from docs/bench_light.json

Writes ``docs/bench_light.json`` and the chart ``docs/bench_light.png`` (error against order, error against time).
(The sampler and split-sum LUT benchmarks live in ``scripts/bench_sampler.py``.)

* Speed: ``sh_project`` of a 1024 x 2048 RGB map against one bare ``grid_sample`` of that map at 1024 x 2048
  points (a rotated copy of the map: coherent lookups); ``DiffuseIrradiance`` of a 1920 x 1080 normal buffer
  (a sphere in front of a pinhole view) against one bare ``grid_sample`` of the map at those normals, for a
  512 x 1024 and a 1024 x 2048 map (the projection of the map is part of each call), and the evaluation alone
  (``sh_eval`` of coefficients projected once). Functions run in turn, round by round; times are medians and
  ratios medians of the per-round ratios. One intra-op thread by default (as ``bench_mip`` / ``bench_core``:
  steadier when other jobs share the cores); ``--threads 2`` for two.
* Accuracy: a sun-and-sky map (a smooth sky, and a sun of 2 degrees' radius about 1300 times brighter), its
  texels the means over their footprints (16 x 16 strata). The reference is the exact cosine convolution of
  the closed-form radiance in float64: the sky by Gauss-Legendre quadrature over each normal's hemisphere, the
  sun by quadrature over its cap (clamped cosine; a closed form where the cap is wholly above or below the
  horizon). Errors of ``DiffuseIrradiance`` for orders 0..8, windows none / Hanning / Lanczos, and of
  ``method="exact"`` on a coarser map, over normals on a 64 x 128 grid plus the poles and the seam.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median, paired_ratio  # noqa: E402

from torchenv.core.geometry import dir_to_lonlat, equirect_dirs  # noqa: E402
from torchenv.light import DiffuseIrradiance, irradiance_sh, sh_eval, sh_project  # noqa: E402
from torchenv.testing.reference import equirect_area_truth, pinhole_dirs  # noqa: E402

# ------------------------------------------------------------------------------------------------ timing


def bare_grid(dirs: torch.Tensor) -> torch.Tensor:
    """``grid_sample`` coordinates (align_corners=False) of directions: what a bare equirect lookup needs."""
    lon, colat = dir_to_lonlat(dirs)
    return torch.stack([lon / math.pi - 1, colat * (2 / math.pi) - 1], -1).contiguous()


def bare(tex: torch.Tensor, grid: torch.Tensor):
    return lambda: F.grid_sample(tex, grid, mode="bilinear", padding_mode="border", align_corners=False)


def rotation(angle: float, axis: tuple[float, float, float]) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    k = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def normal_buffer(h: int, w: int) -> torch.Tensor:
    """``(1, h, w, 3)``: a unit sphere filling most of a pinhole frame, camera directions behind it."""
    dirs = pinhole_dirs(h, w, (0.0, 0.0, -1.0))
    y = (1 - (torch.arange(h) + 0.5) / h * 2) * h / w
    x = (torch.arange(w) + 0.5) / w * 2 - 1
    yy, xx = torch.meshgrid(y / 0.45, x / 0.45, indexing="ij")
    r2 = xx * xx + yy * yy
    sphere = torch.stack([xx, yy, torch.sqrt((1 - r2).clamp_min(0))], -1)
    return torch.where((r2 < 1)[None, ..., None], sphere[None], dirs).contiguous()


def speed(args) -> dict:
    gen = torch.Generator().manual_seed(0)
    out: dict = {}
    # sh_project of a 1024 x 2048 map vs grid_sample of that map at 1024 x 2048 points.
    h = 256 if args.quick else 1024
    tex = torch.rand(1, 3, h, 2 * h, generator=gen)
    grid = bare_grid((equirect_dirs(h, dtype=torch.float64) @ rotation(0.7, (1, 2, 0.5)).T).float()[None])
    fns = {"bare_grid_sample": bare(tex, grid)}
    for order in (2, 4, 8):
        fns[f"sh_project_order{order}"] = lambda order=order: sh_project(tex, order)
    t = interleaved_times(fns, args.rounds)
    out["sh_project"] = {
        "map": [1, 3, h, 2 * h], "grid_sample_points": [h, 2 * h],
        "median_s": {k: median(v) for k, v in t.items()},
        "ratio_to_bare": {k: paired_ratio(t, k, "bare_grid_sample") for k in fns if k != "bare_grid_sample"},
    }
    # DiffuseIrradiance of a 1920 x 1080 normal buffer vs grid_sample of the map at the normals.
    bh, bw = (270, 480) if args.quick else (1080, 1920)
    normals = normal_buffer(bh, bw)
    g = bare_grid(normals)
    for mh in ((128, 256) if args.quick else (512, 1024)):
        env = torch.rand(1, 3, mh, 2 * mh, generator=gen)
        fns = {"bare_grid_sample": bare(env, g)}
        for order in (2, 4, 8):
            layer = DiffuseIrradiance(order)
            fns[f"irradiance_order{order}"] = lambda layer=layer, env=env: layer(env, normals)
        coeffs = irradiance_sh(env, 2)
        fns["sh_eval_order2_only"] = lambda coeffs=coeffs: sh_eval(coeffs, normals)
        t = interleaved_times(fns, args.rounds)
        out[f"irradiance_map{mh}"] = {
            "map": [1, 3, mh, 2 * mh], "normals": [1, bh, bw, 3],
            "median_s": {k: median(v) for k, v in t.items()},
            "ratio_to_bare": {k: paired_ratio(t, k, "bare_grid_sample") for k in fns if k != "bare_grid_sample"},
        }
    return out


# ---------------------------------------------------------------------------------------------- accuracy

SUN_DIR = torch.tensor([0.45, 0.55, -0.70], dtype=torch.float64)
SUN_DIR = SUN_DIR / SUN_DIR.norm()
SUN_RADIUS = math.radians(2.0)
SUN_RGB = torch.tensor([1300.0, 1200.0, 1000.0], dtype=torch.float64)


def sky(d: torch.Tensor) -> torch.Tensor:
    """Smooth sky ``(..., 3)`` of unit directions: brighter at the zenith and towards the sun, dim below."""
    y = d[..., 1]
    toward = d @ SUN_DIR
    base = 0.15 + 0.85 / (1 + torch.exp(-5 * y)) + 0.4 * torch.exp(3 * (toward - 1))
    tint = torch.tensor([0.55, 0.7, 1.0], dtype=torch.float64)
    return base[..., None] * tint


def sun_and_sky(d: torch.Tensor) -> torch.Tensor:
    inside = (d @ SUN_DIR) > math.cos(SUN_RADIUS)
    return sky(d) + inside[..., None].to(d.dtype) * SUN_RGB


def _frame(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors ``(P, 3)`` completing each unit ``n (P, 3)`` to an orthonormal frame."""
    helper = torch.where(n[:, 1:2].abs() < 0.9, torch.tensor([0.0, 1, 0], dtype=n.dtype),
                         torch.tensor([1.0, 0, 0], dtype=n.dtype))
    t1 = torch.linalg.cross(n, helper.expand_as(n))
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    return t1, torch.linalg.cross(n, t1)


def reference_irradiance(n: torch.Tensor, nodes: int = 64, turns: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """``(1 / pi) integral L max(0, n . w)`` of :func:`sky` and of the sun, ``(P, 3)`` each, for unit ``n (P, 3)``.

    The sky over each normal's hemisphere (Gauss-Legendre in ``cos``, the periodic trapezoid in azimuth: the
    smooth integrand converges spectrally), the sun over its cap (Gauss-Legendre in the cap's ``cos``, trapezoid
    in azimuth, the clamped cosine exact where the cap is wholly above the horizon).
    """
    x, wx = np.polynomial.legendre.leggauss(nodes)
    t = torch.tensor((x + 1) / 2, dtype=torch.float64)
    wt = torch.tensor(wx / 2, dtype=torch.float64)
    beta = (torch.arange(turns, dtype=torch.float64) + 0.5) * (2 * math.pi / turns)
    out = []
    st = torch.sqrt(1 - t * t)
    ring = torch.stack([st[:, None] * torch.cos(beta), st[:, None] * torch.sin(beta)], -1)  # (nodes, turns, 2)
    weight = (wt * t)[:, None] * (2 * math.pi / turns)  # dw = dt dbeta, times the cosine t
    for chunk in n.split(64):
        t1, t2 = _frame(chunk)
        w = (t[:, None, None, None] * chunk + ring[..., 0, None, None] * t1
             + ring[..., 1, None, None] * t2)  # (nodes, turns, P, 3)
        out.append((sky(w) * weight[..., None, None]).sum((0, 1)) / math.pi)
    e_sky = torch.cat(out)
    # The sun's cap about SUN_DIR: cos(angle) in [cos r, 1], azimuth around it.
    c = torch.cos(torch.tensor(SUN_RADIUS, dtype=torch.float64))
    u = c + (1 - c) * t
    s1, s2 = _frame(SUN_DIR[None])
    su = torch.sqrt(1 - u * u)
    wdir = (u[:, None, None] * SUN_DIR + (su[:, None] * torch.cos(beta))[..., None] * s1[0]
            + (su[:, None] * torch.sin(beta))[..., None] * s2[0])  # (nodes, turns, 3)
    dw = ((1 - c) * wt)[:, None].expand(nodes, turns) * (2 * math.pi / turns)
    cosines = (wdir.reshape(-1, 3) @ n.T).clamp_min(0)  # (nodes * turns, P)
    e_sun = (dw.reshape(-1, 1) * cosines).sum(0)[:, None] * SUN_RGB / math.pi
    return e_sky, e_sun


def eval_normals(height: int) -> torch.Tensor:
    """``(1, height + 1, 2 height, 3)``: a grid of normals, then a row with the poles and the seam."""
    grid = equirect_dirs(height, dtype=torch.float64)
    edge = torch.tensor([(0, 1, 0), (0, -1, 0), (-1, 0, 0.0), (-1, 0, -0.0), (1, 0, 0), (0, 0, 1)],
                        dtype=torch.float64)
    row = torch.cat([edge, SUN_DIR[None], -SUN_DIR[None]]).repeat(2 * height // 8 + 1, 1)[: 2 * height]
    return torch.cat([grid, row[None]], 0)[None]


def errors(got: torch.Tensor, want: torch.Tensor) -> dict:
    """Errors of ``(1, 3, h, w)`` against ``want``: the largest relative to the peak irradiance, RMS relative to
    the mean, and the largest pointwise relative error (harsh where the sun's ringing meets the dark side)."""
    diff = (got.double() - want).abs()
    return {"max_rel_to_peak": float((diff.amax((2, 3)) / want.amax((2, 3))).max()),
            "rms_rel_to_mean": float((diff.pow(2).mean((2, 3)).sqrt() / want.mean((2, 3))).max()),
            "max_rel_pointwise": float((diff / want).max())}


def accuracy(args) -> dict:
    height = 64 if args.quick else 256
    ng = 16 if args.quick else 64
    normals = eval_normals(ng)
    t0 = time.perf_counter()
    e_sky, e_sun = reference_irradiance(normals.reshape(-1, 3))
    ref_s = time.perf_counter() - t0

    def image(e: torch.Tensor) -> torch.Tensor:
        return e.T.reshape(1, 3, *normals.shape[1:3])

    scenes = {"sun_and_sky": (sun_and_sky, image(e_sky + e_sun)), "sky_only": (sky, image(e_sky))}
    out: dict = {"map": [1, 3, height, 2 * height], "normals": list(normals.shape), "reference_s": ref_s}
    for name, (env, want) in scenes.items():
        lmap = equirect_area_truth(env, height, 16)
        res: dict = {"sh": {}}
        for window in (None, "hanning", "lanczos"):
            res["sh"][str(window)] = [
                {"order": order, **errors(DiffuseIrradiance(order, window)(lmap.float(), normals.float()), want)}
                for order in range(9)]
        # The exact method on a coarser map (its cost grows as texels x normals).
        eh = 16 if args.quick else 48
        coarse = equirect_area_truth(env, eh, 16)
        t0 = time.perf_counter()
        got = DiffuseIrradiance(method="exact")(coarse, normals)
        res["exact"] = {"map": [1, 3, eh, 2 * eh], "seconds": time.perf_counter() - t0, **errors(got, want)}
        out[name] = res
    # Reference self-check: half the nodes in each direction changes it by this much (relative, largest).
    sub = normals.reshape(-1, 3)[::37]
    lo_sky, lo_sun = reference_irradiance(sub, nodes=32, turns=128)
    hi = (e_sky + e_sun)[::37]
    out["reference_change_with_half_the_nodes"] = float(((lo_sky + lo_sun - hi).abs() / hi).max())
    return out


# ------------------------------------------------------------------------------------------------- chart


def chart(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    acc = result["accuracy"]
    fig, ax = plt.subplots(1, 2, figsize=(13, 4.8))
    for scene, style in (("sun_and_sky", "-"), ("sky_only", ":")):
        for window, rows in acc[scene]["sh"].items():
            if scene == "sky_only" and window != "None":
                continue
            orders = [r["order"] for r in rows]
            ax[0].semilogy(orders, [r["max_rel_to_peak"] for r in rows], "o" + style,
                           label=f"{scene}, SH, window {window}")
        ex = acc[scene]["exact"]
        ax[0].axhline(ex["max_rel_to_peak"], color="k", ls=style,
                      label=f"{scene}, method='exact' on a {ex['map'][2]}x{ex['map'][3]} map")
    ax[0].set_xlabel("SH order")
    ax[0].set_ylabel("max |E - E_exact| / max E_exact")
    ax[0].set_title(f"DiffuseIrradiance of a {acc['map'][2]}x{acc['map'][3]} map vs the exact convolution")
    ax[0].legend(fontsize=7)
    ax[0].grid(True, which="both", alpha=0.3)
    sp = result["speed"]
    key = next(k for k in sp if k.startswith("irradiance_map"))
    for scene, marker in (("sun_and_sky", "o"), ("sky_only", "s")):
        none = {r["order"]: r for r in acc[scene]["sh"]["None"]}
        for order in (2, 4, 8):
            t = sp[key]["median_s"][f"irradiance_order{order}"] * 1e3
            ax[1].loglog(t, none[order]["max_rel_to_peak"], marker, ms=8, label=f"{scene}, order {order}")
    bare_ms = sp[key]["median_s"]["bare_grid_sample"] * 1e3
    ax[1].axvline(bare_ms, ls="--", c="grey")
    ax[1].text(bare_ms, ax[1].get_ylim()[0], " one bare grid_sample", rotation=90, va="bottom", color="grey")
    ax[1].legend(fontsize=7)
    n = sp[key]["normals"]
    ax[1].set_xlabel(f"DiffuseIrradiance time, {n[2]}x{n[1]} normals, map {sp[key]['map'][2]}x{sp[key]['map'][3]}"
                     f" (ms, {result['machine']['threads']} thread)")
    ax[1].set_ylabel("max |E - E_exact| / max E_exact")
    ax[1].xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax[1].grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--out", default=str(ROOT / "docs"))
    p.add_argument("--chart-only", action="store_true", help="redraw the chart from the JSON of an earlier run")
    args = p.parse_args()
    out = Path(args.out)
    name = "bench_light" + ("_quick" if args.quick else "")
    if args.chart_only:
        chart(json.loads((out / f"{name}.json").read_text()), out / f"{name}.png")
        return
    torch.set_num_threads(args.threads)
    result = {"machine": {"threads": torch.get_num_threads(), "torch": torch.__version__,
                          "python": platform.python_version(), "cpu": platform.processor() or platform.machine()}}
    result["speed"] = speed(args)
    print(json.dumps(result["speed"], indent=1))
    result["accuracy"] = accuracy(args)
    print(json.dumps(result["accuracy"], indent=1))
    out.mkdir(exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    chart(result, out / f"{name}.png")
    print(f"wrote {out / name}.json and .png")


if __name__ == "__main__":
    main()
