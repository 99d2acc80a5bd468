"""The native library's first use inside a graph that ``torch.compile`` traces.

Building runs a compiler in a subprocess, which Dynamo cannot trace; :func:`loaded` is marked as a constant
result, so Dynamo calls it for real, once, and keeps the answer (which never changes afterwards). Imported by
:func:`torchenv._kernels.native.available` only while a graph is traced: marking the function imports Dynamo,
seconds that a plain ``import torchenv`` must not pay. It reaches the loader through
:mod:`~torchenv._kernels._library_slot`, so that it does not import the module that imports it.

May import: torch and :mod:`torchenv._kernels._library_slot`.
"""

from __future__ import annotations

import torch

from torchenv._kernels._library_slot import LOADER


@torch.compiler.assume_constant_result
def loaded() -> bool:
    """Whether the kernels could be loaded (built first if need be)."""
    return LOADER[0]() is not None
