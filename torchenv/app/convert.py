"""``torchenv convert``: environment maps between every format (equirect, cube maps in every layout, angular
light probes, mirror balls, octahedral, equal-area and dual-paraboloid maps), one file or a directory of them.

The whole job is planned first (:func:`plan_convert`, through :class:`torchenv._files.OutputPlan`): every input
and every output (all six files of a ``faces`` output), then each input is one task (:func:`convert_task`) run by
the batch engine (:mod:`torchenv.app.engine`). Equirect <-> cube conversions are
:mod:`torchenv.core.conversion`'s; every other pair goes through :func:`torchenv.core.projection.convert`, a cube
map entering it as a strip of its six faces (:class:`CubeStrip`).

Formats: ``--from`` names the input's, or it is guessed from the shape and the name
(:func:`torchenv.io.maps.guess_format`); ``--to`` the output's (default: cube for an equirect input, equirect
for any other). Sizes: ``--height`` (equirect), ``--face-size`` (cube) or ``--size`` (the side of a square
format, of each half of a dual paraboloid), each only for its own output. Without one, equirect <-> cube keep
the size (face size = height) and every other conversion keeps the texel count (nearest size).

May import: the library, :mod:`torchenv.io`, :mod:`torchenv.app.options` and the engine.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from torchenv._files import OutputPlan
from torchenv.app.jobs import JobPlan
from torchenv.app.options import UsageError, add_engine_options, add_fix_nan, add_output_options
from torchenv.core.procedural import DEFAULT_ENV
from torchenv.core.projection import Projection

__all__ = ["DEFAULT_FACE", "FORMATS", "CubeStrip", "plan_convert", "convert_task", "job_inputs", "add_parser"]

DEFAULT_FACE = 256  # face size of the embedded environment for convert, unless --face-size
_FACE = re.compile(r"^(?P<stem>.+)_(?:px|nx|py|ny|pz|nz)$")
#: Every format ``--from`` and ``--to`` take (:data:`torchenv.io.maps.MAP_FORMATS`, spelt out: the parser is
#: built without importing the io extra).
FORMATS = ("equirect", "cube", "angular", "mirrorball", "octahedral", "equal-area", "dual-paraboloid")
_NATIVE = ("equirect", "cube")
_SIZE_OPTIONS = {"equirect": ("--height", "height"), "cube": ("--face-size", "face size")}
_MASKABLE = ("angular", "mirrorball", "octahedral", "equal-area", "dual-paraboloid")


@dataclass(frozen=True)
class CubeStrip(Projection):
    """A cube map ``(B, 6, C, S, S)`` as its six faces side by side, ``(B, C, S, 6S)`` in GL order, so that
    :func:`torchenv.core.projection.convert` converts it to and from every format (``"bilinear"`` and
    ``"area"``) with the cube's own seamless lookup (:func:`torchenv.core.sampling.cube_sample`), directions and
    exact texel solid angles (:mod:`torchenv.core.geometry`)."""

    name: str = "cube"
    tiles: int = 6

    def dir_to_uv(self, d: Tensor) -> Tensor:
        from torchenv.core.geometry import dir_to_cube

        face, st = dir_to_cube(d)
        return torch.stack([(face.to(st.dtype) + st[..., 0]) / 6, st[..., 1]], -1)

    def uv_to_dir(self, uv: Tensor) -> Tensor:
        from torchenv.core.geometry import cube_to_dir

        face = (uv[..., 0] * 6).floor().clamp(0, 5)
        st = torch.stack([uv[..., 0] * 6 - face, uv[..., 1]], -1)
        d = cube_to_dir(face.long(), st)
        return d / d.norm(dim=-1, keepdim=True)

    def texel_solid_angle(self, size: int) -> Tensor:
        from torchenv.core.geometry import cube_texel_solid_angle

        return cube_texel_solid_angle(size).repeat(1, 6)

    def texel_dirs(self, size: int, dtype: torch.dtype = torch.float64) -> Tensor:
        from torchenv.core.geometry import cube_dirs

        return cube_dirs(size, dtype=torch.float64).permute(1, 0, 2, 3).reshape(size, 6 * size, 3).to(dtype)

    def valid_mask(self, size: int) -> Tensor:
        return torch.ones(size, 6 * size, dtype=torch.bool)

    def sample(self, tex: Tensor, d: Tensor, mode: str) -> Tensor:
        from torchenv.core.sampling import cube_sample

        return cube_sample(to_cube(tex), d, mode)


def to_strip(cube: Tensor) -> Tensor:
    """``(B, 6, C, S, S)`` -> ``(B, C, S, 6S)``."""
    b, _, c, s, _ = cube.shape
    return cube.permute(0, 2, 3, 1, 4).reshape(b, c, s, 6 * s)


def to_cube(strip: Tensor) -> Tensor:
    """``(B, C, S, 6S)`` -> ``(B, 6, C, S, S)``."""
    b, c, s, _ = strip.shape
    return strip.reshape(b, c, s, 6, s).permute(0, 3, 1, 2, 4)


@dataclass
class _Job:
    """One input of ``convert`` and everything it will write, planned before any work."""

    src: str
    dst: Path
    kind: str | None  # the input's format from its header; None when unreadable (the conversion says why)
    size: int | None  # its equirect height, cube face size or square side
    to: str | None  # the output format; None when it depends on an unreadable input
    out_size: int | None = None  # the output's size, when known
    outputs: list[str] = field(default_factory=list)  # every file written (both kinds' when unknown)
    reads: list[str] = field(default_factory=list)  # every file read


def _out_layout(dst: Path, args: argparse.Namespace) -> str:
    return args.out_layout or ("faces" if "{face}" in str(dst) else "hcross")


def _default_to(kind: str) -> str:
    return "cube" if kind == "equirect" else "equirect"


def _other_kind(kind: str) -> str:
    return "cube" if kind == "equirect" else "equirect"


def _a(kind: str) -> str:
    return f"an {kind}" if kind[0] in "aeio" else f"a {kind}"


def _size_option(fmt: str) -> tuple[str, str]:
    return _SIZE_OPTIONS.get(fmt, ("--size", "side" if fmt != "dual-paraboloid" else "half side"))


def _texels(fmt: str, size: int) -> int:
    """Texels of a ``fmt`` map of ``size`` (its texel count; a cube's six faces)."""
    return {"equirect": 2, "cube": 6, "dual-paraboloid": 2}.get(fmt, 1) * size * size


def default_size(kind: str, size: int, to: str) -> int:
    """The output's size without a size option: equirect <-> cube keep the size (face size = height, as
    always); every other conversion keeps the texel count (the nearest size)."""
    if kind == to or {kind, to} == {"equirect", "cube"}:
        return size
    return max(1, round(math.sqrt(_texels(kind, size) / _texels(to, 1))))


def _size_given(args: argparse.Namespace) -> tuple[str, int, str] | None:
    """``(option, value, the format it sizes or '' for --size)`` of the size option given, if any."""
    for opt, name, fmt in (("--height", "height", "equirect"), ("--face-size", "face_size", "cube"),
                           ("--size", "size", "")):
        value = getattr(args, name, None)
        if value:
            return opt, value, fmt
    return None


def _ball(args: argparse.Namespace | dict, kind: str | None) -> Projection | None:
    """The perspective ball of ``--ball-fov`` for a mirror-ball input, else None (the orthographic one)."""
    fov = args.get("ball_fov") if isinstance(args, dict) else getattr(args, "ball_fov", None)
    if fov is None or kind != "mirrorball":
        return None
    from torchenv.core.ball import perspective_mirrorball

    return perspective_mirrorball(fov)


def _plan_one(src: str, dst: Path, args: argparse.Namespace) -> _Job:
    from torchenv import io

    given = getattr(args, "from_fmt", None)
    if src == DEFAULT_ENV:
        if given is not None:
            raise UsageError(f"--from {given}: {DEFAULT_ENV} is the embedded environment, whose format is no file's")
        kind, size, reads = "cube", args.face_size or DEFAULT_FACE, []
    else:
        native = given in (None, *_NATIVE)
        try:
            reads = io.env_files(src, layout=args.layout) if native else [src]
        except ValueError:
            reads = [src]
        try:
            kind, size = io.peek_map(src, fmt=given, layout=args.layout)
        except io.AmbiguousFormatError as e:
            raise UsageError(str(e)) from None
        except ValueError as e:
            if given is not None:  # the shape is not the one --from names
                raise UsageError(f"--from {given}: {e}") from None
            kind, size = None, None
        except OSError:
            kind, size = None, None
    to = args.to or (_default_to(kind) if kind else None)
    out_size = None
    if to is not None and size is not None:
        opt = _size_given(args)
        out_size = opt[1] if opt is not None else default_size(kind, size, to)
    outputs: list[str] = []
    if to != "cube":
        outputs.append(str(dst))
    if to in ("cube", None):
        outputs += [f for f in io.cube_files(dst, _out_layout(dst, args)) if f not in outputs]
    return _Job(src, dst, kind, size, to, out_size, outputs, reads)


def _check_sizes(job: _Job, args: argparse.Namespace) -> None:
    """Refuse a size option that would be ignored: each sets the size of its own output formats, and never
    resizes a map into its own format."""
    if job.to is None:  # an unreadable input fails on its own
        return
    given = _size_given(args)
    if given is None:
        return
    opt, value, applies = given
    want_opt, _ = _size_option(job.to)
    if want_opt != opt:
        what = {"--height": "the height of an equirect", "--face-size": "the face size of a cube"}.get(
            opt, "the side of an angular, mirrorball, octahedral or equal-area map, or of each half of a "
            "dual-paraboloid")
        target = applies or "|".join(f for f in FORMATS if f not in _NATIVE)
        raise UsageError(f"{opt} sets {what} output, but {job.src} converts to {_a(job.to)} map (use {want_opt}, "
                         f"or --to {target})")
    # The embedded map is baked at any size, so only a file is refused; a perspective ball to an orthographic
    # one is a conversion.
    same = job.kind == job.to and _ball(args, job.kind) is None
    if same and job.src != DEFAULT_ENV and value != job.size:
        _, what = _size_option(job.kind)
        how = (f"{job.kind} -> {_other_kind(job.kind)} -> {job.kind} loses detail" if job.kind in _NATIVE
               else "a round trip through another format loses detail")
        other = "convert to the other kind" if job.kind in _NATIVE else "convert to another format"
        raise UsageError(f"{job.src} is already {_a(job.kind)} map of {what} {job.size}: {opt} {value} would resize "
                         f"it, which is not a conversion ({how}); leave {opt} out, or {other}")


def _check_frames(jobs: list[_Job], args: argparse.Namespace) -> None:
    """``--from-frame`` against each input's format and ``--frame`` against each output's: the tool must read
    that format (:func:`torchenv.core.frames.frame_matrix` refuses the others); a perspective ball has no
    tool frame (tools read orthographic balls)."""
    from torchenv.core.frames import frame_matrix

    for opt, tool, side in (("--from-frame", getattr(args, "from_frame", None), "input"),
                            ("--frame", getattr(args, "frame", None), "output")):
        if tool is None:
            continue
        for job in jobs:
            fmt = job.kind if side == "input" else job.to
            if fmt is None:  # an unreadable input fails on its own
                continue
            if side == "input" and job.src == DEFAULT_ENV:
                raise UsageError(f"{opt} {tool}: the embedded environment is in torchenv's frame; leave it out")
            if side == "input" and getattr(args, "ball_fov", None) is not None:
                raise UsageError(f"{opt} {tool} reads an orthographic mirror ball; a --ball-fov photo is in no "
                                 "tool's frame: leave one of them out")
            try:
                frame_matrix(tool, fmt)
            except ValueError as e:
                raise UsageError(f"{opt} {tool}: the {side} of {job.src} is {_a(fmt)} map, but {e}") from None


def _check_format_options(jobs: list[_Job], args: argparse.Namespace) -> None:
    """``--layout``, ``--ball-fov`` and ``--mask`` against the inputs' formats; the mask's size and pixels."""
    given = getattr(args, "from_fmt", None)
    if args.layout is not None and given is not None:
        want = "equirect" if args.layout == "equirect" else "cube"
        if given != want:
            raise UsageError(f"--layout {args.layout} is {_a(want)} layout, but --from {given}: leave --layout out")
    fov = getattr(args, "ball_fov", None)
    if fov is not None:
        if not 0 < fov < 180:
            raise UsageError(f"--ball-fov must be in (0, 180) degrees (the ball's angular diameter), got {fov}")
        for job in jobs:
            if job.kind is not None and job.kind != "mirrorball":
                raise UsageError(f"--ball-fov is for mirror-ball inputs, but {job.src} is {_a(job.kind)} map "
                                 "(--from mirrorball if it is one)")
    _check_frames(jobs, args)
    mask = getattr(args, "mask", None)
    if mask is None:
        return
    for job in jobs:
        if job.src == DEFAULT_ENV or (job.kind is not None and job.kind not in _MASKABLE):
            raise UsageError(f"--mask is for {', '.join(_MASKABLE)} inputs, but {job.src} is "
                             f"{_a(job.kind or 'unreadable')} map")
    try:
        valid = _read_mask(mask)
    except (OSError, ValueError) as e:
        raise UsageError(f"--mask {mask}: {e}") from None
    for job in jobs:
        if job.kind is None:
            continue
        proj = _source_projection(job.kind, args)
        h, w = proj.shape(job.size)
        if tuple(valid.shape) != (h, w):
            raise UsageError(f"--mask {mask} is {valid.shape[1]}x{valid.shape[0]}, but {job.src} is {w}x{h}: a mask "
                             "has one pixel per pixel of the map")
        if not bool((valid & proj.valid_mask(job.size)).any()):
            raise UsageError(f"--mask {mask} has no valid pixel (> 0.5) inside the {job.kind} map's region "
                             f"of {job.src}")


def _read_mask(path: str) -> Tensor:
    """``(h, w)`` bool: the valid pixels of a mask image, where its first channel is > 0.5 (white)."""
    from torchenv import io

    return io.read_image(path)[0] > 0.5


def _source_projection(kind: str, args: argparse.Namespace | dict) -> Projection:
    from torchenv.core.projection import get_projection

    return CubeStrip() if kind == "cube" else (_ball(args, kind) or get_projection(kind))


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
    :class:`~torchenv._files.PlanError`) before any work: a size option that would be ignored, an input whose
    format its shape and name do not tell (without ``--from``), a shape that is not the ``--from`` format's,
    ``--ball-fov`` or ``--mask`` for an input they do not apply to, a mask of another size or without a valid
    pixel, an output that is an input (the mask included), two inputs with one output, an existing output
    without ``--overwrite``, an output directory inside the input directory, a ``--report`` file that is an
    input or output, a path that is not a regular file, a missing or read-only output directory. Writes
    nothing."""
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
    mask = getattr(args, "mask", None)
    files = OutputPlan(overwrite=args.overwrite or getattr(args, "resume", False))  # --resume replaces
    if mask is not None:  # checked as an input first: a FIFO or a directory must not be read below
        files.read(mask, "--mask")
        files.check()
    jobs = [_plan_one(src, out / (input_stem(src) + ext) if is_dir else out, args) for src in inputs]
    for job in jobs:
        _check_sizes(job, args)
    _check_format_options(jobs, args)
    if is_dir:
        check_dirs(args.input, out)
    resume = getattr(args, "resume", False)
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
        if resume and job.to is not None and job.out_size is not None:
            layout = _out_layout(job.dst, args) if job.to == "cube" else None
            if verify_map(job.dst, job.to, job.out_size, layout=layout) is None:
                plan.skipped.append(job.src)
                continue
        plan.tasks.append(_task(job, args, files.overwrite))
        plan.names.append(job.src)
    return plan


def _task(job: _Job, args: argparse.Namespace, overwrite: bool) -> dict:
    """The JSON-able task of one planned input (what :func:`convert_task` needs, and nothing of ``args``)."""
    return {"src": job.src, "dst": str(job.dst), "layout": args.layout, "out_layout": _out_layout(job.dst, args),
            "from": getattr(args, "from_fmt", None), "to": args.to, "height": args.height,
            "face_size": args.face_size, "size": getattr(args, "size", None), "mode": args.mode,
            "ball_fov": getattr(args, "ball_fov", None), "mask": getattr(args, "mask", None),
            "from_frame": getattr(args, "from_frame", None), "frame": getattr(args, "frame", None),
            "fix_nan": args.fix_nan, "overwrite": overwrite}


def _bake_default(proj: Projection, size: int, mode: str) -> Tensor:
    """The embedded environment straight into ``proj`` at ``size``: :func:`~torchenv.core.procedural.sky` at
    the texel centres (``"bilinear"``), or its solid-angle-weighted mean over each texel's
    :data:`~torchenv.core.projection.AREA_SUPERSAMPLING`-squared sub-texels (``"area"``), as
    :func:`~torchenv.core.projection.convert` weighs them; 0 outside the format's region."""
    from torchenv.core._checks import check_memory
    from torchenv.core.procedural import sky
    from torchenv.core.projection import AREA_SUPERSAMPLING

    n = 1 if mode == "bilinear" else AREA_SUPERSAMPLING
    h, w = proj.shape(size)
    check_memory(h * w * n * n * 8 * 16, f"the embedded environment as a {h} x {w} {proj.name!r} map")
    wt = proj.texel_solid_angle(n * size).float()
    vals = sky(proj.texel_dirs(n * size, torch.float32)).permute(2, 0, 1)  # (3, nh, nw)
    vals = torch.where(wt > 0, vals * wt, torch.zeros_like(vals)).reshape(3, h, n, w, n).sum((2, 4))
    den = wt.reshape(h, n, w, n).sum((1, 3))
    ok = den > 0
    return torch.where(ok, vals / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(vals))[None]


