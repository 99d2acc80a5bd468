"""``torchenv shade``: shade a saved G-buffer (normals and a mask, as the demo writes them) with an environment.

May import: the library, :mod:`torchenv.io`, :mod:`torchenv.app.demo` (its camera and environment).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
from torch import Tensor

from torchenv._files import OutputPlan
from torchenv.app.demo import DEFAULT_ENV_SIZE, ORBIT, add_env_options, demo_camera, load_environment
from torchenv.core._checks import check_size
from torchenv.render.shading import DeferredShading
from torchenv.render.tonemap import tonemap

__all__ = ["shade_files", "plan_shade", "add_parser"]


def check_exposure(exposure: object) -> float:
    """A positive finite exposure (a NaN one would tone-map every pixel to black)."""
    if isinstance(exposure, bool) or not isinstance(exposure, (int, float)) or not (
            math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure must be a positive finite number, got {exposure!r}")
    return float(exposure)


def plan_shade(normals: str, mask: str, out: str, env: str | None, layout: str | None,
               overwrite: bool) -> OutputPlan:
    """The files of ``torchenv shade``, checked before any work (:class:`torchenv._files.OutputPlan`)."""
    from torchenv import io

    plan = OutputPlan(overwrite=overwrite)
    plan.read(normals, "--normals")
    plan.read(mask, "--mask")
    if env is not None and env != io.DEFAULT_ENV:
        for f in io.env_files(env, layout=layout):
            plan.read(f, "--env")
    plan.write(out, "--out")
    plan.check()
    return plan


def _read_normals(path: str) -> Tensor:
    from torchenv import io

    img = io.read_image(path)
    if img.shape[0] < 3:
        raise ValueError(f"normals {path!r} must have 3 channels (x, y, z), got {img.shape[0]}")
    n = img[:3]
    if Path(path).suffix.lower() in (".png", ".jpg", ".jpeg"):
        n = n * 2 - 1  # 8/16-bit normal maps store (n + 1) / 2
    return n


def shade_files(
    normals: str,
    mask: str,
    out: str,
    env: str | None = None,
    env_size: int = DEFAULT_ENV_SIZE,
    layout: str | None = None,
    eye=None,
    target=(0.0, 0.0, 0.0),
    up=(0.0, 1.0, 0.0),
    fov: float = ORBIT["fov_y_deg"],
    overwrite: bool = False,
    exposure: float = 1.0,
    fix_nonfinite: bool = False,
    **options,
) -> Tensor:
    """Shade a saved G-buffer (``torchenv shade``) and write the image; returns it ``(1, 3, h, w)``.

    The camera is a pinhole ``Camera.look_at(eye, target, up, fov)`` with square pixels; the default ``eye`` is
    the demo's view 0, so the demo's ``gbuffer/`` files reproduce its frame. ``.exr``/``.tif``/``.hdr`` outputs
    are linear; ``.png``/``.jpg`` are tone-mapped (:func:`tonemap`) and sRGB-encoded.

    The environment is checked for NaN/inf once (``fix_nonfinite`` as in :func:`load_environment`). The normals
    and the mask need no check: the shading gives a zero or non-finite normal ``R = V`` and takes a non-finite
    mask value as 0, so neither can make a non-finite pixel.

    Every file is planned first (:func:`plan_shade`): an output that is an input (the normals, the mask, the
    environment), an existing output without ``overwrite``, a missing or read-only output directory, or a path
    that is not a regular file is refused before any work.

    Raises:
        PlanError: a refused plan (above). ValueError: normals and mask of different sizes (the message names
        both), bad options (an exposure that is not a positive finite number, among them).
        NonFiniteError: an environment file with NaN/inf texels, unless ``fix_nonfinite``.
    """
    from torchenv import io
    from torchenv.render.raster import Camera

    check_size(env_size, "env_size")
    check_exposure(exposure)
    plan_shade(normals, mask, out, env, layout, overwrite)
    n = _read_normals(normals)
    mk = io.read_image(mask)[:1]
    if n.shape[-2:] != mk.shape[-2:]:
        raise ValueError(f"normals {normals!r} are {tuple(n.shape[-2:])} (h, w) but the mask {mask!r} is "
                         f"{tuple(mk.shape[-2:])}: the G-buffer sizes disagree")
    h, w = n.shape[-2:]
    if eye is None:
        eye = demo_camera(1).eye[0].tolist()
    cam = Camera.look_at(eye, target, up, fov, aspect=w / h)
    shading_env = load_environment(env, env_size, layout, fix_nonfinite=fix_nonfinite)
    with torch.no_grad():
        img = DeferredShading(shading_env, **options)(n[None], mk[None], cam.rays(h, w))
    ext = Path(out).suffix.lower()
    if ext in (".png", ".jpg", ".jpeg"):
        io.write_image(out, tonemap(img[0], exposure), srgb=True, overwrite=overwrite)
    else:
        io.write_image(out, img[0], overwrite=overwrite)
    return img



def cmd_shade(args: argparse.Namespace) -> int:
    from torchenv.app.options import UsageError

    try:
        check_exposure(args.exposure)
    except ValueError as e:
        raise UsageError(f"--exposure: {e}") from None
    try:
        for name in ("eye", "target", "up"):
            v = getattr(args, name)
            if v is not None and not all(map(math.isfinite, v)):
                raise ValueError(f"--{name} must be three finite numbers, got {' '.join(map(str, v))}")
        for name in ("fov", "bias"):
            if not math.isfinite(getattr(args, name)):
                raise ValueError(f"--{name} must be a finite number, got {getattr(args, name)}")
    except ValueError as e:
        raise UsageError(str(e)) from None
    shade_files(args.normals, args.mask, args.out, args.env, args.env_size, args.layout, args.eye,
                args.target, args.up, args.fov, args.overwrite, args.exposure, args.fix_nan, source=args.source,
                lod=args.lod, bias=args.bias, lookup=args.lookup, fresnel=args.fresnel)
    if not args.quiet:
        print(f"wrote {args.out}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    from torchenv.app.options import add_fix_nan, add_output_options
    from torchenv.render.shading import LODS, LOOKUPS, SOURCES

    s = sub.add_parser("shade", help="shade a saved G-buffer (normals + mask) with an environment map")
    s.add_argument("--normals", required=True, help="world-space normals (EXR: raw; PNG: (n + 1) / 2)")
    s.add_argument("--mask", required=True, help="coverage image (first channel, > 0.5 is inside)")
    s.add_argument("--out", required=True, help="output image (.exr linear, .png tone-mapped); its directory "
                   "must exist")
    s.add_argument("--eye", type=float, nargs=3, help="camera position (default: the demo's view 0)")
    s.add_argument("--target", type=float, nargs=3, default=(0.0, 0.0, 0.0), help="look-at point (default 0 0 0)")
    s.add_argument("--up", type=float, nargs=3, default=(0.0, 1.0, 0.0), help="up vector (default 0 1 0)")
    s.add_argument("--fov", type=float, default=ORBIT["fov_y_deg"], help="vertical field of view in degrees")
    s.add_argument("--source", choices=SOURCES, default="radial")
    s.add_argument("--lod", choices=LODS, default="none")
    s.add_argument("--bias", type=float, default=0.0)
    s.add_argument("--lookup", choices=LOOKUPS, default="ours")
    s.add_argument("--fresnel", action="store_true")
    s.add_argument("--exposure", type=float, default=1.0,
                   help="exposure before tone mapping (PNG outputs; a positive finite number)")
    add_env_options(s)
    add_output_options(s)
    add_fix_nan(s)
    s.set_defaults(func=cmd_shade)
