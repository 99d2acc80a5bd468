"""Prepared textures: caller-held padded atlases, equal to the maps they come from, packed once, immutable."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

import torchenv
import torchenv.core.sampling as sampling
from torchenv._kernels import native
from torchenv.core.mip import cube_mip_chain, pole_aware_pyramid
from torchenv.core.sampling import (
    MODES,
    CubeSample,
    PreparedTexture,
    RadialSample,
    cube_sample,
    prepare_texture,
    radial_sample,
)
from torchenv.render.raster import Camera
from torchenv.render.shading import DeferredShading, ShadingEnvironment, shade
from torchenv.testing.reference import sphere_gbuffer

CAM = Camera.look_at((0.0, 0.3, 3.0), (0.0, 0.0, 0.0))
SAMPLE = {"equirect": radial_sample, "cube": cube_sample}


def _levels(kind: str, g: torch.Generator, batch: int = 1, dtype=torch.float32) -> list[torch.Tensor]:
    """Three levels of odd-ish sizes (a 12 x 24 map has levels 12, 6, 3; a cube 6, 3, 1)."""
    if kind == "equirect":
        return [torch.rand(batch, 3, h, 2 * h, generator=g, dtype=dtype) for h in (12, 6, 3)]
    return [torch.rand(batch, 6, 3, s, s, generator=g, dtype=dtype) for s in (6, 3, 1)]


@pytest.fixture
def builds(monkeypatch) -> dict[str, int]:
    """Counts of the atlas builds (every pad and pack of a lookup goes through one of the two)."""
    count = {"equirect": 0, "cube": 0}
    for kind, name in (("equirect", "_equirect_atlas"), ("cube", "_cube_mip_atlas")):
        build = getattr(sampling, name)

        def counted(levels, build=build, kind=kind):
            count[kind] += 1
            return build(levels)

        monkeypatch.setattr(sampling, name, counted)
    return count


# --------------------------------------------------------------------------------------------- equal results


@pytest.mark.parametrize("path", ["native", "torch"])
@pytest.mark.parametrize("kind", ["equirect", "cube"])
def test_prepared_equals_the_map_in_every_mode(kind: str, path: str) -> None:
    """Bit for bit: the same atlas (level-0 modes read its level-0 block as a view), the same kernel."""
    if path == "native" and not native.available():
        pytest.skip("native kernels unavailable")
    g = torch.Generator().manual_seed(0)
    levels = _levels(kind, g)
    prepared = prepare_texture(levels, kind)
    dirs = torch.randn(2, 9, 7, 3, generator=g).transpose(1, 2)  # a batch of 2 over a map of 1, not contiguous
    dirs[0, 0, :4] = torch.tensor([[0.0, 1, 0], [0, 0, 0], [float("nan"), 1, 0], [-1, 0, -0.0]])
    lods = (None, 0.4, 2.0, torch.rand(2, generator=g) * 2, torch.rand(2, 7, 9, generator=g) * 3 - 0.5)
    fn = SAMPLE[kind]
    with native.disabled() if path == "torch" else torch.no_grad():
        for mode in MODES:
            for lod in lods:
                want = fn(levels, dirs, mode, lod, 0.25)
                assert torch.equal(fn(prepared, dirs, mode, lod, 0.25), want), (mode, lod)
            module = (RadialSample if kind == "equirect" else CubeSample)(mode, 0.25)
            assert torch.equal(module(prepared, dirs, lods[-1]), fn(levels, dirs, mode, lods[-1], 0.25))
        single = prepare_texture(levels[0], kind)  # a single map: its padded map is the atlas
        assert torch.equal(fn(single, dirs), fn(levels[0], dirs))
        assert single.atlas.shape[-1] == levels[0].shape[-1] + 2


@pytest.mark.parametrize("kind", ["equirect", "cube"])
def test_dtypes_batches_and_empty_lookups(kind: str) -> None:
    g = torch.Generator().manual_seed(1)
    fn = SAMPLE[kind]
    dirs = torch.randn(3, 4, 5, 3, generator=g)
    for dtype in (torch.float64, torch.float16):
        levels = _levels(kind, g, batch=3, dtype=dtype)
        prepared = prepare_texture(levels, kind)
        assert prepared.dtype == dtype and prepared.levels[0].dtype == (torch.float32 if dtype == torch.float16
                                                                         else dtype)
        for mode in ("bilinear", "linear-mipmap-linear"):
            got = fn(prepared, dirs, mode, 1.5)
            assert got.dtype == dtype and torch.equal(got, fn(levels, dirs, mode, 1.5))
    empty = fn(prepared, dirs[:, :0], "linear-mipmap-linear", 1.0)
    assert empty.shape == (3, 3, 0, 5) and empty.dtype == torch.float16
    with pytest.raises(ValueError, match="batch"):
        fn(prepared, torch.randn(2, 4, 5, 3))


# --------------------------------------------------------------------------------------------- packed once


def test_lookups_into_a_prepared_texture_never_pack(builds) -> None:
    g = torch.Generator().manual_seed(2)
    pyr, cubes = _levels("equirect", g), _levels("cube", g)
    env, cube_env = prepare_texture(pyr), prepare_texture(cubes, "cube")
    assert builds == {"equirect": 1, "cube": 1}
    dirs = torch.randn(1, 6, 6, 3, generator=g)
    with native.disabled():  # the torch path samples the atlas in every mode
        for _ in range(3):
            for mode in ("bilinear", "linear-mipmap-linear"):
                radial_sample(env, dirs, mode, 1.0)
                RadialSample(mode)(env, dirs, 1.0)
                cube_sample(cube_env, dirs, mode, 1.0)
                CubeSample(mode)(cube_env, dirs, 1.0)
        assert builds == {"equirect": 1, "cube": 1}
        radial_sample(pyr, dirs, "linear-mipmap-linear", 1.0)  # without it, every lookup packs
        cube_sample(cubes, dirs, "linear-mipmap-linear", 1.0)
    assert builds == {"equirect": 2, "cube": 2}
    assert prepare_texture(env) is env and prepare_texture(cube_env, "cube") is cube_env
    assert builds == {"equirect": 2, "cube": 2}


@pytest.mark.parametrize("opts", [dict(lod="pixel"), dict(lod="none"), dict(lookup="orange-book", lod="pixel"),
                                  dict(source="cube", lod="object", bias=1.0), dict(lod="bias", bias=1.5)])
def test_shading_a_stream_of_frames_packs_once(builds, opts) -> None:
    """DeferredShading reads the environment's prepared pyramid: frames pack nothing, and equal shade()."""
    env = ShadingEnvironment(cube=torch.rand(1, 6, 3, 8, 8, generator=torch.Generator().manual_seed(4)))
    normal, mask, rays, _ = sphere_gbuffer(CAM, 20)
    module = DeferredShading(env, **opts)
    kind = "cube" if opts.get("source") == "cube" else "equirect"
    before = dict(builds)
    assert before[kind] == 1  # prepared once, when the module took the environment
    assert DeferredShading(env, **opts).prepared is module.prepared  # the environment keeps it
    with native.disabled():  # the torch path pads even level 0: every frame would pack without it
        frames = [module(normal, mask, rays) for _ in range(3)]
        assert builds == before
        want = shade(normal, mask, rays, env.pyramid(module._kind), **opts)
        assert builds[kind] > before[kind]
        assert torch.equal(shade(normal, mask, rays, module.prepared, **opts), want)
    for frame in frames:
        assert torch.equal(frame, want)
    with torch.no_grad():  # and the fused kernel, where it applies
        assert torch.equal(module(normal, mask, rays), shade(normal, mask, rays, env.pyramid(module._kind), **opts))