def _convert(env: Tensor, kind: str, to: str, size: int, task: dict, mask: Tensor | None) -> Tensor:
    """One map from ``kind`` to ``to`` at ``size`` (checked by the plan: never a resize into its own format)."""
    from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
    from torchenv.core.projection import convert, get_projection

    mode = task["mode"]
    src_p = _source_projection(kind, task)
    if kind == to and src_p.name == kind:  # the same format at the same size: a copy (a cube's relayout)
        return env
    if kind == "cube" and to == "equirect":
        return cube_to_equirect(env, size, mode)
    if kind == "equirect" and to == "cube":
        return equirect_to_cube(env, size, mode)
    dst_p = CubeStrip() if to == "cube" else get_projection(to)
    out = convert(to_strip(env) if kind == "cube" else env, src_p, dst_p, size, mode, mask=mask)
    return to_cube(out) if to == "cube" else out


def convert_task(task: dict) -> dict:
    """Convert one input of ``torchenv convert`` (a task of :func:`plan_convert`): the job's pure per-file function.

    Reads ``task['src']`` and writes its outputs atomically (all or nothing), so that running it again, as Ray
    does for a task whose worker died, finds either no output or a complete one. Returns ``{'message': ...}``.
    """
    from torchenv import io

    height, face_size, size_opt = task["height"], task["face_size"], task.get("size")
    dst, src = task["dst"], task["src"]
    mask, label = None, None
    if src == DEFAULT_ENV:
        kind, size = "cube", face_size or DEFAULT_FACE
        to = task["to"] or "equirect"
        out_size = height or face_size or size_opt or default_size(kind, size, to)
        if to in _NATIVE:
            kind, env = io.load_env(src, face_size=face_size or DEFAULT_FACE)
        else:
            from torchenv.core.projection import get_projection

            env, kind = _bake_default(get_projection(to), out_size, task["mode"]), to
            label = "embedded"
    else:
        kind, size = io.peek_map(src, fmt=task.get("from"), layout=task["layout"])
        to = task["to"] or _default_to(kind)
        out_size = height or face_size or size_opt or default_size(kind, size, to)
        valid = None
        if kind not in _NATIVE:
            proj = _source_projection(kind, task)
            valid = proj.valid_mask(size)
            if task.get("mask"):
                mask = _read_mask(task["mask"])
                valid = valid & mask
        _, env = io.read_map(src, kind, layout=task["layout"], fix_nonfinite=task["fix_nan"], valid=valid)
    if task.get("from_frame"):  # another tool's map: into torchenv's frame in its own format, then converted
        from torchenv.core.frames import convert_frame

        env = convert_frame(env, task["from_frame"], "torchenv", kind)
    if kind == to and _ball(task, kind) is None and out_size != env.shape[-2]:  # planned from the header
        raise ValueError(f"the input is already {_a(kind)} map of another size (resizing is not a conversion)")
    out = _convert(env, kind, to, out_size, task, mask)
    if task.get("frame"):  # the output for another tool: turned in its own format, which that tool reads
        from torchenv.core.frames import convert_frame

        out = convert_frame(out, "torchenv", task["frame"], to)
    layout = task["out_layout"]
    io.write_map(dst, to, out, layout=layout, overwrite=task["overwrite"])
    shape = f"{out.shape[-1]}^2 ({layout})" if to == "cube" else f"{tuple(out.shape[-2:])}"
    return {"message": f"{label or kind} -> {to} {shape} -> {dst}"}


