"""``torchenv convert``: environment maps between cube maps and equirect maps, one file or a directory of them.

The whole job is planned first (:func:`plan_convert`, through :class:`torchenv._files.OutputPlan`): every input
and every output (all six files of a ``faces`` output), then each input is one task (:func:`convert_task`) run by
the batch engine (:mod:`torchenv.app.engine`).

May import: the library, :mod:`torchenv.io`, :mod:`torchenv.app.options` and the engine.
"""

from __future__ import annotations

import argparse
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from torchenv._files import OutputPlan
from torchenv.app.jobs import JobPlan
from torchenv.app.options import UsageError, add_engine_options, add_fix_nan, add_output_options
from torchenv.core.procedural import DEFAULT_ENV

__all__ = ["DEFAULT_FACE", "plan_convert", "convert_task", "job_inputs", "add_parser"]

DEFAULT_FACE = 256  # face size of the embedded environment for convert, unless --face-size
_FACE = re.compile(r"^(?P<stem>.+)_(?:px|nx|py|ny|pz|nz)$")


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


def _other_kind(kind: str) -> str:
    return "cube" if kind == "equirect" else "equirect"


def _a(kind: str) -> str:
    return f"an {kind}" if kind == "equirect" else f"a {kind}"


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


def check_dirs(input_dir: str, out: Path) -> None:
    """Refuse an output directory inside the input directory: a later run over the input would take outputs
    for inputs (the same directory is allowed: the plan refuses any output that is an input)."""
    src = Path(os.path.realpath(input_dir))
    dst = Path(os.path.realpath(out))
    if dst != src and src in dst.parents:
        raise UsageError(f"output directory {out} is inside the input directory {input_dir}: outputs there would "
                         "be taken for inputs by the next run over it; choose a directory outside it")


def job_inputs(src: str) -> list[str]:
    """The inputs of ``src``: itself, or for a directory its regular image files (hidden ones and anything that
    is not a regular file, such as a FIFO, left out), each complete set of cube-face files ``X_px.ext`` ...
    ``X_nz.ext`` taken as one input ``X_{face}.ext``."""
    from torchenv.core.geometry import FACE_NAMES
    from torchenv.io import IMAGE_EXTS

    p = Path(src)
    if src == DEFAULT_ENV or not p.is_dir():
        return [src]
    files = sorted(f for f in p.iterdir()
                   if f.suffix.lower() in IMAGE_EXTS and not f.name.startswith(".") and f.is_file())
    if not files:
        raise UsageError(f"no images ({', '.join(sorted(IMAGE_EXTS))}) in directory {src}")
    names = {f.name for f in files}
    out, taken = [], set()
    for f in files:
        m = _FACE.match(f.stem)
        if m is not None:
            faces = [f"{m['stem']}_{face}{f.suffix}" for face in FACE_NAMES]
            if all(n in names for n in faces):  # a whole face set: one cube map
                if f.name not in taken:
                    taken.update(faces)
                    out.append(str(p / f"{m['stem']}_{{face}}{f.suffix}"))
                continue
        out.append(str(f))
    return out


def input_stem(src: str) -> str:
    """The name an input's outputs take in a directory job: the file's stem, a face set's common stem."""
    stem = Path(src).stem
    return stem[: -len("_{face}")] if stem.endswith("_{face}") else stem


