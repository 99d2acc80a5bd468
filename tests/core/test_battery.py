"""Kornia's test battery for every public layer of ``torchenv.core``, one table of layers -> factories.

For each layer: smoke, output shapes over batch/channel/size combinations (B = 0 included), batch broadcasting
where it is supported, errors with their messages, non-contiguous inputs, float64 ``gradcheck`` at points off
the kinks of bilinear filtering, module == function, and values worked out by hand from docs/conventions.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from torchenv.core.conversion import CubeToEquirect, EquirectToCube, cube_to_equirect, equirect_to_cube
from torchenv.core.finite import NonFiniteError
from torchenv.core.geometry import cube_to_dir, uv_to_dir
from torchenv.core.lod import ObjectMipLevel, PixelLod, pixel_lod
from torchenv.core.mip import CubeMipChain, PoleAwareMipPyramid, cube_mip_chain, pole_aware_pyramid
from torchenv.core.sampling import CubeSample, RadialSample, cube_sample, prepare_texture, radial_sample
from torchenv.testing import assert_same_lookup

F64 = torch.float64
OUT_HW = (3, 5)  # the size of the direction images looked up


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _map(b: int, c: int, h: int, g: torch.Generator, dtype=torch.float32) -> Tensor:
    return torch.rand(b, c, h, 2 * h, generator=g, dtype=dtype)


def _cube(b: int, c: int, s: int, g: torch.Generator, dtype=torch.float32) -> Tensor:
    return torch.rand(b, 6, c, s, s, generator=g, dtype=dtype)


def _dirs(b: int, g: torch.Generator, dtype=torch.float32, hw: tuple[int, int] = OUT_HW) -> Tensor:
    return torch.randn(b, *hw, 3, generator=g, dtype=dtype)


def _outputs(out: Any) -> list[Tensor]:
    """A layer's output as a list of tensors (pyramids are lists already)."""
    return list(out) if isinstance(out, list | tuple) else [out]


def _strided(x: Tensor) -> Tensor:
    """``x`` with the same values in a non-contiguous layout (every other element of a wider buffer)."""
    wide = x.new_zeros(*x.shape[:-1], 2 * x.shape[-1])
    wide[..., ::2] = x
    return wide[..., ::2]


def _off_kink(coord: Tensor, margin: float = 0.1) -> Tensor:
    """Whether texel coordinates stay ``margin`` texels away from texel centres, where bilinear filtering kinks."""
    frac = torch.frac(coord - 0.5)
    return (frac > margin) & (frac < 1 - margin)


def equirect_dirs_off_kinks(n: int, heights: tuple[int, ...], g: torch.Generator) -> Tensor:
    """``n`` float64 directions (lengths 0.5-2) away from the texel centres of maps of every height in ``heights``."""
    u, v = torch.rand(2, 64 * n, generator=g, dtype=F64)
    uv = torch.stack([u, 0.1 + 0.8 * v], -1)  # away from the poles, where every tap is across the pole
    ok = torch.ones(uv.shape[0], dtype=torch.bool)
    for h in heights:
        ok &= _off_kink(uv[:, 0] * 2 * h) & _off_kink(uv[:, 1] * h)
    uv = uv[ok][:n]
    assert uv.shape[0] == n
    return uv_to_dir(uv) * (0.5 + 1.5 * torch.rand(n, 1, generator=g, dtype=F64))


def cube_dirs_off_kinks(n: int, sizes: tuple[int, ...], g: torch.Generator) -> Tensor:
    """``n`` float64 directions inside the faces (``s, t`` in [0.15, 0.85]) away from every level's texel centres."""
    st = 0.15 + 0.7 * torch.rand(64 * n, 2, generator=g, dtype=F64)
    ok = torch.ones(st.shape[0], dtype=torch.bool)
    for s in sizes:
        ok &= _off_kink(st[:, 0] * s) & _off_kink(st[:, 1] * s)
    st = st[ok][:n]
    assert st.shape[0] == n
    face = torch.randint(0, 6, (n,), generator=g)
    return cube_to_dir(face, st) * (0.5 + 1.5 * torch.rand(n, 1, generator=g, dtype=F64))


def _lod_off_kinks(b: int, g: torch.Generator) -> Tensor:
    """Levels in (0.1, 0.6) + {0, 1}: with the bias 0.25 used below, never an integer (trilinear's kinks)."""
    frac = 0.1 + 0.5 * torch.rand(b, *OUT_HW, generator=g, dtype=F64)
    return frac + torch.randint(0, 2, (b, *OUT_HW), generator=g).to(F64)


# ------------------------------------------------------------------------------------------------ the table


