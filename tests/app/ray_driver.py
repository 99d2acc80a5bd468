"""The Ray side of tests/app/test_ray.py: run as ``python ray_driver.py SCENARIO WORKDIR`` inside a network
namespace that has only loopback (``unshare -n``), so that Ray binds to 127.0.0.1 and nothing leaves the machine.

Scenarios (each writes WORKDIR/SCENARIO.json for the test to check):
- ``embedded``: ``torchenv convert DIR --engine ray --num-cpus 2`` with Ray started here, in two groups of four
  inputs (one group per CPU); one input is not an image, and the worker converting ``e3.exr`` (after ``e2.exr``
  in its group, already published) SIGKILLs itself once, between writing its temporary file and publishing it;
  the worker converting ``e4.exr`` (before ``e5.exr``) dies on every attempt. Every attempt at a task is logged
  (WORKDIR/attempts.jsonl: input, process, Ray task, the journal seen in the output directory).
- ``cluster``: a two-node ``ray.cluster_utils.Cluster`` (one CPU each), joined with ``--address`` (the groups
  of :func:`torchenv.app.ray.group_sizes`: 2, 2, 1, 1, 1, 1); then the same job again with ``--resume``; then
  ``torchenv bake`` of a directory on the cluster.

The CLI keeps each job's journal in its output directory (``run_job(..., journal=plan.out_dir)``).
"""

from __future__ import annotations

import contextlib
import io as pyio
import json
import os
import signal
import sys
import time


def killed_once_convert(task: dict) -> dict:
    """``convert_task``, except that for ``e3.exr`` the first attempt's worker dies just before publishing, and
    for ``e4.exr`` every attempt's worker dies at once; each attempt is logged first.

    Defined in ``__main__``, so Ray pickles it by value to the workers; the marker file says whether this is
    the first attempt (the retry runs in a new worker process).
    """
    import ray

    from torchenv.app import convert

    work = os.environ["TORCHENV_TEST_WORKDIR"]
    out = os.path.dirname(task["dst"])
    line = {"input": os.path.basename(task["src"]), "pid": os.getpid(),
            "ray_task": ray.get_runtime_context().get_task_id(),
            "journal": sorted(n for n in os.listdir(out) if n.startswith(".torchenv-journal-"))}
    with open(os.path.join(work, "attempts.jsonl"), "a") as f:  # one short append per attempt
        f.write(json.dumps(line) + "\n")
    marker = os.path.join(work, "killed.marker")
    if task["src"].endswith("e4.exr"):
        os.kill(os.getpid(), signal.SIGKILL)
    if task["src"].endswith("e3.exr") and not os.path.exists(marker):
        real_link = os.link

        def die(*args, **kwargs):  # the temporary output is complete on disk: a kill here leaves it behind
            with open(marker, "w") as f:
                f.write(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
            return real_link(*args, **kwargs)

        os.link = die
    return convert.convert_task(task)


def _run_cli(argv: list[str]) -> dict:
    """``torchenv`` in this process: its status, stderr, and the per-task results of its ``--report``."""
    from torchenv.app import cli

    report = os.path.join(os.environ["TORCHENV_TEST_WORKDIR"], "report.json")
    err = pyio.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stderr(err):
        code = cli.main([*argv, "--report", report])
    with open(report) as f:
        tasks = json.load(f)["tasks"]
    os.remove(report)
    return {"code": code, "stderr": err.getvalue(), "results": tasks, "seconds": time.perf_counter() - start}


def embedded(work: str) -> dict:
    from torchenv.app import convert, ray

    convert.convert_task = killed_once_convert  # cmd_convert looks it up at call time
    # Two groups of four (the plan is made in this process): [bad c e0 e1] [e2 e3 e4 e5]
    ray.group_sizes = lambda n, cpus: [4, n - 4]
    got = _run_cli(["convert", os.path.join(work, "in"), os.path.join(work, "out_ray"), "--engine", "ray",
                    "--num-cpus", "2", "--quiet"])
    got["killed_pid"] = open(os.path.join(work, "killed.marker")).read() if os.path.exists(
        os.path.join(work, "killed.marker")) else None
    with open(os.path.join(work, "attempts.jsonl")) as f:
        got["attempts"] = [json.loads(line) for line in f]
    return got


def cluster(work: str) -> dict:
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        c.add_node(num_cpus=1)
        c.wait_for_nodes()
        nodes = sorted(n.node_id for n in c.list_all_nodes())
        address = c.address
        argv = ["convert", os.path.join(work, "in"), os.path.join(work, "out_cluster"), "--engine", "ray",
                "--address", c.address, "--quiet"]
        first = _run_cli(argv)
        again = _run_cli([*argv[:-1], "--resume"])
        baked = _run_cli(["bake", os.path.join(work, "bake_in"), os.path.join(work, "bake_cluster"), "--engine",
                          "ray", "--address", c.address, "--roughness", "0", "1", "--lut-size", "8", "--quiet"])
    finally:
        c.shutdown()
    return {"address": address, "nodes": nodes, "first": first, "resume": again, "bake": baked}


if __name__ == "__main__":
    scenario, workdir = sys.argv[1], sys.argv[2]
    os.environ["TORCHENV_TEST_WORKDIR"] = workdir
    out = {"embedded": embedded, "cluster": cluster}[scenario](workdir)
    with open(os.path.join(workdir, f"{scenario}.json"), "w") as f:
        json.dump(out, f)
