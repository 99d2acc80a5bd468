"""Batch jobs: one job description (a list of per-file tasks and a pure function per task), two engines.

A directory command (``torchenv convert``, and every later one such as ``torchenv bake``) plans its whole job
first: a list of tasks, each a plain JSON-able ``dict`` (the input, its outputs, the options), and one
top-level function ``fn(task) -> dict`` that does one task and returns a JSON-able result record. Then
:func:`run_tasks` runs them:

- ``engine='local'``: one after the other in this process (the default; the CLI's progress bar and summary);
- ``engine='ray'``: with Ray Data, ``ray.data.from_items(groups).flat_map(...)``, on a Ray cluster started here
  (``address=None``) or joined (``address='auto'``, ``'host:port'``, ``'ray://host:port'``). Ray is imported
  only then (``pip install -e ".[ray]"``). With a ``journal`` directory the tasks go in small groups, one block
  (so one Ray task) per group, since Ray Data's cost per Ray task (scheduling, a round trip through the driver:
  measured at about 0.15 s per task with both of 2 cores busy) is then paid per group instead of per input. The
  groups shrink towards the end of the job (:func:`group_sizes`), so that the CPUs finish together. Without a
  journal, one Ray task per input.

Either way every task gives one :class:`TaskResult`, in task order. A task whose function raises fails alone
(its one-line error is in its result); a Ray worker that dies (killed, out of memory) is retried by Ray, and a
task whose worker died ``max_retries + 1`` times fails alone too. ``fn`` must be safe to run again after a
kill: the commands write each output atomically (a temporary file, then a link), so a rerun finds either
nothing or a complete file.

Reruns with groups: Ray reruns a whole group, whose earlier tasks may have published outputs that a second run
would refuse to overwrite. So a grouped job keeps a journal, a fresh directory ``.torchenv-journal-*`` inside
``journal``, removed at the end of the job (one whose driver was killed stays behind; delete it): each task's
result record is written there atomically right after the task, with the count of its attempts written just
before; a rerun returns a recorded result instead of running the task again, and
fails a task (alone) whose attempts are used up instead of dying on it again. The window that remains: a worker
killed after a task published its output and before its record was written runs that task again, which then
meets its own output (``refusing to overwrite``, the task's error). On a cluster every node must see the inputs,
the outputs and the journal at the same paths (a shared filesystem) and have torchenv installed.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import secrets
import shutil
import socket
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

ENGINES = ("local", "ray")
RAY_EXTRA = 'pip install -e ".[ray]"'
CONNECT_TIMEOUT_S = 10.0  # an --address that does not answer the handshake within this long is refused
DEFAULT_MAX_RETRIES = 3  # reruns of a task whose Ray worker died, before that task fails
# Grouping on Ray (group_sizes): each group takes 1 / (GROUP_SHARE * CPUs) of the tasks not yet grouped, at
# most MAX_GROUP of them: big groups while there is much left (Ray's cost per task paid rarely), single tasks at
# the end (the CPUs, or a cluster's nodes, finish together); MAX_GROUP bounds how long one Ray task runs.
GROUP_SHARE = 2
MAX_GROUP = 8
JOURNAL_PREFIX = ".torchenv-journal-"  # the journal's directory inside the ``journal`` given to run_tasks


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


def _call(fn: Callable[[dict], Mapping], index: int, task: dict, node: str = "local") -> TaskResult:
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


def run_tasks(
    tasks: Sequence[Mapping[str, Any]],
    fn: Callable[[dict], Mapping[str, Any]],
    *,
    engine: str = "local",
    address: str | None = None,
    num_cpus: int | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    connect_timeout: float = CONNECT_TIMEOUT_S,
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
        >>> from torchenv.batch import run_tasks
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
            results.append(_call(fn, i, task))
            if on_result is not None:
                on_result(results[-1])
        return results
    return _run_ray(tasks, fn, address, num_cpus, max_retries, connect_timeout, on_result, journal)


def _square(task: dict) -> dict:  # the doctest's task function
    return {"y": task["x"] * task["x"]}


# --------------------------------------------------------------------------------------------- ray


def _import_ray() -> Any:
    try:
        import ray
        import ray.data  # noqa: F401  (the extra is ray[data])
    except ImportError as e:
        raise EngineError(f"--engine ray needs Ray Data, which is not installed ({one_line(e)}): {RAY_EXTRA}") from e
    return ray


def parse_address(address: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of a Ray address: ``'host:port'``, ``'ray://host:port'`` or ``'[v6]:port'``.

    Example:
        >>> parse_address("ray://head:10001"), parse_address("10.0.0.5:6379")
        (('ray://', 'head', 10001), ('', '10.0.0.5', 6379))
    """
    scheme = "ray://" if address.startswith("ray://") else ""
    rest = address[len(scheme):].rstrip("/")
    host, sep, port = rest.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    bad_host = not host or any(c in host for c in "/@ ") or (":" in host and not rest.startswith("["))
    if not sep or bad_host or not port.isdigit() or not 0 < int(port) < 65536:
        raise EngineError(f"--address {address!r} is not auto, host:port or ray://host:port")
    return scheme, host, int(port)


