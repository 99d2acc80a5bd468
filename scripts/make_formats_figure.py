"""Draw docs/formats.png: one marked map in every environment-map format, each axis labelled where it lands.

    python scripts/make_formats_figure.py

The map of ``scripts/verify_frames_mitsuba.py`` (a coloured blob along each torchenv axis, a white one along
(1, 1, 1)) converted by ``torchenv.core.projection.convert`` into each format; each label is placed at the
format's own ``dir_to_uv`` of the axis, so the figure shows each format's frame as ``docs/conventions.md``
states it (a direction that lands on a rim, a corner or a fold is labelled at one of its places).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from verify_frames_mitsuba import BLOBS, marked_map  # noqa: E402

from torchenv.core.projection import PROJECTIONS, convert, get_projection  # noqa: E402
from torchenv.io import linear_to_srgb  # noqa: E402

NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z", "(1,1,1)")
SIZE = 192


def tone(x: torch.Tensor) -> torch.Tensor:
    return linear_to_srgb((x / (1 + x)).clamp(0, 1)).permute(1, 2, 0)


def main() -> None:
    tex = marked_map(SIZE)
    names = [p for p in PROJECTIONS]
    fig, axes = plt.subplots(2, 3, figsize=(14, 9))
    for ax, name in zip(axes.flat, names, strict=True):
        proj = get_projection(name)
        img = tex if name == "equirect" else convert(tex, "equirect", name, SIZE)
        h, w = img.shape[-2:]
        ax.imshow(tone(img[0].float()), extent=(0, 1, 1, 0), aspect=h / w)
        for (axis, _), label in zip(BLOBS, NAMES, strict=True):
            a = torch.tensor(axis, dtype=torch.float64)
            uv = proj.dir_to_uv((a / a.norm()).view(1, 3))[0]
            u, v = min(max(float(uv[0]), 0.03), 0.97), min(max(float(uv[1]), 0.03), 0.97)
            ax.text(u, v, label, color="white", ha="center", va="center", fontsize=10, weight="bold")
        ax.set_title(f"{name} {tuple(img.shape[-2:])}", fontsize=10)
        ax.set_xticks([0, 0.5, 1])
        ax.set_yticks([0, 0.5, 1])
        ax.set_xlabel("u")
        ax.set_ylabel("v")
    fig.suptitle("One map in every format (torchenv.core.projection); labels: torchenv's axes", fontsize=12)
    fig.tight_layout()
    out = ROOT / "docs" / "formats.png"
    fig.savefig(out, dpi=72)
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
