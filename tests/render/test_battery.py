"""Kornia's test battery for the public layers of ``torchenv.render``: :func:`shade` and :class:`DeferredShading`.

One table of configurations -> factories; for each: smoke, shapes (B = 0 included), broadcasting of the
environment and the rays, errors with their messages, non-contiguous inputs, float64 ``gradcheck`` (through the
pyramid and the level of detail too), module == function, and mirror values worked out by hand.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor

from torchenv.core.mip import cube_mip_chain, naive_pyramid, pole_aware_pyramid
from torchenv.render.shading import DeferredShading, ShadePyramid, ShadingEnvironment, shade

F64 = torch.float64
HW = (4, 5)  # the G-buffer size


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _strided(x: Tensor) -> Tensor:
    """``x`` with the same values in a non-contiguous layout (every other element of a wider buffer)."""
    wide = x.new_zeros(*x.shape[:-1], 2 * x.shape[-1])
    wide[..., ::2] = x
    return wide[..., ::2]


def _gbuffer(b: int, g: torch.Generator, dtype=torch.float32, hw: tuple[int, int] = HW) -> tuple[Tensor, ...]:
    """Normals facing the viewer (+Z, not unit), a soft mask in [0, 1] and view rays toward -Z (not unit)."""
    toward_viewer = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    normal = torch.randn(b, 3, *hw, generator=g, dtype=dtype) * 0.4 + toward_viewer.view(1, 3, 1, 1)
    mask = torch.rand(b, 1, *hw, generator=g, dtype=dtype)
    rays = torch.randn(b, *hw, 3, generator=g, dtype=dtype) * 0.3 - toward_viewer
    return normal, mask, rays


@dataclass(frozen=True)
class Config:
    """One way of shading: ``shade`` options, the map it reads and the pyramid ``DeferredShading`` builds of it.

    ``env(b, c, s, g)`` makes the environment map; ``pyramid(map)`` is the pyramid the module makes of it (the
    function is given the same pyramid, built from its input, so gradients reach the map through it).
    """

    options: dict
    env: Callable[[int, int, int, torch.Generator, torch.dtype], Tensor]
    pyramid: Callable[[Tensor], list[Tensor]]

    def function(self, normal: Tensor, mask: Tensor, rays: Tensor, env: Tensor) -> Tensor:
        return shade(normal, mask, rays, self.pyramid(env), **self.options)

    def module(self, normal: Tensor, mask: Tensor, rays: Tensor, env: Tensor) -> Tensor:
        return DeferredShading(env, **self.options)(normal, mask, rays)


def _radial_env(b, c, s, g, dtype=torch.float32):
    return torch.rand(b, c, s, 2 * s, generator=g, dtype=dtype)


def _cube_env(b, c, s, g, dtype=torch.float32):
    return torch.rand(b, 6, c, s // 2, s // 2, generator=g, dtype=dtype)


CONFIGS: dict[str, Config] = {
    "radial/none": Config({}, _radial_env, pole_aware_pyramid),
    "radial/bias/fresnel": Config(dict(lod="bias", bias=1.3, fresnel=True, f0=0.1, base_color=(0.2, 0.4, 0.6)),
                                  _radial_env, pole_aware_pyramid),
    "radial/pixel/no-background": Config(dict(lod="pixel", bias=0.4, background=False), _radial_env,
                                         pole_aware_pyramid),
    "radial/object": Config(dict(lod="object", bias=0.7), _radial_env, pole_aware_pyramid),
    "cube/pixel": Config(dict(source="cube", lod="pixel", bias=0.4), _cube_env, cube_mip_chain),
    "orange-book/pixel": Config(dict(lookup="orange-book", lod="pixel"), _radial_env, naive_pyramid),
}


def _inputs(cfg: Config, b: int, c: int, s: int, g: torch.Generator, dtype=torch.float32) -> tuple[Tensor, ...]:
    return (*_gbuffer(b, g, dtype), cfg.env(1, c, s, g, dtype))


# ------------------------------------------------------------------------------------------------ the battery


@pytest.mark.parametrize("name", CONFIGS)
def test_smoke(name):
    cfg = CONFIGS[name]
    module = DeferredShading(cfg.env(1, 3, 8, _gen(), torch.float32), **cfg.options)
    assert len(module.pyramid) == 4 - (cfg.options.get("source") == "cube")
    assert "levels=" in repr(module)
    out = module(*_gbuffer(2, _gen(1)))
    assert out.shape == (2, 3, *HW) and out.dtype == torch.float32 and torch.isfinite(out).all()


@pytest.mark.parametrize("b, c, s", [(1, 1, 4), (3, 2, 8), (0, 3, 4)])
@pytest.mark.parametrize("name", CONFIGS)
def test_output_shapes(name, b, c, s):
    cfg = CONFIGS[name]
    c = 3 if "base_color" in cfg.options else c  # a base colour per channel
    inputs = _inputs(cfg, b, c, s, _gen(2))
    assert cfg.function(*inputs).shape == cfg.module(*inputs).shape == (b, c, *HW)


@pytest.mark.parametrize("name", CONFIGS)
def test_float64_in_float64_out(name):
    cfg = CONFIGS[name]
    assert cfg.function(*_inputs(cfg, 2, 3, 8, _gen(3), F64)).dtype == F64


@pytest.mark.parametrize("name", CONFIGS)
def test_non_contiguous_inputs_give_the_same_result(name):
    cfg = CONFIGS[name]
    inputs = _inputs(cfg, 2, 3, 8, _gen(4))
    strided = [_strided(x) for x in inputs]
    assert not any(x.is_contiguous() for x in strided)
    assert torch.equal(cfg.function(*strided), cfg.function(*inputs))
    assert torch.equal(cfg.module(*strided), cfg.module(*inputs))


@pytest.mark.parametrize("name", CONFIGS)
def test_module_equals_function(name):
    cfg = CONFIGS[name]
    normal, mask, rays, env = _inputs(cfg, 3, 3, 8, _gen(5))
    module = DeferredShading(env, **cfg.options)
    want = cfg.function(normal, mask, rays, env)
    for _ in range(2):  # the module keeps its pyramid between calls
        assert torch.equal(module(normal, mask, rays), want)
    pyramid = cfg.pyramid(env)
    assert torch.equal(ShadePyramid(**cfg.options)(normal, mask, rays, pyramid), want)
    shared = ShadingEnvironment(**({"cube": env} if env.dim() == 5 else {"equirect": env}))
    assert torch.equal(DeferredShading(shared, **cfg.options)(normal, mask, rays), want)


@pytest.mark.parametrize("name", CONFIGS)
def test_gradcheck_float64(name):
    # Gradients to the normals, the soft mask, the rays and every level of the pyramid (for the per-pixel and
    # per-object levels also through the level of detail). Random G-buffers keep away from the kinks. (The
    # pyramids' own gradients are checked in tests/core/test_battery.py.)
    cfg = CONFIGS[name]
    g = _gen(6)
    c = 3 if "base_color" in cfg.options else 1
    levels = [t.detach() for t in cfg.pyramid(cfg.env(1, c, 4, g, F64))]
    inputs = tuple(x.clone().requires_grad_() for x in (*_gbuffer(1, g, F64, hw=(3, 4)), *levels))
    assert torch.autograd.gradcheck(lambda n, m, r, *lv: shade(n, m, r, list(lv), **cfg.options), inputs)


# ------------------------------------------------------------------------------------------------ broadcasting


@pytest.mark.parametrize("name", ["radial/pixel/no-background", "cube/pixel"])
def test_one_environment_or_one_ray_image_serves_every_view(name):
    cfg = CONFIGS[name]
    g = _gen(7)
    normal, mask, rays = _gbuffer(3, g)
    envs = cfg.env(3, 2, 8, g, torch.float32)
    one_env = cfg.function(normal, mask, rays, envs[:1])
    per_view_env = cfg.function(normal, mask, rays, envs[:1].expand_as(envs).contiguous())
    assert torch.allclose(one_env, per_view_env, rtol=0, atol=1e-6)
    one_ray = cfg.function(normal, mask, rays[:1], envs)
    for k in range(3):
        alone = cfg.function(normal[k:k + 1], mask[k:k + 1], rays[:1], envs[k:k + 1])
        assert torch.allclose(one_ray[k:k + 1], alone, rtol=0, atol=1e-6)
    assert cfg.function(normal, mask[:1], rays, envs).shape == (3, 2, *HW)  # one mask for all views


# ------------------------------------------------------------------------------------------------ errors

_N, _M, _R = _gbuffer(2, _gen(8))
_E = torch.rand(1, 3, 8, 16)

ERRORS = {
    "source": (lambda: shade(_N, _M, _R, _E, source="sphere"), ValueError,
               "source must be one of 'radial', 'cube', got 'sphere'"),
    "lod": (lambda: shade(_N, _M, _R, _E, lod="auto"), ValueError, "lod must be one of .*got 'auto'"),
    "lookup": (lambda: DeferredShading(_E, lookup="book"), ValueError, "lookup must be one of .*got 'book'"),
    "orange-book on a cube": (lambda: shade(_N, _M, _R, torch.rand(1, 6, 3, 4, 4), "cube", lookup="orange-book"),
                              ValueError, "orange-book' is an equirect lookup: it needs source='radial'"),
    "module orange-book on a cube": (lambda: DeferredShading(torch.rand(1, 6, 3, 4, 4), "cube",
                                                             lookup="orange-book"),
                                     ValueError, "it needs source='radial', got 'cube'"),
    "normal layout": (lambda: shade(_N.permute(0, 2, 3, 1), _M, _R, _E), ValueError,
                      r"normal must be \(B, 3, h, w\), got shape \(2, 4, 5, 3\)"),
    "normal dtype": (lambda: shade(_N.int(), _M, _R, _E), TypeError, "normal must be a floating tensor.*int32"),
    "mask dtype": (lambda: shade(_N, _M.long(), _R, _E), TypeError, "mask must be a floating or bool tensor"),
    "mask size": (lambda: shade(_N, _M[..., :3], _R, _E), ValueError,
                  r"mask must be \(B, 1, h, w\) = \(2, 1, 4, 5\) like the normals"),
    "rays size": (lambda: shade(_N, _M, _R[:, :3], _E), ValueError,
                  r"rays must be \(B, h, w, 3\) = \(2, 4, 5, 3\) like the normals .*got \(2, 3, 5, 3\)"),
    "rays type": (lambda: DeferredShading(_E)(_N, _M, [[0.0, 0.0, -1.0]]), TypeError,
                  "rays must be a .* tensor or a torchenv.render.raster.Camera, got list"),
    "env batch": (lambda: shade(_N, _M, _R, _E.expand(3, -1, -1, -1)), ValueError,
                  "environment batch 3 does not match the G-buffer batch 2"),
    "env shape": (lambda: shade(_N, _M, _R, torch.rand(1, 3, 8, 8)), ValueError, r"\(B, C, H, 2H\)"),
    "env empty": (lambda: shade(_N, _M, _R, []), ValueError, "environment pyramid is an empty list"),
    "env device": (lambda: shade(_N, _M, _R, torch.empty(1, 3, 8, 16, device="meta")), ValueError,
                   "environment is on meta but the G-buffer on cpu"),
    "gbuffer device": (lambda: shade(_N, _M, _R.to("meta"), _E), ValueError,
                       "normal, mask and rays must be on one device"),
    "base colour": (lambda: shade(_N, _M, _R, _E, fresnel=True, base_color=(0.5, 0.5)), ValueError,
                    r"base_color must have one value per channel \(3\), got shape \(2,\)"),
    "base colour type": (lambda: DeferredShading(_E, base_color="grey"), ValueError,
                         r"base_color\[0\] must be a finite number, got 'g'"),
    "f0": (lambda: shade(_N, _M, _R, _E, fresnel=True, f0=1.5), ValueError,
           r"f0 must be a finite number in \[0.0, 1.0\]"),
    "bias": (lambda: DeferredShading(_E, lod="bias", bias=math.nan), ValueError, "bias must be a finite number"),
    "env type": (lambda: DeferredShading("sky.exr"), TypeError, "env must be a ShadingEnvironment or a map tensor"),
    "no env": (lambda: ShadingEnvironment(), ValueError, "needs an equirect map, a cube map or both"),
}


@pytest.mark.parametrize("case", ERRORS)
def test_errors_name_what_was_expected(case):
    call, exc, match = ERRORS[case]
    with pytest.raises(exc, match=match):
        call()


# ------------------------------------------------------------------------------------------------ values by hand


def test_mirror_values_by_hand():
    # A 4 x 8 map of texel indices. Looking along V = -Z at the normal +Z: R = V - 2 (V . N) N = +Z, u = 1/4,
    # v = 1/2, the corner of texels (1, 1), (1, 2), (2, 1), (2, 2): 13.5. The normal (0, 1, 1) / sqrt(2):
    # R = +Y, the pole, where the bilinear footprint holds row 0 at columns 7, 0 and across the pole 3, 4: 3.5.
    # The background (mask 0) is E(V) = E(-Z): u = 3/4, the corner of texels (1, 5), (1, 6), (2, 5), (2, 6): 17.5.
    env = torch.arange(32.0, dtype=F64).view(1, 1, 4, 8)
    normal = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=F64).view(1, 3, 1, 2)
    mask = torch.tensor([1.0, 1.0], dtype=F64).view(1, 1, 1, 2)
    rays = torch.tensor([0.0, 0.0, -2.0], dtype=F64).expand(1, 1, 2, 3)
    want = torch.tensor([13.5, 3.5], dtype=F64)
    assert torch.allclose(shade(normal, mask, rays, env)[0, 0, 0], want, rtol=0, atol=1e-12)
    assert torch.allclose(shade(normal, mask * 0, rays, env)[0, 0, 0], torch.full((2,), 17.5, dtype=F64),
                          rtol=0, atol=1e-12)
    # Fresnel at normal incidence: F = f0, so f0 E(R) + (1 - f0) base = 0.1 * 13.5 + 0.9 * 0.5 = 1.8.
    fres = DeferredShading(env, fresnel=True, f0=0.1, base_color=(0.5,))(normal[..., :1], mask[..., :1],
                                                                          rays[:, :, :1])
    assert torch.allclose(fres, torch.tensor(1.8, dtype=F64), rtol=0, atol=1e-12)
    # A half-covered pixel blends surface and background: (13.5 + 17.5) / 2.
    half = shade(normal[..., :1], mask[..., :1] * 0.5, rays[:, :, :1], env)
    assert torch.allclose(half, torch.tensor(15.5, dtype=F64), rtol=0, atol=1e-12)