@dataclass(frozen=True)
class Layer:
    """A public layer: its function and module forms, inputs, output shapes and what gradcheck differentiates.

    ``inputs(b, c, s, g)`` makes float32 inputs (a batch ``b`` of ``c`` channels, maps of size ``s``);
    ``shapes(b, c, s)`` the output shapes; ``grad_inputs(g)`` tiny float64 inputs whose ``wrt`` entries are
    differentiated (chosen off the kinks of the filtering).
    """

    function: Callable[..., Any] | None
    module: Callable[[], nn.Module]
    inputs: Callable[[int, int, int, torch.Generator], tuple[Tensor, ...]]
    shapes: Callable[[int, int, int], list[tuple[int, ...]]]
    grad_inputs: Callable[[torch.Generator], tuple[Tensor, ...]]
    wrt: tuple[int, ...]
    forward: Callable[..., Any] = lambda m, *x: m(*x)  # how the module takes the inputs


def _lookup_shapes(b: int, c: int, s: int) -> list[tuple[int, ...]]:
    return [(b, c, *OUT_HW)]


def _texture(prepared: bool, kind: str) -> Callable[[Any], Any]:
    """The texture argument: the map or pyramid as given, or its caller-held ``PreparedTexture``."""
    return (lambda t: prepare_texture(t, kind)) if prepared else (lambda t: t)


def _radial(mode: str, prepared: bool = False) -> Layer:
    tex = _texture(prepared, "equirect")
    return Layer(
        function=lambda t, d: radial_sample(tex(t), d, mode),
        module=lambda: RadialSample(mode),
        forward=lambda m, t, d: m(tex(t), d),
        inputs=lambda b, c, s, g: (_map(b, c, s, g), _dirs(b, g)),
        shapes=_lookup_shapes,
        grad_inputs=lambda g: (_map(1, 2, 4, g, F64), equirect_dirs_off_kinks(6, (4,), g).view(1, 2, 3, 3)),
        wrt=(0,) if mode == "nearest" else (0, 1),
    )


def _radial_mip(mode: str, prepared: bool = False) -> Layer:
    # Inputs: three levels, the directions and a per-pixel level; the bias is a module/function option.
    tex = _texture(prepared, "equirect")

    def inputs(b, c, s, g):
        return (*[_map(b, c, s >> k, g) for k in range(3)], _dirs(b, g), _lod_off_kinks(b, g).float())

    def grad_inputs(g):
        levels = [_map(1, 2, 8 >> k, g, F64) for k in range(3)]
        return (*levels, equirect_dirs_off_kinks(15, (8, 4, 2), g).view(1, *OUT_HW, 3), _lod_off_kinks(1, g))

    return Layer(
        function=lambda t0, t1, t2, d, lod: radial_sample(tex([t0, t1, t2]), d, mode, lod, bias=0.25),
        module=lambda: RadialSample(mode, bias=0.25),
        forward=lambda m, t0, t1, t2, d, lod: m(tex([t0, t1, t2]), d, lod),
        inputs=inputs,
        shapes=_lookup_shapes,
        grad_inputs=grad_inputs,
        wrt=(0, 1, 2, 3, 4) if mode == "linear-mipmap-linear" else (0, 1, 2, 3),
    )


def _cube_lookup(mode: str) -> Layer:
    return Layer(
        function=lambda c, d: cube_sample(c, d, mode),
        module=lambda: CubeSample(mode),
        inputs=lambda b, c, s, g: (_cube(b, c, s, g), _dirs(b, g)),
        shapes=_lookup_shapes,
        grad_inputs=lambda g: (_cube(1, 2, 3, g, F64), cube_dirs_off_kinks(6, (3,), g).view(1, 2, 3, 3)),
        wrt=(0,) if mode == "nearest" else (0, 1),
    )


def _cube_mip(prepared: bool = False) -> Layer:
    mode, tex = "linear-mipmap-linear", _texture(prepared, "cube")

    def inputs(b, c, s, g):
        return (*[_cube(b, c, s >> k, g) for k in range(3)], _dirs(b, g), _lod_off_kinks(b, g).float())

    def grad_inputs(g):
        levels = [_cube(1, 1, 8 >> k, g, F64) for k in range(3)]
        return (*levels, cube_dirs_off_kinks(15, (8, 4, 2), g).view(1, *OUT_HW, 3), _lod_off_kinks(1, g))

    return Layer(
        function=lambda c0, c1, c2, d, lod: cube_sample(tex([c0, c1, c2]), d, mode, lod, bias=0.25),
        module=lambda: CubeSample(mode, bias=0.25),
        forward=lambda m, c0, c1, c2, d, lod: m(tex([c0, c1, c2]), d, lod),
        inputs=inputs,
        shapes=_lookup_shapes,
        grad_inputs=grad_inputs,
        wrt=(0, 1, 2, 3, 4),
    )


