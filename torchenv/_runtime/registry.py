"""The functions of the caches of constants, and their twins marked as constants for ``torch.compile``.

Apart from :mod:`torchenv._runtime` so that :mod:`~torchenv._runtime.compile_marks` can fill it without
importing the module that imports it (no import cycle).

May import: the standard library only.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

SOURCES: list[Callable] = []  # the cached functions, by registration index
MARKED: list[Callable] = []  # their twins marked by torch.compiler.assume_constant_result, once marking began
LOCK = threading.Lock()


def catch_up(mark: Callable[[Callable], Callable]) -> None:
    """Mark the functions registered since the last marking (the caller holds :data:`LOCK`): the two lists stay
    aligned by index."""
    MARKED.extend(mark(fn) for fn in SOURCES[len(MARKED):])
