"""The journal of a grouped Ray job: each task's attempts and result, so that a rerun group skips what is done.

Ray reruns a whole group whose worker died, and its earlier tasks may have published outputs that a second run
would refuse to overwrite. So a grouped job keeps a journal, a fresh directory ``.torchenv-journal-*`` inside
the job's output directory, removed at the end of the job (one whose driver was killed stays behind; delete
it): each task's result record is written there right after the task, with the count of its attempts written
just before; a rerun returns a recorded result instead of running the task again, and fails a task (alone)
whose attempts are used up instead of dying on it again. Entries are published by :mod:`torchenv._files` like
every file, without the flush to disk (they need survive only a killed worker, not a power cut) and without
the scan for temporaries of killed writers (the job removes the whole directory).

May import: :mod:`torchenv._files` and :mod:`torchenv.app.tasks`.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict

from torchenv._files import write_json
from torchenv.app.tasks import TaskResult, call_task

__all__ = ["JOURNAL_PREFIX", "WORKER_DIED", "Journal", "died_error", "run_group"]

JOURNAL_PREFIX = ".torchenv-journal-"  # the journal's directory inside the job's output directory
WORKER_DIED = "its Ray worker died (killed, or out of memory?); see the Ray logs"


def died_error(attempts: int, why: str) -> str:
    return f"its Ray task failed {attempts} times: {why}"


class Journal:
    """A job's journal directory: ``<i>.json`` the result record of task ``i``, ``<i>.tries`` its attempts."""

    def __init__(self, path: str) -> None:
        self.path = path

    @classmethod
    def create(cls, parent: str | os.PathLike[str]) -> Journal:
        """A fresh journal inside ``parent`` (with the umask's permissions, not mkdtemp's 0700, which would shut
        out workers that run as another user on a shared filesystem)."""
        path = os.path.join(os.path.abspath(parent), JOURNAL_PREFIX + secrets.token_hex(8))
        os.mkdir(path)
        return cls(path)

    def _entry(self, index: int, kind: str) -> str:
        return os.path.join(self.path, f"{index}.{kind}")

    def _write(self, index: int, kind: str, obj: object) -> None:
        write_json(self._entry(index, kind), obj, overwrite=True, indent=None, sync=False, clean=False)

    def recorded(self, index: int) -> TaskResult | None:
        """The result of task ``index``, if an earlier attempt finished it."""
        try:
            with open(self._entry(index, "json")) as f:
                return TaskResult(**json.load(f))
        except FileNotFoundError:
            return None

    def attempts(self, index: int) -> int:
        """How many attempts at task ``index`` began (0 when none did)."""
        try:
            with open(self._entry(index, "tries")) as f:
                return int(json.load(f))
        except FileNotFoundError:
            return 0

    def begin(self, index: int, tries: int) -> None:
        self._write(index, "tries", tries)

    def record(self, res: TaskResult) -> None:
        self._write(res.index, "json", asdict(res))

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)  # nothing of the job's bookkeeping left beside its outputs


def run_group(items: Sequence[tuple[int, dict]], fn: Callable[[dict], Mapping], journal: Journal | None,
              max_tries: int, node: str = "local") -> list[TaskResult]:
    """Run one group of ``(index, task)`` one after another; one :class:`TaskResult` each, warnings in its notes.

    With a ``journal`` this is safe to rerun after the process died: a task whose result is recorded there is
    not run again (its record is returned); the others count an attempt, run, and record their result; a task
    whose ``max_tries`` attempts all began without finishing (each killed its process) fails without another.
    Without a journal every task just runs.
    """
    results = []
    for index, task in items:
        done = journal.recorded(index) if journal is not None else None
        if done is not None:
            results.append(done)
            continue
        if journal is not None:
            tries = journal.attempts(index)
            if tries >= max_tries:  # every attempt so far died in this task: it fails alone, the group goes on
                res = TaskResult(index, False, error=died_error(tries, WORKER_DIED), node=node, pid=os.getpid(),
                                 start=time.time())
                journal.record(res)
                results.append(res)
                continue
            journal.begin(index, tries + 1)  # before: a kill counts
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = call_task(fn, index, task, node=node)
        res.notes = [str(w.message) for w in caught]
        if journal is not None:
            journal.record(res)
        results.append(res)
    return results
