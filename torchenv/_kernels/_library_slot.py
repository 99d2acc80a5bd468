"""Where :mod:`~torchenv._kernels._first_use` finds the loader of :mod:`~torchenv._kernels.native`, which fills
it when it is imported: neither of the two modules imports the other.

May import: the standard library only.
"""

from __future__ import annotations

from collections.abc import Callable

LOADER: list[Callable[[], object]] = []  # [torchenv._kernels.native.library]
