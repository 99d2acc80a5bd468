"""The native library's first use inside a graph that ``torch.compile`` traces.

Building runs a compiler in a subprocess, which Dynamo cannot trace; :func:`loaded` is marked as a constant
result, so Dynamo calls it for real, once, and keeps the answer (which never changes afterwards). Imported by
:func:`torchenv._kernels.native.available` only while a graph is traced: marking the function imports Dynamo,
seconds that a plain ``import torchenv`` must not pay.

May import: torch and ``torchenv._kernels.native``.
"""

from __future__ import annotations

import torch

from torchenv._kernels import native


@torch.compiler.assume_constant_result
def loaded() -> bool:
    """Whether the kernels could be loaded (built first if need be)."""
    return native.library() is not None
