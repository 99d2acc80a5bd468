"""Property-based tests of ``torchenv.core``: the invariants ``docs/conventions.md`` states, on random shapes,
content and directions (poles, the -X branch cut and the +X wrap with both signs of zero, cube edges and corners,
zero, subnormal and huge vectors, non-contiguous inputs, batches of 1 and 2; :mod:`torchenv.testing.strategies`).

* seam and pole invariance: turning the map half a turn about +Y (``roll`` by ``W / 2``) is looking up
  ``(-x, y, -z)``; the sign of a zero component never matters;
* round trips within bounds derived from the conventions: ``dir_to_uv``/``uv_to_dir``,
  ``dir_to_cube``/``cube_to_dir``, equirect <-> cube conversions (bilinear and area);
* range preservation of every normalised filter (lookups in all modes, conversions, every pyramid), which
  implies finite output for finite input;
* module == function, batch items == the batch, non-contiguous == contiguous.

Float rounding slack is stated where it is used: a convex combination of values in ``[m, M]`` computed in
floating point lies in ``[m, M]`` up to a few units in the last place of ``max(|m|, |M|)``, plus up to one
subnormal spacing per term for denormal content.
"""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchenv.core.conversion import CubeToEquirect, EquirectToCube, cube_to_equirect, equirect_to_cube  # noqa: E402
from torchenv.core.finite import fix_nonfinite  # noqa: E402
from torchenv.core.geometry import (  # noqa: E402
    cube_dirs,
    cube_to_dir,
    dir_to_cube,
    dir_to_uv,
    equirect_dirs,
    uv_to_dir,
)
from torchenv.core.lod import ObjectMipLevel, PixelLod, pixel_lod  # noqa: E402
from torchenv.core.mip import (  # noqa: E402
    CubeMipChain,
    PoleAwareMipPyramid,
    cube_mip_chain,
    naive_pyramid,
    pole_aware_pyramid,
    sin_weighted_pyramid,
)
from torchenv.core.procedural import sky  # noqa: E402
from torchenv.core.sampling import (  # noqa: E402
    MODES,
    CubeSample,
    RadialSample,
    cube_sample,
    prepare_texture,
    radial_sample,
)
from torchenv.testing import assert_in_range as in_range  # noqa: E402
from torchenv.testing import assert_same_lookup  # noqa: E402
from torchenv.testing.reference import cube_bilinear_reference, radial_bilinear_reference  # noqa: E402
from torchenv.testing.strategies import (  # noqa: E402
    cube_maps,
    direction_images,
    equirect_maps,
    strided,
)

F64 = torch.float64
DTYPES = st.sampled_from([torch.float32, torch.float64])
POW2 = st.sampled_from([1, 2, 4, 8, 16])  # heights whose pyramids reach 1 x 2


# --------------------------------------------------------------------------------------------- helpers


def unit64(d: torch.Tensor) -> torch.Tensor:
    """The float64 unit vectors of ``d`` (any scale: divided by the largest component first); +Y if invalid."""
    d = d.double()
    m = d.abs().amax(-1, keepdim=True)
    valid = (m > 0) & torch.isfinite(m)
    u = torch.where(valid, d / torch.where(valid, m, 1.0), torch.tensor([0.0, 1.0, 0.0], dtype=F64))
    return u / u.norm(dim=-1, keepdim=True)


def flip_zero_signs(d: torch.Tensor) -> torch.Tensor:
    """``d`` with every zero component's sign flipped (+0 <-> -0), other values unchanged."""
    return torch.where(d == 0, -d, d)


def slack(x: torch.Tensor, ulps: float = 8.0) -> float:
    """Rounding slack of a convex combination of the values of ``x`` in its dtype."""
    fi = torch.finfo(x.dtype)
    scale = float(x.abs().max()) if x.numel() else 0.0
    return ulps * fi.eps * scale + ulps * fi.smallest_normal * fi.eps


def assert_in_range(out: torch.Tensor, src: list[torch.Tensor], dims: int, ulps: float = 8.0) -> None:
    """:func:`torchenv.testing.assert_in_range` over the first ``dims`` dims (cube sources ``(B, 6, C, S, S)`` are
    passed face-moved to ``(B, C, 6, S, S)``), with one subnormal spacing more per source texel of a slice."""
    in_range(out, src, ulps, dims=dims, subnormals=ulps + sum(s[0, 0].numel() for s in src))


