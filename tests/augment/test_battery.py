"""Kornia's test battery for every public layer of ``torchenv.augment``, one table of layers -> factories.

For each: smoke, shapes (B = 0 and unbatched inputs included), errors with their messages, non-contiguous
inputs, float64 ``gradcheck``, module == function (a random layer's output equals its deterministic core on the
draw it recorded, and replays it exactly) and values worked out by hand from the conventions.

kornia draws from torch's global generator: :func:`_seeded` seeds it inside ``torch.random.fork_rng``, so no
test changes the global random state; data comes from local ``torch.Generator``\\ s.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from torchenv.augment import (
    EquirectRotation,
    RandomEnvironmentLighting,
    RandomEquirectRotation,
    RandomPerspectiveView,
    perspective_view,
    rotate_equirect,
    rotation_from_angles,
)
from torchenv.render.shading import shade
from torchenv.testing import assert_same_lookup

F64 = torch.float64
VIEW = (3, 4)  # perspective view size
C = 2  # channels (of the lighting bank, and of the maps where a test does not vary them)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _seeded(fn: Callable[[], Any], seed: int = 0) -> Any:
    """``fn()`` with kornia's (the global) generator seeded here; the global random state is restored after."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return fn()


def _strided(x: Tensor) -> Tensor:
    """``x`` with the same values in a non-contiguous layout (every other element of a wider buffer)."""
    wide = x.new_zeros(*x.shape[:-1], 2 * x.shape[-1])
    wide[..., ::2] = x
    return wide[..., ::2]


def _map(b: int, c: int, h: int, g: torch.Generator, dtype=torch.float32) -> Tensor:
    return torch.rand(b, c, h, 2 * h, generator=g, dtype=dtype)


def _rotations(b: int, g: torch.Generator, dtype=torch.float32) -> Tensor:
    """General rotations (every angle away from 0 and from right angles): never a pure yaw, no texel aligned."""
    angles = (torch.rand(3, b, generator=g, dtype=F64) * 60 + 15) * torch.tensor([[3.0], [-1.0], [1.0]], dtype=F64)
    return rotation_from_angles(*angles).to(dtype)


def _normals(b: int, h: int, w: int, g: torch.Generator, dtype=torch.float32) -> Tensor:
    toward_viewer = torch.tensor([0.0, 0.0, 1.0], dtype=dtype).view(1, 3, 1, 1)
    return torch.randn(b, 3, h, w, generator=g, dtype=dtype) * 0.4 + toward_viewer


# ------------------------------------------------------------------------------------------------ the table


@dataclass(frozen=True)
class Layer:
    """A public layer of ``torchenv.augment`` and its deterministic core.

    ``make(*inputs)`` builds the module; ``run(module, *inputs, params)`` applies it (a fresh draw for
    ``params=None``, else a replay) and returns the output tensor; ``params(module)`` is its last draw;
    ``reference(module, *inputs)`` computes the same output with the function form from that draw.
    ``inputs(b, c, s, g)`` makes float32 inputs, ``shape(b, c, s)`` the output shape; ``grad_inputs(g)`` tiny
    float64 inputs whose ``wrt`` entries are differentiated.
    """

    make: Callable[..., nn.Module]
    run: Callable[..., Tensor]
    params: Callable[[nn.Module], Any]
    reference: Callable[..., Tensor]
    inputs: Callable[[int, int, int, torch.Generator], tuple[Tensor, ...]]
    shape: Callable[[int, int, int], tuple[int, ...]]
    grad_inputs: Callable[[torch.Generator], tuple[Tensor, ...]]
    wrt: tuple[int, ...]


