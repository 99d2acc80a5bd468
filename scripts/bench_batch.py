"""Benchmark: throughput of ``torchenv convert DIR`` with the local engine and with Ray Data, side by side.

    python scripts/bench_batch.py             # 64 maps of 1024x2048, 3 interleaved rounds: about 10 min on 2 cores
    python scripts/bench_batch.py --quick     # 8 maps of 256x512, 1 round: a smoke test (figures not judged)

Writes ``docs/batch_bench.json`` and the chart ``docs/batch_chart.png``.

The maps are procedural (the default sky of :mod:`torchenv.core.procedural`, each turned by its own yaw and
tinted), written as float EXR to a temporary directory, and each converted to a cube of 512^2 faces (the job of
``torchenv convert DIR OUT --face-size 512``; outputs are removed between runs). Configurations, interleaved
round by round (the machine is shared, so load comes and goes; figures are medians over rounds):

* ``local, 2 threads`` (what ``--engine local`` does on this machine) and ``local, 1 thread``;
* ``ray, 1 CPU`` and ``ray, 2 CPUs``: Ray started for the job (``--engine ray --num-cpus N``), one torch thread
  per task;
* ``cluster, 2 nodes x 1 CPU``: a two-node ``ray.cluster_utils.Cluster`` joined with ``--address``.

The Ray runs keep their journal in the output directory, as the CLI does, so the files go in groups, each one
Ray task (:func:`torchenv.app.ray.group_sizes`; ``ray_tasks`` and ``max_files_per_ray_task`` in the report).

For each: files/s over the whole job (start-up and shut-down of Ray included, as a user sees it), files/s of the
steady part (first task start to last task end), and Ray's fixed overhead (whole job minus steady part). The
whole script runs in a network namespace with only loopback (``unshare -n``, re-executed here when possible), so
Ray binds to 127.0.0.1 and no traffic leaves the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import OpenImageIO as oiio
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchenv import io  # noqa: E402
from torchenv.app import cli, convert, engine, ray  # noqa: E402
from torchenv.core.geometry import equirect_dirs  # noqa: E402
from torchenv.core.procedural import sky  # noqa: E402

DEFAULT_THREADS = (torch.get_num_threads(), oiio.get_int_attribute("threads"), oiio.get_int_attribute("exr_threads"))
CONFIGS = ("local, 2 threads", "local, 1 thread", "ray, 1 CPU", "ray, 2 CPUs", "cluster, 2 nodes x 1 CPU")


def make_maps(d: Path, n: int, height: int) -> None:
    base = sky(equirect_dirs(height)).permute(2, 0, 1)  # (3, H, 2H)
    g = torch.Generator().manual_seed(13)
    for i in range(n):
        tint = 0.75 + 0.5 * torch.rand(3, 1, 1, generator=g)
        shift = int(torch.randint(0, 2 * height, (1,), generator=g))
        io.write_equirect(d / f"pano_{i:03d}.exr", (base.roll(shift, dims=-1) * tint)[None])


def tasks_for(src: Path, out: Path, face: int) -> list[dict]:
    """The convert job's tasks, planned as ``torchenv convert SRC OUT --face-size FACE`` plans them."""
    args = cli.build_parser().parse_args(["convert", str(src), str(out), "--face-size", str(face)])
    return convert.plan_convert(args).tasks