def random_pyramid(equi: torch.Tensor, g: torch.Generator) -> list[torch.Tensor]:
    """``equi`` and random coarser levels of halving size (the samplers need not be given a real pyramid)."""
    levels, h = [equi], equi.shape[-2]
    while h % 2 == 0:
        h //= 2
        levels.append(torch.rand(*equi.shape[:2], h, 2 * h, generator=g, dtype=F64).to(equi.dtype))
    return levels


def random_chain(cube: torch.Tensor, g: torch.Generator) -> list[torch.Tensor]:
    levels, s = [cube], cube.shape[-1]
    while s % 2 == 0:
        s //= 2
        levels.append(torch.rand(*cube.shape[:3], s, s, generator=g, dtype=F64).to(cube.dtype))
    return levels


lods = st.one_of(st.none(), st.sampled_from([0.0, 0.5, 1.7, -3.0, 40.0, -1e30, 1e30]), st.just("map"))


def make_lod(spec, batch: int, dirs: torch.Tensor, g: torch.Generator, dtype: torch.dtype):
    """A level of detail: ``spec`` itself, or for ``"map"`` a per-pixel one of the lookup's batch."""
    if spec != "map":
        return spec
    b = max(batch, dirs.shape[0])
    return (torch.rand(b, *dirs.shape[1:3], generator=g, dtype=F64) * 8 - 2).to(dtype)


# --------------------------------------------------------------------------------------------- geometry


@given(d=direction_images(dtype=F64, invalid=True), dtype=DTYPES)
def test_uv_round_trip_and_ranges(d, dtype):
    """``uv_to_dir(dir_to_uv(d))`` is ``d``'s unit vector (+Y for invalid ``d``), ``u`` in ``[0, 1)``, ``v`` in
    ``[0, 1]``, at every scale. Bound: the uv rounding (``pi eps`` in angle per coordinate) and a few ulps of
    ``atan2``: 16 eps of chord."""
    d = d.to(dtype)
    uv = dir_to_uv(d)
    assert uv.dtype == dtype and torch.isfinite(uv).all()
    assert (uv[..., 0] >= 0).all() and (uv[..., 0] < 1).all()
    assert (uv[..., 1] >= 0).all() and (uv[..., 1] <= 1).all()
    err = (uv_to_dir(uv.double()) - unit64(d)).norm(dim=-1).max().item()
    assert err <= 16 * torch.finfo(dtype).eps


@given(d=direction_images(dtype=F64, invalid=True), dtype=DTYPES)
def test_sign_of_zero_never_matters(d, dtype):
    """``(x, y, +0)`` and ``(x, y, -0)`` are one direction: at the -X branch cut, the +X wrap and the poles the
    coordinates are bit-identical whatever the signs of the zero components."""
    d = d.to(dtype)
    e = flip_zero_signs(d)
    assert torch.equal(dir_to_uv(d), dir_to_uv(e))
    f0, st0 = dir_to_cube(d)
    f1, st1 = dir_to_cube(e)
    assert torch.equal(f0, f1) and torch.equal(st0, st1)


@given(d=direction_images(dtype=F64, invalid=True), dtype=DTYPES)
def test_cube_tie_rule_and_round_trip(d, dtype):
    """``dir_to_cube`` picks the GL major axis with ties to x, then y; ``st`` in ``[0, 1]``; and
    ``cube_to_dir`` of the result is ``d``'s direction (bound: 16 eps of chord)."""
    d = d.to(dtype)
    face, st_ = dir_to_cube(d)
    u = unit64(d)
    a = u.abs()
    is_x = (a[..., 0] >= a[..., 1]) & (a[..., 0] >= a[..., 2])
    axis = torch.where(is_x, 0, torch.where(a[..., 1] >= a[..., 2], 1, 2))
    sign = torch.gather(u, -1, axis.unsqueeze(-1)).squeeze(-1) > 0
    assert torch.equal(face, 2 * axis + (~sign).long())
    assert (st_ >= 0).all() and (st_ <= 1).all()
    back = cube_to_dir(face, st_.double())
    err = (back / back.norm(dim=-1, keepdim=True) - u).norm(dim=-1).max().item()
    assert err <= 16 * torch.finfo(dtype).eps


