"""Verification: a map converted for Mitsuba 3 (``convert_frame(..., "torchenv", "mitsuba")``) renders in Mitsuba as
the original renders here.

    nice python scripts/verify_frames_mitsuba.py            # H = 256, 96 x 96 views, 64 spp (about 10 s)
    nice python scripts/verify_frames_mitsuba.py --quick    # H = 64, 32 x 32 views, 16 spp

A marked, asymmetric map (coloured blobs along +-X, +-Y, +-Z and a white one along (1, 1, 1), on a smooth
gradient) is converted for Mitsuba and rendered by Mitsuba (``scalar_rgb``, ``envmap`` emitter with its default
``to_world``, a ``perspective`` sensor with ``fov_axis="x"`` built by ``look_at``, a box pixel filter,
``path`` integrator with ``hide_emitters=False`` and no geometry, so the image is the environment itself)
looking along +X, -X, +Y, -Y, +Z and -Z. torchenv's view of the original map is the bilinear lookup along a
pinhole camera's rays with the same forward, up and horizontal field of view (right = forward x up, image rows
down, as Mitsuba's images), averaged over a k x k grid inside each pixel (Mitsuba's box filter with stratified
samples). Each view's PSNR (peak: the map's maximum) is reported for the converted map, for the map only turned
(without Mitsuba's row grid: what modelling it is worth) and, as the control, for the unconverted one. Writes
``docs/frames_mitsuba.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchenv.core import frames  # noqa: E402
from torchenv.core.frames import convert_frame, frame_rotation  # noqa: E402
from torchenv.core.geometry import equirect_dirs  # noqa: E402
from torchenv.core.metrics import psnr  # noqa: E402
from torchenv.core.sampling import radial_sample  # noqa: E402
from torchenv.testing.reference import pinhole_dirs  # noqa: E402

#: (name, forward, up) of the views.
VIEWS = (("+X", (1, 0, 0), (0, 1, 0)), ("-X", (-1, 0, 0), (0, 1, 0)), ("+Y", (0, 1, 0), (0, 0, 1)),
         ("-Y", (0, -1, 0), (0, 0, 1)), ("+Z", (0, 0, 1), (0, 1, 0)), ("-Z", (0, 0, -1), (0, 1, 0)))
#: (direction, RGB) of the blobs: each axis its own colour, and a white mark off the axes.
BLOBS = (((1, 0, 0), (4.0, 0.2, 0.2)), ((-1, 0, 0), (0.2, 4.0, 4.0)), ((0, 1, 0), (0.2, 4.0, 0.2)),
         ((0, -1, 0), (4.0, 0.2, 4.0)), ((0, 0, 1), (0.2, 0.2, 4.0)), ((0, 0, -1), (4.0, 4.0, 0.2)),
         ((1, 1, 1), (4.0, 4.0, 4.0)))


def marked_map(height: int, blob_deg: float = 9.0) -> torch.Tensor:
    """``(1, 3, H, 2H)`` float64: a smooth gradient with Gaussian blobs (``blob_deg`` wide) at :data:`BLOBS`."""
    d = equirect_dirs(height, dtype=torch.float64)
    rgb = 0.3 + 0.15 * d[..., [0, 1, 2]] + 0.1 * d[..., [1, 2, 0]] ** 2
    k = 1 / (1 - math.cos(math.radians(blob_deg)))
    for axis, colour in BLOBS:
        a = torch.tensor(axis, dtype=torch.float64)
        a = a / a.norm()
        w = torch.exp(-k * (1 - d @ a))
        rgb = rgb + w.unsqueeze(-1) * torch.tensor(colour, dtype=torch.float64)
    return rgb.permute(2, 0, 1).unsqueeze(0)


def torchenv_view(tex: torch.Tensor, forward, up, size: int, fov: float, k: int) -> torch.Tensor:
    """``(3, size, size)``: the bilinear lookup along a pinhole camera's rays, the mean of k x k per pixel."""
    d = pinhole_dirs(size * k, size * k, forward, up, fov).double()
    img = radial_sample(tex, d, "bilinear")[0]
    return img.reshape(3, size, k, size, k).mean((2, 4))


def mitsuba_view(mi, tex: torch.Tensor, forward, up, size: int, fov: float, spp: int) -> torch.Tensor:
    """``(3, size, size)``: Mitsuba's render of the map ``tex`` (given in Mitsuba's frame) as its environment."""
    arr = np.ascontiguousarray(tex[0].permute(1, 2, 0).numpy().astype(np.float32))
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "hide_emitters": False},
        "sensor": {
            "type": "perspective", "fov": fov, "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=list(forward), up=list(up)),
            "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": "stratified", "sample_count": spp},
        },
        "emitter": {"type": "envmap", "bitmap": mi.Bitmap(arr)},
    })
    img = np.array(mi.render(scene), dtype=np.float64)
    return torch.from_numpy(img).permute(2, 0, 1)


def verify(height: int, size: int, spp: int, fov: float = 70.0) -> dict:
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    tex = marked_map(height)
    conv = convert_frame(tex, "torchenv", "mitsuba")
    # Mitsuba's turn without its row grid: what the rows are worth.
    turned = frames._rotate(tex, "equirect", frame_rotation("torchenv", "mitsuba"))
    peak = float(tex.max())
    k = math.isqrt(spp)
    views = {}
    for name, forward, up in VIEWS:
        ref = torchenv_view(tex, forward, up, size, fov, k)
        got = mitsuba_view(mi, conv, forward, up, size, fov, spp)
        raw = mitsuba_view(mi, tex, forward, up, size, fov, spp)
        rot = mitsuba_view(mi, turned, forward, up, size, fov, spp)
        views[name] = {"psnr_converted_db": round(psnr(got, ref, peak=peak), 2),
                       "psnr_turned_without_rows_db": round(psnr(rot, ref, peak=peak), 2),
                       "psnr_unconverted_db": round(psnr(raw, ref, peak=peak), 2)}
    return {"mitsuba": mi.__version__, "variant": "scalar_rgb", "height": height, "view_size": size, "spp": spp,
            "fov_deg": fov, "views": views}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="H = 64, 32 x 32 views, 16 spp")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "frames_mitsuba.json")
    args = ap.parse_args()
    height, size, spp = (64, 32, 16) if args.quick else (256, 96, 64)
    result = verify(height, size, spp)
    result["machine"] = platform.platform()
    result["command"] = "python scripts/verify_frames_mitsuba.py" + (" --quick" if args.quick else "")
    for name, v in result["views"].items():
        print(f"{name}: converted {v['psnr_converted_db']:6.2f} dB   turned without the row grid "
              f"{v['psnr_turned_without_rows_db']:6.2f} dB   unconverted {v['psnr_unconverted_db']:6.2f} dB")
    if not args.quick:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
