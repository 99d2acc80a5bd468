"""A contact sheet: a labelled grid of images drawn by matplotlib (text needs fonts) into one PNG.

May import: matplotlib, numpy, torch and :mod:`torchenv.io`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

__all__ = ["Cell", "lod_colours", "write_contact_sheet"]

Cell = tuple[np.ndarray, str]  # an (h, w, 3 or 4) image in [0, 1] and its label


def lod_colours(levels: np.ndarray, inside: np.ndarray, top: int) -> np.ndarray:
    """Levels ``(h, w)`` in ``[0, top]`` as magma colours ``(h, w, 4)``, black outside ``inside``."""
    from matplotlib import colormaps

    rgba = colormaps["magma"](levels / max(1, top))
    rgba[..., :3] *= inside[..., None]
    return rgba


def write_contact_sheet(path: str | os.PathLike, grid: Sequence[Sequence[Cell]], title: str, *,
                        overwrite: bool = False) -> None:
    """Draw ``grid`` (rows of labelled images) with a ``title`` and publish it as a PNG at ``path``.

    The object API with an explicit Agg canvas: no pyplot state, whatever backend the caller has chosen.
    """
    import torch
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from torchenv import io

    cols = max(len(row) for row in grid)
    fig = Figure(figsize=(cols * 2.6, len(grid) * 2.9), dpi=100)
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(len(grid), cols, squeeze=False)
    for r, row in enumerate(grid):
        for c in range(cols):
            ax = axes[r, c]
            ax.set_axis_off()
            if c < len(row):
                ax.imshow(row[c][0], interpolation="nearest")
                ax.set_title(row[c][1], fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())[..., :3].astype(np.float32) / 255.0
    io.write_image(path, torch.from_numpy(rgba).permute(2, 0, 1).contiguous(), overwrite=overwrite)
