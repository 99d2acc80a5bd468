"""Benchmark: sphere-aware padding against torch's own padding, side by side in one run.

    python scripts/bench_padding.py            # the issue's sizes (1 to 6 minutes on 2 shared cores)
    python scripts/bench_padding.py --quick    # small sizes, for a smoke test

Target (issue 12): ``spherical_pad`` of ``(16, 64, 256, 512)`` float32 within 1.5x of
``F.pad(..., mode="circular")`` of the same sizes and pads. Both run in turn, round after round (load on a
shared machine hits both alike); reported are the medians of each and the median of the per-round ratios.
Also measured, for information: the backward passes, and ``cube_pad`` against a constant ``F.pad`` of the same
number of faces. Writes ``docs/bench_padding.json`` (``bench_padding_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_mip import interleaved_times, median, paired_ratio  # noqa: E402

from torchenv.nn import cube_pad, spherical_pad  # noqa: E402

TARGET = 1.5


def summary(times: dict[str, list[float]], ours: str, theirs: str) -> dict:
    return {
        f"{ours}_ms": round(1e3 * median(times[ours]), 2),
        f"{theirs}_ms": round(1e3 * median(times[theirs]), 2),
        "ratio_of_medians": round(median(times[ours]) / median(times[theirs]), 3),
        "median_paired_ratio": round(paired_ratio(times, ours, theirs), 3),
    }


def spherical_forward(shape: tuple[int, ...], pad: int, repeat: int) -> dict:
    x = torch.rand(shape, generator=torch.Generator().manual_seed(0))
    assert torch.equal(spherical_pad(x, pad)[..., pad:-pad, pad:-pad], x)
    times = interleaved_times(
        {
            "spherical_pad": lambda: spherical_pad(x, pad),
            "F.pad_circular": lambda: F.pad(x, (pad, pad, pad, pad), mode="circular"),
        },
        repeat,
    )
    res = {"shape": "x".join(map(str, shape)), "pad": pad, **summary(times, "spherical_pad", "F.pad_circular")}
    res["within_target"] = res["median_paired_ratio"] <= TARGET
    return res


def spherical_backward(shape: tuple[int, ...], pad: int, repeat: int) -> dict:
    x = torch.rand(shape, generator=torch.Generator().manual_seed(0), requires_grad=True)
    out_shape = (*shape[:2], shape[2] + 2 * pad, shape[3] + 2 * pad)
    g = torch.rand(out_shape, generator=torch.Generator().manual_seed(1))
    ys = spherical_pad(x, pad)
    yc = F.pad(x, (pad, pad, pad, pad), mode="circular")
    times = interleaved_times(
        {
            "spherical_pad": lambda: torch.autograd.grad(ys, x, g, retain_graph=True),
            "F.pad_circular": lambda: torch.autograd.grad(yc, x, g, retain_graph=True),
        },
        repeat,
    )
    return {"shape": "x".join(map(str, shape)), "pad": pad, **summary(times, "spherical_pad", "F.pad_circular")}


def cube_forward(shape: tuple[int, ...], pad: int, repeat: int) -> dict:
    cube = torch.rand(shape, generator=torch.Generator().manual_seed(0))
    flat = cube.view(-1, *shape[2:])  # the same faces as a batch of images
    times = interleaved_times(
        {
            "cube_pad": lambda: cube_pad(cube, pad),
            "F.pad_constant": lambda: F.pad(flat, (pad, pad, pad, pad)),
        },
        repeat,
    )
    return {"shape": "x".join(map(str, shape)), "pad": pad, **summary(times, "cube_pad", "F.pad_constant")}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--repeat", type=int, default=None, help="rounds per comparison (default 15, quick 5)")
    p.add_argument("--out", default=str(ROOT / "docs"))
    args = p.parse_args()
    repeat = args.repeat or (5 if args.quick else 15)
    eq = (2, 8, 32, 64) if args.quick else (16, 64, 256, 512)
    cb = (2, 6, 8, 16, 16) if args.quick else (16, 6, 64, 64, 64)
    result = {
        "machine": {
            "cpu_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "repeat": repeat,
        "target": f"spherical_pad <= {TARGET}x F.pad(mode='circular'), float32 {list(eq)}",
        "spherical_forward": [spherical_forward(eq, p_, repeat) for p_ in (1, 2, 3)],
        "spherical_backward": [spherical_backward(eq, 1, max(3, repeat // 3))],
        "cube_forward": [cube_forward(cb, p_, repeat) for p_ in (1, 3)],
    }
    print(json.dumps(result, indent=1))
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    path = out / ("bench_padding_quick.json" if args.quick else "bench_padding.json")
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
