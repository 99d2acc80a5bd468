"""Bake the image-based lighting of one environment into files: SH coefficients, prefiltered specular levels and
the split-sum table.

:func:`bake` writes, into ``out_dir``:

* ``sh.json``: the SH coefficients of the map's radiance (:func:`~torchenv.light.sh.sh_project`) and of its
  diffuse irradiance (:func:`~torchenv.light.irradiance.irradiance_sh`, ``E = sh_eval(irradiance, n)``), one list
  of ``(order + 1)**2`` values per channel, with the basis named (real orthonormal, polar axis +Y, index
  ``l*l + l + m``, no Condon-Shortley phase: ``docs/conventions.md``), the order, the window and the map size;
* ``specular_r{r}.exr`` per roughness ``r`` (``{r}`` as Python's ``format(r, "g")``: ``specular_r0.exr``,
  ``specular_r0.2.exr``, ... ``specular_r1.exr``): the GGX prefiltered level
  (:func:`~torchenv.light.specular.specular_prefilter`), each at the resolution its lobe needs, float EXR;
* ``brdf_lut.exr``: :func:`~torchenv.light.brdf.brdf_lut` as a 3-channel float EXR (R = A, G = B, blue 0; rows
  roughness, columns n.v, texel centres).

Every file is written atomically by :mod:`torchenv.io` (a hidden temporary file moved into place): the EXRs as
one all-or-nothing set, then ``sh.json``. Without ``overwrite`` an existing target is refused before anything is
computed (:class:`FileExistsError`); of two bakes into one new directory at once, one wins each file set.
Read back with :func:`load_bake`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the command line imports this module to declare its options: torch loads only to bake
    from torch import Tensor

    from torchenv.light.specular import PrefilteredSpecular

__all__ = ["bake", "bake_paths", "load_bake", "SH_BASIS"]

SH_BASIS = "real orthonormal SH, polar axis +Y, azimuth atan2(z, x), index l*l+l+m, no Condon-Shortley phase"


def bake_paths(out_dir: str | os.PathLike, roughness: Sequence[float] | None = None) -> dict[str, Path]:
    """The files :func:`bake` writes: ``{"sh": ..., "brdf_lut": ..., "specular_r{r}": ...}`` (paths in order);
    ``roughness`` by default :data:`torchenv.light.specular.DEFAULT_ROUGHNESS`."""
    from torchenv.light.specular import DEFAULT_ROUGHNESS, check_roughness_values

    out = Path(out_dir)
    paths = {"sh": out / "sh.json"}
    for r in check_roughness_values(DEFAULT_ROUGHNESS if roughness is None else roughness):
        paths[f"specular_r{r:g}"] = out / f"specular_r{r:g}.exr"
    paths["brdf_lut"] = out / "brdf_lut.exr"
    return paths


def _as_map(env: object) -> Tensor:
    """A single equirect map ``(1, C, H, 2H)`` (a cube map is converted at height ``S``)."""
    from torchenv.core._checks import check_float

    env = check_float(env, "env")
    if env.dim() == 3:
        env = env.unsqueeze(0)
    if env.dim() == 5:
        from torchenv.core.conversion import cube_to_equirect

        if env.shape[0] != 1:
            raise ValueError(f"bake takes one environment, got a batch of {env.shape[0]} cube maps")
        env = cube_to_equirect(env, env.shape[-1])
    if env.dim() != 4 or env.shape[0] != 1 or env.shape[-1] != 2 * env.shape[-2] or env.shape[-2] < 1:
        raise ValueError(f"env must be one equirect map (1, C, H, 2H) or (C, H, 2H), or a cube map (1, 6, C, S, S), "
                         f"got shape {tuple(env.shape)}")
    return env


def bake(
    env: Tensor,
    out_dir: str | os.PathLike,
    *,
    order: int = 2,
    roughness: Sequence[float] | None = None,
    lut_size: int = 64,
    window: str | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Bake the lighting of ``env`` into ``out_dir`` (module docstring: the files); returns their paths.

    Args:
        env: one finite environment: equirect ``(1, C, H, 2H)`` / ``(C, H, 2H)``, or a cube map ``(1, 6, C, S, S)``
            (converted to equirect at height ``S``).
        out_dir: directory (created if missing).
        order: SH order (>= 0) of ``sh.json``.
        roughness: the stored roughness values (strictly increasing, in ``[0, 1]``).
        lut_size: texels per side of the split-sum table.
        window: SH window of the irradiance (``None``, ``"hanning"``, ``"lanczos"``).
        progress: show a tqdm progress bar (on stderr).
        overwrite: replace existing files; otherwise an existing target raises :class:`FileExistsError` before
            any work.

    Returns:
        ``{"sh": Path, "specular_r0": Path, ..., "brdf_lut": Path}`` (:func:`bake_paths`).

    Raises:
        FileExistsError: a target exists and ``overwrite`` is False. NonFiniteError: NaN/inf texels.
        ValueError: bad shapes or settings.

    Example:
        >>> import tempfile, torch
        >>> paths = bake(torch.rand(1, 3, 16, 32), tempfile.mkdtemp(), roughness=(0.0, 1.0), lut_size=8,
        ...              progress=False)
        >>> sorted(p.name for p in paths.values())
        ['brdf_lut.exr', 'sh.json', 'specular_r0.exr', 'specular_r1.exr']
    """
    import torch
    from tqdm import tqdm

    from torchenv import io as tio
    from torchenv.light.brdf import brdf_lut, check_lut_size
    from torchenv.light.irradiance import WINDOWS, irradiance_sh
    from torchenv.light.sh import check_order, sh_project
    from torchenv.light.specular import DEFAULT_ROUGHNESS, check_roughness_values, specular_prefilter

    order = check_order(order)
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}, got {window!r}")
    rough = check_roughness_values(DEFAULT_ROUGHNESS if roughness is None else roughness)
    check_lut_size(lut_size)
    equi = _as_map(env)
    paths = bake_paths(out_dir, rough)
    if not overwrite:
        for p in paths.values():
            if os.path.lexists(p):
                raise FileExistsError(f"{p} exists; pass overwrite=True to replace it")
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), tqdm(total=4, desc="bake", unit="step", disable=not progress) as bar:
        bar.set_postfix_str("SH")
        radiance = sh_project(equi, order)[0].double()
        irradiance = irradiance_sh(equi, order, window)[0].double()
        bar.update()
        bar.set_postfix_str(f"specular ({len(rough)} levels)")
        spec = specular_prefilter(equi, rough)
        bar.update()
        bar.set_postfix_str("BRDF table")
        lut = brdf_lut(lut_size)
        bar.update()
        bar.set_postfix_str("write")
        items = [(paths[f"specular_r{r:g}"], level[0].float()) for r, level in zip(rough, spec.levels, strict=True)]
        items.append((paths["brdf_lut"], torch.cat([lut, torch.zeros_like(lut[:1])])))
        tio.write_images(items, overwrite=overwrite, dtype="float")
        tio.write_json(paths["sh"], {
            "basis": SH_BASIS, "order": order, "window": window, "channels": int(equi.shape[1]),
            "map_size": [int(equi.shape[-2]), int(equi.shape[-1])],
            "radiance": radiance.tolist(), "irradiance": irradiance.tolist(),
            "roughness": list(rough), "specular_files": [paths[f"specular_r{r:g}"].name for r in rough],
            "brdf_lut_file": paths["brdf_lut"].name, "brdf_lut_channels": ["A", "B", "zero"],
        }, overwrite=overwrite)
        bar.update()
    return paths