def _to_equirect(mode: str) -> Layer:
    return Layer(
        function=lambda c: cube_to_equirect(c, 5, mode),
        module=lambda: CubeToEquirect(5, mode),
        inputs=lambda b, c, s, g: (_cube(b, c, s, g),),
        shapes=lambda b, c, s: [(b, c, 5, 10)],
        grad_inputs=lambda g: (_cube(1, 1, 2, g, F64),),
        wrt=(0,),
    )


def _to_cube(mode: str) -> Layer:
    return Layer(
        function=lambda e: equirect_to_cube(e, 3, mode),
        module=lambda: EquirectToCube(3, mode),
        inputs=lambda b, c, s, g: (_map(b, c, s, g),),
        shapes=lambda b, c, s: [(b, 6, c, 3, 3)],
        grad_inputs=lambda g: (_map(1, 1, 3, g, F64),),
        wrt=(0,),
    )


def _lod(mode: str) -> Layer:
    return Layer(
        function=lambda d: pixel_lod(d, 64, bias=0.5, mode=mode),
        module=lambda: PixelLod(64, bias=0.5, mode=mode),
        inputs=lambda b, c, s, g: (_dirs(b, g, hw=(s, s + 1)),),
        shapes=lambda b, c, s: [(b, s, s + 1)],
        # Directions near +X (the seam of "uv" lies at -X), turning smoothly: no neighbour pair ties in max().
        grad_inputs=lambda g: (torch.tensor([1.0, 0.0, 0.0], dtype=F64)
                               + 0.3 * torch.randn(1, 3, 4, 3, generator=g, dtype=F64),),
        wrt=(0,),
    )


def _smooth_normals(b: int, h: int, w: int, g: torch.Generator, dtype=torch.float32) -> Tensor:
    """Normals ``(B, 3, h, w)`` of a bump seen from +Z: neighbouring angles well under ``max_jump``."""
    ys, xs = torch.meshgrid(torch.linspace(-0.5, 0.5, h, dtype=dtype), torch.linspace(-0.6, 0.6, w, dtype=dtype),
                            indexing="ij")
    n = torch.stack([xs, ys, torch.ones_like(xs)]).expand(b, 3, h, w)
    return n + 0.05 * torch.randn(b, 3, h, w, generator=g, dtype=dtype)


def _mask(b: int, h: int, w: int, g: torch.Generator) -> Tensor:
    return (torch.rand(b, 1, h, w, generator=g) > 0.2).float()