def _fixed_rotation(mode: str) -> Layer:
    return Layer(
        make=lambda x, rot: EquirectRotation(rot, mode, area_samples=2),
        run=lambda m, x, rot, params=None: m(x),
        params=lambda m: None,
        reference=lambda m, x, rot: rotate_equirect(x, rot, mode, area_samples=2),
        inputs=lambda b, c, s, g: (_map(b, c, s, g), _rotations(b, g)),
        shape=lambda b, c, s: (b, c, s, 2 * s),
        grad_inputs=lambda g: (_map(2, 1, 4, g, F64), _rotations(2, g, F64)),
        wrt=(0,) if mode == "nearest" else (0, 1),
    )


def _random_rotation(resample: str, **opts: Any) -> Layer:
    return Layer(
        make=lambda x: RandomEquirectRotation(yaw=180.0, pitch=60.0, roll=30.0, resample=resample, area_samples=2,
                                              **opts),
        run=lambda m, x, params=None: m(x, params=params),
        params=lambda m: m._params,
        reference=lambda m, x: rotate_equirect(x, m.transform_matrix, resample, area_samples=2),
        inputs=lambda b, c, s, g: (_map(b, c, s, g),),
        shape=lambda b, c, s: (b, c, s, 2 * s),
        grad_inputs=lambda g: (_map(2, 1, 4, g, F64),),
        wrt=(0,),
    )


def _view_reference(m: RandomPerspectiveView, x: Tensor) -> Tensor:
    p = m._params
    rot = rotation_from_angles(p["yaw"], p["pitch"], p["roll"])
    return perspective_view(x, rot, p["fov"], VIEW, m.flags["resample"], m.flags["antialias"])[0]


def _lighting_reference(m: RandomEnvironmentLighting, normals: Tensor, mask: Tensor) -> Tensor:
    # The documented formula: the view and the normals turned by R^T = R_Y(yaw)^T, a mirror, no background.
    p = m._params
    out = []
    for k in range(normals.shape[0]):
        zero = torch.zeros(1, dtype=normals.dtype)
        rot_t = rotation_from_angles(p["yaw"][k:k + 1].to(normals.dtype), zero, zero)[0].T
        n = torch.einsum("ij,bjhw->bihw", rot_t, normals[k:k + 1])
        rays = (rot_t @ normals.new_tensor([0.0, 0.0, -1.0])).expand(1, *normals.shape[2:], 3)
        env = m.envs()[int(p["env_index"][k])]
        out.append(shade(n, mask[k:k + 1], rays, env, lod=m.lod, background=False, **m.shading))
    return torch.cat(out) if out else normals.new_zeros(0, m.envs()[0][0].shape[1], *normals.shape[2:])


def _lighting_inputs(b, c, s, g, dtype=torch.float32):
    return _normals(b, s, s + 1, g, dtype), torch.rand(b, 1, s, s + 1, generator=g, dtype=dtype)


def _bank(c: int, g: torch.Generator, dtype=torch.float32) -> list[Tensor]:
    return [torch.rand(c, 8, 16, generator=g, dtype=dtype), torch.rand(1, c, 4, 8, generator=g, dtype=dtype)]


def _lighting(lod: str, **opts: Any) -> Layer:
    return Layer(
        make=lambda n, mask: RandomEnvironmentLighting(_bank(C, _gen(9), n.dtype), lod=lod, **opts),
        run=lambda m, n, mask, params=None: m(n, mask, params=params)[0],
        params=lambda m: m._params,
        reference=_lighting_reference,
        inputs=_lighting_inputs,
        shape=lambda b, c, s: (b, C, s, s + 1),
        grad_inputs=lambda g: _lighting_inputs(2, 1, 3, g, F64),
        wrt=(0, 1),
    )