def test_shading_environment_prepares_per_kind_and_dtype() -> None:
    env = ShadingEnvironment(equirect=torch.rand(1, 3, 8, 16))
    radial, box, cube = env.prepared("radial"), env.prepared("box"), env.prepared("cube")
    assert (radial.kind, box.kind, cube.kind) == ("equirect", "equirect", "cube")
    assert env.prepared("radial") is radial and radial is not box
    wide = env.prepared("radial", torch.float64)
    assert wide.dtype == torch.float64 and env.prepared("radial", torch.float64) is wide
    assert len(radial.levels) == len(env.pyramid("radial")) == 4
    # A float64 G-buffer shades in float64, as with the pyramid itself.
    normal, mask, rays, _ = sphere_gbuffer(CAM, 12)
    module = DeferredShading(env, lod="pixel")
    got = module(normal.double(), mask.double(), rays.double())
    assert got.dtype == torch.float64
    assert torch.equal(got, shade(normal.double(), mask.double(), rays.double(), env.pyramid("radial"), lod="pixel"))
    with pytest.raises(ValueError, match="reads a prepared 'equirect' texture, got a 'cube' one"):
        shade(normal, mask, rays, cube)  # source="radial" with a cube texture


# --------------------------------------------------------------------------------------------- state


def test_prepared_texture_is_immutable_and_checked() -> None:
    tex = torch.rand(1, 3, 8, 16)
    env = prepare_texture(tex)
    with pytest.raises(AttributeError, match="immutable"):
        env.levels = (torch.zeros(1, 3, 8, 16),)
    with pytest.raises(AttributeError, match="immutable"):
        del env.kind
    assert not hasattr(env, "__dict__")  # nothing can be added either
    d = torch.randn(1, 3, 3, 3)
    first = radial_sample(env, d)
    tex.mul_(2)  # the source changed in place: the atlas is a copy of the old texels; prepare again
    assert torch.equal(radial_sample(prepare_texture(tex), d), 2 * first)
    assert torch.equal(env.atlas[..., 1:-1, 1:-1], tex / 2)
    with pytest.raises(ValueError, match="'equirect' texture, got a prepared 'cube'"):
        radial_sample(prepare_texture(torch.rand(1, 6, 3, 4, 4), "cube"), d)
    with pytest.raises(ValueError, match="'cube' texture, got a prepared 'equirect'"):
        CubeSample()(env, d)
    with pytest.raises(ValueError, match="not 'cube'"):
        prepare_texture(env, "cube")
    with pytest.raises(ValueError, match="kind"):
        prepare_texture(tex, "radial")
    with pytest.raises(ValueError, match=r"\(B, 6, C, S, S\)|cube"):
        prepare_texture(tex, "cube")
    with pytest.raises(ValueError, match="empty"):
        PreparedTexture([])
    assert env.layout == ((0, 0, 16, 8),) and env.device == tex.device and not env.requires_grad
    assert repr(env) == ("PreparedTexture(kind='equirect', levels=1, batch=1, channels=3, size=(8, 16), "
                         "atlas=(10, 18), dtype=float32)")


