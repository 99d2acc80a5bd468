"""Marks every cached function as a constant result for ``torch.compile``; imported on the first cached call
inside a graph that Dynamo traces.

Dynamo executes an import for real while it traces, so this module's top level marks the functions then
(calling ``torch.compiler.assume_constant_result`` inside the traced code would not trace). Marking imports
Dynamo, seconds that a plain ``import torchenv`` must not pay; by the time this runs, Dynamo is loaded anyway.

May import: torch and :mod:`torchenv._runtime.registry`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch

from torchenv._runtime import registry


def mark(fn: Callable) -> Callable:
    """A twin of ``fn`` marked as a constant result (the mark is an attribute: ``fn`` itself stays unmarked)."""
    return torch.compiler.assume_constant_result(functools.wraps(fn)(lambda *a: fn(*a)))


with registry.LOCK:
    registry.catch_up(mark)