def run_once(config: str, tasks: list[dict], out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    cluster = None
    kwargs: dict = {}
    if config.startswith("local"):
        threads = 2 if "2 threads" in config else 1
        torch.set_num_threads(threads)  # and the image codecs too, as a Ray task does
        oiio.attribute("threads", threads)
        oiio.attribute("exr_threads", threads)
    elif config.startswith("ray"):
        kwargs = {"engine": "ray", "num_cpus": 2 if "2 CPUs" in config else 1, "journal": str(out)}
    else:
        from ray.cluster_utils import Cluster

        t = time.perf_counter()
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        cluster_start = time.perf_counter() - t
        kwargs = {"engine": "ray", "address": cluster.address, "journal": str(out)}
    load = os.getloadavg()[0]  # others share this machine: a high load before a run explains a slow one
    try:
        t0 = time.time()
        results = engine.run_tasks(tasks, convert.convert_task, **kwargs)
        total = time.time() - t0
    finally:
        if cluster is not None:
            cluster.shutdown()
        torch.set_num_threads(DEFAULT_THREADS[0])
        oiio.attribute("threads", DEFAULT_THREADS[1])
        oiio.attribute("exr_threads", DEFAULT_THREADS[2])
    bad = [r.error for r in results if not r.ok]
    if bad:
        raise RuntimeError(f"{config}: {len(bad)} tasks failed, e.g. {bad[0]}")
    steady = max(r.start + r.seconds for r in results) - min(r.start for r in results)
    got = {"total_s": total, "steady_s": steady, "overhead_s": total - steady,
           "nodes": len({r.node for r in results}), "task_s_median": statistics.median(r.seconds for r in results),
           "load_before": load}
    if cluster is not None:
        got["cluster_start_s"] = cluster_start
    if "engine" in kwargs:  # the CPUs the job's tasks share: those of Ray started here, or the cluster's two
        sizes = ray.group_sizes(len(tasks), kwargs.get("num_cpus", 2))
        got["ray_tasks"], got["max_files_per_ray_task"] = len(sizes), max(sizes)
        leftover = sorted(set(os.listdir(out)) - {Path(t["dst"]).name for t in tasks})
        if leftover:  # the journal is the job's own bookkeeping: gone when the job ends
            raise RuntimeError(f"{config}: left in the output directory: {leftover}")
    return got


def chart(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["configs"]
    names = list(rows)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    y = range(len(names))
    a.barh([i + 0.2 for i in y], [rows[n]["best_files_per_s_steady"] for n in names], 0.4,
           label="steady (first task start to last task end)")
    a.barh([i - 0.2 for i in y], [rows[n]["best_files_per_s_total"] for n in names], 0.4,
           label="whole job (Ray start-up and shut-down included)")
    for i, name in zip(y, names, strict=True):  # the medians, as ticks: the spread load makes
        a.plot([rows[name]["files_per_s_steady"]], [i + 0.2], "k|", ms=10)
        a.plot([rows[name]["files_per_s_total"]], [i - 0.2], "k|", ms=10)
    a.set_yticks(list(y), names)
    a.invert_yaxis()
    a.set_xlabel("files / s, best of rounds (| median); higher is better")
    a.set_title(f"{report['files']} maps {report['height']}x{2 * report['height']} -> cube {report['face']}^2")
    a.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=8, ncol=1)
    # Wall time of a job of N files: fixed overhead + N / steady rate, for the local and Ray configurations.
    n = [10 ** (k / 8) for k in range(0, 33)]
    for name in names:
        r = rows[name]
        b.plot(n, [r["best_overhead_s"] + k / r["best_files_per_s_steady"] for k in n], label=name)
    b.set_xscale("log")
    b.set_yscale("log")
    b.set_xlabel("files in the job")
    b.set_ylabel("wall time (s), modelled from the measured figures")
    b.set_title("modelled job time: fixed overhead + files / rate")
    b.legend(fontsize=7)
    b.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int)
    p.add_argument("--out", default=str(ROOT / "docs"))
    args = p.parse_args()
    n, height, face, rounds = (8, 256, 128, 1) if args.quick else (64, 1024, 512, 3)
    rounds = args.rounds or rounds
    work = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        src, out = work / "in", work / "out"
        src.mkdir()
        t = time.perf_counter()
        make_maps(src, n, height)
        print(f"wrote {n} maps of {height}x{2 * height} in {time.perf_counter() - t:.1f} s", flush=True)
        tasks = tasks_for(src, out, face)
        run_once("local, 2 threads", tasks[:2], out)  # warm-up, untimed: this process's first conversion
        runs: dict[str, list[dict]] = {c: [] for c in CONFIGS}
        for r in range(rounds):
            order = CONFIGS if r % 2 == 0 else CONFIGS[::-1]  # interleaved, alternating order
            for config in order:
                got = run_once(config, tasks, out)
                runs[config].append(got)
                print(f"round {r}: {config:26s} {n / got['total_s']:6.2f} files/s whole, "
                      f"{n / got['steady_s']:6.2f} steady, overhead {got['overhead_s']:5.2f} s, "
                      f"{got['nodes']} node(s), load {got['load_before']:.1f}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rows = {}
    for config, rs in runs.items():
        med = {k: statistics.median(x[k] for x in rs) for k in rs[0]}
        rows[config] = {"files_per_s_total": n / med["total_s"], "files_per_s_steady": n / med["steady_s"],
                        # the least disturbed round (others' jobs share this machine's 2 cores)
                        "best_files_per_s_total": n / min(x["total_s"] for x in rs),
                        "best_files_per_s_steady": n / min(x["steady_s"] for x in rs),
                        "best_overhead_s": min(x["overhead_s"] for x in rs),
                        "overhead_s": med["overhead_s"], "nodes": rs[0]["nodes"], "task_s_median": med["task_s_median"],
                        **({k: med[k] for k in ("ray_tasks", "max_files_per_ray_task") if k in med}),
                        **({"cluster_start_s": med["cluster_start_s"]} if "cluster_start_s" in med else {}),
                        "rounds": rs}
    steady = {c: rows[c]["files_per_s_steady"] for c in rows}
    report = {
        "files": n, "height": height, "face": face, "rounds": rounds, "quick": args.quick,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__,
                    "ray": __import__("ray").__version__, "python": platform.python_version()},
        "configs": rows,
        "scaling_ray_1_to_2_cpus": steady["ray, 2 CPUs"] / steady["ray, 1 CPU"],
        "scaling_ray_1_to_2_cpus_best": rows["ray, 2 CPUs"]["best_files_per_s_steady"]
        / rows["ray, 1 CPU"]["best_files_per_s_steady"],
        "scaling_local_1_to_2_threads_best": rows["local, 2 threads"]["best_files_per_s_steady"]
        / rows["local, 1 thread"]["best_files_per_s_steady"],
        "break_even_files_best": _break_even(*({"files_per_s_steady": rows[c]["best_files_per_s_steady"],
                                                "overhead_s": rows[c]["best_overhead_s"]}
                                               for c in ("local, 2 threads", "ray, 2 CPUs"))),
        "load_average_range": [min(x["load_before"] for r in runs.values() for x in r),
                               max(x["load_before"] for r in runs.values() for x in r)],
        # per round, the two runs next to each other: least disturbed by load that comes and goes
        "scaling_ray_1_to_2_cpus_per_round_median": statistics.median(
            a["steady_s"] / b["steady_s"] for a, b in zip(runs["ray, 1 CPU"], runs["ray, 2 CPUs"], strict=True)),
        "scaling_local_1_to_2_threads_per_round_median": statistics.median(
            a["steady_s"] / b["steady_s"] for a, b in zip(runs["local, 1 thread"], runs["local, 2 threads"],
                                                          strict=True)),
        "scaling_ray_1_to_2_cpus_whole_job": rows["ray, 2 CPUs"]["files_per_s_total"]
        / rows["ray, 1 CPU"]["files_per_s_total"],
        "ray_2cpu_vs_local_2_threads_steady": steady["ray, 2 CPUs"] / steady["local, 2 threads"],
        "ray_overhead_s": rows["ray, 2 CPUs"]["overhead_s"],
        # Files from which Ray on 2 CPUs beats the local engine on 2 threads, whole job: overhead / (1/l - 1/r).
        "break_even_files": _break_even(rows["local, 2 threads"], rows["ray, 2 CPUs"]),
        "command": "python scripts/bench_batch.py" + (" --quick" if args.quick else ""),
    }
    print(json.dumps({k: v for k, v in report.items() if k != "configs"}, indent=1))
    outdir = Path(args.out)
    (outdir / "batch_bench.json").write_text(json.dumps(report, indent=1) + "\n")
    chart(report, outdir / "batch_chart.png")
    print(f"wrote {outdir / 'batch_bench.json'} and {outdir / 'batch_chart.png'}")


def _break_even(local: dict, ray: dict) -> float | None:
    per_local, per_ray = 1 / local["files_per_s_steady"], 1 / ray["files_per_s_steady"]
    extra = ray["overhead_s"] - local["overhead_s"]
    return extra / (per_local - per_ray) if per_local > per_ray else None  # never


def _in_namespace() -> bool:
    if os.environ.get("TORCHENV_BENCH_NETNS") == "1":
        return True
    if shutil.which("unshare") is None:
        return False
    cmd = f"ip link set lo up && TORCHENV_BENCH_NETNS=1 {sys.executable} {shlex.join(sys.argv)}"
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if probe.returncode != 0:
        return False
    sys.exit(subprocess.call(["unshare", "-n", "bash", "-c", cmd]))


if __name__ == "__main__":
    if not _in_namespace():
        print("warning: cannot make a loopback-only network namespace (unshare -n); running here", file=sys.stderr)
    main()
