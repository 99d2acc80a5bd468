"""Other tools' frames (``torchenv.core.frames``) against each tool's published lookup formula.

Each tool's formula is written here again from its source, in float64 (Cycles' ``direction_to_equirectangular``
and ``direction_to_mirrorball``, Mitsuba 3's ``envmap`` ``direction_to_uv`` / ``eval_spectrum``, pbrt-v4's
``EqualAreaSphereToSquare`` with ``LookupNearest``, Unity's ``ToRadialCoords``, Unreal's ``DirectionToLongLat``
after ``TransformSideToWorldSpace``, three.js's ``equirectUv`` and its ``flipEnvMap`` cube lookup, the GL cube
table), with the world conversion each tool pairs with. A map converted for a tool, read by that formula along
``M d``, must give what torchenv's lookup of the original gives along ``d``: texel for texel where the
conversion is a permutation, exactly for content the lookups reproduce (Mitsuba), to second order where it
resamples (Blender's mirror ball).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch
from torch.autograd import gradcheck

from torchenv.core.frames import FRAME_NAMES, FRAMES, ConvertFrame, convert_frame, frame_matrix, frame_rotation
from torchenv.core.metrics import psnr
from torchenv.core.projection import PROJECTIONS, projection_sample
from torchenv.core.sampling import radial_sample

F64 = torch.float64
PI = math.pi


def _unit(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=-1)


def _rand(*shape: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=F64)


# ----------------------------------------------------------------------------- the world conversions (d_tool = M d)


def _world(tool: str, d: torch.Tensor) -> torch.Tensor:
    x, y, z = d.unbind(-1)
    return {
        "torchenv": lambda: d,
        "blender": lambda: torch.stack([x, -z, y], -1),  # glTF exporter: glTF (x, y, z) = Blender (x, z, -y)
        "mitsuba": lambda: d,  # +Y up, right-handed
        "pbrt": lambda: torch.stack([x, -z, y], -1),  # Blender's coordinates
        "unity": lambda: torch.stack([-x, y, z], -1),  # UnityGLTF / glTFast: flip X
        "unreal": lambda: torch.stack([x, z, y], -1),  # Unreal's glTF importer: ConvertVec3 {X, Z, Y}
        "threejs": lambda: d,
        "opengl": lambda: d,
    }[tool]()


# ----------------------------------------------------------------------------- the tools' equirect lookups


def _equirect_uv(tool: str, dt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u, v)`` of tool-world unit directions, ``v`` measured from the image's top row down."""
    x, y, z = dt.unbind(-1)
    if tool == "torchenv":
        u, v = torch.atan2(z, x) / (2 * PI), torch.acos(y) / PI
    elif tool == "blender":  # range (-2pi, pi, -pi, pi); Blender's v runs up from the bottom row
        u = (torch.atan2(y, x) - PI) / (-2 * PI)
        v = 1 - (torch.acos(z) - PI) / (-PI)
    elif tool == "mitsuba":
        u, v = torch.atan2(x, -z) / (2 * PI), torch.acos(y) / PI
    elif tool == "unity":  # float2(0.5, 1.0) - (longitude, latitude) * (0.5 / pi, 1 / pi); v up
        u = 0.5 - torch.atan2(z, x) * (0.5 / PI)
        v = 1 - (1.0 - torch.acos(y) / PI)
    elif tool == "unreal":  # DirectionToLongLat of (X, Z, Y): the texel of cube direction g reads (g_x, g_z, g_y)
        lx, ly, lz = x, z, y
        u, v = (1 + torch.atan2(lx, -lz) / PI) / 2, torch.acos(ly) / PI
    elif tool == "threejs":  # equirectUv; flipY puts the image's top row at v = 1
        u = torch.atan2(z, x) / (2 * PI) + 0.5
        v = 1 - (torch.asin(y.clamp(-1, 1)) / PI + 0.5)
    else:
        raise KeyError(tool)
    return u - torch.floor(u), v


