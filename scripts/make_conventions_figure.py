"""Draw docs/conventions.png: the equirect and cube-map conventions on the embedded default scene."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchenv.core.conversion import cube_to_equirect  # noqa: E402
from torchenv.core.procedural import default_cube_map  # noqa: E402
from torchenv.io import linear_to_srgb  # noqa: E402


def tone(x: torch.Tensor) -> torch.Tensor:
    return linear_to_srgb((x / (1 + x)).clamp(0, 1)).permute(1, 2, 0)


def main() -> None:
    s = 128
    cube = default_cube_map(s)
    equi = cube_to_equirect(cube, s)[0]
    fig, ax = plt.subplots(1, 2, figsize=(14, 4.6), gridspec_kw={"width_ratios": [2, 1.45]})
    ax[0].imshow(tone(equi), extent=(0, 1, 1, 0), aspect=0.5)
    for u, name in ((0, "+X"), (0.25, "+Z"), (0.5, "-X"), (0.75, "-Z"), (1.0, "+X")):
        ax[0].axvline(u, color="w", lw=0.6, ls=":")
        ax[0].text(u, 0.52, name, color="yellow", ha="center", fontsize=11, weight="bold")
    ax[0].text(0.5, 0.04, "+Y (v = 0, row 0)", color="yellow", ha="center", fontsize=10)
    ax[0].text(0.5, 0.98, "-Y (v = 1)", color="yellow", ha="center", fontsize=10)
    ax[0].set(
        xlabel="u = atan2(z, x) / 2pi, wrapped to [0, 1)",
        ylabel="v = acos(y / |d|) / pi",
        title="equirect (B, C, H, 2H): texel (i, j) centre at ((j + .5) / W, (i + .5) / H)",
    )
    ax[0].text(0.5, 0.62, "atan2 branch cut\n(z = +-0, x < 0)", color="w", ha="center", fontsize=8)
    # Horizontal cross of the GL faces as stored (row 0 at the top, s to the right).
    img = torch.zeros(3 * s, 4 * s, 3)
    cells = {2: (0, 1), 1: (1, 0), 4: (1, 1), 0: (1, 2), 5: (1, 3), 3: (2, 1)}
    names = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
    for f, (r, c) in cells.items():
        img[r * s : (r + 1) * s, c * s : (c + 1) * s] = tone(cube[0, f])
    ax[1].imshow(img)
    for f, (r, c) in cells.items():
        ax[1].text(
            c * s + s / 2,
            r * s + s / 2,
            f"{f}: {names[f]}",
            color="yellow",
            ha="center",
            va="center",
            fontsize=11,
            weight="bold",
        )
        ax[1].annotate(
            "",
            xy=(c * s + s * 0.45, r * s + 8),
            xytext=(c * s + 4, r * s + 8),
            arrowprops={"arrowstyle": "->", "color": "w", "lw": 0.8},
        )
        ax[1].text(c * s + s * 0.47, r * s + 10, "s", color="w", fontsize=7, va="center")
        ax[1].annotate(
            "",
            xy=(c * s + 8, r * s + s * 0.45),
            xytext=(c * s + 8, r * s + 4),
            arrowprops={"arrowstyle": "->", "color": "w", "lw": 0.8},
        )
        ax[1].text(c * s + 10, r * s + s * 0.5, "t", color="w", fontsize=7)
    ax[1].set(title="cube (B, 6, C, S, S), GL order; 'hcross' layout", xticks=[], yticks=[])
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "conventions.png", dpi=100)


if __name__ == "__main__":
    main()