LAYERS: dict[str, Layer] = {
    "rotate_equirect/bilinear": _fixed_rotation("bilinear"),
    "rotate_equirect/nearest": _fixed_rotation("nearest"),
    "rotate_equirect/area": _fixed_rotation("area"),
    "RandomEquirectRotation/bilinear": _random_rotation("bilinear"),
    "RandomEquirectRotation/area/p=0.5": _random_rotation("area", p=0.5),
    "RandomEquirectRotation/nearest/same_on_batch": _random_rotation("nearest", same_on_batch=True, p=1.0),
    "RandomPerspectiveView/bilinear": Layer(
        make=lambda x: RandomPerspectiveView(VIEW, fov=(50.0, 120.0), roll=20.0),
        run=lambda m, x, params=None: m(x, params=params),
        params=lambda m: m._params,
        reference=_view_reference,
        inputs=lambda b, c, s, g: (_map(b, c, s, g),),
        shape=lambda b, c, s: (b, c, *VIEW),
        grad_inputs=lambda g: (_map(2, 1, 4, g, F64),),
        wrt=(0,),
    ),
    "RandomPerspectiveView/nearest": Layer(
        make=lambda x: RandomPerspectiveView(VIEW, resample="nearest", uniform_sphere=False),
        run=lambda m, x, params=None: m(x, params=params),
        params=lambda m: m._params,
        reference=_view_reference,
        inputs=lambda b, c, s, g: (_map(b, c, s, g),),
        shape=lambda b, c, s: (b, c, *VIEW),
        grad_inputs=lambda g: (_map(2, 1, 4, g, F64),),
        wrt=(0,),
    ),
    "RandomEnvironmentLighting/none": _lighting("none"),
    "RandomEnvironmentLighting/bias/fresnel": _lighting("bias", bias=1.5, fresnel=True, f0=0.2),
}


def _first_call(layer: Layer, inputs: tuple[Tensor, ...], seed: int = 0) -> tuple[nn.Module, Tensor]:
    module = layer.make(*inputs)
    return module, _seeded(lambda: layer.run(module, *inputs), seed)


# ------------------------------------------------------------------------------------------------ the battery


@pytest.mark.parametrize("name", LAYERS)
def test_smoke(name):
    layer = LAYERS[name]
    inputs = layer.inputs(2, C, 4, _gen())
    module, out = _first_call(layer, inputs)
    repr(module)
    assert out.shape == layer.shape(2, C, 4) and out.dtype == torch.float32
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("b, c, s", [(1, 1, 4), (3, 2, 8), (0, 3, 4)])
@pytest.mark.parametrize("name", LAYERS)
def test_output_shapes(name, b, c, s):
    layer = LAYERS[name]
    c = C if "Lighting" in name else c
    inputs = layer.inputs(b, c, s, _gen(1))
    module, out = _first_call(layer, inputs)
    assert out.shape == layer.shape(b, c, s)
    assert layer.reference(module, *inputs).shape == layer.shape(b, c, s)


@pytest.mark.parametrize("name", [n for n in LAYERS if n.startswith(("RandomEquirect", "RandomPerspective"))])
def test_unbatched_input_gets_a_batch_of_one(name):
    layer = LAYERS[name]
    (x,) = layer.inputs(1, 2, 4, _gen(2))
    module, out = _first_call(layer, (x[0],))
    assert out.shape == layer.shape(1, 2, 4)
    assert torch.equal(out, layer.run(module, x, params=layer.params(module)))


@pytest.mark.parametrize("name", LAYERS)
def test_float64_in_float64_out(name):
    layer = LAYERS[name]
    inputs = tuple(x.double() for x in layer.inputs(2, C, 4, _gen(3)))
    assert _first_call(layer, inputs)[1].dtype == F64


@pytest.mark.parametrize("name", LAYERS)
def test_non_contiguous_inputs_give_the_same_result(name):
    layer = LAYERS[name]
    inputs = layer.inputs(2, C, 8, _gen(4))
    strided = tuple(_strided(x) for x in inputs)
    assert not any(x.is_contiguous() for x in strided)
    module, out = _first_call(layer, inputs)
    assert torch.equal(layer.run(module, *strided, params=layer.params(module)), out)
    assert torch.equal(layer.reference(module, *strided), layer.reference(module, *inputs))


