"""Command line: ``torchenv convert``, ``torchenv bake``, ``torchenv demo``, ``torchenv shade``.

``convert`` and ``bake`` of a directory are batch jobs (:mod:`torchenv.batch`): planned whole first, then run with
``--engine local`` (default) or ``--engine ray`` (Ray Data, on this machine or a cluster: ``--address``).

Exit status: 0 success, 1 when some inputs failed or any other error (the summary or a one-line message names
it; never a traceback), 2 for bad usage (nothing is written), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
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


def _task(job: _Job, args: argparse.Namespace, overwrite: bool) -> dict:
    """The JSON-able task of one planned input (what :func:`convert_task` needs, and nothing of ``args``)."""
    return {"src": job.src, "dst": str(job.dst), "layout": args.layout, "out_layout": _out_layout(job.dst, args),
            "to": args.to, "height": args.height, "face_size": args.face_size, "mode": args.mode,
            "fix_nan": args.fix_nan, "overwrite": overwrite}


def convert_task(task: dict) -> dict:
    """Convert one input of ``torchenv convert`` (a task of :func:`_task`): the job's pure per-file function.

    Reads ``task['src']`` and writes its outputs atomically (all or nothing), so that running it again, as Ray
    does for a task whose worker died, finds either no output or a complete one. Returns ``{'message': ...}``.
    """
    from torchenv import io
    from torchenv.core.conversion import cube_to_equirect, equirect_to_cube

    height, face_size = task["height"], task["face_size"]
    kind, env = io.load_env(task["src"], layout=task["layout"], face_size=face_size or DEFAULT_FACE,
                            fix_nonfinite=task["fix_nan"])
    to = task["to"] or _other_kind(kind)
    dst = task["dst"]
    if to == "equirect":
        if kind == "cube":
            env = cube_to_equirect(env, height or env.shape[-1], task["mode"])
        elif height and height != env.shape[-2]:  # planned from the header; kept in case it changed
            raise ValueError("the input is already an equirect map (resizing is not a conversion): use --to cube")
        io.write_equirect(dst, env, overwrite=task["overwrite"])
        return {"message": f"{kind} -> equirect {tuple(env.shape[-2:])} -> {dst}"}
    if kind == "equirect":
        env = equirect_to_cube(env, face_size or env.shape[-2], task["mode"])
    elif face_size and face_size != env.shape[-1]:
        raise ValueError("the input is already a cube map (resampling is not a conversion): use --to equirect")
    layout = task["out_layout"]
    io.write_cube(dst, env, layout=layout, overwrite=task["overwrite"])
    return {"message": f"{kind} -> cube {env.shape[-1]}^2 ({layout}) -> {dst}"}


def _incomplete(job: _Job, args: argparse.Namespace) -> str | None:
    """Why the outputs of ``job`` are not complete (None when they are): for ``--resume``.

    Complete: every planned output file exists, has the planned size and kind, and its last scanline reads
    (outputs are published whole, so this catches only what another program wrote, or a face set whose writer
    was killed between faces).
    """
    import OpenImageIO as oiio

    if job.to is None or job.size is None:
        return "the input is unreadable"
    size = (args.height if job.to == "equirect" else args.face_size) or job.size
    layout = "equirect" if job.to == "equirect" else _out_layout(job.dst, args)
    for f in job.outputs:
        if not os.path.isfile(f):
            return f"{f} is missing"
        inp = oiio.ImageInput.open(f)
        if inp is None:
            return f"{f} is unreadable"
        try:
            spec = inp.spec()
            shape = (spec.width, spec.height)
            last = inp.read_scanlines(0, 0, spec.height - 1, spec.height, 0, 0, spec.nchannels)
        finally:
            inp.close()
        if layout == "faces":
            want = (size, size)
        elif layout == "equirect":
            want = (2 * size, size)
        else:
            cols, rows = _LAYOUT_GRID[layout]
            want = (cols * size, rows * size)
        if shape != want:
            return f"{f} is {shape[0]}x{shape[1]}, not the planned {want[0]}x{want[1]}"
        if last is None:
            return f"{f} is truncated"
    return None


_LAYOUT_GRID = {"hcross": (4, 3), "vcross": (3, 4), "strip-h": (6, 1), "strip-v": (1, 6), "3x2": (3, 2)}


def _check_report(report: str, jobs: list[_Job]) -> None:
    """Refuse a --report file that is an input or an output of the plan (it is replaced when written)."""
    ids = set(_file_ids(report))
    for job in jobs:
        for f in job.reads + job.outputs:
            if ids & set(_file_ids(f)):
                what = "the input" if f in job.reads else "an output"
                whose = "" if f == job.src else f" (of {job.src})"
                raise UsageError(f"--report {report} is {what} {f}{whose}; choose another report file")


def _check_dirs(input_dir: str, out: Path) -> None:
    """Refuse an output directory inside the input directory: a later run over the input would take outputs
    for inputs (the same directory is allowed: the plan refuses any output that is an input)."""
    src = Path(os.path.realpath(input_dir))
    dst = Path(os.path.realpath(out))
    if dst != src and src in dst.parents:
        raise UsageError(f"output directory {out} is inside the input directory {input_dir}: outputs there would "
                         "be taken for inputs by the next run over it; choose a directory outside it")


def _inputs(src: str) -> list[str]:
    p = Path(src)
    if src == DEFAULT_ENV or not p.is_dir():
        return [src]
    files = sorted(
        str(f) for f in p.iterdir()
        if f.suffix.lower() in _IMAGE_EXTS and not f.name.startswith(".") and not f.is_dir()
    )
    if not files:
        raise UsageError(f"no images ({', '.join(sorted(_IMAGE_EXTS))}) in directory {src}")
    return files


@dataclass
class ConvertPlan:
    """The whole job of ``torchenv convert``: a task per input to do, and the inputs ``--resume`` skips."""

    tasks: list[dict]  # for convert_task, one per input to do
    names: list[str]  # the input of each task
    skipped: list[str]  # inputs whose outputs are complete (--resume)
    out_dir: Path | None  # the output directory to make, for a directory input


def plan_convert(args: argparse.Namespace) -> ConvertPlan:
    """Plan ``torchenv convert`` from its parsed arguments, refusing bad usage (:class:`UsageError`) before any
    work: a size option that would be ignored, an output that is an input, two inputs with one output, an
    output directory inside the input directory, a --report file that is an input or output. Writes nothing."""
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
    if getattr(args, "report", None):
        _check_report(args.report, jobs)
    if Path(args.input).is_dir():
        _check_dirs(args.input, out)
    plan = ConvertPlan([], [], [], out if many else None)
    for job in jobs:
        if getattr(args, "resume", False) and _incomplete(job, args) is None:
            plan.skipped.append(job.src)
            continue
        # --resume replaces what an earlier run left incomplete (planned outputs, never inputs: see the plan)
        replace = args.overwrite or (getattr(args, "resume", False) and any(map(os.path.lexists, job.outputs)))
        plan.tasks.append(_task(job, args, replace))
        plan.names.append(job.src)
    return plan


def _run_batch(command: str, args: argparse.Namespace, plan_fn: Callable[[argparse.Namespace], ConvertPlan],
               task_fn: Callable[[dict], dict], verb: str) -> int:
    """A directory command: the engine checked, the whole plan made (both before any work), then its tasks run."""
    from torchenv import batch

    try:
        batch.check_engine(args)  # Ray installed, the cluster answering: before any work
    except ValueError as e:
        raise UsageError(str(e)) from None
    plan = plan_fn(args)
    if plan.out_dir is not None:
        plan.out_dir.mkdir(parents=True, exist_ok=True)
    # the output directory holds the Ray engine's journal while the job runs (its tasks then go in groups)
    code, _ = batch.run_job(command, plan.tasks, task_fn, args, names=plan.names, verb=verb,
                            many=plan.out_dir is not None, skipped=plan.skipped, journal=plan.out_dir)
    return code


def cmd_convert(args: argparse.Namespace) -> int:
    return _run_batch("convert", args, plan_convert, convert_task, "converted")


# --------------------------------------------------------------------------------------------- bake


def bake_task(task: dict) -> dict:
    """Bake one input of ``torchenv bake`` (a task of :func:`plan_bake`): the job's pure per-file function.

    :func:`torchenv.bake.bake` writes the EXRs as one all-or-nothing set and ``sh.json`` last, so a rerun (Ray
    retrying a task whose worker died) finds either no ``sh.json`` or a complete bake.
    """
    from torchenv import io
    from torchenv.bake import bake

    _, env = io.load_env(task["src"], layout=task["layout"], face_size=task["face_size"],
                         fix_nonfinite=task["fix_nan"])
    paths = bake(env, task["dst"], order=task["order"], roughness=task["roughness"], lut_size=task["lut_size"],
                 window=task["window"], progress=task["progress"], overwrite=task["overwrite"])
    return {"message": f"{len(paths)} files -> {task['dst']}"}


def plan_bake(args: argparse.Namespace) -> ConvertPlan:
    """Plan ``torchenv bake``: one output directory per input (``OUT_DIR/<stem>/`` for a directory of inputs).

    Refused before any work (:class:`UsageError`): two inputs with one stem, an output directory inside the input
    directory, existing outputs without ``--overwrite`` (``--resume`` skips complete bakes: ``sh.json``, written
    last, and every EXR present), bad settings."""
    from torchenv.bake import bake_paths
    from torchenv.light.specular import check_roughness_values

    if args.order < 0:
        raise UsageError(f"--order must be >= 0, got {args.order}")
    try:
        roughness = check_roughness_values(args.roughness)
    except ValueError as e:
        raise UsageError(f"--roughness: {e}") from None
    inputs = _inputs(args.input)
    out = Path(args.output)
    many = Path(args.input).is_dir()
    if many:
        _check_dirs(args.input, out)
    dests: dict[str, str] = {}
    plan = ConvertPlan([], [], [], out if many else None)
    for src in inputs:
        dst = out / Path(src).stem if many else out
        key = os.path.realpath(dst)
        if key in dests:
            raise UsageError(f"inputs {dests[key]} and {src} would both bake into {dst}; rename one")
        dests[key] = src
        files = list(bake_paths(dst, roughness).values())
        if getattr(args, "resume", False) and all(map(os.path.exists, files)):
            plan.skipped.append(src)
            continue
        existing = [str(f) for f in files if os.path.lexists(f)]
        if existing and not (args.overwrite or getattr(args, "resume", False)):
            raise UsageError(f"refusing to overwrite {existing[0]} (and {len(existing) - 1} more) baked from {src}; "
                             "pass --overwrite (or --resume to skip complete bakes)")
        plan.tasks.append({"src": src, "dst": str(dst), "layout": args.layout, "face_size": DEFAULT_FACE,
                           "fix_nan": args.fix_nan, "order": args.order, "roughness": list(roughness),
                           "lut_size": args.lut_size, "window": args.window, "overwrite": bool(existing),
                           "progress": not many and not args.quiet and args.engine == "local"})
        plan.names.append(src)
    return plan


def cmd_bake(args: argparse.Namespace) -> int:
    return _run_batch("bake", args, plan_bake, bake_task, "baked")


# --------------------------------------------------------------------------------------------- main


def _one_line(e: BaseException) -> str:
    """The message of ``e`` on one line (:func:`torchenv.batch.one_line`)."""
    from torchenv.batch import one_line

    return one_line(e)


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
    from torchenv.batch import add_engine_options

    add_engine_options(c)
    c.set_defaults(func=cmd_convert)

    b = sub.add_parser("bake", help="bake the image-based lighting of environment maps: SH coefficients (JSON), "
                                     "GGX prefiltered specular levels (EXR), the split-sum BRDF table (EXR)")
    b.add_argument("input", help=f"an environment map (equirect or cube), a directory of them, or {DEFAULT_ENV}")
    b.add_argument("output", help="output directory (one subdirectory per input when the input is a directory)")
    b.add_argument("--order", type=int, default=2, help="SH order of sh.json (default 2)")
    b.add_argument("--roughness", type=float, nargs="+", default=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0], metavar="R",
                   help="stored roughness levels, increasing in [0, 1] (default 0 0.2 0.4 0.6 0.8 1)")
    b.add_argument("--lut-size", type=int, default=64, help="texels per side of the BRDF table (default 64)")
    b.add_argument("--window", choices=("hanning", "lanczos"), help="SH window of the irradiance (default none)")
    b.add_argument("--layout", help="input layout when the aspect ratio or the name cannot tell")
    b.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    add_fix_nan(b)
    b.add_argument("--quiet", action="store_true")
    add_engine_options(b)
    b.set_defaults(func=cmd_bake)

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
    for name in ("height", "face_size", "size", "views", "env_size", "num_cpus", "lut_size"):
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