@given(face=st.integers(0, 5), s=st.floats(1e-9, 1 - 1e-9), t=st.floats(1e-9, 1 - 1e-9))
def test_cube_coordinates_round_trip(face, s, t):
    """Inside a face, ``dir_to_cube(cube_to_dir(f, st)) == (f, st)`` to float64 rounding (``st`` a hair off the
    edges: closer, ``2 s - 1`` rounds to -1 and the edge's tie rule picks the face)."""
    st_ = torch.tensor([[s, t]], dtype=F64)
    f, back = dir_to_cube(cube_to_dir(torch.tensor([face]), st_))
    assert f.item() == face
    assert (back - st_).abs().max().item() <= 4 * torch.finfo(F64).eps


@given(u=st.floats(0.0, 1.0, exclude_max=True), v=st.floats(1e-6, 1.0 - 1e-6))
def test_uv_coordinates_round_trip(u, v):
    """``dir_to_uv(uv_to_dir(uv)) == uv`` off the poles, ``u`` modulo 1; the longitude error is an angle error
    divided by ``sin(pi v)`` (bound: 8 eps of arc)."""
    uv = torch.tensor([[u, v]], dtype=F64)
    back = dir_to_uv(uv_to_dir(uv))[0]
    du = abs(back[0].item() - u)
    du = min(du, 1 - du)
    arc = math.hypot(2 * math.pi * du * math.sin(math.pi * v), math.pi * (back[1].item() - v))
    assert arc <= 8 * torch.finfo(F64).eps


# --------------------------------------------------------------------------------------------- lookups


@given(equi=equirect_maps(dtype=F64), d=direction_images(dtype=F64, invalid=True), dtype=DTYPES,
       mode=st.sampled_from(["bilinear", "linear-mipmap-nearest", "linear-mipmap-linear"]), lod=lods,
       seed=st.integers(0, 2**16))