LAYERS: dict[str, Layer] = {
    "radial_sample/nearest": _radial("nearest"),
    "radial_sample/bilinear": _radial("bilinear"),
    "radial_sample/linear-mipmap-nearest": _radial_mip("linear-mipmap-nearest"),
    "radial_sample/linear-mipmap-linear": _radial_mip("linear-mipmap-linear"),
    "radial_sample/bilinear/prepared": _radial("bilinear", prepared=True),
    "radial_sample/linear-mipmap-linear/prepared": _radial_mip("linear-mipmap-linear", prepared=True),
    "cube_sample/nearest": _cube_lookup("nearest"),
    "cube_sample/bilinear": _cube_lookup("bilinear"),
    "cube_sample/linear-mipmap-linear": _cube_mip(),
    "cube_sample/linear-mipmap-linear/prepared": _cube_mip(prepared=True),
    "cube_to_equirect/bilinear": _to_equirect("bilinear"),
    "cube_to_equirect/area": _to_equirect("area"),
    "equirect_to_cube/bilinear": _to_cube("bilinear"),
    "equirect_to_cube/area": _to_cube("area"),
    "pole_aware_pyramid": Layer(
        function=lambda e: pole_aware_pyramid(e, sigma=0.75),
        module=lambda: PoleAwareMipPyramid(sigma=0.75),
        inputs=lambda b, c, s, g: (_map(b, c, s, g),),
        shapes=lambda b, c, s: [(b, c, s >> k, 2 * (s >> k)) for k in range(int(math.log2(s)) + 1)],
        grad_inputs=lambda g: (_map(1, 1, 4, g, F64),),
        wrt=(0,),
    ),
    "cube_mip_chain": Layer(
        function=lambda c: cube_mip_chain(c, levels=2),
        module=lambda: CubeMipChain(levels=2),
        inputs=lambda b, c, s, g: (_cube(b, c, s, g),),
        shapes=lambda b, c, s: [(b, 6, c, s, s), (b, 6, c, s // 2, s // 2)],
        grad_inputs=lambda g: (_cube(1, 1, 2, g, F64),),
        wrt=(0,),
    ),
    "pixel_lod/arc": _lod("arc"),
    "pixel_lod/uv": _lod("uv"),
    "ObjectMipLevel": Layer(
        function=None,  # a module only
        module=lambda: ObjectMipLevel(64, bias=0.5),
        inputs=lambda b, c, s, g: (_smooth_normals(b, s, s + 1, g), _mask(b, s, s + 1, g)),
        shapes=lambda b, c, s: [(b,)],
        grad_inputs=lambda g: (_smooth_normals(2, 3, 4, g, F64), torch.ones(2, 1, 3, 4, dtype=F64)),
        wrt=(0,),
    ),
}
WITH_FUNCTION = [name for name, layer in LAYERS.items() if layer.function is not None]


def _call(layer: Layer, *inputs: Tensor) -> Any:
    return layer.function(*inputs) if layer.function is not None else layer.forward(layer.module(), *inputs)


# ------------------------------------------------------------------------------------------------ the battery


@pytest.mark.parametrize("name", LAYERS)
def test_smoke(name):
    layer = LAYERS[name]
    module = layer.module()
    assert isinstance(module, nn.Module)
    repr(module)
    outs = _outputs(layer.forward(module, *layer.inputs(2, 3, 4, _gen())))
    assert all(t.dtype == torch.float32 and torch.isfinite(t).all() for t in outs)


def _shape_cases():
    for name in LAYERS:
        for b, c, s in ((1, 1, 4), (3, 2, 8), (0, 3, 4)):
            yield pytest.param(name, b, c, s, id=f"{name}-{b}-{c}-{s}")


@pytest.mark.parametrize("name, b, c, s", list(_shape_cases()))
def test_output_shapes(name, b, c, s):
    layer = LAYERS[name]
    inputs = layer.inputs(b, c, s, _gen(1))
    for out in (_call(layer, *inputs), layer.forward(layer.module(), *inputs)):
        assert [tuple(t.shape) for t in _outputs(out)] == layer.shapes(b, c, s)


@pytest.mark.parametrize("name", LAYERS)
def test_float64_in_float64_out(name):
    layer = LAYERS[name]
    inputs = [x.double() for x in layer.inputs(2, 2, 4, _gen(2))]
    assert all(t.dtype == F64 for t in _outputs(_call(layer, *inputs)))


@pytest.mark.parametrize("name", LAYERS)
def test_non_contiguous_inputs_give_the_same_result(name):
    layer = LAYERS[name]
    inputs = layer.inputs(2, 3, 8, _gen(3))
    strided = [_strided(x) for x in inputs]
    assert not any(x.is_contiguous() for x in strided)
    for got, want in zip(_outputs(_call(layer, *strided)), _outputs(_call(layer, *inputs)), strict=True):
        assert torch.equal(got, want)


@pytest.mark.parametrize("name", WITH_FUNCTION)
def test_module_equals_function(name):
    layer = LAYERS[name]
    inputs = layer.inputs(2, 3, 8, _gen(4))
    module = layer.module()
    for _ in range(2):  # and again: a module may keep state between calls (a padded atlas)
        got = _outputs(layer.forward(module, *inputs))
        for a, b in zip(got, _outputs(layer.function(*inputs)), strict=True):
            assert torch.equal(a, b)


@pytest.mark.parametrize("name", LAYERS)
def test_gradcheck_float64(name):
    layer = LAYERS[name]
    inputs = list(layer.grad_inputs(_gen(5)))
    for i in layer.wrt:
        inputs[i] = inputs[i].clone().requires_grad_()

    def fn(*diff: Tensor) -> tuple[Tensor, ...]:
        args = list(inputs)
        for i, x in zip(layer.wrt, diff, strict=True):
            args[i] = x
        return tuple(_outputs(_call(layer, *args)))

    assert torch.autograd.gradcheck(fn, tuple(inputs[i] for i in layer.wrt))


@pytest.mark.parametrize("name", [n for n in LAYERS if n.endswith("/prepared")])
def test_a_prepared_texture_gives_the_result_of_its_map(name):
    prepared, plain = LAYERS[name], LAYERS[name.removesuffix("/prepared")]
    inputs = plain.inputs(2, 3, 8, _gen(9))
    assert torch.equal(prepared.function(*inputs), plain.function(*inputs))


# ------------------------------------------------------------------------------------------------ broadcasting


@pytest.mark.parametrize("sampler, tex", [
    (radial_sample, lambda b, g: _map(b, 2, 4, g)),
    (cube_sample, lambda b, g: _cube(b, 2, 4, g)),
])
def test_a_batch_of_one_broadcasts_on_either_side(sampler, tex):
    g = _gen(6)
    maps, dirs = tex(3, g), _dirs(3, g)
    one_map = sampler(maps[:1], dirs)
    one_dirs = sampler(maps, dirs[:1])
    assert one_map.shape == one_dirs.shape == (3, 2, *OUT_HW)
    for k in range(3):
        assert_same_lookup(one_map[k], sampler(maps[:1], dirs[k:k + 1])[0])
        assert_same_lookup(one_dirs[k], sampler(maps[k:k + 1], dirs[:1])[0])
    assert sampler(maps[:1], dirs[:0]).shape == (0, 2, *OUT_HW)  # 1 broadcasts to an empty batch too


# ------------------------------------------------------------------------------------------------ errors

_T, _D, _C = torch.rand(1, 3, 8, 16), torch.randn(1, 2, 2, 3), torch.rand(1, 6, 3, 4, 4)
_INT_T, _INT_D = torch.zeros(1, 3, 8, 16, dtype=torch.int32), torch.zeros(1, 2, 2, 3, dtype=torch.int64)
_META_D = torch.empty(1, 2, 2, 3, device="meta")

ERRORS = {
    # samplers
    "radial width": (lambda: radial_sample(torch.rand(1, 3, 8, 15), _D), ValueError,
                     r"tex must be \(B, C, H, 2H\).*got shape \(1, 3, 8, 15\)"),
    "radial rank": (lambda: radial_sample(torch.rand(3, 8, 16), _D), ValueError, r"tex must be \(B, C, H, 2H\)"),
    "radial dtype": (lambda: radial_sample(_INT_T, _D), TypeError, "tex must be a floating tensor.*torch.int32"),
    "radial dirs dtype": (lambda: radial_sample(_T, _INT_D), TypeError, "dirs must be a floating tensor.*int64"),
    "radial dirs type": (lambda: radial_sample(_T, [[0.0, 1.0, 0.0]]), TypeError, "dirs must be a torch.Tensor"),
    "radial dirs shape": (lambda: radial_sample(_T, torch.randn(1, 2, 2, 2)), ValueError,
                          r"dirs must be \(B, h, w, 3\), got shape \(1, 2, 2, 2\)"),
    "radial batch": (lambda: radial_sample(_T.expand(2, -1, -1, -1), _D.expand(3, -1, -1, -1)), ValueError,
                     "dirs batch 3 does not match the texture batch 2"),
    "radial mode": (lambda: radial_sample(_T, _D, "cubic"), ValueError, "mode must be one of .*got 'cubic'"),
    "radial module mode": (lambda: RadialSample("cubic"), ValueError, "mode must be one of .*got 'cubic'"),
    "radial device": (lambda: radial_sample(_T, _META_D), ValueError, "dirs is on meta but the texture is on cpu"),
    "radial empty pyramid": (lambda: radial_sample([], _D), ValueError, "tex pyramid is an empty list"),
    "radial pyramid channels": (lambda: radial_sample([_T, torch.rand(1, 2, 4, 8)], _D, "linear-mipmap-linear"),
                                ValueError, "tex level 1 has 2 channels, level 0 has 3"),
    "radial pyramid order": (lambda: radial_sample([torch.rand(1, 3, 4, 8), _T], _D, "linear-mipmap-linear"),
                             ValueError, "finest to coarsest; level 1 is larger"),
    "radial lod shape": (lambda: radial_sample(_T, _D, "linear-mipmap-linear", lod=torch.zeros(1, 3, 3)),
                         ValueError, r"lod must be a float, \(B,\) or \(B, h, w\) = \(1, 2, 2\)"),
    "radial lod type": (lambda: radial_sample(_T, _D, "linear-mipmap-linear", lod="2"), TypeError,
                        "lod must be None, a number or a tensor"),
    "radial bias": (lambda: RadialSample(bias=math.nan), ValueError, "bias must be a finite number"),
    "cube faces": (lambda: cube_sample(torch.rand(1, 5, 3, 4, 4), _D), ValueError,
                   r"cube must be \(B, 6, C, S, S\), got shape \(1, 5, 3, 4, 4\)"),
    "cube square": (lambda: cube_sample(torch.rand(1, 6, 3, 4, 5), _D), ValueError, "cube faces must be square"),
    "cube dtype": (lambda: cube_sample(_C.to(torch.int16), _D), TypeError, "cube must be a floating tensor"),
    "cube mode": (lambda: CubeSample("trilinear"), ValueError, "mode must be one of .*got 'trilinear'"),
    "cube device": (lambda: cube_sample(_C, _META_D), ValueError, "dirs is on meta but the texture is on cpu"),
    "prepared kind": (lambda: prepare_texture(_T, "sphere"), ValueError,
                      "kind must be one of 'equirect', 'cube', got 'sphere'"),
    "prepared cube for radial": (lambda: radial_sample(prepare_texture(_C, "cube"), _D), ValueError,
                                 "radial_sample needs a 'equirect' texture, got a prepared 'cube' one"),
    "prepared map for cube": (lambda: CubeSample()(prepare_texture(_T), _D), ValueError,
                              "cube_sample needs a 'cube' texture, got a prepared 'equirect' one"),
    "prepared is immutable": (lambda: setattr(prepare_texture(_T), "levels", ()), AttributeError,
                              "a PreparedTexture is immutable"),
    # conversion
    "c2e shape": (lambda: cube_to_equirect(torch.rand(1, 3, 4, 4), 4), ValueError, r"cube must be \(B, 6, C, S, S\)"),
    "c2e dtype": (lambda: cube_to_equirect(_C.int(), 4), TypeError, "cube must be a floating tensor"),
    "c2e height": (lambda: cube_to_equirect(_C, 0), ValueError, "height must be an int >= 1, got 0"),
    "c2e module height": (lambda: CubeToEquirect(2.5), ValueError, "height must be an int >= 1, got 2.5"),
    "c2e mode": (lambda: cube_to_equirect(_C, 4, "nearest"), ValueError,
                 "mode must be one of 'bilinear', 'area', got 'nearest'"),
    "c2e module mode": (lambda: CubeToEquirect(4, "cubic"), ValueError, "mode must be one of"),
    "e2c shape": (lambda: equirect_to_cube(torch.rand(1, 3, 8, 8), 4), ValueError,
                  r"equi must be \(B, C, H, 2H\).*\(1, 3, 8, 8\)"),
    "e2c dtype": (lambda: equirect_to_cube(_INT_T, 4), TypeError, "equi must be a floating tensor"),
    "e2c face size": (lambda: EquirectToCube(-1), ValueError, "face_size must be an int >= 1, got -1"),
    "e2c mode": (lambda: equirect_to_cube(_T, 4, "Area"), ValueError, "mode must be one of .*got 'Area'"),
    "e2c huge": (lambda: equirect_to_cube(_T, 1 << 20), ValueError, "needs about .* of memory"),
    # mips
    "pyramid shape": (lambda: pole_aware_pyramid(torch.rand(1, 3, 8, 15)), ValueError, r"equi must be \(B, C, H, 2H\)"),
    "pyramid dtype": (lambda: pole_aware_pyramid(_INT_T), TypeError, "equi must be a floating tensor"),
    "pyramid sigma": (lambda: PoleAwareMipPyramid(sigma=0.01)(_T), ValueError,
                      r"sigma must be a number in \[0.05, 8\]"),
    "pyramid levels": (lambda: pole_aware_pyramid(_T, levels=5), ValueError,
                       "a map of height 8 has at most 4 levels"),
    "pyramid levels type": (lambda: pole_aware_pyramid(_T, levels=0), ValueError,
                            "levels must be None or an int >= 1, got 0"),
    "pyramid non-finite": (lambda: pole_aware_pyramid(torch.full((1, 1, 4, 8), math.inf)), NonFiniteError,
                           "equi has 0 NaN and 32 inf values"),
    "chain shape": (lambda: cube_mip_chain(torch.rand(1, 6, 3, 4, 2)), ValueError, "cube faces must be square"),
    "chain levels": (lambda: CubeMipChain(levels=4)(_C), ValueError, "a map of height 4 has at most 3 levels"),
    "chain non-finite": (lambda: cube_mip_chain(_C.index_fill(0, torch.tensor([0]), math.nan)), NonFiniteError,
                         "cube has 288 NaN and 0 inf values"),
    # level of detail
    "pixel_lod shape": (lambda: pixel_lod(torch.randn(2, 2, 3), 8), ValueError,
                        r"dirs must be \(B, h, w, 3\), got shape \(2, 2, 3\)"),
    "pixel_lod dtype": (lambda: pixel_lod(_INT_D, 8), TypeError, "dirs must be a floating tensor"),
    "pixel_lod mode": (lambda: pixel_lod(_D, 8, mode="angle"), ValueError, "mode must be one of 'arc', 'uv'"),
    "pixel_lod height": (lambda: PixelLod(0), ValueError, "tex_height must be an int >= 1, got 0"),
    "pixel_lod bias": (lambda: pixel_lod(_D, 8, bias=math.inf), ValueError, "bias must be a finite number"),
    "object layout": (lambda: ObjectMipLevel(8)(torch.randn(1, 4, 4, 3), torch.ones(1, 1, 4, 4)), ValueError,
                      r"dirs must be \(B, 3, h, w\), got shape \(1, 4, 4, 3\)"),
    "object mask": (lambda: ObjectMipLevel(8)(torch.randn(1, 3, 4, 4), torch.ones(1, 4, 4)), ValueError,
                    r"mask must be a \(B, 1, h, w\) = \(1, 1, 4, 4\) tensor, got \(1, 4, 4\)"),
    "object dtype": (lambda: ObjectMipLevel(8)(torch.zeros(1, 3, 4, 4, dtype=torch.long), torch.ones(1, 1, 4, 4)),
                     TypeError, "dirs must be a floating tensor"),
    "object max_jump": (lambda: ObjectMipLevel(8, max_jump=4.0), ValueError, r"max_jump must lie in \(0, pi\]"),
}


@pytest.mark.parametrize("case", ERRORS)
def test_errors_name_what_was_expected(case):
    call, exc, match = ERRORS[case]
    with pytest.raises(exc, match=match):
        call()


# ------------------------------------------------------------------------------------------------ values by hand


def test_radial_bilinear_at_the_seam_by_hand():
    # +X: u = 0 (the image wrap), v = 1/2: on the corner of texels (1, 7), (1, 0), (2, 7), (2, 0) of a 4 x 8 map.
    # +Z: u = 1/4, v = 1/2: the corner of texels (1, 1), (1, 2), (2, 1), (2, 2).
    tex = torch.arange(32.0).view(1, 1, 4, 8)
    d = torch.tensor([[[[2.0, 0.0, 0.0], [0.0, 0.0, 0.5]]]])
    for sample in (radial_sample, RadialSample()):
        out = sample(tex, d)[0, 0, 0]
        assert out.tolist() == [(15 + 8 + 23 + 16) / 4, (9 + 10 + 17 + 18) / 4]


def test_radial_nearest_hits_the_texel_of_its_centre_direction():
    # Texel (i, j) has its centre at u = (j + 1/2) / W, v = (i + 1/2) / H (docs/conventions.md).
    tex = torch.arange(32.0).view(1, 1, 4, 8)
    i, j = torch.meshgrid(torch.arange(4.0), torch.arange(8.0), indexing="ij")
    uv = torch.stack([(j + 0.5) / 8, (i + 0.5) / 4], -1).double()
    d = (uv_to_dir(uv) * 3.0).float()[None]
    assert torch.equal(radial_sample(tex, d, "nearest"), tex)


def test_trilinear_blends_constant_levels_by_lod_plus_bias():
    # Levels of constant 1, 3, 7: level 0.25 + bias 1.0 = 1.25 is 3 + 0.25 (7 - 3) = 4; beyond the last level, 7.
    levels = [torch.full((1, 2, 8 >> k, 16 >> k), float(2 ** (k + 1) - 1)) for k in range(3)]
    d = torch.randn(1, 2, 3, 3, generator=_gen(7))
    out = radial_sample(levels, d, "linear-mipmap-linear", lod=0.25, bias=1.0)
    assert torch.allclose(out, torch.full_like(out, 4.0), rtol=0, atol=1e-6)
    # (bilinear weights of a constant sum to 1 up to float32 rounding)
    last = RadialSample("linear-mipmap-linear")(levels, d, lod=9.0)
    assert torch.allclose(last, torch.full_like(out, 7.0), rtol=0, atol=1e-6)
    nearest_level = radial_sample(levels, d, "linear-mipmap-nearest", lod=torch.tensor([1.4]))
    assert torch.allclose(nearest_level, torch.full_like(out, 3.0), rtol=0, atol=1e-6)


def test_cube_lookup_follows_the_gl_face_table_by_hand():
    # +X face (0): sc = -z, tc = -y. Texel (i, j) = (0, 2) of S = 3: s = 5/6, t = 1/6, so sc = 2/3, tc = -2/3,
    # the direction (1, 2/3, -2/3). -Z face (5): sc = -x, tc = -y; texel (2, 0): s = 1/6, t = 5/6, so
    # sc = -2/3, tc = 2/3, the direction (2/3, -2/3, -1).
    # Bilinear at a texel centre is that texel (in float64: float32 grid rounding mixes in ~1e-6 of a neighbour).
    cube = torch.arange(6 * 9.0, dtype=F64).view(1, 6, 1, 3, 3)
    d = torch.tensor([[[[3.0, 2.0, -2.0], [2.0, -2.0, -3.0]]]], dtype=F64)
    want = torch.tensor([cube[0, 0, 0, 0, 2], cube[0, 5, 0, 2, 0]], dtype=F64)
    assert torch.equal(cube_sample(cube.float(), d.float(), "nearest")[0, 0, 0], want.float())
    assert torch.allclose(CubeSample()(cube, d)[0, 0, 0], want, rtol=0, atol=1e-12)


def test_cube_to_equirect_of_face_constants_by_hand():
    # Face f holds f. H = 4: rows 0 and 3 (colatitude 22.5 / 157.5 degrees) see +Y / -Y; rows 1 and 2 see the
    # side face of their longitude, u = (j + 1/2) / 8: +X, +Z, +Z, -X, -X, -Z, -Z, +X (u = 0 +X, 1/4 +Z, ...).
    cube = torch.arange(6.0).view(1, 6, 1, 1, 1).expand(1, 6, 1, 8, 8)
    side = [0.0, 4, 4, 1, 1, 5, 5, 0]
    want = torch.tensor([[2.0] * 8, side, side, [3.0] * 8]).view(1, 1, 4, 8)
    assert_same_lookup(cube_to_equirect(cube, 4), want)
    ones = torch.ones(2, 6, 3, 5, 5)
    for mode in ("bilinear", "area"):  # a constant map stays constant: the weights are normalised
        assert torch.allclose(CubeToEquirect(6, mode)(ones), torch.ones(2, 3, 6, 12), rtol=0, atol=1e-6)


def test_equirect_to_cube_of_hemispheres_by_hand():
    # Rows 0-3 of an 8 x 16 map hold 1, rows 4-7 hold 0. Every +Y face texel has colatitude < 54.8 degrees,
    # v H < 2.44, so its bilinear taps read rows <= 2: 1. -Y likewise 0. The centre of a side face is on the
    # equator, v H = 4, halfway between rows 3 and 4: 1/2.
    equi = torch.cat([torch.ones(1, 1, 4, 16), torch.zeros(1, 1, 4, 16)], 2)
    cube = equirect_to_cube(equi, 3)[0, :, 0]
    assert torch.equal(cube[2], torch.ones(3, 3)) and torch.equal(cube[3], torch.zeros(3, 3))
    assert torch.allclose(cube[[0, 1, 4, 5], 1, 1], torch.full((4,), 0.5), rtol=0, atol=1e-6)
    ones = torch.ones(1, 2, 8, 16)
    assert torch.allclose(EquirectToCube(4, "area")(ones), torch.ones(1, 6, 2, 4, 4), rtol=0, atol=1e-6)


def test_pyramids_of_constant_maps_are_constant_and_box_means_by_hand():
    equi = torch.full((2, 3, 16, 32), 2.5)
    levels = pole_aware_pyramid(equi)
    assert levels[0] is equi and len(levels) == 5
    for lvl in levels[1:]:  # a normalised filter keeps a constant
        assert torch.allclose(lvl, torch.full_like(lvl, 2.5), rtol=0, atol=1e-5)
    cube = torch.arange(4.0).view(1, 1, 1, 2, 2).expand(1, 6, 2, 2, 2)
    assert torch.equal(cube_mip_chain(cube)[1], torch.full((1, 6, 2, 1, 1), 1.5))  # (0 + 1 + 2 + 3) / 4


def test_level_of_detail_of_a_known_angular_step_by_hand():
    # Neighbouring pixels 4 texels of a 64-row map apart (pi / 16): log2(4) = 2, plus the bias.
    a = math.pi / 16
    j = torch.arange(7, dtype=F64)
    row = torch.stack([torch.cos(j * a), torch.zeros_like(j), torch.sin(j * a)], -1)  # along the equator
    d = row.expand(1, 2, 7, 3)  # two equal rows: no vertical change
    for mode in ("arc", "uv"):
        assert torch.allclose(pixel_lod(d, 64, bias=0.5, mode=mode), torch.full((1, 2, 7), 2.5, dtype=F64))
    level = ObjectMipLevel(64, bias=1.0)(d.permute(0, 3, 1, 2), torch.ones(1, 1, 2, 7))
    assert torch.allclose(level, torch.tensor([3.0], dtype=F64))
    assert torch.equal(pixel_lod(torch.zeros(1, 2, 2, 3), 64), torch.full((1, 2, 2), -16.0))  # the floor
