"""Property-based tests of ``torchenv.augment`` on random shapes, content and rotations
(:mod:`torchenv.testing.strategies`): rotations by half turns about the axes are exact texel permutations (the
seam and the poles are nowhere special), whole-texel yaws are ``torch.roll``, a bilinear rotation is the lookup
along ``R^T d``, every resampling preserves the range, and the random layers equal their deterministic cores on
the draws they record (module == function).

kornia draws from torch's global generator: each test seeds it inside ``torch.random.fork_rng``, so no test
changes the global random state.
"""

from __future__ import annotations

import contextlib
import math

import pytest
import torch

pytest.importorskip("hypothesis")
from hypothesis import Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchenv.augment import (  # noqa: E402
    EquirectRotation,
    RandomEnvironmentLighting,
    RandomEquirectRotation,
    RandomPerspectiveView,
    perspective_view,
    rotate_equirect,
    rotation_from_angles,
)
from torchenv.core.geometry import equirect_dirs  # noqa: E402
from torchenv.core.sampling import radial_sample  # noqa: E402
from torchenv.nn import perspective_cameras  # noqa: E402
from torchenv.testing import assert_in_range  # noqa: E402
from torchenv.testing.strategies import direction_images, equirect_maps  # noqa: E402

F64 = torch.float64
DTYPES = st.sampled_from([torch.float32, torch.float64])
ANGLES = st.tuples(st.floats(-360, 360), st.floats(-90, 90), st.floats(-180, 180))


def rotations(angles: list[tuple[float, float, float]], dtype: torch.dtype) -> torch.Tensor:
    a = torch.tensor(angles, dtype=F64)
    return rotation_from_angles(a[:, 0], a[:, 1], a[:, 2]).to(dtype)


