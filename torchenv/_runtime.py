"""Process-wide runtime facts every layer asks: is a graph being captured, and the caches of constants.

The bottom of the package (imports torch only). ``clear_caches()`` empties every cache registered here.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import torch

__all__ = ["capturing_graph", "constant_cache", "clear_caches"]

_F = TypeVar("_F", bound=Callable)
_CACHES: list = []


def capturing_graph() -> bool:
    """Whether a graph is captured now (``torch.export``, ``torch.onnx.export``, ``torch.compile``, jit).

    Eager-only tricks (pseudo-batches sized by the thread count, Python loops over the batch) are skipped
    then.
    """
    return torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


def constant_cache(maxsize: int) -> Callable[[_F], _F]:
    """``functools.lru_cache`` for functions of sizes, devices and dtypes that return constant tensors.

    ``torch.export`` (and so ``torch.onnx.export``) runs the model on fake tensors: the constants are then
    built as real tensors, outside the tracer, so they enter the exported graph as constants and the cache,
    shared with eager calls, never holds fake tensors.
    """

    def decorate(fn: _F) -> _F:
        cached = functools.lru_cache(maxsize=maxsize)(fn)

        @functools.wraps(fn)
        def wrapper(*args):
            if torch.compiler.is_exporting():
                # Step out of the tracer: its fake-tensor and proxy dispatch modes and its torch-function mode.
                from torch.utils._python_dispatch import _disable_current_modes

                with _disable_current_modes(), torch._C.DisableTorchFunction(), torch.inference_mode(False):
                    return cached(*args)
            if capturing_graph():  # jit tracing, torch.compile: build afresh, store nothing made there
                return fn(*args)
            with torch.inference_mode(False):  # plain tensors even when first filled under inference_mode
                return cached(*args)

        wrapper.cache_clear = cached.cache_clear
        wrapper.cache_info = cached.cache_info
        _CACHES.append(wrapper)
        return wrapper

    return decorate


def clear_caches() -> None:
    """Empty every cache of constants (grids, taps, area weights, filter tables) of every size and device."""
    for cache in _CACHES:
        cache.cache_clear()