def _resolve_auto() -> str | None:
    """The address ``'auto'`` stands for: $RAY_ADDRESS, else the cluster ``ray start`` recorded on this machine."""
    env = os.environ.get("RAY_ADDRESS", "")
    if env and env != "auto":
        return env
    try:  # written by `ray start --head`, read by ray.init(address="auto") too
        with open(os.path.join(os.environ.get("RAY_TMPDIR", "/tmp/ray"), "ray_current_cluster")) as f:
            return f.read().strip() or None
    except OSError:
        return None


# The HTTP/2 connection preface and an empty SETTINGS frame: Ray's GCS and Ray Client servers are gRPC (HTTP/2)
# and answer with a SETTINGS frame at once. A TCP connect alone is not enough: a port that accepts and never
# answers leaves ray.init waiting forever.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def check_reachable(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Raise :class:`EngineError` unless a gRPC server answers at the Ray ``address`` within ``timeout`` s."""
    _, host, port = parse_address(address)
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host, port), timeout=timeout) as s:
            s.settimeout(max(0.1, deadline - time.monotonic()))
            s.sendall(_H2_PREFACE)
            head = s.recv(9)
    except TimeoutError:
        raise EngineError(f"Ray cluster at {address} did not answer within {timeout:g} s (check the address, "
                          "and that `ray start --head` runs there)") from None
    except OSError as e:
        raise EngineError(f"cannot reach a Ray cluster at {address}: {one_line(e)} (check the address, and that "
                          "`ray start --head` runs there)") from None
    if len(head) < 9 or head[3] != 0x04:  # not an HTTP/2 SETTINGS frame: not a gRPC server
        raise EngineError(f"{address} answered, but not as a Ray cluster (Ray's GCS port is 6379 by default, "
                          "Ray Client's 10001 with ray://)")


def group_sizes(n: int, cpus: float) -> list[int]:
    """How many of ``n`` tasks each Ray task runs, in order, on ``cpus`` CPUs: each group takes
    ``1 / (GROUP_SHARE * cpus)`` of the tasks not yet grouped, rounded up, at most :data:`MAX_GROUP`.

    Guided scheduling: the groups shrink as the job goes on, down to single tasks at its end, so a CPU that
    finishes its group while another still runs one finds small groups left, and the CPUs finish within about
    one task of each other, however many groups there are.

    Example:
        >>> group_sizes(64, 2)
        [8, 8, 8, 8, 8, 6, 5, 4, 3, 2, 1, 1, 1, 1]
        >>> group_sizes(8, 2), group_sizes(3, 16), group_sizes(0, 2)
        ([2, 2, 1, 1, 1, 1], [1, 1, 1], [])
    """
    sizes, left = [], n
    while left > 0:
        sizes.append(max(1, min(MAX_GROUP, math.ceil(left / (GROUP_SHARE * max(1.0, cpus))))))
        left -= sizes[-1]
    return sizes


