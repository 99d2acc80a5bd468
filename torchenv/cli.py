"""Command line: ``torchenv convert``, ``torchenv demo``, ``torchenv shade``.

Exit status: 0 success, 1 when some inputs failed (the summary names them), 2 for bad usage.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

DEFAULT_ENV = "@default"  # the embedded procedural environment (torchenv.procedural)
_IMAGE_EXTS = {".exr", ".hdr", ".tif", ".tiff", ".png", ".jpg", ".jpeg"}


class UsageError(Exception):
    """A bad command line: reported with exit status 2."""


def _load_env(path: str, layout: str | None, face_size: int = 256):
    """``(kind, tensor)`` of an environment file, or of the embedded default (a cube map)."""
    from . import io
    from .procedural import default_cube_map

    if path == DEFAULT_ENV:
        return "cube", default_cube_map(face_size)
    return io.read_env(path, layout=None if layout in (None, "equirect") else layout)


def _convert_one(src: str, dst: Path, args: argparse.Namespace) -> str:
    from . import io
    from .conversion import cube_to_equirect, equirect_to_cube

    if src != DEFAULT_ENV and dst.exists() and Path(src).exists() and os.path.samefile(src, dst):
        raise ValueError(f"output {dst} is the input: refusing to overwrite an input")
    kind, env = _load_env(src, args.layout)
    to = args.to or ("cube" if kind == "equirect" else "equirect")
    if to == "equirect":
        if kind == "cube":
            env = cube_to_equirect(env, args.height or env.shape[-1], args.mode)
        elif args.height and args.height != env.shape[-2]:
            raise ValueError(
                "the input is already an equirect map (resizing is not a conversion): use --to cube"
            )
        io.write_equirect(dst, env, overwrite=args.overwrite)
        return f"{kind} -> equirect {tuple(env.shape[-2:])}"
    if kind == "equirect":
        env = equirect_to_cube(env, args.face_size or env.shape[-2], args.mode)
    layout = args.out_layout or ("faces" if "{face}" in str(dst) else "hcross")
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

    inputs = _inputs(args.input)
    out = Path(args.output)
    many = len(inputs) > 1 or Path(args.input).is_dir()
    if many:
        if out.exists() and not out.is_dir():
            raise UsageError(f"input {args.input} is a directory, so the output must be one: {out} is a file")
        out.mkdir(parents=True, exist_ok=True)
    ext = args.ext or ".exr"
    failed: list[tuple[str, str]] = []
    for src in tqdm(inputs, desc="convert", unit="map", disable=not many or args.quiet):
        dst = out / (Path(src).stem + ext) if many else out
        try:
            what = _convert_one(src, dst, args)
            if not args.quiet:
                tqdm.write(f"{src}: {what} -> {dst}")
        except UsageError:
            raise
        except (OSError, ValueError, TypeError, FileExistsError) as e:
            failed.append((src, str(e)))
            tqdm.write(f"error: {src}: {e}", file=sys.stderr)
    if many or failed:
        print(
            f"converted {len(inputs) - len(failed)} of {len(inputs)}"
            + ("; failed: " + ", ".join(s for s, _ in failed) if failed else ""),
            file=sys.stderr if failed else sys.stdout,
        )
    return 1 if failed else 0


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
    size.add_argument("--height", type=int, help="equirect output height H (width 2H); default: face size")
    size.add_argument("--face-size", type=int, help="cube output face size; default: equirect height")
    c.add_argument(
        "--mode",
        choices=("bilinear", "area"),
        default="bilinear",
        help="bilinear (default: fast point sampling) or area (solid-angle box filter: right wherever "
        "the output is coarser than the input; its weights take seconds to build for large maps)",
    )
    c.add_argument(
        "--layout",
        help="input cube layout when the aspect ratio cannot tell "
        "(hcross, vcross, strip-h, strip-v, 3x2, faces)",
    )
    c.add_argument("--out-layout", help="output cube layout (default hcross, or faces for a {face} pattern)")
    c.add_argument("--ext", help="output extension for directory inputs (default .exr)")
    c.add_argument("--overwrite", action="store_true", help="replace existing outputs (never an input)")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_convert)

    try:
        from .demo import add_demo_commands
    except ImportError:  # the demo is optional for the converter
        pass
    else:
        add_demo_commands(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("height", "face_size", "size", "views"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    try:
        return args.func(args)
    except UsageError as e:
        print(f"torchenv {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError, TypeError) as e:
        print(f"torchenv {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