@pytest.mark.parametrize("name", LAYERS)
def test_module_equals_function_and_replays_its_draw(name):
    layer = LAYERS[name]
    inputs = layer.inputs(4, C, 8, _gen(5))
    module, out = _first_call(layer, inputs)
    assert_same_lookup(out, layer.reference(module, *inputs))  # the reference looks up item by item
    assert torch.equal(layer.run(module, *inputs, params=layer.params(module)), out)
    assert torch.equal(_first_call(layer, inputs)[1], out)  # the same seed draws the same


@pytest.mark.parametrize("name", LAYERS)
def test_gradcheck_float64(name):
    layer = LAYERS[name]
    inputs = list(layer.grad_inputs(_gen(6)))
    module, _ = _first_call(layer, tuple(inputs))
    params = layer.params(module)  # gradcheck replays one draw
    for i in layer.wrt:
        inputs[i] = inputs[i].clone().requires_grad_()

    def fn(*diff: Tensor) -> Tensor:
        args = list(inputs)
        for i, x in zip(layer.wrt, diff, strict=True):
            args[i] = x
        return layer.run(module, *args, params=params)

    assert torch.autograd.gradcheck(fn, tuple(inputs[i] for i in layer.wrt))


def test_gradcheck_of_the_functions_with_respect_to_rotations_and_fields_of_view():
    g = _gen(7)
    angles = tuple((torch.rand(2, generator=g, dtype=F64) * 80 + 10).requires_grad_() for _ in range(3))
    assert torch.autograd.gradcheck(rotation_from_angles, angles)
    x, rot = _map(2, 1, 4, g, F64), _rotations(2, g, F64).requires_grad_()
    fov = torch.tensor([70.0, 100.0], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda r, f: perspective_view(x, r, f, VIEW)[0], (rot, fov))


# ------------------------------------------------------------------------------------------------ errors

_X = torch.rand(2, 3, 8, 16)
_EYE = torch.eye(3)
_NORMALS, _MASK = _normals(2, 3, 4, _gen(8)), torch.ones(2, 1, 3, 4)

