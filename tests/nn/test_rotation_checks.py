"""Every entry point that takes a rotation refuses the ones that are not (``core.geometry.check_rotation``).

NaN, inf, zero and 2 I matrices and a reflection raise ``ValueError`` at each entry (the first three used to
flatten a rotated panorama to one value, a NaN yaw tensor went through the perspective layer); a rotation passes
in every float dtype, including :func:`rotation_from_angles`'s own in bfloat16 and float16.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from torchenv.augment import RandomEquirectRotation, RandomPerspectiveView, perspective_view, rotate_equirect
from torchenv.augment.rotation import EquirectRotation
from torchenv.core.geometry import check_rotation, rotation_from_angles, rotation_tolerance
from torchenv.nn.perspective import EquirectToPerspective, equirect_to_perspective, perspective_cameras
from torchenv.nn.stitch import PerspectiveToEquirect, perspective_to_equirect
from torchenv.render.raster import Camera

DTYPES = (torch.bfloat16, torch.float16, torch.float32, torch.float64)
_GOOD = rotation_from_angles(torch.tensor([30.0]), torch.tensor([-20.0]), torch.tensor([10.0]))[0].double()
BAD = {
    "NaN": torch.full((3, 3), math.nan),
    "inf": torch.eye(3).index_fill(0, torch.tensor([1]), math.inf),
    "zero": torch.zeros(3, 3),
    "2I": 2 * torch.eye(3),
    "reflection": torch.diag(torch.tensor([1.0, -1.0, 1.0])) @ _GOOD.float(),
}
_MSG = r"must hold rotation matrices \(orthonormal, determinant \+1\)"
_MAP = torch.rand(1, 2, 8, 16, generator=torch.Generator().manual_seed(0))
_K = perspective_cameras((0.0, 0.0, 0.0), 90.0, (4, 4))[0]


def _entries() -> dict:
    """Each entry point as ``r (3, 3) -> call``; the map stays float32, the rotation carries the dtype."""

    def stitch(r: Tensor) -> object:
        return perspective_to_equirect(torch.rand(1, 1, 2, 4, 4), _K.view(1, 1, 3, 3), r.view(1, 1, 3, 3), 8)

    def random_rotation(r: Tensor) -> object:  # a replayed draw with the rotation as its transform
        aug = RandomEquirectRotation(p=1.0)
        aug(_MAP)
        return aug.apply_transform(_MAP, aug._params, aug.flags, r.view(1, 3, 3))

    return {
        "equirect_to_perspective": lambda r: equirect_to_perspective(_MAP, r, 90.0, (4, 4)),
        "EquirectToPerspective": lambda r: EquirectToPerspective((4, 4))(_MAP, r.view(1, 3, 3)),
        "EquirectToPerspective.cameras": lambda r: EquirectToPerspective((4, 4)).cameras(r),
        "perspective_cameras": lambda r: perspective_cameras(r, 90.0, (4, 4)),
        "perspective_to_equirect": stitch,
        "PerspectiveToEquirect": lambda r: PerspectiveToEquirect(8)(torch.rand(1, 1, 2, 4, 4), _K.view(1, 1, 3, 3),
                                                                     r.view(1, 1, 3, 3)),
        "rotate_equirect": lambda r: rotate_equirect(_MAP, r),
        "rotate_equirect area": lambda r: rotate_equirect(_MAP, r.view(1, 3, 3), "area", 2),
        "EquirectRotation": lambda r: EquirectRotation(r)(_MAP),
        "RandomEquirectRotation": random_rotation,
        "perspective_view": lambda r: perspective_view(_MAP, r.view(1, 3, 3), torch.tensor([90.0]), (4, 4)),
        "Camera": lambda r: Camera(torch.zeros(1, 3, dtype=r.dtype), r.view(1, 3, 3), torch.tensor([40.0])),
    }


ENTRIES = _entries()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("bad", BAD)
@pytest.mark.parametrize("entry", ENTRIES)
def test_entry_points_refuse_non_rotations(entry, bad, dtype):
    with pytest.raises(ValueError, match=_MSG):
        ENTRIES[entry](BAD[bad].to(dtype))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("entry", ENTRIES)
def test_entry_points_accept_a_rotation(entry, dtype):
    out = ENTRIES[entry](_GOOD.to(dtype))
    tensors = [t for t in (out if isinstance(out, tuple) else (out,)) if isinstance(t, Tensor)]
    assert all(torch.isfinite(t).all() for t in tensors)


@pytest.mark.parametrize("name", ["yaw", "pitch", "roll"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_nonfinite_angle_tensors_are_refused_like_numbers(name, value):
    """A NaN yaw as a number was refused, as a tensor it went through: both refused now."""
    angles = {"yaw": torch.tensor([10.0, 20.0]), "pitch": torch.zeros(2), "roll": torch.zeros(2)}
    angles[name] = angles[name].index_fill(0, torch.tensor([1]), value)
    rot = (angles["yaw"], angles["pitch"], angles["roll"])
    with pytest.raises(ValueError, match=r"rotation of \(yaw, pitch, roll\) must hold rotation matrices .*"
                                         r"rotation of \(yaw, pitch, roll\)\[1\] has"):
        equirect_to_perspective(_MAP, rot, 90.0, (4, 4))
    with pytest.raises(ValueError, match=_MSG):
        perspective_cameras(rot, 90.0, (4, 4))
    with pytest.raises(ValueError, match=r"yaw must be a finite number, got nan"):
        equirect_to_perspective(_MAP, (math.nan, 0.0, 0.0), 90.0, (4, 4))


def test_random_perspective_view_refuses_a_nan_draw():
    aug = RandomPerspectiveView((4, 4), fov=90.0)
    aug(_MAP)
    params = dict(aug._params, yaw=torch.tensor([math.nan]))
    with pytest.raises(ValueError, match=_MSG):
        aug(_MAP, params=params)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotation_from_angles_passes_in_every_dtype(dtype):
    """The package's own rotations pass the check in their dtype (about 2 eps of rounding), bfloat16 included;
    matrices one tolerance off fail, so the tolerance is the bound the check applies."""
    g = torch.Generator().manual_seed(1)
    angles = [(torch.rand(2000, generator=g, dtype=torch.float64) * 720 - 360).to(dtype) for _ in range(3)]
    r = rotation_from_angles(*angles)
    assert r.dtype == dtype
    check_rotation(r, "R")
    tol = rotation_tolerance(dtype)
    assert tol == math.sqrt(max(torch.finfo(dtype).eps, torch.finfo(torch.float32).eps))
    scaled = (_GOOD * (1 + 2 * tol)).to(dtype)  # |R R^T - I| about 4 tol after rounding
    with pytest.raises(ValueError, match=rf"R has max \|R R\^T - I\| = .* \(tolerance {tol:.2g} for {dtype}\)"):
        check_rotation(scaled, "R")


def test_check_names_the_first_bad_matrix():
    r = torch.eye(3).repeat(2, 3, 1, 1)
    r[1, 2] = 0
    with pytest.raises(ValueError, match=r"R\[1, 2\] has max \|R R\^T - I\| = 1, det R = 0"):
        check_rotation(r, "R")
    with pytest.raises(ValueError, match=r"rotation matrices \(\.\.\., 3, 3\), got shape \(3, 4\)"):
        check_rotation(torch.zeros(3, 4), "R")