def _journal_write(path: str, obj: object) -> None:
    """``obj`` as JSON at ``path`` through a temporary file and a rename: a reader sees all of it or nothing.

    Not :func:`torchenv.io.write_json`: the journal only has to survive a killed worker, not a power cut (no
    fsync), and it lives in a directory of its own that the job removes, so there are no stale temporaries of
    other writers to look for (that scan of the directory on every write would make a job of N files O(N^2)).
    """
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f)
    os.replace(tmp, path)


def _entry(journal: str, index: int, kind: str) -> str:
    """The journal's file of task ``index``: ``json`` its result record, ``tries`` the count of its attempts."""
    return os.path.join(journal, f"{index}.{kind}")


def _recorded(journal: str, index: int) -> TaskResult | None:
    """The result of task ``index`` recorded in the job's ``journal``, if an earlier attempt finished it."""
    try:
        with open(_entry(journal, index, "json")) as f:
            return TaskResult(**json.load(f))
    except FileNotFoundError:
        return None


def _attempts(journal: str, index: int) -> int:
    """How many attempts at task ``index`` began (the journal's count; 0 when none did)."""
    try:
        with open(_entry(journal, index, "tries")) as f:
            return int(json.load(f))
    except FileNotFoundError:
        return 0


def _died_error(attempts: int, why: str) -> str:
    return f"its Ray task failed {attempts} times: {why}"


WORKER_DIED = "its Ray worker died (killed, or out of memory?); see the Ray logs"


def run_group(items: Sequence[tuple[int, dict]], fn: Callable[[dict], Mapping], journal: str | None,
              max_tries: int, node: str = "local") -> list[TaskResult]:
    """Run one group of ``(index, task)`` one after another; one :class:`TaskResult` each, warnings in its notes.

    With a ``journal`` (the job's journal directory) this is safe to rerun after the process died: a task whose
    result is recorded there is not run again (its record is returned); the others count an attempt, run, and
    record their result; a task whose ``max_tries`` attempts all began without finishing (each killed its
    process) fails without another. Without a journal every task just runs.
    """
    results = []
    for index, task in items:
        done = _recorded(journal, index) if journal is not None else None
        if done is not None:
            results.append(done)
            continue
        if journal is not None:
            tries = _attempts(journal, index)
            if tries >= max_tries:  # every attempt so far died in this task: it fails alone, the group goes on
                res = TaskResult(index, False, error=_died_error(tries, WORKER_DIED), node=node, pid=os.getpid(),
                                 start=time.time())
                _journal_write(_entry(journal, index, "json"), asdict(res))
                results.append(res)
                continue
            _journal_write(_entry(journal, index, "tries"), tries + 1)  # before: a kill counts
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = _call(fn, index, task, node=node)
        res.notes = [str(w.message) for w in caught]
        if journal is not None:
            _journal_write(_entry(journal, index, "json"), asdict(res))
        results.append(res)
    return results


def _ray_group(row: dict, fn: Callable, threads: int, journal: str | None, max_tries: int) -> list[dict]:
    """One Ray Data row, a group of tasks in (as JSON: no Arrow schema to agree on), a row per result out."""
    import OpenImageIO as oiio
    import ray
    import torch

    # As many threads as the task has CPUs, in torch and in the image codecs: tasks side by side do not
    # oversubscribe the node's cores.
    torch.set_num_threads(threads)
    oiio.attribute("threads", threads)
    oiio.attribute("exr_threads", threads)
    node = ray.get_runtime_context().get_node_id()
    if journal is not None and not os.path.isdir(journal):
        raise EngineError(f"the job's journal {journal} is not on node {node}: every node must see the outputs "
                          "at the same paths (a shared filesystem)")
    items = [(int(i), t) for i, t in json.loads(row["group"])]
    return [{"index": r.index, "result": json.dumps(asdict(r))} for r in run_group(items, fn, journal, max_tries, node)]


def _target(address: str) -> str:
    """The address to join for ``--address``: ``auto`` resolved, or as given."""
    if address != "auto":
        return address
    target = _resolve_auto()
    if target is None:
        raise EngineError("--address auto found no running Ray cluster on this machine (none started with "
                          "`ray start --head`, and RAY_ADDRESS is unset); give host:port, or leave --address out "
                          "to start Ray here")
    return target


