"""``torchenv demo``: the deferred-shading demo, the main job of the application.

``torchenv demo`` bakes the embedded procedural cube map (6 x 1024^2), converts it to a 2048 x 1024 equirect map
at start-up as the original demo does, builds the pyramids once (pole-aware equirect, box equirect for the
textbook lookup, cube mip chain), rasterizes the horse from ``--views`` orbit views and shades every view in
each mode of :data:`DEMO_MODES`: cube vs equirect (the mode ``radial``, named after ``source="radial"``); a
constant level (no LOD), per-pixel and per-object LOD at mip biases 0, 2, 4 on the flat-shaded horse; the Orange
Book's lookup vs ours; Fresnel over a base colour; image-based PBR (split-sum: SH irradiance, GGX-prefiltered
specular, the BRDF table) of a gold horse at roughness 0, 0.25, 0.5, 0.75 and 1 and of a plastic one, whose view 0
is also rendered by brute-force Monte-Carlo with the environment's importance sampler. It writes

* ``frames/v{k}_{mode}.exr`` (linear) and ``.png`` (ACES tone-mapped, sRGB) for every view and mode;
* ``frames/v0_plastic_monte_carlo.exr`` / ``.png``: the Monte-Carlo reference of view 0's plastic frame;
* ``gbuffer/v0_normal.exr`` and ``gbuffer/v0_mask.png`` (view 0, for ``torchenv shade``);
* ``contact_sheet.png``: the modes of view 0 side by side with labels, level-of-detail maps and all views;
* ``summary.json``: timings, PSNRs between modes, the per-object levels, and the ``shade`` command of view 0.

Every output is planned before any work (:class:`torchenv._files.OutputPlan`): existing outputs are refused
(nothing is written) unless ``--overwrite``, and an output that is an input (``--env``, ``--mesh``) always is;
each file is published atomically.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from torchenv._files import OutputPlan
from torchenv.core._checks import check_size
from torchenv.core.metrics import psnr
from torchenv.render.raster import Camera, GBuffer, orbit_cameras
from torchenv.render.shading import DeferredShading, ShadingEnvironment, reflection_lod
from torchenv.render.tonemap import tonemap

__all__ = [
    "DEMO_MODES",
    "DemoMode",
    "ORBIT",
    "DEFAULT_ENV_SIZE",
    "demo_camera",
    "load_environment",
    "run_demo",
    "add_parser",
]

DEFAULT_OUT = "out/demo"
DEFAULT_SIZE = 256
DEFAULT_VIEWS = 4
DEFAULT_ENV_SIZE = 1024  # cube face size; the equirect map is (S, 2S)
BIASES = (0, 2, 4)
# Orbit: the mesh is normalised to the unit ball, which spans ~95% of the frame height from here.
ORBIT = dict(radius=2.9, elevation_deg=15.0, azimuth_deg=-60.0, fov_y_deg=40.0)
FRESNEL = dict(fresnel=True, f0=0.08, base_color=(0.30, 0.06, 0.04))
# PBR materials: gold (a metal: its albedo is its F0) and a blue dielectric plastic (F0 = 0.04).
GOLD = (1.0, 0.766, 0.336)
PLASTIC = dict(albedo=(0.10, 0.25, 0.65), roughness=0.35, metallic=0.0)
ROUGHNESS_SWEEP = (0.0, 0.25, 0.5, 0.75, 1.0)
# The stored roughness levels of the demo's prefiltered specular: the sweep's values and the plastic's, so that
# no frame interpolates between levels.
PBR_LEVELS = tuple(sorted({*ROUGHNESS_SWEEP, PLASTIC["roughness"]}))
# The sampled specular beside the split-sum: gold at the sweep's middle roughness and the plastic, N samples each.
IMPORTANCE_SAMPLES = 32
IMPORTANCE_GOLD = 0.5
MONTE_CARLO = "plastic_monte_carlo"  # the frame's name
MONTE_CARLO_SAMPLES = 2048  # directions per frame: the difference is then the split-sum's, not the noise


@dataclass(frozen=True)
class DemoMode:
    """One rendering of the demo: ``DeferredShading`` options on the smooth or the flat-shaded horse."""

    name: str
    label: str
    flat: bool = False
    options: dict = field(default_factory=dict)
    material: dict | None = None  # albedo (per channel), roughness, metallic: PBR shading (split-sum)


DEMO_MODES: tuple[DemoMode, ...] = (
    DemoMode("radial", "radial map, no LOD", options=dict(source="radial")),
    DemoMode("cube", "cube map, no LOD", options=dict(source="cube")),
    DemoMode("orange_book", "Orange Book lookup\n(implicit derivative LOD)",
             options=dict(lookup="orange-book", lod="pixel")),
    DemoMode("ours", "ours: exact lookup,\nper-pixel LOD", options=dict(lod="pixel")),
    DemoMode("fresnel", "ours + Schlick Fresnel\nover a base colour", options=dict(lod="pixel", **FRESNEL)),
    *(DemoMode(f"flat_const_b{b}", f"flat: no LOD, level {b}", True, dict(lod="bias", bias=b)) for b in BIASES),
    *(DemoMode(f"flat_pixel_b{b}", f"flat: per-pixel LOD, bias {b}", True, dict(lod="pixel", bias=b))
      for b in BIASES),
    *(DemoMode(f"flat_object_b{b}", f"flat: per-object LOD, bias {b}", True, dict(lod="object", bias=b))
      for b in BIASES),
    *(DemoMode(f"gold_r{round(r * 100)}", f"gold, roughness {r:g}", material=dict(albedo=GOLD, roughness=r,
                                                                                metallic=1.0))
      for r in ROUGHNESS_SWEEP),
    DemoMode("plastic", f"plastic, roughness {PLASTIC['roughness']:g}\n(split-sum)", material=PLASTIC),
    DemoMode("gold_importance", f"gold, roughness {IMPORTANCE_GOLD:g}\n(importance, N = {IMPORTANCE_SAMPLES})",
             options=dict(specular="importance", samples=IMPORTANCE_SAMPLES),
             material=dict(albedo=GOLD, roughness=IMPORTANCE_GOLD, metallic=1.0)),
    DemoMode("plastic_importance", f"plastic, roughness {PLASTIC['roughness']:g}\n(importance, "
             f"N = {IMPORTANCE_SAMPLES})", options=dict(specular="importance", samples=IMPORTANCE_SAMPLES),
             material=PLASTIC),
)


# --------------------------------------------------------------------------------------------- pieces



def load_environment(path: str | None, env_size: int = DEFAULT_ENV_SIZE, layout: str | None = None,
                     progress: Callable[[str], None] | None = None, *,
                     fix_nonfinite: bool = False) -> ShadingEnvironment:
    """The demo's environment: the embedded one (``path`` None or ``'@default'``) or a file ``torchenv.io`` reads.

    The embedded cube map (face ``env_size``) is converted to an equirect map of height ``env_size`` now; a
    file's missing kind is converted when a mode needs it. Only 3 colour channels are used (1 or 2 channels: the
    first, as grey; 4: RGB without alpha). A file is checked for NaN/inf once, as it is read
    (:func:`torchenv.io.load_env`): one inf texel would otherwise spread through the pyramids into whole frames.
    The embedded map is finite by construction.

    Args:
        progress: called with the name of each stage as it starts: ``"bake cube map"`` and ``"cube -> radial"``
            for the embedded map, ``"read environment"`` for a file.
        fix_nonfinite: replace a file's NaN/inf texels by the mean of their finite neighbours (a
            :class:`~torchenv.io.FixedNonFiniteWarning` says how many) instead of refusing it.

    Raises:
        NonFiniteError: a file with NaN/inf texels (the message names it and the counts), unless
            ``fix_nonfinite``.
        ValueError: a file in a layout that cannot be told (the message lists the accepted aspects).
    """
    from torchenv import io

    step = progress or (lambda what: None)
    path = io.DEFAULT_ENV if path is None else path
    embedded = path == io.DEFAULT_ENV
    step("bake cube map" if embedded else "read environment")
    kind, env = io.load_env(path, layout=layout, face_size=env_size, fix_nonfinite=fix_nonfinite)
    if embedded:
        from torchenv.core.conversion import cube_to_equirect

        step("cube -> radial")
        return ShadingEnvironment(equirect=cube_to_equirect(env, env_size), cube=env)
    env = _three_channels(env)
    return ShadingEnvironment(equirect=env) if kind == "equirect" else ShadingEnvironment(cube=env)


def _three_channels(env: Tensor) -> Tensor:
    """RGB of a map ``(..., C, h, w)``: its first 3 channels, or its first one as grey when ``C < 3``."""
    ch = -3
    if env.shape[ch] >= 3:
        return env.narrow(ch, 0, 3).contiguous()
    return env.narrow(ch, 0, 1).expand(*env.shape[:ch], 3, *env.shape[ch + 1:]).contiguous()


def demo_camera(views: int) -> Camera:
    """The demo's ``views`` orbit cameras (:data:`ORBIT`, square images): view ``m`` at azimuth
    ``-60 + 360 m / views`` degrees from +Z (the horse's front) toward +X.

    View 0 is the same for any number of views: the horse's left flank from the front, 15 degrees up, where its
    reflections cross the Orange Book's seam (the -X half-plane).
    """
    return orbit_cameras(views, ORBIT["radius"], ORBIT["elevation_deg"], fov_y_deg=ORBIT["fov_y_deg"],
                         azimuth_deg=ORBIT["azimuth_deg"])


def _load_mesh(path: str | None):
    from torchenv.render.mesh import default_horse, load_mesh, normalize_mesh

    return normalize_mesh(default_horse() if path is None else load_mesh(path))


def _outputs(out: Path, views: int) -> dict[str, Path]:
    files = {f"v{k}_{m.name}.{e}": out / "frames" / f"v{k}_{m.name}.{e}"
             for k in range(views) for m in DEMO_MODES for e in ("exr", "png")}
    files.update({"normal": out / "gbuffer" / "v0_normal.exr", "mask": out / "gbuffer" / "v0_mask.png",
                  "sheet": out / "contact_sheet.png", "summary": out / "summary.json"})
    files.update({f"v0_{MONTE_CARLO}.{e}": out / "frames" / f"v0_{MONTE_CARLO}.{e}" for e in ("exr", "png")})
    return files


def _db(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1f} dB"


class _Progress:
    """The demo's progress bar and its stage timings: seconds (to the ms) from the last lap, summed per name."""

    ENV_STAGES = 2  # the bar counts two environment stages; a file has one

    def __init__(self, steps: int, quiet: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=steps, desc="demo", unit="step", disable=quiet, leave=not quiet)
        self.times: dict[str, float] = {}
        self.t = time.perf_counter()

    def start(self, what: str) -> None:
        self.bar.set_postfix_str(what)

    def lap(self, name: str) -> None:
        t = time.perf_counter()
        self.times[name] = round(self.times.get(name, 0.0) + t - self.t, 3)
        self.bar.update(1)
        self.t = t


# --------------------------------------------------------------------------------------------- demo


def run_demo(
    out: str | os.PathLike = DEFAULT_OUT,
    size: int = DEFAULT_SIZE,
    views: int = DEFAULT_VIEWS,
    env: str | None = None,
    mesh: str | None = None,
    env_size: int = DEFAULT_ENV_SIZE,
    layout: str | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    fix_nonfinite: bool = False,
) -> dict:
    """Render the demo (module docstring) into ``out``; returns the summary written to ``summary.json``.

    ``fix_nonfinite`` is that of :func:`load_environment`.

    Raises:
        PlanError: an output exists and ``overwrite`` is False, an output is an input, or another refusal of
            :class:`torchenv._files.OutputPlan` (all checked before any work).
        NonFiniteError: ``env`` has NaN/inf texels and ``fix_nonfinite`` is False (before any rendering).
        ValueError, OSError: a mesh or environment that does not load.
    """
    t_start = time.perf_counter()
    for name, v in (("size", size), ("views", views), ("env_size", env_size)):
        check_size(v, name)
    out = Path(out)
    files = _outputs(out, views)
    plan = plan_demo(files, out, env, mesh, layout, overwrite)
    progress = _Progress(5 + len(DEMO_MODES) + 3, quiet)
    shading_env = _prepare_environment(env, env_size, layout, fix_nonfinite, progress)
    cam, rays, smooth, flat = _rasterize_views(mesh, views, size, progress)
    frames = _shade_modes(shading_env, smooth, flat, rays, progress)
    # over the split-sum frame's background (the same lookup), so that the two differ on the horse only
    mc = _monte_carlo_frame(shading_env, smooth, rays, progress)
    frames[MONTE_CARLO] = mc + frames["plastic"][:1] * (smooth.mask[:1] <= 0.5)
    plan.make_dirs()  # only now: a map refused while it is read leaves nothing behind
    shown = _write_frames(files, frames, smooth, views, overwrite, progress)
    stats = _contact_sheet_and_stats(files["sheet"], shading_env, shown, smooth, flat, rays, views, overwrite,
                                     progress)
    progress.times["total"] = round(time.perf_counter() - t_start, 3)
    summary = {
        "size": size, "views": views, "env": env or "@default", "mesh": mesh or "@horse",
        "radial_map": list(shading_env.radial_map().shape[-2:]), "cube_face": shading_env.cube_map().shape[-1],
        "modes": {m.name: m.label.replace("\n", " ") for m in DEMO_MODES},
        "stats": stats, "seconds": progress.times,
        "shade_view0": _shade_command(files, cam, env, env_size, fix_nonfinite),
    }
    from torchenv import io

    io.write_json(files["summary"], summary, overwrite=overwrite, indent=2)
    progress.bar.close()
    return summary


def plan_demo(files: dict[str, Path], out: Path, env: str | None, mesh: str | None, layout: str | None,
              overwrite: bool) -> OutputPlan:
    """The demo's files, checked before any work: the environment's and the mesh's files read, every frame, the
    G-buffer, the contact sheet and the summary written (into ``out``, ``out/frames``, ``out/gbuffer``)."""
    from torchenv import io

    plan = OutputPlan(overwrite=overwrite)
    for d in (out, out / "frames", out / "gbuffer"):
        plan.directory(d)
    if env is not None and env != io.DEFAULT_ENV:
        for f in io.env_files(env, layout=layout):
            plan.read(f, "--env")
    if mesh is not None:
        plan.read(mesh, "--mesh")
    for f in files.values():
        plan.write(f)
    plan.check()
    return plan


def _prepare_environment(env: str | None, env_size: int, layout: str | None, fix_nonfinite: bool,
                         progress: _Progress) -> ShadingEnvironment:
    """The environment and all three pyramids, timed per stage of :func:`load_environment`."""
    keys = {"bake cube map": "bake", "cube -> radial": "cube to radial"}  # stage -> its key in the summary
    stages: list[str] = []

    def stage(what: str) -> None:  # each stage is timed up to the next one's announcement
        if stages:
            progress.lap(keys.get(stages[-1], stages[-1]))
        stages.append(what)
        progress.start(what)

    shading_env = load_environment(env, env_size, layout, stage, fix_nonfinite=fix_nonfinite)
    progress.lap(keys.get(stages[-1], stages[-1]))
    progress.bar.update(progress.ENV_STAGES - len(stages))
    progress.start("pyramids")
    for kind in ("radial", "box", "cube"):
        shading_env.pyramid(kind)
    progress.lap("pyramids")
    return shading_env


def _rasterize_views(mesh: str | None, views: int, size: int,
                     progress: _Progress) -> tuple[Camera, Tensor, GBuffer, GBuffer]:
    """The cameras, their view rays and the G-buffers of the smooth and the flat-shaded (per-face) mesh."""
    from torchenv.render.mesh import vertex_normals
    from torchenv.render.raster import rasterize

    progress.start("load mesh")
    m = _load_mesh(mesh)
    progress.lap("mesh")
    progress.start("rasterize")
    cam = demo_camera(views)
    rays = cam.rays(size, size)
    smooth = rasterize(m.vertices, m.faces, cam, size, size, vertex_normals(m))
    flat = rasterize(m.vertices, m.faces, cam, size, size)  # no vertex normals: per-face normals
    progress.lap("rasterize")
    return cam, rays, smooth, flat


def _shade_modes(shading_env: ShadingEnvironment, smooth: GBuffer, flat: GBuffer, rays: Tensor,
                 progress: _Progress) -> dict[str, Tensor]:
    """Every view in every mode of :data:`DEMO_MODES`, linear ``(views, 3, size, size)``."""
    frames: dict[str, Tensor] = {}
    for mode in DEMO_MODES:
        progress.start(mode.name)
        g = flat if mode.flat else smooth
        with torch.no_grad():
            if mode.material is None:
                frames[mode.name] = DeferredShading(shading_env, **mode.options)(g.normal, g.mask, rays)
            else:
                layer = DeferredShading(shading_env, roughness_levels=PBR_LEVELS, **mode.options)
                frames[mode.name] = layer(g.normal, g.mask, rays, **_material_buffers(mode.material, g.normal))
        progress.lap(f"shade {mode.name}")
    progress.times["shade"] = round(sum(v for k, v in progress.times.items() if k.startswith("shade ")), 3)
    return frames


def _material_buffers(material: dict, normal: Tensor) -> dict[str, Tensor | float]:
    """A material (``albedo`` per channel, ``roughness``, ``metallic``) as the shading's buffers for the normals
    ``(B, 3, h, w)``: albedo ``(B, 3, h, w)``, numbers."""
    albedo = torch.tensor(material["albedo"], dtype=normal.dtype).view(1, 3, 1, 1)
    return dict(albedo=albedo.expand(normal.shape[0], 3, *normal.shape[-2:]), roughness=material["roughness"],
                metallic=material["metallic"])


def _monte_carlo_frame(shading_env: ShadingEnvironment, smooth: GBuffer, rays: Tensor,
                       progress: _Progress) -> Tensor:
    """View 0's plastic horse by brute-force Monte-Carlo over the equirect map (``(1, 3, size, size)``)."""
    from torchenv.light import EnvironmentSampler, monte_carlo_shade

    progress.start("monte carlo")
    equi = shading_env.radial_map()
    normal, mask = smooth.normal[:1], smooth.mask[:1]
    with torch.no_grad():
        frame = monte_carlo_shade(EnvironmentSampler(equi), equi, normal, mask, rays[:1],
                                  **_material_buffers(PLASTIC, normal), samples=MONTE_CARLO_SAMPLES,
                                  generator=torch.Generator().manual_seed(0))
    progress.lap("monte carlo")
    return frame


def _write_frames(files: dict[str, Path], frames: dict[str, Tensor], smooth: GBuffer, views: int, overwrite: bool,
                  progress: _Progress) -> dict[str, Tensor]:
    """Write the frames (EXR linear, PNG tone-mapped) and view 0's G-buffer; returns the tone-mapped frames."""
    from torchenv import io

    progress.start("write frames")
    shown = {k: tonemap(v) for k, v in frames.items()}
    for name, img in frames.items():
        for k in range(img.shape[0]):  # every view; view 0 only of the Monte-Carlo frame
            io.write_image(files[f"v{k}_{name}.exr"], img[k], overwrite=overwrite)
            io.write_image(files[f"v{k}_{name}.png"], shown[name][k], srgb=True, overwrite=overwrite)
    io.write_image(files["normal"], smooth.normal[0], overwrite=overwrite)
    io.write_image(files["mask"], smooth.mask[0], overwrite=overwrite)
    progress.lap("write frames")
    return shown


def _contact_sheet_and_stats(path: Path, shading_env: ShadingEnvironment, shown: dict[str, Tensor],
                             smooth: GBuffer, flat: GBuffer, rays: Tensor, views: int, overwrite: bool,
                             progress: _Progress) -> dict:
    """The summary's statistics (PSNRs between modes, per-object levels), and the contact sheet showing them."""
    progress.start("contact sheet")
    equirect_h = shading_env.radial_map().shape[-2]
    lods = {
        "orange_book": reflection_lod(smooth.normal, smooth.mask, rays, equirect_h, "pixel", 0.0, "orange-book"),
        "ours": reflection_lod(smooth.normal, smooth.mask, rays, equirect_h, "pixel"),
        "flat_pixel_b2": reflection_lod(flat.normal, flat.mask, rays, equirect_h, "pixel", 2.0),
        "flat_object_b2": reflection_lod(flat.normal, flat.mask, rays, equirect_h, "object", 2.0),
    }
    n_levels = len(shading_env.pyramid("radial"))
    stats = {
        "psnr_cube_vs_radial_object": psnr(shown["cube"], shown["radial"], smooth.mask),
        "psnr_cube_vs_radial_frame": psnr(shown["cube"], shown["radial"]),
        "psnr_orange_book_vs_ours_object": psnr(shown["orange_book"], shown["ours"], smooth.mask),
        "psnr_monte_carlo_vs_split_sum_object": psnr(shown[MONTE_CARLO], shown["plastic"][:1], smooth.mask[:1]),
        "psnr_monte_carlo_vs_importance_object": psnr(shown[MONTE_CARLO], shown["plastic_importance"][:1],
                                                      smooth.mask[:1]),
        "monte_carlo_samples": MONTE_CARLO_SAMPLES,
        "object_level_bias0": [round(float(x), 3) for x in lods["flat_object_b2"] - 2.0],
        "levels": n_levels,
    }
    _contact_sheet(path, shown, lods, smooth, flat, n_levels, views, stats, overwrite)
    progress.lap("contact sheet")
    return stats


def _shade_command(files: dict[str, Path], cam: Camera, env: str | None, env_size: int,
                   fix_nonfinite: bool) -> str:
    """The ``torchenv shade`` command line that reproduces view 0 from the saved G-buffer."""
    eye = cam.eye[0].tolist()
    return (f"torchenv shade --normals {files['normal']} --mask {files['mask']} --out OUT.exr "
            f"--eye {eye[0]:.6f} {eye[1]:.6f} {eye[2]:.6f} --fov {ORBIT['fov_y_deg']}"
            + ("" if env is None else f" --env {env}") + f" --env-size {env_size}"
            + (" --fix-nan" if fix_nonfinite and env is not None else ""))


def _contact_sheet(path: Path, shown: dict[str, Tensor], lods: dict, smooth, flat, n_levels: int, views: int,
                   stats: dict, overwrite: bool) -> None:
    """The labelled grid of view 0's modes, with level-of-detail maps and all views (:mod:`.contact_sheet`)."""
    import numpy as np

    from torchenv.app.contact_sheet import lod_colours, write_contact_sheet
    from torchenv.io import linear_to_srgb

    def img(x: Tensor) -> np.ndarray:
        return linear_to_srgb(x).clamp(0, 1).permute(1, 2, 0).numpy()

    def lod_map(lvl, mask: Tensor) -> np.ndarray:
        lvl = torch.as_tensor(lvl, dtype=torch.float32)
        lvl = lvl.view(-1, 1, 1).expand(mask.shape[0], *mask.shape[-2:]) if lvl.dim() <= 1 else lvl
        lvl = torch.nan_to_num(lvl[0], nan=0.0, neginf=0.0, posinf=n_levels - 1).clamp(0, n_levels - 1)
        return lod_colours(lvl.numpy(), mask[0, 0].numpy() > 0.5, n_levels - 1)

    diff = ((shown["cube"][0] - shown["radial"][0]).abs() * 4).clamp(0, 1).permute(1, 2, 0).numpy()
    mc_diff = ((shown[MONTE_CARLO][0] - shown["plastic"][0]).abs() * 4).clamp(0, 1).permute(1, 2, 0).numpy()
    grid = [
        [(img(shown["radial"][0]), "radial map (2:1), no LOD"),
         (img(shown["cube"][0]), "cube map, no LOD"),
         (diff, f"|cube - radial| x4\nPSNR {_db(stats['psnr_cube_vs_radial_object'])} on the horse"),
         (img(shown["fresnel"][0]), "ours + Schlick Fresnel\nover a base colour")],
        [(img(shown["orange_book"][0]), "Orange Book lookup\n(box mips, derivative LOD)"),
         (img(shown["ours"][0]), "ours: exact lookup, pole-aware\nmips, per-pixel LOD"),
         (lod_map(lods["orange_book"], smooth.mask), "LOD: Orange Book\n(seam line = coarsest level)"),
         (lod_map(lods["ours"], smooth.mask), "LOD: ours (reflection arcs)")],
        [*[(img(shown[f"flat_const_b{b}"][0]), f"flat, no LOD: level {b}") for b in BIASES],
         ((flat.normal[0].permute(1, 2, 0).numpy() * 0.5 + 0.5) * (flat.mask[0, 0].numpy()[..., None] > 0.5),
          "flat-shaded normals")],
        [*[(img(shown[f"flat_pixel_b{b}"][0]), f"flat, per-pixel LOD, bias {b}\n(facets show)") for b in BIASES],
         (lod_map(lods["flat_pixel_b2"], flat.mask), "per-pixel level, bias 2\n(jumps at facet edges)")],
        [*[(img(shown[f"flat_object_b{b}"][0]), f"flat, per-object LOD, bias {b}") for b in BIASES],
         (lod_map(lods["flat_object_b2"], flat.mask),
          f"per-object level, bias 2: {float(torch.as_tensor(lods['flat_object_b2'])[0]):.2f}\n(one number)")],
        [(img(shown[f"gold_r{round(r * 100)}"][0]), f"PBR gold, roughness {r:g}\n(split-sum)")
         for r in ROUGHNESS_SWEEP],
        [(img(shown[f"gold_r{round(IMPORTANCE_GOLD * 100)}"][0]), f"PBR gold, roughness {IMPORTANCE_GOLD:g}\n"
                                                                   "(split-sum)"),
         (img(shown["gold_importance"][0]), f"the same, importance sampled\n(N = {IMPORTANCE_SAMPLES} per pixel)"),
         (img(shown["plastic_importance"][0]), f"plastic, importance sampled\nPSNR "
          f"{_db(stats['psnr_monte_carlo_vs_importance_object'])} to Monte-Carlo")],
        [(img(shown["plastic"][0]), f"PBR plastic, roughness {PLASTIC['roughness']:g}\n(split-sum)"),
         (img(shown[MONTE_CARLO][0]), f"the same by Monte-Carlo\n({MONTE_CARLO_SAMPLES} importance samples)"),
         (mc_diff, "|Monte-Carlo - split-sum| x4\nPSNR "
                   f"{_db(stats['psnr_monte_carlo_vs_split_sum_object'])} on the horse")],
        [(img(shown["ours"][k]), f"view {k}: ours") for k in range(min(views, 5))],
    ]
    write_contact_sheet(path, grid, "torchenv deferred-shading demo: a mirror horse, cube vs radial, levels of "
                        f"detail (levels 0..{n_levels - 1}, colour map magma), image-based PBR", overwrite=overwrite)


# --------------------------------------------------------------------------------------------- the command


def cmd_demo(args: argparse.Namespace) -> int:
    summary = run_demo(args.out, args.size, args.views, args.env, args.mesh, args.env_size, args.layout,
                       args.overwrite, args.quiet, fix_nonfinite=args.fix_nan)
    if not args.quiet:
        s = summary["stats"]
        print(f"wrote {args.out}/contact_sheet.png and {len(DEMO_MODES) * args.views + 1} frames (EXR + PNG) in "
              f"{summary['seconds']['total']:.1f} s; cube vs radial {_db(s['psnr_cube_vs_radial_object'])} "
              f"on the horse, Orange Book vs ours {_db(s['psnr_orange_book_vs_ours_object'])}")
    return 0


def add_env_options(p: argparse.ArgumentParser) -> None:
    """The environment options of the commands that shade (``demo``, ``shade``)."""
    p.add_argument("--env", help="environment file (equirect or cube layout; default: the embedded one)")
    p.add_argument("--env-size", type=int, default=DEFAULT_ENV_SIZE,
                   help=f"face size of the embedded cube map (default {DEFAULT_ENV_SIZE}; equirect map S x 2S)")
    p.add_argument("--layout", help="cube layout of --env when its aspect cannot tell "
                   "(equirect, hcross, vcross, strip-h, strip-v, 3x2, faces)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    from torchenv.app.options import add_fix_nan, add_output_options

    d = sub.add_parser("demo", help="render the reflective horse in every shading mode, with a contact sheet")
    d.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    d.add_argument("--size", type=int, default=DEFAULT_SIZE, help=f"image size (default {DEFAULT_SIZE})")
    d.add_argument("--views", type=int, default=DEFAULT_VIEWS, help=f"orbit views (default {DEFAULT_VIEWS})")
    d.add_argument("--mesh", help="OBJ/PLY/glTF mesh instead of the built-in horse")
    add_env_options(d)
    add_output_options(d)
    add_fix_nan(d)
    d.set_defaults(func=cmd_demo)