def plan_convert(args: argparse.Namespace) -> JobPlan:
    """Plan ``torchenv convert`` from its parsed arguments, refusing bad usage (:class:`UsageError`, a
    :class:`~torchenv._files.PlanError`) before any work: a size option that would be ignored, an output that is
    an input, two inputs with one output, an existing output without ``--overwrite``, an output directory inside
    the input directory, a ``--report`` file that is an input or output, a path that is not a regular file, a
    missing or read-only output directory. Writes nothing."""
    from torchenv.io import CUBE_LAYOUTS, verify_map

    if args.layout is not None and args.layout not in (*CUBE_LAYOUTS, "equirect"):
        raise UsageError(f"unknown --layout {args.layout!r}; use one of equirect, {', '.join(CUBE_LAYOUTS)}")
    if args.out_layout is not None and args.out_layout not in CUBE_LAYOUTS:
        raise UsageError(f"unknown --out-layout {args.out_layout!r}; use one of {', '.join(CUBE_LAYOUTS)}")
    is_dir = Path(args.input).is_dir()
    inputs = job_inputs(args.input)
    out = Path(args.output)
    if is_dir and out.exists() and not out.is_dir():
        raise UsageError(f"input {args.input} is a directory, so the output must be one: {out} is a file")
    ext = args.ext or ".exr"
    ext = ext if ext.startswith(".") else f".{ext}"  # --ext png means .png
    jobs = [_plan_one(src, out / (input_stem(src) + ext) if is_dir else out, args) for src in inputs]
    for job in jobs:
        _check_sizes(job, args)
    if is_dir:
        check_dirs(args.input, out)
    resume = getattr(args, "resume", False)
    files = OutputPlan(overwrite=args.overwrite or resume)  # --resume replaces what is incomplete
    if is_dir:
        files.directory(out)
    for job in jobs:
        for f in job.reads:
            if not is_dir or os.path.lexists(f):  # in a directory job a missing face fails its input alone
                files.read(f, job.src)
        for f in job.outputs:
            files.write(f, job.src)
    if getattr(args, "report", None):
        files.write(args.report, "--report", overwrite=True)
    files.check()
    plan = JobPlan([], [], [], files, is_dir)
    for job in jobs:
        if resume and job.to is not None and job.size is not None:
            size = (args.height if job.to == "equirect" else args.face_size) or job.size
            layout = None if job.to == "equirect" else _out_layout(job.dst, args)
            if verify_map(job.dst, job.to, size, layout=layout) is None:
                plan.skipped.append(job.src)
                continue
        plan.tasks.append(_task(job, args, files.overwrite))
        plan.names.append(job.src)
    return plan


def _task(job: _Job, args: argparse.Namespace, overwrite: bool) -> dict:
    """The JSON-able task of one planned input (what :func:`convert_task` needs, and nothing of ``args``)."""
    return {"src": job.src, "dst": str(job.dst), "layout": args.layout, "out_layout": _out_layout(job.dst, args),
            "to": args.to, "height": args.height, "face_size": args.face_size, "mode": args.mode,
            "fix_nan": args.fix_nan, "overwrite": overwrite}


def convert_task(task: dict) -> dict:
    """Convert one input of ``torchenv convert`` (a task of :func:`plan_convert`): the job's pure per-file function.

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


def cmd_convert(args: argparse.Namespace) -> int:
    from torchenv.app.jobs import run_planned

    return run_planned("convert", args, plan_convert, convert_task, "converted")


def add_parser(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("convert", help="convert environment maps between cube maps and equirect maps")
    c.add_argument("input", help=f"an image, a cube-face pattern with {{face}}, a directory, or {DEFAULT_ENV}")
    c.add_argument("output", help="output file (a directory when the input is one)")
    c.add_argument("--to", choices=("equirect", "cube"), help="output kind (default: the other kind)")
    size = c.add_mutually_exclusive_group()
    size.add_argument(
        "--height", type=int, metavar="H",
        help="height H of an equirect output (width 2H); default: the input's face size. Only for an equirect "
        "output: an equirect input is never resized (refused, exit 2, unless H is its height)",
    )
    size.add_argument(
        "--face-size", type=int, metavar="S",
        help="face size of a cube output; default: the input's height (the embedded map is baked at this "
        f"size, default {DEFAULT_FACE}). Only for a cube output: a cube input is never resampled (cube -> "
        "equirect -> cube loses detail; refused, exit 2, unless S is its face size)",
    )
    c.add_argument(
        "--mode", choices=("bilinear", "area"), default="bilinear",
        help="bilinear (default: fast point sampling) or area (solid-angle box filter: right wherever "
        "the output is coarser than the input; its weights take seconds to build for large maps)",
    )
    c.add_argument("--layout", help="input layout when the aspect ratio or the name cannot tell "
                   "(equirect, hcross, vcross, strip-h, strip-v, 3x2, faces)")
    c.add_argument("--out-layout", help="output cube layout (default hcross, or faces for a {face} pattern)")
    c.add_argument("--ext", help="output extension for directory inputs (default .exr)")
    add_output_options(c)
    add_fix_nan(c)
    add_engine_options(c)
    c.set_defaults(func=cmd_convert)
