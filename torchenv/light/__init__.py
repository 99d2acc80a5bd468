"""Image-based lighting: spherical harmonics, diffuse irradiance, the split-sum BRDF table and importance
sampling of environment maps.

* ``sh``: the real SH basis (+Y polar axis, index ``l*l + l + m``, no Condon-Shortley phase), projection of
  equirect maps (``sh_project``) and evaluation along directions (``sh_eval``);
* ``irradiance``: ``DiffuseIrradiance`` / ``diffuse_irradiance``, the cosine convolution of a map through SH or
  by exact summation over the texels;
* ``specular``: ``SpecularPrefilter`` / ``specular_prefilter``, the GGX-prefiltered specular levels
  (``PrefilteredSpecular``, caller-held) and their lookup ``specular_sample`` at any roughness;
* ``brdf``: the split-sum GGX table ``brdf_lut`` and its lookup ``brdf_lut_sample``;
* ``sampler``: ``EnvironmentSampler``, importance sampling of a map by luminance times solid angle;
* ``importance``: ``importance_specular`` / ``ImportanceSpecular``, filtered importance sampling of the GGX lobe
  over the pole-aware pyramid (the ``specular="importance"`` mode of the PBR shading);
* ``montecarlo``: ``monte_carlo_shade``, brute-force Monte-Carlo shading with the sampler (the reference of the
  split-sum shading).

May import: ``torchenv.core`` (and below: ``torchenv._runtime``, ``torchenv._kernels``). Not the renderer, the
augmentations or the application.
"""

from torchenv.light.brdf import BrdfLutSample, brdf_integral, brdf_lut, brdf_lut_sample
from torchenv.light.importance import ImportanceSpecular, importance_specular
from torchenv.light.irradiance import (
    DiffuseIrradiance,
    cosine_lobe_factors,
    diffuse_irradiance,
    irradiance_sh,
    sh_window,
)
from torchenv.light.montecarlo import monte_carlo_shade
from torchenv.light.sampler import REC709_LUMINANCE, EnvironmentSampler, luminance
from torchenv.light.sh import sh_basis, sh_count, sh_eval, sh_index, sh_project
from torchenv.light.specular import (
    DEFAULT_ROUGHNESS,
    PrefilteredSpecular,
    SpecularPrefilter,
    SpecularSample,
    specular_prefilter,
    specular_sample,
)

__all__ = [
    "sh_basis",
    "sh_count",
    "sh_index",
    "sh_project",
    "sh_eval",
    "cosine_lobe_factors",
    "sh_window",
    "irradiance_sh",
    "diffuse_irradiance",
    "DiffuseIrradiance",
    "brdf_lut",
    "brdf_lut_sample",
    "BrdfLutSample",
    "brdf_integral",
    "EnvironmentSampler",
    "luminance",
    "REC709_LUMINANCE",
    "monte_carlo_shade",
    "importance_specular",
    "ImportanceSpecular",
    "DEFAULT_ROUGHNESS",
    "PrefilteredSpecular",
    "SpecularPrefilter",
    "SpecularSample",
    "specular_prefilter",
    "specular_sample",
]
