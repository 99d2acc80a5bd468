"""Command line: ``torchenv convert``, ``torchenv bake``, ``torchenv demo``, ``torchenv shade``.

Each command is a module of :mod:`torchenv.app` with its own ``add_parser``; the options they share are
declared once in :mod:`torchenv.app.options`. Every command plans all its files before any work
(:class:`torchenv._files.OutputPlan`) and publishes them atomically.

Exit status: 0 success; 1 when some inputs failed or any other error (the summary or a one-line message names
it; never a traceback); 2 for bad usage or a refused plan (nothing is written); 130 when interrupted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from torchenv._files import PlanError
from torchenv.app import bake, convert, demo, shade
from torchenv.app.options import APP_EXTRA, report_fixes
from torchenv.app.tasks import one_line

__all__ = ["build_parser", "main"]

# The application's own packages (the ``app`` extra): a command that misses one says which extra to install.
_APP_PACKAGES = {"OpenImageIO": "OpenImageIO", "onnx": "onnx", "onnxscript": "onnxscript",
                 "onnxruntime": "onnxruntime", "trimesh": "trimesh", "tqdm": "tqdm", "matplotlib": "matplotlib"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchenv", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for command in (convert, bake, demo, shade):
        command.add_parser(sub)
    return p


def _missing_extra(e: ImportError) -> str | None:
    name = (e.name or "").split(".")[0]
    return _APP_PACKAGES.get(name)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("height", "face_size", "size", "views", "env_size", "num_cpus", "lut_size"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    prefix = f"torchenv {args.command}"
    try:
        with report_fixes(args.command):
            return args.func(args)
    except PlanError as e:  # bad usage, or a plan refused before any work
        print(f"{prefix}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
    except ImportError as e:
        package = _missing_extra(e)
        if package is None:
            print(f"{prefix}: error: {one_line(e)}", file=sys.stderr)
            return 1
        print(f"{prefix}: error: {package} is not installed: the command line needs the app extra ({APP_EXTRA})",
              file=sys.stderr)
        return 1
    except Exception as e:  # anything else, torch's RuntimeErrors and MemoryError included: one line, no traceback
        print(f"{prefix}: error: {one_line(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
