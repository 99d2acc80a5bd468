"""torchenv: PyTorch/Kornia layers for radial (equirectangular) environment maps.

The core layers are imported eagerly; the heavier stages (mips, level of detail, shading, augmentation, I/O,
export) load on first use.
"""

from __future__ import annotations

import importlib

from .conversion import CubeToEquirect, EquirectToCube, cube_to_equirect, equirect_to_cube
from .geometry import (
    cube_dirs,
    cube_texel_solid_angle,
    cube_to_dir,
    dir_to_cube,
    dir_to_uv,
    equirect_dirs,
    equirect_texel_solid_angle,
    uv_to_dir,
)
from .procedural import default_cube_map, sky
from .sampling import CubeSample, RadialSample, cube_sample, radial_sample

__version__ = "0.1.0"

_LAZY = {
    "PoleAwareMipPyramid": "mip",
    "pole_aware_pyramid": "mip",
    "naive_pyramid": "mip",
    "cube_mip_chain": "mip",
    "CubeMipChain": "mip",
    "ObjectMipLevel": "lod",
    "pixel_lod": "lod",
    "PixelLod": "lod",
    "sin_weighted_pyramid": "mip",
    "fix_nonfinite": "finite",
    "NonFiniteError": "finite",
    "DeferredShading": "shading",
    "shade": "shading",
}
_SUBMODULES = ("finite", "augment", "io", "export", "mesh", "raster", "shading", "mip", "lod", "reference", "demo")

__all__ = [
    "CubeToEquirect",
    "EquirectToCube",
    "cube_to_equirect",
    "equirect_to_cube",
    "CubeSample",
    "RadialSample",
    "cube_sample",
    "radial_sample",
    "cube_dirs",
    "cube_texel_solid_angle",
    "cube_to_dir",
    "dir_to_cube",
    "dir_to_uv",
    "equirect_dirs",
    "equirect_texel_solid_angle",
    "uv_to_dir",
    "default_cube_map",
    "sky",
    *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'torchenv' has no attribute {name!r}")
