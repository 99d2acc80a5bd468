"""Sphere-aware layers for deep learning; may import torchenv.core.

Convolutions over panoramas that see no seam at the longitude wrap and no tear at the poles, and cube-map
convolutions that see each face's neighbours across its edges:

* :func:`spherical_pad` / :class:`SphericalPad`: equirect maps ``(B, C, H, 2H)`` padded with the texels that lie
  beyond the border on the sphere (columns wrap, rows continue over the poles, half a turn on).
* :func:`cube_pad` / :class:`CubePad`: cube maps ``(B, 6, C, S, S)`` padded face by face with the texels of the
  neighbouring faces (GL orientation).
* :func:`equirect_to_perspective` / :class:`EquirectToPerspective`: antialiased perspective views of a map or
  its pyramid (a per-pixel level from the ray differentials), OpenCV cameras (:func:`perspective_cameras`).
* :func:`perspective_to_equirect` / :class:`PerspectiveToEquirect`: perspective views stitched back into a
  panorama with feathered, area-correct weights, and the coverage.
* :func:`spherical_conv2d` / :class:`SphericalConv2d`: ``nn.Conv2d`` with :class:`SphericalPad` in front
  (``padding="same"``), equivariant to whole-column rolls (turns about +Y).

May import: torch and ``torchenv.core`` (and ``torchenv._runtime``); nothing above it.
"""

from torchenv.nn.conv import SphericalConv2d, spherical_conv2d
from torchenv.nn.padding import CubePad, SphericalPad, cube_pad, spherical_pad
from torchenv.nn.perspective import EquirectToPerspective, equirect_to_perspective, perspective_cameras
from torchenv.nn.stitch import PerspectiveToEquirect, perspective_to_equirect

__all__ = [
    "spherical_pad",
    "SphericalPad",
    "cube_pad",
    "CubePad",
    "spherical_conv2d",
    "SphericalConv2d",
    "equirect_to_perspective",
    "EquirectToPerspective",
    "perspective_cameras",
    "perspective_to_equirect",
    "PerspectiveToEquirect",
]
