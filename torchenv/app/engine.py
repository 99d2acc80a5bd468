"""Batch jobs: one job description (a list of per-file tasks and a pure function per task), two engines.

A directory command (``torchenv convert``, ``torchenv bake``) plans its whole job first: a list of tasks, each a
plain JSON-able ``dict`` (the input, its outputs, the options), and one top-level function ``fn(task) -> dict``
that does one task and returns a JSON-able result record. Then :func:`run_tasks` runs them:

- ``engine='local'``: one after the other in this process (the default);
- ``engine='ray'``: with Ray Data (:mod:`torchenv.app.ray`), on this machine or a cluster.

Either way every task gives one :class:`~torchenv.app.tasks.TaskResult`, in task order. A task whose function
raises fails alone (its one-line error is in its result); a Ray worker that dies (killed, out of memory) is
retried by Ray, and a task whose worker died ``max_retries + 1`` times fails alone too. ``fn`` must be safe to
run again after a kill: every output is published atomically (:mod:`torchenv._files`), so a rerun finds either
nothing or a complete file; a grouped Ray job keeps a journal (:mod:`torchenv.app.journal`). The window that
remains: a worker killed after a task published its output and before its record was written runs that task
again, which then meets its own output (``refusing to overwrite``, the task's error).

May import: :mod:`torchenv.app.tasks`; :mod:`torchenv.app.ray` for ``engine='ray'`` (the command line's side of a
job is :mod:`torchenv.app.jobs`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from torchenv.app.tasks import EngineError, TaskResult, call_task, one_line

__all__ = ["ENGINES", "DEFAULT_MAX_RETRIES", "EngineError", "TaskResult", "one_line", "run_tasks", "check_engine"]

ENGINES = ("local", "ray")
DEFAULT_MAX_RETRIES = 3  # reruns of a task whose Ray worker died, before that task fails


def run_tasks(
    tasks: Sequence[Mapping[str, Any]],
    fn: Callable[[dict], Mapping[str, Any]],
    *,
    engine: str = "local",
    address: str | None = None,
    num_cpus: int | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    connect_timeout: float = 10.0,
    on_result: Callable[[TaskResult], None] | None = None,
    journal: str | os.PathLike[str] | None = None,
) -> list[TaskResult]:
    """Run ``fn`` on every task with ``engine``; one :class:`TaskResult` per task, in task order.

    Args:
        tasks: JSON-able dicts, one per input (they travel to Ray workers as JSON).
        fn: a top-level (importable) function ``fn(task) -> dict`` with a JSON-able result; it must be safe to
            run twice on one task (Ray reruns the task of a worker that died).
        engine: ``'local'`` (in this process, in order) or ``'ray'`` (Ray Data).
        address: Ray only: ``None`` starts Ray on this machine; ``'auto'``, ``'host:port'`` (the head's GCS
            port, 6379 by default) or ``'ray://host:port'`` (Ray Client) joins a running cluster, after a
            handshake bounded by ``connect_timeout`` seconds.
        num_cpus: Ray only: the CPUs of the Ray started here, or the most tasks at once on a joined cluster.
            Each Ray task takes one CPU and runs torch with one thread.
        max_retries: Ray only: reruns of a task whose worker died, before it fails.
        on_result: called in this process with each result as it arrives (completion order for Ray, a group's
            results together when its Ray task ends).
        journal: Ray only (the local engine runs each task once and ignores it): an existing directory that
            every node sees at this path, e.g. the job's output directory. The job's journal is made inside it
            and removed at the end, and the tasks then run in groups (see the module docstring); without it,
            one Ray task per task.

    Raises:
        ValueError: an unknown engine, or Ray options with the local engine. EngineError: Ray is not installed,
            or the cluster cannot be reached.

    Example:
        >>> from torchenv.app.engine import run_tasks
        >>> [(r.ok, r.record) for r in run_tasks([{"x": 2}, {"x": 3}], _square)]
        [(True, {'y': 4}), (True, {'y': 9})]
        >>> run_tasks([{"x": "a"}], _square)[0].error
        "can't multiply sequence by non-int of type 'str'"
    """
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; use one of {', '.join(ENGINES)}")
    if num_cpus is not None and num_cpus < 1:
        raise ValueError(f"num_cpus must be >= 1, got {num_cpus}")
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
        raise ValueError(f"max_retries must be an int >= 0, got {max_retries!r}")
    if engine == "local":
        if address is not None or num_cpus is not None:
            raise ValueError("address and num_cpus are options of the ray engine (engine='ray')")
        results = []
        # Each task through JSON, as it travels to a Ray worker: what works here works there.
        for i, task in enumerate([json.loads(json.dumps(dict(t))) for t in tasks]):
            results.append(call_task(fn, i, task))
            if on_result is not None:
                on_result(results[-1])
        return results
    from torchenv.app.ray import run_ray

    return run_ray(tasks, fn, address, num_cpus, max_retries, connect_timeout, on_result, journal)


def _square(task: dict) -> dict:  # the doctest's task function
    return {"y": task["x"] * task["x"]}


def check_engine(args: Any) -> None:
    """Refuse engine options that do not go together, and (``--engine ray``) a missing Ray or unreachable
    ``--address``, before any work: ValueError for bad usage, :class:`EngineError` otherwise."""
    if args.engine != "ray":
        given = [o for o, v in (("--address", args.address), ("--num-cpus", args.num_cpus)) if v is not None]
        if given:
            raise ValueError(f"{' and '.join(given)} {'is an option' if len(given) == 1 else 'are options'} of "
                             "--engine ray")
        return
    if args.num_cpus is not None and args.num_cpus < 1:
        raise ValueError(f"--num-cpus must be >= 1, got {args.num_cpus}")
    from torchenv.app.ray import CONNECT_TIMEOUT_S, check_reachable, import_ray, resolve_target

    import_ray()
    if args.address is not None:
        check_reachable(resolve_target(args.address), CONNECT_TIMEOUT_S)


