"""Benchmark: EnvironmentSampler build and sampling speed, side by side with the obvious alternatives.

    python scripts/bench_sampler.py            # 1024 x 2048 RGB map, 10^6 samples, 2 threads
    python scripts/bench_sampler.py --quick    # 256 x 512, 10^5 samples: a smoke test

Writes ``docs/bench_sampler.json``. Targets (issue 11): build for 1024 x 2048 <= 0.2 s, 10^6 samples <= 0.2 s
on 2 cores. Every timed function runs once per round, in turn (interleaved), and the figure is the median over
rounds, wall clock and process CPU time (the CPU time shows the work when the machine is shared: the load
average is recorded too). Side by side:

* ``sample``: ours (sorted uniforms, one binary search of the composed marginal/conditional CDF, a random
  permutation back to independent order);
* ``searchsorted_random``: the textbook inversion, ``torch.rand`` then ``torch.searchsorted`` of the same CDF;
* ``multinomial``: ``torch.multinomial`` over the texel weights with replacement (texel indices only).

Accuracy on the same map (a sky with a small sun): the Monte-Carlo estimate ``mean(L / pdf)`` of each channel's
integral against the exact ``sum(L * omega)``, and the variance against uniform sphere sampling (exact, from sums
over the texels).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchenv.core.geometry import dir_to_uv, equirect_dirs, equirect_texel_solid_angle  # noqa: E402
from torchenv.light.sampler import EnvironmentSampler, luminance  # noqa: E402


def sun_sky(h: int) -> torch.Tensor:
    """(1, 3, h, 2h) float32: a smooth sky and a sun of 2 degrees radius carrying most of the light."""
    d = equirect_dirs(h, dtype=torch.float32)
    x, y, z = d.unbind(-1)
    sky = torch.stack([0.2 + 0.3 * (1 - y.abs()), 0.3 + 0.3 * y.clamp(min=0) + 0.1 * x, 0.6 + 0.2 * y + 0.1 * z])
    c = torch.tensor([0.3, 0.6, -0.74])
    inside = d @ (c / c.norm()) > math.cos(math.radians(2.0))
    sun = torch.tensor([50000.0, 45000.0, 35000.0]).view(3, 1, 1)
    return torch.where(inside, sun, sky).unsqueeze(0)


def interleaved(fns: dict, repeat: int) -> dict[str, dict[str, float]]:
    """Median wall and CPU seconds of each function over ``repeat`` rounds, run in turn after one warm-up."""
    for f in fns.values():
        f()
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            c, t = time.process_time(), time.perf_counter()
            f()
            wall[k].append(time.perf_counter() - t)
            cpu[k].append(time.process_time() - c)
    med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
    return {k: {"wall_s": round(med(wall[k]), 4), "cpu_s": round(med(cpu[k]), 4)} for k in fns}


def accuracy(equi: torch.Tensor, sampler: EnvironmentSampler, n: int) -> dict:
    h, w = equi.shape[-2:]
    dirs, pdf = sampler.sample(n, generator=torch.Generator().manual_seed(0))
    uv = dir_to_uv(dirs[0].double())
    j = (uv[:, 0] * w).floor().clamp(0, w - 1).long()
    i = (uv[:, 1] * h).floor().clamp(0, h - 1).long()
    x = equi[0].double()
    omega = equirect_texel_solid_angle(h).view(1, -1, 1)
    exact = (x * omega).sum((1, 2))
    est = (x[:, i, j] / pdf[0].double()).mean(1)
    p = (luminance(equi)[0] / (luminance(equi)[0] * omega[0]).sum())  # density of each texel
    ratio = []
    for c in range(x.shape[0]):
        var_is = float((x[c] ** 2 / p * omega[0]).sum()) - float(exact[c]) ** 2
        var_uniform = 4 * math.pi * float((x[c] ** 2 * omega[0]).sum()) - float(exact[c]) ** 2
        ratio.append(var_uniform / var_is)
    return {
        "samples": n,
        "mc_relative_error_per_channel": [float(e) for e in ((est - exact).abs() / exact)],
        "variance_ratio_uniform_over_importance_per_channel": [round(r, 1) for r in ratio],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="256 x 512 and 10^5 samples")
    ap.add_argument("--threads", default="2,1", help="intra-op thread counts to time (the first is the headline)")
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "bench_sampler.json")
    args = ap.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    h, n = (256, 10**5) if args.quick else (1024, 10**6)
    maps = {"sun_sky": sun_sky(h), "noise": torch.rand(1, 3, h, 2 * h, generator=torch.Generator().manual_seed(0))}
    g = torch.Generator().manual_seed(1)
    fns, samplers = {}, {}
    for name, equi in maps.items():
        sampler = samplers[name] = EnvironmentSampler(equi)
        cdf = sampler._cdf  # the same table, for the textbook inversion
        weights = (luminance(equi) * equirect_texel_solid_angle(h).view(1, -1, 1)).reshape(-1).float()
        fns[f"{name}/build"] = lambda e=equi: EnvironmentSampler(e)
        fns[f"{name}/sample"] = lambda s=sampler: s.sample(n, generator=g)
        fns[f"{name}/searchsorted_random"] = lambda c=cdf: torch.searchsorted(
            c, torch.rand(1, n, generator=g, dtype=torch.float64), right=True)
        fns[f"{name}/multinomial"] = lambda wt=weights: torch.multinomial(wt, n, replacement=True, generator=g)
        fns[f"{name}/pdf"] = lambda s=sampler: s.pdf(torch.randn(1, n, 3, generator=g))
    load_before = os.getloadavg()
    by_threads = {}
    for t in threads:
        torch.set_num_threads(t)
        flat = interleaved(fns, args.repeat)
        by_threads[str(t)] = {m: {k.split("/")[1]: v for k, v in flat.items() if k.startswith(m + "/")} for m in maps}
    load_after = os.getloadavg()
    headline = by_threads[str(threads[0])]
    ratios, meets = {}, {}
    for m, t in headline.items():
        ratios[m] = {
            "searchsorted_random_over_sample": round(t["searchsorted_random"]["wall_s"] / t["sample"]["wall_s"], 2),
            "multinomial_over_sample": round(t["multinomial"]["wall_s"] / t["sample"]["wall_s"], 2),
        }
        meets[m] = {k: t[k]["wall_s"] <= 0.2 for k in ("build", "sample")}  # wall clock, at the headline threads
    torch.set_num_threads(threads[0])
    result = {
        "maps": {"sun_sky": f"1 x 3 x {h} x {2 * h} float32, a sky and a 2-degree sun",
                 "noise": f"1 x 3 x {h} x {2 * h} float32, uniform random texels (light everywhere)"},
        "samples": n,
        "threads": threads[0],
        "repeat": args.repeat,
        "times": headline,
        "times_by_threads": by_threads,
        "ratios_wall": ratios,
        "notes": "searchsorted_random and multinomial pick texel indices only (no directions, no pdf); "
                 "cpu_s is process CPU time (all threads), wall_s the elapsed time: on a shared machine (see the "
                 "load averages) wall_s includes waiting for a core",
        "targets": {"build_s": 0.2, "sample_s": 0.2},
        "meets_targets": meets,
        "accuracy": {"sun_sky": accuracy(maps["sun_sky"], samplers["sun_sky"], n)},
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores_visible": os.cpu_count(),
            "load_average_before": [round(v, 2) for v in load_before],
            "load_average_after": [round(v, 2) for v in load_after],
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        "command": "python scripts/bench_sampler.py" + (" --quick" if args.quick else ""),
    }
    print(json.dumps(result, indent=2))
    if not args.quick:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