def test_one_prepared_texture_serves_many_threads() -> None:
    g = torch.Generator().manual_seed(5)
    pyr = pole_aware_pyramid(torch.rand(1, 3, 32, 64, generator=g))
    env = prepare_texture(pyr)
    dirs = [torch.randn(1, 16, 16, 3, generator=g) for _ in range(8)]
    lod = torch.rand(1, 16, 16, generator=g) * 5
    want = [radial_sample(pyr, d, "linear-mipmap-linear", lod) for d in dirs]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda d: radial_sample(env, d, "linear-mipmap-linear", lod), dirs * 3))
    for k, out in enumerate(got):
        assert torch.equal(out, want[k % 8])


# --------------------------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("kind", ["equirect", "cube"])
def test_prepared_from_levels_that_require_grad_keeps_the_graph(kind: str) -> None:
    g = torch.Generator().manual_seed(6)
    levels = [t.requires_grad_() for t in _levels(kind, g, dtype=torch.float64)]
    dirs = torch.randn(1, 4, 4, 3, generator=g, dtype=torch.float64)
    lod = torch.rand(1, 4, 4, generator=g, dtype=torch.float64) * 2
    fn = SAMPLE[kind]
    env = prepare_texture(levels, kind)
    assert env.requires_grad
    got = torch.autograd.grad(fn(env, dirs, "linear-mipmap-linear", lod).sum(), levels)
    want = torch.autograd.grad(fn(levels, dirs, "linear-mipmap-linear", lod).sum(), levels)
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a, b) and a.abs().sum() > 0
    # Made per step from the current levels, as when training the map: gradcheck through prepare + lookup.
    small = tuple(t[..., ::3, ::3].detach().clone().requires_grad_() for t in levels[:2])  # every third texel
    assert torch.autograd.gradcheck(
        lambda *t: fn(prepare_texture(list(t), kind), dirs, "linear-mipmap-linear", lod), small)
    with torch.no_grad():
        frozen = prepare_texture(levels, kind)  # a constant: detached levels, no graph
    assert not frozen.requires_grad and not any(t.requires_grad for t in frozen.levels)
    assert not fn(frozen, dirs, "linear-mipmap-linear", lod).requires_grad


def test_exports_are_listed() -> None:
    assert torchenv.prepare_texture is prepare_texture and torchenv.PreparedTexture is PreparedTexture
    assert {"prepare_texture", "PreparedTexture", "clear_caches"} <= set(torchenv.__all__)
    env = torchenv.prepare_texture(cube_mip_chain(torch.rand(1, 6, 3, 4, 4)), kind="cube")
    assert torchenv.CubeSample("linear-mipmap-nearest")(env, torch.randn(1, 2, 2, 3), 1.0).shape == (1, 3, 2, 2)