ERRORS = {
    # rotations
    "rotate shape": (lambda: rotate_equirect(torch.rand(1, 3, 16, 16), _EYE), ValueError,
                     r"equi must be \(B, C, H, 2H\).*\(1, 3, 16, 16\)"),
    "rotate dtype": (lambda: rotate_equirect(_X.int(), _EYE), TypeError, "equi must be a floating tensor"),
    "rotation dtype": (lambda: rotate_equirect(_X, torch.eye(3, dtype=torch.int64)), TypeError,
                       "rotation must be a floating tensor"),
    "rotation shape": (lambda: rotate_equirect(_X, torch.eye(3).expand(3, 3, 3)), ValueError,
                       r"rotation must be \(B, 3, 3\) with B = 2, \(1, 3, 3\) or \(3, 3\), got \(3, 3, 3\)"),
    "rotation device": (lambda: rotate_equirect(_X, torch.empty(3, 3, device="meta")), ValueError,
                        "rotation is on meta but equi is on cpu"),
    "rotate mode": (lambda: rotate_equirect(_X, _EYE, "bicubic"), ValueError,
                    "mode must be one of 'bilinear', 'nearest', 'area', got 'bicubic'"),
    "rotate samples": (lambda: rotate_equirect(_X, _EYE, "area", area_samples=0), ValueError,
                       "area_samples must be an int >= 1, got 0"),
    "module mode": (lambda: EquirectRotation(_EYE, "cubic"), ValueError, "mode must be one of"),
    "module rotation": (lambda: EquirectRotation([[1.0, 0, 0]]), TypeError, "rotation must be a torch.Tensor"),
    "random resample": (lambda: RandomEquirectRotation(resample="bicubic"), ValueError,
                        "resample must be one of 'bilinear', 'nearest', 'area', got 'bicubic'"),
    "random range": (lambda: RandomEquirectRotation(pitch=400.0), ValueError, "pitch out of bounds"),
    "random samples": (lambda: RandomEquirectRotation(area_samples=1.5), ValueError, "area_samples must be an int"),
    "random input": (lambda: RandomEquirectRotation(p=1.0)(torch.rand(2, 3, 8, 8)), ValueError,
                     r"RandomEquirectRotation input must be \(B, C, H, 2H\)"),
    # views
    "view fov range": (lambda: perspective_view(_X, _EYE.expand(2, 3, 3), torch.tensor([90.0, 180.0]), VIEW),
                       ValueError, r"fov must be in \(0, 180\) degrees, got \[90.0, 180.0\]"),
    "view shapes": (lambda: perspective_view(_X, _EYE, torch.tensor([90.0, 90.0]), VIEW), ValueError,
                    r"rotation must be \(2, 3, 3\) and fov \(2,\), got \(3, 3\) and \(2,\)"),
    "view size": (lambda: perspective_view(_X, _EYE.expand(2, 3, 3), torch.full((2,), 90.0), (0, 4)), ValueError,
                  "size must be an int >= 1, got 0"),
    "view mode": (lambda: perspective_view(_X, _EYE.expand(2, 3, 3), torch.full((2,), 90.0), VIEW, "area"),
                  ValueError, "mode must be one of 'bilinear', 'nearest', got 'area'"),
    "view huge": (lambda: perspective_view(_X, _EYE.expand(2, 3, 3), torch.full((2,), 90.0), (1 << 20, 1 << 20)),
                  ValueError, "needs about .* of memory"),
    "random view size": (lambda: RandomPerspectiveView((8,)), ValueError, r"size must be \(h, w\), got \(8,\)"),
    "random view fov": (lambda: RandomPerspectiveView(VIEW, fov=(100.0, 60.0)), ValueError,
                        r"fov must be a number or a \(min, max\) range in \(0, 180\) degrees"),
    "random view pitch": (lambda: RandomPerspectiveView(VIEW, pitch=100.0), ValueError,
                          r"pitch must be a number or a \(min, max\) range in \[-90, 90\] degrees"),
    "random view resample": (lambda: RandomPerspectiveView(VIEW, resample="area"), ValueError,
                             "resample must be one of 'bilinear', 'nearest', got 'area'"),
    "random view camera": (lambda: RandomPerspectiveView(VIEW).camera(), RuntimeError, "no views drawn yet"),
    # lighting
    "lighting empty": (lambda: RandomEnvironmentLighting([]), ValueError, "envs is empty"),
    "lighting map": (lambda: RandomEnvironmentLighting([torch.rand(2, 3, 8, 16)]), ValueError,
                     r"envs\[0\] must be one map \(C, H, 2H\) or \(1, C, H, 2H\), got \(2, 3, 8, 16\)"),
    "lighting channels": (lambda: RandomEnvironmentLighting([torch.rand(3, 8, 16), torch.rand(2, 4, 8)]), ValueError,
                          r"envs\[1\] has 2 channels, envs\[0\] has 3"),
    "lighting map shape": (lambda: RandomEnvironmentLighting([torch.rand(3, 8, 8)]), ValueError,
                           r"envs\[0\] must be \(B, C, H, 2H\)"),
    "lighting lod": (lambda: RandomEnvironmentLighting(_X, lod="fast"), ValueError, "lod must be one of"),
    "lighting f0": (lambda: RandomEnvironmentLighting(_X, fresnel=True, f0=2.0), ValueError,
                    r"f0 must be a finite number in \[0.0, 1.0\]"),
    "lighting normals": (lambda: RandomEnvironmentLighting(_X)(_NORMALS[:, :2], _MASK), ValueError,
                         r"normals must be \(B, 3, h, w\), got shape \(2, 2, 3, 4\)"),
    "lighting normals dtype": (lambda: RandomEnvironmentLighting(_X)(_NORMALS.long(), _MASK), TypeError,
                               "normals must be a floating tensor"),
    "lighting mask": (lambda: RandomEnvironmentLighting(_X)(_NORMALS, _MASK[:1]), ValueError,
                      r"mask must be \(2, 1, 3, 4\) like the normals, got \(1, 1, 3, 4\)"),
}


