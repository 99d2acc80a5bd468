"""Shared pieces of the augmentations: rotation modes, refusals, resample flags."""


from __future__ import annotations

from typing import Any

import torch
from kornia.constants import Resample

from torchenv.core._checks import check_choice

ROTATION_MODES = ("bilinear", "nearest", "area")


def _refuse(kind: str) -> NotImplementedError:
    return NotImplementedError(
        f"{kind} cannot follow a panorama rotation: its recorded transform is a 3-D rotation of directions "
        "(B, 3, 3), not a pixel homography, and a box or point on an equirect map does not stay a box or a "
        "point under it. Rotate directions with the recorded transform_matrix instead, or pass only "
        "'input' and 'mask' data keys."
    )


def refuse_tracing(name: str, core: str) -> None:
    """Refuse the jit tracer (``torch.onnx.export(..., dynamo=False)``, ``torch.jit.trace``): it would freeze one
    random draw into the graph (or fail on the loops over drawn values), which no export should ship."""
    if torch.jit.is_tracing():
        raise RuntimeError(f"{name} draws random parameters at every call and has no graph form; export its "
                           f"deterministic core, {core}, with torchenv.export.export_onnx")


def _resample_mode(value: Any, allowed: tuple[str, ...]) -> str:
    mode = value.name.lower() if isinstance(value, Resample) else value
    return check_choice(mode, allowed, "resample")
