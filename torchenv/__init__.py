"""torchenv: PyTorch/Kornia layers for radial (equirectangular) environment maps.

The core layers are imported eagerly; the other layers' public names load on first use. The subpackages read
as the pipeline (``core`` -> ``light`` | ``nn`` -> ``render`` -> ``augment`` -> ``io`` | ``export`` -> ``app``);
the application (command line, OpenImageIO I/O, ONNX export, meshes, charts) needs the ``app`` extra.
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
    raise AttributeError(f"module 'torchenv' has no attribute {name!r}")
