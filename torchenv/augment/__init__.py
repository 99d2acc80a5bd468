r"""Training-pipeline augmentations for panoramas and environment lighting, in the style of kornia.

* :class:`RandomEquirectRotation`: a random 3-D rotation of equirect panoramas ``(B, C, H, 2H)``; a kornia
  ``GeometricAugmentationBase2D``, so it composes with kornia's own augmentations in
  ``AugmentationSequential``, replays from ``params=`` and inverts. The deterministic core is
  :func:`rotate_equirect` / :class:`EquirectRotation` (exportable to ONNX).
* :class:`RandomPerspectiveView`: random perspective crops of panoramas, with the camera of each crop
  (intrinsics and rotation) for labels. Core: :func:`perspective_view`.
* :class:`RandomEnvironmentLighting`: relights normal buffers with randomly chosen, randomly turned
  environments from a bank, through the deferred-shading layer :func:`torchenv.render.shading.shade`.

Conventions (``+Y`` up, equirect ``u = atan2(z, x) / 2pi``, ``v = acos(y) / pi``, row 0 at ``+Y``; see
:mod:`torchenv.core.geometry`). The *viewer* of a panorama sits at its centre pixel ``(u, v) = (0.5, 0.5)``, which
looks along ``-X``; its right is ``-Z`` (``u = 0.75``) and its up ``+Y``. Angles are in degrees, as in kornia,
and all rotations are right-handed:

.. math::

    R = R_Y(\text{yaw}) \, R_Z(\text{pitch}) \, R_X(\text{roll}), \qquad
    \text{out}(d) = \text{in}(R^\top d).

``R`` maps input directions to output directions (as kornia's ``transform_matrix`` maps input to output
pixels): the content at direction ``e`` moves to ``R e``. For the viewer this means: a positive yaw turns the
view right (the content moves left, by ``yaw W / 360`` columns: a yaw of ``360 / W`` degrees is
``torch.roll(x, -1, -1)``); a positive pitch tilts the view up (the content moves down); a positive roll turns
the content counter-clockwise as displayed, kornia's sign for 2-D rotations. ``inverse()`` rotates by ``R^T``.

Seams and poles: rotated lookups filter across the longitude seam and across the poles exactly as
:func:`torchenv.core.sampling.radial_sample` does (the padded-texture scheme of :mod:`torchenv.core.sampling`).
"""

from ._common import ROTATION_MODES
from .lighting import RandomEnvironmentLighting
from .rotation import EquirectRotation, RandomEquirectRotation, rotate_equirect, rotation_from_angles
from .views import RandomPerspectiveView, perspective_view

__all__ = [
    "ROTATION_MODES",
    "rotation_from_angles",
    "rotate_equirect",
    "EquirectRotation",
    "perspective_view",
    "RandomEquirectRotation",
    "RandomPerspectiveView",
    "RandomEnvironmentLighting",
]
