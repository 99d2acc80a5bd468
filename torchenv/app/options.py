"""The options every command shares, declared once: output handling, ``--fix-nan``, the batch engine.

May import: the standard library, :mod:`torchenv._files` (its :class:`~torchenv._files.PlanError`).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from collections.abc import Iterator

from torchenv._files import PlanError

__all__ = ["UsageError", "APP_EXTRA", "add_output_options", "add_fix_nan", "add_engine_options", "report_fixes"]

APP_EXTRA = 'pip install "torchenv[app]"'
RAY_EXTRA = 'pip install "torchenv[ray]"'


class UsageError(PlanError):
    """A bad command line, refused before any work: reported with exit status 2, like every plan refusal."""


def add_output_options(p: argparse.ArgumentParser) -> None:
    """``--overwrite`` and ``--quiet``."""
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing outputs (never an input: an output that is an input, or two inputs with "
                   "one output, is refused before anything is written)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")


def add_fix_nan(p: argparse.ArgumentParser) -> None:
    """The ``--fix-nan`` option of every command that reads a map."""
    p.add_argument(
        "--fix-nan",
        action="store_true",
        help="replace NaN/inf texels of the map by the mean of their finite neighbours (reported: 'fixed N "
        "non-finite values in FILE'); by default such a map is refused with an error naming the file and counts",
    )


def add_engine_options(p: argparse.ArgumentParser) -> None:
    """The engine options of every directory command (see :func:`torchenv.app.jobs.run_job`)."""
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local (default: one input after another in this process) or ray (Ray Data: the inputs in "
                   "small groups, each group a Ray task, on this machine or on the cluster of --address; needs "
                   f"{RAY_EXTRA})")
    p.add_argument("--address", metavar="ADDR",
                   help="with --engine ray, join this running Ray cluster: auto (the one `ray start` runs here, "
                   "or $RAY_ADDRESS), HOST:PORT (the head's GCS port, 6379 by default) or ray://HOST:PORT (Ray "
                   "Client); by default Ray starts on this machine for the job, listening on loopback only. Every "
                   "node must see the inputs and outputs at the same paths")
    p.add_argument("--num-cpus", type=int, metavar="N",
                   help="with --engine ray, the CPUs of the Ray started here (default: all), or the most tasks at "
                   "once on the cluster of --address; each task uses one CPU (one torch thread)")
    p.add_argument("--report", metavar="FILE",
                   help="write a JSON report of the job to FILE (replaced if it exists; never an input or an "
                   "output): per input its status, error, the Ray node and process that ran it, and its seconds")
    p.add_argument("--resume", action="store_true",
                   help="skip inputs whose outputs are all complete (each a regular file of the planned size whose "
                   "every pixel decodes to finite values); the others are done again, replacing what is there")


@contextlib.contextmanager
def report_fixes(command: str) -> Iterator[None]:
    """Print each ``--fix-nan`` report of the map readers as one line; other warnings show as usual."""
    from torchenv.io import FixedNonFiniteWarning

    with warnings.catch_warnings():
        warnings.simplefilter("always", FixedNonFiniteWarning)  # every file's report, not only the first
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, FixedNonFiniteWarning):
                from tqdm import tqdm

                tqdm.write(f"torchenv {command}: {message}", file=sys.stderr)  # no clash with a progress bar
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show  # catch_warnings restores it
        yield
