"""A command's batch job: planned whole before any work, run by an engine, shown as the command line shows it
(a progress bar, one line per input, a summary, an optional JSON report).

May import: :mod:`torchenv._files`, :mod:`torchenv.app.engine`, :mod:`torchenv.app.options`; tqdm (the ``app``
extra).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from torchenv._files import OutputPlan, write_json
from torchenv.app.engine import TaskResult, check_engine, run_tasks
from torchenv.app.options import UsageError

__all__ = ["JobPlan", "run_planned", "run_job", "write_report"]


@dataclass
class JobPlan:
    """The whole job of a command, planned before any work: a task per input to do, the inputs ``--resume``
    skips, and every file read and written (checked)."""

    tasks: list[dict]  # for the command's task function, one per input to do
    names: list[str]  # the input of each task
    skipped: list[str]  # inputs whose outputs are complete (--resume)
    files: OutputPlan  # every input and output, checked
    many: bool  # a directory of inputs: a progress bar, a summary line, the Ray engine's groups and journal


def run_planned(command: str, args: Any, plan_fn: Callable[[Any], JobPlan], task_fn: Callable[[dict], dict],
                verb: str) -> int:
    """A batch command: the engine checked, the whole job planned (both before any work), then its tasks run."""
    try:
        check_engine(args)  # Ray installed, the cluster answering: before any work
    except ValueError as e:
        raise UsageError(str(e)) from None
    plan = plan_fn(args)
    plan.files.make_dirs()
    # a directory job's output directory holds the Ray engine's journal while the job runs (its tasks in groups)
    journal = plan.files.dirs[0] if plan.many else None
    code, _ = run_job(command, plan.tasks, task_fn, args, names=plan.names, verb=verb, many=plan.many,
                      skipped=plan.skipped, journal=journal)
    return code


def write_report(path: str, command: str, engine: str, results: Sequence[TaskResult], names: Sequence[str],
                 skipped: Sequence[str] = ()) -> None:
    """Write the JSON report of a job to ``path``, replacing it (planned by the command: never an input or an
    output of the job)."""
    report = {"command": command, "engine": engine, "total": len(results) + len(skipped),
              "failed": sum(not r.ok for r in results), "skipped": list(skipped),
              "tasks": [{"input": names[r.index], **asdict(r)} for r in results]}
    write_json(path, report, overwrite=True)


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

