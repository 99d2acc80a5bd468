"""The Ray engine of batch jobs: Ray Data on a Ray started here (bound to loopback) or on a joined cluster.

``ray.data.from_items(groups).flat_map(...)``, on a Ray cluster started here (``address=None``) or joined
(``address='auto'``, ``'host:port'``, ``'ray://host:port'``). Ray is imported only then (the ``ray`` extra).
With a journal directory the tasks go in small groups, one block (so one Ray task) per group, since Ray Data's
cost per Ray task (scheduling, a round trip through the driver: measured at about 0.15 s per task with both of
2 cores busy) is then paid per group instead of per input. The groups shrink towards the end of the job
(:func:`group_sizes`), so that the CPUs finish together. Without a journal, one Ray task per input. On a
cluster every node must see the inputs, the outputs and the journal at the same paths (a shared filesystem)
and have torchenv installed.

May import: :mod:`torchenv.app.tasks`, :mod:`torchenv.app.journal`; Ray, torch and :mod:`torchenv.io` inside tasks.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import socket
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from typing import Any

from torchenv.app.journal import WORKER_DIED, Journal, died_error, run_group
from torchenv.app.options import RAY_EXTRA
from torchenv.app.tasks import EngineError, TaskResult, one_line

__all__ = ["RAY_EXTRA", "CONNECT_TIMEOUT_S", "GROUP_SHARE", "MAX_GROUP", "parse_address", "check_reachable",
           "group_sizes", "import_ray", "resolve_target", "run_ray"]

CONNECT_TIMEOUT_S = 10.0  # an --address that does not answer the handshake within this long is refused
# Grouping (group_sizes): each group takes 1 / (GROUP_SHARE * CPUs) of the tasks not yet grouped, at most
# MAX_GROUP of them: big groups while there is much left (Ray's cost per task paid rarely), single tasks at
# the end (the CPUs, or a cluster's nodes, finish together); MAX_GROUP bounds how long one Ray task runs.
GROUP_SHARE = 2
MAX_GROUP = 8


def import_ray() -> Any:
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



def _ray_group(row: dict, fn: Callable, threads: int, journal: str | None, max_tries: int) -> list[dict]:
    """One Ray Data row, a group of tasks in (as JSON: no Arrow schema to agree on), a row per result out."""
    import ray
    import torch

    from torchenv.io import set_threads

    # As many threads as the task has CPUs, in torch and in the image codecs: tasks side by side do not
    # oversubscribe the node's cores.
    torch.set_num_threads(threads)
    set_threads(threads)
    node = ray.get_runtime_context().get_node_id()
    if journal is not None and not os.path.isdir(journal):
        raise EngineError(f"the job's journal {journal} is not on node {node}: every node must see the outputs "
                          "at the same paths (a shared filesystem)")
    items = [(int(i), t) for i, t in json.loads(row["group"])]
    done = run_group(items, fn, None if journal is None else Journal(journal), max_tries, node)
    return [{"index": r.index, "result": json.dumps(asdict(r))} for r in done]


def resolve_target(address: str) -> str:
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
            # address="local": a new node even where $RAY_ADDRESS or a `ray start` record (a stale one, left by a
            # killed cluster, too) names another; joining one is --address's choice, never an accident.
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, dashboard_host=loopback,
                     _node_ip_address=loopback, **kwargs)
        finally:
            if clusters is not None:
                constants.ENABLE_RAY_CLUSTER = clusters
        ip = ray.util.get_node_ip_address()
        if ip != loopback:
            ray.shutdown()
            raise EngineError(f"the Ray started here took the address {ip}, not {loopback}, so it was stopped "
                              "(it must not listen on the network); start Ray yourself and give its --address")
        return True
    target = resolve_target(address)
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


def run_ray(tasks: Sequence[Mapping[str, Any]], fn: Callable, address: str | None, num_cpus: int | None,
             max_retries: int, timeout: float, on_result: Callable[[TaskResult], None] | None,
             journal: str | os.PathLike[str] | None) -> list[TaskResult]:
    ray = import_ray()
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
            jdir = Journal.create(journal)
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
            ds = ds.flat_map(_ray_group, fn_kwargs={"fn": fn, "threads": 1, "max_tries": max_retries + 1,
                                                    "journal": None if jdir is None else jdir.path},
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
                late = {i: jdir.recorded(i) for i, _ in items if i not in got}
                tries = {i: jdir.attempts(i) for i in late}
            finally:
                jdir.remove()
    results = []
    for i, _ in items:
        if i not in got:
            res = late.get(i)
            if res is None:  # its Ray task failed on every try (Ray Data dropped the block)
                n = max_retries + 1 if jdir is None else tries.get(i, 0)  # the journal counts the real ones
                error = died_error(n, dropped.why()) if n else f"its Ray task failed: {dropped.why()}"
                res = TaskResult(i, False, error=error, node="")
            got[i] = res
            if on_result is not None:
                on_result(got[i])
        results.append(got[i])
    return results