def load_bake(out_dir: str | os.PathLike) -> tuple[Tensor, PrefilteredSpecular, Tensor]:
    """Read a bake back: ``(irradiance (1, C, K) float32, PrefilteredSpecular, lut (2, S, S))``, ready for
    :class:`torchenv.render.shading.ImageLighting`."""
    import torch

    from torchenv import io as tio
    from torchenv.light.specular import PrefilteredSpecular

    out = Path(out_dir)
    meta = json.loads((out / "sh.json").read_text(encoding="utf-8"))
    irr = torch.tensor(meta["irradiance"], dtype=torch.float32).unsqueeze(0)
    levels = tuple(tio.read_image(out / f)[None] for f in meta["specular_files"])
    lut = tio.read_image(out / meta["brdf_lut_file"])[:2]
    return irr, PrefilteredSpecular(tuple(meta["roughness"]), levels), lut


# --------------------------------------------------------------------------------------------- the command


def bake_task(task: dict) -> dict:
    """Bake one input of ``torchenv bake`` (a task of :func:`plan_bake`): the job's pure per-file function.

    :func:`bake` writes the EXRs as one all-or-nothing set and ``sh.json`` last, so a rerun (Ray retrying a task
    whose worker died) finds either no ``sh.json`` or a complete bake.
    """
    from torchenv import io as tio

    _, env = tio.load_env(task["src"], layout=task["layout"], face_size=task["face_size"],
                          fix_nonfinite=task["fix_nan"])
    paths = bake(env, task["dst"], order=task["order"], roughness=task["roughness"], lut_size=task["lut_size"],
                 window=task["window"], progress=task["progress"], overwrite=task["overwrite"])
    return {"message": f"{len(paths)} files -> {task['dst']}"}


