"""Image-based lighting, speed against accuracy: every shading method against Mitsuba 3 (``docs/ibl_chart.png``).

For the sphere of ``scripts/mitsuba_scenes.py`` (64 x 64 pixels, the real HDRI area-averaged to 128 x 64, a
conductor with ``F = 1`` at ``r = 0.3`` and ``0.6``), each method's log-PSNR against Mitsuba's render at 4096 spp
(``mitsuba_scenes.reference``: cached under ``out/mitsuba/``, rendered when missing) and its time per megapixel
of shaded pixels on this machine:

* the split-sum (``DeferredShading`` with material buffers, the default ``SpecularPrefilter`` levels), with and
  without ``multiscatter``;
* ``specular="importance"`` with ``samples`` N = 4 ... 64;
* ``monte_carlo_shade`` with 2^8 ... 2^16 samples (the reference estimator): its time is measured here on the
  64 x 64 sphere up to 2^12 samples and extrapolated linearly in the samples beyond (``time_extrapolated``),
  which its cost is (one pass per chunk of pixel-sample pairs); its images may come from the cache.

All with torchenv's default BRDF (height-correlated Smith): Mitsuba's masking is the separable product, a model
difference of 0.1% of the energy at ``r = 0.3`` and 1.1% at ``0.6`` (``docs/benchmarks.md``, "Against a path
tracer"). The split-sum and importance times are on a 256 x 256 G-buffer of the same sphere, with per-pixel
material buffers (a roughness map, as deferred shading reads): the median of ``rounds`` consecutive calls, the
smaller of two passes over the methods, after one warm-up call (the environment's pyramid, levels and table are
made once and held by the ``ShadingEnvironment``, as an application holds them); one torch thread for every
method (on the shared 2-core machine two threads are slower and noisier). Needs ``pip install -e .[bench]``
(mitsuba; for the llvm variant ``DRJIT_LIBLLVM_PATH`` where the system LLVM is older than 16, see
``docs/benchmarks.md``).

    python scripts/bench_ibl.py            # writes docs/bench_ibl.json and docs/ibl_chart.png
    python scripts/bench_ibl.py --chart    # redraws the chart from the JSON
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import mitsuba_scenes as ms  # noqa: E402
from bench_mitsuba import _cpu  # noqa: E402
from bench_mitsuba import ours as monte_carlo  # noqa: E402

from torchenv.light import EnvironmentSampler, monte_carlo_shade  # noqa: E402
from torchenv.render.shading import DeferredShading, ShadingEnvironment  # noqa: E402

ROUGHNESS = (0.3, 0.6)
IMPORTANCE = (4, 8, 16, 32, 64)
MONTE_CARLO = tuple(1 << k for k in (8, 10, 12, 14, 16))
MONTE_CARLO_TIMED = 1 << 12  # measured up to here, linear beyond
TIMING_SIZE = 256
OUT = ms.ROOT / "docs" / "bench_ibl.json"
CHART = ms.ROOT / "docs" / "ibl_chart.png"


def _methods() -> list[tuple[str, str, dict]]:
    out = [("split-sum", "split-sum", {}), ("split-sum + multiscatter", "split-sum", {"multiscatter": True})]
    out += [(f"importance N={n}", "importance", {"specular": "importance", "samples": n}) for n in IMPORTANCE]
    return out


def _shade(layer: DeferredShading, g: dict, r: float) -> torch.Tensor:
    # Material buffers, as a G-buffer brings them (a per-pixel roughness: no single-level shortcut).
    normal = g["normal"].float()
    rough = torch.full((1, 1, *normal.shape[-2:]), r)
    with torch.no_grad():
        return layer(normal, g["mask"].float(), g["rays"].float(), albedo=1.0, roughness=rough, metallic=1.0)


def _time_monte_carlo(env: torch.Tensor, g: dict, r: float, n: int) -> float:
    """Seconds of one ``monte_carlo_shade`` of the sphere with ``n`` samples (the sampler built outside)."""
    sampler = EnvironmentSampler(env)
    with torch.no_grad():
        t0 = time.perf_counter()
        monte_carlo_shade(sampler, env, g["normal"].float(), g["mask"].float(), g["rays"].float(), 1.0, r, 1.0,
                          samples=n, generator=torch.Generator().manual_seed(5))
        return time.perf_counter() - t0


def _image(x: torch.Tensor) -> np.ndarray:
    return x[0].permute(1, 2, 0).double().numpy()


def measure(rounds: int) -> dict:
    torch.set_num_threads(1)
    env, env_name = ms.environment()
    shading_env = ShadingEnvironment(equirect=env)
    g_small, g_big = ms.gbuffer("sphere", ms.SIZE), ms.gbuffer("sphere", TIMING_SIZE)
    big_pixels = float(g_big["mask"].sum())
    rows = []
    for r in ROUGHNESS:
        ref = ms.reference([("sphere", "conductor", r)])[0]
        layers = [(name, family, DeferredShading(shading_env, **opts)) for name, family, opts in _methods()]
        for _, _, layer in layers:  # warm-up: pyramids, levels, tables and the kernels' first use
            _shade(layer, g_big, r)
        # Each method warm, in a run of consecutive calls (a frame loop: no other method's allocations between its
        # calls), median per run; two passes over the methods, the smaller median kept (drift and neighbours).
        times: dict[str, list[float]] = {name: [] for name, _, _ in layers}
        for _ in range(2):
            for name, _, layer in layers:
                run = []
                for _ in range(rounds):
                    t0 = time.perf_counter()
                    _shade(layer, g_big, r)
                    run.append(time.perf_counter() - t0)
                times[name].append(statistics.median(run))
        for name, family, layer in layers:
            img = _image(_shade(layer, g_small, r))
            rows.append(dict(method=name, family=family, roughness=r,
                             log_psnr_db=ms.log_psnr(img, ref["image"], ref["mask"]),
                             energy_ratio=ms.energy_ratio(img, ref["image"], ref["mask"]),
                             seconds_per_megapixel=min(times[name]) / big_pixels * 1e6))
        timed = {}
        for n in MONTE_CARLO:
            img, _, _ = monte_carlo("sphere", (1.0, 1.0, 1.0), 1.0, r, n, "smith")
            if n <= MONTE_CARLO_TIMED:
                timed[n] = _time_monte_carlo(env, g_small, r, n)
            sec = timed[n] if n in timed else timed[MONTE_CARLO_TIMED] * n / MONTE_CARLO_TIMED
            rows.append(dict(method=f"Monte-Carlo 2^{n.bit_length() - 1}", family="monte-carlo", roughness=r,
                             log_psnr_db=ms.log_psnr(img, ref["image"], ref["mask"]),
                             energy_ratio=ms.energy_ratio(img, ref["image"], ref["mask"]),
                             seconds_per_megapixel=sec / float(ref["mask"].sum()) * 1e6,
                             time_extrapolated=n not in timed))
        split = next(x for x in rows if x["roughness"] == r and x["method"] == "split-sum")
        for x in rows:
            if x["roughness"] == r:
                x["time_over_split_sum"] = x["seconds_per_megapixel"] / split["seconds_per_megapixel"]
    return dict(machine=_cpu(), environment=env_name, mitsuba_spp=ms.SPP,
                accuracy_pixels=ms.SIZE, timing_pixels=TIMING_SIZE, threads=1, rounds=rounds, rows=rows)


def chart(data: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ROUGHNESS), figsize=(6 * len(ROUGHNESS), 4.6), sharey=True)
    style = {"split-sum": ("s", "tab:blue"), "importance": ("o", "tab:orange"), "monte-carlo": ("^", "tab:green")}
    for ax, r in zip(np.atleast_1d(axes), ROUGHNESS, strict=True):
        rows = [x for x in data["rows"] if x["roughness"] == r]
        for family, (marker, colour) in style.items():
            fam = [x for x in rows if x["family"] == family]
            xs, ys = [x["seconds_per_megapixel"] for x in fam], [x["log_psnr_db"] for x in fam]
            ax.plot(xs, ys, marker=marker, color=colour, label=family, linestyle="-" if family != "split-sum" else "")
            for x in fam:
                label = x["method"].replace("importance ", "").replace("Monte-Carlo ", "").replace("split-sum", "SS")
                if x["method"] == "split-sum + multiscatter":  # below the plain split-sum's label
                    label = "\n" + label
                ax.annotate(label, (x["seconds_per_megapixel"], x["log_psnr_db"]), textcoords="offset points",
                            xytext=(4, -10), fontsize=7)
        ax.axhline(30, color="grey", linewidth=0.6, linestyle=":")
        ax.axhline(25, color="grey", linewidth=0.6, linestyle="--")
        ax.set_xscale("log")
        ax.set_xlabel("seconds per megapixel (1 thread)")
        ax.set_title(f"sphere, conductor F = 1, r = {r}")
        ax.grid(True, which="both", linewidth=0.3)
    np.atleast_1d(axes)[0].set_ylabel("log-PSNR against Mitsuba 3, 4096 spp (dB)")
    np.atleast_1d(axes)[0].legend(loc="lower right")
    fig.suptitle(f"Image-based lighting: accuracy against time ({data['machine']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(CHART, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--chart", action="store_true", help="only redraw the chart from docs/bench_ibl.json")
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    if args.chart:
        data = json.loads(OUT.read_text())
    else:
        data = measure(args.rounds)
        OUT.write_text(json.dumps(data, indent=1) + "\n")
    print(f"{'method':26} {'r':>4} {'log-PSNR':>9} {'energy':>7} {'s/MP':>9} {'x split-sum':>11}")
    for x in data["rows"]:
        print(f"{x['method']:26} {x['roughness']:4} {x['log_psnr_db']:9.1f} {x['energy_ratio']:7.4f} "
              f"{x['seconds_per_megapixel']:9.3f} {x['time_over_split_sum']:11.1f}")
    chart(data)


if __name__ == "__main__":
    main()
