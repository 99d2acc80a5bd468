"""Command line: ``torchenv convert``, ``torchenv demo``, ``torchenv shade``.

Exit status: 0 success, 1 when some inputs failed or any other error (the summary or a one-line message names
it; never a traceback), 2 for bad usage (nothing is written), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from torchenv.io import DEFAULT_ENV  # the embedded procedural environment (torchenv.core.procedural)

DEFAULT_FACE = 256  # face size of the embedded environment for convert, unless --face-size
_IMAGE_EXTS = {".exr", ".hdr", ".tif", ".tiff", ".png", ".jpg", ".jpeg"}


class UsageError(Exception):
    """A bad command line: reported with exit status 2."""


# --------------------------------------------------------------------------------------------- convert


@dataclass
class _Job:
    """One input of ``convert`` and everything it will write, planned before any work."""

    src: str
    dst: Path
    kind: str | None  # the input's kind from its header; None when unreadable (the conversion says why)
    size: int | None  # its equirect height or cube face size
    to: str | None  # the output kind; None when it depends on an unreadable input
    outputs: list[str] = field(default_factory=list)  # every file written (both kinds' when unknown)
    reads: list[str] = field(default_factory=list)  # every file read


def _out_layout(dst: Path, args: argparse.Namespace) -> str:
    return args.out_layout or ("faces" if "{face}" in str(dst) else "hcross")


def _plan_one(src: str, dst: Path, args: argparse.Namespace) -> _Job:
    from torchenv import io

    if src == DEFAULT_ENV:
        kind, size, reads = "cube", args.face_size or DEFAULT_FACE, []
    else:
        try:
            reads = io.env_files(src, layout=args.layout)
        except ValueError:
            reads = [src]
        try:
            kind, size = io.peek_env(src, layout=args.layout)
        except (OSError, ValueError):
            kind, size = None, None
    to = args.to or (_other_kind(kind) if kind else None)
    outputs: list[str] = []
    if to in ("equirect", None):
        outputs.append(str(dst))
    if to in ("cube", None):
        outputs += [f for f in io.cube_files(dst, _out_layout(dst, args)) if f not in outputs]
    return _Job(src, dst, kind, size, to, outputs, reads)


def _other_kind(kind: str) -> str:
    return "cube" if kind == "equirect" else "equirect"


def _a(kind: str) -> str:
    return f"an {kind}" if kind == "equirect" else f"a {kind}"


def _check_sizes(job: _Job, args: argparse.Namespace) -> None:
    """Refuse a size option that would be ignored: each sets the size of one output kind, and never resizes."""
    if job.to is None:  # an unreadable input fails on its own
        return
    if args.height:
        opt, value, applies, what = "--height", args.height, "equirect", "height"
    elif args.face_size:
        opt, value, applies, what = "--face-size", args.face_size, "cube", "face size"
    else:
        return
    if job.to != applies:
        alt = "--face-size" if opt == "--height" else "--height"
        raise UsageError(f"{opt} sets the {what} of {_a(applies)} output, but {job.src} converts to {_a(job.to)} "
                         f"map (use {alt}, or --to {applies})")
    # The embedded map is baked at any face size, so only a file is refused.
    if job.kind == job.to and job.src != DEFAULT_ENV and value != job.size:
        raise UsageError(f"{job.src} is already {_a(job.kind)} map of {what} {job.size}: {opt} {value} would resize "
                         f"it, which is not a conversion ({job.kind} -> {_other_kind(job.kind)} -> {job.kind} "
                         f"loses detail); leave {opt} out, or convert to the other kind")


def _file_ids(path: str) -> list[object]:
    """Keys that identify ``path`` as a file: its resolved path, and its (device, inode) when it exists."""
    keys: list[object] = [os.path.normcase(os.path.realpath(path))]
    with contextlib.suppress(OSError):
        st = os.stat(path)
        keys.append((st.st_dev, st.st_ino))  # hard links, case-insensitive filesystems
    return keys


def _check_plan(jobs: list[_Job]) -> None:
    """Refuse a plan in which an output is an input, or two inputs write one file (UsageError names both)."""
    inputs: dict[object, str] = {}
    for job in jobs:
        for f in job.reads:
            for key in _file_ids(f):
                inputs.setdefault(key, job.src)
    written: dict[object, tuple[str, str]] = {}
    for job in jobs:
        for f in job.outputs:
            ids = _file_ids(f)
            src = next((inputs[k] for k in ids if k in inputs), None)
            if src is not None:
                whose = "" if src == job.src else f" (of {job.src})"
                raise UsageError(f"output {f}{whose} is the input {src}: inputs are never overwritten; choose "
                                 "another output" + (" directory or --ext" if len(jobs) > 1 else ""))
            key = ids[0]
            if key in written:
                other, first = written[key]
                raise UsageError(f"inputs {other} and {job.src} would both be written to {f}"
                                 + ("" if first == f else f" (as {first})")
                                 + "; convert them into separate directories, or rename one")
            written[key] = (job.src, f)


def _convert_one(job: _Job, args: argparse.Namespace) -> str:
    from torchenv import io
    from torchenv.core.conversion import cube_to_equirect, equirect_to_cube

    kind, env = io.load_env(job.src, layout=args.layout, face_size=args.face_size or DEFAULT_FACE,
                            fix_nonfinite=args.fix_nan)
    to = args.to or _other_kind(kind)
    dst = job.dst
    if to == "equirect":
        if kind == "cube":
            env = cube_to_equirect(env, args.height or env.shape[-1], args.mode)
        elif args.height and args.height != env.shape[-2]:  # planned from the header; kept in case it changed
            raise ValueError("the input is already an equirect map (resizing is not a conversion): use --to cube")
        io.write_equirect(dst, env, overwrite=args.overwrite)
        return f"{kind} -> equirect {tuple(env.shape[-2:])}"
    if kind == "equirect":
        env = equirect_to_cube(env, args.face_size or env.shape[-2], args.mode)
    elif args.face_size and args.face_size != env.shape[-1]:
        raise ValueError("the input is already a cube map (resampling is not a conversion): use --to equirect")
    layout = _out_layout(dst, args)
    io.write_cube(dst, env, layout=layout, overwrite=args.overwrite)
    return f"{kind} -> cube {env.shape[-1]}^2 ({layout})"


def _inputs(src: str) -> list[str]:
    p = Path(src)
    if src == DEFAULT_ENV or not p.is_dir():
        return [src]
    files = sorted(
        str(f) for f in p.iterdir() if f.suffix.lower() in _IMAGE_EXTS and not f.name.startswith(".")
    )
    if not files:
        raise UsageError(f"no images ({', '.join(sorted(_IMAGE_EXTS))}) in directory {src}")
    return files


def cmd_convert(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from torchenv.io import CUBE_LAYOUTS

    if args.layout is not None and args.layout not in (*CUBE_LAYOUTS, "equirect"):
        raise UsageError(f"unknown --layout {args.layout!r}; use one of equirect, {', '.join(CUBE_LAYOUTS)}")
    if args.out_layout is not None and args.out_layout not in CUBE_LAYOUTS:
        raise UsageError(f"unknown --out-layout {args.out_layout!r}; use one of {', '.join(CUBE_LAYOUTS)}")
    inputs = _inputs(args.input)
    out = Path(args.output)
    many = len(inputs) > 1 or Path(args.input).is_dir()
    if many and out.exists() and not out.is_dir():
        raise UsageError(f"input {args.input} is a directory, so the output must be one: {out} is a file")
    ext = args.ext or ".exr"
    ext = ext if ext.startswith(".") else f".{ext}"  # --ext png means .png
    # The whole plan first: a bad size option, an output that is an input, or two inputs writing one file
    # are refused before anything is written.
    jobs = [_plan_one(src, out / (Path(src).stem + ext) if many else out, args) for src in inputs]
    for job in jobs:
        _check_sizes(job, args)
    _check_plan(jobs)
    if many:
        out.mkdir(parents=True, exist_ok=True)
    failed: list[tuple[str, str]] = []
    for job in tqdm(jobs, desc="convert", unit="map", disable=not many or args.quiet):
        try:
            what = _convert_one(job, args)
            if not args.quiet:
                tqdm.write(f"{job.src}: {what} -> {job.dst}")
        except Exception as e:  # one bad input does not stop the others; KeyboardInterrupt does
            failed.append((job.src, _one_line(e)))
            tqdm.write(f"torchenv convert: error: {job.src}: {_one_line(e)}", file=sys.stderr)
    if many:  # one input: its error line says it all
        print(
            f"converted {len(inputs) - len(failed)} of {len(inputs)}"
            + ("; failed: " + ", ".join(s for s, _ in failed) if failed else ""),
            file=sys.stderr if failed else sys.stdout,
        )
    return 1 if failed else 0


# --------------------------------------------------------------------------------------------- main


def _one_line(e: BaseException) -> str:
    """The message of ``e`` on one line; the type is named where the message alone would not say what failed."""
    msg = " ".join(str(e).split())
    if isinstance(e, MemoryError):
        return "out of memory" + (f": {msg}" if msg else "")
    if isinstance(e, (UsageError, OSError, ValueError, TypeError)) and msg:
        return msg
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


@contextlib.contextmanager
def _report_fixes(command: str) -> Iterator[None]:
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchenv", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("convert", help="convert environment maps between cube maps and equirect maps")
    c.add_argument(
        "input", help=f"an image, a cube-face pattern with {{face}}, a directory, or {DEFAULT_ENV}"
    )
    c.add_argument("output", help="output file (a directory when the input is one)")
    c.add_argument("--to", choices=("equirect", "cube"), help="output kind (default: the other kind)")
    size = c.add_mutually_exclusive_group()
    size.add_argument(
        "--height",
        type=int,
        metavar="H",
        help="height H of an equirect output (width 2H); default: the input's face size. Only for an equirect "
        "output: an equirect input is never resized (refused, exit 2, unless H is its height)",
    )
    size.add_argument(
        "--face-size",
        type=int,
        metavar="S",
        help="face size of a cube output; default: the input's height (the embedded map is baked at this "
        f"size, default {DEFAULT_FACE}). Only for a cube output: a cube input is never resampled (cube -> "
        "equirect -> cube loses detail; refused, exit 2, unless S is its face size)",
    )
    c.add_argument(
        "--mode",
        choices=("bilinear", "area"),
        default="bilinear",
        help="bilinear (default: fast point sampling) or area (solid-angle box filter: right wherever "
        "the output is coarser than the input; its weights take seconds to build for large maps)",
    )
    c.add_argument(
        "--layout",
        help="input layout when the aspect ratio or the name cannot tell "
        "(equirect, hcross, vcross, strip-h, strip-v, 3x2, faces)",
    )
    c.add_argument("--out-layout", help="output cube layout (default hcross, or faces for a {face} pattern)")
    c.add_argument("--ext", help="output extension for directory inputs (default .exr)")
    c.add_argument(
        "--overwrite",
        action="store_true",
        help="replace existing outputs (never an input: an output that is an input, or two inputs with one "
        "output, is refused before anything is written)",
    )
    add_fix_nan(c)
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_convert)

    try:
        from torchenv.demo import add_demo_commands
    except ImportError:  # the demo is optional for the converter
        pass
    else:
        add_demo_commands(sub)
    return p


def add_fix_nan(p: argparse.ArgumentParser) -> None:
    """The ``--fix-nan`` option every command that reads a map has."""
    p.add_argument(
        "--fix-nan",
        action="store_true",
        help="replace NaN/inf texels of the map by the mean of their finite neighbours (reported: 'fixed N "
        "non-finite values in FILE'); by default such a map is refused with an error naming the file and counts",
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("height", "face_size", "size", "views", "env_size"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    prefix = f"torchenv {args.command}"
    try:
        with _report_fixes(args.command):
            return args.func(args)
    except UsageError as e:
        print(f"{prefix}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # anything else, torch's RuntimeErrors and MemoryError included: one line, no traceback
        print(f"{prefix}: error: {_one_line(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