def test_radial_half_turn_is_negated_x_and_z(equi, d, dtype, mode, lod, seed):
    """The map rolled by ``W / 2`` (every level by its own ``W / 2``), looked up at ``(-x, y, -z)``, is the map at
    ``d``: the seam and the poles are nowhere special. Bound: a few ulps of longitude move the taps by about
    ``W eps`` texels, ``2 W eps max|map|`` in value (8x that: several roundings)."""
    g = torch.Generator().manual_seed(seed)
    equi = equi.to(dtype)
    levels = random_pyramid(equi, g)
    turned = [lv.roll(lv.shape[-1] // 2, -1) for lv in levels]
    d = d.to(dtype)
    lod_ = make_lod(lod, equi.shape[0], d, g, dtype)
    a = radial_sample(levels, d, mode, lod_)
    b = radial_sample(turned, d * torch.tensor([-1.0, 1.0, -1.0], dtype=dtype), mode, lod_)
    scale = max(float(lv.abs().max()) for lv in levels)
    tol = 16 * equi.shape[-1] * torch.finfo(dtype).eps * scale + slack(equi)
    assert (a - b).abs().max().item() <= tol


@given(equi=equirect_maps(), cube=cube_maps(), d=direction_images(invalid=True),
       mode=st.sampled_from([m for m in MODES if m != "nearest"]), dtype=DTYPES)
def test_lookup_ignores_the_sign_of_zero(equi, cube, d, mode, dtype):
    """Directions differing only in the signs of zero components look up the same values: bit-identical at the
    -X branch cut, the poles and the cube edges. At the +X wrap ``(x > 0, y, +-0)`` the two signs give ``u = 0``
    and ``u = 1``, one position modulo the width, whose bilinear weights the float64 torch path rounds
    differently: there, to a few ulps of the position (``4 W eps max|map|``). Not ``nearest``: a zero component
    puts a direction on a texel edge, where the conventions let nearest sampling pick either neighbour (at the
    +X wrap, ``(1, 0, +0)`` and ``(1, 0, -0)`` take columns 0 and ``W - 1`` in float64)."""
    equi, cube, d = equi.to(dtype), cube.to(dtype), d.to(dtype)
    e = flip_zero_signs(d)
    wrap = ((d[..., 0] > 0) & (d[..., 2] == 0)).unsqueeze(1)
    a, b = radial_sample(equi, d, mode), radial_sample(equi, e, mode)
    assert torch.equal(torch.where(wrap, 0.0, a), torch.where(wrap, 0.0, b))
    tol = 4 * equi.shape[-1] * torch.finfo(dtype).eps * float(equi.abs().max()) + slack(equi)
    assert (a - b).abs().max().item() <= tol
    assert torch.equal(cube_sample(cube, d, mode), cube_sample(cube, e, mode))


@given(equi=equirect_maps(), d=direction_images(invalid=True), mode=st.sampled_from(MODES), lod=lods,
       dtype=DTYPES, seed=st.integers(0, 2**16))
def test_radial_sample_preserves_range(equi, d, mode, lod, dtype, seed):
    """``RadialSample`` in every mode is a convex combination of the texels of the levels it reads: each
    ``(b, c)`` output within that slice's range over the pyramid (finite), ``nearest`` a texel of level 0.
    Module == function; a prepared texture gives the same lookup."""
    g = torch.Generator().manual_seed(seed)
    equi, d = equi.to(dtype), d.to(dtype)
    levels = random_pyramid(equi, g)
    lod_ = make_lod(lod, equi.shape[0], d, g, dtype)
    out = radial_sample(levels, d, mode, lod_)
    assert out.shape == (max(equi.shape[0], d.shape[0]), equi.shape[1], *d.shape[1:3]) and out.dtype == dtype
    assert_in_range(out, levels if "mipmap" in mode else levels[:1], 2)
    if mode == "nearest":
        assert torch.isin(out, equi).all()
    assert torch.equal(RadialSample(mode)(levels, d, lod_), out)
    assert_same_lookup(radial_sample(prepare_texture(levels), d, mode, lod_), out)


@given(cube=cube_maps(), d=direction_images(invalid=True), mode=st.sampled_from(MODES), lod=lods, dtype=DTYPES,
       seed=st.integers(0, 2**16))
def test_cube_sample_preserves_range(cube, d, mode, lod, dtype, seed):
    """``CubeSample`` in every mode: each ``(b, c)`` output within the range of that slice over the chain
    (corner border texels are means of three, also convex), ``nearest`` a texel of level 0, on a face edge or
    corner too (``(1, 1, 1)`` on a 1x1 cube is +X's texel, not the corner border's mean of three). Module ==
    function; a prepared texture gives the same lookup."""
    g = torch.Generator().manual_seed(seed)
    cube, d = cube.to(dtype), d.to(dtype)
    levels = random_chain(cube, g)
    lod_ = make_lod(lod, cube.shape[0], d, g, dtype)
    out = cube_sample(levels, d, mode, lod_)
    assert out.shape == (max(cube.shape[0], d.shape[0]), cube.shape[2], *d.shape[1:3]) and out.dtype == dtype
    src = [lv.movedim(1, 2) for lv in (levels if "mipmap" in mode else levels[:1])]
    assert_in_range(out, src, 2)
    if mode == "nearest":
        assert torch.isin(out, cube).all()
    assert torch.equal(CubeSample(mode)(levels, d, lod_), out)
    assert_same_lookup(cube_sample(prepare_texture(levels, "cube"), d, mode, lod_), out)


@given(equi=equirect_maps(batch=2), cube=cube_maps(batch=2), d=direction_images(batch=2),
       mode=st.sampled_from(MODES))
def test_lookup_batch_items_and_layout(equi, cube, d, mode):
    """Item ``i`` of a batched lookup is the lookup of item ``i`` alone, a batch of 1 broadcasts against 2, and
    non-contiguous inputs give the contiguous result."""
    for fn, tex in ((radial_sample, equi), (cube_sample, cube)):
        out = fn(tex, d, mode)
        for i in range(2):
            assert_same_lookup(fn(tex[i : i + 1], d[i : i + 1], mode), out[i : i + 1])
            assert_same_lookup(fn(tex[i : i + 1].expand_as(tex), d, mode)[i], fn(tex[i : i + 1], d, mode)[i])
        assert_same_lookup(fn(tex.contiguous(), d.contiguous(), mode), out)
        assert_same_lookup(fn(strided(tex.contiguous()), strided(d.contiguous()), mode), out)


# --------------------------------------------------------------------------------------------- conversions


@given(cube=cube_maps(dtype=F64, sizes=st.integers(1, 6), batch=1), height=st.integers(1, 6), dtype=DTYPES)
def test_cube_to_equirect_bilinear_is_the_reference_lookup(cube, height, dtype):
    """``cube_to_equirect`` (bilinear) is the seamless cube lookup at the equirect texel centres, against the
    float64 index-math reference. Bound: positions rounded to ``dtype`` move taps by ~``S eps`` texels."""
    out = cube_to_equirect(cube.to(dtype), height)
    ref = cube_bilinear_reference(cube[0], equirect_dirs(height, dtype=F64).reshape(-1, 3))
    ref = ref.view(1, -1, height, 2 * height)
    tol = 16 * cube.shape[-1] * torch.finfo(dtype).eps * float(cube.abs().max()) + slack(cube.to(dtype))
    assert (out.double() - ref).abs().max().item() <= tol


@given(equi=equirect_maps(dtype=F64, heights=st.integers(1, 8), batch=1), size=st.integers(1, 6), dtype=DTYPES)
def test_equirect_to_cube_bilinear_is_the_reference_lookup(equi, size, dtype):
    """``equirect_to_cube`` (bilinear) is the seamless equirect lookup at the cube texel centres, against the
    float64 reference (over the poles and across the seam by explicit index math)."""
    out = equirect_to_cube(equi.to(dtype), size)
    ref = radial_bilinear_reference(equi[0], cube_dirs(size, dtype=F64).reshape(-1, 3))
    ref = ref.view(-1, 6, size, size).transpose(0, 1).unsqueeze(0)
    tol = 16 * equi.shape[-1] * torch.finfo(dtype).eps * float(equi.abs().max()) + slack(equi.to(dtype))
    assert (out.double() - ref).abs().max().item() <= tol


@given(equi=equirect_maps(), size=st.integers(1, 8), mode=st.sampled_from(["bilinear", "area"]), dtype=DTYPES)
def test_equirect_to_cube_preserves_range(equi, size, mode, dtype):
    """Both modes are convex combinations of the source texels (area: solid-angle weights summing to 1): each
    ``(b, c)`` within the source range, finite; module == function. An area texel sums up to every source texel
    of its slice: float32's worst-case rounding of an ``n``-term sum, ``n`` ulps, is its slack."""
    equi = equi.to(dtype)
    out = equirect_to_cube(equi, size, mode)
    assert out.shape == (equi.shape[0], 6, equi.shape[1], size, size) and out.dtype == dtype
    assert_in_range(out.movedim(1, 2), [equi], 2, max(8, equi[0, 0].numel()) if mode == "area" else 8)
    assert torch.equal(EquirectToCube(size, mode)(equi), out)


@given(cube=cube_maps(), height=st.integers(1, 12), mode=st.sampled_from(["bilinear", "area"]), dtype=DTYPES)
def test_cube_to_equirect_preserves_range(cube, height, mode, dtype):
    """As for ``equirect_to_cube``: within the source range (area: ``n`` ulps for ``n`` source texels), finite;
    module == function."""
    cube = cube.to(dtype)
    out = cube_to_equirect(cube, height, mode)
    assert out.shape == (cube.shape[0], cube.shape[2], height, 2 * height) and out.dtype == dtype
    assert_in_range(out, [cube.movedim(1, 2)], 2, max(8, cube[0, :, 0].numel()) if mode == "area" else 8)
    assert torch.equal(CubeToEquirect(height, mode)(cube), out)


def _reach(kind: str, n: int) -> float:
    """Largest chord from a point to the texel centres a bilinear lookup of a ``kind`` map of size ``n`` reads.

    Equirect (height ``n``): taps within one texel step (``pi / n``) in colatitude and longitude of the point, in
    a chart where both speeds are <= 1 (across a pole too): ``sqrt(2) pi / n``. Cube (face size ``n``): the taps'
    centres on the extended face plane lie within ``2 sqrt(2) / n`` of the point (chart speed <= 1); a border tap
    reads the neighbour texel its extended centre projects into (a further half texel diagonal, ``sqrt(2) / n``),
    a corner tap the three texels at the cube corner (``sqrt(2) / n`` to the corner, as much again to each):
    ``4 sqrt(2) / n``.
    """
    return math.sqrt(2) * math.pi / n if kind == "equirect" else 4 * math.sqrt(2) / n


def _half_diagonal(kind: str, n: int) -> float:
    """Largest chord from a texel's centre to a point of its footprint (same charts as :func:`_reach`)."""
    return math.sqrt(2) * math.pi / (2 * n) if kind == "equirect" else math.sqrt(2) / n


@given(h=st.integers(1, 16), s=st.integers(1, 8), modes=st.tuples(*[st.sampled_from(["bilinear", "area"])] * 2),
       a=st.tuples(*[st.floats(-1, 1)] * 3), b=st.floats(-2, 2), start=st.sampled_from(["equirect", "cube"]))
def test_round_trip_of_linear_content_within_the_reach_bound(h, s, modes, a, b, start):
    """Equirect -> cube -> equirect (and cube -> equirect -> cube) of ``f(d) = a . d + b`` sampled at texel
    centres stays within ``|a| (R1 + R2)`` of ``f``, ``R`` each conversion's reach: every output is a convex
    combination of source texels whose centres lie within ``R`` of its own centre (bilinear: :func:`_reach` of the
    source; area: the output texel's half diagonal plus that), and ``|f(c) - f(c')| <= |a| |c - c'|``. A face
    misplaced, mirrored or turned, a seam or a pole crossed wrongly breaks it by up to ``2 |a|``."""
    av = torch.tensor(a, dtype=F64)

    def f(dirs):
        return (dirs @ av + b).unsqueeze(0)

    def reach(mode, src, n_src, dst, n_dst):
        return _reach(src, n_src) + (_half_diagonal(dst, n_dst) if mode == "area" else 0.0)

    if start == "equirect":
        x = f(equirect_dirs(h, dtype=F64)).unsqueeze(0)
        back = cube_to_equirect(equirect_to_cube(x, s, modes[0]), h, modes[1])
        bound = reach(modes[0], "equirect", h, "cube", s) + reach(modes[1], "cube", s, "equirect", h)
    else:
        x = f(cube_dirs(s, dtype=F64)).unsqueeze(2)
        back = equirect_to_cube(cube_to_equirect(x, h, modes[0]), s, modes[1])
        bound = reach(modes[0], "cube", s, "equirect", h) + reach(modes[1], "equirect", h, "cube", s)
    err = (back - x).abs().max().item()
    assert err <= float(av.norm()) * bound + 1e-12


# --------------------------------------------------------------------------------------------- pyramids


PYRAMIDS = {
    "pole_aware": pole_aware_pyramid,
    "naive": naive_pyramid,
    "sin_weighted": sin_weighted_pyramid,
}


@given(equi=equirect_maps(heights=POW2), kind=st.sampled_from(sorted(PYRAMIDS)), dtype=DTYPES)
def test_pyramids_preserve_range(equi, kind, dtype):
    """Every level of every equirect pyramid is a normalised, non-negative filter of level 0: each ``(b, c)``
    within level 0's range, finite. The pole-aware levels are sums over row FFTs: rounding grows with
    ``log2 W``, so its slack is ``8 log2(2W)`` ulps."""
    equi = equi.to(dtype)
    levels = PYRAMIDS[kind](equi)
    assert len(levels) == int(math.log2(equi.shape[-2])) + 1
    ulps = 8 * math.log2(2 * equi.shape[-1])
    for k, lv in enumerate(levels):
        assert lv.shape == (*equi.shape[:2], equi.shape[-2] >> k, equi.shape[-1] >> k) and lv.dtype == dtype
        assert_in_range(lv, [equi], 2, ulps)
    if kind == "pole_aware":
        for got, want in zip(PoleAwareMipPyramid()(equi), levels, strict=True):
            assert torch.equal(got, want)


@given(equi=equirect_maps(heights=POW2), kind=st.sampled_from(sorted(PYRAMIDS)), dtype=DTYPES)
def test_pyramids_commute_with_the_half_turn(equi, kind, dtype):
    """Rolling level 0 by ``W / 2`` rolls every level by its own ``W / 2``: no level treats the seam (or one side
    of a pole) differently. The box pyramids exactly; the pole-aware one to its FFT rounding."""
    equi = equi.to(dtype)
    levels = PYRAMIDS[kind](equi)
    turned = PYRAMIDS[kind](equi.roll(equi.shape[-1] // 2, -1))
    ulps = 8 * math.log2(2 * equi.shape[-1])
    for a, b in zip(levels, turned, strict=True):
        b = b.roll(-(b.shape[-1] // 2), -1)
        if kind == "pole_aware":
            assert (a - b).abs().max().item() <= 2 * slack(equi, ulps)
        else:
            assert torch.equal(a, b)


@given(cube=cube_maps(sizes=POW2), dtype=DTYPES)
def test_cube_mip_chain_preserves_range(cube, dtype):
    """Each level of ``CubeMipChain`` is the 2x2 mean of the previous: within level 0's range per ``(b, c)``,
    finite; module == function."""
    cube = cube.to(dtype)
    levels = cube_mip_chain(cube)
    assert len(levels) == int(math.log2(cube.shape[-1])) + 1
    for lv in levels:
        assert_in_range(lv.movedim(1, 2), [cube.movedim(1, 2)], 2)
    for got, want in zip(CubeMipChain()(cube), levels, strict=True):
        assert torch.equal(got, want)


# --------------------------------------------------------------------------------------------- levels of detail


@given(d=direction_images(dtype=F64, invalid=True, max_hw=4), height=st.integers(1, 4096),
       mode=st.sampled_from(["arc", "uv"]), bias=st.floats(-4, 4), dtype=DTYPES)
def test_pixel_lod_is_finite_and_module_is_function(d, height, mode, bias, dtype):
    """``pixel_lod`` is finite for every input (invalid directions included) and at least its floor
    ``-16 + bias``; ``PixelLod`` equals it."""
    d = d.to(dtype)
    lod = pixel_lod(d, height, bias, mode)
    assert lod.shape == d.shape[:3] and torch.isfinite(lod).all()
    assert (lod >= -16 + bias - 1e-6).all()
    assert torch.equal(PixelLod(height, bias, mode)(d), lod)


@given(d=direction_images(dtype=F64, invalid=True, max_hw=4), height=st.integers(1, 4096), seed=st.integers(0, 99),
       dtype=DTYPES)
def test_object_mip_level_is_finite(d, height, seed, dtype):
    """``ObjectMipLevel`` gives one finite level per object for any buffer and mask."""
    g = torch.Generator().manual_seed(seed)
    n = d.to(dtype).permute(0, 3, 1, 2)
    mask = (torch.rand(n.shape[0], 1, *n.shape[2:], generator=g) > 0.3).to(dtype)
    lod = ObjectMipLevel(height)(n, mask)
    assert lod.shape == (n.shape[0],) and torch.isfinite(lod).all()


# --------------------------------------------------------------------------------------------- finite policy


@given(x=equirect_maps(), seed=st.integers(0, 2**16), frac=st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.0]),
       wrap=st.booleans(), dtype=DTYPES)
def test_fix_nonfinite_replaces_exactly_the_nonfinite_texels(x, seed, frac, wrap, dtype):
    """``fix_nonfinite`` returns finite values, keeps every finite texel bit for bit, counts what it replaced,
    and fills each with a value in the range of that channel's finite texels (means of finite neighbours; 0 for
    a channel with none)."""
    x = x.to(dtype).contiguous()
    g = torch.Generator().manual_seed(seed)
    bad = torch.rand(x.shape, generator=g) < frac
    kinds = torch.tensor([float("nan"), float("inf"), float("-inf")], dtype=dtype)
    x = torch.where(bad, kinds[torch.randint(3, x.shape, generator=g)], x)
    fixed, count = fix_nonfinite(x, wrap)
    assert count == int(bad.sum()) and torch.isfinite(fixed).all()
    assert torch.equal(fixed[~bad], x[~bad])
    good = torch.where(bad, torch.nan, x).flatten(2)
    lo, hi = good.nan_to_num(math.inf).amin(-1), good.nan_to_num(-math.inf).amax(-1)
    none = (~torch.isfinite(lo)).view(*lo.shape, 1, 1).expand_as(x)
    lo, hi = lo.view(*lo.shape, 1, 1).expand_as(x), hi.view(*hi.shape, 1, 1).expand_as(x)
    f = fixed[bad]
    tol = slack(torch.where(bad, 0.0, x))
    ok = torch.where(none[bad], f == 0, (f >= lo[bad] - tol) & (f <= hi[bad] + tol))
    assert ok.all()


@given(d=direction_images(dtype=F64, invalid=True), dtype=DTYPES)
def test_procedural_sky_is_finite_and_non_negative(d, dtype):
    """The default scene's radiance is finite and non-negative along every direction (+Y's for invalid ones), at
    any scale."""
    d = d.to(dtype)
    rgb = sky(d)
    assert rgb.shape == (*d.shape[:-1], 3) and torch.isfinite(rgb).all() and (rgb >= 0).all()
    up = sky(torch.tensor([0.0, 1.0, 0.0], dtype=dtype))
    invalid = ~(torch.isfinite(d).all(-1) & (d.abs().amax(-1) > 0))
    assert torch.equal(rgb[invalid], up.expand(int(invalid.sum()), 3))
