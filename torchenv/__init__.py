"""torchenv: PyTorch/Kornia layers for radial (equirectangular) environment maps.

The core layers are imported eagerly; the heavier stages (mips, level of detail, shading, augmentation, I/O,
export) load on first use.
"""

from __future__ import annotations

import importlib

from torchenv._runtime import clear_caches
from torchenv.core.conversion import CubeToEquirect, EquirectToCube, cube_to_equirect, equirect_to_cube
from torchenv.core.geometry import (
    cube_dirs,
    cube_texel_solid_angle,
    cube_to_dir,
    dir_to_cube,
    dir_to_uv,
    equirect_dirs,
    equirect_texel_solid_angle,
    uv_to_dir,
)
from torchenv.core.procedural import default_cube_map, sky
from torchenv.core.sampling import (
    CubeSample,
    PreparedTexture,
    RadialSample,
    cube_sample,
    prepare_texture,
    radial_sample,
)

__version__ = "0.1.0"

# Public names loaded on first use -> their module.
_LAZY = {
    "PoleAwareMipPyramid": "torchenv.core.mip",
    "pole_aware_pyramid": "torchenv.core.mip",
    "naive_pyramid": "torchenv.core.mip",
    "cube_mip_chain": "torchenv.core.mip",
    "CubeMipChain": "torchenv.core.mip",
    "sin_weighted_pyramid": "torchenv.core.mip",
    "ObjectMipLevel": "torchenv.core.lod",
    "pixel_lod": "torchenv.core.lod",
    "PixelLod": "torchenv.core.lod",
    "fix_nonfinite": "torchenv.core.finite",
    "NonFiniteError": "torchenv.core.finite",
    "DeferredShading": "torchenv.render.shading",
    "shade": "torchenv.render.shading",
    "sh_project": "torchenv.light",
    "sh_eval": "torchenv.light",
    "DiffuseIrradiance": "torchenv.light",
    "diffuse_irradiance": "torchenv.light",
    "brdf_lut": "torchenv.light",
    "brdf_lut_sample": "torchenv.light",
    "EnvironmentSampler": "torchenv.light",
    "monte_carlo_shade": "torchenv.light",
    "SpecularPrefilter": "torchenv.light",
    "specular_prefilter": "torchenv.light",
    "PrefilteredSpecular": "torchenv.light",
    "specular_sample": "torchenv.light",
    "SpecularSample": "torchenv.light",
    "ImageLighting": "torchenv.render.shading",
    "image_lighting": "torchenv.render.shading",
    "ShadingEnvironment": "torchenv.render.shading",
    "spherical_pad": "torchenv.nn",
    "SphericalPad": "torchenv.nn",
    "cube_pad": "torchenv.nn",
    "CubePad": "torchenv.nn",
    "SphericalConv2d": "torchenv.nn",
    "spherical_conv2d": "torchenv.nn",
    "equirect_to_perspective": "torchenv.nn",
    "EquirectToPerspective": "torchenv.nn",
    "perspective_cameras": "torchenv.nn",
    "perspective_to_equirect": "torchenv.nn",
    "PerspectiveToEquirect": "torchenv.nn",
    "rotation_from_angles": "torchenv.core.geometry",
}
# Modules by their short names (``torchenv.mip``, ``torchenv.native``, ...), as before the subpackages.
_SUBMODULES = {
    "geometry": "torchenv.core.geometry",
    "sampling": "torchenv.core.sampling",
    "conversion": "torchenv.core.conversion",
    "mip": "torchenv.core.mip",
    "lod": "torchenv.core.lod",
    "finite": "torchenv.core.finite",
    "procedural": "torchenv.core.procedural",
    "mesh": "torchenv.render.mesh",
    "raster": "torchenv.render.raster",
    "shading": "torchenv.render.shading",
    "native": "torchenv._kernels.native",
    "reference": "torchenv.testing.reference",
    "augment": "torchenv.augment",
    "io": "torchenv.io",
    "export": "torchenv.export",
    "demo": "torchenv.demo",
    "core": "torchenv.core",
    "render": "torchenv.render",
    "testing": "torchenv.testing",
    "light": "torchenv.light",
    "nn": "torchenv.nn",
}

__all__ = [
    "CubeToEquirect",
    "EquirectToCube",
    "cube_to_equirect",
    "equirect_to_cube",
    "CubeSample",
    "RadialSample",
    "cube_sample",
    "radial_sample",
    "PreparedTexture",
    "prepare_texture",
    "clear_caches",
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
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _SUBMODULES:
        return importlib.import_module(_SUBMODULES[name])
    raise AttributeError(f"module 'torchenv' has no attribute {name!r}")
