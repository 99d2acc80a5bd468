"""One task of a batch job and what it gives: the result record, the one-line error, the call that makes it.

May import: the standard library (the task functions themselves import what they need).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["EngineError", "TaskResult", "one_line", "call_task"]


class EngineError(Exception):
    """The engine cannot run at all (Ray missing, a cluster that cannot be reached); the message says why."""


@dataclass
class TaskResult:
    """What one task gave: ``record`` (the task function's result) when ``ok``, else ``error`` (one line).

    ``node`` is the Ray node id that ran the task (``'local'`` for the local engine), ``pid`` its process,
    ``start`` when it began (``time.time()``), ``seconds`` its wall time, ``notes`` the warnings it raised
    (those of a Ray task, which the caller shows; a local task's warnings show as they happen).
    """

    index: int
    ok: bool
    record: dict[str, Any] = field(default_factory=dict)
    error: str = ""
    node: str = "local"
    pid: int = 0
    start: float = 0.0
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)


def one_line(e: BaseException) -> str:
    """The message of ``e`` on one line; the type is named where the message alone would not say what failed.

    Example:
        >>> one_line(ValueError("bad\\n  size"))
        'bad size'
        >>> one_line(MemoryError())
        'out of memory'
        >>> one_line(KeyError("x"))
        "KeyError: 'x'"
    """
    msg = " ".join(str(e).split())
    if isinstance(e, MemoryError):
        return "out of memory" + (f": {msg}" if msg else "")
    if isinstance(e, (OSError, ValueError, TypeError, EngineError)) and msg:
        return msg
    if type(e).__name__ == "UsageError" and msg:  # the CLI's, without importing it
        return msg
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__



def call_task(fn: Callable[[dict], Mapping], index: int, task: dict, node: str = "local") -> TaskResult:
    """Run one task; an exception becomes its failed result (KeyboardInterrupt and SystemExit pass)."""
    began, start = time.time(), time.perf_counter()
    try:
        # Through JSON on either engine, so that a result that could not travel back from a Ray worker fails
        # with the local engine too.
        record, ok, error = json.loads(json.dumps(dict(fn(task)))), True, ""
    except Exception as e:  # one bad input fails only its own task
        record, ok, error = {}, False, one_line(e)
    return TaskResult(index, ok, record=record, error=error, node=node, pid=os.getpid(), start=began,
                      seconds=time.perf_counter() - start)
