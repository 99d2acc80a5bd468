"""Draw docs/frames.png: one marked map as each tool's equirect image (``torchenv.core.frames.convert_frame``).

    python scripts/make_frames_figure.py

The map of ``scripts/verify_frames_mitsuba.py`` (a coloured blob along each torchenv axis, a white one along
(1, 1, 1)) converted for each tool; each blob is labelled with its torchenv axis where the tool's image holds it
(found from the tool's frame matrix), so the figure reads as "where does our +X land in the tool's file".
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

from torchenv.core.frames import FRAMES, convert_frame, frame_matrix  # noqa: E402
from torchenv.core.geometry import dir_to_uv  # noqa: E402
from torchenv.io import linear_to_srgb  # noqa: E402

TOOLS = ("torchenv", "blender", "mitsuba", "unity", "unreal", "threejs")
NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z", "(1,1,1)")


def tone(x: torch.Tensor) -> torch.Tensor:
    return linear_to_srgb((x / (1 + x)).clamp(0, 1)).permute(1, 2, 0)


def main() -> None:
    tex = marked_map(128)
    fig, axes = plt.subplots(3, 2, figsize=(13, 10))
    for ax, tool in zip(axes.flat, TOOLS, strict=True):
        img = convert_frame(tex, "torchenv", tool)[0].float()
        ax.imshow(tone(img), extent=(0, 1, 1, 0), aspect=0.5)
        q = frame_matrix(tool)
        for (axis, _), name in zip(BLOBS, NAMES, strict=True):
            a = torch.tensor(axis, dtype=torch.float64)
            # The texel holding our direction a is where Q d(p) = a: d(p) = Q^T a.
            uv = dir_to_uv((q.T @ (a / a.norm())).view(1, 3))[0]
            u, v = float(uv[0]), float(uv[1])
            if v < 0.02 or v > 0.98:  # a pole: the whole top or bottom row
                u, v = 0.5, min(max(v, 0.04), 0.96)
            places = [(u, "center")] if 0.04 < u < 0.96 else [(0.005, "left"), (0.995, "right")]
            for x, ha in places:  # a blob on the wrap is half at each edge
                ax.text(x, v, name, color="white", ha=ha, va="center", fontsize=10, weight="bold")
        rows = " (rows on the poles)" if tool == "mitsuba" else ""
        ax.set_title(f"{tool}: {FRAMES[tool].world_source}{rows}", fontsize=7)
        ax.set_xticks([0, 0.25, 0.5, 0.75, 1])
        ax.set_yticks([0, 0.5, 1])
    fig.suptitle("One map as each tool's equirect file; labels: torchenv's axes", fontsize=12)
    fig.tight_layout()
    out = ROOT / "docs" / "frames.png"
    fig.savefig(out, dpi=80)
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