class _DroppedBlocks(logging.Filter):
    """Keeps the exceptions of the blocks Ray Data drops (it logs each one); lets no record through."""

    def __init__(self) -> None:
        super().__init__()
        self.errors: list[str] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[1] is not None:
            self.errors.append(one_line(record.exc_info[1]))
        return False

    def why(self) -> str:
        if not self.errors:
            return WORKER_DIED
        common = max(set(self.errors), key=self.errors.count)
        return common if len(common) < 300 else common[:297] + "..."


def _connect(ray: Any, address: str | None, num_cpus: int | None, timeout: float) -> bool:
    """Start or join Ray; True when this call started it (and so shuts it down)."""
    if ray.is_initialized():  # a caller (a notebook, a test) that already chose its cluster
        return False
    kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.ERROR, "configure_logging": True}
    if address is None:
        # A Ray started here runs whatever any client that reaches it sends (no authentication by default), so
        # it listens on loopback only. Its servers (GCS, the raylet's node and object managers, each worker's,
        # the agents) bind to all interfaces unless the node's IP is exactly 127.0.0.1; and on Linux ray.init
        # replaces a loopback _node_ip_address by this host's network address unless Ray clusters are off
        # (ray_constants.ENABLE_RAY_CLUSTER, from RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER when Ray is imported), so
        # they are off while this node starts. Checked after: a Ray that ignored all this is shut down.
        loopback = "127.0.0.1"
        constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
        clusters = getattr(constants, "ENABLE_RAY_CLUSTER", None)
        if clusters is not None:
            constants.ENABLE_RAY_CLUSTER = False
        try:
            ray.init(num_cpus=num_cpus, include_dashboard=False, dashboard_host=loopback, _node_ip_address=loopback,
                     **kwargs)
        finally:
            if clusters is not None:
                constants.ENABLE_RAY_CLUSTER = clusters
        ip = ray.util.get_node_ip_address()
        if ip != loopback:
            ray.shutdown()
            raise EngineError(f"the Ray started here took the address {ip}, not {loopback}, so it was stopped "
                              "(it must not listen on the network); start Ray yourself and give its --address")
        return True
    target = _target(address)
    check_reachable(target, timeout)
    if target.startswith("ray://"):
        try:
            import grpc  # noqa: F401  (Ray Client needs it; ray[data] does not bring it)
        except ImportError:
            raise EngineError(f"--address {address} uses Ray Client, which needs pip install 'ray[client]'; or "
                              "give the head's GCS address host:6379") from None
    try:
        ray.init(address=target, **kwargs)
    except (ConnectionError, RuntimeError) as e:
        raise EngineError(f"cannot join the Ray cluster at {target}: {one_line(e)}") from None
    return True


def _cpus(ray: Any, address: str | None, num_cpus: int | None) -> float:
    """The CPUs the job's tasks share: the Ray cluster's, capped by ``num_cpus`` on a joined cluster."""
    total = float(ray.cluster_resources().get("CPU", 1))
    return min(total, num_cpus) if address is not None and num_cpus is not None else total