def _complete(paths: dict[str, Path], rough: Sequence[float], lut_size: int) -> bool:
    """Whether a bake is complete (for ``--resume``): ``sh.json`` (written last) parses and names these levels,
    and every EXR verifies (:func:`torchenv.io.verify_image`; the table at its planned size)."""
    from torchenv import io as tio

    try:
        meta = json.loads(Path(paths["sh"]).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(meta, dict) or meta.get("roughness") != list(rough):
        return False
    for key, p in paths.items():
        if key == "sh":
            continue
        size = (lut_size, lut_size) if key == "brdf_lut" else None
        if tio.verify_image(p, size) is not None:
            return False
    return True


def _check_memory(src: str, first_file: str, layout: str | None, roughness: Sequence[float]) -> None:
    """Refuse, before any work, a map whose specular prefilter cannot get its memory (from its header: the
    prefilter runs on the equirect map, a cube map's at height S). An unreadable header fails its input alone."""
    from torchenv import io as tio
    from torchenv.app.options import UsageError
    from torchenv.light.specular import check_prefilter_size

    try:
        kind, size = tio.peek_env(src, layout=layout)
        channels = tio.image_shape(first_file)[0]
    except (OSError, ValueError):
        return
    try:
        check_prefilter_size((1, channels, size, 2 * size), roughness=roughness)
    except ValueError as e:
        raise UsageError(f"{src}: {e}") from None


def plan_bake(args):
    """Plan ``torchenv bake``: one output directory per input (``OUT_DIR/<stem>/`` for a directory of inputs),
    every file planned (:class:`torchenv._files.OutputPlan`) before any work.

    Refused before any work (:class:`~torchenv.app.options.UsageError`): bad settings (an order, roughness or
    table size out of range, or one that would need more memory than there is), an output that is an input, two
    inputs with one output directory, an output directory inside the input directory, existing outputs without
    ``--overwrite`` (``--resume`` skips complete bakes), a ``--report`` that is an input or an output."""
    from torchenv import io as tio
    from torchenv._files import OutputPlan
    from torchenv.app.convert import DEFAULT_FACE, check_dirs, input_stem, job_inputs
    from torchenv.app.jobs import JobPlan
    from torchenv.app.options import UsageError
    from torchenv.light.brdf import check_lut_size
    from torchenv.light.sh import check_order
    from torchenv.light.specular import check_roughness_values

    if args.order < 0:
        raise UsageError(f"--order must be >= 0, got {args.order}")
    from torchenv.light.specular import DEFAULT_ROUGHNESS

    given = DEFAULT_ROUGHNESS if args.roughness is None else args.roughness
    for opt, check, value in (("--order", check_order, args.order), ("--roughness", check_roughness_values,
                              given), ("--lut-size", check_lut_size, args.lut_size)):
        try:
            check(value)
        except ValueError as e:
            raise UsageError(f"{opt}: {e}") from None
    order, roughness = args.order, check_roughness_values(given)
    inputs = job_inputs(args.input)
    out = Path(args.output)
    many = Path(args.input).is_dir()
    if many:
        check_dirs(args.input, out)
    resume = getattr(args, "resume", False)
    files = OutputPlan(overwrite=args.overwrite or resume)
    files.directory(out)
    dests = []
    for src in inputs:
        dst = out / input_stem(src) if many else out
        files.directory(dst)
        if src != tio.DEFAULT_ENV:
            reads = tio.env_files(src, layout=args.layout)
            for f in reads:
                if not many or os.path.lexists(f):
                    files.read(f, src)
            _check_memory(src, reads[0], args.layout, roughness)
        paths = bake_paths(dst, roughness)
        for f in paths.values():
            files.write(f, src)
        dests.append((src, dst, paths))
    if getattr(args, "report", None):
        files.write(args.report, "--report", overwrite=True)
    files.check()
    plan = JobPlan([], [], [], files, many)
    for src, dst, paths in dests:
        if resume and _complete(paths, roughness, args.lut_size):
            plan.skipped.append(src)
            continue
        plan.tasks.append({"src": src, "dst": str(dst), "layout": args.layout, "face_size": DEFAULT_FACE,
                           "fix_nan": args.fix_nan, "order": order, "roughness": list(roughness),
                           "lut_size": args.lut_size, "window": args.window, "overwrite": files.overwrite,
                           "progress": not many and not args.quiet and args.engine == "local"})
        plan.names.append(src)
    return plan


def cmd_bake(args) -> int:
    from torchenv.app.jobs import run_planned

    return run_planned("bake", args, plan_bake, bake_task, "baked")


def add_parser(sub) -> None:
    from torchenv.app.options import add_engine_options, add_fix_nan, add_output_options

    b = sub.add_parser("bake", help="bake the image-based lighting of environment maps: SH coefficients (JSON), "
                                     "GGX prefiltered specular levels (EXR), the split-sum BRDF table (EXR)")
    b.add_argument("input", help="an environment map (equirect or cube), a directory of them, or @default")
    b.add_argument("output", help="output directory (one subdirectory per input when the input is a directory)")
    b.add_argument("--order", type=int, default=2, help="SH order of sh.json (default 2)")
    b.add_argument("--roughness", type=float, nargs="+", metavar="R",
                   help="stored roughness levels, increasing in [0, 1] (default: the library's "
                   "DEFAULT_ROUGHNESS, 15 levels even in log(r^2 + 0.01), between which any roughness is as "
                   "accurate as a stored one when blended in that variable; sh.json lists them)")
    b.add_argument("--lut-size", type=int, default=64, help="texels per side of the BRDF table (default 64)")
    b.add_argument("--window", choices=("hanning", "lanczos"), help="SH window of the irradiance (default none)")
    b.add_argument("--layout", help="input layout when the aspect ratio or the name cannot tell")
    add_output_options(b)
    add_fix_nan(b)
    add_engine_options(b)
    b.set_defaults(func=cmd_bake)
