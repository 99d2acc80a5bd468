"""Process-wide runtime facts every layer asks: is a graph being captured, and the caches of constants.

The bottom of the package (imports torch only). Every cache of constants in the package is a
:func:`constant_cache`; :func:`clear_caches` (``torchenv.clear_caches()``) empties them all.
"""

from __future__ import annotations

import functools
import sys
import threading
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields, is_dataclass
from typing import Any, NamedTuple, TypeVar

import torch
from torch import Tensor

from torchenv._runtime import registry

__all__ = ["capturing_graph", "constant_cache", "clear_caches", "outside_trace", "CacheInfo", "caches"]

_F = TypeVar("_F", bound=Callable)
_CACHES: list = []
_builder = threading.local()  # .active: this thread builds constants for an export (see outside_trace)


class CacheInfo(NamedTuple):
    """As ``functools.lru_cache``'s ``cache_info()``."""

    hits: int
    misses: int
    maxsize: int
    currsize: int


def capturing_graph() -> bool:
    """Whether a graph is captured now (``torch.export``, ``torch.onnx.export``, ``torch.compile``, jit).

    Eager-only tricks (pseudo-batches sized by the thread count, Python loops over the batch) are skipped
    then.
    """
    return torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


def _plain(value: Any) -> bool:
    """Whether every tensor of ``value`` (a tensor, a tuple of them, or a dataclass of tables) is a plain
    tensor, none a tracer's subclass (a fake or proxy tensor)."""
    if is_dataclass(value) and not isinstance(value, type):
        items = [getattr(value, f.name) for f in fields(value)]
    elif isinstance(value, tuple | list):
        items = list(value)
    else:
        items = [value]
    return all(type(t) is Tensor for t in items if isinstance(t, Tensor))


def outside_trace(fn: Callable, args: tuple) -> Any:
    """``fn(*args)`` on a fresh thread, out of the reach of ``torch.export``'s tracer (and the jit tracer's).

    The one way a layer builds, while a graph is captured, what the graph is to take as constants. The tracer's
    dispatch modes (fake tensors, proxies) and torch-function modes are thread-local state, so a
    new thread builds real tensors: the exported program takes them as constants, as an eager call would
    build them (index tables made with data-dependent ops such as ``nonzero`` cannot be traced at all).
    """
    def run() -> Any:
        _builder.active = True  # nested cached calls build directly, and store nothing
        return fn(*args)

    with ThreadPoolExecutor(1, thread_name_prefix="torchenv-constants") as pool:
        return pool.submit(run).result()


def constant_cache(maxsize: int, capturing: Callable[[], bool] = capturing_graph) -> Callable[[_F], _F]:
    """LRU cache for functions of sizes, devices and dtypes that return constant tensors (or numpy tables).

    * eager calls are looked up and stored under a lock (thread-safe: threads that miss at once may each
      build the value, and all get the one stored first); entries are built outside
      ``torch.inference_mode()``, so that a first call under it does not leave tensors that later autograd
      calls cannot save; a value holding a tensor that is not a plain tensor (a fake or proxy tensor of a
      tracer nobody detected) is returned, never stored;
    * under ``torch.export`` (and so ``torch.onnx.export``) the value is built afresh outside the tracer
      (:func:`outside_trace`): real tensors, which enter the exported program as constants;
    * under ``torch.compile`` it is computed when the graph is traced and enters it as a constant
      (``torch.compiler.assume_constant_result``, applied on the first cached call inside a trace by
      :mod:`~torchenv._runtime.compile_marks`, so that importing torchenv does not import Dynamo); while another
      graph is captured (``capturing()``: jit tracing, a module's own switch) it is built afresh, in the graph;

    and nothing is stored while a graph is captured (the tracer's tensors must not outlive it). The cache is
    registered for :func:`clear_caches`; the wrapper has ``cache_info()`` and ``cache_clear()``.

    Args:
        maxsize: entries kept (least recently used first out).
        capturing: the predicate of a captured graph (a module with its own switch passes it here).
    """

    def decorate(fn: _F) -> _F:
        entries: OrderedDict[tuple, Any] = OrderedDict()
        lock = threading.Lock()
        stats = [0, 0]  # hits, misses

        # Under torch.compile the value is computed when the graph is traced and enters it as a constant, as
        # an eager call would build it: index tables made with data-dependent ops (``nonzero``) cannot be traced.
        index = _register(fn)

        @functools.wraps(fn)
        def wrapper(*args):
            if torch.compiler.is_dynamo_compiling():  # torch.compile (or a strict export)
                from torchenv._runtime import compile_marks  # noqa: F401  (marks the functions: see there)

                return registry.MARKED[index](*args)
            if torch.compiler.is_exporting():
                # On the builder's own thread (nested cached calls) build directly; else step out first.
                return fn(*args) if getattr(_builder, "active", False) else outside_trace(fn, args)
            if capturing():  # jit tracing, or the caller's own switch
                return fn(*args)
            with lock:
                if args in entries:
                    entries.move_to_end(args)
                    stats[0] += 1
                    return entries[args]
                stats[1] += 1
            with torch.inference_mode(False):
                value = fn(*args)
            if _plain(value):
                with lock:
                    if args in entries:  # another thread stored it meanwhile: all callers share one value
                        return entries[args]
                    entries[args] = value
                    while len(entries) > maxsize:
                        entries.popitem(last=False)
            return value

        def cache_clear() -> None:
            with lock:
                entries.clear()
                stats[:] = [0, 0]

        def cache_info() -> CacheInfo:
            with lock:
                return CacheInfo(stats[0], stats[1], maxsize, len(entries))

        wrapper.cache_clear = cache_clear
        wrapper.cache_info = cache_info
        _CACHES.append(wrapper)
        return wrapper

    return decorate


def _register(fn: Callable) -> int:
    """Register ``fn`` for marking; marked at once where the marks were made already (Dynamo is loaded)."""
    with registry.LOCK:
        registry.SOURCES.append(fn)
        mark = getattr(sys.modules.get("torchenv._runtime.compile_marks"), "mark", None)
        if mark is not None:  # the marks were made: mark the newcomer too
            registry.catch_up(mark)
        return len(registry.SOURCES) - 1


def caches() -> tuple[Callable, ...]:
    """Every registered cache (for tests and diagnostics: ``{c.__qualname__: c.cache_info() for c in caches()}``)."""
    return tuple(_CACHES)


def clear_caches() -> None:
    """Empty every cache of constants of the package (grids, taps, area weights, filter and index tables).

    Frees their memory (on every device) and resets their statistics; later calls rebuild what they need and
    return identical results. Caller-held state such as :class:`torchenv.PreparedTexture` is not a cache and
    is left as it is.
    """
    for cache in _CACHES:
        cache.cache_clear()