def _run_ray(tasks: Sequence[Mapping[str, Any]], fn: Callable, address: str | None, num_cpus: int | None,
             max_retries: int, timeout: float, on_result: Callable[[TaskResult], None] | None,
             journal: str | os.PathLike[str] | None) -> list[TaskResult]:
    ray = _import_ray()
    items = [(i, dict(t)) for i, t in enumerate(tasks)]
    if not items:
        return []
    started = _connect(ray, address, num_cpus, timeout)
    ctx = ray.data.DataContext.get_current()
    # The CLI shows its own progress; a task that fails for good is reported as failed, the others go on.
    ours = {"enable_progress_bars": False, "print_on_execution_start": False, "max_errored_blocks": -1}
    saved = {k: getattr(ctx, k) for k in ours}
    jdir = None
    got: dict[int, TaskResult] = {}
    late: dict[int, TaskResult | None] = {}  # from the journal: the tasks of groups Ray dropped
    tries: dict[int, int] = {}
    dropped = _DroppedBlocks()
    try:
        for key, v in ours.items():
            setattr(ctx, key, v)
        sizes = group_sizes(len(items), _cpus(ray, address, num_cpus)) if journal is not None else [1] * len(items)
        if journal is not None:
            # Not mkdtemp: its 0700 would shut out workers that run as another user on a shared filesystem.
            jdir = os.path.join(os.path.abspath(journal), JOURNAL_PREFIX + secrets.token_hex(8))
            os.mkdir(jdir)
            # Each death of a group's worker uses up an attempt of one of its tasks (the one running), so this
            # many reruns let every task have its max_retries + 1 attempts.
            ray_retries = max(sizes) * (max_retries + 1)
        else:
            ray_retries = max_retries
        ends = list(itertools.accumulate(sizes))
        groups = [{"group": json.dumps(items[end - k:end])} for k, end in zip(sizes, ends, strict=True)]
        ds = ray.data.from_items(groups, override_num_blocks=len(groups))  # one block, so one Ray task, per group
        with warnings.catch_warnings():
            # Ray 2.61 deprecates passing Ray's task options through map() without offering max_retries by name
            warnings.filterwarnings("ignore", message=".*ray_remote_args.* is deprecated")
            ds = ds.flat_map(_ray_group, fn_kwargs={"fn": fn, "threads": 1, "journal": jdir,
                                                    "max_tries": max_retries + 1},
                             num_cpus=1, max_retries=ray_retries, concurrency=num_cpus if address is not None else None)
        # Ray Data logs each dropped block with its traceback: keep the errors (for the tasks that never gave a
        # result), print nothing (the result of each task says it in one line).
        # Ray Data's console handlers (its session log files keep everything)
        consoles = [h for h in logging.getLogger("ray.data").handlers if type(h) is not logging.FileHandler
                    and isinstance(h, logging.StreamHandler) and "File" not in type(h).__name__]
        for h in consoles:
            h.addFilter(dropped)
        try:
            for row in ds.iter_rows():
                res = TaskResult(**json.loads(row["result"]))
                if res.index in got:  # never expected (a group's rows come out together, once); kept first
                    continue
                got[res.index] = res
                if on_result is not None:
                    on_result(res)
        finally:
            for h in consoles:
                h.removeFilter(dropped)
    finally:
        for key, v in saved.items():  # the caller's settings, for a Ray session that outlives the job
            setattr(ctx, key, v)
        if started:
            ray.shutdown()
        if jdir is not None:
            try:  # a group Ray dropped (all its reruns used up) may still have finished some of its tasks
                late = {i: _recorded(jdir, i) for i, _ in items if i not in got}
                tries = {i: _attempts(jdir, i) for i in late}
            finally:
                shutil.rmtree(jdir, ignore_errors=True)  # nothing of the job's bookkeeping left beside its outputs
    results = []
    for i, _ in items:
        if i not in got:
            res = late.get(i)
            if res is None:  # its Ray task failed on every try (Ray Data dropped the block)
                n = max_retries + 1 if jdir is None else tries.get(i, 0)  # the journal counts the real ones
                error = _died_error(n, dropped.why()) if n else f"its Ray task failed: {dropped.why()}"
                res = TaskResult(i, False, error=error, node="")
            got[i] = res
            if on_result is not None:
                on_result(got[i])
        results.append(got[i])
    return results


# --------------------------------------------------------------------------------------------- command line