def cmd_convert(args: argparse.Namespace) -> int:
    from torchenv.app.jobs import run_planned

    return run_planned("convert", args, plan_convert, convert_task, "converted")


def _frame_names() -> tuple[str, ...]:
    from torchenv.core.frames import FRAME_NAMES

    return FRAME_NAMES


def add_parser(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("convert", help="convert environment maps between formats: equirect, cube maps, angular "
                       "light probes, mirror balls, octahedral, equal-area and dual-paraboloid maps")
    c.add_argument("input", help=f"an image, a cube-face pattern with {{face}}, a directory, or {DEFAULT_ENV}")
    c.add_argument("output", help="output file (a directory when the input is one)")
    c.add_argument("--to", choices=FORMATS, help="output format (default: cube for an equirect input, equirect "
                   "for any other)")
    c.add_argument(
        "--from", dest="from_fmt", choices=FORMATS, metavar="FORMAT",
        help="the input's format (one of %(choices)s); by default guessed: 2:1 is equirect (dual-paraboloid if "
        "the name has dp or paraboloid), the cube layouts' aspects are cube maps, and a square image is the "
        "format its name names (*_angular, *_probe: angular; *_ball, *_mirrorball: mirrorball; *_oct, "
        "*_octahedral: octahedral; *_equalarea, *_equal-area: equal-area), else refused",
    )
    size = c.add_mutually_exclusive_group()
    size.add_argument(
        "--height", type=int, metavar="H",
        help="height H of an equirect output (width 2H); default: the input's face size (from a cube map), or "
        "the texel count kept. Only for an equirect output: an equirect input is never resized (refused, exit "
        "2, unless H is its height)",
    )
    size.add_argument(
        "--face-size", type=int, metavar="S",
        help="face size of a cube output; default: the input's height (the embedded map is baked at this "
        f"size, default {DEFAULT_FACE}). Only for a cube output: a cube input is never resampled (cube -> "
        "equirect -> cube loses detail; refused, exit 2, unless S is its face size)",
    )
    size.add_argument(
        "--size", type=int, metavar="S",
        help="side S of an angular, mirrorball, octahedral or equal-area output (S x S), or of each half of a "
        "dual-paraboloid output (2S x S); default: the input's texel count kept. Never resizes a map of the "
        "same format",
    )
    c.add_argument(
        "--mode", choices=("bilinear", "area"), default="bilinear",
        help="bilinear (default: fast point sampling) or area (solid-angle box filter: right wherever "
        "the output is coarser than the input; its weights take seconds to build for large maps)",
    )
    c.add_argument(
        "--ball-fov", type=float, metavar="DEG",
        help="a mirror-ball input photographed by a perspective camera: the full angle DEG the ball subtends at "
        "the camera (2 asin(1/d), d the distance in ball radii), which is the image's field of view when the "
        "ball fills it (crop the photo to the ball's bounding square); without it the ball is orthographic (as "
        "a mirrorball output always is)",
    )
    c.add_argument(
        "--frame", choices=_frame_names(), metavar="TOOL",
        help="write the output for another tool's frame (one of %(choices)s): it renders in that tool what the "
        "map renders here, under the tool's usual axis conversion (docs/conventions.md, Other tools' frames); "
        "the tool must read the output's format",
    )
    c.add_argument(
        "--from-frame", choices=_frame_names(), metavar="TOOL",
        help="the input is a map made for another tool (one of %(choices)s): turned into torchenv's frame first",
    )
    c.add_argument(
        "--mask", metavar="FILE",
        help="valid pixels of an angular, mirrorball, octahedral, equal-area or dual-paraboloid input (the "
        "photographer, a stand left out): an image of the input's size, valid where its first channel is > 0.5",
    )
    c.add_argument("--layout", help="input layout when the aspect ratio or the name cannot tell "
                   "(equirect, hcross, vcross, strip-h, strip-v, 3x2, faces)")
    c.add_argument("--out-layout", help="output cube layout (default hcross, or faces for a {face} pattern)")
    c.add_argument("--ext", help="output extension for directory inputs (default .exr)")
    add_output_options(c)
    add_fix_nan(c)
    add_engine_options(c)
    c.set_defaults(func=cmd_convert)
