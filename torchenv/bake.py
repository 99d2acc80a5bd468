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

import torch
from torch import Tensor

from torchenv import io as tio
from torchenv.core._checks import check_float
from torchenv.light.brdf import brdf_lut
from torchenv.light.irradiance import WINDOWS, irradiance_sh
from torchenv.light.sh import check_order, sh_project
from torchenv.light.specular import DEFAULT_ROUGHNESS, PrefilteredSpecular, check_roughness_values, specular_prefilter

__all__ = ["bake", "bake_paths", "load_bake", "SH_BASIS"]

SH_BASIS = "real orthonormal SH, polar axis +Y, azimuth atan2(z, x), index l*l+l+m, no Condon-Shortley phase"


def bake_paths(out_dir: str | os.PathLike, roughness: Sequence[float] = DEFAULT_ROUGHNESS) -> dict[str, Path]:
    """The files :func:`bake` writes: ``{"sh": ..., "brdf_lut": ..., "specular_r{r}": ...}`` (paths in order)."""
    out = Path(out_dir)
    paths = {"sh": out / "sh.json"}
    for r in check_roughness_values(roughness):
        paths[f"specular_r{r:g}"] = out / f"specular_r{r:g}.exr"
    paths["brdf_lut"] = out / "brdf_lut.exr"
    return paths


def _as_map(env: object) -> Tensor:
    """A single equirect map ``(1, C, H, 2H)`` (a cube map is converted at height ``S``)."""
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
    roughness: Sequence[float] = DEFAULT_ROUGHNESS,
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
        >>> import tempfile
        >>> paths = bake(torch.rand(1, 3, 16, 32), tempfile.mkdtemp(), roughness=(0.0, 1.0), lut_size=8,
        ...              progress=False)
        >>> sorted(p.name for p in paths.values())
        ['brdf_lut.exr', 'sh.json', 'specular_r0.exr', 'specular_r1.exr']
    """
    from tqdm import tqdm

    order = check_order(order)
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}, got {window!r}")
    rough = check_roughness_values(roughness)
    if isinstance(lut_size, bool) or not isinstance(lut_size, int) or lut_size < 1:
        raise ValueError(f"lut_size must be an int >= 1, got {lut_size!r}")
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
        items = []
        for r, level in zip(rough, spec.levels, strict=True):
            name = os.fspath(paths[f"specular_r{r:g}"])
            items.append((name, *tio._encode(name, level[0].float(), False, "float")))
        lut3 = torch.cat([lut, torch.zeros_like(lut[:1])])
        name = os.fspath(paths["brdf_lut"])
        items.append((name, *tio._encode(name, lut3, False, "float")))
        tio._write_all(items, overwrite)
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
    out = Path(out_dir)
    meta = json.loads((out / "sh.json").read_text(encoding="utf-8"))
    irr = torch.tensor(meta["irradiance"], dtype=torch.float32).unsqueeze(0)
    levels = tuple(tio.read_image(out / f)[None] for f in meta["specular_files"])
    lut = tio.read_image(out / meta["brdf_lut_file"])[:2]
    return irr, PrefilteredSpecular(tuple(meta["roughness"]), levels), lut