def add_engine_options(p: Any) -> None:
    """The engine options of every directory command (an ``argparse`` parser ``p``); see :func:`run_job`."""
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="local (default: one input after another in this process) or ray (Ray Data: the inputs in "
                   "small groups, each group a Ray task, on this machine or on the cluster of --address; needs "
                   f"{RAY_EXTRA})")
    p.add_argument("--address", metavar="ADDR",
                   help="with --engine ray, join this running Ray cluster: auto (the one `ray start` runs here, "
                   "or $RAY_ADDRESS), HOST:PORT (the head's GCS port, 6379 by default) or ray://HOST:PORT (Ray "
                   "Client); by default Ray starts on this machine for the job. Every node must see the inputs and "
                   "outputs at the same paths")
    p.add_argument("--num-cpus", type=int, metavar="N",
                   help="with --engine ray, the CPUs of the Ray started here (default: all), or the most tasks at "
                   "once on the cluster of --address; each task uses one CPU (one torch thread)")
    p.add_argument("--report", metavar="FILE",
                   help="write a JSON report of the job to FILE (replaced if it exists): per input its status, "
                   "error, the Ray node and process that ran it, and its seconds")
    p.add_argument("--resume", action="store_true",
                   help="skip inputs whose outputs all exist and are complete (readable, of the planned size); "
                   "the others are done again, replacing any incomplete output")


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
    _import_ray()
    if args.address is not None:
        check_reachable(_target(args.address), CONNECT_TIMEOUT_S)


def write_report(path: str, command: str, engine: str, results: Sequence[TaskResult], names: Sequence[str],
                 skipped: Sequence[str] = ()) -> None:
    """Write the JSON report of a job to ``path`` atomically (:func:`torchenv.io.write_json`, replacing it)."""
    from torchenv import io

    report = {"command": command, "engine": engine, "total": len(results) + len(skipped),
              "failed": sum(not r.ok for r in results), "skipped": list(skipped),
              "tasks": [{"input": names[r.index], **asdict(r)} for r in results]}
    io.write_json(path, report, overwrite=True)


def run_job(
    command: str,
    tasks: Sequence[Mapping[str, Any]],
    fn: Callable[[dict], Mapping[str, Any]],
    args: Any,
    *,
    names: Sequence[str],
    verb: str,
    many: bool,
    skipped: Sequence[str] = (),
    journal: str | os.PathLike[str] | None = None,
) -> tuple[int, list[TaskResult]]:
    """Run a command's tasks with ``args.engine`` and print what the CLI prints; ``(exit status, results)``.

    Each task's record may hold ``'message'``, printed as ``NAME: MESSAGE`` unless ``args.quiet``; a failed task
    prints ``torchenv COMMAND: error: NAME: ERROR``. With ``many`` (a directory of inputs) there is a progress
    bar and a last line ``VERB K of N`` (``N`` counts the ``skipped`` inputs too), naming any failed inputs.
    The status is 1 if any task failed, else 0. ``journal`` goes to :func:`run_tasks` (the command's output
    directory: with Ray, the tasks then run in groups, their journal kept there while the job runs).
    """
    from tqdm import tqdm

    quiet = getattr(args, "quiet", False)
    total = len(tasks) + len(skipped)
    bar = tqdm(total=len(tasks), desc=command, unit="map", disable=not many or quiet)

    def show(res: TaskResult) -> None:
        for note in res.notes:  # a Ray task's warnings (a local task's show as they happen)
            tqdm.write(f"torchenv {command}: {note}", file=sys.stderr)
        if res.ok and not quiet and res.record.get("message"):
            tqdm.write(f"{names[res.index]}: {res.record['message']}")
        elif not res.ok:
            tqdm.write(f"torchenv {command}: error: {names[res.index]}: {res.error}", file=sys.stderr)
        bar.update(1)

    try:
        results = run_tasks(tasks, fn, engine=args.engine, address=getattr(args, "address", None),
                            num_cpus=getattr(args, "num_cpus", None), on_result=show, journal=journal)
    finally:
        bar.close()
    failed = [names[r.index] for r in results if not r.ok]
    if getattr(args, "report", None):
        write_report(args.report, command, args.engine, results, names, skipped)
    if many:  # one input: its error line says it all
        print(f"{verb} {len(results) - len(failed) + len(skipped)} of {total}"
              + (f" ({len(skipped)} already complete)" if skipped else "")
              + ("; failed: " + ", ".join(failed) if failed else ""),
              file=sys.stderr if failed else sys.stdout)
    return (1 if failed else 0), results