def _nearest_equirect(tex: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``(C, N)``: the texel holding ``(u, v)`` (rows from the top)."""
    h, w = tex.shape[-2:]
    col = (u * w).floor().long().remainder(w)
    row = (v * h).floor().long().clamp(0, h - 1)
    return tex[0][:, row, col]


EQUIRECT_TOOLS = ["blender", "unity", "unreal", "threejs"]


@pytest.mark.parametrize("tool", EQUIRECT_TOOLS)
def test_equirect_for_tool_is_what_the_tool_reads(tool):
    tex = _rand(1, 3, 16, 32)
    conv = convert_frame(tex, "torchenv", tool)
    d = _unit(4000)
    want = _nearest_equirect(tex, *_equirect_uv("torchenv", d))
    got = _nearest_equirect(conv, *_equirect_uv(tool, _world(tool, d)))
    assert torch.equal(got, want)
    # ... and converting is a permutation of the texels (the same multiset, bit for bit)
    assert torch.equal(conv.flatten().sort().values, tex.flatten().sort().values)


@pytest.mark.parametrize("tool", EQUIRECT_TOOLS)
def test_equirect_without_conversion_is_not_what_the_tool_reads(tool):
    # The control: the check above can fail, except for Unity whose panoramic frame is ours.
    tex = _rand(1, 3, 16, 32)
    d = _unit(4000)
    want = _nearest_equirect(tex, *_equirect_uv("torchenv", d))
    got = _nearest_equirect(tex, *_equirect_uv(tool, _world(tool, d)))
    assert torch.equal(got, want) == (tool == "unity")


def _mitsuba_eval(tex: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
    """Mitsuba 3 ``envmap``'s ``eval_spectrum`` (RGB) on a ``(1, C, H, W)`` map: an extra column repeating the
    first, ``uv.x -= 0.5 / W``, ``uv -= floor(uv)``, ``uv *= res - 1``, bilinear between ``pos`` (clamped to
    ``res - 2``) and ``pos + 1``."""
    data = torch.cat([tex[0], tex[0][..., :1]], -1)  # (C, H, W + 1)
    h, w1 = data.shape[-2:]
    x, y, z = dm.unbind(-1)
    u = torch.atan2(x, -z) / (2 * PI)
    v = torch.acos(y.clamp(-1, 1)) / PI
    u = u - 0.5 / (w1 - 1)
    u, v = u - u.floor(), v - v.floor()
    fx, fy = u * (w1 - 1), v * (h - 1)
    px = fx.floor().long().clamp(max=w1 - 2)
    py = fy.floor().long().clamp(max=h - 2)
    wx, wy = fx - px, fy - py
    v00, v10 = data[:, py, px], data[:, py, px + 1]
    v01, v11 = data[:, py + 1, px], data[:, py + 1, px + 1]
    return (1 - wy) * ((1 - wx) * v00 + wx * v10) + wy * ((1 - wx) * v01 + wx * v11)


def _bilinear_torchenv(tex: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    return radial_sample(tex, d.view(1, 1, -1, 3), "bilinear")[0, :, 0]


def _linear_in_rows(h: int, w: int) -> torch.Tensor:
    # Each column linear in the row's colatitude: both bilinear lookups reproduce it exactly between the rows.
    a, b = _rand(1, 3, 1, w, seed=3), _rand(1, 3, 1, w, seed=4)
    v = (torch.arange(h, dtype=F64) + 0.5) / h
    return a + b * v.view(1, 1, h, 1)


@pytest.mark.parametrize("h", [8, 9])
def test_mitsuba_reads_the_converted_map_as_torchenv_reads_the_original(h):
    if h % 2 == 0:
        tex = _linear_in_rows(h, 2 * h)
    else:  # a quarter turn of an odd height resamples the columns too: content constant along rows
        v = (torch.arange(h, dtype=F64) + 0.5) / h
        tex = (_rand(1, 3, 1, 1, seed=3) + _rand(1, 3, 1, 1, seed=4) * v.view(1, 1, h, 1)).expand(1, 3, h, 2 * h)
    conv = convert_frame(tex, "torchenv", "mitsuba")
    d = _unit(3000, seed=5)
    # Between Mitsuba's second and second-last rows (its first and last are the poles, read across them here).
    theta = torch.acos(d[:, 1])
    inner = d[(theta > PI / (h - 1)) & (theta < PI * (h - 2) / (h - 1))]
    got = _mitsuba_eval(conv, _world("mitsuba", inner))
    want = _bilinear_torchenv(tex, inner)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    # Back: our rows are Mitsuba's reading at our row centres; between our second and second-last rows that is
    # again the original.
    back = convert_frame(conv, "mitsuba", "torchenv")
    inner = d[(theta > PI * 1.5 / h) & (theta < PI * (h - 1.5) / h)]
    torch.testing.assert_close(_bilinear_torchenv(back, inner), _bilinear_torchenv(tex, inner), rtol=0, atol=1e-12)


def test_mitsuba_without_conversion_is_not_what_mitsuba_reads():
    tex = _linear_in_rows(8, 16)
    d = _unit(500, seed=5)
    err = (_mitsuba_eval(tex, d) - _bilinear_torchenv(tex, d)).abs().max()
    assert err > 0.1


def test_mitsuba_rows_lie_on_the_poles():
    # Mitsuba's first row is the north pole: our lookup there (the mean across the pole) in every column.
    tex = _rand(1, 2, 6, 12)
    conv = convert_frame(tex, "torchenv", "mitsuba")
    pole = 0.5 * (tex[..., 0, :] + torch.roll(tex[..., 0, :], 6, dims=-1))
    # The converted map's columns are ours turned by a quarter: column j holds our column j - W/4.
    torch.testing.assert_close(conv[..., 0, :], torch.roll(pole, 3, dims=-1), rtol=0, atol=1e-15)


# ----------------------------------------------------------------------------- pbrt-v4's equal-area square


def _pbrt_equal_area_sphere_to_square(w: torch.Tensor) -> torch.Tensor:
    """pbrt-v4 ``EqualAreaSphereToSquare`` (Clarberg 2008) with the exact ``atan`` (pbrt: a polynomial)."""
    x, y, z = w.abs().unbind(-1)
    r = torch.sqrt((1 - z).clamp_min(0))
    a, b = torch.maximum(x, y), torch.minimum(x, y)
    b = torch.where(a == 0, torch.zeros_like(b), b / torch.where(a == 0, torch.ones_like(a), a))
    phi = torch.atan(b) * (2 / PI)
    phi = torch.where(x < y, 1 - phi, phi)
    v = phi * r
    u = r - v
    neg = w[:, 2] < 0
    u, v = torch.where(neg, 1 - v, u), torch.where(neg, 1 - u, v)
    u = torch.copysign(u, w[:, 0])
    v = torch.copysign(v, w[:, 1])
    return torch.stack([0.5 * (u + 1), 0.5 * (v + 1)], -1)


def test_pbrt_reads_the_equal_area_square_as_torchenv():
    s = 16
    tex = _rand(1, 3, s, s)
    conv = convert_frame(tex, "torchenv", "pbrt", "equal-area")
    d = _unit(4000, seed=6)
    uv = _pbrt_equal_area_sphere_to_square(_world("pbrt", d))
    # LookupNearest: the pixel (floor(u S), floor(v S)), row 0 the image's first row.
    got = conv[0][:, (uv[:, 1] * s).floor().long(), (uv[:, 0] * s).floor().long()]
    want = projection_sample(tex, d.view(1, 1, -1, 3), "equal-area", "nearest")[0, :, 0]
    assert torch.equal(got, want)


# ----------------------------------------------------------------------------- cube maps


def _gl_face(g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The GL specification's cube face selection (table 8.19): face, s, t."""
    x, y, z = g.unbind(-1)
    ax, ay, az = x.abs(), y.abs(), z.abs()
    face = torch.where((ax >= ay) & (ax >= az), torch.where(x > 0, 0, 1),
                       torch.where(ay >= az, torch.where(y > 0, 2, 3), torch.where(z > 0, 4, 5)))
    table = {0: (-z, -y, ax), 1: (z, -y, ax), 2: (x, z, ay), 3: (x, -z, ay), 4: (x, -y, az), 5: (-x, -y, az)}
    sc, tc, ma = (torch.zeros_like(x) for _ in range(3))
    for f, (a, b, m) in table.items():
        sel = face == f
        sc, tc, ma = torch.where(sel, a, sc), torch.where(sel, b, tc), torch.where(sel, m, ma)
    return face, (sc / ma + 1) / 2, (tc / ma + 1) / 2


def _cube_lookup_dir(tool: str, dt: torch.Tensor) -> torch.Tensor:
    """The direction each tool hands the cube sampler for a tool-world direction."""
    if tool == "threejs":  # backgroundCube: vec3(flipEnvMap * vWorldDirection.x, vWorldDirection.yz), flip = -1
        return dt * torch.tensor([-1.0, 1.0, 1.0], dtype=F64)
    return dt  # Unity, Unreal, OpenGL, torchenv: the world direction itself


def _nearest_cube(cube: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    face, s, t = _gl_face(g)
    n = cube.shape[-1]
    return cube[0][face, :, (t * n).floor().long().clamp(0, n - 1), (s * n).floor().long().clamp(0, n - 1)].T


@pytest.mark.parametrize("tool", ["unity", "unreal", "threejs", "opengl"])
def test_cube_for_tool_is_what_the_tool_reads(tool):
    cube = _rand(1, 6, 3, 8, 8)
    conv = convert_frame(cube, "torchenv", tool, "cube")
    d = _unit(4000, seed=7)
    want = _nearest_cube(cube, d)
    got = _nearest_cube(conv, _cube_lookup_dir(tool, _world(tool, d)))
    assert torch.equal(got, want)
    if tool != "opengl":  # the control: without the conversion the tool reads other texels
        assert not torch.equal(_nearest_cube(cube, _cube_lookup_dir(tool, _world(tool, d))), want)


def test_threejs_cube_swaps_px_nx_and_mirrors_the_faces():
    # three.js's left-handed cube convention, stated by the file layout: +X and -X swap, every face mirrored.
    cube = _rand(1, 6, 2, 4, 4)
    conv = convert_frame(cube, "torchenv", "threejs", "cube")
    assert torch.equal(conv[:, 0], cube[:, 1].flip(-1))
    assert torch.equal(conv[:, 1], cube[:, 0].flip(-1))
    for f in (2, 3, 4, 5):
        assert torch.equal(conv[:, f], cube[:, f].flip(-1))


# ------------------------------------------------------------ Blender's mirror ball; HDRShop's angular map


def _blender_direction_to_mirrorball(db: torch.Tensor) -> torch.Tensor:
    """Cycles ``direction_to_mirrorball``: ``(u, v)`` with ``v`` up from the bottom row."""
    d = db.clone()
    d[:, 1] = d[:, 1] - 1
    div = 2 * torch.sqrt((-0.5 * d[:, 1]).clamp_min(0))
    d = torch.where((div > 0).unsqueeze(-1), d / div.clamp_min(1e-300).unsqueeze(-1), d)
    return torch.stack([0.5 * (d[:, 0] + 1), 0.5 * (d[:, 2] + 1)], -1)


def _bilinear_image(img: torch.Tensor, u: torch.Tensor, v_top: torch.Tensor) -> torch.Tensor:
    """Clamp-to-edge bilinear of ``(1, C, S, S)`` at texture coordinates (rows from the top), as Blender's."""
    grid = torch.stack([u * 2 - 1, v_top * 2 - 1], -1).view(1, 1, -1, 2)
    return torch.nn.functional.grid_sample(img, grid, mode="bilinear", padding_mode="border",
                                           align_corners=False)[0, :, 0]


def _smooth(d: torch.Tensor) -> torch.Tensor:
    a = torch.tensor([0.3, -0.5, 0.8], dtype=F64)
    return torch.stack([1 + d @ a, 0.5 + (d[..., 1] + 0.2 * d[..., 0]) ** 2], 0)


def test_blender_mirror_ball_is_ours_in_a_turned_world():
    # Cycles' mirror ball of a Blender world whose directions are d_b = (-z, -x, y) of ours is torchenv's, texel
    # for texel: the ball camera's forward +Y_b is our -X, its right +X_b our -Z, its up +Z_b our +Y.
    d = _unit(2000, seed=8)
    x, y, z = d.unbind(-1)
    uv_b = _blender_direction_to_mirrorball(torch.stack([-z, -x, y], -1))
    uv = PROJECTIONS["mirrorball"].dir_to_uv(d)
    torch.testing.assert_close(torch.stack([uv_b[:, 0], 1 - uv_b[:, 1]], -1), uv, rtol=0, atol=1e-12)


def test_blender_mirror_ball_for_blender_renders_as_ours():
    # In Blender's own (glTF-converted) world the ball looks along our -Z: the conversion resamples, so the
    # error of two bilinear interpolations of a smooth map falls as 1 / S^2 away from both balls' rims.
    proj = PROJECTIONS["mirrorball"]
    d = _unit(3000, seed=9)
    # Away from both rims: Blender's (its ball camera's forward, our -Z) and the original's (-X), where the
    # converted texels Blender reads along d were looked up.
    d = d[(d[:, 2] > -0.5) & (d[:, 0] > -0.5)]
    errs = []
    for s in (64, 128):
        ball = _smooth(proj.texel_dirs(s)).unsqueeze(0)
        conv = convert_frame(ball, "torchenv", "blender", "mirrorball")
        uv_b = _blender_direction_to_mirrorball(_world("blender", d))
        got = _bilinear_image(conv, uv_b[:, 0], 1 - uv_b[:, 1])
        errs.append(float((got - _smooth(d)).abs().max()))
        if s == 64:  # the control: the unconverted ball read by Blender is another direction's
            raw = _bilinear_image(ball, uv_b[:, 0], 1 - uv_b[:, 1])
            assert float((raw - _smooth(d)).abs().max()) > 0.3
    assert errs[1] < errs[0] / 3.5  # second order
    assert errs[1] < 2e-3


def test_hdrshop_angular_map_is_ours_in_its_frame():
    # Debevec's light-probe page: the centre looks forward (0, 0, -1), the rim backward; for a direction D,
    # (u, v) = (D_x r, D_y r) in [-1, 1]^2, v up, r = acos(-D_z) / (pi sqrt(D_x^2 + D_y^2)). Its forward is our
    # -X, its right +X_D our -Z: D = (-z, y, x).
    d = _unit(2000, seed=10)
    x, y, z = d.unbind(-1)
    dx, dy, dz = -z, y, x
    r = torch.acos(-dz) / (PI * torch.sqrt(dx * dx + dy * dy))
    s, t = dx * r, dy * r
    uv = PROJECTIONS["angular"].dir_to_uv(d)
    torch.testing.assert_close(torch.stack([(s + 1) / 2, (1 - t) / 2], -1), uv, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- round trips, compositions, refusals


def _pairs():
    out = []
    for a in FRAME_NAMES:
        for b in FRAME_NAMES:
            for p in FRAMES[a].lookups:
                if p in FRAMES[b].lookups and a != b:
                    out.append((a, b, p))
    return out


def _sample_map(p: str, dtype=F64) -> torch.Tensor:
    if p == "cube":
        return _rand(2, 6, 3, 8, 8).to(dtype)
    h, w = PROJECTIONS[p].shape(8)
    return _rand(2, 3, h, w).to(dtype)


EXACT = [t for t in _pairs() if "mitsuba" not in t[:2] and t[2] not in ("mirrorball",)]


@pytest.mark.parametrize(("a", "b", "p"), EXACT)
def test_round_trip_is_the_identity_bit_for_bit(a, b, p):
    for dtype in (F64, torch.float16):
        tex = _sample_map(p, dtype)
        there = convert_frame(tex, a, b, p)
        assert there.dtype == dtype and there.shape == tex.shape
        assert torch.equal(convert_frame(there, b, a, p), tex)


@pytest.mark.parametrize(("a", "b", "p"), [t for t in _pairs() if "torchenv" not in t[:2]])
def test_composition_through_torchenv(a, b, p):
    tex = _sample_map(p)
    direct = convert_frame(tex, a, b, p)
    through = convert_frame(convert_frame(tex, a, "torchenv", p), "torchenv", b, p)
    if p == "equirect" and "mitsuba" in (a, b):  # the same rotation, then the same rows
        torch.testing.assert_close(direct, through, rtol=0, atol=1e-15)
    else:
        assert torch.equal(direct, through)


def test_mitsuba_round_trip_smooths_only_by_its_row_interpolation():
    # Out and back is two linear row interpolations: exact on content linear in the rows.
    tex = _linear_in_rows(16, 32)
    back = convert_frame(convert_frame(tex, "torchenv", "mitsuba"), "mitsuba", "torchenv")
    inner = slice(1, -1)  # the first and last rows read across the pole on the way out
    torch.testing.assert_close(back[..., inner, :], tex[..., inner, :], rtol=0, atol=1e-12)


def test_frame_matrices_are_signed_permutations():
    for f in FRAMES.values():
        for p in f.lookups:
            q = frame_matrix(f.name, p)
            assert torch.equal(q.abs().sum(0), torch.ones(3, dtype=F64))
            assert torch.equal(q.abs().sum(1), torch.ones(3, dtype=F64))
    # the equirect frames all keep +Y up (so every equirect conversion but Mitsuba's rows is exact)
    for name in ("blender", "mitsuba", "unity", "unreal", "threejs"):
        assert frame_matrix(name)[1, 1] == 1
    assert torch.equal(frame_rotation("unity", "torchenv"), torch.eye(3, dtype=F64))


def test_nonfinite_texels_stay_in_place():
    tex = _rand(1, 1, 8, 16)
    tex[0, 0, 3, 5] = math.inf
    tex[0, 0, 4, 1] = math.nan
    out = convert_frame(tex, "torchenv", "unreal")  # a quarter turn: column j holds our column j + W/4
    assert int(torch.isinf(out).sum()) == 1 and int(torch.isnan(out).sum()) == 1
    assert math.isinf(out[0, 0, 3, (5 - 4) % 16]) and math.isnan(out[0, 0, 4, (1 - 4) % 16])
    m = convert_frame(tex, "torchenv", "mitsuba")  # rows interpolated: the inf spreads only to the rows beside it
    assert not bool(torch.isnan(m[0, 0, :2]).any())


def test_refusals():
    tex = _rand(1, 3, 8, 16)
    with pytest.raises(ValueError, match="unknown frame 'maya'.*'torchenv', 'blender'"):
        convert_frame(tex, "torchenv", "maya")
    with pytest.raises(ValueError, match="unknown frame"):
        ConvertFrame("houdini", "torchenv")
    with pytest.raises(ValueError, match="'pbrt' defines no 'equirect' maps: it reads 'equal-area'"):
        convert_frame(tex, "torchenv", "pbrt")
    with pytest.raises(ValueError, match="'opengl' defines no 'equirect'"):
        convert_frame(tex, "opengl", "torchenv")
    with pytest.raises(ValueError, match="unknown projection 'fisheye'"):
        convert_frame(tex, "torchenv", "blender", "fisheye")
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        convert_frame(_rand(1, 3, 8, 8), "torchenv", "blender")
    with pytest.raises(ValueError, match=r"\(B, 6, C, S, S\)"):
        convert_frame(tex, "torchenv", "unity", "cube")
    with pytest.raises(ValueError, match="at least 3 rows"):
        convert_frame(_rand(1, 3, 2, 4), "torchenv", "mitsuba")


def test_same_frame_and_empty_batch():
    tex = _rand(1, 3, 8, 16)
    same = convert_frame(tex, "blender", "blender")
    assert torch.equal(same, tex) and same.data_ptr() != tex.data_ptr()
    assert convert_frame(tex[:0], "torchenv", "mitsuba").shape == (0, 3, 8, 16)
    mod = ConvertFrame("torchenv", "threejs")
    assert torch.equal(mod(tex), convert_frame(tex, "torchenv", "threejs"))
    assert "threejs" in repr(mod)


@pytest.mark.parametrize(("a", "b", "p", "shape"), [
    ("torchenv", "mitsuba", "equirect", (1, 2, 5, 10)),  # rows interpolated
    ("mitsuba", "blender", "equirect", (1, 2, 5, 10)),  # rows, then columns resampled (odd H: W/4 not whole)
    ("torchenv", "blender", "mirrorball", (1, 1, 6, 6)),  # resampled along turned directions
    ("torchenv", "unreal", "cube", (1, 6, 1, 3, 3)),  # a gather
])
def test_gradients(a, b, p, shape):
    tex = _rand(*shape).requires_grad_(True)
    assert gradcheck(lambda t: convert_frame(t, a, b, p), (tex,))


# ----------------------------------------------------------------------------- Mitsuba 3 itself, rendering


def test_mitsuba_renders_the_converted_map_as_torchenv_views_the_original():
    # A small version of scripts/verify_frames_mitsuba.py: Mitsuba's envmap, seen by its perspective camera with
    # no geometry (16 stratified samples per pixel), against torchenv's pinhole view of the original (the mean
    # of 4 x 4 rays per pixel). The views along the axes see the blobs; the limit is the pixel sampling.
    mi = pytest.importorskip("mitsuba")
    path = Path(__file__).resolve().parents[2] / "scripts" / "verify_frames_mitsuba.py"
    spec = importlib.util.spec_from_file_location("verify_frames_mitsuba", path)
    verify = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(verify)
    mi.set_variant("scalar_rgb")
    tex = verify.marked_map(64)
    conv = convert_frame(tex, "torchenv", "mitsuba")
    peak = float(tex.max())
    for forward, up in (((1, 0, 0), (0, 1, 0)), ((0, 1, 0), (0, 0, 1)), ((0, 0, -1), (0, 1, 0))):
        ref = verify.torchenv_view(tex, forward, up, 16, 70.0, 4)
        got = verify.mitsuba_view(mi, conv, forward, up, 16, 70.0, 16)
        raw = verify.mitsuba_view(mi, tex, forward, up, 16, 70.0, 16)
        assert psnr(got, ref, peak=peak) > 45
        assert psnr(raw, ref, peak=peak) < 35  # the control