@pytest.mark.parametrize("case", ERRORS)
def test_errors_name_what_was_expected(case):
    call, exc, match = ERRORS[case]
    with pytest.raises(exc, match=match):
        call()


# ------------------------------------------------------------------------------------------------ values by hand


def test_rotations_move_known_columns_by_hand():
    x = torch.rand(2, 3, 8, 16, generator=_gen(10), dtype=F64)
    # A yaw of 90 degrees moves the content left by W / 4 = 4 columns (module docstring): an exact roll.
    yaw = rotation_from_angles(torch.tensor([90.0, -90.0], dtype=F64), torch.zeros(2, dtype=F64),
                               torch.zeros(2, dtype=F64))
    out = rotate_equirect(x, yaw)
    assert torch.equal(out[0], x[0].roll(-4, -1)) and torch.equal(out[1], x[1].roll(4, -1))
    # A pitch of 180 degrees, R_Z(pi): out(x, y, z) = in(-x, -y, z): colatitude -> pi - colatitude (rows flip)
    # and u = atan2(z, x) / 2pi -> 1/2 - u, so out[i, j] = in[H - 1 - i, (W/2 - 1 - j) mod W].
    pitch = rotation_from_angles(torch.zeros(1, dtype=F64), torch.full((1,), 180.0, dtype=F64),
                                 torch.zeros(1, dtype=F64))
    cols = (7 - torch.arange(16)) % 16
    want = x.flip(-2)[..., cols]
    assert torch.allclose(EquirectRotation(pitch)(x), want, rtol=0, atol=1e-12)


def test_views_and_lighting_look_where_the_conventions_say_by_hand():
    # A 4 x 8 map of texel indices. The viewer looks along -X (u = 1/2, v = 1/2): the corner of texels (1, 3),
    # (1, 4), (2, 3), (2, 4), 15.5; a yaw of 90 degrees turns it right, to -Z (u = 3/4): (1, 5)...(2, 6), 17.5.
    env = torch.arange(32.0, dtype=F64).view(1, 1, 4, 8)
    zero = torch.zeros(2, dtype=F64)
    rot = rotation_from_angles(torch.tensor([0.0, 90.0], dtype=F64), zero, zero)
    views, intr, _ = perspective_view(env.expand(2, -1, -1, -1), rot, torch.tensor([90.0, 90.0], dtype=F64), (1, 1))
    assert torch.allclose(views.flatten(), torch.tensor([15.5, 17.5], dtype=F64), rtol=0, atol=1e-12)
    assert torch.allclose(intr[:, 0, 0], torch.tensor([0.5, 0.5], dtype=F64), rtol=1e-15)  # (w / 2) / tan(45 deg)
    # Lighting: the normal +Z reflects the view -Z to +Z (u = 1/4): (1, 1)...(2, 2), 13.5; turned by a yaw of
    # 90 degrees, env'(r) = env(R^T r) with R^T (+Z) = -X: 15.5.
    normal = torch.tensor([0.0, 0.0, 1.0], dtype=F64).view(1, 3, 1, 1)
    mask = torch.ones(1, 1, 1, 1, dtype=F64)
    for yaw, want in ((0.0, 13.5), (90.0, 15.5)):
        light = RandomEnvironmentLighting(env, yaw=(yaw, yaw))
        img, params = _seeded(lambda light=light: light(normal, mask))
        assert params["env_index"].tolist() == [0] and params["yaw"].tolist() == [yaw]
        assert torch.allclose(img.flatten(), torch.tensor([want], dtype=F64), rtol=0, atol=1e-12)