@contextlib.contextmanager
def seeded(seed: int):
    """A fork of torch's global RNG, seeded: kornia's draws are reproducible and leave no trace."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        yield


# --------------------------------------------------------------------------------------------- rotations


# Half turns (yaw, pitch, roll) and what they do to texel (i, j) of an (H, W) map: out(d) = in(R^T d).
_HALF_TURNS = {
    (180.0, 0.0, 0.0): lambda x: x.roll(x.shape[-1] // 2, -1),  # about +Y: (-x, y, -z), half a turn of columns
    (0.0, 0.0, 180.0): lambda x: x.flip(-2).flip(-1),  # about +X: (x, -y, -z), u -> -u, v -> 1 - v
    (0.0, 180.0, 0.0): lambda x: x.flip(-2).flip(-1).roll(x.shape[-1] // 2, -1),  # about +Z: (-x, -y, z)
}


def _permutation_tolerance(equi: torch.Tensor) -> float:
    """The float rotation's ``sin(pi) ~ eps`` moves the lookups by ~``W eps`` texels: ``16 W eps max|x|``, and one
    subnormal spacing per texel for denormal content."""
    fi = torch.finfo(equi.dtype)
    return 16 * equi.shape[-1] * fi.eps * float(equi.abs().max()) + equi[0, 0].numel() * fi.smallest_normal * fi.eps


@given(equi=equirect_maps(), turn=st.sampled_from(sorted(_HALF_TURNS)), mode=st.sampled_from(["bilinear",
       "nearest"]), dtype=DTYPES)
def test_half_turns_are_texel_permutations(equi, turn, mode, dtype):
    """A half turn about +X, +Y or +Z maps every texel centre onto a texel centre (across the seam and over the
    poles): the rotated map is that permutation of the texels (``nearest`` exactly)."""
    equi = equi.to(dtype)
    out = rotate_equirect(equi, rotations([turn], dtype), mode)
    want = _HALF_TURNS[turn](equi)
    if mode == "nearest":
        assert torch.equal(out, want)
    else:
        assert (out - want).abs().max().item() <= _permutation_tolerance(equi)


@pytest.mark.xfail(strict=True, reason="rotate_equirect 'area' is discontinuous at the identity: the identity is "
                                       "an exact copy, every other rotation (a half turn, a yaw of 1e-6 degrees) "
                                       "averages the bilinear map over strata, which blurs")
@given(equi=equirect_maps(), turn=st.sampled_from(sorted(_HALF_TURNS)), dtype=DTYPES)
@settings(phases=(Phase.explicit, Phase.generate))  # an expected failure: no time spent shrinking it
def test_area_half_turns_are_texel_permutations(equi, turn, dtype):
    """As above in ``"area"`` mode, whose texel footprints the half turns map onto texel footprints, so that
    the area means are the texels permuted, as the identity's are the texels. Fails (a finding, reported;
    ``torchenv/augment``): ``x = torch.tensor([[[[0.9701, 0.7078]]]])``: ``rotate_equirect(x, R_X(180), "area")``
    is ``[0.7887, 0.8892]``, not ``x.flip(-1)``, while ``rotate_equirect(x, I, "area")`` is ``x``; on an 8 x 16
    map a yaw of 1e-6 degrees changes texels by 0.3 in area mode (1e-8 bilinear)."""
    equi = equi.to(dtype)
    out = rotate_equirect(equi, rotations([turn], dtype), "area")
    assert (out - _HALF_TURNS[turn](equi)).abs().max().item() <= _permutation_tolerance(equi)


@given(equi=equirect_maps(), k=st.integers(-40, 40), mode=st.sampled_from(["bilinear", "nearest", "area"]),
       dtype=DTYPES)
def test_whole_texel_yaw_is_a_roll(equi, k, mode, dtype):
    """A yaw of ``k`` texels (``k 360 / W`` degrees, several turns included) is ``torch.roll(x, -k, -1)`` (to the
    rounding of the angle: the rotation's ``sin`` and ``cos`` are not exact), the identity an exact copy in every
    mode."""
    equi = equi.to(dtype)
    w = equi.shape[-1]
    rot = rotation_from_angles(torch.tensor([k * 360.0 / w], dtype=dtype), torch.zeros(1, dtype=dtype),
                               torch.zeros(1, dtype=dtype))
    assert torch.equal(rotate_equirect(equi, torch.eye(3, dtype=dtype), mode), equi)
    if mode == "area":
        return  # only the identity is a copy in area mode (its strata filter any other rotation)
    out = rotate_equirect(equi, rot, mode)
    if mode == "nearest":
        assert torch.equal(out, equi.roll(-k, -1))
    else:
        assert (out - equi.roll(-k, -1)).abs().max().item() <= _permutation_tolerance(equi)


@given(equi=equirect_maps(dtype=F64), angles=ANGLES, dtype=DTYPES)
def test_bilinear_rotation_is_the_lookup_along_the_rotated_directions(equi, angles, dtype):
    """``out(d) = equi(R^T d)`` at the output texel centres: the float64 bilinear lookup along ``R^T d``. Bound:
    ``dtype``'s rounding of ``R`` and of the directions, ~``W eps`` texels of position."""
    rot = rotations([angles], F64)
    out = rotate_equirect(equi.to(dtype), rot.to(dtype))
    d = equirect_dirs(equi.shape[-2], dtype=F64) @ rot[0]  # rows: (R^T d)^T = d^T R
    want = radial_sample(equi, d.unsqueeze(0).expand(equi.shape[0], -1, -1, -1))
    fi = torch.finfo(dtype)  # and for denormal content, the spacing of each rounded tap and sum
    tol = 64 * equi.shape[-1] * fi.eps * float(equi.abs().max()) + 8 * fi.smallest_normal * fi.eps
    assert (out.double() - want).abs().max().item() <= tol


@given(equi=equirect_maps(), angles=st.lists(ANGLES, min_size=1, max_size=2),
       mode=st.sampled_from(["bilinear", "nearest", "area"]), samples=st.integers(1, 3), dtype=DTYPES)
def test_rotation_preserves_range(equi, angles, mode, samples, dtype):
    """Every mode is a convex combination of the map's texels (``nearest``: one of them): each ``(b, c)`` within
    its range, finite; ``EquirectRotation`` equals the function."""
    equi = equi.to(dtype)
    rot = rotations(angles[: equi.shape[0]] if len(angles) > equi.shape[0] else angles[:1], dtype)
    out = rotate_equirect(equi, rot, mode, samples)
    assert out.shape == equi.shape and out.dtype == dtype
    assert_in_range(out, equi, subnormals=equi[0, 0].numel())
    if mode == "nearest":
        assert torch.isin(out, equi).all()
    assert torch.equal(EquirectRotation(rot, mode, samples)(equi), out)


@given(equi=equirect_maps(), seed=st.integers(0, 2**16), mode=st.sampled_from(["bilinear", "nearest", "area"]),
       p=st.sampled_from([0.0, 0.5, 1.0]))
def test_random_rotation_is_its_core_on_the_recorded_draw(equi, seed, mode, p):
    """``RandomEquirectRotation`` is ``rotate_equirect`` by the rotations it records (the identity for skipped
    samples), and ``params=`` replays it exactly."""
    with seeded(seed):
        aug = RandomEquirectRotation(yaw=180.0, pitch=90.0, roll=180.0, resample=mode, p=p)
        out = aug(equi)
        assert torch.equal(out, rotate_equirect(equi, aug.transform_matrix.to(equi.dtype), mode))
        assert torch.equal(aug(equi, params=aug._params), out)


# --------------------------------------------------------------------------------------------- views


@given(equi=equirect_maps(heights=st.integers(1, 16)), angles=ANGLES, fov=st.floats(1.0, 179.0),
       size=st.tuples(st.integers(1, 5), st.integers(1, 5)), mode=st.sampled_from(["bilinear", "nearest"]),
       antialias=st.booleans(), dtype=DTYPES)
def test_perspective_view_preserves_range_and_reports_its_cameras(equi, angles, fov, size, mode, antialias, dtype):
    """Views are convex combinations of the map's texels (antialiased: of its pyramid's, themselves in range):
    each ``(b, c)`` in range, finite; the cameras are ``perspective_cameras`` of the same rotation and fov."""
    equi = equi.to(dtype)
    b = equi.shape[0]
    rot = rotations([angles] * b, dtype)
    fovs = torch.full((b,), fov, dtype=dtype)
    views, K, R_wc = perspective_view(equi, rot, fovs, size, mode, antialias)
    assert views.shape == (b, equi.shape[1], *size)
    ulps = 8 * math.log2(2 * equi.shape[-1]) if antialias and mode == "bilinear" else 8  # the pyramid's FFTs
    assert_in_range(views, equi, ulps, subnormals=equi[0, 0].numel())
    K2, R2 = perspective_cameras(rot, fovs, size)
    assert torch.allclose(K, K2.to(K.dtype)) and torch.allclose(R_wc, R2.to(R_wc.dtype))


@given(equi=equirect_maps(heights=st.integers(1, 16)), seed=st.integers(0, 2**16),
       size=st.tuples(st.integers(1, 4), st.integers(1, 4)), mode=st.sampled_from(["bilinear", "nearest"]),
       antialias=st.booleans())
def test_random_view_is_its_core_on_the_recorded_draw(equi, seed, size, mode, antialias):
    """``RandomPerspectiveView`` is ``perspective_view`` at the angles and fov it records, its cameras those of
    ``perspective_view``, and ``params=`` replays it exactly."""
    with seeded(seed):
        aug = RandomPerspectiveView(size, fov=(30.0, 150.0), resample=mode, antialias=antialias)
        out = aug(equi)
        prm = aug._params
        rot = rotation_from_angles(prm["yaw"], prm["pitch"], prm["roll"]).to(equi.dtype)
        views, K, R_wc = perspective_view(equi, rot, prm["fov"].to(equi.dtype), size, mode, antialias)
        assert torch.equal(out, views)
        K2, R2 = aug.camera()
        assert torch.allclose(K2.to(K.dtype), K) and torch.allclose(R2.to(R_wc.dtype), R_wc, atol=1e-6)
        assert torch.equal(aug(equi, params=prm), out)


# --------------------------------------------------------------------------------------------- lighting


@given(bank=equirect_maps(heights=st.integers(1, 8), batch=2), normals=direction_images(invalid=True, max_hw=3),
       seed=st.integers(0, 2**16), lod=st.sampled_from(["none", "object", "pixel"]))
def test_environment_lighting_preserves_range(bank, normals, seed, lod):
    """A mirror (no Fresnel) shows each pixel's environment along its reflection: inside the mask within the
    bank's range (its pyramid's, for a level of detail), 0 outside, finite for any normals (zero and non-finite
    ones included); ``params=`` replays the draw exactly."""
    with seeded(seed):
        light = RandomEnvironmentLighting(bank, lod=lod)
        n = normals.permute(0, 3, 1, 2)
        mask = (torch.rand(n.shape[0], 1, *n.shape[2:]) > 0.3).to(n.dtype)
        img, params = light(n, mask)
        inside = mask.expand_as(img) > 0
        assert (img[~inside] == 0).all()
        src = bank.movedim(0, 1).flatten(1).unsqueeze(0)  # the whole bank, per channel
        ulps = 8 * math.log2(2 * bank.shape[-1]) if lod != "none" else 8
        assert_in_range(torch.where(inside, img, src.amin(-1)[..., None, None]), src, ulps,
                        subnormals=src[0, 0].numel())
        img2, _ = light(n, mask, params)
        assert torch.equal(img2, img)
